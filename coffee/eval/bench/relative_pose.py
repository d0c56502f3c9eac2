"""``python -m coffee.bench relative_pose --data ROOT [--split test]``: the user's pose on a split on disk.

What ``Coffee.from_pretrained(--checkpoint).relative_pose(image0, image1, K, sun0, sun1)`` gives on every pair
of a generated split (e.g. the reference test split, ``data/reference test``), beside OpenCV SIFT + MAGSAC
on the same pairs: the same per-method runs, table and rules as ``python -m coffee.bench cameras``
(:mod:`coffee.eval.pose_runs`; no pose counts as the identity in the mean and median, "ok med" over the
pairs with a pose). ``--compare-working-scale`` adds COFFEE with its working
scale off (frames as they come), to show what the resampling does on this split (with ``--ceiling``, also the
ceiling below at the frames' own resolution). ``--oracle 1 3`` adds the pose from only those of COFFEE's
selected matches that the ground truth (depth and pose) puts within 1 px, or 3 px, of the working frame
from their partner: what a perfect rejection of its wrong matches would give, the bound on what a better
match rule alone could reach with these keypoints. ``--ceiling`` adds the pose from every pair of COFFEE's
keypoints that the ground truth matches (``ground_truth_matches`` within 1 px of the working frame, as in
training): what a perfect matcher would give with this detector, the bound on what training the
descriptor and matcher can reach, and where the matcher ranks the true partners.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coffee.eval.bench.cameras import Camera, format_table
from coffee.eval.data import load_pairs
from coffee.eval.pose_runs import (
    MethodRun,
    add_pose_refine_argument,
    pose_refine_note,
    run_baseline,
    run_coffee,
    run_coffee_ceiling,
    run_coffee_oracle,
)
from coffee.eval.timing import set_threads
from coffee.pipeline import Coffee

__all__ = ["main", "split_camera"]


def split_camera(root: str | Path, split: str) -> Camera:
    """The camera a generated split was rendered with (from its manifest)."""
    manifest = json.loads((Path(root) / split / "manifest.json").read_text())
    options = manifest.get("options", {})
    return Camera(
        int(max(manifest["image_size"])), float(options["fov_deg"]), int(options.get("bit_depth", 8))
    )


def _ceiling_line(run: MethodRun, ranks: np.ndarray, where: str = "") -> str:
    n = run.summary()["mean_matches"]
    top = (
        ", ".join(f"{100 * (ranks < k).mean():.0f} % in its top {k}" for k in (1, 3, 10))
        if len(ranks)
        else ""
    )
    return _bound_line(run, f"(a perfect matcher){where}: {n:.1f} a pair (true partner {top})")


def _bound_line(run: MethodRun, what: str) -> str:
    s = run.summary()
    return (
        f"{run.method} {what}; ok {100 * s['ok_rate']:.0f} %, <5deg {100 * s['good_rate']:.0f} %, "
        f"mean {s['mean_deg']:.2f}, median {s['median_deg']:.2f} deg"
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m coffee.bench relative_pose", description=__doc__.splitlines()[0]
    )
    p.add_argument("--data", required=True, help="root of generated splits (python -m coffee.data.generate)")
    p.add_argument("--split", default="test")
    p.add_argument("--pairs", type=int, default=None, help="first N pairs (default: all)")
    p.add_argument(
        "--checkpoint", default=None, help="COFFEE weights, .pt or .ckpt (default: the shipped one)"
    )
    p.add_argument("--pose-k", type=int, default=2000, help="SIFT: best matches given to MAGSAC")
    p.add_argument(
        "--compare-working-scale", action="store_true", help="also COFFEE without its working scale"
    )
    p.add_argument(
        "--oracle",
        type=float,
        nargs="*",
        default=[],
        metavar="PX",
        help="also COFFEE's pose from only its matches within PX of the truth (e.g. --oracle 1 3)",
    )
    p.add_argument(
        "--ceiling",
        action="store_true",
        help="also the pose from the ground truth's matches between COFFEE's keypoints (a perfect matcher)",
    )
    add_pose_refine_argument(p)
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads (0: leave as they are)")
    p.add_argument("--json", default=None, help="also write every per-pair number here")
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run, print the table, and return the numbers (also written with ``--json``)."""
    import cv2

    args = _parser().parse_args(argv)
    set_threads(args.threads)
    samples = load_pairs(args.data, args.split, args.pairs)
    camera = split_camera(args.data, args.split)
    coffee = Coffee.from_pretrained(args.checkpoint)
    rule = coffee.model.match_rule
    sift = run_baseline(samples, "sift", args.pose_k, refine=args.pose_refine)
    runs = {"COFFEE": run_coffee(coffee, samples), "SIFT": sift}
    print(
        f"relative_pose benchmark: {len(samples)} pairs of {args.data}/{args.split}, COFFEE weights: "
        f"{args.checkpoint or 'the shipped reference'} ({rule}); "
        f"{platform.machine()}, {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, "
        f"cv2 threads {cv2.getNumThreads()}" + pose_refine_note(coffee.pose_refine, args.pose_refine)
    )
    print(format_table([(camera, runs["COFFEE"], runs["SIFT"])]))
    selected = runs["COFFEE"].summary()["mean_matches"]
    for px in args.oracle:
        run = runs[f"COFFEE, matches within {px:g} px"] = run_coffee_oracle(coffee, samples, px)
        kept = run.summary()["mean_matches"]
        print(_bound_line(run, f"only (oracle): {kept:.1f} a pair kept of {selected:.1f}"))
    if args.ceiling:
        run, ranks = run_coffee_ceiling(coffee, samples)
        runs["COFFEE's keypoints, ground-truth matches"] = run
        print(_ceiling_line(run, ranks))
    if args.compare_working_scale:
        working, coffee.model.working = coffee.model.working, None
        run = runs["COFFEE, no working scale"] = run_coffee(coffee, samples)
        print(_bound_line(run, "without its working scale (frames as they come)"))
        if args.ceiling:
            run, ranks = run_coffee_ceiling(coffee, samples)
            runs["COFFEE's keypoints, ground-truth matches, no working scale"] = run
            print(_ceiling_line(run, ranks, ", frames as they come"))
        coffee.model.working = working
    result = {
        "args": vars(args),
        "camera": {"name": camera.name, "focal_px": camera.focal_px},
        **{name: {**run.summary(), "reasons": dict(run.reasons), "ok": run.ok,
                  "rotation_error_deg": run.rotation_error_deg} for name, run in runs.items()},
    }  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
