"""Lightning glue: the training module (detector + descriptor + matcher) and the pair data module."""

from coffee.lit.datamodule import AsteroidDataModule
from coffee.lit.module import CoffeeModule, augment_keypoints, candidate_matches

__all__ = ["AsteroidDataModule", "CoffeeModule", "augment_keypoints", "candidate_matches"]
