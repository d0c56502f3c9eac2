"""Figures of the documentation that the notebooks explain: ``python notebooks/make_figures.py``.

Writes ``docs/images/light_direction.png``: the image direction in which sunlight travels, for the sun
behind the camera (``D_z > 0``, the rays' images converge on the vanishing point ``K D``), at 90 degrees
phase (``D_z = 0``, parallel: the vanishing point at infinity) and in front of it (``D_z < 0``, they spread
from it). Computed by ``coffee.geometry.light``; nothing is drawn by hand.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from coffee.data.render import intrinsics
from coffee.geometry import light_direction_at, vanishing_point

ROOT = Path(__file__).resolve().parents[1]


def sun_at(phase_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector towards the sun at ``phase_deg`` from the direction towards the camera, (0, 0, -1)."""
    a, b = np.radians(phase_deg), np.radians(azimuth_deg)
    return np.cos(a) * np.array([0.0, 0.0, -1.0]) + np.sin(a) * np.array([np.cos(b), np.sin(b), 0.0])


def light_direction_figure(path: Path, size: int = 256, phases=(35.0, 90.0, 145.0), azimuth: float = 20.0):
    K = torch.as_tensor(intrinsics(size), dtype=torch.float64)[None]
    grid = np.stack(np.meshgrid(np.linspace(0, size - 1, 9), np.linspace(0, size - 1, 9)), -1).reshape(
        1, -1, 2
    )
    pts = torch.as_tensor(grid, dtype=torch.float64)
    fig, axes = plt.subplots(1, len(phases), figsize=(4.2 * len(phases), 4.0))
    for ax, phase in zip(axes, phases):
        sun = torch.as_tensor(sun_at(phase, azimuth))[None]
        v = vanishing_point(K, sun)[0].numpy()
        d = light_direction_at(vanishing_point(K, sun), pts)[0].numpy()
        ax.add_patch(plt.Rectangle((-0.5, -0.5), size, size, fill=False, color="k", lw=1.2))
        finite = abs(v[2]) > 1e-9
        for q, dq in zip(grid[0], d):
            if finite:
                vp = v[:2] / v[2]
                ax.plot([q[0], vp[0]], [q[1], vp[1]], color="0.85", lw=0.6, zorder=0)
            ax.annotate(
                "", q + 0.07 * size * dq, q, arrowprops={"arrowstyle": "->", "color": "C1", "lw": 1.2}
            )
        if finite:
            ax.plot(*(v[:2] / v[2]), "r*", ms=14)
            where = "towards" if v[2] > 0 else "away from"
            ax.set_title(f"phase {phase:.0f}°, $D_z$ = {v[2]:+.2f}: {where} $K D$", fontsize=10)
        else:
            ax.set_title(f"phase {phase:.0f}°, $D_z$ = 0: parallel, $(K D)_{{1:2}}$", fontsize=10)
            ax.set_xlim(-0.3 * size, 1.3 * size)
            ax.set_ylim(-0.1 * size, 1.1 * size)
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.set_xlabel("x [px]")
    axes[0].set_ylabel("y [px]")
    title = f"Light direction $d(p) \\propto v_{{h,1:2}} - v_{{h,3}}\\,p$ on a {size}x{size} frame"
    fig.suptitle(title + ", 30° field of view (frame outlined; red star: the vanishing point)", fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    args = parser.parse_args(argv)
    print(light_direction_figure(args.out / "light_direction.png"))


if __name__ == "__main__":
    main()
