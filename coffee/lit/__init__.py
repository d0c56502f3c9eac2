"""Lightning glue: the training module (detector + descriptor + matcher) and the pair data module."""

from coffee.lit.module import CoffeeModule, augment_keypoints, candidate_matches

__all__ = ["CoffeeModule", "augment_keypoints", "candidate_matches"]
