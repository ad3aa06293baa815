"""Geometry: pinhole cameras (:mod:`.camera`) and voxel grids (:mod:`.grid`)."""

from .camera import (
    check_depth,
    check_intrinsics,
    check_pose,
    intrinsics,
    intrinsics_from_fov,
    invert_pose,
    look_at,
    pixel_grid,
    project_points,
    transform_points,
    unproject_depth,
)
from .grid import VoxelGrid

__all__ = [
    "VoxelGrid",
    "check_depth",
    "check_intrinsics",
    "check_pose",
    "intrinsics",
    "intrinsics_from_fov",
    "invert_pose",
    "look_at",
    "pixel_grid",
    "project_points",
    "transform_points",
    "unproject_depth",
]
