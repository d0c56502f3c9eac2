"""Matching: the CoffeeGlue matcher, ground-truth correspondences from depth, and the matching losses."""

from coffee.matching.glue import (
    CoffeeGlue,
    FusedTransformerLayer,
    LowRankLinear,
    MatcherOutput,
    masked_log_double_softmax,
    normalize_keypoints,
)
from coffee.matching.ground_truth import GroundTruth, GroundTruthMatcher, ground_truth_matches, sample_depth
from coffee.matching.losses import (
    LightGlueNLLLoss,
    LossOutput,
    PaperMatchingLoss,
    build_matching_loss,
    distillation_loss,
    lightglue_nll_loss,
    paper_matching_loss,
)
from coffee.matching.pose_loss import PoseAwareLoss, pose_aware_loss
from coffee.matching.refine import MatchRefiner, light_patches

__all__ = [
    "CoffeeGlue",
    "FusedTransformerLayer",
    "GroundTruth",
    "GroundTruthMatcher",
    "LightGlueNLLLoss",
    "LossOutput",
    "LowRankLinear",
    "MatchRefiner",
    "MatcherOutput",
    "PaperMatchingLoss",
    "PoseAwareLoss",
    "build_matching_loss",
    "distillation_loss",
    "ground_truth_matches",
    "light_patches",
    "lightglue_nll_loss",
    "masked_log_double_softmax",
    "normalize_keypoints",
    "paper_matching_loss",
    "pose_aware_loss",
    "sample_depth",
]
