"""Geometry: cameras, the sun's vanishing point, rotations, relative poses and robust estimation.

Names load on first use (PEP 562), so that ``coffee.geometry.rotation`` (numpy, no torch) serves the data
engine without importing torch and kornia.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_EXPORTS = {
    "check_intrinsics": "coffee.geometry.camera",
    "pixel_grid": "coffee.geometry.camera",
    "project": "coffee.geometry.camera",
    "transform_points": "coffee.geometry.camera",
    "unproject": "coffee.geometry.camera",
    "SampsonError": "coffee.geometry.epipolar",
    "essential_from_pose": "coffee.geometry.epipolar",
    "fundamental_from_essential": "coffee.geometry.epipolar",
    "sampson_error": "coffee.geometry.epipolar",
    "symmetric_epipolar_error": "coffee.geometry.epipolar",
    "LightDirection": "coffee.geometry.light",
    "check_sun": "coffee.geometry.light",
    "light_direction": "coffee.geometry.light",
    "light_direction_at": "coffee.geometry.light",
    "light_frame": "coffee.geometry.light",
    "vanishing_point": "coffee.geometry.light",
    "POSE_METHODS": "coffee.geometry.pose",
    "RelativePose": "coffee.geometry.pose",
    "RelativePoseEstimator": "coffee.geometry.pose",
    "estimate_relative_pose": "coffee.geometry.pose",
    "estimate_rotation": "coffee.geometry.pose",
    "translation_angle_error": "coffee.geometry.pose",
    "PoseCheck": "coffee.geometry.determinacy",
    "determine_pose": "coffee.geometry.determinacy",
    "pose_agreement": "coffee.geometry.determinacy",
    "PoseCovariance": "coffee.geometry.uncertainty",
    "pose_covariance": "coffee.geometry.uncertainty",
    "pose_matrix": "coffee.geometry.rotation",
    "rotation_angle": "coffee.geometry.rotation",
    "rotation_error": "coffee.geometry.rotation",
    "rotation_vector": "coffee.geometry.rotation",
}

__all__ = [
    "POSE_METHODS",
    "LightDirection",
    "PoseCheck",
    "PoseCovariance",
    "RelativePose",
    "RelativePoseEstimator",
    "SampsonError",
    "check_intrinsics",
    "check_sun",
    "determine_pose",
    "essential_from_pose",
    "estimate_relative_pose",
    "estimate_rotation",
    "fundamental_from_essential",
    "light_direction",
    "light_direction_at",
    "light_frame",
    "pixel_grid",
    "pose_agreement",
    "pose_covariance",
    "pose_matrix",
    "project",
    "rotation_angle",
    "rotation_error",
    "rotation_vector",
    "sampson_error",
    "symmetric_epipolar_error",
    "transform_points",
    "translation_angle_error",
    "unproject",
    "vanishing_point",
]

if TYPE_CHECKING:  # static analysers and IDEs see the real names
    from coffee.geometry.camera import check_intrinsics, pixel_grid, project, transform_points, unproject
    from coffee.geometry.determinacy import PoseCheck, determine_pose, pose_agreement
    from coffee.geometry.epipolar import (
        SampsonError,
        essential_from_pose,
        fundamental_from_essential,
        sampson_error,
        symmetric_epipolar_error,
    )
    from coffee.geometry.light import (
        LightDirection,
        check_sun,
        light_direction,
        light_direction_at,
        light_frame,
        vanishing_point,
    )
    from coffee.geometry.pose import (
        POSE_METHODS,
        RelativePose,
        RelativePoseEstimator,
        estimate_relative_pose,
        estimate_rotation,
        translation_angle_error,
    )
    from coffee.geometry.rotation import pose_matrix, rotation_angle, rotation_error, rotation_vector
    from coffee.geometry.uncertainty import PoseCovariance, pose_covariance


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'coffee.geometry' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
