"""Ship a trained model: ``python -m coffee.lit.export CKPT OUT.pt`` (or ``OUT.ckpt``) ``[--meta JSON]``.

The first reference model converts with ``python -m coffee.lit.export coffee/weights/coffee-reference-v1.ckpt
v1.pt --working-scale reference`` (it predates the measured working scale); the shipped model started
from it with ``--matcher-from aliked`` (conf/experiment/lightglue.yaml).

A Lightning checkpoint carries the optimiser's moments, the schedulers and the callbacks' states, three
times the size of the network. Inference needs the model's config and weights only:

- ``OUT.pt``: the plain weights file of ``Coffee.save_pretrained`` (``{"format": "coffee-model", "version",
  "config", "state_dict"}``), which ``Coffee.from_pretrained`` loads without Lightning. Checkpoints of the
  earlier layout (layers at the top level, no match rule or working scale) convert too: the current
  defaults fill in what they lack.
- ``OUT.ckpt``: a slim Lightning checkpoint (weights and hyper-parameters) that
  ``CoffeeModule.load_from_checkpoint`` still rebuilds, e.g. to fine-tune.

A JSON of provenance (config, data seed, metrics) is written beside the output when given.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = ["export_checkpoint", "export_weights"]

_KEEP = ("state_dict", "hyper_parameters", "pytorch-lightning_version", "epoch", "global_step")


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
    add_patches: tuple[int, float] | None = None,
    support: str | None = None,
    matcher: tuple[str, int | None] | None = None,
    working_scale_factor: float = 1.0,
    match_rule: Mapping[str, Any] | None = None,
    nms_radius: int | None = None,
    matcher_layers: int | None = None,
    position_frame: str | None = None,
) -> Path:
    """Convert the Lightning checkpoint ``src`` into the weights file ``dst`` of ``Coffee.save_pretrained``.

    Args:
        src: a ``CoffeeModule`` checkpoint, of the current or the earlier key layout, or a weights file
            (to ship it changed: another rule, scale or keypoint spacing).
        dst: the weights file (``Coffee.from_pretrained(dst)`` loads it).
        metadata: written as ``dst`` with the suffix ``.json`` when given.
        working_scale: ``"checkpoint"`` (the one the run measured; none for a checkpoint of the earlier
            layout), ``"reference"`` (``coffee.model.REFERENCE_WORKING_SCALE``, the reference data's: for
            models trained on it before the scale was measured in training) or ``"none"``.
        add_patches: ``(size, spacing)`` grows a shadow-size descriptor to read oriented image patches
            too (``SparseResNetDescriptor.with_patches``: the same descriptors until fine-tuning moves them),
            the start of the reference model's patch fine-tuning.
        support: the descriptor's support (``"keypoints"`` or ``"edges"``, see ``SparseResNetDescriptor``);
            None keeps the checkpoint's. The weights are the same either way: edge support gives the same
            net more sites to convolve over, the start of a fine-tune on the paper's sparse representation.
        matcher: ``(features, n_layers)`` replaces the matcher by the first ``n_layers`` (None: all) of a
            packaged, pretrained LightGlue (``coffee.eval.learned.pretrained_matcher``: ``"aliked"`` or
            ``"disk"``, 256 wide, or ``"xfeat"``, XFeat's 96-wide LighterGlue); an input projection for
            another descriptor width is made by ``adapt_input_projection``. The start of a fine-tune that
            keeps what LightGlue learned about matching from a large corpus of real image pairs.
        working_scale_factor: the chosen working scale made this many times finer
            (``WorkingScale.scaled``); the shipped model runs at 2, chosen on the validation split.
        match_rule: the :class:`~coffee.model.MatchRule` (its fields) the weights ship with instead of the
            checkpoint's, e.g. the one ``python -m coffee.eval.calibrate match-rule`` ranks first.
        nms_radius: the detector's non-max suppression radius in working-frame pixels instead of the
            checkpoint's; at a working frame ``f`` times finer than the ground truth's pixels, ``f`` keeps
            keypoints as far apart as the 1 px ground truth tells apart.
        matcher_layers: keep the first this many layers of the checkpoint's own matcher, with their heads
            (:func:`~coffee.matching.glue.first_layers_state_dict`): a shallower, faster matcher as it
            stands, or the start of a fine-tune of one. Not with ``matcher``.
        position_frame: where the matcher reads the keypoints (``"image"`` or ``"light"``, see
            ``coffee.matching.CoffeeGlue``) instead of the checkpoint's: the start of a fine-tune in the
            light's frame (the weights are the same; what they see moves).

    Raises:
        ValueError: ``src`` neither a checkpoint nor a weights file (naming it), or a bad ``working_scale``.
    """
    from coffee.geometry.working_frame import WorkingScale
    from coffee.model import (
        REFERENCE_WORKING_SCALE,
        CoffeeModel,
        MatchRule,
        read_weights,
        save_weights,
    )

    choices = {"reference": REFERENCE_WORKING_SCALE.config, "none": None}
    if working_scale != "checkpoint" and working_scale not in choices:
        raise ValueError(f"working_scale must be 'checkpoint', 'reference' or 'none', got {working_scale!r}")
    src = Path(src)
    config, state = read_weights(src)
    if working_scale != "checkpoint":
        config["working_scale"] = choices[working_scale]
    if working_scale_factor != 1.0:
        if config.get("working_scale") is None:
            raise ValueError("working_scale_factor needs a working scale (this checkpoint has none)")
        config["working_scale"] = WorkingScale(**config["working_scale"]).scaled(working_scale_factor).config
    if support is not None:
        config["descriptor"] = {**config["descriptor"], "support": support}
    if match_rule is not None:
        config["match_rule"] = MatchRule.from_config(dict(match_rule)).config
    if nms_radius is not None:
        config["detector"] = {**config["detector"], "nms_radius": nms_radius}
    if position_frame is not None:
        config["matcher"] = {**config["matcher"], "position_frame": position_frame}
    if matcher_layers is not None:
        from coffee.matching.glue import first_layers_state_dict

        if matcher is not None:
            raise ValueError("matcher_layers cuts the checkpoint's own matcher; matcher= replaces it")
        if not 1 <= matcher_layers <= int(config["matcher"].get("n_layers", 9)):
            raise ValueError(f"matcher_layers must be in 1 ... the matcher's depth, got {matcher_layers}")
        config["matcher"] = {**config["matcher"], "n_layers": int(matcher_layers)}
        state = first_layers_state_dict(state, int(matcher_layers), prefix="matcher.")
    model = CoffeeModel.from_config(config)
    if matcher_layers is None:
        model.load_state_dict(state)  # strict: every layer's weights are there, and nothing else
    else:
        missing, unexpected = model.load_state_dict(state, strict=False)
        if unexpected or set(missing) != {"matcher.confidence_thresholds"}:  # a derived buffer
            raise ValueError(f"matcher_layers: missing {missing[:3]}, unexpected {unexpected[:3]}")
    if add_patches is not None:
        size, spacing = int(add_patches[0]), float(add_patches[1])
        grown = model.descriptor.with_patches(size, spacing)
        config["descriptor"] = {**config["descriptor"], "patch_size": size, "patch_spacing": spacing}
        model = CoffeeModel.from_config(config)
        state.update({f"descriptor.{k}": v for k, v in grown.state_dict().items()})
        model.load_state_dict(state)  # strict again: only the stem's shape changed
    if matcher is not None:
        from coffee.eval.learned import pretrained_matcher

        # Its input projection made to take the width this descriptor gives, where that differs.
        glue, glue_state = pretrained_matcher(*matcher, input_dim=model.matcher.input_dim)
        # A position frame asked for holds for the new matcher too.
        config["matcher"] = {**glue, **{k: v for k, v in config["matcher"].items() if k == "position_frame"}}
        state = {k: v for k, v in model.state_dict().items() if not k.startswith("matcher.")}
        state.update({f"matcher.{k}": v for k, v in glue_state.items()})
        model = CoffeeModel.from_config(config)
        missing, unexpected = model.load_state_dict(state, strict=False)
        if unexpected or set(missing) != {"matcher.confidence_thresholds"}:  # a derived buffer
            raise ValueError(f"pretrained matcher: missing {missing[:3]}, unexpected {unexpected[:3]}")
    out = save_weights(model, dst)
    _write_meta(out, metadata)
    return out


def main(argv: list[str] | None = None) -> None:
    from coffee.matching.glue import POSITION_FRAMES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="checkpoint written by python -m coffee.train")
    parser.add_argument("dst", type=Path, help="weights file to write: .pt (plain) or .ckpt (slim Lightning)")
    parser.add_argument("--meta", type=Path, default=None, help="JSON of provenance to write beside it")
    parser.add_argument(
        "--working-scale",
        choices=("checkpoint", "reference", "none"),
        default="checkpoint",
        help=".pt only: the run's measured working scale, the reference data's, or none",
    )
    parser.add_argument(
        "--working-scale-factor",
        type=float,
        default=1.0,
        help=".pt only: make that working scale this many times finer (the shipped model: 2)",
    )
    parser.add_argument(
        "--add-patches",
        nargs=2,
        metavar=("SIZE", "SPACING"),
        default=None,
        help=".pt only: grow the descriptor to read SIZE x SIZE oriented patches, SPACING px apart",
    )
    parser.add_argument(
        "--support",
        choices=("keypoints", "edges"),
        default=None,
        help=".pt only: the descriptor's support (default: the checkpoint's)",
    )
    parser.add_argument(
        "--matcher-from",
        nargs="+",
        metavar=("FEATURES", "N_LAYERS"),
        default=None,
        help=".pt only: a packaged LightGlue as the matcher (aliked, disk, xfeat), its first N_LAYERS layers",
    )
    parser.add_argument(
        "--match-rule",
        nargs=3,
        metavar=("MIN_SCORE", "MAX_MATCHES", "MIN_MATCHES"),
        default=None,
        help=".pt only: the match rule to ship (python -m coffee.eval.calibrate match-rule ranks them)",
    )
    parser.add_argument(
        "--matcher-layers",
        type=int,
        default=None,
        help=".pt only: keep the first N layers of the checkpoint's matcher (with their heads)",
    )
    parser.add_argument(
        "--nms-radius",
        type=int,
        default=None,
        help=".pt only: the detector's non-max suppression radius in working-frame px (2 at a 2x frame)",
    )
    parser.add_argument(
        "--position-frame",
        choices=POSITION_FRAMES,
        default=None,
        help=".pt only: where the matcher reads the keypoints (light: turned so the light travels along +x)",
    )
    args = parser.parse_args(argv)
    matcher = None
    if args.matcher_from is not None:
        if len(args.matcher_from) > 2:
            parser.error("--matcher-from takes FEATURES [N_LAYERS]")
        layers = int(args.matcher_from[1]) if len(args.matcher_from) == 2 else None
        matcher = (args.matcher_from[0], layers)
    meta = json.loads(args.meta.read_text()) if args.meta else None
    if args.dst.suffix == ".ckpt":
        grows = (args.add_patches, args.support, matcher, args.match_rule)
        cuts = (args.nms_radius, args.matcher_layers, args.position_frame)
        if any(grows) or args.working_scale_factor != 1.0 or any(c is not None for c in cuts):
            parser.error(
                "--add-patches, --support, --matcher-from, --working-scale-factor, --match-rule, "
                "--nms-radius, --matcher-layers and --position-frame write a .pt weights file"
            )
        out = export_checkpoint(args.src, args.dst, meta)
    else:
        patches = None if args.add_patches is None else (int(args.add_patches[0]), float(args.add_patches[1]))
        grow = {"add_patches": patches, "support": args.support, "matcher": matcher}
        scale = {"working_scale": args.working_scale, "working_scale_factor": args.working_scale_factor}
        rule = None
        if args.match_rule is not None:
            min_score, max_matches, min_matches = args.match_rule
            try:
                rule = {
                    "min_score": float(min_score),
                    "max_matches": int(max_matches),
                    "min_matches": int(min_matches),
                }
            except ValueError:
                parser.error(f"--match-rule takes a probability and two whole numbers, got {args.match_rule}")
        try:
            out = export_weights(
                args.src, args.dst, meta, **scale, **grow, match_rule=rule, nms_radius=args.nms_radius,
                matcher_layers=args.matcher_layers, position_frame=args.position_frame,
            )  # fmt: skip
        except ValueError as err:
            parser.error(str(err))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
