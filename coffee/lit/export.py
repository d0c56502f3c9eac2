"""Ship a trained model: ``python -m coffee.lit.export CKPT OUT.pt`` (or ``OUT.ckpt``) ``[--meta JSON]``.

A Lightning checkpoint carries the optimiser's moments, the schedulers and the callbacks' states, three
times the size of the network. Inference needs the model's config and weights only:

- ``OUT.pt``: the plain weights file of ``Coffee.save_pretrained`` (``{"format": "coffee-model", "version",
  "config", "state_dict"}``), which ``Coffee.from_pretrained`` loads without Lightning. The source may also
  be a weights file, to ship it with another working scale, keypoint spacing or match rule.
- ``OUT.ckpt``: a slim Lightning checkpoint (weights and hyper-parameters) that
  ``CoffeeModule.load_from_checkpoint`` still rebuilds, e.g. to fine-tune.

``--matcher-from aliked|xfeat`` replaces the matcher by a packaged, pretrained LightGlue (the start of a
fine-tune that keeps what it learned on real image pairs; ``+experiment=shipped`` starts that way).
``--matcher-rank R --calibration ROOT:SPLIT[:N]`` writes the matcher compressed to rank ``R``, fitted on the
first ``N`` (4) pairs of that split (``coffee.matching.compress``; a set other than the one it is judged on).
A JSON of provenance (config, data seed, metrics) is written beside the output when given.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from coffee.geometry.working_frame import WorkingScale
from coffee.matching.compress import compress_model
from coffee.matching.pretrained import pretrained_matcher
from coffee.model import REFERENCE_WORKING_SCALE, CoffeeModel, MatchRule
from coffee.weights import read_weights, save_weights

__all__ = ["export_checkpoint", "export_weights"]

_KEEP = ("state_dict", "hyper_parameters", "pytorch-lightning_version", "epoch", "global_step")
# The packaged, pretrained LightGlues a matcher can start from.
MATCHERS_FROM = ("aliked", "xfeat")


def _load(src: Path) -> dict:
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise ValueError(f"{src} is not a CoffeeModule checkpoint (no state_dict / hyper_parameters)")
    return ckpt


def _write_meta(dst: Path, metadata: dict | None) -> None:
    if metadata is not None:
        dst.with_suffix(".json").write_text(json.dumps(metadata, indent=2, sort_keys=True) + "\n")


def export_checkpoint(src: str | Path, dst: str | Path, metadata: dict | None = None) -> Path:
    """Write ``dst`` with the weights and hyper-parameters of the Lightning checkpoint ``src``.

    Args:
        src: a checkpoint written by ``python -m coffee.train``.
        dst: the slim checkpoint; ``CoffeeModule.load_from_checkpoint(dst)`` rebuilds the model.
        metadata: written as ``dst`` with the suffix ``.json`` when given (provenance of the model).

    Raises:
        ValueError: naming ``src`` if it is not a CoffeeModule checkpoint.
    """
    src, dst = Path(src), Path(dst)
    ckpt = _load(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save({k: ckpt[k] for k in _KEEP if k in ckpt}, tmp)
    tmp.replace(dst)
    _write_meta(dst, metadata)
    return dst


def export_weights(
    src: str | Path,
    dst: str | Path,
    metadata: dict | None = None,
    working_scale: str = "checkpoint",
    working_scale_factor: float = 1.0,
    nms_radius: int | None = None,
    match_rule: Mapping[str, Any] | None = None,
    matcher_from: str | None = None,
    matcher_rank: int | None = None,
    calibration: Sequence[Mapping[str, Any]] | None = None,
) -> Path:
    """Convert the Lightning checkpoint ``src`` into the weights file ``dst`` of ``Coffee.save_pretrained``.

    Args:
        src: a ``CoffeeModule`` checkpoint, or a weights file (to ship it with other settings).
        dst: the weights file (``Coffee.from_pretrained(dst)`` loads it).
        metadata: written as ``dst`` with the suffix ``.json`` when given.
        working_scale: ``"checkpoint"`` (the one the run measured or carried), ``"reference"``
            (``coffee.model.REFERENCE_WORKING_SCALE``, the reference data's) or ``"none"``.
        working_scale_factor: that working scale made this many times finer (``WorkingScale.scaled``);
            the shipped model runs at 2.
        nms_radius: the detector's non-max suppression radius in working-frame pixels instead of the
            checkpoint's; at a working frame ``f`` times finer than the ground truth's pixels, ``f`` keeps
            keypoints as far apart as the 1 px ground truth tells apart.
        match_rule: the :class:`~coffee.model.MatchRule` (its fields) the weights ship with instead of the
            checkpoint's, e.g. the one ``python -m coffee.eval.calibrate match-rule`` ranks first.
        matcher_from: replace the matcher by a packaged, pretrained LightGlue (``coffee.matching.pretrained
            .pretrained_matcher``: ``"aliked"``, 256 wide, or ``"xfeat"``, XFeat's 96-wide LighterGlue),
            its input projection made for this descriptor's width where that differs.
        matcher_rank: compress the matcher to this rank (``coffee.matching.compress.compress_model``; the
            file's config then names the factored maps, and ``Coffee.from_pretrained`` rebuilds them).
        calibration: the pair samples ``matcher_rank`` is fitted on (``coffee.eval.data.load_pairs``).

    Raises:
        ValueError: ``src`` neither a checkpoint nor a weights file (naming it), a bad ``working_scale``,
            a factor without a working scale, or a ``matcher_rank`` without calibration pairs or below 1.
    """
    if matcher_rank is not None and not calibration:
        raise ValueError("matcher_rank needs calibration pairs (--calibration ROOT:SPLIT[:N])")
    choices = {"reference": REFERENCE_WORKING_SCALE.config, "none": None}
    if working_scale != "checkpoint" and working_scale not in choices:
        raise ValueError(f"working_scale must be 'checkpoint', 'reference' or 'none', got {working_scale!r}")
    if matcher_from is not None and matcher_from not in MATCHERS_FROM:
        raise ValueError(f"matcher_from must be one of {MATCHERS_FROM}, got {matcher_from!r}")
    config, state = read_weights(Path(src))
    if working_scale != "checkpoint":
        config["working_scale"] = choices[working_scale]
    if working_scale_factor != 1.0:
        if config.get("working_scale") is None:
            raise ValueError("working_scale_factor needs a working scale (this checkpoint has none)")
        config["working_scale"] = WorkingScale(**config["working_scale"]).scaled(working_scale_factor).config
    if match_rule is not None:
        config["match_rule"] = MatchRule.from_config(dict(match_rule)).config
    if nms_radius is not None:
        config["detector"] = {**config["detector"], "nms_radius": nms_radius}
    model = CoffeeModel.from_config(config)
    model.load_state_dict(state)  # strict: every layer's weights are there, and nothing else
    if matcher_from is not None:
        config["matcher"], glue_state = pretrained_matcher(matcher_from, input_dim=model.matcher.input_dim)
        state = {k: v for k, v in model.state_dict().items() if not k.startswith("matcher.")}
        state.update({f"matcher.{k}": v for k, v in glue_state.items()})
        model = CoffeeModel.from_config(config)
        missing, unexpected = model.load_state_dict(state, strict=False)
        if unexpected or set(missing) != {"matcher.confidence_thresholds"}:  # a derived buffer
            raise ValueError(f"pretrained matcher: missing {missing[:3]}, unexpected {unexpected[:3]}")
    if matcher_rank is not None:
        model = compress_model(model, calibration, matcher_rank)
    out = save_weights(model, dst)
    _write_meta(out, metadata)
    return out


def _match_rule(values: list[str], parser: argparse.ArgumentParser) -> dict[str, Any]:
    min_score, max_matches, min_matches = values
    try:
        return {
            "min_score": float(min_score),
            "max_matches": int(max_matches),
            "min_matches": int(min_matches),
        }
    except ValueError:
        parser.error(f"--match-rule takes a probability and two whole numbers, got {values}")


def _calibration(spec: str, parser: argparse.ArgumentParser) -> list[dict]:
    """The pair samples of ``ROOT:SPLIT[:N]`` (N defaults to 4)."""
    from coffee.eval.data import load_pairs

    parts = spec.rsplit(":", 2)
    if len(parts) == 3 and not parts[2].isdigit():
        parts = [":".join(parts[:2]), parts[2]]
    if len(parts) < 2 or not parts[0] or not parts[1]:
        parser.error(f"--calibration takes ROOT:SPLIT[:N], got {spec!r}")
    n = int(parts[2]) if len(parts) == 3 else 4
    try:
        return load_pairs(parts[0], parts[1], n)
    except (FileNotFoundError, ValueError) as err:
        parser.error(f"--calibration {spec}: {err}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "src", type=Path, help="checkpoint written by python -m coffee.train, or a weights file"
    )
    parser.add_argument("dst", type=Path, help="weights file to write: .pt (plain) or .ckpt (slim Lightning)")
    parser.add_argument("--meta", type=Path, default=None, help="JSON of provenance to write beside it")
    parser.add_argument(
        "--working-scale",
        choices=("checkpoint", "reference", "none"),
        default="checkpoint",
        help=".pt only: the checkpoint's working scale, the reference data's, or none",
    )
    parser.add_argument(
        "--working-scale-factor",
        type=float,
        default=1.0,
        help=".pt only: make that working scale this many times finer (the shipped model: 2)",
    )
    parser.add_argument(
        "--nms-radius",
        type=int,
        default=None,
        help=".pt only: the detector's non-max suppression radius in working-frame px (2 at a 2x frame)",
    )
    parser.add_argument(
        "--match-rule",
        nargs=3,
        metavar=("MIN_SCORE", "MAX_MATCHES", "MIN_MATCHES"),
        default=None,
        help=".pt only: the match rule to ship (python -m coffee.eval.calibrate match-rule ranks them)",
    )
    parser.add_argument(
        "--matcher-from",
        choices=MATCHERS_FROM,
        default=None,
        help=".pt only: a packaged, pretrained LightGlue as the matcher (the start of a fine-tune)",
    )
    parser.add_argument(
        "--matcher-rank",
        type=int,
        default=None,
        help=".pt only: compress the matcher to this rank, fitted on --calibration",
    )
    parser.add_argument(
        "--calibration",
        default=None,
        metavar="ROOT:SPLIT[:N]",
        help="pairs --matcher-rank is fitted on: the first N (4) of a generated split",
    )
    args = parser.parse_args(argv)
    meta = json.loads(args.meta.read_text()) if args.meta else None
    calibration = None
    if args.calibration is not None:
        if args.matcher_rank is None:
            parser.error("--calibration goes with --matcher-rank")
        calibration = _calibration(args.calibration, parser)
    if args.dst.suffix == ".ckpt":
        changes = (args.working_scale != "checkpoint", args.working_scale_factor != 1.0)
        options = (args.nms_radius, args.match_rule, args.matcher_from, args.matcher_rank)
        if any(changes) or any(o is not None for o in options):
            parser.error(
                "--working-scale, --working-scale-factor, --nms-radius, --match-rule, --matcher-from and "
                "--matcher-rank write a .pt weights file"
            )
        out = export_checkpoint(args.src, args.dst, meta)
    else:
        rule = None if args.match_rule is None else _match_rule(args.match_rule, parser)
        try:
            out = export_weights(
                args.src, args.dst, meta, working_scale=args.working_scale,
                working_scale_factor=args.working_scale_factor, nms_radius=args.nms_radius,
                match_rule=rule, matcher_from=args.matcher_from, matcher_rank=args.matcher_rank,
                calibration=calibration,
            )  # fmt: skip
        except ValueError as err:
            parser.error(str(err))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
