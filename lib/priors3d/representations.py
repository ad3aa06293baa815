"""Conversions between 3D representations: point clouds, occupancy grids, SDF/TSDF grids and meshes.

Volumes are numpy arrays or torch tensors indexed [x, y, z] on a :class:`~priors3d.geometry.VoxelGrid`;
value (i, j, k) belongs to the voxel centre ``origin + (idx + 0.5) * voxel_size``. Signed distances are
positive outside (in front of) a surface and negative inside; TSDFs are in voxel units (Section 2.1.2).
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage import measure

from .geometry import VoxelGrid

__all__ = ["marching_cubes"]


def _to_numpy(volume, name: str) -> np.ndarray:
    if hasattr(volume, "detach"):
        volume = volume.detach().cpu().numpy()
    return np.asarray(volume)


def marching_cubes(volume, grid: VoxelGrid, level: float = 0.0, valid=None, colors=None) -> trimesh.Trimesh:
    """Extract the ``level`` iso-surface of a volume as a mesh in world coordinates (Figure 2.4).

    Args:
        volume: (X, Y, Z) float array on ``grid`` (e.g. an SDF or TSDF, any units).
        grid: the grid the volume lives on.
        level: iso-value (0 for the surface of a signed distance field).
        valid: optional (X, Y, Z) bool; a triangle is kept only if each of its vertices lies on an edge
            whose two end voxels are valid. Fusion passes ``weight > 0`` so that the border between
            observed and unobserved space does not become a surface.
        colors: optional (X, Y, Z, 3) per-voxel colours in [0, 1] or [0, 255]; vertices get the colour
            of the nearest voxel centre, as uint8 RGBA.
    Returns:
        trimesh.Trimesh (possibly empty) with vertices in metres.
    """
    vol = _to_numpy(volume, "volume").astype(np.float32)
    if vol.shape != grid.shape:
        raise ValueError(f"volume has shape {vol.shape}, expected the grid's {grid.shape}")
    mask = None if valid is None else _to_numpy(valid, "valid").astype(bool)
    if mask is not None and mask.shape != grid.shape:
        raise ValueError(f"valid has shape {mask.shape}, expected the grid's {grid.shape}")
    if min(vol.shape) < 2 or not (np.nanmin(vol) <= level <= np.nanmax(vol)):
        return trimesh.Trimesh()
    verts, faces, _, _ = measure.marching_cubes(vol, level=level, mask=mask)
    if mask is not None and len(faces):
        # Each vertex lies on a grid edge between floor(v) and ceil(v); both ends must be valid.
        lo = np.clip(np.floor(verts).astype(np.int64), 0, np.asarray(vol.shape) - 1)
        hi = np.clip(np.ceil(verts).astype(np.int64), 0, np.asarray(vol.shape) - 1)
        vert_ok = mask[tuple(lo.T)] & mask[tuple(hi.T)]
        faces = faces[vert_ok[faces].all(1)]
    world = grid.index_centers(verts)
    mesh = trimesh.Trimesh(world, faces, process=False)
    mesh.remove_unreferenced_vertices()
    if colors is not None and len(mesh.vertices):
        rgb = _to_numpy(colors, "colors").astype(np.float64)
        if rgb.shape != (*grid.shape, 3):
            raise ValueError(f"colors has shape {rgb.shape}, expected {(*grid.shape, 3)}")
        if rgb.max() <= 1.0:
            rgb = rgb * 255.0
        idx = np.clip(np.rint(grid.world_to_voxel(mesh.vertices) - 0.5).astype(np.int64), 0, np.asarray(grid.shape) - 1)
        vc = np.clip(rgb[tuple(idx.T)], 0, 255).astype(np.uint8)
        mesh.visual.vertex_colors = np.concatenate([vc, np.full((len(vc), 1), 255, np.uint8)], 1)
    return mesh
