"""``python -m coffee.bench detector``: shadow keypoint detector vs OpenCV SIFT detection, same frames.

Frames are procedural asteroids rendered by ``coffee.data.render`` (mitsuba); if rendering fails, or with
``--synthetic``, a synthetic shadowed scene is drawn: a
lit, textured disc strewn with boulders, each casting a dark shadow along the image light direction.
COFFEE's detector is the shipped model's (``Coffee.from_pretrained(--checkpoint).detector``: its keypoint
budget, suppression radius and keypoint floor). Both detectors time the same frames in the same run, with the
same number of threads (``--threads``, default 1); the ratio is what to read on a shared machine.

``--filters own kornia`` also times the detector with its Gaussian blur and central differences taken from
``kornia.filters`` (``gaussian_blur2d``, ``spatial_gradient(mode="diff")``) instead of the hand-written ones,
on the same frames, and says whether the keypoints are the same.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch
from kornia.filters import gaussian_blur2d, spatial_gradient

import coffee.feature.shadow as shadow
from coffee.data.render import intrinsics, render_frame
from coffee.data.shapes import procedural_asteroid, sample_shape_params
from coffee.eval.timing import median_seconds, set_threads
from coffee.feature.shadow import ShadowKeypoints
from coffee.geometry.light import light_direction_at
from coffee.pipeline import Coffee

__all__ = ["FILTERS", "filters", "keypoint_difference", "main", "rendered_frame", "synthetic_frame"]


def synthetic_frame(size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A shadowed boulder field on a lit disc.

    Returns:
        image (H,W) float32 in [0, 1], K (3,3) float64, sun (3,) unit float64.
    """
    import cv2

    rng = np.random.default_rng(seed)
    f = 1.0 * size
    c = (size - 1) / 2
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    sun = np.array([0.8, -0.35, -0.5])
    sun /= np.linalg.norm(sun)
    v_h = torch.from_numpy(K @ -sun)[None]

    coarse = rng.random((12, 12)).astype(np.float32)
    albedo = 0.55 + 0.25 * cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    albedo += 0.03 * rng.standard_normal((size, size)).astype(np.float32)
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    disc = (xs - c) ** 2 + (ys - c) ** 2 <= (0.46 * size) ** 2
    image = np.where(disc, albedo, 0.0).astype(np.float32)

    count = int(300 * (size / 512) ** 2)
    for _ in range(count):
        r = rng.uniform(0.004, 0.015) * size
        ang = rng.uniform(0, 2 * np.pi)
        rad = 0.42 * size * np.sqrt(rng.random())
        cx, cy = c + rad * np.cos(ang), c + rad * np.sin(ang)
        d = light_direction_at(v_h, torch.tensor([[[cx, cy]]], dtype=torch.float64))[0, 0].numpy()
        length = rng.uniform(1.0, 3.0) * r
        x0, x1 = (
            int(max(0, min(cx, cx + length * d[0]) - r - 2)),
            int(min(size, max(cx, cx + length * d[0]) + r + 3)),
        )
        y0, y1 = (
            int(max(0, min(cy, cy + length * d[1]) - r - 2)),
            int(min(size, max(cy, cy + length * d[1]) + r + 3)),
        )
        px, py = xs[y0:y1, x0:x1] - cx, ys[y0:y1, x0:x1] - cy
        t = np.clip(px * d[0] + py * d[1], 0, length)
        capsule = (px - t * d[0]) ** 2 + (py - t * d[1]) ** 2 <= r * r
        boulder = px**2 + py**2 <= r * r
        patch = image[y0:y1, x0:x1]
        patch[capsule & disc[y0:y1, x0:x1]] = 0.04
        patch[boulder] = np.minimum(1.0, albedo[y0:y1, x0:x1][boulder] + 0.1)
    image = cv2.GaussianBlur(image, (0, 0), 0.6)
    return np.clip(image, 0, 1), K, sun


def rendered_frame(size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A procedural asteroid rendered by ``coffee.data.render`` (mitsuba), or None if that is unavailable.

    Returns:
        image (H,W) float32 in [0, 1], K (3,3), sun (3,) unit; the sun is at about 60 degrees phase.
    """
    try:
        rng = np.random.default_rng(seed)
        mesh = procedural_asteroid(sample_shape_params(rng), seed=seed, subdivisions=6)
        K = intrinsics(size)
        distance = 1.15 / np.tan(np.radians(30.0) / 2)  # the unit-radius body fills most of the view
        sun = np.array([0.75, -0.3, -0.6])
        sun /= np.linalg.norm(sun)
        image, _ = render_frame(
            np.asarray(mesh.vertices),
            np.asarray(mesh.faces),
            np.eye(3),
            np.array([0, 0, distance]),
            K,
            sun,
            (size, size),
            seed=seed,
        )
        return np.clip(np.asarray(image, np.float32), 0, 1), K, sun
    except Exception as err:  # the renderer is another room's: fall back, but say so
        print(f"rendering failed ({err!r}); using the synthetic scene")
        return None


# The detector's blur and central differences: its own, or kornia.filters' for both or for one of them.
FILTERS = ("own", "kornia", "kornia-blur", "kornia-diff")


def kornia_blur(image: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``kornia.filters.gaussian_blur2d`` with the detector's kernel (radius, clamp, replicate border)."""
    sigma, radius = shadow._kernel_radius(sigma)
    return gaussian_blur2d(image, 2 * radius + 1, sigma.reshape(1, 1).expand(image.shape[0], 2), "replicate")


def kornia_differences(smooth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``kornia.filters.spatial_gradient(mode="diff", normalized=False)`` in the detector's layout: twice the
    central differences along x and y, one-sided at the borders, each flattened."""
    g = spatial_gradient(smooth, mode="diff", normalized=False)  # (B,1,2,H,W)
    return g[:, :, 0].reshape(-1), g[:, :, 1].reshape(-1)


@contextlib.contextmanager
def filters(name: str) -> Iterator[None]:
    """Run the detector with its own blur and differences (``"own"``), or with ``kornia.filters``' for both
    (``"kornia"``) or only the blur or only the differences (``"kornia-blur"``, ``"kornia-diff"``)."""
    if name not in FILTERS:
        raise ValueError(f"filters must be one of {FILTERS}, got {name!r}")
    saved = shadow._gaussian_blur, shadow._differences
    if name in ("kornia", "kornia-blur"):
        shadow._gaussian_blur = kornia_blur
    if name in ("kornia", "kornia-diff"):
        shadow._differences = kornia_differences
    try:
        yield
    finally:
        shadow._gaussian_blur, shadow._differences = saved


def keypoint_difference(a: ShadowKeypoints, b: ShadowKeypoints) -> float:
    """0.0 for the same keypoints (bit for bit, same order); else the largest coordinate difference (px), or
    inf when the counts differ."""
    if a.mask.shape != b.mask.shape or not torch.equal(a.mask, b.mask):
        return math.inf
    if torch.equal(a.keypoints, b.keypoints):
        return 0.0
    return float((a.keypoints - b.keypoints).abs().max())


def _time_filters(
    run: Callable[[], ShadowKeypoints], names: list[str], repeats: int
) -> tuple[dict[str, float], dict[str, ShadowKeypoints]]:
    """Median time and output of ``run`` under each of :func:`filters`' ``names``.

    Interleaved (one run of each per round), so that a change of load on a shared machine weighs on all alike.
    """
    outs, runs = {}, {name: [] for name in names}
    for name in names:  # warm-up, and the output to compare
        with filters(name):
            outs[name] = run()
    for _ in range(repeats):
        for name in names:
            with filters(name):
                t = time.perf_counter()
                run()
                runs[name].append(time.perf_counter() - t)
    return {name: statistics.median(r) for name, r in runs.items()}, outs


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m coffee.bench detector", description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--checkpoint", default=None, help="COFFEE weights (default: the shipped reference)")
    parser.add_argument(
        "--max-keypoints", type=int, default=None, help="COFFEE's keypoint budget (default: its weights')"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="threads for both torch and OpenCV, so that neither side gets more cores than the other "
        "(default 1: on a loaded 2-core machine more threads mostly wait at barriers; 0 keeps each "
        "library's default)",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--synthetic", action="store_true", help="draw the synthetic scene, do not render")
    parser.add_argument(
        "--filters",
        nargs="+",
        choices=FILTERS,
        default=["own"],
        help="blur and differences of the detector: its own and/or kornia.filters' (both, or the blur or the "
        "differences only); the first is timed against SIFT, and with several a second table compares them "
        "on the same frames",
    )
    args = parser.parse_args(argv)

    import cv2

    set_threads(args.threads)
    device = torch.device(args.device)
    detector = Coffee.from_pretrained(args.checkpoint).detector.to(device).eval()
    if args.max_keypoints is not None:
        detector.max_keypoints = args.max_keypoints
    sift = cv2.SIFT_create()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cpus, torch threads={torch.get_num_threads()}, "
        f"cv2 threads={cv2.getNumThreads()}, device={device}"
    )
    if torch.get_num_threads() != cv2.getNumThreads():
        print("note: torch and OpenCV run with different thread counts: the ratio is not like for like")
    print(f"{'size':>6} {'frames':>10} {'coffee ms':>10} {'kpts':>6} {'sift ms':>9} {'kpts':>6} {'ratio':>7}")
    rows = []
    for size in args.sizes:
        frame = None if args.synthetic else rendered_frame(size)
        source = "rendered"
        if frame is None:
            frame, source = synthetic_frame(size), "synthetic"
        image, K, sun = frame
        img_t = torch.from_numpy(image)[None, None].to(device)
        K_t = torch.from_numpy(K).float()[None].to(device)
        sun_t = torch.from_numpy(sun).float()[None].to(device)
        img_u8 = (image * 255).round().astype(np.uint8)

        def coffee_run(img_t=img_t, K_t=K_t, sun_t=sun_t):
            with torch.no_grad():
                out = detector(img_t, K_t, sun_t)
            if device.type == "cuda":
                torch.cuda.synchronize()
            return out

        def sift_run(img_u8=img_u8):
            return sift.detect(img_u8, None)

        times, outs = _time_filters(coffee_run, args.filters, args.repeats)
        first = args.filters[0]
        t_coffee = times[first]
        t_sift = median_seconds(sift_run, args.repeats)
        n_coffee = int(outs[first].mask.sum())
        n_sift = len(sift_run())
        print(
            f"{size:>6} {source:>10} {1e3 * t_coffee:>10.1f} {n_coffee:>6} {1e3 * t_sift:>9.1f} {n_sift:>6} "
            f"{t_coffee / t_sift:>7.3f}"
        )
        rows.append((size, times, outs))
    print("ratio = coffee time / SIFT detect time (target <= 0.25), medians over repeats")
    if len(set(args.filters)) > 1:
        _print_filters(rows)


def _print_filters(rows: list[tuple[int, dict[str, float], dict[str, ShadowKeypoints]]]) -> None:
    """Each filter variant's detection time against the first one's and whether the keypoints are the same."""
    base = next(iter(rows[0][1]))
    print(f"\n{'size':>6} {'filters':>12} {'ms':>9} {'/ ' + base:>12} {'kpts':>6} {'max |dxy| px':>13}")
    for size, times, outs in rows:
        for name, t in times.items():
            diff = keypoint_difference(outs[base], outs[name])
            print(
                f"{size:>6} {name:>12} {1e3 * t:>9.1f} {t / times[base]:>12.3f} "
                f"{int(outs[name].mask.sum()):>6} {diff:>13.3g}"
            )
    print(
        f"detection time with each implementation of the blur and differences against {base!r}, same frames;"
    )
    print("max |dxy| = 0: the same keypoints bit for bit; inf: a different number of keypoints")
