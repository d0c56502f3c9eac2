"""The photometric benchmark: changed samples and a tiny end-to-end run (rows per change, JSON)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coffee.data import AsteroidPairs, make_tiny_split
from coffee.data.photometric import parse_change
from coffee.eval.bench import photometric as P


def test_change_samples_changes_both_frames_and_nothing_else(tmp_path):
    make_tiny_split(tmp_path / "data", "test", num_pairs=2, image_size=64, seed=4)
    samples = [AsteroidPairs(tmp_path / "data", "test")[i] for i in range(2)]
    out = P.change_samples(samples, parse_change("noise:0.02"), seed=5)
    again = P.change_samples(samples, parse_change("noise:0.02"), seed=5)
    for s, o, a in zip(samples, out, again, strict=True):
        assert set(o) == set(s) and o["K0"] is s["K0"] and o["depth0"] is s["depth0"]
        for key in ("image0", "image1"):
            src = np.asarray(s[key], np.float64).squeeze()
            assert o[key].shape == src.shape and np.array_equal(o[key], a[key])
            assert 0.0 < np.abs(o[key] - src).mean() < 0.05
        assert not np.array_equal(o["image0"] - np.asarray(s["image0"]).squeeze(),
                                  o["image1"] - np.asarray(s["image1"]).squeeze())  # fmt: skip


@pytest.mark.slow
def test_bench_photometric_end_to_end(tmp_path, capsys):
    res = P.main(["--root", str(tmp_path), "--cameras", "64:30", "--pairs", "2", "--spp", "1",
                  "--subdivisions", "3", "--quiet", "--changes", "none", "srgb+linear", "blur:1",
                  "--edge-threshold", "0.04", "--json", str(tmp_path / "r.json")])  # fmt: skip
    out = capsys.readouterr().out
    for text in (
        "64px-30deg-16bit: change",
        "edge threshold 0.04",
        "srgb+linear",
        "blur:1",
        "COFFEE",
        "SIFT + MAGSAC",
    ):
        assert text in out, text
    assert [r["change"] for r in res["rows"]] == ["none", "srgb+linear", "blur:1"]
    for row in res["rows"]:
        for method in ("COFFEE", "SIFT"):
            r = row[method]
            assert r["pairs"] == 2 and len(r["rotation_error_deg"]) == 2
            assert sum(r["reasons"].values()) == 2 - sum(r["ok"])
    assert json.loads((tmp_path / "r.json").read_text())["args"]["changes"][1] == "srgb+linear"


def test_bad_change_is_an_argument_error(capsys):
    with pytest.raises(SystemExit):
        P.main(["--changes", "sharpen:2"])
    assert "unknown change 'sharpen'" in capsys.readouterr().err
