"""``python -m coffee.bench sequence``: attitude and spin state over whole sequences, chained against a graph.

Two sequences of the generator (``coffee.data.generate``), cached under ``--root``: a whole turn (split
``spin``: a procedural body in a steady spin of ``--step-deg`` a frame about a tilted axis, ``--turn-frames``
frames; with 37 at 10 degrees the last frame has the first one's attitude) and a torque-free tumble (split
``tumble``: the Apophis model, ``--tumble-frames`` frames at a uniform time step of about ``--step-deg``).
On each, for COFFEE (``Coffee.from_pretrained(--checkpoint)`` through ``coffee.sequence.CoffeeFrontend``,
the calls of ``Coffee.relative_pose``) and SIFT (``build_method("sift")``, its best matches into MAGSAC, as
the pose benches run it), through the same graph (``coffee.sequence.track_sequence``):

- chained: the features of every frame and the pose of each successive pair, composed (``Coffee.track``'s
  way), timed on their own;
- graph: keyframes, loop closures, the pose graph (gtsam) and the spin fits, timed as a whole;
- the attitude error of every frame against the truth (``R_i`` of camera 0 into camera i), chained and graph:
  at the last frame, the largest, the mean, over the frames with an attitude (the frames without one are
  counted, with their reasons);
- the spin axis (degrees) and rate (percent) errors against the split's true spin, with the fit's own
  1-sigma; on the tumble, the angular momentum direction's error and the fitted inertia ratios (beyond the
  paper).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from coffee.data.dataset import AsteroidPairs
from coffee.data.generate import GenerateOptions, generate_split, plan_split
from coffee.data.io import MANIFEST
from coffee.eval.data import sample_frames
from coffee.eval.timing import set_threads
from coffee.geometry.rotation import rotation_error

__all__ = ["SequenceData", "chain", "load_sequence", "main", "render_sequence", "score"]


class SequenceData:
    """A generated sequence split as ``track_sequence`` reads it, with its truth.

    Attributes:
        frames: N (H,W) float32 images; ``K`` (3,3); ``suns`` N (3,).
        rotations: (N,3,3) true attitudes, camera 0 into camera i.
        truth: the manifest's ``tumbling`` (the true spin state).
    """

    def __init__(self, frames, K, suns, rotations, truth) -> None:
        self.frames, self.K, self.suns, self.rotations, self.truth = frames, K, suns, rotations, truth


def load_sequence(folder: str | Path) -> SequenceData:
    """A ``spin``, ``tumble`` or other sequence split's frames and truth (pair k = frames k and k+1)."""
    folder = Path(folder)
    manifest = json.loads((folder / MANIFEST).read_text())
    ds = AsteroidPairs(folder.parent, folder.name)
    frames, suns = [], []
    for k in range(len(ds)):
        f = sample_frames(ds[k])
        frames.append(f.image0)
        suns.append(f.sun0)
        if k == len(ds) - 1:
            frames.append(f.image1)
            suns.append(f.sun1)
    B = np.asarray([f["R"] for f in manifest["frames"]], np.float64)[: len(frames)]
    return SequenceData(frames, np.asarray(manifest["K"]), suns, B @ B[0].T, manifest["tumbling"])


def render_sequence(root: str | Path, split: str, frames: int, size: int, seed: int, **options) -> Path:
    """Render (or find cached) a ``spin`` or ``tumble`` split of ``frames`` frames; returns its folder."""
    plan = plan_split(split, frames - 1, size, seed, GenerateOptions(**{**options, "progress": False}))
    recipe = {k: plan[k] for k in ("seed", "image_size", "K", "options", "shapes", "tumbling", "num_pairs")}
    digest = hashlib.sha1(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:8]
    out = Path(root) / f"{split}-{frames}f-{size}px-seed{seed}-{digest}"
    generate_split(out, split, frames - 1, size, seed=seed, **options)
    return out / split


def chain(frontend, data: SequenceData) -> tuple[np.ndarray, np.ndarray, float]:
    """Successive pairs composed: (N,3,3) attitudes, (N,) ok, seconds (features and pairs)."""
    t0 = time.perf_counter()
    N = len(data.frames)
    R = np.tile(np.eye(3), (N, 1, 1))
    ok = np.zeros(N, bool)
    ok[0] = True
    prev = frontend.features(data.frames[0], data.K, data.suns[0])
    for k in range(1, N):
        cur = frontend.features(data.frames[k], data.K, data.suns[k])
        if not isinstance(prev, str) and not isinstance(cur, str):
            p = frontend.pose(prev, cur, data.K)
            if p.ok and ok[k - 1]:
                R[k], ok[k] = p.R @ R[k - 1], True
        prev = cur
    return R, ok, time.perf_counter() - t0


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(float(a @ b)), -1.0, 1.0))))


def score(est, chained: np.ndarray, chained_ok: np.ndarray, data: SequenceData) -> dict[str, Any]:
    """Errors of a ``SequenceEstimate`` and a chain against the truth, in degrees, over the frames with an
    attitude (NaN where there is none: the last frame of a whole turn is the identity, so counting a frame
    without a pose as the identity would score it perfect)."""
    truth = data.truth
    graph_err = np.where(est.ok, np.degrees(rotation_error(est.rotations, data.rotations)), np.nan)
    chain_err = np.where(chained_ok, np.degrees(rotation_error(chained, data.rotations)), np.nan)
    out: dict[str, Any] = {
        "frames": len(data.frames),
        "ok": int(est.ok.sum()),
        "chain_ok": int(chained_ok.sum()),
        "no_pose": dict(Counter(r.split(":")[-1].strip()[:60] for r in est.reasons if r)),
        "loop_closures": len(est.loop_closures),
        "pair_calls": est.pair_calls,
        "graph_last_deg": float(graph_err[-1]),
        "graph_max_deg": float(np.nanmax(graph_err)),
        "graph_mean_deg": float(np.nanmean(graph_err)),
        "chain_last_deg": float(chain_err[-1]),
        "chain_max_deg": float(np.nanmax(chain_err)),
        "chain_mean_deg": float(np.nanmean(chain_err)),
        "graph_error_deg": [None if np.isnan(v) else float(v) for v in graph_err],
        "chain_error_deg": [None if np.isnan(v) else float(v) for v in chain_err],
    }
    if truth.get("kind") == "steady spin" and est.spin is not None:
        axis = np.asarray(truth["axis_camera"], np.float64)
        axis /= np.linalg.norm(axis)
        rate = np.radians(truth["step_deg"])
        sign = np.sign(est.spin_axis @ axis) or 1.0
        out["spin_axis_error_deg"] = _angle_deg(est.spin_axis, axis)
        out["spin_axis_std_deg"] = float(np.degrees(est.spin.axis_std_rad))
        out["spin_rate_error_pct"] = float(100.0 * (sign * est.spin_rate - rate) / rate)
        out["spin_rate_std_pct"] = float(100.0 * est.spin.rate_std / rate)
    if truth.get("kind") == "torque-free tumble" and est.tumble is not None:
        L = np.asarray(truth["momentum_direction_camera"], np.float64)
        inertia = np.asarray(truth["inertia"], np.float64)
        out["momentum_error_deg"] = _angle_deg(est.tumble.momentum_direction, L)
        out["momentum_std_deg"] = float(np.degrees(est.tumble.momentum_std_rad))
        out["inertia_ratios"] = est.tumble.inertia_ratios.tolist()
        out["true_inertia_ratios"] = (inertia[:2] / inertia[2]).tolist()
    return out


def _frontends(names: list[str], checkpoint: str | None) -> dict[str, Any]:
    from coffee.sequence import CoffeeFrontend, FeatureMethodFrontend

    out = {}
    for name in names:
        if name == "coffee":
            from coffee.pipeline import Coffee

            out["COFFEE"] = CoffeeFrontend(Coffee.from_pretrained(checkpoint))
        else:
            from coffee.eval.baselines import build_method

            method = build_method(name)
            if method.unavailable:
                print(f"{name}: {method.unavailable}")
                continue
            out[method.name] = FeatureMethodFrontend(method)
    return out


def format_table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    """One row per (sequence, method): attitude errors chained and graph, spin errors, times."""
    head = (
        f"{'sequence':<14} {'method':<7} {'ok':>7} {'last ch':>8} {'last gr':>8} {'max ch':>7} {'max gr':>7} "
        f"{'loops':>5} {'axis':>7} {'rate %':>8} {'L dir':>6} {'chain s':>8} {'graph s':>8} {'x':>5}"
    )
    lines = [head, "-" * len(head)]
    for seq, per in results.items():
        for name, r in per.items():
            cell = lambda k, f, r=r: f"{r[k]:{f}}" if k in r else "-"
            lines.append(
                f"{seq:<14} {name:<7} {r['ok']:>3d}/{r['frames']:<3d} "
                f"{r['chain_last_deg']:8.2f} {r['graph_last_deg']:8.2f} "
                f"{r['chain_max_deg']:7.2f} {r['graph_max_deg']:7.2f} {r['loop_closures']:5d} "
                f"{cell('spin_axis_error_deg', '7.3f'):>7} {cell('spin_rate_error_pct', '8.3f'):>8} "
                f"{cell('momentum_error_deg', '6.2f'):>6} {r['chain_s']:8.1f} {r['graph_s']:8.1f} "
                f"{r['graph_s'] / r['chain_s']:5.2f}"
            )
    lines.append(
        "ok: frames with an attitude (graph); errors in degrees over those (attitude: last frame and"
    )
    lines.append(
        "largest; axis; L dir: angular momentum, beyond the paper); rate in percent; x: graph / chain time"
    )
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m coffee.bench sequence", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default=None, help="COFFEE weights (default: the shipped reference)")
    p.add_argument("--root", default="data/bench-sequence", help="render cache (one folder per recipe)")
    p.add_argument("--size", type=int, default=256, help="image side in px (the reference trained at 256)")
    p.add_argument("--step-deg", type=float, default=10.0, help="rotation between successive frames, degrees")
    p.add_argument("--turn-frames", type=int, default=37, help="frames of the spin (0: none)")
    p.add_argument("--tumble-frames", type=int, default=100, help="frames of the tumble (0: none)")
    p.add_argument("--perturbation", type=float, default=0.05, help="tumble: off-intermediate-axis rate")
    p.add_argument("--seed", type=int, default=0, help="the generator's master seed")
    p.add_argument("--methods", nargs="+", default=["coffee", "sift"], help="coffee and baseline names")
    p.add_argument("--spp", type=int, default=4, help="samples per pixel (the reference data used 4)")
    p.add_argument("--subdivisions", type=int, default=6, help="icosphere level of the spin's body")
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads (0: leave as they are)")
    p.add_argument("--json", default=None, help="write every number here")
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the bench; prints the table and returns the results."""
    from coffee.sequence import track_sequence

    a = _parser().parse_args(argv)
    set_threads(a.threads)
    options = {"spp": a.spp, "subdivisions": a.subdivisions, "step_deg": a.step_deg, "progress": False}
    sequences = {}
    if a.turn_frames:
        sequences[f"spin {a.turn_frames}f"] = render_sequence(
            a.root, "spin", a.turn_frames, a.size, a.seed, **options
        )
    if a.tumble_frames:
        sequences[f"tumble {a.tumble_frames}f"] = render_sequence(
            a.root, "tumble", a.tumble_frames, a.size, a.seed, perturbation=a.perturbation, **options
        )
    frontends = _frontends(a.methods, a.checkpoint)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for seq, folder in sequences.items():
        data = load_sequence(folder)
        results[seq] = {}
        for name, fe in frontends.items():
            chained, chained_ok, chain_s = chain(fe, data)
            t0 = time.perf_counter()
            est = track_sequence(fe, data.frames, data.K, data.suns)
            graph_s = time.perf_counter() - t0
            r = score(est, chained, chained_ok, data)
            r.update(chain_s=chain_s, graph_s=graph_s, timings=est.timings, folder=str(folder))
            results[seq][name] = r
            print(
                f"{seq} {name}: {json.dumps({k: v for k, v in r.items() if not isinstance(v, list)})}",
                flush=True,
            )
    print(format_table(results))
    machine = f"{platform.processor() or platform.machine()}, {a.threads} thread(s)"
    print(f"{a.size} px, {a.step_deg:g} deg a frame, seed {a.seed}; {machine}")
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "results": results}, indent=1))
    return results


if __name__ == "__main__":
    main()
