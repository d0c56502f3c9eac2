"""The documentation's figure and the notebooks' stored outputs.

``python notebooks/make_figures.py`` writes ``docs/images/light_direction.png``: the image direction in
which sunlight travels, for the sun behind the camera (``D_z > 0``, the rays' images converge on the
vanishing point ``K D``), at 90 degrees phase (``D_z = 0``, parallel: the vanishing point at infinity) and
in front of it (``D_z < 0``, they spread from it). Computed by ``coffee.geometry.light``; nothing is drawn
by hand.

``python notebooks/make_figures.py --notebooks [NAME ...]`` runs the notebooks (all, or the named ones)
top to bottom in a fresh kernel and stores them in place with their outputs, so that their figures show
without running anything. ``tests/test_notebooks.py`` runs them with the same :func:`execute_notebook`,
at the small sizes of ``COFFEE_NB_FAST=1``, into a temporary copy.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from coffee.data.render import intrinsics
from coffee.geometry import light_direction_at, vanishing_point

if TYPE_CHECKING:
    import nbformat

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = Path(__file__).resolve().parent
FIGURE_DPI = 80  # of the notebooks' stored figures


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


def notebook_names() -> list[str]:
    """The notebooks of this folder, in reading order."""
    return sorted(p.name for p in NOTEBOOKS.glob("*.ipynb"))


def execute_notebook(
    src: Path,
    dst: Path | None = None,
    *,
    fast: bool = False,
    data_dir: Path | None = None,
    timeout: int = 600,
) -> nbformat.NotebookNode:
    """Run the notebook ``src`` top to bottom in a fresh ``python3`` kernel and write it, with its outputs, to
    ``dst`` (default: ``src`` itself, in place). Raises on the first cell error, before writing anything.

    The kernel runs in ``dst``'s folder with this process's environment, plus ``COFFEE_NB_FAST`` (the
    notebooks' small sizes when ``fast``) and ``COFFEE_NB_DATA=data_dir`` (default: a temporary folder,
    removed afterwards), so that nothing rendered lands in the checkout. ``COFFEE_CHECKPOINT`` is passed on
    if set. Cells are not timed and the kernel's version is not recorded, so that a rerun diffs only where
    an output changed. Returns the executed notebook.
    """
    import nbclient
    import nbformat

    dst = src if dst is None else dst
    nb = nbformat.read(src, as_version=4)
    language_info = nb.metadata.get("language_info", {"name": "python"})
    figure_kwargs = {"bbox_inches": "tight", "dpi": FIGURE_DPI}
    with tempfile.TemporaryDirectory(prefix="coffee_nb_") as tmp:
        env = {**os.environ, "COFFEE_NB_FAST": "1" if fast else "0", "COFFEE_NB_DATA": str(data_dir or tmp)}
        client = nbclient.NotebookClient(
            nb,
            timeout=timeout,
            kernel_name="python3",
            record_timing=False,
            # Figures at a modest resolution, so that the stored notebooks stay small.
            extra_arguments=[f"--InlineBackend.print_figure_kwargs={figure_kwargs!r}"],
            resources={"metadata": {"path": str(dst.parent)}},
        )
        client.execute(env=env)
    nb.metadata["language_info"] = language_info
    nbformat.validate(nb)
    nbformat.write(nb, dst)
    return nb


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    parser.add_argument(
        "--notebooks",
        nargs="*",
        metavar="NAME",
        help="run these notebooks (none named: all) and store them with their outputs, instead of the figure",
    )
    parser.add_argument("--fast", action="store_true", help="with --notebooks: the small sizes of CI")
    args = parser.parse_args(argv)
    if args.notebooks is None:
        print(light_direction_figure(args.out / "light_direction.png"))
        return
    for name in args.notebooks or notebook_names():
        start = time.perf_counter()
        execute_notebook(NOTEBOOKS / Path(name).name, fast=args.fast)
        print(f"{name}: {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
