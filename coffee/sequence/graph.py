"""A pose graph over a sequence's attitudes: relative-pose edges in, every frame's attitude and position out.

Frame ``i``'s attitude is ``R_i`` (3,3), camera 0 into camera ``i`` (``X_i = R_i @ X_0 + t_i``, ``R_0 = I``).
An :class:`Edge` ``(i, j)`` is a relative pose of frame ``j`` against frame ``i`` (``X_j = R_ij @ X_i +
t_ij``), e.g. ``Coffee.solve`` on the two frames' matches, with the covariance of its rotation error vector
``w`` (``R_true = expm([w]x) @ R_ij``, :class:`coffee.PoseEstimate`'s ``rotation_covariance``).

The rotations are solved by gtsam's Levenberg-Marquardt on ``BetweenFactorRot3`` factors, one an edge with
its own covariance as the noise model and a Huber kernel, started from a spanning tree of the edges
(:func:`spanning_tree_rotations`). gtsam holds the camera-to-frame-0 rotations ``x_i = R_i^T``: for those its
between ``x_i^T x_j`` is ``R_ij^T`` and its right-hand error is ``-w``, with the covariance of ``w``. The
translations follow from the rotations and the edges' unit directions up to one scale
(:func:`solve_translations`, linear least squares in numpy).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from coffee.geometry.rotation import rotation_angle, rotation_vector

__all__ = ["Edge", "GraphSolution", "solve_pose_graph", "solve_translations", "spanning_tree_rotations"]

# Every edge's rotation covariance gets this much isotropic variance added (radians^2): the first-order
# covariance of a pose rests on its inliers' residuals alone and can be far smaller than the error a wrong
# or bunched set of matches leaves, which would let one edge outweigh the whole chain.
COVARIANCE_FLOOR_RAD2 = np.radians(0.05) ** 2
# Huber threshold on an edge's whitened residual (in sigmas): beyond it an edge weighs in linearly.
HUBER_K = 3.0
# After a first solve, edges whose whitened squared residual exceeds this (chi-square of 3 dof, p ~ 1e-6)
# are dropped and the graph solved again: a wrong loop closure that slipped through its gate.
OUTLIER_CHI2 = 30.0


@dataclass
class Edge:
    """One relative pose of a sequence's pose graph: frame ``j`` against frame ``i``.

    Attributes:
        i, j: frame indices (``i != j``).
        R: (3,3) rotation, camera ``i`` into camera ``j``.
        t: (3,) translation direction (unit, or zero when unknown).
        rotation_covariance: (3,3) covariance of the rotation error vector (rad^2), finite.
        translation_covariance: (3,3) covariance of the unit direction (rad^2, rank 2; may be infinite).
        num_inliers: the matches the pose rests on.
        kind: ``"sequential"``, ``"keyframe"`` or ``"loop"``.
    """

    i: int
    j: int
    R: np.ndarray
    t: np.ndarray
    rotation_covariance: np.ndarray
    translation_covariance: np.ndarray
    num_inliers: int = 0
    kind: str = "sequential"


@dataclass
class GraphSolution:
    """What :func:`solve_pose_graph` gives.

    Attributes:
        rotations: (N,3,3) attitudes ``R_i`` (identity where not ``ok``).
        covariances: (N,3,3) marginal covariance of each attitude's error vector against frame 0 (rad^2;
            zero at frame 0, infinite where not ``ok`` or where the marginals could not be had).
        ok: (N,) bool, the frames joined to frame 0 by edges.
        edges: the edges kept (outliers dropped).
        dropped: the edges dropped as outliers.
        residuals_deg: (len(edges),) each kept edge's rotation residual ``angle(R_ij^T R_j R_i^T)``.
    """

    rotations: np.ndarray
    covariances: np.ndarray
    ok: np.ndarray
    edges: list[Edge]
    dropped: list[Edge]
    residuals_deg: np.ndarray


def _check_edges(num_frames: int, edges: Sequence[Edge]) -> None:
    if num_frames < 1:
        raise ValueError(f"a pose graph needs at least one frame, got {num_frames}")
    for e in edges:
        if not (0 <= e.i < num_frames and 0 <= e.j < num_frames) or e.i == e.j:
            raise ValueError(f"edge ({e.i}, {e.j}) is not between two frames of {num_frames}")
        if np.shape(e.R) != (3, 3) or np.shape(e.rotation_covariance) != (3, 3):
            raise ValueError(f"edge ({e.i}, {e.j}): R and rotation_covariance must be (3,3)")
        if not np.isfinite(e.rotation_covariance).all():
            raise ValueError(f"edge ({e.i}, {e.j}) has a non-finite rotation covariance: leave it out")


def spanning_tree_rotations(num_frames: int, edges: Sequence[Edge]) -> tuple[np.ndarray, np.ndarray]:
    """Attitudes by composing edges along a breadth-first tree from frame 0, the best-determined edge first.

    Args:
        num_frames: N.
        edges: the graph's edges.

    Returns:
        rotations (N,3,3) (identity where unreached) and reached (N,) bool.
    """
    _check_edges(num_frames, edges)
    R = np.tile(np.eye(3), (num_frames, 1, 1))
    reached = np.zeros(num_frames, bool)
    reached[0] = True
    order = sorted(edges, key=lambda e: np.trace(e.rotation_covariance))
    neighbours: dict[int, list[tuple[int, np.ndarray]]] = {}
    for e in order:
        neighbours.setdefault(e.i, []).append((e.j, np.asarray(e.R)))
        neighbours.setdefault(e.j, []).append((e.i, np.asarray(e.R).T))
    queue = deque([0])
    while queue:
        a = queue.popleft()
        for b, R_ab in neighbours.get(a, []):
            if not reached[b]:
                R[b], reached[b] = R_ab @ R[a], True
                queue.append(b)
    return R, reached


def _gtsam():
    try:
        import gtsam
    except ImportError as err:  # a dependency of the package, but an environment may lack it
        raise ImportError("coffee.sequence's pose graph needs gtsam: pip install gtsam") from err
    return gtsam


def _noise(covariance: np.ndarray, robust: bool):
    gtsam = _gtsam()

    gaussian = gtsam.noiseModel.Gaussian.Covariance(covariance + COVARIANCE_FLOOR_RAD2 * np.eye(3))
    if not robust:
        return gaussian
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), gaussian)


def _optimise(num_frames: int, edges: Sequence[Edge], init: np.ndarray, ok: np.ndarray, robust: bool):
    gtsam = _gtsam()

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorRot3(0, gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
    for e in edges:
        R = np.asarray(e.R, np.float64)
        graph.add(gtsam.BetweenFactorRot3(e.i, e.j, gtsam.Rot3(R.T), _noise(e.rotation_covariance, robust)))
    values = gtsam.Values()
    for k in np.flatnonzero(ok):
        values.insert(int(k), gtsam.Rot3(init[k].T))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    R = np.tile(np.eye(3), (num_frames, 1, 1))
    for k in np.flatnonzero(ok):
        R[k] = result.atRot3(int(k)).matrix().T
    return R, graph, result


def _whitened_chi2(e: Edge, R: np.ndarray) -> float:
    w = rotation_vector(R[e.j] @ R[e.i].T @ np.asarray(e.R).T)  # R_true = expm([w]x) @ R_ij
    cov = np.asarray(e.rotation_covariance) + COVARIANCE_FLOOR_RAD2 * np.eye(3)
    return float(w @ np.linalg.solve(cov, w))


def solve_pose_graph(
    num_frames: int,
    edges: Sequence[Edge],
    init: np.ndarray | None = None,
    robust: bool = True,
    reject_outliers: bool = True,
    marginals: bool = True,
) -> GraphSolution:
    """Attitudes of every frame from relative-pose edges, each weighted by its rotation covariance.

    Args:
        num_frames: N (frame 0 fixes the gauge: ``R_0 = I``).
        edges: relative poses between frames (finite rotation covariances).
        init: (N,3,3) start; None: :func:`spanning_tree_rotations`.
        robust: a Huber kernel on each edge.
        reject_outliers: drop the edges whose whitened residual exceeds ``OUTLIER_CHI2`` after a first
            solve and solve again (an edge that would disconnect a frame is kept).
        marginals: compute each attitude's marginal covariance (gtsam ``Marginals`` of the graph without
            the kernel).

    Returns:
        A :class:`GraphSolution`.

    Raises:
        ValueError: no frame, an edge between frames that do not exist, or a non-finite covariance.
    """
    tree, ok = spanning_tree_rotations(num_frames, edges)
    start = tree if init is None else np.asarray(init, np.float64)
    if start.shape != (num_frames, 3, 3):
        raise ValueError(f"init must be ({num_frames},3,3), got {start.shape}")
    edges = [e for e in edges if ok[e.i] and ok[e.j]]
    R, _, _ = _optimise(num_frames, edges, start, ok, robust)
    dropped: list[Edge] = []
    if reject_outliers and edges:
        chi2 = np.array([_whitened_chi2(e, R) for e in edges])
        bad = chi2 > OUTLIER_CHI2
        if bad.any():
            kept = [e for e, b in zip(edges, bad) if not b]
            _, still = spanning_tree_rotations(num_frames, kept)
            if (still == ok).all():  # no frame loses its last edge
                dropped = [e for e, b in zip(edges, bad) if b]
                edges = kept
                R, _, _ = _optimise(num_frames, edges, R, ok, robust)
    cov = np.full((num_frames, 3, 3), np.inf)
    cov[0] = 0.0
    if marginals and len(edges):
        gtsam = _gtsam()
        _, graph, result = _optimise(num_frames, edges, R, ok, robust=False)
        try:
            m = gtsam.Marginals(graph, result)
            for k in np.flatnonzero(ok)[1:]:
                cov[k] = m.marginalCovariance(int(k))
        except RuntimeError:  # an indeterminant system: the covariances stay infinite
            pass
    residuals = np.array([np.degrees(rotation_angle(R[e.j] @ R[e.i].T @ np.asarray(e.R).T)) for e in edges])
    return GraphSolution(R, cov, ok, list(edges), dropped, residuals.reshape(-1))


def solve_translations(
    rotations: np.ndarray, edges: Sequence[Edge], ok: np.ndarray, smoothness: float = 0.1
) -> np.ndarray:
    """Every frame's translation ``t_i`` up to one scale, from the attitudes and the edges' directions.

    A tree of the edges from frame 0 (each frame joined by its edge to the nearest frame placed) composes
    the translations, ``t_j = R_ij t_i + s_e u_e`` (``R_ij = R_j R_i^T`` from the attitudes, ``u_e`` the
    edge's unit direction, ``s_e`` its unknown length), so every ``t_i`` is linear in the lengths ``s``.
    Every other edge asks ``u x (t_j - R_ij t_i) = 0``, each edge's rows weighted by the inverse of its
    direction's standard deviation; directions alone
    leave lengths undetermined where there are few loops, so successive tree edges are also asked, weakly
    (``smoothness``), for the same length. The lengths' mean is one (each solver's ``t`` is a unit vector).

    Args:
        rotations: (N,3,3) attitudes.
        edges: the graph's edges (those with a zero ``t`` are left out).
        ok: (N,) frames with an attitude.
        smoothness: weight of the equal-length rows against the direction rows (whose weight is one over
            the direction's standard deviation in radians).

    Returns:
        (N,3) translations (zero at frame 0 and where there is none).
    """
    N = len(rotations)
    usable = [e for e in edges if ok[e.i] and ok[e.j] and np.linalg.norm(np.asarray(e.t, np.float64)) > 0]
    out = np.zeros((N, 3))
    if not usable:
        return out
    tree: list[tuple[int, int, np.ndarray]] = []  # (parent, child, direction in the child's frame)
    M = np.zeros((N, 3, len(usable)))
    parent_edge = -np.ones(N, np.int64)
    seen = np.zeros(N, bool)
    seen[0] = True
    adjacency: dict[int, list[Edge]] = {}
    for e in usable:
        adjacency.setdefault(e.i, []).append(e)
        adjacency.setdefault(e.j, []).append(e)
    in_tree: set[int] = set()
    grown = True
    while grown:  # each frame joins by its edge to the nearest frame already placed (the chain, mostly)
        grown = False
        for b in range(N):
            if seen[b]:
                continue
            links = [e for e in adjacency.get(b, []) if seen[e.j if e.i == b else e.i]]
            if not links:
                continue
            e = min(links, key=lambda e: abs(e.j - e.i))
            a = e.j if e.i == b else e.i
            u = np.asarray(e.t, np.float64) / np.linalg.norm(e.t)
            R_ab = rotations[b] @ rotations[a].T
            # X_b = R_ab X_a + t_ab: t_ab = u for (i, j) = (a, b); for (b, a), t_ab = -R_ab u.
            d = u if e.i == a else -R_ab @ u
            col = len(tree)
            tree.append((a, b, d))
            M[b] = R_ab @ M[a]
            M[b][:, col] += d
            parent_edge[b] = col
            seen[b] = grown = True
            in_tree.add(id(e))
    others = [e for e in usable if id(e) not in in_tree]
    S = len(tree)
    M = M[:, :, :S]
    rows, rhs = [], []
    for e in others:
        u = np.asarray(e.t, np.float64) / np.linalg.norm(e.t)
        cov = np.asarray(e.translation_covariance, np.float64)
        sigma = np.sqrt(np.trace(cov) / 2.0) if np.isfinite(cov).all() else 1.0
        U = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]]) / max(sigma, 1e-3)
        R_ij = rotations[e.j] @ rotations[e.i].T
        rows.append(U @ (M[e.j] - R_ij @ M[e.i]))
        rhs.append(np.zeros(3))
    for col, (a, _, _) in enumerate(tree):
        if parent_edge[a] >= 0:
            r = np.zeros((1, S))
            r[0, col], r[0, parent_edge[a]] = smoothness, -smoothness
            rows.append(r)
            rhs.append(np.zeros(1))
    rows.append(np.full((1, S), 1e3 / S))  # mean length one
    rhs.append(np.array([1e3]))
    lengths = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    out[seen] = np.einsum("nij,j->ni", M[seen], lengths)
    return out
