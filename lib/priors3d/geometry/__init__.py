"""Geometry: pinhole cameras (:mod:`.camera`), voxel grids (:mod:`.grid`), 3D boxes (:mod:`.boxes`) and
per-frame point clouds (:mod:`.clouds`)."""

from .boxes import (
    DELTA_LOG_SIZE_CLAMP,
    box_centers_sizes,
    box_iou,
    box_volume,
    boxes_from_centers_sizes,
    boxes_metres_to_voxels,
    boxes_voxels_to_metres,
    clip_boxes,
    decode_boxes,
    encode_boxes,
    nms_3d,
)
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
from .clouds import frame_point_clouds
from .grid import VoxelGrid

__all__ = [
    "DELTA_LOG_SIZE_CLAMP",
    "box_centers_sizes",
    "box_iou",
    "box_volume",
    "boxes_from_centers_sizes",
    "boxes_metres_to_voxels",
    "boxes_voxels_to_metres",
    "clip_boxes",
    "decode_boxes",
    "encode_boxes",
    "nms_3d",
    "frame_point_clouds",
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
