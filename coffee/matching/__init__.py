"""Matching: the CoffeeGlue matcher, ground-truth correspondences from depth, and the matching losses."""

from coffee.matching.glue import CoffeeGlue, MatcherOutput, masked_log_double_softmax, normalize_keypoints
from coffee.matching.ground_truth import GroundTruth, GroundTruthMatcher, ground_truth_matches, sample_depth
from coffee.matching.losses import (
    LightGlueNLLLoss,
    LossOutput,
    PaperMatchingLoss,
    build_matching_loss,
    lightglue_nll_loss,
    paper_matching_loss,
)

__all__ = [
    "CoffeeGlue",
    "GroundTruth",
    "GroundTruthMatcher",
    "LightGlueNLLLoss",
    "LossOutput",
    "MatcherOutput",
    "PaperMatchingLoss",
    "build_matching_loss",
    "ground_truth_matches",
    "lightglue_nll_loss",
    "masked_log_double_softmax",
    "normalize_keypoints",
    "paper_matching_loss",
    "pose_aware_loss",
    "sample_depth",
]


def __getattr__(name: str):
    # pose_loss.py is written in another room; import it on first use so this package loads without it.
    if name == "pose_aware_loss":
        from coffee.matching.pose_loss import pose_aware_loss

        return pose_aware_loss
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
