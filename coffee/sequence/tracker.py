"""A whole sequence's attitudes and spin state: keyframes, loop closures, a pose graph, a spin fit.

:func:`track_sequence` describes every frame once and matches it, through a :class:`Frontend`, with

- the nearest earlier frame joined to frame 0, up to ``max_bridge`` back; failing that, the previous frame
  even if its attitude is only predicted (a segment of its own, which a loop closure may join later);
- on a keyframe (the attitude moved ``keyframe_deg`` from the last keyframe), the last keyframe, when that
  is not the previous frame (kept within ``keyframe_gate_deg`` of the chain);
- on a keyframe, up to ``max_loops`` earlier keyframes at least ``min_loop_gap`` frames back whose attitude,
  predicted from the running estimate (the previous attitudes, or the spin fitted so far when the frame has
  no pose of its own), is within ``loop_deg`` of this frame's: the same face come back after a turn. Those
  nearest the sequence's step (clamped to [``min_loop_deg``, ``max_loop_target_deg``]) go first: a pair at
  no rotation has no baseline and no essential matrix. A candidate is a loop closure when its pose rests on
  ``min_loop_inliers`` and agrees with the prediction within ``loop_gate_deg``; the graph is then solved
  again, so later predictions start from the closed loop. The loop pairs tried stay within
  ``loop_budget`` a frame so far;
- on a keyframe, an earlier keyframe predicted within ``still_deg`` of it (a whole turn back at the same
  attitude under the same camera and sun, where the two frames differ by no motion at all), through the
  frontend's pure-rotation solve (:meth:`Frontend.rotation`, when it has one): a loop closure when a pure
  rotation explains the pair's matches, with the same inlier floor and gate.

The edges go into :func:`coffee.sequence.graph.solve_pose_graph` (gtsam), the attitudes into
:func:`coffee.sequence.spin.fit_spin` and, beyond the paper, :func:`coffee.sequence.spin.fit_torque_free`.
:class:`CoffeeFrontend` is ``Coffee.extract`` once a frame and ``Coffee.match`` + ``Coffee.solve`` on a pair,
the path of ``Coffee.relative_pose``; :class:`FeatureMethodFrontend` is a baseline's features (SIFT) into the
same pose solver.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from coffee.geometry.rotation import rotation_angle, rotation_vector
from coffee.geometry.uncertainty import rotation_exp
from coffee.sequence.graph import Edge, solve_pose_graph, solve_translations
from coffee.sequence.spin import SpinFit, TumbleFit, angular_velocities, fit_spin, fit_torque_free

__all__ = [
    "CoffeeFrontend",
    "FeatureMethodFrontend",
    "Frontend",
    "PairPose",
    "SequenceEstimate",
    "SequenceOptions",
    "check_sequence",
    "track_sequence",
]


@dataclass
class PairPose:
    """A frontend's relative pose of frame ``j`` against frame ``i`` (``X_j = R @ X_i + t``)."""

    ok: bool
    R: np.ndarray
    t: np.ndarray
    rotation_covariance: np.ndarray
    translation_covariance: np.ndarray
    num_inliers: int
    reason: str = ""


class Frontend(Protocol):
    """Features of one frame, and the relative pose of two frames' features."""

    name: str

    def features(self, image: np.ndarray, K: np.ndarray, sun: np.ndarray) -> Any:
        """One frame's features, or a string saying why there are none."""

    def pose(self, f0: Any, f1: Any, K: np.ndarray) -> PairPose:
        """The pose of the second frame against the first."""

    # Optional: rotation(f0, f1, K) -> PairPose, the rotation of two frames that differ by a rotation alone
    # (``coffee.geometry.estimate_rotation``, t zero); the tracker tries it on a keyframe's zero-motion loop
    # candidates and does without it when a frontend has none.


def _pair_pose(ok: bool, R, t, cov_r, cov_t, inliers: int, reason: str) -> PairPose:
    return PairPose(
        bool(ok and np.isfinite(cov_r).all()),
        np.asarray(R, np.float64),
        np.asarray(t, np.float64),
        np.asarray(cov_r, np.float64),
        np.asarray(cov_t, np.float64),
        int(inliers),
        reason or ("" if np.isfinite(cov_r).all() else "rotation covariance not determined"),
    )


class CoffeeFrontend:
    """COFFEE: ``Coffee.extract`` per frame, ``Coffee.match`` + ``Coffee.solve`` per pair."""

    name = "COFFEE"

    def __init__(self, coffee) -> None:
        self.coffee = coffee

    def features(self, image, K, sun):
        try:
            return self.coffee.extract(image, K, sun)
        except ValueError as err:  # no body in the frame, or bad pixels: this frame has no pose
            return str(err)

    def pose(self, f0, f1, K) -> PairPose:
        if not (f0.mask.any() and f1.mask.any()):
            return _pair_pose(False, np.eye(3), np.zeros(3), np.full((3, 3), np.inf), None, 0, "no keypoints")
        est = self.coffee.solve(self.coffee.match(f0, f1), K)
        return _pair_pose(
            est.ok,
            est.R,
            est.t,
            est.rotation_covariance,
            est.translation_covariance,
            int(est.inliers.sum()),
            est.reason,
        )

    def rotation(self, f0, f1, K) -> PairPose:
        """``coffee.geometry.estimate_rotation`` on ``Coffee.match``'s matches at the pipeline's threshold,
        its covariance through the pipeline's covariance model (``Coffee.covariance_scale`` and floor)."""
        from coffee.geometry import estimate_rotation

        if not (f0.mask.any() and f1.mask.any()):
            return _pair_pose(False, np.eye(3), np.zeros(3), np.full((3, 3), np.inf), None, 0, "no keypoints")
        m, c = self.coffee.match(f0, f1), self.coffee
        p = estimate_rotation(m.points0, m.points1, K, K, threshold_px=m.frame_pixels(c.pose_threshold_px))
        cov = p.covariance.inflated(c.covariance_scale, np.radians(c.covariance_floor_deg), p.t)
        return _pair_pose(p.ok, p.R, p.t, cov.rotation, cov.translation, p.num_inliers, p.reason)


class FeatureMethodFrontend:
    """A baseline's features (``coffee.eval.baselines.FeatureMethod``, e.g. SIFT), its ``pose_k`` best
    matches into ``coffee.geometry.estimate_relative_pose`` (MAGSAC, 1 px), as the pose benches run it."""

    def __init__(self, method, pose_k: int = 2000, refine: bool = False) -> None:
        self.method = method
        self.name = method.name
        self.pose_k = pose_k
        self.refine = refine

    def features(self, image, K, sun):
        return self.method.detect_and_describe(np.asarray(image, np.float32), K, sun)

    def pose(self, f0, f1, K) -> PairPose:
        from coffee.geometry import estimate_relative_pose

        kp0, kp1 = self._matched(f0, f1)
        p = estimate_relative_pose(
            kp0, kp1, K, K, method="magsac", threshold_px=1.0, refine=self.method.pose_refine(self.refine)
        )
        cov = p.covariance
        return _pair_pose(p.ok, p.R, p.t, cov.rotation, cov.translation, p.num_inliers, p.reason)

    def rotation(self, f0, f1, K) -> PairPose:
        """``coffee.geometry.estimate_rotation`` on the same matches, at the same 1 px."""
        from coffee.geometry import estimate_rotation

        kp0, kp1 = self._matched(f0, f1)
        p = estimate_rotation(kp0, kp1, K, K, threshold_px=1.0)
        cov = p.covariance
        return _pair_pose(p.ok, p.R, p.t, cov.rotation, cov.translation, p.num_inliers, p.reason)

    def _matched(self, f0, f1) -> tuple[np.ndarray, np.ndarray]:
        """The ``pose_k`` best matches' pixels in both frames."""
        from coffee.matching import metrics

        matches, scores = self.method.match(f0, f1)
        top = matches[metrics.rank_matches(scores)[: self.pose_k]]
        return f0.keypoints[top[:, 0]], f1.keypoints[top[:, 1]]


@dataclass
class SequenceOptions:
    """How :func:`track_sequence` builds its graph (see the module's docstring).

    Attributes:
        keyframe_deg: a frame whose attitude moved this far from the last keyframe is a keyframe.
        keyframe_gate_deg: largest angle between a keyframe edge's rotation and the chain's over the same
            frames (a few frames, so little drift).
        max_bridge: frames back a frame without a pose to its predecessor is matched with.
        loop_deg: largest predicted angle between a frame and a loop-closure candidate.
        min_loop_deg, max_loop_target_deg: the candidates' preferred angle is the sequence's median step,
            clamped to [min_loop_deg, max_loop_target_deg]; none is tried below ``min_loop_deg``.
        still_deg: an earlier keyframe predicted within this of a keyframe's attitude is tried as the same
            attitude come back (no motion: the frontend's pure-rotation solve). Only a turn that returns
            to the very attitude has no parallax, so it is tight; it leaves the running estimate's drift
            a few degrees (with 5 degrees, a tumble's near misses spent a fifth of its loop budget); 0 turns
            it off.
        max_loops: candidates tried per keyframe.
        loop_interval: frames after a loop closure before the next keyframe looks for one.
        loop_budget: loop-closure pairs tried per frame so far, at most (the time beyond the chain's: the
            pairs cost far more than describing the frames). Frames without candidates bank theirs, so
            the end of a first turn can close the loop at every frame.
        min_loop_gap: frames between a keyframe and its candidates at least.
        min_loop_inliers: inliers a loop closure rests on at least.
        loop_gate_deg: largest angle between a loop closure's rotation and its prediction.
        fit_tumble: fit Euler's equations too (beyond the paper); needs ``min_tumble_frames``.
    """

    keyframe_deg: float = 5.0
    keyframe_gate_deg: float = 3.0
    max_bridge: int = 2
    loop_deg: float = 35.0
    min_loop_deg: float = 5.0
    still_deg: float = 3.0
    max_loop_target_deg: float = 20.0
    max_loops: int = 1
    loop_interval: int = 1
    loop_budget: float = 0.5
    min_loop_gap: int = 4
    min_loop_inliers: int = 30
    loop_gate_deg: float = 30.0
    fit_tumble: bool = True
    min_tumble_frames: int = 12


@dataclass
class SequenceEstimate:
    """A sequence's attitudes and spin state (:func:`track_sequence`).

    Attributes:
        rotations: (N,3,3) camera 0 into camera i, ``X_i = R_i @ X_0 + t_i``; ``R_0 = I`` (identity where not
            ``ok``).
        translations: (N,3) ``t_i`` up to one scale (the edges' relative translations of unit mean length).
        ok: (N,) bool, the frames with an attitude.
        spin_axis: (3,) unit spin axis in the camera frame of frame 0 (NaN when not determined).
        spin_rate: radians a frame, ``R_i ~ expm(i * spin_rate * [spin_axis]x)`` for a uniform spin.
        loop_closures: (i, j) pairs, frame j matched with the earlier keyframe i.
        spin: the spin fit with its uncertainties (None when not determined).
        tumble: the torque-free fit, beyond the paper (None when not fitted or not determined).
        chained_rotations: (N,3,3) attitudes by chaining the sequential edges alone (``Coffee.track``'s way).
        rotation_covariances: (N,3,3) the graph's marginal covariances of each attitude (rad^2).
        angular_velocity: (N,3) rad/frame in the camera frame, from the graph's attitudes.
        keyframes: the keyframes' indices.
        edges: the graph's edges; ``edge_residuals_deg`` their rotation residuals after the solve.
        reasons: per frame, why it has no attitude ("" where it has).
        timings: seconds of ``features``, ``pairs``, ``graph``, ``spin``, ``total``.
    """

    rotations: np.ndarray
    translations: np.ndarray
    ok: np.ndarray
    spin_axis: np.ndarray
    spin_rate: float
    loop_closures: list[tuple[int, int]]
    spin: SpinFit | None = None
    tumble: TumbleFit | None = None
    chained_rotations: np.ndarray | None = None
    rotation_covariances: np.ndarray | None = None
    angular_velocity: np.ndarray | None = None
    keyframes: list[int] = field(default_factory=list)
    edges: list[Edge] = field(default_factory=list)
    edge_residuals_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reasons: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    pair_calls: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (lists; NaN as None)."""

        def clean(x):  # nested lists of floats, None where not finite (strict JSON has no NaN)
            a = np.asarray(x, np.float64)
            if a.ndim == 0:
                return float(a) if np.isfinite(a) else None
            return [clean(v) for v in a]

        out: dict[str, Any] = {
            "rotations": clean(self.rotations),
            "translations": clean(self.translations),
            "ok": [bool(v) for v in self.ok],
            "spin_axis": clean(self.spin_axis),
            "spin_rate": clean(self.spin_rate),
            "loop_closures": [[int(i), int(j)] for i, j in self.loop_closures],
            "keyframes": [int(k) for k in self.keyframes],
            "reasons": list(self.reasons),
            "timings": {k: float(v) for k, v in self.timings.items()},
        }
        if self.spin is not None:
            out["spin_axis_std_deg"] = clean(np.degrees(self.spin.axis_std_rad))
            out["spin_rate_std"] = clean(self.spin.rate_std)
            out["spin_residual_rms_deg"] = clean(self.spin.residual_rms_deg)
        if self.tumble is not None:
            out["tumble"] = {
                "inertia_ratios": clean(self.tumble.inertia_ratios),
                "momentum_direction": clean(self.tumble.momentum_direction),
                "momentum_std_deg": clean(np.degrees(self.tumble.momentum_std_rad)),
                "principal_axes": clean(self.tumble.principal_axes),
                "residual_rms_deg": clean(self.tumble.residual_rms_deg),
                "note": "beyond the paper: a torque-free rigid body fitted to the attitudes",
            }
        if self.angular_velocity is not None:
            out["angular_velocity"] = [
                None if not np.isfinite(w).all() else w.tolist() for w in self.angular_velocity
            ]
        out["edges"] = [
            {"i": e.i, "j": e.j, "kind": e.kind, "inliers": e.num_inliers, "residual_deg": clean(r)}
            for e, r in zip(self.edges, self.edge_residuals_deg)
        ]
        return out


def check_sequence(frames: Sequence, K, suns: Sequence) -> tuple[np.ndarray, list[np.ndarray]]:
    """Check a sequence's inputs at the boundary: (K (3,3), suns as (3,) float64 arrays).

    Raises:
        ValueError: fewer than 2 frames, K not (3,3) finite with positive focal lengths, or not one finite
            non-zero (3,) sun vector a frame. (The frames themselves are checked as they are read, so that
            a lazy sequence is read once.)
    """
    if len(frames) < 2:
        raise ValueError(f"a sequence needs at least 2 frames, got {len(frames)}")
    if len(suns) != len(frames):
        raise ValueError(f"got {len(frames)} frames but {len(suns)} sun vectors")
    K_ = np.asarray(K, np.float64)
    if K_.shape != (3, 3) or not np.isfinite(K_).all() or not (K_[0, 0] > 0 and K_[1, 1] > 0):
        raise ValueError(f"K must be a finite (3,3) matrix with positive focal lengths, got {K_.tolist()}")
    out = []
    for k, s in enumerate(suns):
        v = np.asarray(s, np.float64)
        if v.shape != (3,) or not np.isfinite(v).all() or not np.linalg.norm(v) > 0:
            raise ValueError(f"sun {k} must be a finite non-zero (3,) vector, got {np.shape(s)}")
        out.append(v / np.linalg.norm(v))
    return K_, out


def _step(R: np.ndarray, ok: np.ndarray, upto: int) -> np.ndarray | None:
    """The spin a frame over the last few frames with attitudes before ``upto`` (rotation vector), or None."""
    steps = [
        rotation_vector(R[k + 1] @ R[k].T) for k in range(max(0, upto - 6), upto - 1) if ok[k] and ok[k + 1]
    ]
    return np.median(np.asarray(steps), axis=0) if steps else None


def track_sequence(
    frontend: Frontend,
    frames: Sequence,
    K,
    suns: Sequence,
    options: SequenceOptions | None = None,
) -> SequenceEstimate:
    """Attitudes, translations (up to one scale) and spin state of a sequence through a pose graph.

    Args:
        frontend: features and pair poses (:class:`CoffeeFrontend`, :class:`FeatureMethodFrontend`).
        frames: N (H,W) float arrays in [0, 1].
        K: (3,3) intrinsics of every frame.
        suns: N (3,) vectors towards the sun, in each frame's camera coordinates.
        options: :class:`SequenceOptions` (defaults if None).

    Returns:
        A :class:`SequenceEstimate`; a frame without any pose has ``ok`` False and its reason.

    Raises:
        ValueError: bad input (:func:`check_sequence`; a frame that is not (H,W) when it is read).
    """
    o = options or SequenceOptions()
    K_, suns_ = check_sequence(frames, K, suns)
    N = len(frames)
    t_start = time.perf_counter()
    timings = {"features": 0.0, "pairs": 0.0, "graph": 0.0, "spin": 0.0}
    feats: list[Any] = []
    reasons = [""] * N
    R = np.tile(np.eye(3), (N, 1, 1))  # the running estimate: joined to frame 0, or predicted
    known = np.zeros(N, bool)  # R holds an attitude (measured or predicted)
    joined = np.zeros(N, bool)  # joined to frame 0 by edges
    has = np.zeros(N, bool)  # the frame has features
    known[0] = joined[0] = True
    chained = np.tile(np.eye(3), (N, 1, 1))
    chained_ok = np.zeros(N, bool)
    chained_ok[0] = True
    edges: list[Edge] = []
    loops: list[tuple[int, int]] = []
    last_loop = -(10**9)
    loop_tries = 0
    keyframes: list[int] = []
    calls = 0

    def pose(i: int, j: int, pure_rotation: bool = False) -> PairPose:
        nonlocal calls
        calls += 1
        t0 = time.perf_counter()
        solve = frontend.rotation if pure_rotation else frontend.pose  # type: ignore[attr-defined]
        p = solve(feats[i], feats[j], K_)
        timings["pairs"] += time.perf_counter() - t0
        return p

    def edge(i: int, j: int, p: PairPose, kind: str) -> Edge:
        e = Edge(i, j, p.R, p.t, p.rotation_covariance, p.translation_covariance, p.num_inliers, kind)
        edges.append(e)
        return e

    for j in range(N):
        t0 = time.perf_counter()
        image = np.asarray(frames[j])
        if image.ndim != 2:
            raise ValueError(f"frame {j} must be an (H,W) array, got shape {image.shape}")
        feats.append(frontend.features(image, K_, suns_[j]))
        timings["features"] += time.perf_counter() - t0
        has[j] = not isinstance(feats[j], str)
        if not has[j]:
            reasons[j] = f"features: {feats[j]}"
            continue
        if j == 0:
            keyframes.append(0)
            continue
        # Sequential edge: the nearest earlier frame joined to frame 0, up to max_bridge back across frames
        # without one; failing that, the previous frame even if its attitude is only predicted: a segment of
        # its own, which a loop closure or a later edge may join.
        tried = [i for i in range(j - 1, max(-1, j - 1 - o.max_bridge), -1) if joined[i] and has[i]]
        if j - 1 not in tried and known[j - 1] and has[j - 1]:
            tried.append(j - 1)
        measured = False
        for i in tried:
            p = pose(i, j)
            if not p.ok:
                reasons[j] = f"pair ({i}, {j}): {p.reason}"
                continue
            edge(i, j, p, "sequential")
            R[j], known[j], joined[j], measured = p.R @ R[i], True, joined[i], True
            if i == j - 1 and chained_ok[i]:
                chained[j], chained_ok[j] = p.R @ chained[i], True
            break
        if not measured:  # no pose of its own: predicted from the spin so far, for loop candidates
            last = max(k for k in range(j) if known[k])
            w = _step(R, known, last + 1)
            if w is None:
                continue
            R[j], known[j] = rotation_exp((j - last) * w) @ R[last], True
        k_last = keyframes[-1]
        if measured and rotation_angle(R[j] @ R[k_last].T) < np.radians(o.keyframe_deg):
            continue
        keyframes.append(j)
        if measured and k_last != j - 1 and has[k_last] and known[k_last]:
            p = pose(k_last, j)
            if p.ok and rotation_angle(p.R @ (R[j] @ R[k_last].T).T) < np.radians(o.keyframe_gate_deg):
                edge(k_last, j, p, "keyframe")
        # Loop closure candidates among earlier keyframes, predicted from the running estimate.
        w = _step(R, known, j)
        target = np.clip(np.degrees(np.linalg.norm(w)) if w is not None else 10.0, o.min_loop_deg,
                         o.max_loop_target_deg)  # fmt: skip
        # A keyframe predicted at this frame's very attitude is "still": no motion, so no essential matrix,
        # but a rotation the frontend's pure-rotation solve can measure (the nearest in attitude first).
        cands, still = [], []
        for k in keyframes[:-1] if j - last_loop >= o.loop_interval else []:
            if j - k < o.min_loop_gap or not (known[k] and has[k]):
                continue
            angle = np.degrees(rotation_angle(R[j] @ R[k].T))
            if o.min_loop_deg <= angle <= o.loop_deg:
                cands.append((abs(angle - target), k))
            elif angle < o.still_deg and hasattr(frontend, "rotation"):
                still.append((angle, k))
        tries = [(k, False) for _, k in sorted(cands)[: o.max_loops]]
        tries += [(k, True) for _, k in sorted(still)[:1]]
        closed = False
        for k, pure_rotation in tries:
            if loop_tries >= o.loop_budget * j:
                break
            loop_tries += 1
            p = pose(k, j, pure_rotation)
            if not p.ok or p.num_inliers < o.min_loop_inliers:
                continue
            if rotation_angle(p.R @ (R[j] @ R[k].T).T) > np.radians(o.loop_gate_deg):
                continue
            edge(k, j, p, "loop")
            loops.append((k, j))
            closed, last_loop = True, j
        if closed:
            t0 = time.perf_counter()
            sol = solve_pose_graph(N, edges, marginals=False)
            timings["graph"] += time.perf_counter() - t0
            R[sol.ok], joined = sol.rotations[sol.ok], sol.ok.copy()
            known |= joined

    t0 = time.perf_counter()
    sol = solve_pose_graph(N, edges)
    translations = solve_translations(sol.rotations, sol.edges, sol.ok)
    timings["graph"] += time.perf_counter() - t0
    for k in range(N):
        if sol.ok[k]:
            reasons[k] = ""
        elif not reasons[k]:
            reasons[k] = "no pose to any frame joined to frame 0"
    t0 = time.perf_counter()
    spin = tumble = None
    with contextlib.suppress(ValueError):  # fewer than 3 frames with an attitude: no spin
        spin = fit_spin(sol.rotations, sol.ok, sol.covariances)
    if o.fit_tumble and sol.ok.sum() >= o.min_tumble_frames:
        with contextlib.suppress(ValueError, np.linalg.LinAlgError):  # a motion that fixes no moments
            tumble = fit_torque_free(sol.rotations, sol.ok, sol.covariances)
    omega = angular_velocities(sol.rotations, sol.ok) if sol.ok.sum() >= 2 else np.full((N, 3), np.nan)
    timings["spin"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    return SequenceEstimate(
        rotations=sol.rotations,
        translations=translations,
        ok=sol.ok,
        spin_axis=spin.axis if spin is not None else np.full(3, np.nan),
        spin_rate=spin.rate if spin is not None else float("nan"),
        loop_closures=[
            (i, j) for i, j in loops if any(e.kind == "loop" and (e.i, e.j) == (i, j) for e in sol.edges)
        ],
        spin=spin,
        tumble=tumble,
        chained_rotations=np.where(chained_ok[:, None, None], chained, np.eye(3)),
        rotation_covariances=sol.covariances,
        angular_velocity=omega,
        keyframes=keyframes,
        edges=sol.edges,
        edge_residuals_deg=sol.residuals_deg,
        reasons=reasons,
        timings=timings,
        pair_calls=calls,
    )
