"""TSDF volumetric fusion of RGB-D frames (Curless and Levoy 1996; dissertation Section 2.1.2).

For every voxel centre ``p`` and a frame with depth map ``D``, intrinsics ``K`` and pose
``cam_to_world``:

1. move ``p`` into the camera frame, ``q = world_to_cam @ p``, and project it to the nearest pixel
   ``(u, v) = round(K q / q_z)``;
2. the *projective* signed distance along the camera's z axis is ``sdf = (D[v, u] - q_z) / voxel_size``
   (voxel units; positive in front of the surface);
3. voxels with a valid depth and ``sdf >= -trunc`` are updated with ``t = min(sdf, trunc)`` by the
   running weighted average ``tsdf <- (w tsdf + t) / (w + 1)``, ``w <- w + 1``; voxels farther than
   ``trunc`` behind the surface are occluded and keep their value.

Voxels in front of the surface beyond the truncation receive ``+trunc``: observed free space.
Unobserved voxels have ``weight == 0`` (their ``tsdf`` is ``+trunc`` and means nothing).

Inputs that are accepted but are probably a mistake raise a :class:`FusionInputWarning` (once per
volume and kind, so a long sequence of such frames gives one warning, not hundreds):

- depth whose median over the valid pixels exceeds :data:`MAX_MEDIAN_DEPTH_M` (20 m, beyond any
  indoor sensor): float millimetres, to be divided by 1000 (uint16 millimetres are refused outright);
- a frame with valid depth that updates no voxel: it sees nothing of the grid, most often because a
  world-to-camera pose was passed where the camera-to-world pose belongs.

A frame without any valid depth pixel changes nothing and warns nothing (a sensor drop-out is normal).
Float colour outside [0, 1] (e.g. float images in 0..255) raises ValueError.

The work is vectorised in torch over the voxels of the frame's view frustum: the voxels that can be
updated lie between the camera centre and the farthest measured depth plus the truncation, so only
the grid's intersection with that frustum's bounding box is visited.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
import trimesh

from .geometry import VoxelGrid, check_intrinsics, check_pose, invert_pose
from .representations import marching_cubes

__all__ = ["TSDFVolume", "FusionInputWarning", "MAX_MEDIAN_DEPTH_M"]

#: Median valid depth (metres) above which a frame's depth is taken for millimetres or another unit:
#: indoor RGB-D sensors measure up to about 10 m.
MAX_MEDIAN_DEPTH_M = 20.0

#: Float colour may exceed [0, 1] by this much (rounding) before it is refused.
_COLOR_TOLERANCE = 1e-3


class FusionInputWarning(UserWarning):
    """A frame :meth:`TSDFVolume.integrate` accepts but that is probably wrong (depth that looks like
    millimetres, a frame that updates no voxel: likely a world-to-camera pose)."""


class TSDFVolume:
    """A dense TSDF volume that integrates depth (and optionally colour) frames.

    Args:
        grid: the voxel grid the volume covers.
        trunc_voxels: truncation in voxels (3, as in the dissertation, Section 3.4).
        device: torch device for the volume and the computation.
        color: also fuse per-voxel colour (running average with the same weights).

    Attributes:
        tsdf: (X, Y, Z) float32 tensor, signed distance in voxel units clamped to [-trunc, trunc].
        weight: (X, Y, Z) float32 tensor, number of frames that observed each voxel (0 = unobserved).
        color: (X, Y, Z, 3) float32 tensor in [0, 1], or None without ``color=True``.
    """

    def __init__(self, grid: VoxelGrid, trunc_voxels: float = 3.0, device="cpu", color: bool = False):
        if not isinstance(grid, VoxelGrid):
            raise TypeError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
        if not (np.isfinite(trunc_voxels) and trunc_voxels > 0):
            raise ValueError(f"trunc_voxels={trunc_voxels!r} must be a positive number of voxels")
        self.grid = grid
        self.trunc = float(trunc_voxels)
        self.device = torch.device(device)
        self.tsdf = torch.full(grid.shape, self.trunc, dtype=torch.float32, device=self.device)
        self.weight = torch.zeros(grid.shape, dtype=torch.float32, device=self.device)
        self.color = torch.zeros((*grid.shape, 3), dtype=torch.float32, device=self.device) if color else None
        self.frames_integrated = 0
        self._warned = set()  # the kinds of FusionInputWarning this volume has already given

    @property
    def observed(self) -> torch.Tensor:
        """(X, Y, Z) bool tensor, True where at least one frame observed the voxel."""
        return self.weight > 0

    @torch.no_grad()
    def integrate(self, depth, K, cam_to_world, color=None) -> int:
        """Fuse one frame into the volume.

        Args:
            depth: (H, W) depth in metres along the camera's z (numpy or torch). 0, negative, NaN and
                inf are no measurement and never change the volume.
            K: (3, 3) pinhole intrinsics with positive focal lengths.
            cam_to_world: (4, 4) rigid camera-to-world pose.
            color: (H, W, 3) RGB, uint8 in [0, 255] or float in [0, 1]; required iff the volume fuses
                colour.
        Returns:
            The number of voxels updated by this frame.
        Raises:
            ValueError / TypeError naming the argument for a wrong shape or dtype, an invalid ``K`` or
            pose, or float colour outside [0, 1].
        Warns:
            :class:`FusionInputWarning` for depth that looks like millimetres (median valid depth above
            :data:`MAX_MEDIAN_DEPTH_M`) and for a frame with valid depth that updates no voxel (a
            world-to-camera pose passed as ``cam_to_world``?), once per volume and kind.
        """
        depth_t = self._check_depth(depth)
        K = check_intrinsics(K, "K")
        cam_to_world = check_pose(cam_to_world, "cam_to_world")
        color_t = self._check_color(color, depth_t.shape)
        height, width = depth_t.shape

        far = float(depth_t.max())
        if far > MAX_MEDIAN_DEPTH_M:  # cheap test first: only then the median
            median = float(depth_t[depth_t > 0].median())
            if median > MAX_MEDIAN_DEPTH_M:
                self._warn("units", f"depth has a median of {median:g} over its valid pixels; read as metres "
                                    f"that is far beyond any indoor range (> {MAX_MEDIAN_DEPTH_M:g} m). Depth "
                                    "must be in metres: convert float millimetres with depth / 1000")
        window = self._frustum_window(far, depth_t.shape, K, cam_to_world) if far > 0 else None
        if window is None:
            if far > 0:
                self._warn("nothing seen", _nothing_seen("its view frustum misses the grid"))
            self.frames_integrated += 1
            return 0
        start, stop = window

        world_to_cam = invert_pose(cam_to_world)
        proj = torch.as_tensor(K @ world_to_cam[:3], dtype=torch.float32, device=self.device)
        vs = self.grid.voxel_size
        centres = [
            torch.arange(int(start[a]), int(stop[a]), device=self.device, dtype=torch.float32).add_(0.5).mul_(vs).add_(self.grid.origin[a])
            for a in range(3)
        ]
        win = tuple(slice(int(a), int(b)) for a, b in zip(start, stop))
        color_win = None if self.color is None else self.color[win]
        updated = fuse_window(
            *centres, proj, depth_t.reshape(-1), self.tsdf[win], self.weight[win],
            color_win, None if color_t is None else color_t.reshape(-1, 3), width, height, vs, self.trunc,
        )
        if int(updated) == 0:
            self._warn("nothing seen", _nothing_seen("no voxel of the grid lies in front of (or within the "
                                                     "truncation behind) its measured surface"))
        self.frames_integrated += 1
        return int(updated)

    def extract_mesh(self) -> trimesh.Trimesh:
        """Zero level set of the observed TSDF as a world-space mesh (coloured if colour is fused)."""
        return marching_cubes(self.tsdf, self.grid, level=0.0, valid=self.observed, colors=self.color)

    # --- helpers ------------------------------------------------------------------------------
    def _warn(self, kind: str, message: str) -> None:
        """Give a :class:`FusionInputWarning` of ``kind`` unless this volume already gave one."""
        if kind in self._warned:
            return
        self._warned.add(kind)
        # stacklevel: _warn, integrate, torch.no_grad's wrapper, then the caller of integrate
        warnings.warn(f"{message} (frame {self.frames_integrated}; further such frames of this volume are "
                      "not reported)", FusionInputWarning, stacklevel=4)

    def _check_depth(self, depth) -> torch.Tensor:
        depth_t = torch.as_tensor(depth, device=self.device)
        if depth_t.ndim != 2:
            raise ValueError(f"depth must be a 2D (H, W) map in metres, got shape {tuple(depth_t.shape)}")
        if not depth_t.is_floating_point():
            raise TypeError(f"depth must be a float array of metres, got dtype {depth_t.dtype} (convert millimetres with depth / 1000)")
        if depth_t.numel() == 0:
            raise ValueError("depth must not be empty")
        depth_t = depth_t.to(torch.float32)
        return torch.where(torch.isfinite(depth_t) & (depth_t > 0), depth_t, torch.zeros((), device=self.device))

    def _check_color(self, color, hw) -> torch.Tensor | None:
        if self.color is None:
            if color is not None:
                raise ValueError("color was given but the volume was built with color=False")
            return None
        if color is None:
            raise ValueError("color is required: the volume was built with color=True")
        color_t = torch.as_tensor(color, device=self.device)
        if tuple(color_t.shape) != (*hw, 3):
            raise ValueError(f"color must have shape {(*hw, 3)} to match depth, got {tuple(color_t.shape)}")
        if color_t.dtype == torch.uint8:
            return color_t.to(torch.float32) / 255.0
        if not color_t.is_floating_point():
            raise TypeError(f"color must be uint8 in [0, 255] or float in [0, 1], got dtype {color_t.dtype}")
        color_t = color_t.to(torch.float32)
        if color_t.numel():
            low, high = float(color_t.min()), float(color_t.max())
            if low < -_COLOR_TOLERANCE or high > 1.0 + _COLOR_TOLERANCE:
                hint = " (0..255 floats: pass color / 255, or the uint8 image)" if high > 1.0 else ""
                raise ValueError(f"color holds float values in [{low:g}, {high:g}]; float colour must lie in "
                                 f"[0, 1] (or pass uint8 in [0, 255]){hint}")
        return color_t

    def _frustum_window(self, far: float, hw, K: np.ndarray, cam_to_world: np.ndarray):
        """Index window [start, stop) of the grid inside the bounding box of the view frustum that
        ends at the farthest valid depth ``far`` (> 0, metres) plus the truncation, for an image of
        ``hw`` = (H, W) pixels; None when the box misses the grid."""
        far += self.trunc * self.grid.voxel_size
        height, width = hw
        corners_px = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5], [width - 0.5, height - 0.5]])
        rays = np.stack([(corners_px[:, 0] - K[0, 2]) / K[0, 0], (corners_px[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)], 1)
        pts_cam = np.concatenate([np.zeros((1, 3)), rays * far], 0)
        pts = pts_cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
        start, stop = self.grid.index_window(pts.min(0), pts.max(0))
        if (stop <= start).any():
            return None
        return start, stop


def _nothing_seen(why: str) -> str:
    return (f"this frame has valid depth but updated 0 voxels: {why}. The likely cause is a world-to-camera "
            "pose: cam_to_world must be the camera-to-world pose (the camera's position is cam_to_world[:3, 3]); "
            "if you hold world_to_cam, pass priors3d.geometry.invert_pose(world_to_cam). Otherwise the grid "
            "does not cover what this camera sees")


def fuse_window(c0, c1, c2, proj, depth, tsdf, weight, color, rgb, width: int, height: int, voxel_size: float, trunc: float):
    """Fuse one frame into a window of the volume, in place; returns the number of updated voxels.

    Args:
        c0, c1, c2: (X,), (Y,), (Z,) float32 world coordinates of the window's voxel centres per axis.
        proj: (3, 4) float32 world-to-image matrix K [R | t].
        depth: (H * W,) float32 depth, 0 where invalid.
        tsdf, weight: (X, Y, Z) float32 views of the volume's window, updated in place.
        color, rgb: (X, Y, Z, 3) view of the colour volume and (H * W, 3) frame colours, or both None.
    """
    # Image coordinates through P (origin + (idx + 0.5) s), a sum of per-axis terms.
    su, sv, z = (
        (c0[:, None, None] * proj[r, 0] + proj[r, 3]) + (c1[None, :, None] * proj[r, 1] + c2[None, None, :] * proj[r, 2])
        for r in range(3)
    )
    inv_z = z.reciprocal()
    u = su.mul_(inv_z).round_()
    v = sv.mul_(inv_z).round_()
    in_view = (z > 0) & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    # Each voxel's depth measurement (pixel 0 stands in outside the view; masked below).
    pixel = v.mul_(width).add_(u).masked_fill_(~in_view, 0.0).int()
    measured = depth[pixel]
    sdf = measured.sub(z).div_(voxel_size)
    update = in_view.logical_and_(measured > 0).logical_and_(sdf >= -trunc)
    # Running average as an increment: t <- t + (t_new - t) / (w + 1) where updated, else + 0.
    gain = (weight + 1.0).reciprocal_().mul_(update)
    if color is not None:
        color.add_((rgb[pixel] - color).mul_(gain[..., None]))
    tsdf.add_(sdf.clamp_(max=trunc).sub_(tsdf).mul_(gain))
    weight.add_(update)
    return update.sum()

