"""The pose graph: noisy relative rotations with loops recover the truth better than chaining them."""

from __future__ import annotations

import numpy as np
import pytest

from coffee.data.motion import random_rotation, steady_spin
from coffee.geometry.rotation import rotation_error
from coffee.geometry.uncertainty import rotation_exp
from coffee.sequence import Edge, solve_pose_graph, solve_translations, spanning_tree_rotations

CENTRE = (0.0, 0.0, 3.0)  # the body's centre in the camera frame: the camera sees it turn in place


def _edge(truth, i, j, rng, sigma_rad, kind="sequential", c=CENTRE):
    c = np.asarray(c)
    R_ij = truth[j] @ truth[i].T
    t_ij = (c - truth[j] @ c) - R_ij @ (c - truth[i] @ c)  # X_i = R_i X_0 + c - R_i c
    R = rotation_exp(rng.normal(0.0, sigma_rad, 3)) @ R_ij
    cov = sigma_rad**2 * np.eye(3)
    return Edge(i, j, R, t_ij / np.linalg.norm(t_ij), cov, 1e-4 * np.eye(3), 100, kind)


def _turn(n=37, step=10.0, seed=0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    return steady_spin(axis / np.linalg.norm(axis), step, n), rng


def test_a_closed_loop_beats_chaining():
    truth, rng = _turn()
    sigma = np.radians(0.5)
    seq = [_edge(truth, k, k + 1, rng, sigma) for k in range(len(truth) - 1)]
    loops = [_edge(truth, 0, 35, rng, sigma, "loop"), _edge(truth, 1, 36, rng, sigma, "loop")]
    chained, reached = spanning_tree_rotations(len(truth), seq)
    sol = solve_pose_graph(len(truth), seq + loops)
    assert reached.all() and sol.ok.all()
    chain_err = np.degrees(rotation_error(chained, truth))
    graph_err = np.degrees(rotation_error(sol.rotations, truth))
    assert graph_err[-1] < 0.5 * chain_err[-1] and graph_err.mean() < chain_err.mean()
    assert np.allclose(sol.rotations[0], np.eye(3), atol=1e-8)
    # The marginals grow away from frame 0 and shrink again towards the loop.
    std = np.sqrt(np.trace(sol.covariances, axis1=1, axis2=2))
    assert std[0] == 0 and std[18] > std[2] and std[18] > std[35]


def test_an_edge_weighs_by_its_covariance_and_an_outlier_is_dropped():
    truth, rng = _turn(8)
    edges = [_edge(truth, k, k + 1, rng, np.radians(0.05)) for k in range(7)]
    edges += [_edge(truth, k, k + 2, rng, np.radians(0.05), "keyframe") for k in range(6)]
    wrong = _edge(truth, 0, 7, rng, np.radians(0.05), "loop")
    wrong.R = rotation_exp(np.radians([0.0, 20.0, 0.0])) @ wrong.R
    sol = solve_pose_graph(8, [*edges, wrong])
    assert len(sol.dropped) == 1 and sol.dropped[0] is wrong
    assert np.degrees(rotation_error(sol.rotations, truth)).max() < 0.5
    # A vague edge moves little against precise ones.
    vague = _edge(truth, 0, 7, rng, np.radians(0.05), "loop")
    vague.R = rotation_exp(np.radians([0.0, 3.0, 0.0])) @ vague.R
    vague.rotation_covariance = np.radians(10.0) ** 2 * np.eye(3)
    sol = solve_pose_graph(8, [*edges, vague], reject_outliers=False)
    assert np.degrees(rotation_error(sol.rotations[7], truth[7])) < 0.5


def test_translations_follow_the_directions_up_to_scale():
    truth, rng = _turn(12, 12.0, seed=2)
    c = np.array([0.0, 0.0, 3.0])
    edges = [_edge(truth, k, k + 1, rng, 1e-6, c=c) for k in range(11)] + [_edge(truth, 0, 5, rng, 1e-6, c=c)]
    t = solve_translations(truth, edges, np.ones(12, bool))
    true_t = np.stack([c - R @ c for R in truth])
    scale = np.linalg.norm(true_t[1:]) / np.linalg.norm(t[1:])
    assert np.allclose(t[0], 0.0) and np.allclose(scale * t, true_t, atol=1e-4)


def test_disconnected_frames_are_not_ok_and_bad_edges_raise():
    truth, rng = _turn(5)
    sol = solve_pose_graph(5, [_edge(truth, 0, 1, rng, 0.01), _edge(truth, 3, 4, rng, 0.01)])
    assert sol.ok.tolist() == [True, True, False, False, False]
    assert np.allclose(sol.rotations[3], np.eye(3))
    with pytest.raises(ValueError, match="not between"):
        solve_pose_graph(3, [_edge(truth, 0, 3, rng, 0.01)])
    bad = _edge(truth, 0, 1, rng, 0.01)
    bad.rotation_covariance = np.full((3, 3), np.inf)
    with pytest.raises(ValueError, match="non-finite"):
        solve_pose_graph(2, [bad])
    with pytest.raises(ValueError, match="at least one frame"):
        solve_pose_graph(0, [])
    assert random_rotation(rng).shape == (3, 3)
