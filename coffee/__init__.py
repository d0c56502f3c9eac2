"""COFFEE: Celestial Occlusion Fast FEature Extractor, asteroid relative pose from self-cast shadows.

The public face: `Coffee` (the whole pipeline), `CoffeeModel` (the two-view model it runs: detector,
descriptor, matcher and the match rule) and the layers it is made of, importable on their own.
Names load on first use (PEP 562), so that ``python -m coffee.train --help`` and the data generator do not
pay for importing kornia and the matcher.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_EXPORTS = {
    "Coffee": "coffee.pipeline",
    "PoseEstimate": "coffee.pipeline",
    "CoffeeFeatures": "coffee.model",
    "CoffeeModel": "coffee.model",
    "MatchRule": "coffee.model",
    "WorkingScale": "coffee.geometry.working_frame",
    "CoffeeGlue": "coffee.matching",
    "ground_truth_matches": "coffee.matching",
    "ShadowKeypointDetector": "coffee.feature",
    "SparseResNetDescriptor": "coffee.feature",
    "detect_shadow_keypoints": "coffee.feature",
    "estimate_relative_pose": "coffee.geometry",
    "light_direction": "coffee.geometry",
}

__all__ = [
    "Coffee",
    "CoffeeFeatures",
    "CoffeeGlue",
    "CoffeeModel",
    "MatchRule",
    "PoseEstimate",
    "ShadowKeypointDetector",
    "SparseResNetDescriptor",
    "WorkingScale",
    "detect_shadow_keypoints",
    "estimate_relative_pose",
    "ground_truth_matches",
    "light_direction",
]

if TYPE_CHECKING:  # static analysers and IDEs see the real names
    from coffee.feature import ShadowKeypointDetector, SparseResNetDescriptor, detect_shadow_keypoints
    from coffee.geometry import estimate_relative_pose, light_direction
    from coffee.geometry.working_frame import WorkingScale
    from coffee.matching import CoffeeGlue, ground_truth_matches
    from coffee.model import CoffeeFeatures, CoffeeModel, MatchRule
    from coffee.pipeline import Coffee, PoseEstimate


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'coffee' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
