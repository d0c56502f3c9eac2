"""The sequence bench: its renders and their truth, its scores, and a tiny run through SIFT."""

from __future__ import annotations

import json

import numpy as np

from coffee.eval.bench import sequence as S
from coffee.geometry.rotation import rotation_vector

TINY = ["--size", "80", "--spp", "1", "--subdivisions", "4", "--methods", "sift"]


def test_a_rendered_turn_loads_with_its_truth(tmp_path):
    folder = S.render_sequence(
        tmp_path, "spin", 4, 64, 0, spp=1, subdivisions=3, step_deg=10.0, progress=False
    )
    data = S.load_sequence(folder)
    assert len(data.frames) == 4 and len(data.suns) == 4 and data.frames[0].shape == (64, 64)
    axis = np.asarray(data.truth["axis_camera"])
    assert np.allclose(data.rotations[0], np.eye(3))
    assert np.allclose(rotation_vector(data.rotations[3]), np.radians(30.0) * axis, atol=1e-9)
    # Cached: a second call renders nothing and returns the same folder.
    assert S.render_sequence(tmp_path, "spin", 4, 64, 0, spp=1, subdivisions=3, step_deg=10.0) == folder


def test_score_counts_frames_without_a_pose_apart():
    from types import SimpleNamespace

    I3 = np.stack([np.eye(3)] * 3)
    est = SimpleNamespace(
        ok=np.array([True, True, False]),
        rotations=I3,
        reasons=["", "", "pair (1, 2): too few matches"],
        loop_closures=[],
        pair_calls=2,
        spin=None,
        tumble=None,
    )
    data = SimpleNamespace(frames=[None] * 3, rotations=I3, truth={"kind": "steady spin"})
    r = S.score(est, I3, np.array([True, False, False]), data)
    assert np.isnan(r["graph_last_deg"]) and r["graph_max_deg"] == 0.0 and r["chain_ok"] == 1
    assert r["no_pose"] == {"too few matches": 1} and r["graph_error_deg"][2] is None


def test_tiny_run_through_sift(tmp_path, capsys):
    out = tmp_path / "r.json"
    S.main([*TINY, "--root", str(tmp_path), "--turn-frames", "4", "--tumble-frames", "4", "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    assert set(results) == {"spin 4f", "tumble 4f"} and all("SIFT" in v for v in results.values())
    assert "graph / chain" in capsys.readouterr().out
