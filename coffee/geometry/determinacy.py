"""Is a found pose determined by its matches? The rule that turns an undetermined pose into "no pose".

A robust solver always returns the pose that explains the most matches, even when the matches cannot pin a
pose down: a dozen weak matches on a smooth body, or a set of which a different pose explains nearly as much.
Such a pose is often far off, and a navigation filter cannot tell it from a good one. Two measurements of the
matches say whether the pose rests on them firmly:

- the **inlier ratio**: the share of the matches the pose explains. A model whose match rule keeps confident
  matches only gives nearly all of them to a right pose; a wrong pose explains a part of them.
- the **agreement**: the share of bootstrap resamples of the matches (drawn with replacement) whose solved
  pose lies within ``agreement_deg`` of the pose. A pose that the same solver finds again on most resamples
  is a clear mode of the matches; one that it does not is one of several poses explaining them about
  equally well (an ambiguous mode), or rests on a few matches that decide it alone.

:class:`PoseCheck` holds the rule's thresholds; :func:`determine_pose` applies it to a solver's result.
``coffee.Coffee`` applies the rule it ships with (``coffee.pipeline.POSE_CHECK``, chosen on validation sets
by ``python -m coffee.eval.calibrate pose-check``); ``PoseCheck()`` lets every found pose through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from coffee.checks import check_count
from coffee.geometry.pose import RelativePose, estimate_relative_pose
from coffee.geometry.rotation import rotation_angle, rotation_vector

__all__ = ["PoseCheck", "determine_pose", "pose_agreement"]


@dataclass(frozen=True)
class PoseCheck:
    """When a found pose counts as determined (:func:`determine_pose`).

    Attributes:
        min_inlier_ratio: the fewest of the matches, as a fraction, the pose must explain (its inliers).
        resamples: bootstrap resamples of the matches solved again to measure the pose's agreement; 0 skips
            the measurement (and the agreement test).
        min_agreement: the smallest fraction of the resamples whose pose must lie within ``agreement_deg``.
        agreement_deg: how close, in degrees of rotation, a resample's pose must be to agree.
        agreement_chi2: a resample whose rotation offset ``d`` from the pose is within the pose's own
            rotation covariance, ``d^T C^-1 d <= agreement_chi2``, agrees too: a pose its matches determine
            broadly but in one mode (a narrow field of view couples rotation and translation) is kept, with
            the covariance that says so; 0: the angle alone.
        max_rotation_std_deg: the largest worst-axis 1-sigma of the pose's rotation covariance, in degrees.
        seed: seed of the resampling (the same matches give the same verdict).
    """

    min_inlier_ratio: float = 0.0
    resamples: int = 0
    min_agreement: float = 0.0
    agreement_deg: float = 5.0
    agreement_chi2: float = 0.0
    max_rotation_std_deg: float = math.inf
    seed: int = 0

    def __post_init__(self) -> None:
        check_count(self.resamples, "PoseCheck.resamples", 0)
        for name in ("min_inlier_ratio", "min_agreement"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"PoseCheck.{name} is a fraction in [0, 1], got {value}")
        if not self.agreement_deg > 0:
            raise ValueError(f"PoseCheck.agreement_deg must be positive, got {self.agreement_deg}")
        if not self.agreement_chi2 >= 0:
            raise ValueError(f"PoseCheck.agreement_chi2 must be non-negative, got {self.agreement_chi2}")
        if not self.max_rotation_std_deg > 0:
            raise ValueError(
                f"PoseCheck.max_rotation_std_deg must be positive, got {self.max_rotation_std_deg}"
            )
        if self.min_agreement > 0 and self.resamples == 0:
            raise ValueError("PoseCheck.min_agreement needs resamples > 0 to measure the agreement")


def pose_agreement(
    pose: RelativePose,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    threshold_px: float,
    resamples: int,
    agreement_deg: float = 5.0,
    method: str = "magsac",
    refine: bool = False,
    seed: int = 0,
    agreement_chi2: float = 0.0,
    decide_at: float | None = None,
) -> float:
    """The share of ``resamples`` bootstrap resamples of the matches whose pose is within ``agreement_deg``
    (or, with ``agreement_chi2`` > 0, within ``d^T C^-1 d <= agreement_chi2`` of the pose's rotation
    covariance ``C``, ``d`` the resample's rotation offset: ``R_resample = expm([d]x) @ R``).

    Each resample draws len(matches) of the matches with replacement and solves it with one run of the same
    solver (``estimate_relative_pose`` with ``method``, ``threshold_px`` and ``refine``); a resample the
    solver finds no pose on does not agree.

    With ``decide_at`` (a threshold in (0, 1]), the resampling stops as soon as the share over all
    ``resamples`` is certain to be at least ``decide_at`` or certain to be below it, and the share over the
    resamples run is returned: the same verdict against ``decide_at`` as the full run (the resamples are
    drawn in the same order), for about 60 % of the solves on a clear pose.

    Args:
        pose: the solver's pose on all the matches (``ok``).
        kpts0, kpts1: (N,2) the matches' pixels in frames 0 and 1, as the solver was given them.
        K0, K1: (3,3) intrinsics.

    Returns:
        A fraction in [0, 1] (nan when ``resamples`` is 0 or the pose was not found).
    """
    resamples = check_count(resamples, "resamples", 0)
    if resamples == 0 or not pose.ok:
        return float("nan")
    p0, p1 = np.asarray(kpts0, np.float64).reshape(-1, 2), np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(p0) != len(p1):
        raise ValueError(f"kpts0 and kpts1 must have the same length, got {len(p0)} and {len(p1)}")
    rng = np.random.default_rng(seed)
    limit = math.radians(agreement_deg)
    C = pose.covariance.rotation
    inverse = np.linalg.pinv(C) if agreement_chi2 > 0 and np.isfinite(C).all() else None
    # The fewest agreeing resamples of all `resamples` that reach decide_at.
    needed = math.ceil(decide_at * resamples - 1e-9) if decide_at else None
    agree = done = 0
    while done < resamples:
        if needed is not None and (agree >= needed or agree + resamples - done < needed):
            break  # the verdict against decide_at can no longer change
        rows = rng.integers(0, len(p0), len(p0))
        done += 1
        again = estimate_relative_pose(
            p0[rows], p1[rows], K0, K1, method=method, threshold_px=threshold_px, refine=refine, trials=1
        )
        if not again.ok:
            continue
        offset = again.R @ pose.R.T
        if rotation_angle(offset) <= limit:
            agree += 1
        elif inverse is not None:
            d = rotation_vector(offset)
            agree += bool(d @ inverse @ d <= agreement_chi2)
    return agree / done


def determine_pose(
    pose: RelativePose,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    threshold_px: float,
    check: PoseCheck,
    method: str = "magsac",
    refine: bool = False,
) -> tuple[RelativePose, float]:
    """The solver's pose if ``check`` finds it determined, else "no pose" with the reason; and its agreement.

    Args:
        pose: :func:`coffee.geometry.estimate_relative_pose` on the matches ``(kpts0, kpts1)`` (N,2) pixels.
        K0, K1: (3,3) intrinsics; threshold_px, method, refine: the solver's settings (the resamples use
            them too).
        check: the rule.

    Returns:
        ``(pose, agreement)``: the pose itself or ``RelativePose.failure`` naming the test it failed
        ("not determined, ambiguous: ..." and the like), and the agreement measured (nan when not measured).
    """
    if not pose.ok:
        return pose, float("nan")
    n = len(pose.inliers)
    ratio = pose.num_inliers / max(n, 1)
    if ratio < check.min_inlier_ratio:
        reason = (
            f"not determined, low inlier ratio: the pose explains {pose.num_inliers} of {n} matches "
            f"({ratio:.0%}), under {check.min_inlier_ratio:.0%}"
        )
        return RelativePose.failure(reason, n, pose.method, pose.time_s), float("nan")
    std_deg = math.degrees(pose.covariance.rotation_std_rad)
    if std_deg > check.max_rotation_std_deg:
        reason = (
            f"not determined, large covariance: rotation 1-sigma {std_deg:.2f} deg over "
            f"{check.max_rotation_std_deg:g} deg (the inliers pin the pose down poorly)"
        )
        return RelativePose.failure(reason, n, pose.method, pose.time_s), float("nan")
    agreement = pose_agreement(
        pose,
        kpts0,
        kpts1,
        K0,
        K1,
        threshold_px,
        check.resamples,
        check.agreement_deg,
        method,
        refine,
        check.seed,
        check.agreement_chi2,
        decide_at=check.min_agreement or None,
    )
    if check.resamples and agreement < check.min_agreement:
        reason = (
            f"not determined, ambiguous: {agreement:.0%} of the resamples of the matches give a pose within "
            f"{check.agreement_deg:g} deg of it, under {check.min_agreement:.0%}"
        )
        return RelativePose.failure(reason, n, pose.method, pose.time_s), agreement
    return pose, agreement
