"""Matching and pose metrics of the paper's "Results" section, computed from G and M.

Notation (the paper's): ``G`` is the (N,M) ground-truth correspondence matrix between the N keypoints of
image A and the M keypoints of image B; ``M`` the matrix of predicted matches. Predicted matches are kept
sparse here: ``matches`` (L,2) int pairs ``(i, j)`` with ``scores`` (L,), higher = more confident, so that
``M[i, j] = 1`` for each row. Everything is numpy (evaluation is never differentiated); torch tensors are
accepted and converted at the boundary.

Aggregation across pairs, stated once for every metric:

- precision / recall / F1 and the PR curve are **pooled**: the sums ``sum(G*M)``, ``sum(M)`` and
  ``sum(G)`` of the paper's formulas are taken over all pairs before dividing (a pair with many keypoints
  weighs more). The PR curve pools these sums at every score threshold.
- precision at K is pooled too (correct matches among each pair's K best, summed, over the number
  selected, summed); the mean of per-pair values is reported beside it.
- the median pixel error at n matches is the median over the union of every pair's n best matches.
- rotation errors are per pair; mean and standard deviation are over pairs.

No OpenCV and nothing from the evaluation package, so that training validation (``coffee.lit``) and
``python -m coffee.evaluate`` share it. The rotation error is ``coffee.geometry``'s and the depth
reprojection the ground truth's (``coffee.matching.ground_truth.reproject``): one of each.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from coffee.checks import as_numpy
from coffee.geometry.pose import rotation_error
from coffee.matching.ground_truth import ground_truth_matches, reproject

__all__ = [
    "PRCurve",
    "average_precision",
    "f1_score",
    "fps",
    "ground_truth_matrix",
    "match_correctness",
    "median_pixel_error_curve",
    "pixel_errors",
    "pooled_precision_at_k",
    "pr_curve",
    "precision_at_k",
    "precision_at_k_from_counts",
    "precision_recall_f1",
    "precision_recall_f1_from_counts",
    "rank_matches",
    "reproject_keypoints",
    "rotation_error",
    "rotation_error_stats",
    "top_k_hits",
]


def _check_matches(matches, scores=None) -> tuple[np.ndarray, np.ndarray | None]:
    m = as_numpy(matches).astype(np.int64).reshape(-1, 2) if np.size(matches) else np.zeros((0, 2), np.int64)
    s = None
    if scores is not None:
        s = as_numpy(scores, np.float64).reshape(-1)
        if s.shape[0] != m.shape[0]:
            raise ValueError(
                f"scores must have one entry per match: {s.shape[0]} scores, {m.shape[0]} matches"
            )
        if not np.isfinite(s).all():
            raise ValueError("scores contain NaN or infinite values")
    return m, s


def ground_truth_matrix(sample: dict, kpts0, kpts1, threshold: float = 1.0) -> np.ndarray:
    """The paper's G (N,M) bool for one pair sample and two keypoint sets (``ground_truth_matches``).

    Args:
        sample: a pair dict (``depth0, depth1 (1,H,W)``, ``K0, K1 (3,3)``, ``T_0to1 (4,4)``).
        kpts0: (N,2) xy pixels in image 0; kpts1: (M,2) in image 1.
        threshold: reprojection distance in pixels (the paper: 1).

    Returns:
        (N,M) bool.
    """
    f32 = torch.float32  # as training computes G
    k0, k1 = (_batch_of_one(as_numpy(k, np.float64).reshape(-1, 2), f32) for k in (kpts0, kpts1))
    if k0.shape[1] == 0 or k1.shape[1] == 0:
        return np.zeros((k0.shape[1], k1.shape[1]), bool)
    d0, d1 = (
        _batch_of_one(as_numpy(sample[k]).reshape(1, *as_numpy(sample[k]).shape[-2:]), f32)
        for k in ("depth0", "depth1")
    )
    K0, K1, T = (_batch_of_one(sample[k], f32) for k in ("K0", "K1", "T_0to1"))
    gt = ground_truth_matches(k0, k1, d0, d1, K0, K1, T, threshold=threshold)
    return gt.assignment[0].cpu().numpy().astype(bool)


def match_correctness(G, matches) -> np.ndarray:
    """``G[i, j]`` for every predicted match: which entries of M hit G.

    Args:
        G: (N,M) bool ground-truth correspondence matrix.
        matches: (L,2) int ``(i, j)`` pairs, 0 <= i < N, 0 <= j < M.

    Returns:
        (L,) bool.
    """
    G = as_numpy(G, bool)
    if G.ndim != 2:
        raise ValueError(f"G must have shape (N, M), got {G.shape}")
    m, _ = _check_matches(matches)
    if len(m) and (m.min() < 0 or m[:, 0].max() >= G.shape[0] or m[:, 1].max() >= G.shape[1]):
        raise ValueError(f"matches index outside G of shape {G.shape}")
    return G[m[:, 0], m[:, 1]] if len(m) else np.zeros(0, bool)


def f1_score(precision, recall):
    """Harmonic mean ``2PR/(P+R)``, 0 where both are 0: a float for floats, elementwise for arrays."""
    p, r = np.asarray(precision, np.float64), np.asarray(recall, np.float64)
    total = p + r
    f1 = np.where(total > 0, 2.0 * p * r / np.where(total > 0, total, 1.0), 0.0)
    return float(f1) if f1.ndim == 0 else f1


def _fraction(num, den) -> float:
    """``num / den`` as a float, 0 when ``den`` is 0 (counts: ints, floats or 0-d tensors)."""
    num, den = float(num), float(den)
    return num / den if den else 0.0


def precision_recall_f1_from_counts(num_correct, num_matches, num_positives) -> tuple[float, float, float]:
    """The paper's P, R and F1 from counts: ``sum(G*M)``, ``sum(M)`` and ``sum(G)``.

    The one place these ratios are formed: for one pair, or pooled (counts summed over pairs before
    dividing, see the module docstring). No matches gives P = 0; no ground truth, R = 0.

    Args:
        num_correct: correct matches ``sum(G*M)``.
        num_matches: predicted matches ``sum(M)``.
        num_positives: ground-truth correspondences ``sum(G)``.

    Returns:
        (precision, recall, f1) as floats.
    """
    p, r = _fraction(num_correct, num_matches), _fraction(num_correct, num_positives)
    return p, r, f1_score(p, r)


def precision_recall_f1(G, matches) -> tuple[float, float, float]:
    """The paper's P = sum(G*M)/sum(M), R = sum(G*M)/sum(G), F1 = 2PR/(P+R) for one pair.

    Duplicate rows of ``matches`` count once (M is a 0/1 matrix). An empty M gives P = 0; an empty G, R = 0.

    Args:
        G: (N,M) bool.
        matches: (L,2) int.

    Returns:
        (precision, recall, f1) as floats.
    """
    G = as_numpy(G, bool)
    m, _ = _check_matches(matches)
    m = np.unique(m, axis=0) if len(m) else m
    return precision_recall_f1_from_counts(int(match_correctness(G, m).sum()), len(m), int(G.sum()))


def rank_matches(scores) -> np.ndarray:
    """Indices that sort ``scores`` best (highest) first; ties keep their input order."""
    s = as_numpy(scores, np.float64).reshape(-1)
    if not np.isfinite(s).all():
        raise ValueError("scores contain NaN or infinite values")
    return np.argsort(-s, kind="stable")


def top_k_hits(correct, scores, k: int) -> tuple[int, int]:
    """The correct matches among the ``k`` best-scored of one pair, and how many were selected.

    When fewer than ``k`` matches survive the method's filter (Lowe ratio, mutual check), all of them are
    selected.

    Args:
        correct: (L,) bool, from :func:`match_correctness`.
        scores: (L,) float, higher is better.
        k: how many best matches to keep, > 0.

    Returns:
        (correct among the selected, number selected = min(k, L)).
    """
    if k <= 0:
        raise ValueError(f"k must be positive, got {k}")
    c = as_numpy(correct, bool).reshape(-1)
    order = rank_matches(scores)
    if len(order) != len(c):
        raise ValueError(f"correct and scores differ in length: {len(c)} vs {len(order)}")
    order = order[:k]
    return int(c[order].sum()), len(order)


def precision_at_k_from_counts(hits, selected) -> float:
    """Precision at K from :func:`top_k_hits` counts, of one pair or summed over pairs (pooled); 0 if none."""
    return _fraction(hits, selected)


def pooled_precision_at_k(correct: Sequence, scores: Sequence, k: int) -> float:
    """Precision at K pooled over pairs: the correct among each pair's ``k`` best, summed, over the number
    selected, summed (:func:`top_k_hits` per pair); 0 when nothing is selected.

    Args:
        correct: per pair, (L_p,) bool correctness of its matches.
        scores: per pair, (L_p,) scores, higher is better.
        k: how many best matches each pair contributes, > 0.
    """
    counts = [top_k_hits(c, s, k) for c, s in zip(correct, scores, strict=True)]
    return precision_at_k_from_counts(sum(h for h, _ in counts), sum(n for _, n in counts))


def precision_at_k(correct, scores, k: int) -> tuple[float, int]:
    """Precision among the ``k`` best-scored matches of one pair (see :func:`top_k_hits`).

    Returns:
        (precision, number of matches selected). Precision is 0 when there are none.
    """
    hits, selected = top_k_hits(correct, scores, k)
    return precision_at_k_from_counts(hits, selected), selected


@dataclass
class PRCurve:
    """A pooled precision-recall curve from a sweep of the match-score threshold.

    Attributes:
        thresholds: (T,) the distinct scores, decreasing; point t keeps matches with score >= thresholds[t].
        precision: (T,) pooled precision at each threshold.
        recall: (T,) pooled recall at each threshold.
        auc: area under the curve, see :func:`average_precision`.
        best_f1: the largest F1 over the sweep.
        best_threshold: the threshold that gives it (nan when there are no matches).
        num_positives: sum(G) over all pairs.
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    auc: float
    best_f1: float
    best_threshold: float
    num_positives: int


def average_precision(precision, recall) -> float:
    """Area under a PR curve as the step sum ``sum_t (R_t - R_{t-1}) P_t`` with ``R_{-1} = 0``.

    The rule of scikit-learn's average precision: rectangles of the precision at each threshold over the
    recall it adds, no interpolation (trapezoids overestimate the area when precision jumps). Recall
    never reaches 1 when a method's filter drops true correspondences; the area then covers only the
    reached recall range, so a method that finds few of the true matches is penalised.

    Args:
        precision: (T,) precision at decreasing thresholds.
        recall: (T,) matching recall, non-decreasing.

    Returns:
        The area in [0, 1].
    """
    p = as_numpy(precision, np.float64).reshape(-1)
    r = as_numpy(recall, np.float64).reshape(-1)
    if p.shape != r.shape:
        raise ValueError(f"precision and recall differ in length: {p.shape} vs {r.shape}")
    if len(r) == 0:
        return 0.0
    if np.any(np.diff(r) < -1e-12):
        raise ValueError("recall must be non-decreasing along the sweep")
    dr = np.diff(np.concatenate([[0.0], r]))
    return float(np.sum(dr * p))


def pr_curve(correct: Sequence, scores: Sequence, num_positives: Sequence[int] | int) -> PRCurve:
    """Pooled PR curve over pairs, sweeping the threshold through every distinct score.

    At threshold t, M_t holds each pair's matches with score >= t; the paper's sums are pooled over pairs:
    ``P(t) = sum_pairs TP(t) / sum_pairs |M_t|`` and ``R(t) = sum_pairs TP(t) / sum_pairs sum(G)``.

    Args:
        correct: per pair, (L_p,) bool correctness of its matches (or one array for a single pair).
        scores: per pair, (L_p,) scores, higher is better.
        num_positives: per pair sum(G), or their total.

    Returns:
        A :class:`PRCurve`.
    """
    if isinstance(correct, np.ndarray | torch.Tensor):
        correct, scores = [correct], [scores]
    if len(correct) != len(scores):
        raise ValueError(f"{len(correct)} correctness arrays but {len(scores)} score arrays")
    c = np.concatenate([as_numpy(x, bool).reshape(-1) for x in correct]) if correct else np.zeros(0, bool)
    s = np.concatenate([as_numpy(x, np.float64).reshape(-1) for x in scores]) if scores else np.zeros(0)
    if c.shape != s.shape:
        raise ValueError(f"correctness and scores differ in length: {c.shape} vs {s.shape}")
    n_pos = int(np.sum(num_positives))
    if len(s) == 0:
        z = np.zeros(0)
        return PRCurve(z, z, z, 0.0, 0.0, math.nan, n_pos)
    order = rank_matches(s)
    s, c = s[order], c[order]
    tp = np.cumsum(c)
    # One point per distinct threshold: the last index of each run of tied scores.
    last = np.r_[np.nonzero(np.diff(s))[0], len(s) - 1]
    tp, n = tp[last].astype(np.float64), (last + 1).astype(np.float64)
    precision = tp / n
    recall = tp / n_pos if n_pos else np.zeros_like(tp)
    f1 = f1_score(precision, recall)
    best = int(np.argmax(f1))
    return PRCurve(
        thresholds=s[last],
        precision=precision,
        recall=recall,
        auc=average_precision(precision, recall),
        best_f1=float(f1[best]),
        best_threshold=float(s[last][best]),
        num_positives=n_pos,
    )


def _batch_of_one(x, dtype=torch.float64) -> torch.Tensor:
    """A (1, ...) tensor of an array; (N,2) points stay (1,N,2) even when N = 0."""
    a = as_numpy(x, np.float64)
    return torch.from_numpy(a).to(dtype)[None]


def reproject_keypoints(kpts0, depth0, K0, K1, T_0to1) -> tuple[np.ndarray, np.ndarray]:
    """Where the keypoints of image A land in image B, from A's depth and the relative pose.

    The ground truth's reprojection (:func:`coffee.matching.ground_truth.reproject`, bilinear depth), so
    that a match's pixel error and its correctness in G come from the same numbers. Keypoints without
    trustworthy depth (background, a silhouette or an occluding edge) or landing behind camera B get none.

    Args:
        kpts0: (N,2) xy pixels in A.
        depth0: (H,W) or (1,H,W) camera-z depth of A, 0 where there is no surface.
        K0, K1: (3,3) intrinsics.
        T_0to1: (4,4) pose, ``X1 = R X0 + t``.

    Returns:
        (N,2) xy pixels in B (nan where invalid) and (N,) bool validity.
    """
    K0, K1, T = (as_numpy(a, np.float64) for a in (K0, K1, T_0to1))
    if K0.shape != (3, 3) or K1.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K0, K1 must be (3,3) and T_0to1 (4,4), got {K0.shape}, {K1.shape}, {T.shape}")
    depth = as_numpy(depth0, np.float64)
    xy, z1, valid = reproject(
        _batch_of_one(as_numpy(kpts0, np.float64).reshape(-1, 2)),
        _batch_of_one(depth.reshape(1, *depth.shape[-2:])),
        *(_batch_of_one(a) for a in (K0, K1, T)),
    )
    valid = (valid & (z1 > 1e-9))[0].numpy()
    xy = xy[0].numpy().copy()
    xy[~valid] = np.nan
    return xy, valid


def pixel_errors(kpts0, kpts1, matches, depth0, K0, K1, T_0to1) -> np.ndarray:
    """L2 distance between each matched keypoint in B and the ground-truth reprojection of its partner in A.

    Args:
        kpts0: (N,2), kpts1: (M,2) xy pixels.
        matches: (L,2) int.
        depth0, K0, K1, T_0to1: as in :func:`reproject_keypoints`.

    Returns:
        (L,) pixel errors, nan where keypoint i has no reprojection (no surface under it).
    """
    m, _ = _check_matches(matches)
    xy, _ = reproject_keypoints(kpts0, depth0, K0, K1, T_0to1)
    k1 = as_numpy(kpts1, np.float64).reshape(-1, 2)
    if len(m) == 0:
        return np.zeros(0)
    return np.linalg.norm(k1[m[:, 1]] - xy[m[:, 0]], axis=1)


def median_pixel_error_curve(errors: Sequence, scores: Sequence, counts: Sequence[int]) -> np.ndarray:
    """Median pixel error against the number of matches kept, matches ranked by score.

    For each n in ``counts``, each pair contributes its n best-scored matches (all of them when it has
    fewer); the value is the median of their errors pooled over pairs, ignoring matches without ground
    truth (nan errors). nan where no match contributes.

    Args:
        errors: per pair, (L_p,) pixel errors from :func:`pixel_errors`.
        scores: per pair, (L_p,) scores.
        counts: the numbers of matches n, e.g. (10, 20, 50, 100, ...).

    Returns:
        (len(counts),) medians in pixels.
    """
    if len(errors) != len(scores):
        raise ValueError(f"{len(errors)} error arrays but {len(scores)} score arrays")
    out = []
    for n in counts:
        if n <= 0:
            raise ValueError(f"counts must be positive, got {n}")
        chosen = [as_numpy(e, np.float64)[rank_matches(s)[:n]] for e, s in zip(errors, scores)]
        pooled = np.concatenate(chosen) if chosen else np.zeros(0)
        pooled = pooled[np.isfinite(pooled)]
        out.append(float(np.median(pooled)) if len(pooled) else math.nan)
    return np.asarray(out)


def rotation_error_stats(errors) -> tuple[float, float]:
    """Mean and (population) standard deviation of per-pair rotation errors in radians; nan if empty."""
    e = as_numpy(errors, np.float64).reshape(-1)
    if len(e) == 0:
        return math.nan, math.nan
    return float(e.mean()), float(e.std())


def fps(seconds_per_frame) -> float:
    """Frames per second from per-frame wall times: ``1 / mean(seconds)``."""
    t = as_numpy(seconds_per_frame, np.float64).reshape(-1)
    if len(t) == 0 or t.mean() <= 0:
        return math.nan
    return float(1.0 / t.mean())
