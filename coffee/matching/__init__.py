"""Matching: the CoffeeGlue matcher, ground-truth correspondences from depth, and the matching losses."""

from coffee.matching.glue import CoffeeGlue, MatcherOutput, masked_log_double_softmax, normalize_keypoints

__all__ = ["CoffeeGlue", "MatcherOutput", "masked_log_double_softmax", "normalize_keypoints"]
