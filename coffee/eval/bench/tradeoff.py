"""``python -m coffee.bench tradeoff SETS...``: the speed-accuracy chart, every method in one run.

For each method, two numbers from the same run:

- **speed**: ms a frame of the tracking step (describe a new frame, match it with the previous one, solve
  the pose) on pairs rendered at ``--size`` (512 px) with ``--threads`` (1) threads, the methods taking
  turns over ``--repeats`` rounds, as ``python -m coffee.bench pipeline`` times them;
- **accuracy**: on the validation sets (``ROOT:SPLIT``, pooled), the share of pairs with a pose within
  5 degrees and the median rotation error (a pair without a pose counts as the identity, as in
  ``python -m coffee.evaluate``). COFFEE runs ``Coffee.relative_pose`` (its match rule, refiner and
  not-determined rule); the others their matches into MAGSAC five-point (``run_baseline``).

The methods: every shipped COFFEE variant (the reference and the fast model, each under PyTorch and ONNX
Runtime), OpenCV's SIFT, ORB and AKAZE, and DISK+LightGlue, ALIKED+LightGlue and XFeat+LighterGlue
(``--no-learned`` leaves those out). ``--plot`` draws the chart, ``--json`` writes every number.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from coffee.eval.baselines import build_method
from coffee.eval.bench.pipeline import bench_coffee, bench_method, bench_opencv
from coffee.eval.data import load_pairs, render_pairs
from coffee.eval.pose_runs import MethodRun, run_baseline, run_coffee
from coffee.eval.timing import run_rounds, set_threads
from coffee.hardware import cpu_multiplies_bfloat16, cpu_multiplies_int8
from coffee.pipeline import Coffee

__all__ = ["COFFEE_VARIANTS", "TradeoffRow", "default_variants", "main", "plot_speed_accuracy"]

# name -> (weights, runtime): the shipped variants. The int8 and bf16 ones are in the default set where the
# CPU has the instructions that make them pay (elsewhere they are slower than float32).
COFFEE_VARIANTS = {
    "COFFEE": ("reference", "torch"),
    "COFFEE onnx": ("reference", "onnx"),
    "COFFEE int8": ("reference", "int8"),
    "COFFEE bf16": ("reference", "bf16"),
    "COFFEE fast": ("fast", "torch"),
    "COFFEE fast onnx": ("fast", "onnx"),
    "COFFEE fast int8": ("fast", "int8"),
    "COFFEE fast bf16": ("fast", "bf16"),
}
GOOD_DEG = 5.0


def default_variants() -> list[str]:
    """The COFFEE variants a run has by default on this CPU."""
    pays = {"int8": cpu_multiplies_int8(), "bf16": cpu_multiplies_bfloat16()}
    return [name for name, (_, runtime) in COFFEE_VARIANTS.items() if pays.get(runtime, True)]


@dataclass
class TradeoffRow:
    """One method's point on the chart."""

    name: str
    family: str  # "COFFEE", "classical" or "learned"
    ms_per_frame: float
    pairs: int
    good_rate: float  # pose within GOOD_DEG
    median_deg: float
    no_pose_rate: float
    wrong_rate: float  # found and more than 10 degrees off

    @classmethod
    def of(cls, name: str, family: str, ms: float, run: MethodRun) -> TradeoffRow:
        e, ok = np.asarray(run.rotation_error_deg), np.asarray(run.ok, bool)
        return cls(
            name,
            family,
            float(ms),
            len(e),
            float((ok & (e < GOOD_DEG)).mean()),
            float(np.median(e)),
            float((~ok).mean()),
            float((ok & (e > 10)).mean()),
        )


def plot_speed_accuracy(rows: list[TradeoffRow], path: Path, title: str) -> Path:
    """Share within 5 degrees and median error against ms a frame (log), a point and a name per method."""
    from coffee.eval.plots import _pyplot, _save

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.4))
    colours = {"COFFEE": "tab:red", "classical": "tab:blue", "learned": "tab:green"}
    good = f"pairs with a pose within {GOOD_DEG:g} deg (%)"
    panels = (("good_rate", good), ("median_deg", "median error (deg)"))
    for ax, (key, label) in zip(axes, panels):
        for k, row in enumerate(rows):
            x, y = row.ms_per_frame, 100 * row.good_rate if key == "good_rate" else row.median_deg
            ax.scatter([x], [y], s=40, color=colours[row.family], edgecolors="black", zorder=3)
            # Alternately above and below: the variants of one model lie close together.
            offset = (5, 4 if k % 2 else -10)
            ax.annotate(row.name, (x, y), textcoords="offset points", xytext=offset, fontsize=7)
        ax.set(xscale="log", xlabel="ms a frame (one thread, 512 px)", ylabel=label)
        ax.grid(True, which="both", alpha=0.3)
    for family, colour in colours.items():
        axes[0].scatter([], [], color=colour, edgecolors="black", label=family)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=8)
    return _save(fig, path)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m coffee.bench tradeoff", description=__doc__.splitlines()[0])
    p.add_argument("sets", nargs="+", help="validation sets ROOT:SPLIT, pooled")
    p.add_argument("--pairs", type=int, default=None, help="first N pairs of each set (default: all)")
    p.add_argument("--size", type=int, default=512, help="side of the pairs rendered for the timing")
    p.add_argument("--time-pairs", type=int, default=4, help="pairs timed")
    p.add_argument("--repeats", type=int, default=2, help="timing rounds")
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads, the same for all")
    p.add_argument("--methods", default="sift,orb,akaze", help="OpenCV pipelines")
    p.add_argument("--learned", default="disk,aliked,xfeat", help="learned pipelines")
    p.add_argument("--no-learned", action="store_true", help="leave the learned pipelines out")
    p.add_argument(
        "--coffee",
        default=None,
        help="COFFEE variants, comma-separated (names above; default: all that suit this CPU)",
    )
    p.add_argument("--plot", type=Path, default=None, help="write the chart here (.png)")
    p.add_argument("--json", type=Path, default=None, help="write every number here")
    return p


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    variants = (
        default_variants()
        if args.coffee is None
        else [v.strip() for v in args.coffee.split(",") if v.strip()]
    )
    unknown = [v for v in variants if v not in COFFEE_VARIANTS]
    if unknown:
        raise SystemExit(f"unknown COFFEE variants {unknown}; choose from {list(COFFEE_VARIANTS)}")
    classical = [m.strip() for m in args.methods.split(",") if m.strip()]
    learned = [] if args.no_learned else [m.strip() for m in args.learned.split(",") if m.strip()]
    set_threads(args.threads)
    samples = []
    for spec in args.sets:
        root, _, split = spec.rpartition(":")
        if not root:
            raise SystemExit(f"a set is ROOT:SPLIT, got {spec!r}")
        samples += load_pairs(root, split, args.pairs)
    frames = render_pairs(None, "test", args.time_pairs, args.size)
    cpu = torch.device("cpu")
    print(
        f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, {args.threads} "
        f"thread(s), no GPU used; accuracy on {len(samples)} pairs of {', '.join(args.sets)}; speed on "
        f"{len(frames)} pairs of {args.size} px, {args.repeats} rounds",
        flush=True,
    )
    methods = {name: build_method(name, max_keypoints=2048) for name in learned}
    for name, method in list(methods.items()):
        if method.unavailable:
            print(f"{method.name}: {method.unavailable}")
            del methods[name]
    # Speed: every method in the same rounds.
    benches = [
        lambda v=v: bench_coffee(frames, cpu, COFFEE_VARIANTS[v][0], name=v, runtime=COFFEE_VARIANTS[v][1])
        for v in variants
    ]
    benches += [lambda m=m: bench_opencv(m, frames) for m in classical]
    benches += [lambda m=m: bench_method(m, frames) for m in methods.values()]
    records = run_rounds(benches, args.repeats)
    ms = [r.frame_ms for r in records]
    # Accuracy: each method once over the pooled sets.
    rows: list[TradeoffRow] = []
    names = [*variants, *classical, *methods]
    families = ["COFFEE"] * len(variants) + ["classical"] * len(classical) + ["learned"] * len(methods)
    for k, (name, family) in enumerate(zip(names, families)):
        print(f"accuracy: {name} ({k + 1} of {len(names)})", flush=True)
        if family == "COFFEE":
            weights, runtime = COFFEE_VARIANTS[name]
            run = run_coffee(Coffee.from_pretrained(weights, runtime=runtime), samples)
        else:
            run = run_baseline(samples, methods.get(name, name))
        rows.append(TradeoffRow.of(records[k].name if family != "COFFEE" else name, family, ms[k], run))
    sift = next((r.ms_per_frame for r in rows if r.name == "SIFT"), float("nan"))
    print(f"\n{'method':<26} {'ms/frame':>9} {'fps vs SIFT':>11} {'within 5 deg':>12} {'median deg':>10} "
          f"{'no pose':>8} {'wrong':>6}")  # fmt: skip
    for r in rows:
        rates = f"{100 * r.good_rate:>11.1f}% {r.median_deg:>10.3f} {100 * r.no_pose_rate:>7.1f}%"
        speed = f"{r.ms_per_frame:>9.1f} {sift / r.ms_per_frame:>10.2f}x"
        print(f"{r.name:<26} {speed} {rates} {100 * r.wrong_rate:>5.1f}%")
    title = (
        f"{len(samples)} validation pairs ({len(args.sets)} sets); ms a frame on {platform.machine()}, "
        f"{args.threads} thread(s), {args.size} px"
    )
    if args.plot is not None:
        print(f"wrote {plot_speed_accuracy(rows, args.plot, title)}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        blob = {"sets": args.sets, "pairs": len(samples), "title": title, "rows": [r.__dict__ for r in rows]}
        args.json.write_text(json.dumps(blob, indent=1) + "\n")
        print(f"wrote {args.json}")
