"""The generator's ``bias`` split: a steady spin under a fixed sun, a reproducible plan, true ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coffee.data import AsteroidPairs, make_tiny_split, reprojection_agreement
from coffee.data.generate import BIAS_PHASE_DEG, GenerateOptions, plan_split
from coffee.data.motion import rotation_vector
from coffee.data.shapes import FEW_LARGE_FEATURES


def _plan(num_pairs: int = 6, seed: int = 0, **options) -> dict:
    return plan_split("bias", num_pairs, 64, seed, GenerateOptions(progress=False, **options))


def test_every_pair_turns_by_the_step_about_one_axis_under_one_sun():
    m = _plan(step_deg=9.0)
    axis = np.asarray(m["tumbling"]["axis_camera"])
    assert m["tumbling"]["kind"] == "steady spin" and m["shapes"][0]["params"] == FEW_LARGE_FEATURES.to_dict()
    frames = m["frames"]
    for p in m["pairs"]:
        f0, f1 = (frames[i] for i in p["frames"])
        step = rotation_vector(np.asarray(f1["R"]) @ np.asarray(f0["R"]).T)
        assert np.allclose(step, np.radians(9.0) * axis, atol=1e-12) and p["angle_deg"] == pytest.approx(9.0)
        assert f0["sun"] == f1["sun"] and f0["t"] == f1["t"]  # camera and sun fixed
    sun, towards_camera = np.asarray(frames[0]["sun"]), np.array([0.0, 0.0, -1.0])
    assert np.degrees(np.arccos(sun @ towards_camera)) == pytest.approx(BIAS_PHASE_DEG)
    assert abs(sun @ axis) < 0.15  # the sun is nearly square to the spin axis: shadows drift most


def test_plan_is_reproducible_and_prefix_stable():
    a, b = _plan(6, seed=3), _plan(6, seed=3)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    longer = _plan(9, seed=3)
    assert longer["frames"][:7] == a["frames"] and longer["shapes"] == a["shapes"]
    assert _plan(6, seed=4)["shapes"] != a["shapes"]
    # Its own seed stream: the bias body's seed is not the benchmark's or a test shape's.
    others = {
        plan_split(s, 4, 64, 3, GenerateOptions(progress=False))["shapes"][0]["seed"]
        for s in ("benchmark", "test")
    }
    assert a["shapes"][0]["seed"] not in others


def test_tiny_bias_split_renders_with_true_ground_truth(tmp_path):
    root = make_tiny_split(tmp_path, "bias", num_pairs=2, image_size=80, seed=1, subdivisions=3, spp=1)
    ds = AsteroidPairs(tmp_path, "bias")
    assert root == tmp_path / "bias" and len(ds) == 2
    for i in range(2):
        s = ds[i]
        r = reprojection_agreement(
            s["depth0"][0].numpy(),
            s["depth1"][0].numpy(),
            s["K0"].double().numpy(),
            s["K1"].double().numpy(),
            s["T_0to1"].double().numpy(),
        )
        assert r["landed"] > 300 and r["agreement"] >= 0.99, r
        assert np.allclose(s["sun0"].numpy(), s["sun1"].numpy())
    # Pair 0's second frame is pair 1's first: one sequence, rendered once.
    assert np.array_equal(ds[0]["image1"].numpy(), ds[1]["image0"].numpy())
