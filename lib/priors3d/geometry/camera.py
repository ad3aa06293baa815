"""Pinhole cameras in the OpenCV convention.

Camera frame: x right, y down, z forward (the viewing direction). Pixel (u, v) has its centre at
integer coordinates: column u, row v, so an image of width W spans u in [-0.5, W - 0.5].
Intrinsics K is 3x3: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]. Poses are camera-to-world 4x4 matrices
(as in ScanNet); world-to-camera is their inverse. Depth maps are float32 metres along the camera's
z axis; 0, negative, NaN and inf mean "no measurement".

:func:`project_points` and :func:`transform_points` accept numpy arrays or torch tensors (the result
has the input's type); the other functions work on numpy arrays.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "intrinsics",
    "intrinsics_from_fov",
    "check_intrinsics",
    "check_pose",
    "check_depth",
    "invert_pose",
    "transform_points",
    "project_points",
    "pixel_grid",
    "unproject_depth",
    "look_at",
]

ROTATION_TOLERANCE = 1e-4


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Intrinsics matrix from focal lengths and principal point (pixels): (3, 3) float64."""
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
    return check_intrinsics(K)


def intrinsics_from_fov(width: int, height: int, fov_x_deg: float, fov_y_deg: float | None = None) -> np.ndarray:
    """Intrinsics of a ``width`` x ``height`` image with the given horizontal field of view (degrees).

    The principal point is the image centre ((W - 1) / 2, (H - 1) / 2). Without ``fov_y_deg`` the pixels
    are square (fy = fx). Returns (3, 3) float64.
    """
    for name, value in (("width", width), ("height", height)):
        if int(value) != value or value <= 0:
            raise ValueError(f"{name}={value!r} must be a positive integer")
    for name, value in (("fov_x_deg", fov_x_deg), ("fov_y_deg", fov_y_deg)):
        if value is not None and not 0.0 < value < 180.0:
            raise ValueError(f"{name}={value!r} must lie in (0, 180) degrees")
    fx = width / (2.0 * math.tan(math.radians(fov_x_deg) / 2.0))
    fy = fx if fov_y_deg is None else height / (2.0 * math.tan(math.radians(fov_y_deg) / 2.0))
    return intrinsics(fx, fy, (width - 1) / 2.0, (height - 1) / 2.0)


def _as_numpy(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an array of numbers, got {type(x).__name__}") from None


def check_intrinsics(K, name: str = "K") -> np.ndarray:
    """Validate a pinhole intrinsics matrix and return it as (3, 3) float64.

    Raises ValueError naming ``name`` for a wrong shape, non-finite entries, non-positive focal
    lengths, skew, or a last row other than [0, 0, 1].
    """
    K = _as_numpy(K, name)
    if K.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError(f"{name} must be finite, got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{name} must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{name} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    return K


def check_pose(T, name: str = "cam_to_world") -> np.ndarray:
    """Validate a rigid 4x4 transform and return it as (4, 4) float64.

    Raises ValueError naming ``name`` for a wrong shape, non-finite entries, a last row other than
    [0, 0, 0, 1], or a rotation block that is not orthonormal with determinant +1 (tolerance 1e-4).
    """
    T = _as_numpy(T, name)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=ROTATION_TOLERANCE):
        raise ValueError(f"{name} must have last row [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=ROTATION_TOLERANCE) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} must be rigid: its 3x3 block must be a rotation (R^T R = I, det R = +1)")
    return T


def check_depth(depth, name: str = "depth") -> np.ndarray:
    """Validate a depth map: (H, W) real array; returned as float32 with invalid pixels set to 0."""
    depth = _as_numpy(depth, name)
    if depth.ndim != 2:
        raise ValueError(f"{name} must be a 2D (H, W) array of metres, got shape {depth.shape}")
    depth = depth.astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4, 4) without a general matrix inverse: [R^T, -R^T t]."""
    T = check_pose(T, "T")
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def transform_points(points, T):
    """Apply a 4x4 transform to (N, 3) points; numpy or torch in, same type out."""
    return points @ T[:3, :3].T + T[:3, 3]


def project_points(points_cam, K):
    """Project camera-frame points to pixels.

    Args:
        points_cam: (N, 3) points in the camera frame (numpy or torch, float).
        K: (3, 3) intrinsics of the same type.
    Returns:
        uv: (N, 2) continuous pixel coordinates (u = column, v = row); undefined where z <= 0.
        z: (N,) depth along the optical axis.
    """
    z = points_cam[:, 2]
    u = K[0, 0] * points_cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * points_cam[:, 1] / z + K[1, 2]
    stack = np.stack if isinstance(points_cam, np.ndarray) else _torch_stack
    return stack([u, v], 1), z


def _torch_stack(tensors, dim):
    import torch

    return torch.stack(tensors, dim)


def pixel_grid(height: int, width: int) -> np.ndarray:
    """Pixel coordinates of an image: (H, W, 2) float64 with [..., 0] = u (column), [..., 1] = v (row)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v], -1)


def unproject_depth(depth, K, cam_to_world=None, return_pixels: bool = False):
    """Back-project the valid pixels of a depth map to 3D points.

    Args:
        depth: (H, W) metres along z; 0, negative, NaN, inf are skipped.
        K: (3, 3) intrinsics.
        cam_to_world: optional (4, 4) pose; points are in the world frame if given, else camera frame.
        return_pixels: also return the (N, 2) int64 pixel coordinates (u, v) of each point.
    Returns:
        points: (N, 3) float64, valid pixels in row-major order; and pixels if requested.
    """
    depth = check_depth(depth)
    K = check_intrinsics(K)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    points = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    if cam_to_world is not None:
        points = transform_points(points, check_pose(cam_to_world))
    if return_pixels:
        return points, np.stack([u, v], 1).astype(np.int64)
    return points


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose of a camera at ``eye`` looking at ``target`` (OpenCV axes, world z up).

    The camera's z axis points at the target, x to the right and y down in the image, so the world's
    ``up`` appears upwards. Returns (4, 4) float64. Raises ValueError when the view direction is
    parallel to ``up`` or ``eye == target``.
    """
    eye, target, up = (_as_numpy(a, n) for a, n in ((eye, "eye"), (target, "target"), (up, "up")))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-9:
        raise ValueError(f"eye={eye.tolist()} and target={target.tolist()} must differ")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"viewing direction {forward.tolist()} is parallel to up={up.tolist()}; choose another up")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, eye
    return T
