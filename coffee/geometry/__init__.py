"""Geometry: cameras, the sun's vanishing point, relative poses and robust estimation."""

from coffee.geometry.camera import check_intrinsics, pixel_grid, project, transform_points, unproject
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
    vanishing_point,
)
from coffee.geometry.pose import (
    POSE_METHODS,
    RelativePose,
    RelativePoseEstimator,
    estimate_relative_pose,
    rotation_angle,
    rotation_error,
    rotation_vector,
    translation_angle_error,
)

__all__ = [
    "POSE_METHODS",
    "LightDirection",
    "RelativePose",
    "RelativePoseEstimator",
    "SampsonError",
    "check_intrinsics",
    "check_sun",
    "essential_from_pose",
    "estimate_relative_pose",
    "fundamental_from_essential",
    "light_direction",
    "light_direction_at",
    "pixel_grid",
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
