"""The cameras benchmark: camera specs, no-pose reasons, the render cache, and a tiny end-to-end run."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from coffee.data.generate import generate_split
from coffee.eval import pose_runs
from coffee.eval.bench import cameras as C
from coffee.eval.data import sample_frames

TINY = {"spp": 1, "subdivisions": 3, "pairs_per_shape": 2}


def test_parse_camera():
    cam = C.parse_camera("512:30")
    assert cam == C.Camera(512, 30.0, 16) and cam.name == "512px-30deg-16bit"
    assert cam.focal_px == pytest.approx(955.4, abs=0.1)  # the 30-degree camera
    assert C.parse_camera("256:53.13:8") == C.TRAINING_CAMERA
    assert C.TRAINING_CAMERA.focal_px == pytest.approx(256.0, abs=0.01)
    for bad in ("512", "512:x", "512:30:12", "8:30", "512:0", "512:30:16:1"):
        with pytest.raises(argparse.ArgumentTypeError, match="bad camera"):
            C.parse_camera(bad)


def test_reason_kind_drops_numbers():
    assert pose_runs.reason_kind("too few matches (0, need 5)") == "too few matches"
    reason = "too few matches: 3 < 5 needed by the five-point solver"
    assert pose_runs.reason_kind(reason) == "too few matches"
    assert pose_runs.reason_kind("magsac found no essential matrix with enough support") == (
        "magsac found no essential matrix with enough support"
    )
    assert pose_runs.reason_kind("") == "unknown"


def test_no_pose_counts_as_identity():
    run = pose_runs.MethodRun("X")
    R_gt = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    run.add(True, R_gt, R_gt, 0.1, 50, "")
    run.add(False, R_gt, R_gt, 0.3, 2, "too few matches (2, need 5)")  # R ignored: no pose
    s = run.summary()
    assert run.rotation_error_deg == pytest.approx([0.0, 90.0], abs=1e-6)
    assert s["ok_rate"] == 0.5 and s["mean_deg"] == pytest.approx(45.0) and s["median_ok_deg"] == 0.0
    assert s["ms_per_pair"] == pytest.approx(200.0) and run.reasons == {"too few matches": 1}
    assert s["good_rate"] == 0.5 and s["median_true_angle_deg"] == pytest.approx(90.0)
    text = C.format_table([(C.Camera(64, 30.0), run, pose_runs.MethodRun("SIFT"))])
    assert "64px-30deg-16bit" in text and "too few matches x1" in text and "n/a" in text


def test_cache_is_reused_and_keyed_by_recipe(tmp_path):
    cam = C.Camera(48, 30.0, 16)
    a = C.render_camera(tmp_path, cam, 2, seed=7, progress=False, **TINY)
    assert generate_split.last_stats["pairs"] == 2
    assert C.render_camera(tmp_path, cam, 2, seed=7, progress=False, **TINY) == a
    assert generate_split.last_stats["pairs"] == 0  # every pair reused
    b = C.render_camera(tmp_path, cam, 2, seed=7, progress=False, **{**TINY, "spp": 2})
    assert b != a and generate_split.last_stats["pairs"] == 2  # another recipe, another folder
    m = json.loads((a / "test" / "manifest.json").read_text())
    assert m["options"]["bit_depth"] == 16 and m["options"]["fov_deg"] == 30.0 and m["seed"] == 7


def test_bench_cameras_end_to_end(tmp_path, capsys):
    res = C.main(["--root", str(tmp_path), "--cameras", "64:30", "96:15", "--pairs", "2", "--spp", "1",
                  "--subdivisions", "3", "--quiet", "--json", str(tmp_path / "r.json")])  # fmt: skip
    out = capsys.readouterr().out
    for name in ("64px-30deg-16bit", "96px-15deg-16bit", "COFFEE", "SIFT + MAGSAC", "ms/pair", "<5deg"):
        assert name in out, name
    assert [c["camera"]["name"] for c in res["cameras"]] == ["64px-30deg-16bit", "96px-15deg-16bit"]
    for cam in res["cameras"]:
        for method in ("COFFEE", "SIFT"):
            r = cam[method]
            assert r["pairs"] == 2 and 0.0 <= r["ok_rate"] <= 1.0 and len(r["rotation_error_deg"]) == 2
            assert sum(r["reasons"].values()) == 2 - sum(r["ok"])  # every failure has its reason counted
    assert json.loads((tmp_path / "r.json").read_text())["cameras"][0]["camera"]["focal_px"] > 0


def test_bench_cameras_with_other_baselines(tmp_path, capsys, monkeypatch):
    """--methods adds baselines after SIFT, each its own column block and JSON entry, through the same
    solver; an unavailable one is said and left out instead of stopping the run."""
    from coffee.eval import baselines

    build = baselines.build_method

    def fake_build(name, **kw):
        method = build("orb" if name == "missing" else name, **kw)
        if name == "missing":
            method.unavailable = "unavailable: pip install something"
        return method

    monkeypatch.setattr(baselines, "build_method", fake_build)
    res = C.main(["--root", str(tmp_path), "--cameras", "64:30", "--pairs", "2", "--spp", "1",
                  "--subdivisions", "3", "--quiet", "--methods", "orb", "missing"])  # fmt: skip
    out = capsys.readouterr().out
    assert "missing: unavailable: pip install something" in out
    header = next(line for line in out.splitlines() if line.startswith("camera "))
    assert [h.strip() for h in header.split(" | ")[1:]] == ["COFFEE", "SIFT + MAGSAC", "ORB + MAGSAC"]
    (cam,) = res["cameras"]
    assert set(cam) == {"camera", "COFFEE", "SIFT", "ORB"} and len(cam["ORB"]["rotation_error_deg"]) == 2
    with pytest.raises(ValueError, match="pip install something"):
        pose_runs.run_baseline([], "missing")


def test_baseline_oracle_keeps_the_matches_within_its_radius(tmp_path):
    from coffee.data import AsteroidPairs, make_tiny_split
    from coffee.eval.baselines import build_method
    from coffee.matching import metrics

    make_tiny_split(tmp_path / "data", "test", num_pairs=2, image_size=128, seed=4)
    samples = [AsteroidPairs(tmp_path / "data", "test")[i] for i in range(2)]
    sift = build_method("sift", max_keypoints=2048, ratio=0.8)
    errors = []
    for s in samples:
        im0, im1, K0, K1, *_ = sample_frames(s)
        f0, f1 = sift.detect_and_describe(im0), sift.detect_and_describe(im1)
        matches, _ = sift.match(f0, f1)
        e = metrics.pixel_errors(f0.keypoints, f1.keypoints, matches, s["depth0"], K0, K1, s["T_0to1"])
        errors.append(np.nan_to_num(e, nan=np.inf))
    full = pose_runs.run_baseline(samples, sift)
    assert full.method == "SIFT" and full.matches == [len(e) for e in errors]
    for px in (0.0, 1.0, 3.0):
        run = pose_runs.run_baseline(samples, sift, oracle_px=px)
        assert run.method == f"SIFT, matches within {px:g} px"
        assert run.matches == [int((e <= px).sum()) for e in errors]
    assert 0 < sum(pose_runs.run_baseline(samples, sift, oracle_px=3.0).matches) < sum(full.matches)
    none = pose_runs.run_baseline(samples, sift, oracle_px=0.0)
    assert not any(none.ok) and all("too few" in r for r in none.reasons)
