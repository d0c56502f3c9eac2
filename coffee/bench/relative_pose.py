"""``python -m coffee.bench relative_pose --data ROOT [--split test]``: the user's pose on a split on disk.

What ``Coffee.from_pretrained(--checkpoint).relative_pose(image0, image1, K, sun0, sun1)`` gives on every pair
of a generated split (e.g. the reference test split, ``data/reference test``), beside OpenCV SIFT + MAGSAC
on the same pairs: the same per-method runs, table and rules as ``python -m coffee.bench cameras``
(``coffee.bench.cameras.run_coffee`` / ``run_baseline``; no pose counts as the identity in the mean and
median, "ok med" over the pairs with a pose). ``--compare-working-scale`` adds COFFEE with its working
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

from coffee.bench import add_pose_refine_argument, pose_refine_note, set_threads

__all__ = ["main", "run_coffee_ceiling", "run_coffee_oracle", "split_camera"]


def split_camera(root: str | Path, split: str):
    """The ``coffee.bench.cameras.Camera`` a generated split was rendered with (from its manifest)."""
    from coffee.bench.cameras import Camera

    manifest = json.loads((Path(root) / split / "manifest.json").read_text())
    options = manifest.get("options", {})
    return Camera(
        int(max(manifest["image_size"])), float(options["fov_deg"]), int(options.get("bit_depth", 8))
    )


def _features(model, s: dict) -> tuple:
    """Both frames of a sample through ``Coffee.extract``, and their intrinsics (numpy)."""
    from coffee.bench.cameras import _frames

    im0, im1, K0, K1, _, sun0, sun1 = _frames(s)
    return model.extract(im0, K0, sun0), model.extract(im1, K1, sun1), K0, K1


def _truth(model, s: dict, f0, f1, k0, k1):
    """``ground_truth_matches`` of keypoints ``k0`` / ``k1`` (caller's pixels, numpy) of a sample's frames,
    within 1 px of the working frame (as in training)."""
    import torch

    from coffee.matching import ground_truth_matches

    with torch.no_grad():
        return ground_truth_matches(
            *(torch.from_numpy(k)[None] for k in (k0, k1)),
            *(s[k][None].double() for k in ("depth0", "depth1", "K0", "K1", "T_0to1")),
            threshold=model.pose_threshold(f0, f1, 1.0),
        )


def run_coffee_oracle(model, samples, threshold_px: float, frame_pixels: bool = False):
    """COFFEE's selected matches, only those within ``threshold_px`` of the truth, into its pose solver.

    ``threshold_px`` is in pixels of the model's working frame (the caller's when it has none), or with
    ``frame_pixels`` in the frames' own pixels (as ``coffee.bench.cameras.run_baseline``'s ``oracle_px``,
    to set the two side by side).

    The same extraction, match rule, refinement and solver as ``Coffee.relative_pose``; the reprojection
    of each match's frame-0 keypoint into frame 1 (``ground_truth_matches``: depth, K and the true pose)
    against its frame-1 position as the solver gets it (``Coffee.match_points``) decides which of the
    matches are kept. Returns a ``coffee.bench.cameras.MethodRun`` whose match count is the
    number kept.
    """
    import numpy as np

    from coffee.bench.cameras import _timed_runs

    def one(s: dict) -> tuple:
        f0, f1, K0, K1 = _features(model, s)
        # As relative_pose matches (its second look included); judged where the solver will see them:
        # refined, when the model has a match refiner.
        f0, f1, pairs, scores, points1 = model.match_pair(f0, f1)
        k0, k1 = model.keypoints(f0)[pairs[:, 0]], model.keypoints(f1)[pairs[:, 1]]
        error = np.linalg.norm(_truth(model, s, f0, f1, k0, k1).projected0[0].numpy() - points1, axis=1)
        # By default in pixels of the working frame, where the keypoints were found (the ceiling's 1 px).
        limit = threshold_px if frame_pixels else model.pose_threshold(f0, f1, threshold_px)
        keep = np.nan_to_num(error, nan=np.inf) <= limit
        est = model.pose_from_matches(f0, f1, pairs[keep], scores[keep], K0, K1)
        return est.ok, est.R, int(keep.sum()), est.reason

    return _timed_runs(samples, f"COFFEE, matches within {threshold_px:g} px", one)


def run_coffee_ceiling(model, samples):
    """Every pair of COFFEE's keypoints that the ground truth matches, into its pose solver.

    The same extraction and solver as ``Coffee.relative_pose``, but the matches are the ground truth's
    (``ground_truth_matches``: mutual, within 1 px of the working frame, occlusion-checked) between all the
    valid keypoints of the two frames, in place of the matcher's.

    Returns:
        A ``coffee.bench.cameras.MethodRun`` whose match count is the number of ground-truth matches, and
        the rank of each such match's true partner among its row of the matcher's assignment (0: the
        matcher's first choice), over all pairs.
    """
    import numpy as np
    import torch

    from coffee.bench.cameras import _timed_runs

    ranks: dict[int, np.ndarray] = {}  # by sample: _timed_runs runs the first one twice (warm-up)

    def one(s: dict) -> tuple:
        f0, f1, K0, K1 = _features(model, s)
        m0 = _truth(model, s, f0, f1, model.keypoints(f0), model.keypoints(f1)).matches0[0].numpy()
        with torch.no_grad():
            scores = model.model.match(f0, f1).log_assignment[0, :-1, :-1][f0.mask[0]][:, f1.mask[0]]
        i0 = np.flatnonzero(m0 >= 0)
        pairs = np.stack([i0, m0[i0]], 1)
        row = scores[torch.from_numpy(i0)]
        ranks[id(s)] = (row > row.gather(1, torch.from_numpy(m0[i0])[:, None])).sum(1).numpy()
        est = model.pose_from_matches(f0, f1, pairs, np.ones(len(pairs)), K0, K1)
        return est.ok, est.R, len(pairs), est.reason

    run = _timed_runs(samples, "COFFEE's keypoints, ground-truth matches", one)
    return run, np.concatenate(list(ranks.values())) if ranks else np.zeros(0, np.int64)


def _ceiling_line(run, ranks, where: str = "") -> str:
    n = run.summary()["mean_matches"]
    top = (
        ", ".join(f"{100 * (ranks < k).mean():.0f} % in its top {k}" for k in (1, 3, 10))
        if len(ranks)
        else ""
    )
    return _bound_line(run, f"(a perfect matcher){where}: {n:.1f} a pair (true partner {top})")


def _bound_line(run, what: str) -> str:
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
    import torch

    from coffee.bench.cameras import format_table, run_baseline, run_coffee
    from coffee.data import AsteroidPairs
    from coffee.pipeline import Coffee

    args = _parser().parse_args(argv)
    set_threads(args.threads)
    ds = AsteroidPairs(args.data, args.split)
    samples = [ds[i] for i in range(len(ds) if args.pairs is None else min(args.pairs, len(ds)))]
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
