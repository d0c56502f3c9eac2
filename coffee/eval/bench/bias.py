"""``python -m coffee.bench bias``: the paper's bias experiment, COFFEE's signed rotation error beside SIFT's.

The paper ("bias" figures) renders a rotating body with little surface roughness and a few large features
and reports that SIFT + RANSAC five-point has a strong bias of -0.18 rad there, because the self-cast
shadows it tracks stay with the sun instead of turning with the body; COFFEE, which keys on the points that
cast the shadows, is meant to be free of it. This benchmark reproduces the setting with the generator's
``bias`` split (``coffee.data.generate``): ``shapes.FEW_LARGE_FEATURES`` (roughness 2, the paper's least; a
dozen large craters and a dozen large boulders, nothing smaller) in a steady spin of ``--step-deg`` per
frame about a fixed axis (the image's up, tipped 20 degrees towards the camera), the camera and the sun
fixed (75 degrees phase, from the side): every pair k = (frame k, frame k+1) has the same true rotation.
Frames are cached under ``--root`` (one folder per recipe), so a rerun only measures. On every pair:

- COFFEE: ``Coffee.from_pretrained(--checkpoint).relative_pose(image0, image1, K, sun0, sun1)``, the path a
  user calls;
- SIFT: ``build_method("sift")`` (2048 keypoints, Lowe ratio 0.8), the ``--pose-k`` best matches into
  ``coffee.geometry.estimate_relative_pose`` (MAGSAC, 1 px), as ``coffee.bench cameras`` and
  ``coffee.evaluate`` do.

The signed rotation error of a pair (`signed_rotation_error`) is the component of the error rotation
``R_err = R_est R_gt^T`` along the true rotation's axis ``a`` (``R_gt = Rot(a, theta)``, ``theta > 0``):
``e = a . log(R_err)``, in degrees. For an error about that axis alone it is exactly the estimated minus
the true angle of rotation about it, so a negative ``e`` means the estimate turned less than the body did
(the shadow lag); error about axes perpendicular to ``a`` does not enter. Here ``a`` is the spin axis in
every pair, so ``e`` is also the error's component along the spin axis. Per method the table gives the
pairs without a pose (counted, drawn as crosses at zero in the figure, and left out of the means below),
the poses within 5 degrees (geodesic), the bias (mean ``e`` over the pairs with a pose), its standard error
(sample std / sqrt(n); successive pairs share a frame, so it is optimistic), the median and mean absolute
``e``, the mean geodesic error (``coffee.geometry.rotation_error``, every axis) and the bias when a pair
without a pose counts as the identity (``e = -theta``: a tracker that keeps its last attitude,
``coffee.evaluate``'s rule). The figure's dotted line is that ``-theta``: where an estimate of "no motion"
lands.

One sequence of 31 pairs sharing their frames is one body and one start attitude, and its bias depends on
them. ``--seed`` takes several seeds: each is a sequence of its own (another body, another start), measured
and tabled as above, and then pooled (`pool_sequences`): every pair of every sequence in one table, and, since
pairs within a sequence are not independent, the bias taken per sequence, its mean over the sequences with
the standard error across them (std / sqrt(sequences)), and the same for COFFEE's bias minus SIFT's
sequence by sequence, with the number of sequences where COFFEE's bias is the smaller in magnitude.

Where a bias comes from, on the same frames and solvers: ``--oracle 0.5 1`` adds each method with only
those of its matches that the ground truth (depth and the true pose) puts within 0.5, or 1, px of the
frames from their partner (``coffee.eval.pose_runs.run_coffee_oracle`` for COFFEE's selected matches,
``run_baseline``'s ``oracle_px`` for SIFT's): its wrong matches rejected perfectly, what
is left is the localisation of the right ones and the geometry. ``--ceiling`` adds every pair of COFFEE's
keypoints that the ground truth matches (``run_coffee_ceiling``: within 1 px of its working frame, as in
training), a perfect matcher for its detector: the bias its keypoints themselves carry. These rows are
bounds, not methods: the figure and the COFFEE - SIFT difference stay with the two as users run them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coffee.data.dataset import AsteroidPairs
from coffee.data.generate import GenerateOptions, generate_split, plan_split
from coffee.eval.pose_runs import (
    GOOD_DEG,
    MethodRun,
    add_pose_refine_argument,
    format_cell,
    no_pose_lines,
    pose_refine_note,
    run_baseline,
    run_coffee,
    run_coffee_ceiling,
    run_coffee_oracle,
)
from coffee.eval.timing import set_threads
from coffee.geometry.rotation import rotation_vector
from coffee.pipeline import Coffee
from coffee.weights import default_checkpoint, weights_digest

__all__ = [
    "DEFAULT_FRAMES",
    "bias_summary",
    "format_pooled",
    "format_table",
    "main",
    "plot_signed_errors",
    "pool_sequences",
    "render_sequence",
    "signed_errors",
    "signed_rotation_error",
]

DEFAULT_FRAMES = 32
MARKER = "bias-table"  # the section of the generated page that the results page includes


def signed_rotation_error(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """The error rotation's component along the true rotation axis, in radians (see the module docstring).

    ``a . log(R_est R_gt^T)`` with ``a`` the unit axis of ``R_gt`` (rotation angle in (0, pi)): positive
    when the estimate turned further about ``a`` than the truth, negative when it turned less.
    ``R_est = Rot(a, theta + eps)`` gives ``eps`` exactly; ``R_est = Rot(b, delta) R_gt`` with ``b`` normal
    to ``a`` gives 0; the identity (no motion found) gives ``-theta``.

    Args:
        R_est: (3,3) estimated rotation (camera 0 to camera 1).
        R_gt: (3,3) true rotation.

    Returns:
        The signed error in radians, in [-pi, pi].

    Raises:
        ValueError: for a wrong shape, or a true rotation too close to the identity to have an axis.
    """
    R_est, R_gt = np.asarray(R_est, np.float64), np.asarray(R_gt, np.float64)
    if R_est.shape != (3, 3) or R_gt.shape != (3, 3):
        raise ValueError(f"need (3,3) rotations, got {R_est.shape} and {R_gt.shape}")
    w = rotation_vector(R_gt)
    theta = float(np.linalg.norm(w))
    if theta < 1e-6:
        raise ValueError(f"the true rotation ({theta:.2e} rad) is too small to define a rotation axis")
    return float(rotation_vector(R_est @ R_gt.T) @ (w / theta))


def signed_errors(run: MethodRun, no_pose_as_identity: bool = False) -> np.ndarray:
    """(pairs,) signed errors in degrees of a `MethodRun`: NaN where there is no pose, or ``-theta`` with
    ``no_pose_as_identity``."""
    out = []
    for R, R_gt in zip(run.R_est, run.R_gt):
        if R is None and not no_pose_as_identity:
            out.append(math.nan)
        else:
            out.append(math.degrees(signed_rotation_error(np.eye(3) if R is None else R, R_gt)))
    return np.asarray(out, np.float64)


def bias_summary(run: MethodRun) -> dict[str, float]:
    """Bias, standard error, median, mean |e|, geodesic mean (degrees, over pairs with a pose) and counts."""
    e = signed_errors(run)
    ok = np.isfinite(e)
    n = int(ok.sum())
    nan = math.nan
    geo = np.asarray(run.rotation_error_deg)[ok]
    bias = float(e[ok].mean()) if n else nan
    return {
        "pairs": len(e),
        "no_pose": len(e) - n,
        "good": int((geo < GOOD_DEG).sum()),
        "bias_deg": bias,
        "bias_rad": math.radians(bias) if n else nan,
        "stderr_deg": float(e[ok].std(ddof=1) / math.sqrt(n)) if n > 1 else nan,
        "median_deg": float(np.median(e[ok])) if n else nan,
        "mean_abs_deg": float(np.abs(e[ok]).mean()) if n else nan,
        "geodesic_mean_deg": float(geo.mean()) if n else nan,
        "bias_no_pose_identity_deg": float(signed_errors(run, no_pose_as_identity=True).mean())
        if len(e)
        else nan,
        "true_angle_deg": float(np.mean(run.true_angle_deg)) if len(e) else nan,
        "mean_matches": float(np.mean(run.matches)) if run.matches else nan,
        "ms_per_pair": 1e3 * float(np.mean(run.seconds)) if run.seconds else nan,
    }


def format_table(runs: Sequence[MethodRun]) -> str:
    """One row per method: the bias and its spread, the failures, then the no-pose reasons."""
    good = f"<{GOOD_DEG:g}deg"
    # (title, bias_summary key, width, decimals; None for a count)
    columns = [
        ("pairs", "pairs", 5, None),
        ("no pose", "no_pose", 7, None),
        (good, "good", 6, None),
        ("bias", "bias_deg", 7, 2),
        ("s.e.", "stderr_deg", 5, 2),
        ("bias rad", "bias_rad", 8, 4),
        ("median", "median_deg", 7, 2),
        ("mean|e|", "mean_abs_deg", 7, 2),
        ("geodesic", "geodesic_mean_deg", 8, 2),
        ("bias*", "bias_no_pose_identity_deg", 7, 2),
        ("matches", "mean_matches", 7, 1),
        ("ms/pair", "ms_per_pair", 7, 0),
    ]
    names = [_name(run) for run in runs]
    width = max([14, *map(len, names)])
    head = f"{'method':<{width}} " + " ".join(f"{title:>{w}}" for title, _, w, _ in columns)
    lines = [head, "-" * len(head)]
    for run, name in zip(runs, names):
        s = bias_summary(run)
        cells = [f"{s[key]:>{w}}" if d is None else format_cell(s[key], w, d) for _, key, w, d in columns]
        lines.append(f"{name:<{width}} " + " ".join(cells))
    lines += [
        "degrees unless 'rad'; e = signed error along the true rotation axis (negative: turned less than the",
        f"body); {good}: poses within {GOOD_DEG:g} deg (geodesic); bias = mean e over the pairs with a pose,",
        "s.e. its standard error; median and mean|e| of e; geodesic: mean full rotation error; bias*: mean e",
        "with no pose counted as the identity (e = -true angle); matches: a pair's mean (a bound's: those",
        "it keeps); ms/pair: 2 frames described + match + pose",
    ]
    if any(" within " in name or "ground-truth" in name for name in names):
        lines += [
            "matches within X px: only the method's matches that the ground truth (depth, pose) puts",
            "within X px of the frames from their partner, into the same solver (its wrong matches",
            "rejected perfectly); COFFEE's keypoints, ground-truth matches: every pair of its keypoints",
            "the ground truth matches (within 1 px of its working frame, as in training), a perfect",
            "matcher for this detector. Bounds, not methods",
        ]
    lines += no_pose_lines((run.method, run) for run in runs)
    return "\n".join(lines)


def _name(run: MethodRun) -> str:
    return "SIFT + MAGSAC" if run.method == "SIFT" else run.method


def _mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (std / sqrt(n)) of the finite values; NaN where there are too few."""
    v = np.asarray([x for x in values if math.isfinite(x)], np.float64)
    mean = float(v.mean()) if len(v) else math.nan
    return mean, float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan


def pool_sequences(sequences: Sequence[Sequence[MethodRun]]) -> dict[str, Any]:
    """Several sequences' runs pooled: per method, every pair in one run and the bias sequence by sequence.

    Args:
        sequences: per sequence, the methods' runs on its pairs, in the same order in every sequence (the
            first is COFFEE, the second SIFT, as ``main`` runs them).

    Returns:
        ``runs``: per method one `MethodRun` of all pairs; ``methods``: per method name its per-sequence
        biases ``sequence_bias_deg`` (degrees; NaN where a sequence has no pose), their mean
        ``sequence_mean_deg`` and standard error ``sequence_stderr_deg`` across sequences;
        ``difference``: the first method's bias minus the second's, per sequence (``sequence_deg``), its
        mean and standard error, and ``smaller``: the sequences where the first method's bias is the
        smaller in magnitude.
    """
    if not sequences or any(len(s) != len(sequences[0]) for s in sequences):
        raise ValueError("pool_sequences needs the same methods in every sequence")
    runs, methods = [], {}
    for runs_of_method in zip(*sequences):
        pooled = MethodRun.concatenate(runs_of_method)
        runs.append(pooled)
        biases = [bias_summary(run)["bias_deg"] for run in runs_of_method]
        mean, se = _mean_se(biases)
        methods[pooled.method] = {
            "sequence_bias_deg": biases,
            "sequence_mean_deg": mean,
            "sequence_stderr_deg": se,
        }
    result: dict[str, Any] = {"sequences": len(sequences), "runs": runs, "methods": methods}
    if len(runs) > 1:
        a, b = (methods[r.method]["sequence_bias_deg"] for r in runs[:2])
        diff = [x - y for x, y in zip(a, b)]
        mean, se = _mean_se(diff)
        smaller = sum(abs(x) < abs(y) for x, y in zip(a, b) if math.isfinite(x) and math.isfinite(y))
        result["difference"] = {"sequence_deg": diff, "mean_deg": mean, "stderr_deg": se, "smaller": smaller}
    return result


def format_pooled(pooled: Mapping[str, Any]) -> str:
    """`pool_sequences`'s result as text: every pair in one table, then the bias sequence by sequence."""
    runs = pooled["runs"]
    lines = [
        f"pooled: every pair of the {pooled['sequences']} sequences",
        format_table(runs),
        "bias sequence by sequence (degrees; mean over the sequences +- its standard error across them):",
    ]
    width = max([14, *(len(_name(run)) for run in runs)])
    for run in runs:
        m = pooled["methods"][run.method]
        per = " ".join(format_cell(x, 6, 1) for x in m["sequence_bias_deg"])
        bias, se = format_cell(m["sequence_mean_deg"], 7, 2), format_cell(m["sequence_stderr_deg"], 4, 2)
        lines.append(f"  {_name(run):<{width}} {bias} +- {se}   [{per} ]")
    if "difference" in pooled:
        d, (a, b) = pooled["difference"], (run.method for run in runs[:2])
        lines.append(
            f"  {a} - {b}: {d['mean_deg']:+.2f} +- {d['stderr_deg']:.2f}; {a}'s bias the smaller in "
            f"magnitude on {d['smaller']} of {pooled['sequences']} sequences"
        )
    return "\n".join(lines)


def plot_signed_errors(
    runs: Sequence[MethodRun], path: str | Path, image: np.ndarray | None = None, title: str = ""
) -> Path:
    """The paper's bias figure: each method's signed error along the sequence, its mean, its failures.

    Args:
        runs: the methods' runs on the same pairs.
        path: the PNG to write.
        image: (H,W) first frame, drawn beside the plot when given.
        title: the plot's title.

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    panels = 2 if image is not None else 1
    fig, axes = plt.subplots(
        1, panels, figsize=(3.2 * (panels - 1) + 7.0, 3.4), gridspec_kw={"width_ratios": [1, 2.4][-panels:]}
    )
    axes = np.atleast_1d(axes)
    if image is not None:
        axes[0].imshow(image, cmap="gray", vmin=0.0, vmax=1.0)
        axes[0].set_title("frame 0", fontsize=9)
        axes[0].axis("off")
    ax = axes[-1]
    ax.axhline(0.0, color="black", lw=0.8)
    if runs and runs[0].true_angle_deg:  # where "no motion" lands: -theta, dotted
        ax.plot(
            -np.asarray(runs[0].true_angle_deg), ":", color="grey", lw=1.0, label="no motion (-true angle)"
        )
    for run, color in zip(runs, ("tab:orange", "tab:blue", "tab:green", "tab:red")):
        e = signed_errors(run)
        s = bias_summary(run)
        k = np.arange(len(e))
        label = f"{run.method}: bias {s['bias_deg']:+.2f} +- {s['stderr_deg']:.2f} deg"
        ax.plot(k, e, ".-", color=color, lw=1.0, label=label if math.isfinite(s["bias_deg"]) else run.method)
        if math.isfinite(s["bias_deg"]):
            ax.axhline(s["bias_deg"], color=color, ls="--", lw=1.0)
        failed = ~np.isfinite(e)
        if failed.any():  # shown at zero, as crosses: a pair without a pose has no signed error
            label = f"{run.method}: no pose x{int(failed.sum())}"
            ax.plot(k[failed], np.zeros(failed.sum()), "x", color=color, ms=7, mew=1.6, label=label)
    ax.set(xlabel="pair k along the sequence (frames k, k+1)", ylabel="signed rotation error [deg]")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_title(title or "Signed rotation error along the spin axis", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_sequence(
    root: str | Path,
    frames: int,
    image_size: int = 256,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    **options: Any,
) -> Path:
    """Render (or finish, or reuse) the ``bias`` split's first ``frames`` frames under ``root``.

    The folder is named after the size, the seed and a hash of the plan's shape, motion, camera and
    options, so a change of the recipe or of the generator's preset never reuses stale frames (the
    generator's resume checks only file integrity). A sequence is prefix-stable: more frames extend it.

    Args:
        root: cache root.
        frames: frames of the sequence (>= 2; pairs = frames - 1).
        image_size: square side in pixels.
        seed: the generator's master seed.
        workers: render processes.
        progress: show the generator's progress bar and summary.
        **options: ``GenerateOptions`` fields (spp, subdivisions, step_deg, ...).

    Returns:
        The dataset root (``AsteroidPairs(returned, "bias")`` reads it).
    """
    if frames < 2:
        raise ValueError(f"a sequence needs at least 2 frames, got {frames}")
    plan = plan_split("bias", 1, image_size, seed, GenerateOptions(**options, progress=False))
    recipe = {k: plan[k] for k in ("seed", "image_size", "K", "options", "shapes", "tumbling")}
    digest = hashlib.sha1(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:8]
    out = Path(root) / f"{image_size}px-seed{seed}-{digest}"
    generate_split(
        out, "bias", frames - 1, image_size, seed=seed, workers=workers, progress=progress, **options
    )
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m coffee.bench bias", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="COFFEE weights (default: the shipped reference)")
    p.add_argument("--root", default="data/bench-bias", help="render cache (one folder per recipe)")
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames of the sequence (pairs + 1)")
    p.add_argument("--size", type=int, default=256, help="image side in px (the reference trained at 256)")
    p.add_argument("--step-deg", type=float, default=12.0, help="spin between successive frames, degrees")
    p.add_argument(
        "--seed", type=int, nargs="+", default=[0],
        help="generator seed (body, start attitude); several: one sequence each, then pooled",
    )  # fmt: skip
    p.add_argument("--spp", type=int, default=4, help="samples per pixel (the reference data used 4)")
    p.add_argument("--subdivisions", type=int, default=6, help="icosphere level of the body")
    p.add_argument("--workers", type=int, default=1, help="render processes")
    p.add_argument("--pose-k", type=int, default=2000, help="SIFT: best matches given to MAGSAC")
    p.add_argument(
        "--oracle", type=float, nargs="+", default=[], metavar="PX",
        help="also each method with only its matches the ground truth puts within PX px of the frames",
    )  # fmt: skip
    p.add_argument(
        "--ceiling", action="store_true",
        help="also COFFEE's keypoints with every ground-truth match (a perfect matcher for its detector)",
    )  # fmt: skip
    add_pose_refine_argument(p)
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads (0: leave as they are)")
    p.add_argument("--plot", default=None, help="write the figure here (PNG)")
    p.add_argument("--json", default=None, help="write every per-pair number here")
    p.add_argument("--markdown", default=None, help="write the results page (markdown) here")
    p.add_argument("--quiet", action="store_true", help="no render progress")
    return p


def _weights_label(checkpoint: str | None) -> str:
    """The weights measured, with a digest of the file: the shipped reference changes as it is retrained."""
    path = Path(checkpoint) if checkpoint else default_checkpoint()
    digest = weights_digest(path) if path.is_file() else "missing"
    return f"{path.name} (sha256 {digest}{'' if checkpoint else ', the shipped reference'})"


def _describe(
    manifest: dict, args: argparse.Namespace, seeds: Sequence[int], threads: str, coffee_polishes: bool
) -> str:
    """The header of a table: the sequence(s), the weights and the machine."""
    spin = manifest["tumbling"]
    weights = _weights_label(args.checkpoint)
    pairs, seed = f"{len(manifest['pairs'])} pairs", f"seed {seeds[0]}"
    if len(seeds) > 1:
        pairs, seed = f"{len(seeds)} sequences of {pairs}", f"seeds {' '.join(str(s) for s in seeds)}"
    return (
        f"bias benchmark: {pairs} ({args.frames} frames at {args.size} px, steady "
        f"spin of {spin['step_deg']:g} deg a frame, sun fixed at {spin['phase_deg']:g} deg phase; "
        f"{seed}, spp {args.spp}, subdivisions {args.subdivisions})\nCOFFEE weights: {weights}; "
        f"{platform.machine()}, {os.cpu_count()} cores, {threads}"
        + pose_refine_note(coffee_polishes, args.pose_refine)
    )


def _per_pair(run: MethodRun) -> dict[str, list]:
    e = signed_errors(run)
    return {
        "ok": run.ok,
        "signed_error_deg": [float(x) if math.isfinite(x) else None for x in e],
        "rotation_error_deg": [g if ok else None for g, ok in zip(run.rotation_error_deg, run.ok)],
        "true_angle_deg": run.true_angle_deg,
        "matches": run.matches,
        "seconds": run.seconds,
    }


def _markdown(command: str, table: str, sequences: Sequence[str], figure: str | None, page: Path) -> str:
    """The results page: ``table`` (the one sequence's, or the pooled one) between the include markers,
    then each sequence's table when there are several."""
    fig = ""
    if figure is not None:
        rel = os.path.relpath(Path(figure).resolve(), page.resolve().parent)
        fig = f"![signed rotation error along the sequence, COFFEE and SIFT]({Path(rel).as_posix()})\n\n"
    doc = __doc__.split("\n\n", 1)[1].strip()
    return (
        "<!-- Generated by the command below (python -m coffee.bench bias); rerun it to regenerate. -->\n\n"
        "# Bias: the paper's bias experiment\n\n"
        f"```bash\n{command}\n```\n\n"
        f"<!-- --8<-- [start:{MARKER}] -->\n"
        f"```\n{table}\n```\n"
        f"<!-- --8<-- [end:{MARKER}] -->\n\n"
        f"{fig}"
        + ("## Each sequence\n\n" + "".join(f"```\n{t}\n```\n\n" for t in sequences) if sequences else "")
        + "## What is measured\n\n"
        f"{doc}\n"
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print the table, and return its numbers (also written with ``--json``)."""
    import cv2

    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    if args.frames < 2:
        raise SystemExit("--frames must be at least 2 (one pair)")
    set_threads(args.threads)
    options = {"spp": args.spp, "subdivisions": args.subdivisions, "step_deg": args.step_deg}
    model = Coffee.from_pretrained(args.checkpoint)
    threads = f"torch threads {torch.get_num_threads()}, cv2 threads {cv2.getNumThreads()}"
    texts, sequences, per_seed = [], [], []
    for seed in args.seed:
        t0 = time.perf_counter()
        root = render_sequence(
            args.root, args.frames, args.size, seed, args.workers, progress=not args.quiet, **options
        )
        if not args.quiet:
            print(f"frames ready in {time.perf_counter() - t0:.1f} s ({root})")
        ds = AsteroidPairs(root, "bias")
        samples = [ds[i] for i in range(args.frames - 1)]
        runs = [
            run_coffee(model, samples),
            run_baseline(samples, "sift", args.pose_k, refine=args.pose_refine),
        ]
        for px in args.oracle:
            runs.append(run_coffee_oracle(model, samples, px, frame_pixels=True))
            runs.append(run_baseline(samples, "sift", args.pose_k, refine=args.pose_refine, oracle_px=px))
        if args.ceiling:
            runs.append(run_coffee_ceiling(model, samples)[0])
        text = f"{_describe(ds.manifest, args, [seed], threads, model.pose_refine)}\n{format_table(runs)}"
        print(text)
        if args.plot and not sequences:  # the first sequence's figure
            first = samples[0]["image0"].squeeze().numpy()
            plot_signed_errors(
                runs[:2],  # the methods as users run them
                args.plot,
                first,
                f"{len(samples)} pairs, {args.step_deg:g} deg spin a frame, seed {seed}",
            )
        texts.append(text)
        sequences.append(runs)
        manifest = ds.manifest
        sequence = {"root": str(root), "spin": manifest["tumbling"], "shape": manifest["shapes"][0]}
        methods = {r.method: {**bias_summary(r), "reasons": dict(r.reasons), **_per_pair(r)} for r in runs}
        per_seed.append({"seed": seed, "sequence": sequence, **methods})
    result: dict[str, Any] = {"args": vars(args), **per_seed[0]}
    table, each = texts[0], []  # the page's included table, and each sequence's after it
    if len(sequences) > 1:  # the top level holds the pooled numbers, each sequence's are under "sequences"
        result = {"args": vars(args), "sequences": per_seed}
        pooled = pool_sequences(sequences)
        table = (
            f"{_describe(ds.manifest, args, args.seed, threads, model.pose_refine)}\n{format_pooled(pooled)}"
        )
        print(table)
        for run in pooled["runs"]:
            result[run.method] = {
                **bias_summary(run),
                "reasons": dict(run.reasons),
                **pooled["methods"][run.method],
            }
        result["difference"] = pooled["difference"]
        each = texts
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    if args.markdown:
        page = Path(args.markdown)
        command = " ".join(["python -m coffee.bench bias", *argv])
        page.write_text(_markdown(command, table, each, args.plot, page))
    return result


if __name__ == "__main__":
    main()
