"""A picture of a few pairs of a split: both images and both depth maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coffee.data.dataset import AsteroidPairs

__all__ = ["plot_samples"]


def plot_samples(
    root: str | Path, splits: tuple[str, ...] = ("train",), per_split: int = 3, out: str | Path = ""
):
    """Plot ``per_split`` pairs of each split as rows of image0, image1, depth0, depth1; save to ``out``.

    Returns:
        The matplotlib figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(s, i) for s in splits for i in range(min(per_split, len(AsteroidPairs(root, s))))]
    fig, axes = plt.subplots(len(rows), 4, figsize=(10, 2.6 * len(rows)), squeeze=False)
    for r, (split, i) in enumerate(rows):
        ds = AsteroidPairs(root, split)
        s = ds[i]
        pair = ds.pairs[i]
        for c, key in enumerate(("image0", "image1", "depth0", "depth1")):
            ax = axes[r, c]
            a = s[key][0].numpy()
            if key.startswith("depth"):
                valid = a > 0
                shown = np.where(valid, a, np.nan)
                ax.imshow(shown, cmap="viridis")
            else:
                ax.imshow(a, cmap="gray", vmin=0.0, vmax=1.0)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(f"{split} #{i}\n{pair['angle_deg']:.1f} deg", fontsize=8)
            if r == 0:
                ax.set_title(key, fontsize=9)
    fig.tight_layout()
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    return fig
