"""Run every method on the same pairs and measure them with the same code (the paper's "Results").

For each pair and method: detect and describe both images, match, compute the ground truth ``G`` on the
method's own keypoints (``coffee.matching.ground_truth_matches``: depth reprojection under
``gt_threshold`` px with an occlusion check), then

- P@K for K in ``ks`` (matches ranked by score after the method's filter),
- the pooled PR curve over the match-score threshold, its AUC (step-wise average precision) and best F1,
- the median pixel error against the number of ranked matches,
- the rotation error of robust five-point RANSAC on the K best matches for K in ``pose_ks``. A pair where
  no pose is found (fewer than 5 matches, degenerate, solver failure) counts with the identity rotation
  (a tracker that cannot update keeps its last attitude), and the failures are counted beside it,
- frames per second of the tracking loop: one image described, matched with the previous and a pose
  solved per frame, i.e. ``mean(t_detect0, t_detect1) + t_match + t_pose`` at the largest pose K.

:func:`run_evaluation` returns a JSON-able dict of every number; :func:`write_outputs` writes it with the
markdown tables and plots (see :mod:`coffee.eval.report` and :mod:`coffee.eval.plots`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from coffee.checks import as_numpy
from coffee.eval import plots, report
from coffee.eval.baselines import FeatureMethod
from coffee.geometry import determine_pose, estimate_relative_pose
from coffee.matching import metrics
from coffee.timing import stage

__all__ = ["MethodRecord", "run_evaluation", "summarise", "write_outputs"]


@dataclass
class MethodRecord:
    """Per-pair raw results of one method (kept for the plots; summarised by :func:`summarise`)."""

    name: str
    unavailable: str | None = None
    ratio: float = math.nan
    correct: list[np.ndarray] = field(default_factory=list)
    scores: list[np.ndarray] = field(default_factory=list)
    pixel_errors: list[np.ndarray] = field(default_factory=list)
    num_positives: list[int] = field(default_factory=list)
    num_keypoints: list[tuple[int, int]] = field(default_factory=list)
    rotation_errors: dict[int, list[float]] = field(default_factory=dict)
    pose_ok: dict[int, list[bool]] = field(default_factory=dict)
    t_detect: list[float] = field(default_factory=list)
    t_match: list[float] = field(default_factory=list)
    t_pose: dict[int, list[float]] = field(default_factory=dict)
    example: dict[str, Any] | None = None


def _evaluate_pair(
    method: FeatureMethod,
    sample: dict,
    rec: MethodRecord,
    pose_ks: Sequence[int],
    pose_method: str,
    pose_threshold: float,
    pose_refine: bool,
    gt_threshold: float,
    keep_example: bool,
    pose_trials: int = 3,
) -> None:
    times: dict[str, float] = {}
    with stage(times, "detect0"):
        f0 = method.detect_and_describe(sample["image0"], sample.get("K0"), sample.get("sun0"))
    with stage(times, "detect1"):
        f1 = method.detect_and_describe(sample["image1"], sample.get("K1"), sample.get("sun1"))
    # As the method's pipeline matches a pair: COFFEE may look again with both frames detected anew, and
    # then the ground truth, the precision and the pose are those features'.
    with stage(times, "match"):
        f0, f1, matches, scores = method.match_pair(f0, f1)
    G = metrics.ground_truth_matrix(sample, f0.keypoints, f1.keypoints, gt_threshold)
    K0, K1, T = as_numpy(sample["K0"]), as_numpy(sample["K1"]), as_numpy(sample["T_0to1"]).astype(np.float64)
    rec.correct.append(metrics.match_correctness(G, matches))
    rec.scores.append(scores)
    rec.num_positives.append(int(G.sum()))
    rec.num_keypoints.append((len(f0), len(f1)))
    # Where the method puts each match in frame 1 (a refined position for a method that refines): the
    # pixel errors and the poses use these; G and the precision count the keypoints matched. Its time
    # counts in the pose stage (COFFEE's refiner runs inside its match, which ranks by it).
    with stage(times, "refine"):
        points1 = method.match_points(f0, f1, matches)
    along = np.stack([matches[:, 0], np.arange(len(matches))], 1)
    rec.pixel_errors.append(metrics.pixel_errors(f0.keypoints, points1, along, sample["depth0"], K0, K1, T))
    rec.t_detect.extend([times["detect0"], times["detect1"]])
    rec.t_match.append(times["match"])
    order = metrics.rank_matches(scores)
    # COFFEE localises keypoints in its working frame: the threshold its pipeline uses, in this pair's pixels.
    threshold = method.pose_threshold(f0, f1, pose_threshold)
    refine = method.pose_refine(pose_refine)
    for k in pose_ks:
        top = order[:k]
        pose_time = {"pose": times["refine"]}
        with stage(pose_time, "pose"):
            pose = estimate_relative_pose(
                f0.keypoints[matches[top, 0]],
                points1[top],
                K0,
                K1,
                method=pose_method,
                threshold_px=threshold,
                refine=refine,
                trials=pose_trials,
                min_inliers=method.pose_min_inliers(),
            )
            pose, _ = determine_pose(
                pose,
                f0.keypoints[matches[top, 0]],
                points1[top],
                K0,
                K1,
                threshold,
                method.pose_check(),
                method=pose_method,
                refine=refine,
            )
        rec.t_pose.setdefault(k, []).append(pose_time["pose"])
        # No pose: the identity (RelativePose.R is the identity when ok is False).
        R = pose.R if pose.ok else np.eye(3)
        rec.rotation_errors.setdefault(k, []).append(float(metrics.rotation_error(R, T[:3, :3])))
        rec.pose_ok.setdefault(k, []).append(bool(pose.ok))
    if keep_example:
        rec.example = {
            "image0": np.asarray(as_numpy(sample["image0"]), np.float32).squeeze(),
            "image1": np.asarray(as_numpy(sample["image1"]), np.float32).squeeze(),
            "kpts0": f0.keypoints,
            "kpts1": f1.keypoints,
            "matches": matches,
            "scores": scores,
            "correct": rec.correct[-1],
        }


def summarise(
    rec: MethodRecord,
    ks: Sequence[int],
    pose_ks: Sequence[int],
    pixel_counts: Sequence[int],
    gt_threshold: float = 1.0,
) -> dict[str, Any]:
    """Every number of one method, JSON-able (nan for undefined values, ``unavailable`` when not run).

    ``precision_at_k`` counts the paper's G (one partner per keypoint, the nearest reprojection within
    ``gt_threshold``); ``precision_at_k_reprojection`` counts a match correct when its frame-1 keypoint lies
    within ``gt_threshold`` of the frame-0 keypoint's reprojection, whoever G paired them with. The two part
    where keypoints crowd closer than the threshold: G then calls a neighbour's partner wrong.
    """
    if rec.unavailable:
        return {"name": rec.name, "unavailable": rec.unavailable}
    out: dict[str, Any] = {"name": rec.name, "unavailable": None, "lowe_ratio": rec.ratio}
    n_pairs = len(rec.correct)
    out["num_pairs"] = n_pairs
    out["mean_keypoints"] = float(np.mean([a + b for a, b in rec.num_keypoints]) / 2) if n_pairs else math.nan
    out["mean_matches"] = float(np.mean([len(c) for c in rec.correct])) if n_pairs else math.nan
    out["mean_gt_matches"] = float(np.mean(rec.num_positives)) if n_pairs else math.nan
    out["precision"], out["recall"], out["f1"] = metrics.precision_recall_f1_from_counts(
        sum(int(c.sum()) for c in rec.correct), sum(len(c) for c in rec.correct), sum(rec.num_positives)
    )
    pk, pk_mean = {}, {}
    for k in ks:
        pk[str(k)] = metrics.pooled_precision_at_k(rec.correct, rec.scores, k)
        per_pair = [metrics.precision_at_k(c, s, k)[0] for c, s in zip(rec.correct, rec.scores)]
        pk_mean[str(k)] = float(np.mean(per_pair)) if per_pair else math.nan
    out["precision_at_k"], out["precision_at_k_mean_of_pairs"] = pk, pk_mean
    # NaN errors (no surface behind a keypoint) compare False: wrong, as G calls them.
    near = [np.asarray(e) < gt_threshold for e in rec.pixel_errors]
    out["precision_at_k_reprojection"] = {
        str(k): metrics.pooled_precision_at_k(near, rec.scores, k) for k in ks
    }
    curve = metrics.pr_curve(rec.correct, rec.scores, rec.num_positives)
    out["pr_auc"], out["best_f1"], out["best_threshold"] = curve.auc, curve.best_f1, curve.best_threshold
    # Thin the curve for the JSON (every point would be one per match).
    idx = np.unique(np.linspace(0, len(curve.recall) - 1, min(200, len(curve.recall))).astype(int))
    out["pr_curve"] = {
        "recall": curve.recall[idx].tolist() if len(idx) else [],
        "precision": curve.precision[idx].tolist() if len(idx) else [],
        "threshold": curve.thresholds[idx].tolist() if len(idx) else [],
    }
    med = metrics.median_pixel_error_curve(rec.pixel_errors, rec.scores, pixel_counts)
    out["median_pixel_error"] = {str(n): float(v) for n, v in zip(pixel_counts, med)}
    rot = {}
    for k in pose_ks:
        errs = rec.rotation_errors.get(k, [])
        mean, std = metrics.rotation_error_stats(errs)
        ok = rec.pose_ok.get(k, [])
        rot[str(k)] = {
            "mean": mean,
            "std": std,
            "median": float(np.median(errs)) if errs else math.nan,
            "failures": int(len(ok) - sum(ok)),
            "per_pair": list(errs),
        }
    out["rotation_error"] = rot
    kmax = max(pose_ks) if pose_ks else None
    t_det = float(np.mean(rec.t_detect)) if rec.t_detect else math.nan
    t_match = float(np.mean(rec.t_match)) if rec.t_match else math.nan
    t_pose = float(np.mean(rec.t_pose[kmax])) if kmax in rec.t_pose else 0.0
    out["timing_ms"] = {"detect_describe": 1e3 * t_det, "match": 1e3 * t_match, "pose": 1e3 * t_pose}
    out["fps"] = metrics.fps([t_det + t_match + t_pose]) if n_pairs else math.nan
    return out


def run_evaluation(
    methods: Sequence[FeatureMethod],
    pairs: Iterable[dict],
    ks: Sequence[int] = (100, 200, 500),
    pose_ks: Sequence[int] = (100, 2000),
    pixel_counts: Sequence[int] = (10, 20, 50, 100, 200, 500, 1000, 2000),
    pose_method: str = "magsac",
    pose_threshold: float = 1.0,
    pose_refine: bool = False,
    pose_trials: int = 3,
    gt_threshold: float = 1.0,
    example_pair: int = 0,
    progress: bool = True,
    num_pairs: int | None = None,
    meta: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, MethodRecord]]:
    """Evaluate every available method on every pair.

    Args:
        methods: the methods; unavailable ones are listed in the results with their reason.
        pairs: pair samples (``coffee.data.AsteroidPairs`` items or equivalent dicts).
        ks: K of the precision at K.
        pose_ks: K of the rotation error.
        pixel_counts: numbers of matches of the pixel-error curve.
        pose_method: backend of ``coffee.geometry.estimate_relative_pose``.
        pose_threshold: its inlier threshold in pixels.
        pose_refine: polish every method's poses on their inliers (``estimate_relative_pose``'s ``refine``);
            a method may polish its own anyway (``FeatureMethod.pose_refine``: COFFEE as it ships).
        pose_trials: runs of the solver for every method (``estimate_relative_pose``'s ``trials``).
        gt_threshold: ground-truth reprojection threshold in pixels.
        example_pair: index of the pair whose matches are drawn for every method.
        progress: show a rich progress bar.
        num_pairs: length of ``pairs`` for the progress bar when it has no ``len``.
        meta: extra fields stored under ``"meta"`` (split, checkpoint, machine ...).

    Returns:
        (results dict, raw records by method name).
    """
    records = {m.name: MethodRecord(m.name, m.unavailable, getattr(m, "ratio", math.nan)) for m in methods}
    active = [m for m in methods if not m.unavailable]
    total = num_pairs if num_pairs is not None else (len(pairs) if hasattr(pairs, "__len__") else None)
    first = True
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("evaluating", total=None if total is None else total * max(len(active), 1))
        for index, sample in enumerate(pairs):
            if first:
                # Warm up (lazy initialisation, allocator) so that the first pair's timing is not an outlier.
                for m in active:
                    w0 = m.detect_and_describe(sample["image0"], sample.get("K0"), sample.get("sun0"))
                    m.match(w0, w0)
                first = False
            for m in active:
                bar.update(task, description=f"pair {index} · {m.name}")
                _evaluate_pair(
                    m,
                    sample,
                    records[m.name],
                    pose_ks,
                    pose_method,
                    pose_threshold,
                    pose_refine,
                    gt_threshold,
                    index == example_pair,
                    pose_trials,
                )
                bar.advance(task)
    for m in methods:
        records[m.name].ratio = getattr(m, "ratio", math.nan)
    results = {
        "meta": {
            "ks": list(ks),
            "pose_ks": list(pose_ks),
            "pixel_counts": list(pixel_counts),
            "pose_method": pose_method,
            "pose_threshold_px": pose_threshold,
            "pose_refine": pose_refine,
            "pose_trials": pose_trials,
            "gt_threshold_px": gt_threshold,
            "aggregation": "pooled over pairs (P/R/F1, PR curve, P@K); per-pair mean/std (rotation)",
            "pr_auc_rule": "average precision: sum over thresholds of (R_t - R_{t-1}) * P_t",
            "pose_failure_rule": "identity rotation when no pose is found; failures counted",
            "fps_rule": "1 / (mean detect+describe per image + match + pose at the largest K)",
            **(meta or {}),
        },
        "methods": {
            name: summarise(r, ks, pose_ks, pixel_counts, gt_threshold) for name, r in records.items()
        },
    }
    return results, records


def write_outputs(
    results: dict[str, Any], records: dict[str, MethodRecord], out_dir: str | Path
) -> list[Path]:
    """Write ``results.json``, ``results.md`` and the plots into ``out_dir``; return the written paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    path = out / "results.json"
    path.write_text(json.dumps(_json_safe(results), indent=2))
    written.append(path)
    path = out / "results.md"
    path.write_text(report.markdown_tables(results))
    written.append(path)
    written.extend(plots.all_plots(results, records, out))
    return written


def _json_safe(obj):
    """nan/inf -> None so that the file is strict JSON."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    return obj
