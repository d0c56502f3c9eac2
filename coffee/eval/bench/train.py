"""``python -m coffee.bench train``: training throughput of COFFEE in pairs per second.

Two measurements in one run. First, the recipes (``--recipes``, default ``before after``): each one is a
real ``python -m coffee.train +experiment=reference`` run (Lightning, its data loading, its processes) on
the same generated pairs for ``--epochs`` epochs without validation, and an :class:`EpochClock` callback
times every epoch on every process. ``before`` is the reference recipe as it was (one process, batch 4,
every frame read and detected every epoch); ``after`` is ``conf/experiment/reference.yaml`` now (two CPU
processes of 4 pairs under DDP, 8 pairs a step; pairs kept in memory; the frozen detector's output and
ground truth cached; training steps at the detector's best 128 keypoints); ``ddp-cache`` (not in the
default) is ``after`` at 2 pairs a process and every keypoint, the recipe before the budget. The first
epoch fills the caches, so the table gives it apart from the later ones, which are what a long run is
made of.

Second (``--stages``), it times full training steps (detect both frames, describe, augment, match,
ground truth, loss, backward, optimiser step) of :class:`coffee.lit.CoffeeModule` on generated pairs, per
image size, with a per-stage breakdown. Beside it, in the same run and on the same keypoints, the
reference: kornia's own LightGlue at the same size, forward + backward of its last log-assignment (its
forward detaches the descriptors, so this is the matcher alone; a COFFEE step minus this is what the
detector, descriptor and loss add).

    python -m coffee.bench train --pairs 32 --epochs 3
    python -m coffee.bench train --no-recipes --stages --sizes 256 512 --batch 2 --steps 4 --model paper
    python -m coffee.bench train --no-recipes --stages --sizes 256 --keypoints 128 --batch 4 --model reference
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from kornia.feature import LightGlue
from lightning.pytorch.callbacks import Callback
from omegaconf import OmegaConf
from torch.utils.data import default_collate

from coffee.config import config_dir
from coffee.data.dataset import AsteroidPairs
from coffee.data.generate import generate_split
from coffee.data.options import REFERENCE_DATA_OPTIONS
from coffee.lit import CoffeeModule
from coffee.lit.module import PairOutput
from coffee.matching import ground_truth_matches
from coffee.pipeline import Coffee
from coffee.weights import LAYER_NAMES

# Hydra overrides of ``python -m coffee.train +experiment=reference``, per recipe.
RECIPES: dict[str, list[str]] = {
    # The reference recipe before the training speed-ups (the shipped model was trained so).
    "before": ["trainer=cpu", "data.batch_size=4", "data.in_memory=false", "model.cache_detections=false"],
    # The speed-ups before the keypoint budget: 2 DDP processes of 2 pairs, pairs in memory, the frozen
    # detector's output cached, every keypoint.
    "ddp-cache": ["data.batch_size=2", "model.train_max_keypoints=null"],
    # conf/experiment/reference.yaml as it is: those, with 4 pairs a process (8 a step) and training steps
    # at 128 keypoints.
    "after": [],
}


class EpochClock(Callback):
    """Writes ``rank{N}.json`` to ``out_dir``: wall seconds and pairs of every training epoch of rank N.

    Instantiated in every process by ``+callbacks.clock._target_=coffee.eval.bench.train.EpochClock``.
    """

    def __init__(self, out_dir: str) -> None:
        self.out_dir = Path(out_dir)
        self.epochs: list[dict[str, float]] = []
        self._start = 0.0
        self._pairs = 0

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._start, self._pairs = time.perf_counter(), 0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        self._pairs += int(batch["image0"].shape[0])

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self.epochs.append({"seconds": time.perf_counter() - self._start, "pairs": self._pairs})

    def on_train_end(self, trainer, pl_module) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        record = {"world_size": trainer.world_size, "epochs": self.epochs}
        (self.out_dir / f"rank{trainer.global_rank}.json").write_text(json.dumps(record))


_ADAMW = {"_target_": "torch.optim.AdamW", "lr": 1e-3, "weight_decay": 0.0}


def _shipped_architecture() -> dict:
    """CoffeeModule keyword arguments of the shipped model's layers, as its weights file loads them."""
    config = Coffee.from_pretrained().model.config
    return {**{k: config[k] for k in LAYER_NAMES}, "optimizer": _ADAMW}


def _recipe_architecture() -> dict:
    """CoffeeModule keyword arguments of the reference recipe's layers: ``+experiment=reference``'s model
    group composed (``conf/model/reference.yaml`` over ``coffee.yaml``), what the recipe rows train."""
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        model = compose(config_name="train", overrides=["experiment=reference"]).model
    layers = OmegaConf.to_container(model, resolve=True)
    # The layers' settings, not the Hydra targets that build them from the config.
    plain = {k: {n: v for n, v in layers[k].items() if not n.startswith("_")} for k in LAYER_NAMES}
    return {**plain, "optimizer": _ADAMW}


MODELS = {
    # The paper's sizes (17-layer descriptor, LightGlue 256 x 9 x 4); the reference recipe's (the 17-layer
    # descriptor at 128-d, LightGlue 128 x 5 x 4: conf/model/reference.yaml); the shipped model's (that
    # descriptor, the pretrained LightGlue 256 x 9 x 4 it was fine-tuned with).
    "paper": lambda: {"matcher": {"descriptor_dim": 256, "n_layers": 9, "num_heads": 4}},
    "reference": _recipe_architecture,
    "shipped": _shipped_architecture,
}


def _pairs(root: Path, size: int, count: int, seed: int) -> dict[str, torch.Tensor]:
    split_root = root / f"{size}px"
    generate_split(split_root, "train", num_pairs=count, image_size=size, seed=seed)
    data = AsteroidPairs(split_root, split="train")
    return default_collate([data[i] for i in range(count)])


def bench_size(batch: dict[str, torch.Tensor], model_kwargs: dict, keypoints: int, steps: int) -> dict:
    """Mean seconds per training step of COFFEE (with stages) and of kornia's LightGlue, per pair.

    The step is :meth:`coffee.lit.CoffeeModule.forward_pair` taken apart only to time it: the model's own
    ``extract`` (its detector and descriptor laps), ``match``, the ground truth and loss, backward + step.
    """
    detector = {**model_kwargs.get("detector", {}), "max_keypoints": keypoints}
    model = CoffeeModule(**{**model_kwargs, "detector": detector}, min_gt_matches=1, working_scale=None)
    model.train()
    net = model.model
    opt = model.configure_optimizers()["optimizer"]
    stages = {"detect": 0.0, "describe": 0.0, "match": 0.0, "loss": 0.0, "backward+step": 0.0}
    n_pairs = batch["image0"].shape[0]
    kpts = []
    for step in range(steps + 1):  # the first step warms up and is not counted
        opt.zero_grad()
        laps: dict[str, float] = {}
        f0 = net.extract(batch["image0"], batch["K0"], batch["sun0"], working_scale=False, timings=laps)
        f1 = net.extract(batch["image1"], batch["K1"], batch["sun1"], working_scale=False, timings=laps)
        t2 = time.perf_counter()
        out = net.match(f0, f1)
        t3 = time.perf_counter()
        gt = ground_truth_matches(
            f0.keypoints, f1.keypoints, batch["depth0"], batch["depth1"], batch["K0"], batch["K1"],
            batch["T_0to1"], mask0=f0.mask, mask1=f1.mask,
        )  # fmt: skip
        loss = model.compute_loss(PairOutput(f0, f1, f0.descriptors, f1.descriptors, out, gt), batch)[0]
        t4 = time.perf_counter()
        loss.backward()
        opt.step()
        t5 = time.perf_counter()
        if step > 0:
            times = (laps["detector"], laps["descriptor"], t3 - t2, t4 - t3, t5 - t4)
            for name, dt in zip(stages, times):
                stages[name] += dt / steps
        kpts.append(float(f0.mask.sum(-1).float().mean() + f1.mask.sum(-1).float().mean()) / 2)
    kp0, kp1, d0, d1 = f0.keypoints, f1.keypoints, f0.descriptors, f1.descriptors
    wh = f0.image_size

    m = model.hparams.matcher
    ref = LightGlue(features=None, input_dim=d0.shape[-1], descriptor_dim=m["descriptor_dim"],
                    n_layers=m["n_layers"], num_heads=m["num_heads"], depth_confidence=-1,
                    width_confidence=-1)  # fmt: skip
    ref.train()
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-5)
    data = {
        "image0": {"keypoints": kp0.detach(), "descriptors": d0.detach(), "image_size": wh},
        "image1": {"keypoints": kp1.detach(), "descriptors": d1.detach(), "image_size": wh},
    }
    ref_time = 0.0
    for step in range(steps + 1):
        ref_opt.zero_grad()
        t0 = time.perf_counter()
        la = ref(data)["log_assignment"]
        (-la[:, :-1, :-1].diagonal(dim1=1, dim2=2).mean()).backward()
        ref_opt.step()
        if step > 0:
            ref_time += (time.perf_counter() - t0) / steps
    total = sum(stages.values())
    return {
        "coffee_s_per_pair": total / n_pairs,
        "stages_s_per_pair": {k: v / n_pairs for k, v in stages.items()},
        "ref_s_per_pair": ref_time / n_pairs,
        "keypoints": sum(kpts) / len(kpts),
    }


def run_recipe(name: str, data: Path, pairs: int, epochs: int, work: Path) -> dict[str, float]:
    """Train ``+experiment=reference`` with the recipe's overrides; pairs/s of the first and later epochs.

    Pairs/s of an epoch: the pairs of all processes over the slowest process's wall time.
    """
    out = work / name
    overrides = [
        "+experiment=reference", *RECIPES[name],
        f"data.root={data}", f"data.num_pairs.train={pairs}", "data.num_pairs.val=2",
        f"trainer.max_epochs={epochs}", "trainer.max_time=null", "trainer.limit_val_batches=0",
        "trainer.num_sanity_val_steps=0", "+trainer.enable_progress_bar=false",
        "trainer.enable_model_summary=false", "~logger", "callbacks=none", "~callbacks.model_checkpoint",
        "+callbacks.clock._target_=coffee.eval.bench.train.EpochClock", f"+callbacks.clock.out_dir={out}",
        f"hydra.run.dir={out / 'run'}", "auto_resume=false",
    ]  # fmt: skip
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "coffee.train", *overrides], capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"recipe {name!r} failed:\n{(proc.stdout + proc.stderr)[-3000:]}")
    ranks = [json.loads(p.read_text()) for p in sorted(out.glob("rank*.json"))]
    per_epoch = list(zip(*(r["epochs"] for r in ranks)))
    rates = [sum(e["pairs"] for e in ep) / max(e["seconds"] for e in ep) for ep in per_epoch]
    later = rates[1:] or rates
    return {
        "processes": ranks[0]["world_size"],
        "first": rates[0],
        "later": sum(later) / len(later),
        "wall": wall,
    }


def compare_recipes(names: list[str], pairs: int, epochs: int, data: Path | None) -> None:
    """Print pairs/s of each recipe, on the same generated pairs, with the speed-up over the first."""
    if epochs < 2:
        raise SystemExit("--epochs must be >= 2: the first epoch fills the caches")
    work = Path(tempfile.mkdtemp(prefix="coffee-bench-recipes-"))
    data = data or work / "data"
    options = {**REFERENCE_DATA_OPTIONS, "progress": False}
    generate_split(data, "train", pairs, 256, seed=0, workers=2, **options)
    generate_split(data, "val", 2, 256, seed=0, workers=1, **options)
    print(f"training recipes: +experiment=reference on {pairs} pairs at 256 px, {epochs} epochs, "
          f"{os.cpu_count()} CPU cores, no GPU used")  # fmt: skip
    columns = ("procs", 5), ("epoch 1 pairs/s", 16), ("later pairs/s", 14), ("speed-up", 9), ("wall s", 7)
    print(f"{'recipe':>8} " + " ".join(f"{c:>{w}}" for c, w in columns))
    base = None
    for name in names:
        r = run_recipe(name, data, pairs, epochs, work)
        base = base or r["later"]
        print(f"{name:>8} {r['processes']:>5} {r['first']:>16.2f} {r['later']:>14.2f} "
              f"{r['later'] / base:>8.2f}x {r['wall']:>7.0f}")  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m coffee.bench train", description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--batch", type=int, default=2, help="pairs per training step")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per size (after one warm-up)")
    parser.add_argument(
        "--model", choices=sorted(MODELS), default="paper",
        help="layers of the stage timing: the paper's, the reference recipe's or the shipped model's",
    )  # fmt: skip
    parser.add_argument("--keypoints", type=int, nargs="+", default=None,
                        help="max keypoints per size (default: 512 at 256 px, 1024 at 512 px)")  # fmt: skip
    parser.add_argument("--data", type=Path, default=None, help="cache for the generated pairs")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument(
        "--recipes",
        nargs="+",
        choices=sorted(RECIPES),
        default=["before", "after"],
        help="training recipes to time end to end, the first is the baseline",
    )
    parser.add_argument("--no-recipes", action="store_true", help="skip the recipe runs")  # fmt: skip
    parser.add_argument("--pairs", type=int, default=32, help="training pairs of the recipe runs")
    parser.add_argument("--epochs", type=int, default=3, help="epochs of the recipe runs (>= 2)")
    parser.add_argument("--stages", action="store_true", help="also time the stages of one step")
    args = parser.parse_args(argv)
    if not args.no_recipes:
        compare_recipes(args.recipes, args.pairs, args.epochs, args.data)
    if not args.stages:
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    keypoints = args.keypoints or [512 if s <= 256 else 1024 for s in args.sizes]
    if len(keypoints) != len(args.sizes):
        raise SystemExit("--keypoints needs one value per --sizes entry")
    torch.manual_seed(0)
    root = args.data or Path(tempfile.mkdtemp(prefix="coffee-bench-train-"))
    device = "CPU, no GPU used"
    threads = torch.get_num_threads()
    print(f"training throughput: model={args.model}, batch={args.batch}, {threads} threads, {device}")
    print("COFFEE = full training step; LightGlue = kornia's matcher alone, same size and keypoints; "
          "ratio = COFFEE time / LightGlue time")  # fmt: skip
    header = f"{'size':>6} {'kpts':>6} {'COFFEE pairs/s':>15} {'LightGlue pairs/s':>18} {'ratio':>6}  stages"
    print(header)
    for size, k in zip(args.sizes, keypoints):
        batch = _pairs(root, size, args.batch, seed=size)
        r = bench_size(batch, MODELS[args.model](), k, args.steps)
        stages = ", ".join(f"{n} {1e3 * v:.0f} ms" for n, v in r["stages_s_per_pair"].items())
        print(f"{size:>6} {r['keypoints']:>6.0f} {1 / r['coffee_s_per_pair']:>15.2f} "
              f"{1 / r['ref_s_per_pair']:>18.2f} {r['coffee_s_per_pair'] / r['ref_s_per_pair']:>6.2f}  "
              f"{stages} (per pair)")  # fmt: skip
