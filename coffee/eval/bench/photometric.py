"""``python -m coffee.bench photometric``: COFFEE's pose beside SIFT's when the camera changes the image.

The generator's frames are linear, sharp and lightly noisy; a user's camera or renderer may encode them
with the sRGB curve, blur them, saturate them or add noise (``coffee.data.photometric``). This bench renders
(or reuses: the cache and seed of ``python -m coffee.bench cameras``) test pairs through a camera, applies
each ``--changes`` spec to both frames of every pair (noise seeded per pair and frame), and runs on the
changed frames, pair by pair:

- COFFEE: ``Coffee.from_pretrained(--checkpoint).relative_pose(image0, image1, K, sun0, sun1)``, the path a
  user calls;
- SIFT and the ``--methods`` baselines: their matches into MAGSAC five-point, as ``coffee.bench cameras``.

One table row per change and camera, with the cameras bench's columns; ``none`` is the frames as rendered.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coffee.checks import as_numpy
from coffee.data.photometric import PhotometricChange, parse_change
from coffee.eval.bench.cameras import (
    TRAINING_CAMERA,
    add_run_arguments,
    build_baselines,
    format_table,
    parse_camera,
    parse_run_arguments,
    render_camera,
)
from coffee.eval.data import load_pairs
from coffee.eval.pose_runs import run_baseline, run_coffee, run_summaries
from coffee.pipeline import Coffee

__all__ = ["DEFAULT_CHANGES", "change_samples", "main"]

DEFAULT_CHANGES = ("none", "srgb", "srgb+linear", "blur:1", "gain:2", "noise:0.03")


def _change(spec: str) -> PhotometricChange:
    try:
        return parse_change(spec)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def change_samples(samples: list[dict], change: PhotometricChange, seed: int = 0) -> list[dict]:
    """The samples with both frames through ``change`` (a ``PhotometricChange``), float32 in [0, 1].

    Frame f of pair i draws its noise from ``default_rng((seed, i, f))``: the same for every method and
    rerun, different between frames.
    """
    out = []
    for i, s in enumerate(samples):
        frames = {
            key: change(as_numpy(s[key], np.float64).squeeze(), np.random.default_rng((seed, i, f)))
            for f, key in enumerate(("image0", "image1"))
        }
        out.append({**s, **frames})
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m coffee.bench photometric", description=__doc__.splitlines()[0]
    )
    p.add_argument(
        "--changes",
        nargs="+",
        type=_change,
        default=[_change(c) for c in DEFAULT_CHANGES],
        metavar="SPEC",
        help="image changes, each STEP[+STEP]: none, srgb, linear, blur:S, gain:F, noise:S, offset:B "
        f"(default: {' '.join(DEFAULT_CHANGES)})",
    )
    p.add_argument(
        "--cameras",
        nargs="+",
        type=parse_camera,
        default=[TRAINING_CAMERA],
        metavar="SIZE:FOV[:BITS]",
        help="cameras (default: the training camera, 256:53.13:8)",
    )
    add_run_arguments(p)
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the noise changes")
    p.add_argument(
        "--edge-threshold",
        type=float,
        default=None,
        help="COFFEE's detector edge threshold (default: the weights'; lower finds the edges of blurred "
        "frames)",
    )
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print the table, and return its numbers (also written with ``--json``)."""
    import cv2

    args = parse_run_arguments(_parser(), argv)
    options = {"spp": args.spp, "subdivisions": args.subdivisions}
    model = Coffee.from_pretrained(args.checkpoint)
    if args.edge_threshold is not None:
        if not args.edge_threshold > 0:
            raise SystemExit("--edge-threshold must be positive")
        with torch.no_grad():
            model.detector.edge_threshold.fill_(args.edge_threshold)
    edge = float(model.detector.edge_threshold.detach())
    baselines = build_baselines(args.methods)
    rows, labels, result = [], [], []
    for cam in args.cameras:
        t0 = time.perf_counter()
        root = render_camera(args.root, cam, args.pairs, args.seed, progress=not args.quiet, **options)
        if not args.quiet:
            print(f"{cam.name}: frames ready in {time.perf_counter() - t0:.1f} s ({root})")
        samples = load_pairs(root, "test", args.pairs)
        for change in args.changes:
            changed = change_samples(samples, change, args.noise_seed)
            runs = [run_coffee(model, changed), *(run_baseline(changed, m, args.pose_k) for m in baselines)]
            rows.append((cam, *runs))
            labels.append(f"{cam.name} {change.spec}" if len(args.cameras) > 1 else change.spec)
            result.append(
                {
                    "camera": cam.name,
                    "change": change.spec,
                    **run_summaries(runs),
                }
            )
    print(
        f"photometric benchmark: {args.pairs} test pairs per camera (seed {args.seed}, spp {args.spp}, "
        f"subdivisions {args.subdivisions}), both frames of each pair changed; COFFEE weights: "
        f"{args.checkpoint or 'the shipped reference'} (edge threshold {edge:g}); {platform.machine()}, "
        f"{os.cpu_count()} cores, torch threads {torch.get_num_threads()}, cv2 threads {cv2.getNumThreads()}"
    )
    title = "camera and change" if len(args.cameras) > 1 else f"{args.cameras[0].name}: change"
    print(format_table(rows, args.good_deg, labels=labels, title=title))
    out = {"args": {**vars(args), "changes": [c.spec for c in args.changes],
                    "cameras": [c.name for c in args.cameras]}, "rows": result}  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return out
