"""docs/results/make_results.py combines evaluate runs of the same pairs into one table, refuses others."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from coffee.eval.baselines import build_method
from coffee.eval.evaluate import run_evaluation, write_outputs
from tests.eval.scene import scene_pair

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def make_results():
    path = ROOT / "docs" / "results" / "make_results.py"
    spec = importlib.util.spec_from_file_location("make_results", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def evaluated():
    """SIFT's and ORB's results and records on two analytic pairs, as two runs would hold them."""
    pairs = [scene_pair(96, seed) for seed in range(2)]
    out = {}
    for name in ("sift", "orb"):
        out[name] = run_evaluation(
            [build_method(name, max_keypoints=200)], pairs, ks=(10,), pose_ks=(20,), pixel_counts=(5, 20),
            progress=False,
        )  # fmt: skip
    return out


def _run(root: Path, evaluated, method: str, split: str = "test", figures: bool = False, **meta) -> Path:
    """A run directory as python -m coffee.evaluate leaves it (``figures``: with its plots and matches)."""
    results, records = evaluated[method]
    results = json.loads(json.dumps(results, default=float))  # a copy to edit
    pairs = {"split": split, "num_pairs": 2, "data_root": "/data", "manifest_sha256": "abc"}
    results["meta"].update(pairs, **meta)
    run = root / f"{method}-{split}-{len(list(root.glob('*')))}"
    if figures:
        write_outputs(results, records, run)
    else:
        run.mkdir()
        (run / "results.json").write_text(json.dumps(results))
    overrides = {"task": [f"split={split}", f"methods=[{method}]"], "hydra": [f"hydra.run.dir={run}"]}
    (run / ".hydra").mkdir()
    (run / ".hydra" / "hydra.yaml").write_text(json.dumps({"hydra": {"overrides": overrides}}))  # YAML too
    return run


def test_runs_of_the_same_pairs_combine(make_results, evaluated, tmp_path):
    runs = {
        (m, s): _run(tmp_path, evaluated, m, s, s == "test")
        for m in ("sift", "orb")
        for s in ("test", "benchmark")
    }
    out = tmp_path / "out"
    out.mkdir()
    make_results.main(
        ["--test", str(runs["sift", "test"]), str(runs["orb", "test"]), "--benchmark",
         str(runs["orb", "benchmark"]), str(runs["sift", "benchmark"]), "--out", str(out)]
    )  # fmt: skip
    md = (out / "results.md").read_text()
    test_part, bench_part = md.split("### Benchmark split")
    for part in (test_part, bench_part):
        assert "| SIFT |" in part and "| ORB |" in part and "'methods=[orb]' hydra.run.dir=" in part
    # in the order of the runs
    assert test_part.index("| SIFT |") < test_part.index("| ORB |")
    assert bench_part.index("| ORB |") < bench_part.index("| SIFT |")
    combined = json.loads((out / "test" / "results.json").read_text())
    assert list(combined["methods"]) == ["SIFT", "ORB"] and combined["meta"]["manifest_sha256"] == "abc"
    for name in ("pr_curves", "runtime_accuracy", "rotation_bias", "matches_sift"):
        assert (out / "test" / f"{name}.png").stat().st_size > 0, name
    assert not (out / "test" / "matches_orb.png").exists()  # drawn in its run, not shown in the page
    assert "results/test/runtime_accuracy.png" in md and "results/test/matches_sift.png" in md


@pytest.mark.parametrize(
    "change, message",
    [
        ({"manifest_sha256": "other"}, "disagree on manifest_sha256"),
        ({"num_pairs": 3}, "disagree on num_pairs"),
        ({"data_root": "/elsewhere"}, "disagree on data_root"),
        ({"gt_threshold_px": 2.0}, "disagree on gt_threshold_px"),
    ],
)
def test_runs_of_other_pairs_are_refused(make_results, evaluated, tmp_path, change, message):
    a, b = _run(tmp_path, evaluated, "sift"), _run(tmp_path, evaluated, "orb", **change)
    with pytest.raises(SystemExit, match=message):
        make_results.combine_runs([a, b], "test")


def test_a_method_in_two_runs_or_another_split_is_refused(make_results, evaluated, tmp_path):
    a, b = _run(tmp_path, evaluated, "sift"), _run(tmp_path, evaluated, "sift")
    with pytest.raises(SystemExit, match="SIFT is in both"):
        make_results.combine_runs([a, b], "test")
    with pytest.raises(SystemExit, match="a run of split 'test', given for 'benchmark'"):
        make_results.combine_runs([a], "benchmark")
    old = _run(tmp_path, evaluated, "orb")
    results = json.loads((old / "results.json").read_text())
    del results["meta"]["manifest_sha256"]
    (old / "results.json").write_text(json.dumps(results))
    with pytest.raises(SystemExit, match="no manifest_sha256"):
        make_results.combine_runs([a, old], "test")


def test_plot_curves_reads_every_log_version(tmp_path, capsys):
    """A resumed run's two CSV logs join into one curve; the table and the figure come out."""
    spec = importlib.util.spec_from_file_location("plot_curves", ROOT / "docs" / "results" / "plot_curves.py")
    plot_curves = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plot_curves)
    for version, rows in (("0", [(0, 0.1), (1, 0.2)]), ("1", [(2, 0.25)])):
        log = tmp_path / "run" / "logs" / f"version_{version}" / "metrics.csv"
        log.parent.mkdir(parents=True)
        lines = ["epoch,step,train/loss,val/precision@100"]
        lines += [f"{e},{10 * e},1.0," for e, _ in rows] + [f"{e},{10 * e + 9},,{p}" for e, p in rows]
        log.write_text("\n".join(lines) + "\n")
    assert plot_curves.read_curve(tmp_path / "run", "val/precision@100") == {0: 0.1, 1: 0.2, 2: 0.25}
    assert plot_curves.read_curve(tmp_path / "run", "val/precision@100", "step") == {
        9: 0.1,
        19: 0.2,
        29: 0.25,
    }
    plot_curves.main(["--run", f"a={tmp_path / 'run'}", "--out", str(tmp_path / "c.png")])
    assert "| 2 | 0.2500 |" in capsys.readouterr().out and (tmp_path / "c.png").stat().st_size > 1000
    with pytest.raises(SystemExit, match="NAME=RUN_DIR"):
        plot_curves.main(["--run", str(tmp_path / "run")])
