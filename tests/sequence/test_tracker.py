"""track_sequence on a frontend of known noisy poses (fast), its input checks, COFFEE on rendered frames."""

from __future__ import annotations

import numpy as np
import pytest

from coffee.data.motion import steady_spin
from coffee.geometry.rotation import rotation_angle, rotation_error, rotation_vector
from coffee.geometry.uncertainty import rotation_exp
from coffee.sequence import PairPose, SequenceOptions, track_sequence


class _KnownPoses:
    """Frames are their index; a pair's pose is the truth with a per-pair bias along the spin plus noise,
    and no pose beyond ``max_deg`` of rotation (as a matcher loses a pair that turned too far)."""

    name = "known"

    def __init__(self, truth, bias_deg=0.3, noise_deg=0.1, max_deg=25.0, missing=(), cut=None, seed=0):
        self.truth, self.bias, self.noise, self.max_deg = truth, bias_deg, noise_deg, max_deg
        self.missing = set(missing)
        self.cut = cut  # no pose between frames <= cut and frames in (cut, cut + 3]: a break in the chain
        self.rng = np.random.default_rng(seed)
        self.calls = 0

    def features(self, image, K, sun):
        k = int(image[0, 0])
        return "no body" if k in self.missing else k

    def pose(self, i, j, K):
        self.calls += 1
        R_ij = self.truth[j] @ self.truth[i].T
        angle = rotation_angle(R_ij)
        broken = self.cut is not None and min(i, j) <= self.cut < max(i, j) <= self.cut + 3
        if np.degrees(angle) > self.max_deg or angle < 1e-6 or broken:
            return PairPose(
                False, np.eye(3), np.zeros(3), np.full((3, 3), np.inf), np.full((3, 3), np.inf), 0, "x"
            )
        w = rotation_vector(R_ij)
        biased = rotation_exp(w * (1.0 - np.radians(self.bias) / angle))
        R = rotation_exp(self.rng.normal(0.0, np.radians(self.noise), 3)) @ biased
        cov = np.radians(0.5) ** 2 * np.eye(3)
        t = np.cross(w, [0.0, 0.0, 1.0])
        return PairPose(True, R, t / np.linalg.norm(t), cov, 1e-3 * np.eye(3), 100)


class _KnownPosesAndRotations(_KnownPoses):
    """As :class:`_KnownPoses`, and the pure-rotation solve: the truth (a tenth of the pair's noise) where
    the two frames differ by under a degree, else no rotation (parallax)."""

    def __init__(self, truth, **kw):
        super().__init__(truth, **kw)
        self.rotation_calls = 0

    def rotation(self, i, j, K):
        self.rotation_calls += 1
        R_ij = self.truth[j] @ self.truth[i].T
        if np.degrees(rotation_angle(R_ij)) > 1.0:
            return PairPose(
                False, np.eye(3), np.zeros(3), np.full((3, 3), np.inf), np.full((3, 3), np.inf), 0, "parallax"
            )
        R = rotation_exp(self.rng.normal(0.0, np.radians(0.1 * self.noise), 3)) @ R_ij
        cov = np.radians(0.1 * self.noise) ** 2 * np.eye(3)
        return PairPose(True, R, np.zeros(3), cov, np.full((3, 3), np.inf), 100)


def _frames(n):
    return [np.full((4, 4), float(k)) for k in range(n)]


def _run(frontend, n, **options):
    K = np.array([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]])
    return track_sequence(frontend, _frames(n), K, [np.array([1.0, 0, 0])] * n, SequenceOptions(**options))


def test_a_whole_turn_closes_its_loop_and_beats_chaining():
    axis = np.array([0.2, -0.95, 0.1])
    axis /= np.linalg.norm(axis)
    truth = steady_spin(axis, 10.0, 37)
    fe = _KnownPoses(truth)
    est = _run(fe, 37)
    assert est.ok.all() and est.loop_closures and all(j - i >= 4 for i, j in est.loop_closures)
    graph = np.degrees(rotation_error(est.rotations, truth))
    chained = np.degrees(rotation_error(est.chained_rotations, truth))
    assert chained[-1] > 5.0 and graph[-1] < 0.25 * chained[-1] and graph.mean() < chained.mean()
    assert np.degrees(np.arccos(est.spin_axis @ axis)) < 0.5
    assert abs(est.spin_rate / np.radians(10.0) - 1.0) < 0.01
    # Extra pairs: the loop candidates; well within twice the chain's pairs.
    assert 36 < fe.calls <= 72 and est.pair_calls == fe.calls
    assert est.rotations.shape == (37, 3, 3) and est.translations.shape == (37, 3)
    assert np.allclose(est.rotations[0], np.eye(3)) and np.allclose(est.translations[0], 0.0)
    d = est.to_dict()
    assert {"rotations", "translations", "ok", "spin_axis", "spin_rate", "loop_closures"} <= set(d)


def test_a_whole_turn_back_at_the_first_attitude_closes_on_a_pure_rotation():
    axis = np.array([0.2, -0.95, 0.1])
    axis /= np.linalg.norm(axis)
    truth = steady_spin(axis, 10.0, 37)  # frame 36 is frame 0's attitude: no motion between them
    plain = _run(_KnownPoses(truth), 37)
    fe = _KnownPosesAndRotations(truth)
    est = _run(fe, 37)
    assert (0, 36) in est.loop_closures and (0, 36) not in plain.loop_closures and fe.rotation_calls >= 1
    last = np.degrees(rotation_error(est.rotations[-1], truth[-1]))
    assert last < 0.1 < np.degrees(rotation_error(plain.rotations[-1], truth[-1]))
    assert est.pair_calls == fe.calls + fe.rotation_calls


def test_a_frame_without_features_is_bridged_and_reported():
    truth = steady_spin([0.0, 1.0, 0.0], 8.0, 12)
    est = _run(_KnownPoses(truth, missing={5}), 12, fit_tumble=False)
    assert est.ok.tolist() == [k != 5 for k in range(12)]
    assert "no body" in est.reasons[5] and est.reasons[6] == ""
    assert np.degrees(rotation_error(est.rotations[6], truth[6])) < 2.0


def test_a_break_in_the_chain_is_a_segment_that_the_loop_closure_joins():
    truth = steady_spin([0.1, -1.0, 0.2], 10.0, 37)
    est = _run(_KnownPoses(truth, cut=6), 37, fit_tumble=False)
    # Frames 7-9 have no pose to frames 0-6, so the chain from frame 0 ends at 6; frames 7-36 chain among
    # themselves from a predicted start, and the loop closures at the end of the turn join them.
    assert np.allclose(est.chained_rotations[7:], np.eye(3)) and est.ok.all() and est.loop_closures
    err = np.degrees(rotation_error(est.rotations, truth))
    # Frames 7-9 hang off the loop closures at the far end: the chain's bias over the turn, no more.
    assert err[-1] < 1.0 and err.max() < 0.3 * 36


def test_frame_zero_without_features_leaves_nothing_joined():
    truth = steady_spin([0.0, 1.0, 0.0], 8.0, 6)
    est = _run(_KnownPoses(truth, missing={0}), 6, fit_tumble=False)
    assert est.ok.tolist() == [True] + [False] * 5 and np.isnan(est.spin_rate)


@pytest.mark.parametrize(
    ("frames", "K", "suns", "match"),
    [
        (_frames(1), np.eye(3), [np.ones(3)], "at least 2 frames"),
        (_frames(3), np.eye(3), [np.ones(3)] * 2, "3 frames but 2 sun"),
        (_frames(2), np.eye(2), [np.ones(3)] * 2, "K must be"),
        (_frames(2), np.eye(3), [np.ones(3), np.zeros(3)], "sun 1"),
        (_frames(2), np.eye(3), [np.ones(3), np.ones(2)], "sun 1"),
        ([np.zeros((2, 2, 2)), np.zeros((2, 2))], np.eye(3), [np.ones(3)] * 2, "frame 0"),
    ],
)
def test_bad_input_raises(frames, K, suns, match):
    with pytest.raises(ValueError, match=match):
        track_sequence(_KnownPoses(steady_spin([0, 1.0, 0], 5.0, 3)), frames, K, suns)


@pytest.fixture(scope="module")
def rendered_spin(tmp_path_factory):
    """8 frames of the generator's spin split at 256 px (the reference model's scale), 10 degrees apart."""
    from coffee.data.generate import generate_split
    from coffee.eval.bench.sequence import load_sequence

    root = tmp_path_factory.mktemp("spin")
    folder = generate_split(
        root, "spin", 7, 256, seed=0, progress=False, spp=2, subdivisions=6, step_deg=10.0
    )
    return load_sequence(folder)


@pytest.mark.slow
def test_coffee_tracks_a_rendered_spin(rendered_spin):
    """Coffee.from_pretrained().track_sequence: the frames have poses, the attitudes are near the truth, the
    spin is found about the true axis at about the true rate."""
    import torch

    from coffee import Coffee

    torch.set_num_threads(1)
    data = rendered_spin
    est = Coffee.from_pretrained().track_sequence(data.frames, data.K, data.suns)
    assert est.ok.sum() >= 6 and est.rotations.shape == (8, 3, 3)
    err = np.degrees(rotation_error(est.rotations[est.ok], data.rotations[est.ok]))
    assert np.median(err) < 5.0, err
    axis = np.asarray(data.truth["axis_camera"])
    assert np.degrees(np.arccos(abs(est.spin_axis @ axis))) < 10.0
    assert abs(est.spin_rate / np.radians(10.0) - 1.0) < 0.15


@pytest.mark.slow
def test_pose_cli_writes_the_sequence_fields(rendered_spin, tmp_path):
    """python -m coffee.pose --sequence DIR --json OUT --plot OUT.png on 5 frames: the SequenceEstimate's
    fields."""
    import json

    import cv2

    from coffee.pose import main

    data = rendered_spin
    for k, f in enumerate(data.frames[:5]):
        cv2.imwrite(str(tmp_path / f"f{k:02d}.png"), np.round(np.clip(f, 0, 1) * 65535).astype(np.uint16))
    K = data.K
    sun = data.suns[0]
    out, fig = tmp_path / "seq.json", tmp_path / "seq.png"
    argv = ["--sequence", str(tmp_path), "--K", *map(str, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))]
    argv += [
        "--sun",
        *map(str, sun),
        "--json",
        str(out),
        "--plot",
        str(fig),
        "--csv",
        str(tmp_path / "r.csv"),
    ]
    assert main(argv) == 0
    r = json.loads(out.read_text())
    assert {"rotations", "translations", "ok", "spin_axis", "spin_rate", "loop_closures"} <= set(r)
    assert np.asarray(r["rotations"]).shape == (5, 3, 3) and len(r["ok"]) == 5 and len(r["frames"]) == 5
    axis = np.asarray(data.truth["axis_camera"])
    assert np.degrees(np.arccos(abs(np.asarray(r["spin_axis"]) @ axis))) < 15.0
    assert fig.stat().st_size > 10_000
