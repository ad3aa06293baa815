"""Which pixel of which view sees which voxel: the visibility rule shared by the back-projection layer.

3D-SIS (Section 3.5.1) and RevealNet (Section 4.4.1) copy 2D CNN features onto the voxel grid. A voxel
takes a feature from a view only where that view actually observed it, and the same test picks the
frames of a training chunk (Section 4.5.1, :func:`priors3d.data.prepare.coverage_matrix`). One function,
:func:`voxel_pixels`, states the rule for both.

Voxel ``n`` (its centre ``origin + (idx + 0.5) * voxel_size``) is visible in view ``v`` when

1. it lies in front of the camera: camera-frame ``z > 0``;
2. it projects into the image: with ``u = fx x / z + cx`` and ``v = fy y / z + cy``, the nearest pixel
   ``(floor(u + 0.5), floor(v + 0.5))`` (pixel centres at integers, as :mod:`priors3d.geometry.camera`)
   lies inside the W x H depth map;
3. that pixel holds a depth measurement ``d`` (finite, > 0);
4. the voxel lies on the measured surface: ``|z - d| <= depth_tolerance``. The default tolerance is one
   voxel edge (``grid.voxel_size``), the +-1 voxel of the public 3D-SIS code, whose author describes it
   as a surface-range check that absorbs rounding. A voxel farther away than the surface is occluded;
   one clearly nearer lies in observed free space; neither is visible.

Differences from the public 3D-SIS code: it projects the integer voxel corners; we project voxel
centres, as the grid convention of :mod:`priors3d.geometry.grid` says. It tests the depth map
downsampled to the feature resolution; we test the full-resolution depth map (the layer maps the pixel
to its feature cell afterwards), which is more precise. It only accepts depths in [0.1, 4] m; we accept
any measurement.

Arithmetic: float64 throughout, written as explicit multiply-adds in a fixed order, so the slow
per-voxel reference (:func:`priors3d.nn.backprojection.backproject_features_reference`) computes the
very same numbers and the two agree exactly, not just up to rounding.

Over the whole grid, only voxels near a measured surface are tested (:func:`surface_shell`). A visible
voxel lies within a distance ``R`` of the depth point of the pixel that sees it, ``R`` bounded from the depth
range, the tolerance and the intrinsics (the derivation is in :func:`surface_shell`), so every voxel farther
than ``R`` from all depth points is invisible in every view and is left at -1 without being tested. The tested voxels
go through the very same arithmetic, so the result is the same table, bit for bit, as testing all of them.
In a compact scan about 7 % of the voxels are seen by any of its 40 views and the shell holds about a
fifth of the grid; the whole table then takes 0.66x the time of testing every voxel (docs/benchmarks.md).

Memory: the result is (V, N) int64, 8 bytes per view-voxel pair (40 views x 250k voxels = 80 MB). The
intermediate float64 coordinates are computed for at most :data:`MAX_PAIRS_PER_CHUNK` view-voxel pairs at
a time (whole views, at least one), so the working memory on top of the result stays near
``MAX_PAIRS_PER_CHUNK x 100 bytes`` (about 25 MB) whatever the number of views. The chunk size was
also the fastest on a 2-core CPU (the working set stays in cache): 40 views x 119k voxels took 0.155 s
with 2^18 pairs per chunk, 0.22 s with 2^20 and 0.30 s with 2^22. Callers that hold very
many views (hundreds of frames of a large scan) should hand them over in batches, as
:func:`priors3d.nn.backprojection.backproject_features` does with ``views_per_batch``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .camera import check_intrinsics, invert_pose
from .grid import VoxelGrid

__all__ = ["MAX_PAIRS_PER_CHUNK", "check_depth_tolerance", "surface_shell", "voxel_pixels"]

#: Most view-voxel pairs whose camera coordinates are held at once inside :func:`voxel_pixels`.
MAX_PAIRS_PER_CHUNK = 1 << 18
#: Voxels added to :func:`surface_shell`'s dilation radius before rounding down, for float rounding.
SHELL_MARGIN = 0.01


def _voxel_indices(voxel_indices, grid: VoxelGrid, device=None) -> torch.Tensor:
    """Validate voxel indices of ``grid``; all voxels in C order when ``voxel_indices`` is None.

    Args:
        voxel_indices: (N, 3) integer array or tensor of (i, j, k) indices inside ``grid``, or None.
        grid: the :class:`VoxelGrid` they index.
        device: torch device of the result.
    Returns:
        (N, 3) int64 tensor on ``device``.
    Raises:
        ValueError naming ``voxel_indices`` for a wrong shape, a non-integer dtype or an index outside
        the grid.
    """
    if voxel_indices is None:
        X, Y, Z = grid.shape
        axes = [torch.arange(s, device=device) for s in (X, Y, Z)]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    idx = torch.as_tensor(voxel_indices, device=device)
    if idx.ndim != 2 or idx.shape[1] != 3:
        raise ValueError(f"voxel_indices must have shape (N, 3), got {tuple(idx.shape)}")
    if idx.dtype.is_floating_point or idx.dtype.is_complex or idx.dtype == torch.bool:
        raise ValueError(f"voxel_indices must be integers (int64), got dtype {idx.dtype}")
    idx = idx.to(torch.int64)
    shape = torch.tensor(grid.shape, device=idx.device)
    outside = ((idx < 0) | (idx >= shape)).any(1)
    if bool(outside.any()):
        first = idx[outside][0].tolist()
        raise ValueError(f"voxel_indices must lie inside the grid of shape {grid.shape}, got {first} "
                         f"({int(outside.sum())} outside)")
    return idx


def _check_depth_stack(depth, name: str = "depth") -> torch.Tensor:
    if not isinstance(depth, torch.Tensor):
        depth = torch.as_tensor(np.asarray(depth))
    if depth.ndim != 3:
        raise ValueError(f"{name} must have shape (V, H, W) (metres), got {tuple(depth.shape)}")
    if not depth.dtype.is_floating_point:
        raise ValueError(f"{name} must be float metres, got dtype {depth.dtype}")
    if depth.shape[1] < 1 or depth.shape[2] < 1:
        raise ValueError(f"{name} must have at least one pixel per view, got shape {tuple(depth.shape)}")
    return depth


def _pose_array(poses, num_views: int) -> np.ndarray:
    """(V, 4, 4) float64 camera-to-world poses from numpy or torch; ValueError unless V = ``num_views``."""
    arr = np.asarray(poses.detach().cpu().numpy() if isinstance(poses, torch.Tensor) else poses, dtype=np.float64)
    if arr.shape != (num_views, 4, 4):
        raise ValueError(f"poses must have shape ({num_views}, 4, 4) to match depth, got {arr.shape}")
    return arr


def _world_to_camera(poses, num_views: int) -> np.ndarray:
    arr = _pose_array(poses, num_views)
    inverses = []
    for n, pose in enumerate(arr):
        try:
            inverses.append(invert_pose(pose))  # validates the pose once (rigid, finite)
        except ValueError as exc:
            raise ValueError(f"poses[{n}] is not a valid camera-to-world pose: {exc}") from None
    return np.array(inverses).reshape(num_views, 4, 4)


def check_depth_tolerance(depth_tolerance, default: float | None) -> float | None:
    """Validate the depth tolerance of the visibility test (metres, finite, > 0); None gives ``default``.

    Raises ValueError naming ``depth_tolerance`` otherwise."""
    if depth_tolerance is None:
        return default
    try:
        tol = float(depth_tolerance)
    except (TypeError, ValueError):
        raise ValueError(f"depth_tolerance={depth_tolerance!r} must be a positive number of metres") from None
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"depth_tolerance={depth_tolerance!r} must be a positive finite number of metres")
    return tol


def surface_shell(depth: torch.Tensor, poses, K: np.ndarray, grid: VoxelGrid, tol: float) -> torch.Tensor:
    """(X, Y, Z) bool: the voxels that may be visible in some view, a superset of those :func:`voxel_pixels`
    finds (``depth`` (V, H, W) metres, ``poses`` (V, 4, 4) camera-to-world, ``K`` (3, 3), ``tol`` metres).

    Why it is a superset. Let a view see a voxel centre at camera coordinates (x, y, z) through pixel (col, row)
    with depth d, and let q = (d (col - cx) / fx, d (row - cy) / fy, d) be that pixel's depth point. With
    u = fx x / z + cx, |u - col| <= 1/2 (nearest pixel), so x - q_x = (z (u - col) + (z - d)(col - cx)) / fx
    and |x - q_x| <= (z / 2 + tol |col - cx|) / fx, where z <= d_max + tol and |col - cx| <= max(cx, W - 1 - cx);
    y likewise, and |z - q_z| <= tol. The centre therefore lies within R (the norm of the three bounds) of q,
    in every axis of the world frame too. If q lies in voxel i_q (per axis), the centre's index i_c obeys
    |i_c - i_q| < R / voxel_size + 1/2, so dilating the voxels that hold a depth point by
    k = floor(R / voxel_size + 1/2 + :data:`SHELL_MARGIN`) voxels covers every visible voxel (the margin
    covers float rounding). At the compact preset's 8 cm voxels, 192 x 144 depth and depths to 6 m, k = 1.
    """
    num_views, H, W = depth.shape
    valid = torch.isfinite(depth) & (depth > 0)
    shape = grid.shape
    zero = torch.zeros((), dtype=depth.dtype, device=depth.device)
    d = torch.where(valid, depth, zero).to(torch.float32)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    reach = 0.5 * (float(d.max()) + tol)
    ex = (reach + tol * max(abs(cx), abs(W - 1 - cx))) / fx
    ey = (reach + tol * max(abs(cy), abs(H - 1 - cy))) / fy
    k = math.floor(math.sqrt(ex * ex + ey * ey + tol * tol) / grid.voxel_size + 0.5 + SHELL_MARGIN)
    padded = [n + 2 * k for n in shape]  # depth points up to k voxels outside the grid count too
    if k >= max(shape) or math.prod(padded) >= 1 << 24:  # far depths: the shell would hold (nearly) every voxel
        return torch.ones(shape, dtype=torch.bool, device=depth.device)
    # voxel coordinates of every pixel's depth point in the grid padded by k, (V, H W, 3), in float32: its
    # rounding (below 1e-4 voxels for grids of a few hundred voxels) is far inside SHELL_MARGIN
    c2w = torch.as_tensor(_pose_array(poses, num_views), dtype=torch.float64, device=depth.device)
    origin = torch.as_tensor(np.asarray(grid.origin, dtype=np.float64), dtype=torch.float64, device=depth.device)
    scale = (c2w[:, :3, :3].transpose(1, 2) / grid.voxel_size).to(torch.float32)
    shift = ((c2w[:, :3, 3] - origin) / grid.voxel_size + k).to(torch.float32)[:, None, :]
    f32 = dict(dtype=torch.float32, device=depth.device)
    rows = ((torch.arange(H, **f32) - cy) / fy)[None, :, None]  # (1, H, 1): the ray at depth 1 is (rx, ry, 1)
    cols = ((torch.arange(W, **f32) - cx) / fx)[None, None, :]  # (1, 1, W)
    cell = torch.stack([torch.floor(d * (cols * scale[:, 0, a, None, None] + rows * scale[:, 1, a, None, None]
                                         + scale[:, 2, a, None, None]) + shift[:, 0, a, None, None])
                        for a in range(3)], -1).reshape(num_views, -1, 3)
    extent = torch.tensor(padded, **f32)
    kept = valid.reshape(num_views, -1) & (cell.amin(-1) >= 0) & ((cell - extent).amax(-1) < 0)
    dropped = padded[0] * padded[1] * padded[2]  # one extra cell takes every point not kept
    # the linear index in float32 is exact: the padded grid has fewer than 2^24 cells
    flat = (cell[..., 0] * padded[1] + cell[..., 1]) * padded[2] + cell[..., 2]
    marks = torch.zeros(dropped + 1, dtype=torch.float32, device=depth.device)
    marks[torch.where(kept, flat, float(dropped)).to(torch.int64)] = 1.0
    marks = marks[:dropped].reshape(padded)
    shell = marks[None, None]
    for axis in range(3):  # a cube of side 2k + 1 around each mark, as three 1D max filters
        window, pad = [1, 1, 1], [0, 0, 0]
        window[axis], pad[axis] = 2 * k + 1, k
        shell = torch.nn.functional.max_pool3d(shell, tuple(window), stride=1, padding=tuple(pad))
    X, Y, Z = shape
    return shell[0, 0, k:k + X, k:k + Y, k:k + Z] > 0


def voxel_pixels(depth, poses, K, grid: VoxelGrid, depth_tolerance: float | None = None,
                 voxel_indices=None) -> torch.Tensor:
    """The depth-map pixel at which each view sees each voxel, or -1 (Sections 3.5.1, 4.4.1 and 4.5.1).

    The visibility rule (front of camera, nearest pixel inside the image, valid depth, ``|z - d| <=
    depth_tolerance``) is spelled out in the module docstring. Vectorised over views and voxels; views
    are processed in chunks of whole views so that at most :data:`MAX_PAIRS_PER_CHUNK` view-voxel pairs
    are in flight (see the module docstring for the memory bound).

    Args:
        depth: (V, H, W) float depth maps in metres (numpy or torch); <= 0, NaN and inf are no
            measurement. The computation runs on its device (CPU for numpy).
        poses: (V, 4, 4) camera-to-world rigid transforms (numpy or torch).
        K: (3, 3) pinhole intrinsics of the depth maps.
        grid: the :class:`VoxelGrid` of the voxels.
        depth_tolerance: metres (> 0); default ``grid.voxel_size`` (+-1 voxel, as the 3D-SIS code).
        voxel_indices: (N, 3) int64 indices of the voxels to test; default all ``grid.num_voxels``
            voxels in C order (linear index ``(i * Y + j) * Z + k``).
    Returns:
        (V, N) int64 tensor on depth's device: the linear pixel index ``row * W + column`` of view ``v``
        that sees voxel ``n``, or -1 where the voxel is not visible in that view.
    Raises:
        ValueError naming the argument for wrong shapes, dtypes, non-rigid poses, bad intrinsics,
        a non-positive tolerance or voxel indices outside the grid.
    """
    if not isinstance(grid, VoxelGrid):
        raise ValueError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    depth = _check_depth_stack(depth)
    num_views, H, W = depth.shape
    w2c = _world_to_camera(poses, num_views)
    K = check_intrinsics(K, "K")
    tol = check_depth_tolerance(depth_tolerance, grid.voxel_size)
    device = depth.device
    idx = _voxel_indices(voxel_indices, grid, device)
    out = torch.full((num_views, idx.shape[0]), -1, dtype=torch.int64, device=device)
    if num_views == 0 or idx.shape[0] == 0:
        return out
    # the whole grid: test only the shell's voxels, the others are invisible in every view and stay -1; a
    # subset (a chunk's object voxels) is tested as given, since the shell would cost more than it saves
    tested = (torch.nonzero(surface_shell(depth, poses, K, grid, tol).reshape(-1))[:, 0] if voxel_indices is None
              else torch.arange(idx.shape[0], device=device))
    idx = idx[tested]
    N = idx.shape[0]
    if N == 0:
        return out

    f64 = dict(dtype=torch.float64, device=device)
    # voxel centres, origin + (idx + 0.5) * voxel_size, as (1, N) rows for broadcasting over views
    centre = [((idx[:, a].to(torch.float64) + 0.5) * grid.voxel_size + grid.origin[a])[None] for a in range(3)]
    A = torch.as_tensor(w2c, **f64)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    flat_depth = depth.reshape(num_views, H * W)
    step = max(1, MAX_PAIRS_PER_CHUNK // N)
    for s in range(0, num_views, step):
        a = A[s:s + step]
        # camera coordinates, r-th row of [R | t] applied as ((a0 x + a1 y) + a2 z) + t
        x, y, z = (a[:, r, 0, None] * centre[0] + a[:, r, 1, None] * centre[1] + a[:, r, 2, None] * centre[2]
                   + a[:, r, 3, None] for r in range(3))
        front = z > 0
        z_safe = torch.where(front, z, torch.ones((), **f64))
        col = torch.floor(fx * x / z_safe + cx + 0.5)
        row = torch.floor(fy * y / z_safe + cy + 0.5)
        inside = front & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        pixel = torch.where(inside, row * W + col, torch.zeros((), **f64)).to(torch.int64)
        d = torch.gather(flat_depth[s:s + step], 1, pixel).to(torch.float64)
        visible = inside & torch.isfinite(d) & (d > 0) & ((z - d).abs() <= tol)
        out[s:s + step, tested] = torch.where(visible, pixel, -1)
    return out
