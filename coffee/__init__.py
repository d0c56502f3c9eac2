"""COFFEE: Celestial Occlusion Fast FEature Extractor, asteroid relative pose from self-cast shadows.

The public face: `Coffee` (the whole pipeline) and the layers it is made of, importable on their own.
"""

from coffee.feature import ShadowKeypointDetector, SparseResNetDescriptor, detect_shadow_keypoints
from coffee.geometry import estimate_relative_pose, light_direction
from coffee.matching import CoffeeGlue, ground_truth_matches
from coffee.pipeline import Coffee, PoseEstimate

__version__ = "0.1.0"

__all__ = [
    "Coffee",
    "CoffeeGlue",
    "PoseEstimate",
    "ShadowKeypointDetector",
    "SparseResNetDescriptor",
    "detect_shadow_keypoints",
    "estimate_relative_pose",
    "ground_truth_matches",
    "light_direction",
]
