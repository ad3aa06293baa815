"""Point clouds from depth frames: per-frame world points, voxel-downsampled.

Contrastive Scene Contexts (Chapter 5 of the dissertation) reads one point cloud per RGB-D frame.
:func:`frame_point_clouds` makes them for a stack of frames, flattened into one (P, 3) array with
per-frame offsets (the layout of ``Scan.points`` / ``Scan.point_offsets``); the synthetic scans
(:mod:`priors3d.synth.build`) and the ScanNet scenes (:mod:`priors3d.data.scannet`) both use it.
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np

from .camera import unproject_depth

__all__ = ["frame_point_clouds"]


def frame_point_clouds(depth: np.ndarray, K: np.ndarray, poses: np.ndarray, stride: int,
                       cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame world point clouds of every ``stride``-th frame, voxel-downsampled.

    Each kept frame's valid pixels are back-projected to world metres (:func:`unproject_depth`),
    then binned into cubic cells of edge ``cell`` (cell ``floor(p / cell)``); each occupied cell gives
    the mean of its points, the cells in x-major sorted order.

    Args:
        depth: (N, H, W) float32 metres; 0, negative, NaN and inf mean no measurement.
        K: (3, 3) intrinsics; poses: (N, 4, 4) camera-to-world.
        stride: frames 0, stride, 2 stride, ... get points; the others none (integer >= 1).
        cell: downsampling cell in metres (> 0); each occupied cell gives the mean of its points.
    Returns:
        points (P, 3) float32 and offsets (N + 1,) int64 (frame n owns ``points[off[n]:off[n+1]]``).
    Raises:
        ValueError naming the argument for a wrong shape, stride or cell.
    """
    depth = np.asarray(depth)
    poses = np.asarray(poses)
    if depth.ndim != 3:
        raise ValueError(f"depth must have shape (N, H, W), got {depth.shape}")
    if poses.shape != (len(depth), 4, 4):
        raise ValueError(f"poses must have shape (N={len(depth)}, 4, 4), got {poses.shape}")
    if isinstance(stride, bool) or not isinstance(stride, Integral) or stride < 1:
        raise ValueError(f"stride={stride!r} must be an integer >= 1")
    if isinstance(cell, bool) or not isinstance(cell, Real) or not math.isfinite(cell) or cell <= 0:
        raise ValueError(f"cell={cell!r} must be a positive finite number of metres")
    chunks, counts = [], []
    for n in range(len(depth)):
        if n % stride:
            counts.append(0)
            continue
        pts = unproject_depth(depth[n], K, poses[n])
        if len(pts):
            cells = np.floor(pts / cell).astype(np.int64)
            cells -= cells.min(0)
            span = cells.max(0) + 1
            keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # x-major order
            _, inverse, count = np.unique(keys, return_inverse=True, return_counts=True)
            inverse = inverse.reshape(-1)
            pts = np.stack([np.bincount(inverse, pts[:, a], len(count)) for a in range(3)], 1) / count[:, None]
        chunks.append(pts.astype(np.float32))
        counts.append(len(pts))
    points = np.concatenate(chunks, 0) if chunks else np.zeros((0, 3), np.float32)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return points.astype(np.float32).reshape(-1, 3), offsets
