"""Validation curves of training runs, from their Lightning CSV logs: a figure and a markdown table.

    python docs/results/plot_curves.py --run paper=RUN_A --run lightglue=RUN_B \
        --out docs/images/finetune_loss.png [--metric val/precision@100] [--x step]

``RUN`` is a run directory of ``python -m coffee.train`` (``hydra.run.dir``); every ``logs/version_*/
metrics.csv`` under it is read, so a resumed run's logs join up. The table gives the metric per epoch
(its last logged value in that epoch), or with ``--x step`` per optimiser step, which keeps every
validation of a run that validates more than once an epoch (``trainer.val_check_interval``).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_curve(run: Path, metric: str, x: str = "epoch") -> dict[int, float]:
    """Epoch (or step) -> the last logged value of ``metric`` there, over every log version of a run."""
    files = sorted(run.glob("logs/version_*/metrics.csv"))
    if not files:
        raise SystemExit(f"no logs/version_*/metrics.csv under {run}")
    curve: dict[int, float] = {}
    for path in files:
        with path.open() as f:
            for row in csv.DictReader(f):
                if row.get(metric) and row.get(x):
                    curve[int(row[x])] = float(row[metric])
    return curve


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR, once per run")
    parser.add_argument("--metric", default="val/precision@100")
    parser.add_argument("--out", type=Path, default=None, help="PNG of the curves")
    parser.add_argument("--x", choices=("epoch", "step"), default="epoch", help="the curves' abscissa")
    parser.add_argument("--baseline", type=float, default=None, help="a horizontal line (e.g. the start)")
    args = parser.parse_args(argv)
    curves = {}
    for spec in args.run:
        name, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"--run takes NAME=RUN_DIR, got {spec!r}")
        curves[name] = read_curve(Path(path), args.metric, args.x)
    epochs = sorted({e for c in curves.values() for e in c})
    print(f"| {args.x} | {' | '.join(curves)} |")
    print("|---|" + "---|" * len(curves))
    for e in epochs:
        cells = [f"{c[e]:.4f}" if e in c else "" for c in curves.values()]
        print(f"| {e} | {' | '.join(cells)} |")
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
        for name, c in curves.items():
            ax.plot(sorted(c), [c[e] for e in sorted(c)], marker="o", label=name)
        if args.baseline is not None:
            ax.axhline(args.baseline, color="grey", ls="--", lw=1, label="start")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel(args.x)
        ax.set_ylabel(args.metric)
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
