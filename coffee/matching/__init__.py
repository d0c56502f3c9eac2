"""Matching: the CoffeeGlue matcher, ground-truth correspondences from depth, and the matching losses."""

from coffee.matching.glue import CoffeeGlue, MatcherOutput, masked_log_double_softmax, normalize_keypoints
from coffee.matching.ground_truth import GroundTruth, GroundTruthMatcher, ground_truth_matches, sample_depth

__all__ = [
    "CoffeeGlue",
    "GroundTruth",
    "GroundTruthMatcher",
    "MatcherOutput",
    "ground_truth_matches",
    "masked_log_double_softmax",
    "normalize_keypoints",
    "sample_depth",
]
