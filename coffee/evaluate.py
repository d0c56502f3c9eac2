"""``python -m coffee.evaluate [checkpoint=PATH] [split=test|benchmark] [methods=[coffee,sift]] [key=value]``.

Evaluates COFFEE and the baselines on the same pairs (``conf/evaluate.yaml``, one ``conf/methods/*.yaml``
target per method; the logic lives in :mod:`coffee.eval.evaluate`). ``evaluate_from_config(cfg)`` is the
same job without the command line.
"""

from __future__ import annotations

import hashlib
import platform
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from coffee.config import config_dir
from coffee.eval.baselines import FeatureMethod, tune_ratio
from coffee.eval.data import PairSubset, open_split
from coffee.eval.evaluate import run_evaluation, write_outputs

__all__ = ["build_methods", "evaluate_from_config", "main"]


def _split(root: Path, split: str, cfg: DictConfig, num_pairs: int):
    """The AsteroidPairs of a split, generated first when allowed and missing."""
    g = cfg.data.generate
    recipe = OmegaConf.to_container(g, resolve=True) if cfg.data.generate_if_missing else None
    return open_split(root, split, num_pairs, recipe)


def build_methods(cfg: DictConfig) -> list[FeatureMethod]:
    """The configured methods (``cfg.methods``: one ``_target_`` node per method), in their order.

    A learned baseline whose package or weights are missing is built ``unavailable`` (with the install
    command); COFFEE, or a method that is misconfigured, raises.
    """
    return [instantiate(node, _convert_="all") for node in cfg.methods.values()]


def evaluate_from_config(cfg: DictConfig) -> dict[str, Any]:
    """Tune, evaluate and write every output; returns the results dict (also in ``out_dir/results.json``)."""
    root = Path(str(cfg.data.root))
    g = cfg.data.generate
    test = PairSubset(_split(root, str(cfg.split), cfg, int(g.num_pairs)), cfg.data.num_pairs)
    methods = build_methods(cfg)
    tuning: dict[str, Any] = {}
    tuning_note = None
    val_split = str(cfg.data.val_split)
    tune = cfg.tune.enabled and any(m.tunable and not m.unavailable for m in methods)
    if tune and not (root / val_split / "manifest.json").is_file() and not cfg.data.generate_if_missing:
        # A test split from elsewhere (another renderer, real frames) need not come with a validation
        # split: the baselines then run at the configured ratio, and the report says so.
        tuning_note = (
            f"no {val_split!r} split under {root} to tune the Lowe ratios on: each is ratio={cfg.ratio}"
        )
        print(f"note: {tuning_note}")
        tune = False
    if tune:
        val = PairSubset(_split(root, val_split, cfg, int(g.val_pairs)), cfg.tune.val_pairs)
        val_pairs = list(val)
        for m in methods:
            if m.tunable and not m.unavailable:
                res = tune_ratio(
                    m, val_pairs, ratios=list(cfg.tune.ratios), objective=str(cfg.tune.objective)
                )
                tuning[m.name] = {"ratio": res.ratio, "objective": res.objective, "values": res.values}
    meta = {
        "split": str(cfg.split),
        "num_pairs": len(test),
        # Which pairs: runs of the same split combine only when these agree; a regenerated split under the
        # same root changes the manifest.
        "data_root": str(root.resolve()),
        "manifest_sha256": hashlib.sha256((root / str(cfg.split) / "manifest.json").read_bytes()).hexdigest(),
        "checkpoint": cfg.checkpoint,
        "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads, device {cfg.device}",
        "tuning": tuning,
    }
    if tuning_note is not None:
        meta["tuning_note"] = tuning_note
    coffee = next((m for m in methods if m.name == "COFFEE"), None)
    if coffee is not None:
        model = coffee.coffee.model
        meta["checkpoint"] = f"{coffee.checkpoint or 'the shipped reference'} ({model.match_rule})"
        meta["coffee_config"] = model.config
        if coffee.random_weights:
            meta["weights_note"] = (
                "COFFEE ran with RANDOM weights (no checkpoint): its accuracy means nothing"
            )
    results, records = run_evaluation(
        methods,
        test,
        ks=list(cfg.ks),
        pose_ks=list(cfg.pose_ks),
        pixel_counts=list(cfg.pixel_counts),
        pose_method=str(cfg.pose.method),
        pose_threshold=float(cfg.pose.threshold_px),
        pose_refine=bool(cfg.pose.refine),
        pose_trials=int(cfg.pose.trials),
        gt_threshold=float(cfg.gt_threshold),
        example_pair=int(cfg.example_pair),
        progress=bool(cfg.progress),
        meta=meta,
    )
    written = write_outputs(results, records, str(cfg.out_dir))
    print((Path(str(cfg.out_dir)) / "results.md").read_text())
    print("wrote", ", ".join(str(p) for p in written))
    return results


@hydra.main(config_path=config_dir(), config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    evaluate_from_config(cfg)


if __name__ == "__main__":
    main()
