"""Assemble docs/results/results.md from `python -m coffee.evaluate` run directories and bench logs.

    python docs/results/make_results.py --test RUN_DIR [RUN_DIR ...] --benchmark RUN_DIR [RUN_DIR ...] \
        [--metrics CSV ...] --bench "COMMAND=LOG" [--bench "COMMAND=LOG" ...]

A split may come from several evaluate runs of the same pairs (e.g. one for the baselines, one for COFFEE),
so that a new COFFEE model needs only its own run redone: their methods are combined into one table, in the
order of the runs. Runs that disagree on the pairs (split, number of pairs, data root, manifest hash) or on
what is measured (K, pose solver, thresholds), or that both hold a method, are refused. The combined
``results.json`` and the tables and figures drawn from it (:func:`coffee.eval.report.markdown_tables`,
:func:`coffee.eval.plots.results_plots`) go under ``docs/results/<split>/`` with each run's drawn matches;
each bench log is quoted verbatim under the command that wrote it, and the reference run's validation curve
is plotted from its Lightning CSV log. Nothing here computes a new number: it only gathers what the commands
printed and logged.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import re
import shlex
import shutil
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
TITLES = {
    "test": "Test split: procedural asteroids, random 5-30 degree rotations",
    "benchmark": "Benchmark split: the enhanced Apophis model tumbling (successive frames)",
}
# The pairs a run measured on: runs to combine must agree on every one.
PAIRS = ("split", "num_pairs", "data_root", "manifest_sha256")
# What a run measured: runs to combine must agree too, or their columns would not mean the same.
MEASURES = ("ks", "pose_ks", "pixel_counts", "pose_method", "pose_threshold_px", "gt_threshold_px")
# Matches drawn in the page, where a run drew them (coffee.eval.plots.slug of the method's name).
DRAWN = {"coffee": "COFFEE", "sift": "SIFT", "disk_lightglue": "DISK+LightGlue"}


def combine_runs(runs: list[Path], split: str) -> dict[str, Any]:
    """One results dict from the ``results.json`` of several evaluate runs of ``split``.

    Meta fields that are not checked take the non-null value of the runs (``checkpoint`` is null in a
    run without COFFEE); where the runs' values differ they are joined with `` | ``. ``tuning`` is merged.
    ``meta.runs`` lists the run directories.

    Raises:
        SystemExit: a run without results.json, of another split, without the pair fields (made before
            coffee.evaluate recorded them), on other pairs or measures, or with a method another run has.
    """
    loaded = []
    for run in runs:
        path = run / "results.json"
        if not path.is_file():
            raise SystemExit(f"{run}: no results.json (python -m coffee.evaluate ... hydra.run.dir={run})")
        loaded.append((run, json.loads(path.read_text())))
    first_run, first = loaded[0]
    for run, res in loaded:
        meta = res["meta"]
        if meta.get("split") != split:
            raise SystemExit(f"{run}: a run of split {meta.get('split')!r}, given for {split!r}")
        missing = [k for k in PAIRS if k not in meta]
        if missing:
            raise SystemExit(f"{run}: no {', '.join(missing)} in its meta (rerun it: older evaluate)")
        for key in (*PAIRS, *MEASURES):
            ours, theirs = meta.get(key), first["meta"].get(key)
            if ours != theirs:
                raise SystemExit(
                    f"{run} and {first_run} disagree on {key} ({ours!r} vs {theirs!r}): runs to combine "
                    "must measure the same pairs the same way"
                )
    methods: dict[str, Any] = {}
    owner: dict[str, Path] = {}
    for run, res in loaded:
        for name, m in res["methods"].items():
            if name in methods:
                raise SystemExit(f"{name} is in both {owner[name]} and {run}: keep it in one run")
            methods[name], owner[name] = m, run
    meta: dict[str, Any] = {"tuning": {}}
    for _, res in loaded:
        for key, value in res["meta"].items():
            if key == "tuning":
                meta["tuning"].update(value or {})
            elif value is not None and meta.get(key) is None:
                meta[key] = value
            elif value is not None and value != meta[key] and isinstance(value, str):
                meta[key] = f"{meta[key]} | {value}"
    meta["runs"] = [str(run) for run in runs]
    return {"meta": meta, "methods": methods}


def _command(run: Path) -> str:
    """The evaluate command line of a run, from the overrides Hydra saved in it (its own run dir included)."""
    saved = run / ".hydra" / "hydra.yaml"
    if not saved.is_file():
        return f"python -m coffee.evaluate ...  # {run}: no .hydra/hydra.yaml"
    import yaml

    overrides = yaml.safe_load(saved.read_text())["hydra"]["overrides"]
    args = [*overrides.get("task", []), *(a for a in overrides.get("hydra", []) if a != "hydra.mode=RUN")]
    return "python -m coffee.evaluate " + " ".join(shlex.quote(str(a)) for a in args)


def _run_date(run: Path) -> str:
    stamp = (run / "results.json").stat().st_mtime
    return datetime.datetime.fromtimestamp(stamp, datetime.UTC).strftime("%Y-%m-%d")


def _split_section(split: str, runs: list[Path], checkpoint_label: str | None, out: Path) -> str:
    from coffee.eval.plots import results_plots
    from coffee.eval.report import markdown_tables

    results = combine_runs(runs, split)
    if checkpoint_label is not None and results["meta"].get("checkpoint") is not None:
        results["meta"]["checkpoint"] = checkpoint_label
    dest = out / split
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    (dest / "results.json").write_text(json.dumps(results, indent=2))  # nan is already null in the runs
    results_plots(results, dest)
    for run in runs:  # only the drawings the page shows: the others stay in their runs
        for slug in DRAWN:
            if (run / f"matches_{slug}.png").is_file():
                shutil.copy2(run / f"matches_{slug}.png", dest)
    md = markdown_tables(results)
    md = re.sub(r"^# Evaluation\n+", "", md)
    md = re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + 2) + " ", md, flags=re.M)
    commands = "\n".join(f"{_command(run)}  # {_run_date(run)}" for run in runs)
    figures = [
        f"![PR curves](results/{split}/pr_curves.png) ![rotation error](results/{split}/rotation_bias.png)",
        f"![runtime-accuracy](results/{split}/runtime_accuracy.png)",
        " ".join(
            f"![{name} matches](results/{split}/matches_{slug}.png)"
            for slug, name in DRAWN.items()
            if (dest / f"matches_{slug}.png").is_file()
        ),
    ]
    body = "\n\n".join(f for f in figures if f)
    runs_md = f"The runs combined here:\n\n```bash\n{commands}\n```"
    return f"### {TITLES[split]}\n\n{runs_md}\n\n{md.strip()}\n\n{body}"


def _training_curve(metrics: list[Path], out: Path) -> str:
    """Plot the validation precision@100 and loss per epoch of Lightning CSV logs; return the markdown.

    A resumed run logs each start into its own ``version_N`` folder: pass them all, in order (a later
    file wins for an epoch logged twice).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_epoch: dict[int, tuple[float, float]] = {}
    for path in metrics:
        with path.open() as f:
            for row in csv.DictReader(f):
                if row.get("val/precision@100"):
                    value = 100 * float(row["val/precision@100"])
                    by_epoch[int(row["epoch"])] = (value, float(row["val/loss"]))
    if not by_epoch:
        raise SystemExit(f"{', '.join(map(str, metrics))}: no val/precision@100 rows")
    epochs = sorted(by_epoch)
    p100 = [by_epoch[e][0] for e in epochs]
    loss = [by_epoch[e][1] for e in epochs]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(epochs, p100, "o-", color="tab:orange")
    ax.set(xlabel="epoch", ylabel="val precision@100 [%]", title="Reference model: validation per epoch")
    ax.grid(alpha=0.3)
    twin = ax.twinx()
    twin.plot(epochs, loss, "s--", color="tab:blue", alpha=0.6)
    twin.set_ylabel("val loss", color="tab:blue")
    fig.tight_layout()
    fig.savefig(out / "training.png", dpi=110)
    plt.close(fig)
    best = max(range(len(epochs)), key=p100.__getitem__)
    return (
        "### Training curve of the reference model\n\n"
        f"Best validation precision@100: {p100[best]:.1f} % at epoch {epochs[best]} "
        f"({len(epochs)} epochs validated).\n\n"
        "![validation precision@100 and loss per epoch](results/training.png)"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--test", type=Path, nargs="+", required=True, help="coffee.evaluate run directories, split=test"
    )
    parser.add_argument("--benchmark", type=Path, nargs="+", required=True, help="run dirs, split=benchmark")
    parser.add_argument(
        "--checkpoint-label", default=None, help="COFFEE's weights in the tables (default: its run's)"
    )
    parser.add_argument("--machine", default="x86_64, 2 shared CPU cores, no GPU, 1 thread")
    parser.add_argument("--bench", action="append", default=[], help='"COMMAND=LOG_FILE", repeatable')
    parser.add_argument(
        "--metrics", type=Path, nargs="+", help="the run's logs/version_*/metrics.csv: training curve"
    )
    parser.add_argument("--out", type=Path, default=HERE, help="where results.md and the figures go")
    args = parser.parse_args(argv)
    benches = []
    for spec in args.bench:
        command, sep, log = spec.rpartition("=")  # commands hold "=", log paths do not
        if not sep or not Path(log).is_file():
            raise SystemExit(f"--bench expects COMMAND=LOG_FILE with an existing log, got {spec!r}")
        benches.append((command, Path(log)))
    parts = [
        "<!-- Generated by docs/results/make_results.py from python -m coffee.evaluate runs and bench logs; "
        "do not edit by hand. -->",
        f"Machine: {args.machine}. Assembled on {datetime.date.today():%Y-%m-%d}; each split's runs and "
        "their dates are listed under its title, the speed logs under the commands that wrote them.",
        _split_section("test", args.test, args.checkpoint_label, args.out),
        _split_section("benchmark", args.benchmark, args.checkpoint_label, args.out),
        *([_training_curve(args.metrics, args.out)] if args.metrics else []),
        f"### Speed on the same machine ({args.machine})",
    ]
    for command, log in benches:
        lines = [ln for ln in log.read_text().splitlines() if not ln.startswith(("WARNING", "INFO"))]
        parts.append(f"`{command}`\n\n```\n" + "\n".join(lines).strip() + "\n```")
    (args.out / "results.md").write_text("\n\n".join(parts) + "\n")
    print(f"wrote {args.out / 'results.md'}")


if __name__ == "__main__":
    main()
