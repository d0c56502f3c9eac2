"""``python -m coffee.bench pose``: relative-pose backends on synthetic asteroid matches, side by side.

The scene: surface points on a roughly unit sphere (radius 1 +- ``roughness``) seen from ~10 units; the
asteroid turns by 5-30 degrees about a random axis through its centre while the camera stays put, so the
relative camera pose is ``R = R_a``, ``t = c - R_a c`` with ``c`` the asteroid centre in camera 0. Only
points facing both cameras are matched; outliers are random pixel pairs inside the asteroid's footprint (the
mismatches a matcher makes land on the body, not on the sky); inliers get Gaussian pixel noise.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from coffee.geometry.pose import (
    POSE_METHODS,
    estimate_relative_pose,
    rotation_error,
    translation_angle_error,
)
from coffee.geometry.rotation import pose_matrix

__all__ = ["BackendStats", "compare_backends", "main", "synthetic_matches"]


def synthetic_matches(
    num_matches: int = 500,
    outlier_ratio: float = 0.5,
    noise_px: float = 1.0,
    rotation_deg: float | tuple[float, float] = (5.0, 30.0),
    distance: float = 10.0,
    roughness: float = 0.05,
    focal: float = 3000.0,
    image_size: int = 1024,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Matches between two views of a rotating, roughly spherical asteroid with a known relative pose.

    Args:
        num_matches: total matches (inliers + outliers).
        outlier_ratio: fraction of outliers in [0, 1).
        noise_px: std of the Gaussian pixel noise on the inliers (both images).
        rotation_deg: the asteroid's rotation angle, or a (min, max) range to draw it from.
        distance: range from camera to asteroid centre.
        roughness: relative radial jitter of the surface points.
        focal: focal length in pixels (3000 px at 1024 px makes the body about 600 px wide).
        image_size: square image side; the principal point is its centre.
        seed: random seed.

    Returns:
        dict with kpts0, kpts1 (N,2), K (3,3), R (3,3), t (3,), T_0to1 (4,4), is_inlier (N,) bool and
        depth0 (N,) (NaN for outliers).
    """
    rng = np.random.default_rng(seed)
    if isinstance(rotation_deg, tuple):
        angle = np.deg2rad(rng.uniform(*rotation_deg))
    else:
        angle = np.deg2rad(rotation_deg)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(angle * axis).as_matrix()
    c = np.array([0.0, 0.0, distance])
    t = c - R @ c
    K = np.array([[focal, 0, (image_size - 1) / 2], [0, focal, (image_size - 1) / 2], [0, 0, 1.0]])

    n_in = round(num_matches * (1 - outlier_ratio))
    pts = []
    while sum(len(p) for p in pts) < n_in:
        d = rng.normal(size=(4 * n_in + 16, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        X0 = c + d * (1 + roughness * rng.uniform(-1, 1, size=(len(d), 1)))
        X1 = X0 @ R.T + t
        n0, n1 = d, d @ R.T  # outward normals in each camera
        visible = ((n0 * X0).sum(1) < 0) & ((n1 * X1).sum(1) < 0)
        pts.append(X0[visible])
    X0 = np.concatenate(pts)[:n_in]
    X1 = X0 @ R.T + t

    def project(X):
        x = X @ K.T
        return x[:, :2] / x[:, 2:]

    k0 = project(X0) + rng.normal(scale=noise_px, size=(n_in, 2))
    k1 = project(X1) + rng.normal(scale=noise_px, size=(n_in, 2))
    n_out = num_matches - n_in
    lo = np.minimum(k0.min(0), k1.min(0))
    hi = np.maximum(k0.max(0), k1.max(0))
    o0 = rng.uniform(lo, hi, size=(n_out, 2))
    o1 = rng.uniform(lo, hi, size=(n_out, 2))
    kpts0 = np.concatenate([k0, o0])
    kpts1 = np.concatenate([k1, o1])
    is_inlier = np.concatenate([np.ones(n_in, bool), np.zeros(n_out, bool)])
    perm = rng.permutation(num_matches)
    T = pose_matrix(R, t)
    depth0 = np.concatenate([X0[:, 2], np.full(n_out, np.nan)])
    return {
        "kpts0": kpts0[perm],
        "kpts1": kpts1[perm],
        "K": K,
        "R": R,
        "t": t,
        "T_0to1": T,
        "is_inlier": is_inlier[perm],
        "depth0": depth0[perm],
    }


@dataclass
class BackendStats:
    """Accuracy and speed of one backend over a set of synthetic problems (errors in degrees)."""

    method: str
    median_rot_deg: float
    mean_rot_deg: float
    median_trans_deg: float
    mean_trans_deg: float
    failures: int
    problems: int
    median_time_ms: float
    mean_time_ms: float


def compare_backends(
    methods: tuple[str, ...] = POSE_METHODS,
    num_matches: tuple[int, ...] = (200, 500, 2000),
    outlier_ratios: tuple[float, ...] = (0.3, 0.45, 0.6),
    noise_px: float = 1.0,
    trials: int = 5,
    threshold_px: float = 1.0,
    seed: int = 0,
) -> dict[tuple[str, int, float], BackendStats]:
    """Run every backend on the same synthetic problems; stats per (method, num_matches, outlier_ratio).

    A failed estimate counts as 180 degrees of error in the means (so a method cannot look good by giving up)
    and is left out of nothing else; the medians are robust to a few of them.
    """
    results: dict[tuple[str, int, float], BackendStats] = {}
    for n in num_matches:
        for ratio in outlier_ratios:
            problems = [
                synthetic_matches(n, ratio, noise_px, seed=seed + 1000 * k + n + int(100 * ratio))
                for k in range(trials)
            ]
            for method in methods:
                rot, tra, times, fails = [], [], [], 0
                for p in problems:
                    t0 = time.perf_counter()
                    est = estimate_relative_pose(
                        p["kpts0"], p["kpts1"], p["K"], p["K"], method=method, threshold_px=threshold_px
                    )
                    times.append(time.perf_counter() - t0)
                    if not est.ok:
                        fails += 1
                        rot.append(180.0)
                        tra.append(180.0)
                        continue
                    rot.append(float(np.rad2deg(rotation_error(est.R, p["R"]))))
                    tra.append(float(np.rad2deg(translation_angle_error(est.t, p["t"]))))
                results[(method, n, ratio)] = BackendStats(
                    method=method,
                    median_rot_deg=float(np.median(rot)),
                    mean_rot_deg=float(np.mean(rot)),
                    median_trans_deg=float(np.median(tra)),
                    mean_trans_deg=float(np.mean(tra)),
                    failures=fails,
                    problems=len(problems),
                    median_time_ms=1e3 * float(np.median(times)),
                    mean_time_ms=1e3 * float(np.mean(times)),
                )
    return results


def _format(results: dict[tuple[str, int, float], BackendStats]) -> str:
    head = (
        f"{'method':>8} {'N':>5} {'outl':>5} | {'rot med':>8} {'rot mean':>8} | {'t med':>7} {'t mean':>7} |"
        f" {'fail':>5} | {'ms med':>7} {'ms mean':>7}"
    )
    lines = [head, "-" * len(head)]
    for (_, n, ratio), s in results.items():
        lines.append(
            f"{s.method:>8} {n:>5} {ratio:>5.2f} | {s.median_rot_deg:>8.4f} {s.mean_rot_deg:>8.4f} |"
            f" {s.median_trans_deg:>7.3f} {s.mean_trans_deg:>7.3f} | {s.failures:>2}/{s.problems:<2} |"
            f" {s.median_time_ms:>7.1f} {s.mean_time_ms:>7.1f}"
        )
    # Overall summary per method: the numbers the default backend is chosen on.
    lines.append("-" * len(head))
    methods = dict.fromkeys(k[0] for k in results)
    for m in methods:
        sel = [s for k, s in results.items() if k[0] == m]
        lines.append(
            f"{m:>8} {'all':>5} {'all':>5} | {np.median([s.median_rot_deg for s in sel]):>8.4f}"
            f" {np.mean([s.mean_rot_deg for s in sel]):>8.4f} |"
            f" {np.median([s.median_trans_deg for s in sel]):>7.3f}"
            f" {np.mean([s.mean_trans_deg for s in sel]):>7.3f} | {sum(s.failures for s in sel):>2}/"
            f"{sum(s.problems for s in sel):<2} | {np.median([s.median_time_ms for s in sel]):>7.1f}"
            f" {np.mean([s.mean_time_ms for s in sel]):>7.1f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m coffee.bench pose", description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(POSE_METHODS), choices=POSE_METHODS)
    parser.add_argument("--num-matches", nargs="+", type=int, default=[200, 500, 2000])
    parser.add_argument("--outliers", nargs="+", type=float, default=[0.3, 0.45, 0.6])
    parser.add_argument("--noise-px", type=float, default=1.0)
    parser.add_argument("--threshold-px", type=float, default=1.0)
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    print(
        f"relative pose backends on synthetic asteroid matches ({args.noise_px} px noise,"
        f" {args.trials} trials per cell, threshold {args.threshold_px} px);"
        f" machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores,"
        f" {torch.get_num_threads()} torch threads, cuda={torch.cuda.is_available()}"
    )
    print("errors in degrees; a failure counts as 180 deg in the means")
    res = compare_backends(
        tuple(args.methods),
        tuple(args.num_matches),
        tuple(args.outliers),
        args.noise_px,
        args.trials,
        args.threshold_px,
        args.seed,
    )
    print(_format(res))


if __name__ == "__main__":
    main()
