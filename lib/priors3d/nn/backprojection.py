"""The back-projection layer: 2D CNN features of several views pooled onto the voxel grid.

3D-SIS summarises each RGB image with 2D convolutions, copies every voxel's feature vector from the
pixel at which a view sees that voxel, and combines the views by an element-wise max ("view pooling",
Section 3.5.1); RevealNet does the same (Section 4.4.1). The layer has no parameters, handles any number
of views, and is differentiable with respect to the features.

For view ``v`` and voxel ``n``, :func:`priors3d.geometry.projection.voxel_pixels` gives the
full-resolution pixel (row, column) that sees the voxel, or none. A feature map of h x w cells for a
H x W image (an encoder of stride s has h = ceil(H / s) or H // s) gives that pixel the cell
``(floor(row * h / H), floor(column * w / W))``. Each view thus makes a volume that holds the cell's
feature vector at its visible voxels and **0 elsewhere**; the result is the element-wise max of these
volumes over the views, as in the public 3D-SIS code. Consequences worth knowing:

- a voxel that no view sees gets 0; with no views at all the result is all zeros;
- a voxel that some views see and others do not gets ``max(0, features of the views that see it)``: an
  unseen view's 0 takes part in the max, so negative features only survive where *every* view sees the
  voxel. After a ReLU encoder the features are >= 0 and the rule reads simply "max over the views that
  see the voxel, else 0";
- the gradient of an output element flows to the feature cell of the view that wins the max (none when
  the 0 of an unseen view wins).

Differences from the public code (see also :mod:`priors3d.geometry.projection`): visibility is tested
on the full-resolution depth map rather than on depth downsampled to the feature resolution, and on
voxel centres rather than voxel corners.

``views_per_batch`` processes the views in groups and keeps a running max, which gives the same result
with less memory (the (views, voxels) pixel table of one group at a time); ``views_per_batch=1`` is the
sequential projection of the dissertation's implementation (Section 4.8, Tables 4.7 and 4.8), which
``python -m priors3d bench backprojection`` times against all views at once.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ..geometry.camera import check_intrinsics, check_pose, invert_pose
from ..geometry.grid import VoxelGrid
from ..geometry.projection import check_depth_tolerance, voxel_pixels
from .frame_features import encoder_features

__all__ = ["BackProjection", "backproject_features", "backproject_features_reference", "freeze_encoder",
           "sample_color_volume"]


def _check_features(features) -> torch.Tensor:
    if not isinstance(features, torch.Tensor):
        features = torch.as_tensor(np.asarray(features))
    if features.ndim != 4:
        raise ValueError(f"features must have shape (V, C, h, w), got {tuple(features.shape)}")
    if not features.dtype.is_floating_point:
        raise ValueError(f"features must be a float tensor, got dtype {features.dtype}")
    if features.shape[2] < 1 or features.shape[3] < 1:
        raise ValueError(f"features must have at least one cell per map, got shape {tuple(features.shape)}")
    return features


def _check_views_per_batch(views_per_batch) -> int | None:
    if views_per_batch is None:
        return None
    if isinstance(views_per_batch, bool) or not isinstance(views_per_batch, (int, np.integer)) or views_per_batch < 1:
        raise ValueError(f"views_per_batch={views_per_batch!r} must be None (all views at once) or a positive integer")
    return int(views_per_batch)


def _depth_like(depth, features: torch.Tensor) -> torch.Tensor:
    depth = torch.as_tensor(depth if isinstance(depth, torch.Tensor) else np.asarray(depth), device=features.device)
    if depth.ndim != 3 or depth.shape[0] != features.shape[0]:
        raise ValueError(f"depth must have shape ({features.shape[0]}, H, W), one map per feature map, "
                         f"got {tuple(depth.shape)}")
    return depth


def _pool_views(features: torch.Tensor, pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Max over the views of the per-view volumes (feature at visible voxels, 0 elsewhere): (N, C).

    ``features`` (V, C, h, w); ``pixels`` (V, N) int64 from :func:`voxel_pixels` on (V, H, W) depth."""
    V, C, h, w = features.shape
    N = pixels.shape[1]
    view, voxel = torch.nonzero(pixels >= 0, as_tuple=True)
    pixel = pixels[view, voxel]
    cell = (pixel // width * h // height) * w + (pixel % width * w // width)
    rows = features.permute(0, 2, 3, 1).reshape(V * h * w, C)
    gathered = rows[view * (h * w) + cell]  # (P, C): one row per visible (view, voxel) pair
    # a voxel missed by at least one view starts from that view's 0; one seen by all starts from -inf
    seen_by = torch.bincount(voxel, minlength=N)
    pooled = features.new_zeros((N, C)).masked_fill_((seen_by == V)[:, None], -math.inf)
    return pooled.scatter_reduce_(0, voxel[:, None].expand(-1, C), gathered, "amax", include_self=True)


def backproject_features(features, depth, poses, K, grid: VoxelGrid, depth_tolerance: float | None = None,
                         views_per_batch: int | None = None, channels_last: bool = False) -> torch.Tensor:
    """Back-project per-view 2D feature maps onto ``grid`` and max-pool over views (Sections 3.5.1, 4.4.1).

    See the module docstring for the rule (visible voxels take their pixel's feature cell, every view
    contributes 0 where it does not see a voxel, element-wise max over views).

    Args:
        features: (V, C, h, w) float tensor of 2D features, on any device; the result lives there and
            is differentiable with respect to it. h, w may be smaller than the depth maps (an encoder
            at stride s); full-resolution pixel (row, col) reads cell (row * h // H, col * w // W).
        depth: (V, H, W) float depth maps in metres (numpy or torch), the resolution ``K`` refers to.
        poses: (V, 4, 4) camera-to-world rigid transforms.
        K: (3, 3) intrinsics of the depth (and colour) images, not of the feature maps.
        grid: the :class:`VoxelGrid` to fill.
        depth_tolerance: metres (> 0) of the depth consistency test; default ``grid.voxel_size``.
        views_per_batch: None projects all views at once; k > 0 projects k views at a time and keeps a
            running max (same result; k = 1 is the sequential baseline of Section 4.8).
        channels_last: return the volume stored with the channels innermost (a view of the pooled
            (voxels, C) rows, no copy; :func:`~priors3d.nn.blocks.stack_channels_last`) instead of contiguous.
    Returns:
        (C, X, Y, Z) tensor of ``features``' dtype and device; all zeros when V == 0.
    Raises:
        ValueError naming the argument for wrong shapes, dtypes or values.
    """
    features = _check_features(features)
    depth = _depth_like(depth, features)
    views_per_batch = _check_views_per_batch(views_per_batch)
    V, C = features.shape[:2]
    H, W = depth.shape[1:]
    if tuple(np.shape(poses)) != (V, 4, 4):
        raise ValueError(f"poses must have shape ({V}, 4, 4), one per feature map, got {tuple(np.shape(poses))}")
    if V == 0:
        voxel_pixels(depth, poses, K, grid, depth_tolerance)  # validates poses, K, grid and the tolerance
        return features.new_zeros((C, *grid.shape))
    step = V if views_per_batch is None else views_per_batch
    pooled = None
    for s in range(0, V, step):
        pixels = voxel_pixels(depth[s:s + step], poses[s:s + step], K, grid, depth_tolerance)
        part = _pool_views(features[s:s + step], pixels, H, W)
        pooled = part if pooled is None else torch.maximum(pooled, part)
    if channels_last:
        return pooled.reshape(*grid.shape, C).permute(3, 0, 1, 2)
    # one 2D transpose into (C, N) order: a strided (C, X, Y, Z) view would make every later copy into the
    # default layout (stacking a batch, cropping windows) gather across channels, several times slower
    return pooled.T.contiguous().reshape(C, *grid.shape)


class BackProjection(nn.Module):
    """:func:`backproject_features` as a module (no parameters), for use inside models (Section 3.5.1).

    Args:
        depth_tolerance: metres of the depth consistency test; default the grid's voxel size.
        views_per_batch: None (all views at once) or a positive group size (running max).

    ``forward(features (V, C, h, w), depth (V, H, W), poses (V, 4, 4), K (3, 3), grid) -> (C, X, Y, Z)``
    handles one sample; a batch of samples on grids of one shape is ``torch.stack`` of the results.
    """

    def __init__(self, depth_tolerance: float | None = None, views_per_batch: int | None = None):
        super().__init__()
        self.depth_tolerance = check_depth_tolerance(depth_tolerance, None)
        self.views_per_batch = _check_views_per_batch(views_per_batch)

    def forward(self, features, depth, poses, K, grid: VoxelGrid) -> torch.Tensor:
        return backproject_features(features, depth, poses, K, grid, self.depth_tolerance, self.views_per_batch)

    def extra_repr(self) -> str:
        return f"depth_tolerance={self.depth_tolerance}, views_per_batch={self.views_per_batch}"


def freeze_encoder(encoder: nn.Module) -> nn.Module:
    """The 2D encoder with every parameter frozen (no gradient; Section 3.5.1: it is pre-trained and fixed),
    in eval mode. A model holding it must put it back into eval mode in its own ``train()``."""
    for p in encoder.parameters():
        p.requires_grad_(False)
    return encoder.eval()


def sample_color_volume(encoder: nn.Module, sample, channels: int, depth_tolerance: float | None = None,
                        cache=None, channels_last: bool = False) -> torch.Tensor:
    """(C, X, Y, Z) float32 back-projected features of a detection sample's frames (all zeros without frames).

    Args:
        encoder: the frozen 2D encoder (``normalize(images)`` and ``features(images)``, e.g.
            :class:`~priors3d.nn.enet.ENetEncoder`); run without gradient.
        sample: a :class:`~priors3d.data.datasets.DetectionSample` (its colour, depth, poses, intrinsics, grid).
        channels: C, the encoder's feature channels. depth_tolerance: as :func:`backproject_features`.
        cache: a :class:`~priors3d.nn.frame_features.FrameFeatureCache` that keeps each frame's features;
            None computes them (:func:`~priors3d.nn.frame_features.frame_features`: the same values).
        channels_last: the volume's memory layout, as :func:`backproject_features`.
    """
    X, Y, Z = sample.geometry.shape[1:]
    device = sample.geometry.device
    if sample.num_views == 0:
        return torch.zeros((channels, X, Y, Z), device=device)
    with torch.no_grad():
        features = encoder_features(encoder, sample.color, cache)
        volume = backproject_features(features, sample.depth, sample.poses, sample.intrinsics, sample.grid,
                                      depth_tolerance=depth_tolerance, channels_last=channels_last)
    return volume.float()


def backproject_features_reference(features, depth, poses, K, grid: VoxelGrid, depth_tolerance: float | None = None,
                                   return_pixels: bool = False):
    """Slow, obvious version of :func:`backproject_features`: a Python loop over voxels and views.

    For tests and for notebook 04's timing only. Every voxel centre is moved into each camera, projected,
    rounded to its pixel and checked against the depth map one scalar at a time, with the same
    floating-point operations in the same order as :func:`priors3d.geometry.projection.voxel_pixels`,
    so visibility agrees exactly. View pooling is ``torch.stack(...).max(0)`` over one volume per view.

    Args:
        features, depth, poses, K, grid, depth_tolerance: as :func:`backproject_features`.
        return_pixels: also return the (V, N) int64 pixel table (``row * W + col`` or -1, voxels in C
            order), the reference for :func:`voxel_pixels`.
    Returns:
        (C, X, Y, Z) tensor (differentiable w.r.t. ``features``), and the pixel table if asked.
    """
    features = _check_features(features)
    depth = _depth_like(depth, features).cpu().numpy()
    V, C, h, w = features.shape
    _, H, W = depth.shape
    K = check_intrinsics(K, "K")
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    poses = poses.detach().cpu().numpy() if isinstance(poses, torch.Tensor) else np.asarray(poses)
    world_to_cam = [invert_pose(check_pose(p, f"poses[{n}]")).tolist() for n, p in enumerate(poses)]
    tol = check_depth_tolerance(depth_tolerance, grid.voxel_size)
    X, Y, Z = grid.shape
    (ox, oy, oz), size = grid.origin, grid.voxel_size
    zero = features.new_zeros(C)
    pixels = torch.full((V, X * Y * Z), -1, dtype=torch.int64)
    columns = []
    n = 0
    for i in range(X):
        for j in range(Y):
            for k in range(Z):
                px, py, pz = (i + 0.5) * size + ox, (j + 0.5) * size + oy, (k + 0.5) * size + oz
                per_view = []
                for v in range(V):
                    a = world_to_cam[v]
                    x = a[0][0] * px + a[0][1] * py + a[0][2] * pz + a[0][3]
                    y = a[1][0] * px + a[1][1] * py + a[1][2] * pz + a[1][3]
                    z = a[2][0] * px + a[2][1] * py + a[2][2] * pz + a[2][3]
                    feature = zero
                    if z > 0:
                        u, t = fx * x / z + cx + 0.5, fy * y / z + cy + 0.5
                        if math.isfinite(u) and math.isfinite(t):
                            col, row = math.floor(u), math.floor(t)
                            if 0 <= col < W and 0 <= row < H:
                                d = float(depth[v, row, col])
                                if math.isfinite(d) and d > 0 and abs(z - d) <= tol:
                                    feature = features[v, :, row * h // H, col * w // W]
                                    pixels[v, n] = row * W + col
                    per_view.append(feature)
                columns.append(torch.stack(per_view).max(0).values if per_view else zero)
                n += 1
    volume = torch.stack(columns, 1).reshape(C, X, Y, Z)
    return (volume, pixels) if return_pixels else volume
