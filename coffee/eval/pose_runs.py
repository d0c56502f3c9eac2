"""Per-pair pose runs of the pose benches (cameras, relative_pose, photometric, bias): one method on a list
of pair samples, timed, its rotation error against the truth and its no-pose reasons counted.

- :func:`run_coffee`: COFFEE through the user's path, ``Coffee.relative_pose``;
- :func:`run_baseline`: a :class:`~coffee.eval.baselines.FeatureMethod`'s best matches into MAGSAC five-point;
- :func:`run_coffee_oracle` and :func:`run_coffee_ceiling`: bounds, COFFEE's wrong matches rejected by the
  ground truth, or every ground-truth match between its keypoints.

A pair without a pose counts with the identity rotation (a tracker that cannot update keeps its last
attitude), as ``python -m coffee.evaluate`` scores it.
"""

from __future__ import annotations

import argparse
import math
import re
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch

from coffee.checks import as_numpy
from coffee.eval import baselines
from coffee.eval.baselines import FeatureMethod
from coffee.eval.data import sample_frames
from coffee.geometry import estimate_relative_pose, rotation_angle, rotation_error, rotation_vector
from coffee.matching import ground_truth_matches, metrics
from coffee.model import CoffeeFeatures
from coffee.pipeline import Coffee, frame_pixels

__all__ = [
    "GOOD_DEG",
    "MethodRun",
    "add_pose_refine_argument",
    "format_cell",
    "no_pose_lines",
    "pose_refine_note",
    "reason_kind",
    "run_baseline",
    "run_coffee",
    "run_coffee_ceiling",
    "run_coffee_oracle",
    "run_summaries",
    "timed_runs",
]

GOOD_DEG = 5.0  # a pose this close counts as right in the "<5deg" columns


@dataclass
class MethodRun:
    """One method's per-pair results on one set of pairs (rotation errors in degrees, identity when no pose).

    ``R_est`` keeps each estimated rotation (None where there is no pose) and ``R_gt`` the truth, for
    measures beyond the geodesic error (the bias bench's signed error); ``rotation_covariance`` each pose's
    (3,3) covariance of its rotation error vector (infinite where there is none), for :meth:`nees`; where
    the method gives one, ``t_est`` / ``t_gt`` the unit translations and ``translation_covariance`` that of
    the direction (None where not given), for :meth:`nees_direction`.
    """

    method: str
    ok: list[bool] = field(default_factory=list)
    rotation_error_deg: list[float] = field(default_factory=list)
    true_angle_deg: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    matches: list[int] = field(default_factory=list)
    reasons: Counter = field(default_factory=Counter)
    R_est: list[np.ndarray | None] = field(default_factory=list)
    R_gt: list[np.ndarray] = field(default_factory=list)
    rotation_covariance: list[np.ndarray] = field(default_factory=list)
    t_est: list[np.ndarray | None] = field(default_factory=list)
    t_gt: list[np.ndarray | None] = field(default_factory=list)
    translation_covariance: list[np.ndarray | None] = field(default_factory=list)

    def add(
        self,
        ok: bool,
        R: np.ndarray,
        R_gt: np.ndarray,
        seconds: float,
        matches: int,
        reason: str,
        rotation_covariance: np.ndarray | None = None,
        t: np.ndarray | None = None,
        translation_covariance: np.ndarray | None = None,
        t_gt: np.ndarray | None = None,
    ) -> None:
        self.ok.append(bool(ok))
        R_gt = np.asarray(R_gt, np.float64)
        err = rotation_error(np.asarray(R, np.float64) if ok else np.eye(3), R_gt)
        self.rotation_error_deg.append(float(np.degrees(err)))
        self.true_angle_deg.append(float(np.degrees(rotation_angle(R_gt))))
        self.seconds.append(float(seconds))
        self.matches.append(int(matches))
        self.R_est.append(np.asarray(R, np.float64) if ok else None)
        self.R_gt.append(R_gt)
        cov = np.full((3, 3), np.inf) if rotation_covariance is None or not ok else rotation_covariance
        self.rotation_covariance.append(np.asarray(cov, np.float64))
        direction = ok and t is not None and translation_covariance is not None and t_gt is not None
        self.t_est.append(_unit(t) if direction else None)
        self.t_gt.append(_unit(t_gt) if direction else None)
        self.translation_covariance.append(
            np.asarray(translation_covariance, np.float64) if direction else None
        )
        if not ok:
            self.reasons[reason_kind(reason)] += 1

    @classmethod
    def concatenate(cls, runs: Sequence[MethodRun]) -> MethodRun:
        """One method's runs on several sets of pairs as one run: every pair in order, the reasons summed.

        Raises:
            ValueError: no runs, or runs of different methods.
        """
        if not runs or any(run.method != runs[0].method for run in runs):
            raise ValueError(f"concatenate needs runs of one method, got {[run.method for run in runs]}")
        out = cls(runs[0].method)
        for run in runs:
            for f in fields(cls):  # the per-pair lists, and the no-pose reasons' counts
                if f.name == "reasons":
                    out.reasons.update(run.reasons)
                elif f.name != "method":
                    getattr(out, f.name).extend(getattr(run, f.name))
        return out

    def nees(self) -> np.ndarray:
        """(P,) normalised squared rotation errors ``w^T C^-1 w`` of the poses with a finite covariance
        (``R_gt = expm([w]x) @ R_est``): a chi-square of 3 degrees of freedom when the covariance is
        calibrated."""
        out = []
        for R, R_gt, cov in zip(self.R_est, self.R_gt, self.rotation_covariance):
            if R is not None and np.isfinite(cov).all():
                w = rotation_vector(R_gt @ R.T)
                out.append(float(w @ np.linalg.solve(cov, w)))
        return np.asarray(out)

    def nees_direction(self) -> np.ndarray:
        """(P,) normalised squared errors ``d^T C^+ d`` of the translation directions with a finite
        covariance, ``d`` the true unit direction minus the estimated one (its sign taken to the truth's
        side): a chi-square of 2 degrees of freedom when the covariance is calibrated."""
        out = []
        for t, t_gt, cov in zip(self.t_est, self.t_gt, self.translation_covariance):
            if t is not None and cov is not None and np.isfinite(cov).all():
                d = t_gt - t * np.sign(t_gt @ t)
                out.append(float(d @ np.linalg.pinv(cov) @ d))
        return np.asarray(out)

    def summary(self, good_deg: float = GOOD_DEG) -> dict[str, float]:
        """Rates, errors (deg), mean matches and ms per pair; ``good_rate``: a pose within ``good_deg``."""
        e = np.asarray(self.rotation_error_deg)
        ok = np.asarray(self.ok, bool)
        nan = float("nan")
        return {
            "pairs": len(e),
            "ok_rate": float(ok.mean()) if len(ok) else nan,
            "good_rate": float((ok & (e < good_deg)).mean()) if len(ok) else nan,
            "mean_deg": float(e.mean()) if len(e) else nan,
            "median_deg": float(np.median(e)) if len(e) else nan,
            "median_ok_deg": float(np.median(e[ok])) if ok.any() else nan,
            "mean_matches": float(np.mean(self.matches)) if self.matches else nan,
            "ms_per_pair": 1e3 * float(np.mean(self.seconds)) if self.seconds else nan,
            "median_true_angle_deg": float(np.median(self.true_angle_deg)) if self.true_angle_deg else nan,
        }

    def per_pair(self) -> dict[str, list]:
        """Per pair, as a bench's ``--json`` holds them: pose found, error and true angle (deg), seconds."""
        return {
            "ok": self.ok,
            "rotation_error_deg": self.rotation_error_deg,
            "true_angle_deg": self.true_angle_deg,
            "seconds": self.seconds,
        }


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float64).reshape(3)
    return v / max(float(np.linalg.norm(v)), 1e-300)


def reason_kind(reason: str) -> str:
    """A no-pose reason without its numbers: "too few matches (0, need 5)" -> "too few matches"."""
    text = re.sub(r"\([^)]*\)", "", reason or "unknown")
    text = re.split(r"\d", text, maxsplit=1)[0]
    return " ".join(text.split()).rstrip(" :,<=") or "unknown"


def timed_runs(samples: Sequence[dict], name: str, one: Callable[[dict], tuple]) -> MethodRun:
    """``one(sample) -> (ok, R, num_matches, reason[, rotation_covariance[, t, translation_covariance]])``
    over every sample after a warm-up on the first."""
    run = MethodRun(name)
    if samples:
        one(samples[0])  # lazy initialisation and allocations at this frame size stay out of the times
    for s in samples:
        t0 = time.perf_counter()
        ok, R, n, reason, *cov = one(s)
        seconds, t_gt = time.perf_counter() - t0, as_numpy(s["T_0to1"], np.float64)[:3, 3]
        run.add(ok, R, sample_frames(s).R, seconds, n, reason, *cov, t_gt=t_gt if len(cov) == 3 else None)
    return run


def run_coffee(model: Coffee, samples: Sequence[dict]) -> MethodRun:
    """COFFEE through the user's path, ``model.relative_pose(image0, image1, K, sun0, sun1)``."""

    def one(s: dict) -> tuple:
        f = sample_frames(s)
        est = model.relative_pose(f.image0, f.image1, f.K0, f.sun0, f.sun1)
        cov = (est.rotation_covariance, est.t, est.translation_covariance)
        return est.ok, est.R, len(est.matches), est.reason, *cov

    return timed_runs(samples, "COFFEE", one)


def run_baseline(
    samples: Sequence[dict],
    method: FeatureMethod | str = "sift",
    pose_k: int = 2000,
    max_keypoints: int = 2048,
    ratio: float = 0.8,
    refine: bool = False,
    oracle_px: float | None = None,
    checked_as: Coffee | None = None,
) -> MethodRun:
    """A baseline's matches, the ``pose_k`` best into MAGSAC five-point (1 px), as the evaluation solves.

    Args:
        method: a ``FeatureMethod``, or a ``build_method`` name built here with ``max_keypoints`` and
            ``ratio`` (OpenCV SIFT by default; the learned ``disk``, ``aliked``, ``xfeat``, ...).
        refine: polish each pose on its inliers (``estimate_relative_pose``'s ``refine``).
        oracle_px: keep only those of the ``pose_k`` matches that the ground truth (depth, K and the true
            pose: ``coffee.matching.metrics.pixel_errors``) puts within this many pixels of their partner,
            a perfect rejection of the wrong matches (the run is named so and counts the matches kept).
            None: every match, the baseline as users run it.
        checked_as: a ``Coffee`` whose not-determined rule (``pose_check``) and covariance model
            (``covariance_scale``, ``covariance_floor_deg``) the baseline's poses go through too, so that the
            two are compared through the same rule (the run is named so). None: the solver's poses as found.

    Raises:
        ValueError: the method is unavailable here (its reason, e.g. the package to install).
    """
    if isinstance(method, str):
        method = baselines.build_method(method, max_keypoints=max_keypoints, ratio=ratio)
    if method.unavailable:
        raise ValueError(f"{method.name}: {method.unavailable}")

    def one(s: dict) -> tuple:
        f = sample_frames(s)
        f0, f1 = method.detect_and_describe(f.image0), method.detect_and_describe(f.image1)
        matches, scores = method.match(f0, f1)
        top = matches[metrics.rank_matches(scores)[:pose_k]]
        if oracle_px is not None:
            error = metrics.pixel_errors(
                f0.keypoints, f1.keypoints, top, s["depth0"], f.K0, f.K1, s["T_0to1"]
            )
            top = top[np.nan_to_num(error, nan=np.inf) <= oracle_px]
        pose = estimate_relative_pose(
            f0.keypoints[top[:, 0]],
            f1.keypoints[top[:, 1]],
            f.K0,
            f.K1,
            method="magsac",
            threshold_px=1.0,
            refine=refine,
        )
        if checked_as is not None:
            kp0, kp1 = f0.keypoints[top[:, 0]], f1.keypoints[top[:, 1]]
            pose, _ = checked_as.check_pose(pose, kp0, kp1, f.K0, f.K1, 1.0, method="magsac", refine=refine)
        n = len(matches) if oracle_px is None else len(top)
        return pose.ok, pose.R, n, pose.reason, pose.covariance.rotation, pose.t, pose.covariance.translation

    name = method.name if oracle_px is None else f"{method.name}, matches within {oracle_px:g} px"
    name += "" if checked_as is None else ", COFFEE's pose check"
    return timed_runs(samples, name, one)


def _features(model: Coffee, s: dict) -> tuple:
    """Both frames of a sample through ``Coffee.extract``, and their intrinsics (numpy)."""
    f = sample_frames(s)
    return model.extract(f.image0, f.K0, f.sun0), model.extract(f.image1, f.K1, f.sun1), f.K0, f.K1


def _truth(s: dict, f0: CoffeeFeatures, f1: CoffeeFeatures, k0: np.ndarray, k1: np.ndarray):
    """``ground_truth_matches`` of keypoints ``k0`` / ``k1`` (caller's pixels, numpy) of a sample's frames,
    within 1 px of the features' working frame (as in training)."""
    with torch.no_grad():
        return ground_truth_matches(
            *(torch.from_numpy(k)[None] for k in (k0, k1)),
            *(s[k][None].double() for k in ("depth0", "depth1", "K0", "K1", "T_0to1")),
            threshold=frame_pixels(f0, f1, 1.0),
        )


def run_coffee_oracle(
    model: Coffee, samples: Sequence[dict], threshold_px: float, frame_pixels: bool = False
) -> MethodRun:
    """COFFEE's selected matches, only those within ``threshold_px`` of the truth, into its pose solver.

    ``threshold_px`` is in pixels of the model's working frame (the caller's when it has none), or with
    ``frame_pixels`` in the frames' own pixels (as :func:`run_baseline`'s ``oracle_px``, to set the two side
    by side).

    The same extraction, match rule, refinement and solver as ``Coffee.relative_pose``; the reprojection
    of each match's frame-0 keypoint into frame 1 (``ground_truth_matches``: depth, K and the true pose)
    against its frame-1 position as the solver gets it (``Matches.points1``) decides which of the matches
    are kept. The run's match count is the number kept.
    """

    def one(s: dict) -> tuple:
        f0, f1, K0, K1 = _features(model, s)
        m = model.match(f0, f1)  # as relative_pose matches: its second look, its refiner
        k1 = m.keypoints1[m.pairs[:, 1]]
        truth = _truth(s, m.features0, m.features1, m.points0, k1)
        error = np.linalg.norm(truth.projected0[0].numpy() - m.points1, axis=1)
        limit = threshold_px if frame_pixels else m.frame_pixels(threshold_px)
        keep = np.nan_to_num(error, nan=np.inf) <= limit
        est = model.solve(m[keep], K0, K1)
        return est.ok, est.R, int(keep.sum()), est.reason

    return timed_runs(samples, f"COFFEE, matches within {threshold_px:g} px", one)


def run_coffee_ceiling(model: Coffee, samples: Sequence[dict]) -> tuple[MethodRun, np.ndarray]:
    """Every pair of COFFEE's keypoints that the ground truth matches, into its pose solver.

    The same extraction and solver as ``Coffee.relative_pose``, but the matches are the ground truth's
    (``ground_truth_matches``: mutual, within 1 px of the working frame, occlusion-checked) between all the
    valid keypoints of the two frames, in place of the matcher's.

    Returns:
        A :class:`MethodRun` whose match count is the number of ground-truth matches, and the rank of each
        such match's true partner among its row of the matcher's assignment (0: the matcher's first
        choice), over all pairs.
    """
    ranks: dict[int, np.ndarray] = {}  # by sample: timed_runs runs the first one twice (warm-up)

    def one(s: dict) -> tuple:
        f0, f1, K0, K1 = _features(model, s)
        k0, k1 = f0.valid_keypoints().numpy(), f1.valid_keypoints().numpy()
        m0 = _truth(s, f0, f1, k0, k1).matches0[0].numpy()
        with torch.no_grad():
            scores = model.model.match(f0, f1).log_assignment[0, :-1, :-1][f0.mask[0]][:, f1.mask[0]]
        i0 = np.flatnonzero(m0 >= 0)
        pairs = np.stack([i0, m0[i0]], 1)
        row = scores[torch.from_numpy(i0)]
        ranks[id(s)] = (row > row.gather(1, torch.from_numpy(m0[i0])[:, None])).sum(1).numpy()
        est = model.solve(model.match(f0, f1, pairs=pairs), K0, K1)
        return est.ok, est.R, len(pairs), est.reason

    run = timed_runs(samples, "COFFEE's keypoints, ground-truth matches", one)
    return run, np.concatenate(list(ranks.values())) if ranks else np.zeros(0, np.int64)


def format_cell(v: float, width: int, digits: int) -> str:
    """A number right-aligned in ``width`` with ``digits`` decimals, or "n/a" when it is not finite."""
    return f"{v:{width}.{digits}f}" if math.isfinite(v) else "n/a".rjust(width)


def no_pose_lines(runs: Iterable[tuple[str, MethodRun]]) -> list[str]:
    """A table's last lines: each labelled run's no-pose reasons with their counts, or "no pose: none"."""
    reasons = [
        f"  {label}: " + ", ".join(f"{k} x{n}" for k, n in run.reasons.most_common())
        for label, run in runs
        if run.reasons
    ]
    return ["no pose, by reason:", *reasons] if reasons else ["no pose: none"]


def add_pose_refine_argument(parser: argparse.ArgumentParser) -> None:
    """``--pose-refine`` of the benches that put COFFEE beside SIFT: SIFT's solver as COFFEE's ships."""
    parser.add_argument(
        "--pose-refine",
        action="store_true",
        help="polish SIFT's poses on their inliers too, as COFFEE polishes its own (estimate_relative_pose's "
        "refine; Coffee.pose_refine)",
    )


def pose_refine_note(coffee: bool, sift: bool) -> str:
    """A header's note on which methods' poses are polished on their inliers."""
    polished = [name for name, on in (("COFFEE's", coffee), ("SIFT's", sift)) if on]
    return f"; {' and '.join(polished)} poses polished on their inliers" if polished else ""


def run_summaries(runs: Iterable[MethodRun]) -> dict[str, dict[str, Any]]:
    """Each run's summary, no-pose reasons and per-pair numbers, by method: a bench's ``--json`` entry."""
    return {run.method: {**run.summary(), "reasons": dict(run.reasons), **run.per_pair()} for run in runs}
