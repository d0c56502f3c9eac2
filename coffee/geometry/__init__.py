"""Geometry: cameras, the sun's vanishing point, relative poses and robust estimation."""

from coffee.geometry.camera import check_intrinsics, pixel_grid, project, transform_points, unproject

__all__ = ["check_intrinsics", "pixel_grid", "project", "transform_points", "unproject"]
