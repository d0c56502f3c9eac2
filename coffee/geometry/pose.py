"""Relative pose from matches: robust five-point estimation, cheirality, range scale, and pose errors.

The paper's last stage ("Pose Estimation"): correspondences -> essential matrix by Nister's five-point solver
inside a robust scheme -> ``(R, t)`` by the cheirality check -> metric ``t`` from the ranging sensor.

Conventions (docs/concepts.md): ``X1 = R @ X0 + t`` maps camera-0 coordinates into camera 1; pixels are
(x, y).
Every backend gets the points normalised by their own camera (``K^-1 [u, v, 1]``), so the two frames may have
different intrinsics, and a pixel threshold is converted with the mean focal length of both cameras.

``estimate_relative_pose`` never raises on bad data: it returns ``ok=False``, a human-readable ``reason``,
``R = I`` and ``t = 0``. Wrong *types or call signatures* (e.g. an unknown backend name) still raise, since
those are programming errors, not data. ``estimate_rotation`` is the same for frames that differ by a
rotation alone, where the five-point solver has no answer.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from coffee.checks import as_numpy, check_count
from coffee.geometry.epipolar import sampson_error
from coffee.geometry.rotation import _safe_norm, pose_matrix
from coffee.geometry.rotation import rotation_error as rotation_error  # the pose errors, beside the solver
from coffee.geometry.uncertainty import PoseCovariance, pose_covariance

__all__ = [
    "MIN_MATCHES",
    "POSE_METHODS",
    "RelativePose",
    "RelativePoseEstimator",
    "estimate_relative_pose",
    "estimate_rotation",
    "rotation_error",
    "translation_angle_error",
]

POSE_METHODS = ("magsac", "ransac", "kornia", "poselib")
MIN_MATCHES = 5  # the five-point solver's minimal sample
# |det K| below this is a singular camera: a real one has focal lengths of a pixel or more (det >= 1).
_MIN_DET_K = 1e-12
# A median inlier parallax under this fraction of the inlier threshold is no parallax at all.
_MIN_PARALLAX = 0.5
# Collinear points (:func:`_degeneracy`): the centred cloud's second singular value over sqrt(N) is the rms
# distance from the best line; under this fraction of the inlier threshold the points are on the line as far
# as any solver can tell. Or the spread across the line is under this ratio of the spread along it.
_COLLINEAR_FRACTION = 1e-2
_COLLINEAR_RATIO = 1e-6


@dataclass
class RelativePose:
    """The result of :func:`estimate_relative_pose` (numpy, float64).

    Attributes:
        R: (3,3) rotation, camera 0 -> camera 1. Identity when ``ok`` is False.
        t: (3,) translation; unit norm, or metric when a range was given. Zeros when ``ok`` is False.
        inliers: (N,) bool mask over the input matches (all False when no model was found).
        ok: whether a pose was found.
        reason: empty when ``ok``; otherwise why there is no pose.
        num_inliers: inliers of the returned pose (after the cheirality check).
        E: (3,3) essential matrix ``[t]_x R`` of the unit-norm pose (zeros when ``ok`` is False).
        scale: the factor applied to the unit ``t`` (1.0 without a range).
        method: the backend that produced it.
        time_s: wall time of the call.
        covariance: how well the inliers determine the pose (:func:`coffee.geometry.pose_covariance`):
            covariances of the rotation error vector and of the translation direction, in radians^2;
            infinite when ``ok`` is False.
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    ok: bool
    reason: str = ""
    num_inliers: int = 0
    E: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    scale: float = 1.0
    method: str = ""
    time_s: float = 0.0
    covariance: PoseCovariance = field(default_factory=PoseCovariance.undetermined)

    @property
    def T_0to1(self) -> np.ndarray:
        """(4,4) homogeneous form of ``(R, t)``."""
        return pose_matrix(self.R, self.t)

    @classmethod
    def failure(
        cls, reason: str, num_matches: int = 0, method: str = "", time_s: float = 0.0
    ) -> RelativePose:
        """No pose, and why: ``ok=False``, ``R = I``, ``t = 0``, none of the ``num_matches`` an inlier.

        The one form of "no pose" in coffee (``coffee.Coffee``'s results are built from it too).
        """
        return cls(
            R=np.eye(3),
            t=np.zeros(3),
            inliers=np.zeros(max(num_matches, 0), dtype=bool),
            ok=False,
            reason=reason,
            method=method,
            time_s=time_s,
        )


def _failure(n: int, reason: str, method: str, start: float) -> RelativePose:
    return RelativePose.failure(reason, n, method, time.perf_counter() - start)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _normalise(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ np.linalg.inv(K).T
    return h[:, :2] / h[:, 2:]


def _degeneracy(xn: np.ndarray, tol: float) -> str:
    """Why a normalised point set cannot support an essential matrix, or '' if it can."""
    centred = xn - xn.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] <= tol:
        return "all points are (nearly) identical"
    if s[1] <= tol * _COLLINEAR_FRACTION * max(1.0, math.sqrt(len(xn))) or s[1] / s[0] < _COLLINEAR_RATIO:
        return "all points are (nearly) collinear"
    return ""


# ---------------------------------------------------------------------------------------------- backends
# Each takes normalised points (N,2) float64, a threshold in normalised units and returns (E (3,3) or None,
# inlier mask (N,) bool, R or None, t or None); the cheirality check is applied afterwards for those that
# return only E.


def _opencv(x0, x1, K, thr, confidence, max_iterations, method_flag):
    import cv2  # on use: the pose errors below (imported by coffee.matching.metrics) need no OpenCV

    # Pixels with a shared K when the cameras agree (OpenCV's USAC is tuned for pixel thresholds and was more
    # reliable so); normalised points with the identity camera and a scaled threshold otherwise.
    E, mask = cv2.findEssentialMat(
        x0, x1, K, method=method_flag, prob=confidence, threshold=thr, maxIters=max_iterations
    )
    if E is None or mask is None or E.shape[0] < 3:
        return None, np.zeros(len(x0), bool), None, None
    mask = mask.ravel().astype(bool)
    # OpenCV may stack several solutions (3k x 3): keep the one with most cheirality-consistent inliers.
    best = (None, mask, None, None, -1)
    for k in range(E.shape[0] // 3):
        Ek = E[3 * k : 3 * k + 3]
        # No distance cut: the default (50 baselines) drops a far target seen over a short baseline.
        count, R, t, pose_mask, _ = cv2.recoverPose(
            Ek, x0, x1, K, distanceThresh=1e9, mask=mask.astype(np.uint8).copy()
        )
        if count > best[4]:
            best = (Ek, pose_mask.ravel() > 0, R, t.ravel(), count)
    return best[:4]


def _kornia(x0, x1, thr, confidence, max_iterations, weights, seed):
    from kornia.geometry.epipolar import motion_from_essential_choose_solution
    from kornia.geometry.ransac import RANSAC

    p0 = torch.from_numpy(x0)
    p1 = torch.from_numpy(x1)
    ransac = RANSAC(
        model_type="essential", inl_th=thr, confidence=confidence, seed=seed, max_samples=max_iterations
    )  # max_iter would count batches of 2048 samples: budget the samples themselves, like OpenCV
    w = None if weights is None else torch.from_numpy(weights)
    E, inl = ransac(p0, p1, w)
    if not bool(torch.isfinite(E).all()) or float(E.abs().sum()) == 0.0 or int(inl.sum()) < MIN_MATCHES:
        return None, inl.numpy().astype(bool), None, None
    eye = torch.eye(3, dtype=torch.float64)
    R, t, X, _ = motion_from_essential_choose_solution(E, eye, eye, p0, p1, mask=inl)
    # Cheirality inliers: in front of both cameras, among the epipolar inliers (like cv2.recoverPose).
    X = X.reshape(-1, 3)
    z1 = (X @ R.reshape(3, 3).T + t.reshape(1, 3))[:, 2]
    front = (X[:, 2] > 0) & (z1 > 0)
    mask = (inl & front).numpy().astype(bool)
    return E.numpy(), mask, R.reshape(3, 3).numpy(), t.reshape(3).numpy()


def _poselib(x0, x1, thr, confidence, max_iterations):
    import poselib

    camera = {"model": "PINHOLE", "width": 2, "height": 2, "params": [1.0, 1.0, 0.0, 0.0]}
    opts = {"max_epipolar_error": thr, "success_prob": confidence, "max_iterations": max_iterations}
    pose, info = poselib.estimate_relative_pose(x0, x1, camera, camera, opts, {})
    inl = np.asarray(info.get("inliers", []), dtype=bool)
    if inl.shape != (len(x0),) or info.get("num_inliers", 0) < MIN_MATCHES:
        return None, np.zeros(len(x0), bool), None, None
    R, t = np.asarray(pose.R), np.asarray(pose.t)
    return _skew(t / max(np.linalg.norm(t), 1e-300)) @ R, inl, R, t


def _triangulate(x0: np.ndarray, x1: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,3) camera-0 points of the (N,2) normalised matches under ``(R, t)`` (linear, OpenCV's DLT); rows
    at infinity are NaN."""
    import cv2

    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P1 = np.hstack([R, t.reshape(3, 1)])
    Xh = cv2.triangulatePoints(P0, P1, x0.T.copy(), x1.T.copy())
    with np.errstate(divide="ignore", invalid="ignore"):
        return (Xh[:3] / Xh[3]).T


def _range_scale(x0: np.ndarray, x1: np.ndarray, R: np.ndarray, t: np.ndarray, range_m: float) -> float:
    """Scale that makes the unit ``t`` metric: the range over the median triangulated inlier depth (camera 0).

    Assumption: ``range_m`` is the depth (camera-0 z, along the optical axis) of
    the observed target surface at frame 0, as a boresighted laser range finder gives it; the median depth
    of the triangulated inliers stands in for that surface depth.
    """
    z = _triangulate(x0, x1, R, t)[:, 2]
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) == 0:
        return float("nan")
    return float(range_m / np.median(z))


def _pinhole(K: np.ndarray) -> dict:
    return {"model": "PINHOLE", "width": 2, "height": 2, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}


def _refine(p0, p1, x0, x1, K0, K1, R, t, inliers, threshold_px: float, thr: float):
    """Polish ``(R, t)`` on the solver's ``inliers``; returns the refined ``(R, t, inliers)``, or None if it
    keeps fewer than five inliers (the solver's pose then stands).

    Levenberg-Marquardt (PoseLib's ``refine_relative_pose``) on the Sampson error of the inlying (N,2)
    matches, in pixels (``p0``, ``p1`` with ``K0``, ``K1``), under a Cauchy loss of scale ``threshold_px``:
    a continuous fit of every inlier rather than the solver's last sample or consensus step. Only the
    inliers: over all matches the loss's tails let consistent wrong matches pull (a briefly trained
    model's poses moved towards "no motion" in tests/test_pipeline.py). The inliers are then those of the
    refined pose among all matches: Sampson error under ``thr`` (the normalised points ``x0``, ``x1``) and
    in front of both cameras, for the sign of ``t`` that puts more of them there.
    """
    import poselib

    pose = poselib.CameraPose()
    pose.R, pose.t = R, t
    options = {"loss_type": "CAUCHY", "loss_scale": threshold_px, "max_iterations": 100}
    refined, _ = poselib.refine_relative_pose(
        p0[inliers], p1[inliers], pose, _pinhole(K0), _pinhole(K1), options
    )
    R, t = np.asarray(refined.R, np.float64), np.asarray(refined.t, np.float64).reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or np.linalg.norm(t) == 0:
        return None
    t = t / np.linalg.norm(t)
    E = torch.from_numpy(_skew(t) @ R)[None]
    err = sampson_error(torch.from_numpy(x0)[None], torch.from_numpy(x1)[None], E, squared=False)[0].numpy()
    # The Sampson error cannot tell t from -t, and the refinement may cross over: keep the sign under
    # which more of the epipolar inliers lie in front of both cameras (the cheirality check).
    best = None
    for sign in (1.0, -1.0):
        X0 = _triangulate(x0, x1, R, sign * t)
        with np.errstate(invalid="ignore"):
            front = (X0[:, 2] > 0) & ((X0 @ R.T + sign * t)[:, 2] > 0)
        keep = (err < thr) & front
        if best is None or keep.sum() > best[2].sum():
            best = (R, sign * t, keep)
    return best if best[2].sum() >= MIN_MATCHES else None


def _msac_cost(x0: np.ndarray, x1: np.ndarray, R: np.ndarray, t: np.ndarray, thr: float) -> float:
    """``sum min((e / thr)^2, 1)`` of the Sampson errors ``e`` of (N,2) normalised matches under the pose
    ``(R, t)``: how well it explains them all, each match beyond the threshold costing the same (MSAC's
    score). A loss whose cost keeps growing past the threshold, such as the polish's Cauchy loss, would let
    many consistent wrong matches pull the choice (a briefly trained model's towards "no motion")."""
    t = np.ravel(t) / max(float(np.linalg.norm(t)), 1e-12)
    E = torch.from_numpy(_skew(t) @ np.asarray(R, np.float64))[None]
    err = sampson_error(torch.from_numpy(x0)[None], torch.from_numpy(x1)[None], E, squared=False)[0].numpy()
    return float(np.minimum((err / thr) ** 2, 1.0).sum())


def estimate_relative_pose(
    kpts0: np.ndarray | torch.Tensor,
    kpts1: np.ndarray | torch.Tensor,
    K0: np.ndarray | torch.Tensor,
    K1: np.ndarray | torch.Tensor,
    method: str = "magsac",
    threshold_px: float = 1.0,
    confidence: float = 0.9999,
    max_iterations: int = 10000,
    range_m: float | None = None,
    weights: np.ndarray | torch.Tensor | None = None,
    seed: int | None = 0,
    refine: bool = False,
    trials: int = 3,
    min_inliers: int = MIN_MATCHES,
) -> RelativePose:
    """Robust relative pose of camera 1 w.r.t. camera 0 from pixel correspondences.

    Args:
        kpts0: (N,2) xy pixels in image 0 (numpy or torch).
        kpts1: (N,2) xy pixels in image 1, ``kpts1[i]`` matches ``kpts0[i]``.
        K0: (3,3) intrinsics of camera 0.
        K1: (3,3) intrinsics of camera 1.
        method: backend, one of ``"magsac"`` (OpenCV USAC_MAGSAC, the default: most accurate and fastest in
            ``python -m coffee.bench pose``), ``"ransac"`` (OpenCV RANSAC), ``"kornia"`` (kornia's
            ``RANSAC(model_type="essential")``) or ``"poselib"`` (PoseLib's LO-RANSAC with refinement).
        threshold_px: inlier threshold on the epipolar (Sampson) error, in pixels.
        confidence: RANSAC confidence.
        max_iterations: RANSAC iteration cap.
        range_m: optional depth of the target (camera-0 z, along the optical axis) at frame 0; turns the unit
            translation metric (see :func:`_range_scale`). A non-finite or non-positive range: ``ok=False``.
        weights: optional (N,) match confidences; matches with weight <= 0 (or non-finite) are left out, and
            the kornia backend uses them to guide its sampling.
        seed: random seed of the kornia backend and of the trials' orders (OpenCV and PoseLib are
            deterministic for one order of the matches).
        refine: polish the backend's pose on its inliers (Levenberg-Marquardt on the Sampson error under a
            Cauchy loss of scale ``threshold_px``, see :func:`_refine`) and take the inliers again. Off by
            default here; ``Coffee`` turns it on for its refined matches (``pose_refine``).
        trials: run the backend (and the polish) this many times, the first on the matches as given and
            the others on random orders of them, and keep the pose that explains all the matches best (the
            lowest MSAC cost of their Sampson errors at ``threshold_px``, :func:`_msac_cost`).
            A robust estimator stops once its best model seems certain enough, and now and then it stops
            on a wrong one that holds half the inliers: OpenCV's MAGSAC on a few percent of the orders of
            the same matches. 3 (the default) was chosen on validation pairs; 1 runs the backend once, on
            the matches as given.
        min_inliers: the fewest inliers (after the cheirality check) a pose may rest on; fewer give
            ``ok=False``. The five-point solver's 5 by default; a caller that would rather have no pose
            than one resting on a handful of matches asks for more (``Coffee.pose_min_inliers``).

    Returns:
        :class:`RelativePose`; ``ok=False`` with a ``reason`` (never an exception) on too few matches, NaN or
        infinite input, mismatched lengths, singular intrinsics, degenerate geometry (identical or collinear
        points, or no parallax: a pure rotation whose translation is unobservable) or a failed solver.
    """
    start = time.perf_counter()
    if method not in POSE_METHODS:
        raise ValueError(f"unknown pose method {method!r}; choose one of {POSE_METHODS}")
    trials = check_count(trials, "trials")
    min_inliers = check_count(min_inliers, "min_inliers", MIN_MATCHES)
    try:
        p0, p1 = as_numpy(kpts0, np.float64), as_numpy(kpts1, np.float64)
        K0n, K1n = as_numpy(K0, np.float64), as_numpy(K1, np.float64)
        w = None if weights is None else as_numpy(weights, np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        return _failure(0, f"inputs are not numeric arrays: {err}", method, start)
    n = len(p0) if p0.ndim >= 1 else 0
    why = _data_problem(p0, p1, K0n, K1n, w, range_m)
    if why:
        return _failure(n, why, method, start)

    use = np.ones(n, dtype=bool) if w is None else (np.isfinite(w) & (w > 0))
    if use.sum() < MIN_MATCHES:
        return _failure(
            n, f"too few matches with positive weight: {int(use.sum())} < {MIN_MATCHES}", method, start
        )
    idx = np.flatnonzero(use)
    x0, x1 = _normalise(p0[idx], K0n), _normalise(p1[idx], K1n)
    focal = 0.25 * (K0n[0, 0] + K0n[1, 1] + K1n[0, 0] + K1n[1, 1])
    thr = threshold_px / abs(focal)
    for name, xn in (("image 0", x0), ("image 1", x1)):
        why = _degeneracy(xn, thr)
        if why:
            return _failure(n, f"degenerate geometry: {why} in {name}", method, start)

    import cv2

    shared_K = np.allclose(K0n, K1n)
    rng = np.random.default_rng(seed)
    found = None  # (cost, E, inl, R, t) of the best trial so far
    error = None  # the first solver error, reported if no trial gives a pose
    for trial in range(trials):
        order = np.arange(len(idx)) if trial == 0 else rng.permutation(len(idx))
        try:
            wk = None if w is None else w[idx][order]
            pixels = (p0[idx][order], p1[idx][order], K0n, threshold_px) if shared_K else None
            E, inl, R, t = _run_backend(
                method, x0[order], x1[order], thr, pixels, wk, confidence, max_iterations, seed
            )
        except (cv2.error, RuntimeError, ValueError, np.linalg.LinAlgError) as err:
            error = error or err
            continue
        if E is None or R is None or t is None or not (np.isfinite(R).all() and np.isfinite(t).all()):
            continue
        inl = inl[np.argsort(order)]  # back to the matches' own order
        R, t = np.asarray(R, np.float64), np.ravel(np.asarray(t, np.float64))
        if refine and inl.sum() >= MIN_MATCHES:
            polished = _refine(p0[idx], p1[idx], x0, x1, K0n, K1n, R, t, inl, threshold_px, thr)
            if polished is not None:
                R, t, inl = polished
        cost = _msac_cost(x0, x1, R, t, thr) if trials > 1 else 0.0
        if found is None or cost < found[0]:
            found = (cost, E, inl, R, t)
    if found is None and error is not None:
        return _failure(n, f"{method} solver failed: {error}", method, start)
    if found is None:
        return _failure(n, f"{method} found no essential matrix with enough support", method, start)
    _, E, inl, R, t = found
    if inl.sum() < min_inliers:
        return _failure(
            n,
            f"too few inliers after the cheirality check: {int(inl.sum())} < {min_inliers}",
            method,
            start,
        )
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    t = t / np.linalg.norm(t)
    if _no_parallax(x0[inl], x1[inl], R, thr):
        return _failure(
            n,
            "degenerate geometry: no parallax (pure rotation or a distant scene), translation unobservable",
            method,
            start,
        )

    scale = 1.0
    if range_m is not None:
        scale = _range_scale(x0[inl], x1[inl], R, t, float(range_m))
        if not np.isfinite(scale):
            return _failure(
                n, "range scaling failed: no inlier triangulates in front of camera 0", method, start
            )

    inliers = np.zeros(n, dtype=bool)
    inliers[idx[inl]] = True
    covariance = pose_covariance(x0[inl], x1[inl], R, t)
    return RelativePose(
        R=R,
        t=t * scale,
        inliers=inliers,
        ok=True,
        reason="",
        num_inliers=int(inliers.sum()),
        E=_skew(t) @ R,
        scale=scale,
        method=method,
        time_s=time.perf_counter() - start,
        covariance=covariance,
    )


# estimate_rotation: its 2-point RANSAC's draws, and the passes of its refit on the inliers.
_ROTATION_DRAWS = 200
_ROTATION_REFITS = 3


def _bearings(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,2) pixels -> (N,3) unit viewing rays of camera ``K``."""
    rays = np.concatenate([_normalise(points, K), np.ones((len(points), 1))], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _kabsch(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """The rotation ``R`` minimising ``sum |b1 - R b0|^2`` over (N,3) rays (SVD, a proper rotation)."""
    U, _, Vt = np.linalg.svd(b1.T @ b0)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _reprojected(b0: np.ndarray, R: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """(N,2) pixels of the rays ``b0`` turned by ``R`` in camera ``K1`` (NaN behind it)."""
    X = b0 @ R.T @ K1.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(X[:, 2:] > 0, X[:, :2] / X[:, 2:], np.nan)


def estimate_rotation(
    kpts0: np.ndarray | torch.Tensor,
    kpts1: np.ndarray | torch.Tensor,
    K0: np.ndarray | torch.Tensor,
    K1: np.ndarray | torch.Tensor,
    threshold_px: float = 1.0,
    min_inlier_ratio: float = 0.9,
    seed: int = 0,
) -> RelativePose:
    """The rotation of camera 1 w.r.t. camera 0 when the two frames differ by a rotation alone (``t = 0``).

    The five-point solver has no answer there: without parallax the essential matrix is undefined (a body
    back at the attitude of an earlier frame under the same camera and sun, a slew of a camera far from the
    scene). A pure rotation maps each frame-0 ray onto its frame-1 match, ``b1 = R b0``: two matches fix it.
    A 2-point RANSAC (Kabsch on the rays) keeps the rotation whose reprojected frame-0 points land within
    ``threshold_px`` of their matches for most of them, refitted on its inliers.

    Args:
        kpts0, kpts1: (N,2) matched pixels in frames 0 and 1.
        K0, K1: (3,3) intrinsics.
        threshold_px: reprojection distance in frame-1 pixels under which a match is an inlier.
        min_inlier_ratio: the share of the matches a pure rotation must explain; fewer, and the frames differ
            by more than a rotation (parallax): ``ok=False``.
        seed: seed of the RANSAC draws.

    Returns:
        A :class:`RelativePose` with ``t`` zero and ``method="rotation"``, its covariance's rotation part the
        Gauss-Newton covariance of the inliers' reprojection residuals (the translation's infinite); or
        ``ok=False`` with the reason (bad input, too few matches, parallax).
    """
    start = time.perf_counter()
    method = "rotation"
    try:
        p0, p1 = as_numpy(kpts0, np.float64), as_numpy(kpts1, np.float64)
        K0n, K1n = as_numpy(K0, np.float64), as_numpy(K1, np.float64)
    except (TypeError, ValueError) as err:
        return _failure(0, f"inputs are not numeric arrays: {err}", method, start)
    n = len(p0) if p0.ndim >= 1 else 0
    why = _data_problem(p0, p1, K0n, K1n, None, None)
    if why.startswith("too few matches"):
        why = f"too few matches: {n} < {MIN_MATCHES}"
    if why:
        return _failure(n, why, method, start)
    if not (threshold_px > 0 and 0.0 < min_inlier_ratio <= 1.0):
        raise ValueError(
            f"threshold_px must be positive and min_inlier_ratio in (0, 1], got {threshold_px}, "
            f"{min_inlier_ratio}"
        )
    b0, b1 = _bearings(p0, K0n), _bearings(p1, K1n)

    def inliers_of(R: np.ndarray) -> np.ndarray:
        err = np.linalg.norm(_reprojected(b0, R, K1n) - p1, axis=1)
        return np.nan_to_num(err, nan=np.inf) < threshold_px

    rng = np.random.default_rng(seed)
    best = np.zeros(n, bool)
    for _ in range(_ROTATION_DRAWS):
        pick = rng.choice(n, 2, replace=False)
        if np.linalg.norm(np.cross(b0[pick[0]], b0[pick[1]])) < 1e-9:
            continue  # two rays along one line fix no rotation
        keep = inliers_of(_kabsch(b0[pick], b1[pick]))
        if keep.sum() > best.sum():
            best = keep
    if best.sum() < MIN_MATCHES:
        return _failure(n, f"no rotation explains {MIN_MATCHES} of the {n} matches", method, start)
    for _ in range(_ROTATION_REFITS):
        R = _kabsch(b0[best], b1[best])
        keep = inliers_of(R)
        if keep.sum() < MIN_MATCHES or np.array_equal(keep, best):
            break
        best = keep
    R = _kabsch(b0[best], b1[best])
    best = inliers_of(R)
    ratio = best.sum() / n
    if ratio < min_inlier_ratio:
        return _failure(
            n,
            f"not a pure rotation: one explains {int(best.sum())} of {n} matches ({ratio:.0%}) within "
            f"{threshold_px:g} px, under {min_inlier_ratio:.0%} (the frames have parallax)",
            method,
            start,
        )
    # Gauss-Newton on the reprojection residuals under R <- expm([d]x) R: d(R b0)/dd = -[R b0]x.
    X = b0[best] @ R.T
    fx, fy = K1n[0, 0], K1n[1, 1]
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    J_proj = np.zeros((len(X), 2, 3))
    J_proj[:, 0, 0], J_proj[:, 0, 2] = fx / z, -fx * x / z**2
    J_proj[:, 1, 1], J_proj[:, 1, 2] = fy / z, -fy * y / z**2
    J = -J_proj @ np.stack([_skew(v) for v in X])
    residuals = _reprojected(b0[best], R, K1n) - p1[best]
    dof = max(2 * int(best.sum()) - 3, 1)
    sigma2 = float((residuals**2).sum() / dof)
    H = np.einsum("nki,nkj->ij", J, J)
    rotation = sigma2 * np.linalg.pinv(H)
    unknown = np.full((3, 3), np.inf)  # no translation to know
    covariance = PoseCovariance(rotation, unknown, float(np.sqrt(sigma2)), int(best.sum()))
    return RelativePose(
        R=R,
        t=np.zeros(3),
        inliers=best,
        ok=True,
        num_inliers=int(best.sum()),
        method=method,
        time_s=time.perf_counter() - start,
        covariance=covariance,
    )


def _run_backend(method, x0, x1, thr, pixels, weights, confidence, max_iterations, seed):
    """One backend's (E, inliers, R, t) on (N,2) normalised points (see the backends above).

    ``pixels`` is ``(kpts0, kpts1, K, threshold_px)`` when both cameras share ``K`` (OpenCV then works on
    pixels), else None; ``weights`` (N,) or None guide the kornia backend's sampling.
    """
    import cv2

    if method in ("magsac", "ransac"):
        flag = cv2.USAC_MAGSAC if method == "magsac" else cv2.RANSAC
        args = pixels if pixels is not None else (x0, x1, np.eye(3), thr)
        return _opencv(*args, confidence, max_iterations, flag)
    if method == "kornia":
        return _kornia(x0, x1, thr, confidence, max_iterations, weights, seed)
    return _poselib(x0, x1, thr, confidence, max_iterations)


def _data_problem(
    p0: np.ndarray,
    p1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    w: np.ndarray | None,
    range_m: float | None,
) -> str:
    """What makes the inputs of :func:`estimate_relative_pose` unusable (shapes, values), or '' if nothing."""
    n = len(p0) if p0.ndim >= 1 else 0
    for name, a in (("kpts0", p0), ("kpts1", p1)):
        if a.ndim != 2 or a.shape[1] != 2:
            return f"{name} must have shape (N,2), got {a.shape}"
    if len(p0) != len(p1):
        return f"kpts0 and kpts1 have different lengths ({len(p0)} and {len(p1)})"
    for name, k in (("K0", K0), ("K1", K1)):
        if k.shape != (3, 3):
            return f"{name} must have shape (3,3), got {k.shape}"
        if not np.isfinite(k).all():
            return f"{name} contains NaN or infinite values"
        if abs(np.linalg.det(k)) < _MIN_DET_K:
            return f"{name} is singular: focal lengths must be non-zero"
    if w is not None and w.shape != (n,):
        return f"weights must have shape ({n},), got {w.shape}"
    if range_m is not None and not (np.isfinite(range_m) and range_m > 0):
        return f"range_m must be a positive finite number, got {range_m}"
    finite = np.isfinite(p0).all(axis=1) & np.isfinite(p1).all(axis=1)
    if not finite.all():
        return f"{int((~finite).sum())} of {n} matches contain NaN or infinite values"
    if n < MIN_MATCHES:
        return f"too few matches: {n} < {MIN_MATCHES} needed by the five-point solver"
    return ""


def _no_parallax(x0: np.ndarray, x1: np.ndarray, R: np.ndarray, thr: float) -> bool:
    """Whether a pure rotation ``R`` explains the (M,2) normalised inliers to well within the noise ``thr``.

    Then ``t`` is unobservable. Only a clear case counts: a target a few radii away seen at low resolution has
    a parallax of a pixel or two, and its rotation (what tracking needs) is still well determined.
    """
    b0 = np.concatenate([x0, np.ones((len(x0), 1))], axis=1) @ R.T
    pred = b0[:, :2] / b0[:, 2:]
    parallax = np.linalg.norm(pred - x1, axis=1)
    return bool(np.median(parallax) < _MIN_PARALLAX * thr)


class RelativePoseEstimator(nn.Module):
    """Module twin of :func:`estimate_relative_pose` holding the backend and its settings.

    Args:
        method: backend name, see :data:`POSE_METHODS`.
        threshold_px: inlier threshold in pixels.
        confidence: RANSAC confidence.
        max_iterations: RANSAC iteration cap.
        refine: polish the pose on its inliers (see :func:`estimate_relative_pose`).
        trials: runs of the backend, the best kept (see :func:`estimate_relative_pose`).
        min_inliers: the fewest inliers a pose may rest on (see :func:`estimate_relative_pose`).
    """

    def __init__(
        self,
        method: str = "magsac",
        threshold_px: float = 1.0,
        confidence: float = 0.9999,
        max_iterations: int = 10000,
        refine: bool = False,
        trials: int = 3,
        min_inliers: int = MIN_MATCHES,
    ) -> None:
        super().__init__()
        if method not in POSE_METHODS:
            raise ValueError(f"unknown pose method {method!r}; choose one of {POSE_METHODS}")
        self.method, self.threshold_px = method, threshold_px
        self.confidence, self.max_iterations, self.refine = confidence, max_iterations, refine
        self.trials = check_count(trials, "trials")
        self.min_inliers = check_count(min_inliers, "min_inliers", MIN_MATCHES)

    def forward(self, kpts0, kpts1, K0, K1, range_m: float | None = None, weights=None) -> RelativePose:
        return estimate_relative_pose(
            kpts0,
            kpts1,
            K0,
            K1,
            method=self.method,
            threshold_px=self.threshold_px,
            confidence=self.confidence,
            max_iterations=self.max_iterations,
            range_m=range_m,
            weights=weights,
            refine=self.refine,
            trials=self.trials,
            min_inliers=self.min_inliers,
        )


# ---------------------------------------------------------------------------------------------- errors


def translation_angle_error(t_est, t_gt):
    """Angle between translation directions, in radians, in [0, pi] (sign-aware: ``-t`` is pi away).

    ``atan2(|a x b|, a . b)``: scale-free, accurate for tiny and near-pi angles, finite gradient in torch. A
    zero vector has no direction: its error is pi/2 (the expectation of a random guess is also pi/2), with a
    zero gradient.

    Args:
        t_est: (...,3) numpy array or tensor.
        t_gt: (...,3), broadcastable with ``t_est``.

    Returns:
        (...) angles: numpy float64 for numpy inputs, a tensor for torch inputs.
    """
    if isinstance(t_est, torch.Tensor) or isinstance(t_gt, torch.Tensor):
        ref = t_est if isinstance(t_est, torch.Tensor) else t_gt
        a = torch.as_tensor(t_est, dtype=ref.dtype, device=ref.device)
        b = torch.as_tensor(t_gt, dtype=ref.dtype, device=ref.device)
        a, b = torch.broadcast_tensors(a, b)
        angle = torch.atan2(_safe_norm(torch.linalg.cross(a, b, dim=-1)), (a * b).sum(-1))
        degenerate = (_safe_norm(a) == 0) | (_safe_norm(b) == 0)
        return torch.where(degenerate, torch.full_like(angle, math.pi / 2), angle)
    a, b = np.broadcast_arrays(np.asarray(t_est, np.float64), np.asarray(t_gt, np.float64))
    angle = np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))
    degenerate = (np.linalg.norm(a, axis=-1) == 0) | (np.linalg.norm(b, axis=-1) == 0)
    return np.where(degenerate, math.pi / 2, angle)
