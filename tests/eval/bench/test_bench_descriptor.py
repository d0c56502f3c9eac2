"""``python -m coffee.bench descriptor``: a row per keypoint count, its peak memory measured in the worker."""

from __future__ import annotations

from coffee.eval.bench import main


def test_bench_descriptor_prints_time_and_memory_for_each_size(capsys):
    main(["descriptor", "--sizes", "64", "256", "--image", "128", "--repeats", "1"])
    out = capsys.readouterr().out
    rows = [line.split("|") for line in out.splitlines() if line.strip().split("|")[0].strip().isdigit()]
    assert [int(r[0]) for r in rows] == [64, 256], out
    for r in rows:
        sparse_ms, sparse_mb, dense_ms, dense_mb = (float(c) for c in r[1:5])
        assert sparse_ms > 0 and dense_ms > 0 and sparse_mb >= 0 and dense_mb > sparse_mb
