"""The figure of a sequence estimate: attitude residuals along the sequence, and the spin axis."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coffee.geometry.rotation import rotation_error
from coffee.sequence.spin import spin_rotations

__all__ = ["plot_sequence"]


def plot_sequence(est, path: str | Path, truth: np.ndarray | None = None, title: str = "") -> Path:
    """Draw a :class:`~coffee.sequence.SequenceEstimate`: residuals along the sequence and the spin axis.

    Left: each graph edge's rotation residual after the solve at its later frame (sequential, keyframe and
    loop-closure edges apart), the angle between the graph's and the chained attitudes, and the angle
    between the graph's attitudes and the fitted uniform spin's; with ``truth`` (N,3,3), the chained and
    graph attitudes' errors against it. Right: the spin axis in the camera frame of frame 0, seen along the
    optical axis (x right, y down), with its tilt out of the image plane and the rate.

    Args:
        est: the estimate.
        path: the PNG to write.
        truth: (N,3,3) true attitudes, or None.
        title: the figure's title.

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    N = len(est.ok)
    idx = np.arange(N)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.6), gridspec_kw={"width_ratios": [2.4, 1]})
    styles = {"sequential": ("tab:blue", "."), "keyframe": ("tab:green", "^"), "loop": ("tab:red", "*")}
    for kind, (colour, marker) in styles.items():
        rows = [(e.j, r) for e, r in zip(est.edges, est.edge_residuals_deg) if e.kind == kind]
        if rows:
            j, r = np.asarray(rows).T
            ax.scatter(
                j, r, c=colour, marker=marker, s=40 if kind == "loop" else 14, label=f"{kind} edge residual"
            )
    if est.chained_rotations is not None:
        gap = np.degrees(rotation_error(est.rotations, est.chained_rotations))
        ax.plot(idx[est.ok], gap[est.ok], c="0.5", lw=1, label="graph vs chained")
    if np.isfinite(est.spin_rate):
        spin = np.degrees(rotation_error(est.rotations, spin_rotations(est.spin_axis, est.spin_rate, N)))
        ax.plot(idx[est.ok], spin[est.ok], c="tab:purple", lw=1, ls="--", label="graph vs fitted spin")
    if truth is not None:
        ax.plot(idx, np.degrees(rotation_error(est.chained_rotations, truth)), c="k", lw=1, ls=":",
                label="chained error")  # fmt: skip
        ax.plot(idx, np.degrees(rotation_error(est.rotations, truth)), c="k", lw=1.5, label="graph error")
    for k in idx[~est.ok]:
        ax.axvline(k, c="tab:orange", alpha=0.3, lw=3)
    ax.set_xlabel("frame")
    ax.set_ylabel("degrees")
    ax.set_title(f"{N} frames, {int(est.ok.sum())} with an attitude, {len(est.loop_closures)} loop closures")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    circle = np.linspace(0, 2 * np.pi, 200)
    ax2.plot(np.cos(circle), np.sin(circle), c="0.7", lw=1)
    ax2.set_aspect("equal")
    ax2.set_xlim(-1.3, 1.3)
    ax2.set_ylim(1.3, -1.3)  # image y down
    ax2.axhline(0, c="0.85", lw=0.5)
    ax2.axvline(0, c="0.85", lw=0.5)
    if np.isfinite(est.spin_rate):
        a = est.spin_axis
        ax2.annotate(
            "", xy=(a[0], a[1]), xytext=(0, 0), arrowprops={"arrowstyle": "->", "lw": 2, "color": "tab:red"}
        )
        std = "" if est.spin is None else f" +- {np.degrees(est.spin.axis_std_rad):.3f}"
        tilt = np.degrees(np.arcsin(np.clip(a[2], -1, 1)))
        ax2.set_title(
            f"spin axis (camera 0, x right, y down)\n{tilt:+.1f}{std} deg out of the image plane\n"
            f"{np.degrees(est.spin_rate):.4f} deg a frame",
            fontsize=9,
        )
    else:
        ax2.set_title("spin axis: not determined", fontsize=9)
    ax2.set_xlabel("x")
    ax2.set_ylabel("y")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
