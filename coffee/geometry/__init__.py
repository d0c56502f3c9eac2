"""Geometry: cameras, the sun's vanishing point, relative poses and robust estimation."""

from coffee.geometry.camera import check_intrinsics, pixel_grid, project, transform_points, unproject
from coffee.geometry.light import (
    LightDirection,
    check_sun,
    light_direction,
    light_direction_at,
    vanishing_point,
)

__all__ = [
    "LightDirection",
    "check_intrinsics",
    "check_sun",
    "light_direction",
    "light_direction_at",
    "pixel_grid",
    "project",
    "transform_points",
    "unproject",
    "vanishing_point",
]
