"""The paper's figures with matplotlib's Agg backend: PR curves, pixel error, trade-off, bias, matches."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["all_plots", "plot_matches", "results_plots", "slug"]


def _pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _available(results: dict[str, Any]):
    return [(n, m) for n, m in results["methods"].items() if not m.get("unavailable")]


def _num(v) -> float:
    """A metric as a float: results.json stores nan as null."""
    return math.nan if v is None else float(v)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def plot_pr_curves(results: dict[str, Any], path: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 4.5))
    for name, m in _available(results):
        c = m["pr_curve"]
        ax.plot(c["recall"], c["precision"], label=f"{name} (AUC {100 * _num(m['pr_auc']):.1f}%)")
    ax.set(xlabel="Recall", ylabel="Precision", xlim=(0, 1), ylim=(0, 1.02), title="Precision-recall")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_pixel_error(results: dict[str, Any], path: Path) -> Path:
    counts = results["meta"]["pixel_counts"]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 4.5))
    for name, m in _available(results):
        ax.plot(counts, [_num(m["median_pixel_error"][str(n)]) for n in counts], marker="o", ms=3, label=name)
    ax.set(xscale="log", xlabel="Number of matches", ylabel="Median pixel error [px]", title="Pixel error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_tradeoff(results: dict[str, Any], path: Path) -> Path:
    k = str(max(results["meta"]["pose_ks"]))
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.8))
    # A dozen methods outrun one colour cycle: 10 colours by 7 markers tell 70 apart, and each point carries
    # its name.
    colours, markers = plt.get_cmap("tab10").colors, "osD^vP*"
    for i, (name, m) in enumerate(_available(results)):
        fps, err = _num(m["fps"]), _num(m["rotation_error"][k]["mean"])
        if math.isfinite(fps) and math.isfinite(err):
            style = {"color": colours[i % len(colours)], "marker": markers[i % len(markers)]}
            ax.scatter([fps], [err], s=40, label=name, edgecolors="black", **style)
            ax.annotate(name, (fps, err), textcoords="offset points", xytext=(4, 3), fontsize=6)
    ax.set(
        xscale="log",
        xlabel="Framerate (fps)",
        ylabel=f"Rotation error [rad], K={k}",
        title="Runtime-accuracy",
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6)
    return _save(fig, path)


def plot_pose_check_tradeoff(grid: list, sets: list[str], kept: tuple[float, float], path: Path) -> Path:
    """The not-determined rule's trade-off (``python -m coffee.eval.calibrate pose-check``): for each
    (inlier ratio, agreement) threshold pair, the pairs without a pose against the wrong poses returned as
    found, pooled over the sets; the rule kept is ringed."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    by_agreement: dict[float, list] = {}
    for ratio, agreement, wrong, none, _ in grid:
        by_agreement.setdefault(agreement, []).append((none, wrong, ratio))
    for agreement, points in sorted(by_agreement.items()):
        points.sort(key=lambda p: p[2])
        ax.plot([100 * p[0] for p in points], [100 * p[1] for p in points], "o-", ms=3,
                label=f"agreement >= {agreement:.2f}")  # fmt: skip
    for ratio, agreement, wrong, none, _ in grid:
        if (ratio, agreement) == kept:
            ax.scatter([100 * none], [100 * wrong], s=160, facecolors="none", edgecolors="black", zorder=3)
            ax.annotate(f"ratio >= {ratio:.2f}", (100 * none, 100 * wrong), xytext=(6, 6),
                        textcoords="offset points", fontsize=7)  # fmt: skip
    ax.axhline(0.5, color="grey", lw=0.8, ls="--")
    ax.set(
        xlabel="pairs without a pose (%)",
        ylabel="more than 10 deg off, returned as found (%)",
        title=f"Not determined: the trade-off on {len(sets)} validation sets (lines: inlier ratio 0 to 0.9)",
    )
    ax.title.set_fontsize(8)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6)
    return _save(fig, path)


def plot_bias(results: dict[str, Any], path: Path) -> Path:
    ks = results["meta"]["pose_ks"]
    plt = _pyplot()
    fig, axes = plt.subplots(len(ks), 1, figsize=(6, 2.6 * len(ks)), squeeze=False)
    for ax, k in zip(axes[:, 0], ks):
        for name, m in _available(results):
            e = m["rotation_error"][str(k)]["per_pair"]
            ax.plot(np.arange(len(e)), e, marker=".", label=name)
        ax.set(xlabel="Pair along the sequence", ylabel="Rotation error [rad]", title=f"Pose error, K={k}")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path)


def plot_matches(example: dict[str, Any], name: str, path: Path, max_lines: int = 100) -> Path:
    """Side-by-side images with the ``max_lines`` best matches: green correct, red wrong."""
    im0, im1 = example["image0"], example["image1"]
    h = max(im0.shape[0], im1.shape[0])
    canvas = np.zeros((h, im0.shape[1] + im1.shape[1]), np.float32)
    canvas[: im0.shape[0], : im0.shape[1]] = im0
    canvas[: im1.shape[0], im0.shape[1] :] = im1
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.2))
    ax.imshow(canvas, cmap="gray", vmin=0, vmax=1)
    m, s, c = example["matches"], example["scores"], example["correct"]
    order = np.argsort(-np.asarray(s), kind="stable")[:max_lines]
    k0, k1 = example["kpts0"], example["kpts1"]
    for idx in order:
        i, j = m[idx]
        x0, y0 = k0[i]
        x1, y1 = k1[j]
        ax.plot([x0, x1 + im0.shape[1]], [y0, y1], color="lime" if c[idx] else "red", lw=0.6)
    n_ok = int(np.asarray(c)[order].sum()) if len(order) else 0
    ax.set_title(f"{name}: {n_ok}/{len(order)} of the best matches correct")
    ax.axis("off")
    return _save(fig, path)


def results_plots(results: dict[str, Any], out_dir: Path) -> list[Path]:
    """The figures drawn from ``results`` alone (a results.json will do): PR, pixel error, trade-off, bias."""
    out = Path(out_dir)
    return [
        plot_pr_curves(results, out / "pr_curves.png"),
        plot_pixel_error(results, out / "pixel_error.png"),
        plot_tradeoff(results, out / "runtime_accuracy.png"),
        plot_bias(results, out / "rotation_bias.png"),
    ]


def all_plots(results: dict[str, Any], records: dict[str, Any], out_dir: Path) -> list[Path]:
    """Every figure into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    paths = results_plots(results, out)
    for name, rec in records.items():
        if rec.example is not None:
            paths.append(plot_matches(rec.example, name, out / f"matches_{slug(name)}.png"))
    return paths


def slug(name: str) -> str:
    """A method's name as it appears in its figure's file name (``DISK+LightGlue`` -> ``disk_lightglue``)."""
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower()
