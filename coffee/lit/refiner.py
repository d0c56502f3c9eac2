"""``python -m coffee.lit.refiner --data ROOT``: train a match refiner on a frozen model's matches.

The refiner (`coffee.matching.MatchRefiner`) learns where, near the frame-1 keypoint of a match, the
surface point of its frame-0 keypoint really lies. Its samples are the model's own selected matches, as
``Coffee.match`` gives them, on the pairs of a generated split: both keypoints' light-aligned patches in the
working frames and, as the target, the offset from the frame-1 keypoint to the depth's reprojection of the
frame-0 keypoint (``coffee.matching.metrics.reproject_keypoints``), in the frame-1 patch's axes (along and
across the light) and in working-frame pixels. Matches the depth cannot check, or whose target lies
beyond the refiner's ``max_offset`` (a wrong match, not a loose one), are left out. Collecting them runs
the model once over the pairs (about a quarter of a second a pair on one core at 256 px) and is cached
beside the output, keyed by the weights, the data and the patch geometry, so that a rerun or a resumed run
only trains.

Training is Lightning's (``RefinerModule``): an L1 loss on the offset, the patches mirrored across the
light at random (the target's across component negated), Adam under a one-cycle schedule; each epoch is
validated on another split's matches (the RMS and median distance to the truth before and after, and
the share within half a working pixel), logged to ``RUN/logs`` and resumable from ``RUN/last.ckpt``. The
refiner is written with its provenance (``OUT.json`` beside ``OUT``) at the end. ``--init FILE`` starts
from a refiner file instead of fresh weights (its patch geometry kept), to train on for longer or on more
pairs; the samples do not depend on the weights, so they are collected as for a fresh one::

    python -m coffee.lit.refiner --data data/ref3840 --pairs 2560 --epochs 8 \\
        --out coffee/weights/coffee-refiner.pt --run-dir runs/refiner    # the shipped refiner

The file it writes has no confidence scale (``MatchRefiner.confidence_scale``, by which ``Coffee.match``
ranks the matches): ``python -m coffee.eval.calibrate refiner-confidence ... --refiner OUT --write`` chooses
one on validation sets, as it was for the shipped refiner.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torch.utils.data import DataLoader, TensorDataset

from coffee.checks import as_numpy
from coffee.data import AsteroidPairs
from coffee.matching.metrics import reproject_keypoints
from coffee.matching.refine import MatchRefiner, to_light_axes
from coffee.pipeline import Coffee
from coffee.weights import (
    default_checkpoint,
    keypoints_digest,
    load_refiner,
    refiner_metadata,
    save_refiner,
    weights_digest,
)

__all__ = ["RefinerModule", "collect_samples", "main", "passes_metrics", "refinement_metrics"]


def collect_samples(
    coffee, samples: Iterable[dict], refiner: MatchRefiner, total: int | None = None, progress: bool = False
) -> dict:
    """The refiner's training samples from a frozen ``coffee.Coffee`` on generated pairs.

    Args:
        coffee: the pipeline whose matches are refined (its extract / match, as ``relative_pose``).
        samples: pairs of ``coffee.data.AsteroidPairs`` (images, K, sun, depth0, T_0to1), read one at a time.
        refiner: gives the patch geometry (radius, step) and the bound on the offsets.
        total: how many there are, for the progress lines.

    Returns:
        ``patches0``, ``patches1``: (M,S,S) float16; ``target``: (M,2) offsets (along, across) the frame-1
        light, working-frame pixels; ``pair``: (M,) index of each match's pair.
    """
    out: dict[str, list[torch.Tensor]] = {"patches0": [], "patches1": [], "target": [], "pair": []}
    t0 = time.perf_counter()
    for k, s in enumerate(samples):
        found = _matched_truth(coffee, s, refiner.max_offset)
        if found is None:
            continue
        f0, f1, (p0, d0), (p1, d1), target, keep = found
        with torch.no_grad():
            out["patches0"].append(refiner.patches(f0.image, p0[keep], d0[keep]).half().cpu())
            out["patches1"].append(refiner.patches(f1.image, p1[keep], d1[keep]).half().cpu())
        out["target"].append(target[keep].float().cpu())
        out["pair"].append(torch.full((int(keep.sum()),), k))
        if progress and (k + 1) % 100 == 0:
            n = sum(len(t) for t in out["target"])
            print(f"  collected {k + 1}/{total or '?'} pairs, {n} matches ({time.perf_counter() - t0:.0f} s)")
    S = refiner.patch_size
    empty = {"patches0": (0, S, S), "patches1": (0, S, S), "target": (0, 2), "pair": (0,)}
    return {
        key: torch.cat(v)
        if v
        else torch.zeros(empty[key], dtype=torch.long if key == "pair" else torch.float)
        for key, v in out.items()
    }


def _matched_truth(coffee, s: dict, max_offset: float) -> tuple | None:
    """One pair's features, its matches' working-frame sites ``(p0, d0), (p1, d1)``, their targets (M,2)
    (along, across the frame-1 light, to the truth) and which are kept (a truth, within ``max_offset``)."""
    im0, im1 = (as_numpy(s[key], np.float32).squeeze() for key in ("image0", "image1"))
    f0 = coffee.extract(im0, s["K0"], s["sun0"])
    f1 = coffee.extract(im1, s["K1"], s["sun1"])
    matches = coffee.match(f0, f1, second_look=False)
    if len(matches) == 0:
        return None
    (p0, d0), (p1, d1) = matches.sites()
    truth, valid = reproject_keypoints(matches.points0, s["depth0"], s["K0"], s["K1"], s["T_0to1"])
    truth_w = f1.frame.to_working(torch.from_numpy(np.nan_to_num(truth))[None].to(p1.dtype))[0]
    target = to_light_axes(truth_w - p1, d1)
    keep = torch.from_numpy(valid).to(p1.device) & (target.abs() < max_offset).all(1)
    return f0, f1, (p0, d0), (p1, d1), target, keep


@torch.no_grad()
def passes_metrics(coffee, samples: Iterable[dict], refiner: MatchRefiner, max_passes: int = 3) -> list[dict]:
    """`refinement_metrics` of generated pairs' matches refined 1, 2, ... ``max_passes`` times (each pass
    reads the frame-1 patch again where the last one left the point, as ``MatchRefiner.refine``)."""
    targets: list[torch.Tensor] = []
    moved: list[list[torch.Tensor]] = [[] for _ in range(max_passes)]
    for s in samples:
        found = _matched_truth(coffee, s, refiner.max_offset)
        if found is None:
            continue
        f0, f1, (p0, d0), (p1, d1), target, keep = found
        targets.append(target[keep])
        p = p1
        for k in range(max_passes):
            p = refiner.refine(f0.image, f1.image, p0, p, d0, d1, iterations=1)
            moved[k].append(to_light_axes(p - p1, d1)[keep])  # in the targets' axes
    target = torch.cat(targets) if targets else torch.zeros(0, 2)
    return [refinement_metrics(target, torch.cat(m) if m else torch.zeros(0, 2)) for m in moved]


def refinement_metrics(target: torch.Tensor, predicted: torch.Tensor) -> dict[str, float]:
    """Distances to the truth (working px) before and after moving by ``predicted``: RMS, median, share
    within half a pixel. ``target``, ``predicted``: (M,2) offsets."""
    before, after = target.norm(dim=1), (target - predicted).norm(dim=1)
    nan = math.nan
    if len(target) == 0:
        return dict.fromkeys(("rms_before", "rms_after", "median_before", "median_after"), nan) | {
            "within_half_before": nan,
            "within_half_after": nan,
        }
    return {
        "rms_before": float(before.pow(2).mean().sqrt()),
        "rms_after": float(after.pow(2).mean().sqrt()),
        "median_before": float(before.median()),
        "median_after": float(after.median()),
        "within_half_before": float((before < 0.5).float().mean()),
        "within_half_after": float((after < 0.5).float().mean()),
    }


class RefinerModule(L.LightningModule):
    """Lightning training of a `MatchRefiner`: L1 on the offsets, mirrored patches, one-cycle Adam.

    Args:
        refiner: the network trained.
        lr: peak learning rate of the one-cycle schedule.
        total_steps: optimiser steps of the whole run (the schedule's length).
    """

    def __init__(self, refiner: MatchRefiner, lr: float = 2e-3, total_steps: int = 1000) -> None:
        super().__init__()
        self.refiner = refiner
        self.lr, self.total_steps = float(lr), int(total_steps)
        self.save_hyperparameters({"refiner": refiner.config, "lr": lr, "total_steps": total_steps})
        self._val: list[tuple[torch.Tensor, torch.Tensor]] = []

    def training_step(self, batch, batch_idx: int) -> torch.Tensor:
        p0, p1, target = batch[0].float(), batch[1].float(), batch[2].clone()
        # Mirror across the light: rows reversed in both patches, the across component negated.
        flip = torch.rand(len(target), device=target.device) < 0.5
        p0, p1 = (
            torch.where(flip[:, None, None], p0.flip(1), p0),
            torch.where(flip[:, None, None], p1.flip(1), p1),
        )
        target[flip, 1] = -target[flip, 1]
        loss = (self.refiner(p0, p1) - target).abs().sum(1).mean()
        self.log("train/l1", loss, prog_bar=True)
        return loss

    def validation_step(self, batch, batch_idx: int) -> None:
        self._val.append((batch[2], self.refiner(batch[0].float(), batch[1].float())))

    def on_validation_epoch_end(self) -> None:
        if self._val:
            target, predicted = (torch.cat(v) for v in zip(*self._val))
            for key, value in refinement_metrics(target, predicted).items():
                self.log(f"val/{key}", value)
        self._val.clear()

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.refiner.parameters(), lr=self.lr)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, self.lr, total_steps=max(self.total_steps, 2))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def _samples(
    coffee, root: str, split: str, pairs: int, refiner: MatchRefiner, cache: Path, weights: str
) -> dict:
    """Collected samples of a split, cached at ``cache`` under a key of everything they depend on."""
    ds = AsteroidPairs(root, split)
    n = min(int(pairs), len(ds))
    key = {
        "weights": weights,
        "root": str(Path(root).resolve()),
        "split": split,
        "pairs": n,
        # What the samples depend on: the patch geometry and the bound that leaves wrong matches out.
        **{k: refiner.config[k] for k in ("radius", "step", "max_offset")},
        **({"shadow_context": refiner.shadow_context} if refiner.shadow_context is not None else {}),
    }
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    path = cache.with_name(f"{cache.name}.{split}-{digest}.pt")
    if path.is_file():
        print(f"{split}: samples from {path}")
        return torch.load(path, weights_only=True)
    print(f"{split}: collecting the model's matches on {n} pairs of {root}")
    data = collect_samples(coffee, (ds[i] for i in range(n)), refiner, total=n, progress=True)
    tmp = path.with_suffix(".tmp")
    torch.save(data, tmp)
    tmp.replace(path)
    return data


def _initial_refiner(
    init: str | None,
    radius: int | None,
    max_offset: float | None,
    shadow_context: int | None = None,
    widths: list[int] | None = None,
) -> tuple[MatchRefiner, dict]:
    """A fresh refiner (of ``widths``, default ``MatchRefiner``'s), or the one in the file ``init`` with its
    provenance (``{}`` for a fresh one); with ``shadow_context``, either reads its patches cut to it
    (``MatchRefiner.shadow_context``)."""
    if init is None:
        return MatchRefiner(
            radius=14 if radius is None else radius,
            max_offset=4.0 if max_offset is None else max_offset,
            shadow_context=shadow_context,
            **({"widths": widths} if widths else {}),
        ), {}
    if widths:
        raise SystemExit(f"--init {init} keeps its network; leave out --widths")
    refiner = load_refiner(init)
    if shadow_context is not None:
        cut = MatchRefiner(**{**refiner.config, "shadow_context": shadow_context})
        cut.load_state_dict(refiner.state_dict())
        refiner = cut
    refiner.train()
    for name, asked in (("radius", radius), ("max_offset", max_offset)):
        if asked is not None and asked != getattr(refiner, name):
            raise SystemExit(
                f"--init {init} has {name} {getattr(refiner, name)}; a started refiner keeps its patch "
                f"geometry, so leave out --{name.replace('_', '-')} or give that value"
            )
    meta = refiner_metadata(init)
    return refiner, {
        "file": str(init),
        "sha256": weights_digest(init),
        **{k: meta[k] for k in ("trained_with", "model_weights", "validation") if k in meta},
    }


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m coffee.lit.refiner", description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="generated data root (coffee.data.generate)")
    p.add_argument("--split", default="train", help="split the samples come from")
    p.add_argument("--pairs", type=int, default=1280, help="pairs of it to use")
    p.add_argument("--val-split", default="val", help="split validated on each epoch")
    p.add_argument("--val-pairs", type=int, default=32, help="pairs of it to use")
    p.add_argument("--checkpoint", default=None, help="the model's weights (default: the shipped reference)")
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--batch", type=int, default=256, help="matches per step")
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate")
    p.add_argument("--radius", type=int, default=None, help="patch half-size, working-frame pixels (14)")
    p.add_argument(
        "--max-offset", type=float, default=None, help="bound of the offsets, working-frame pixels (4)"
    )
    p.add_argument("--init", default=None, help="start from this refiner file (keeps its patch geometry)")
    p.add_argument(
        "--shadow-context", type=int, default=None,
        help="patches cut this many samples past the keypoint down the light (MatchRefiner.shadow_context)",
    )  # fmt: skip
    p.add_argument(
        "--widths", type=int, nargs="+", default=None,
        help="a fresh refiner's convolution widths (default 32 32 64 64); fewer, narrower ones run faster",
    )  # fmt: skip
    p.add_argument("--max-passes", type=int, default=3, help="passes of inference to choose from")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: leave as they are)")
    p.add_argument("--out", required=True, help="the refiner file to write (.pt; provenance in .json)")
    p.add_argument("--run-dir", default="runs/refiner", help="logs, last.ckpt and the sample cache")
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Collect, train, validate and write the refiner; returns the last validation's metrics."""
    args = _parser().parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    L.seed_everything(args.seed, verbose=False)
    run = Path(args.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    weights = Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    digest = weights_digest(weights)
    coffee = Coffee.from_pretrained(args.checkpoint, refiner=None)
    refiner, init = _initial_refiner(
        args.init, args.radius, args.max_offset, args.shadow_context, args.widths
    )
    cache = run / "samples"
    train = _samples(coffee, args.data, args.split, args.pairs, refiner, cache, digest)
    val = _samples(coffee, args.data, args.val_split, args.val_pairs, refiner, cache, digest)
    if len(train["target"]) == 0:
        raise SystemExit(f"no matches to learn from in {args.data}/{args.split}")
    print(f"{len(train['target'])} training matches, {len(val['target'])} validation matches")
    fields = ("patches0", "patches1", "target")
    train_dl = DataLoader(TensorDataset(*(train[k] for k in fields)), batch_size=args.batch, shuffle=True)
    val_dl = DataLoader(TensorDataset(*(val[k] for k in fields)), batch_size=1024)
    module = RefinerModule(refiner, lr=args.lr, total_steps=args.epochs * len(train_dl))
    trainer = L.Trainer(
        max_epochs=args.epochs,
        accelerator="cpu",
        logger=CSVLogger(run, name="logs"),
        callbacks=[ModelCheckpoint(dirpath=run, save_last=True, save_top_k=0)],
        enable_progress_bar=False,
        num_sanity_val_steps=0,
    )
    last = run / "last.ckpt"
    if last.is_file():
        print(f"resuming from {last}")
    t0 = time.perf_counter()
    trainer.fit(module, train_dl, val_dl, ckpt_path=str(last) if last.is_file() else None)
    result = {
        k.removeprefix("val/"): float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")
    }
    # How many passes inference makes: the fewest with the lowest RMS on the validation pairs' matches.
    refiner.eval()
    ds = AsteroidPairs(args.data, args.val_split)
    n_val = min(args.val_pairs, len(ds))
    by_passes = passes_metrics(coffee, (ds[i] for i in range(n_val)), refiner, args.max_passes)
    rms = [m["rms_after"] for m in by_passes]
    refiner.iterations = 1 + min(range(len(rms)), key=lambda k: (round(rms[k], 3), k))
    for k, m in enumerate(by_passes, 1):
        print(
            f"validation, {k} pass(es): RMS {m['rms_before']:.3f} -> {m['rms_after']:.3f} px, within half a "
            f"pixel {m['within_half_before']:.3f} -> {m['within_half_after']:.3f}"
        )
    print(f"inference makes {refiner.iterations} pass(es)")
    # A confidence scale is chosen for one refiner's moves (an --init file's no longer fits): none until
    # `calibrate refiner-confidence` chooses this one's.
    refiner.confidence_scale = None
    metadata = {
        "model_weights": f"{weights.name} (sha256 {digest})",
        # What it fits beside these weights: models that place their keypoints the same (fitting_refiner).
        "keypoints": keypoints_digest(coffee.model),
        "data": {"root": args.data, "split": args.split, "pairs": args.pairs, "val_split": args.val_split},
        "trained_with": " ".join(["python -m coffee.lit.refiner", *(argv if argv is not None else [])]),
        **({"initialised_from": init} if init else {}),
        "matches": {"train": len(train["target"]), "val": len(val["target"])},
        "validation": result,
        "validation_by_passes": by_passes,
        "passes": refiner.iterations,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads",
        "seconds_this_run": round(time.perf_counter() - t0, 1),  # a resumed run: its own part
    }
    out = save_refiner(refiner, args.out, metadata)
    out.with_suffix(".json").write_text(json.dumps(metadata, indent=1, sort_keys=True) + "\n")
    print(json.dumps(result, indent=1))
    print(f"wrote {out}")
    print(
        "its confidence in the matches: python -m coffee.eval.calibrate refiner-confidence ROOT:SPLIT ... "
        f"--refiner {out} --checkpoint {weights} --write (validation sets)"
    )
    return result


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
