"""Conversions between 3D representations: point clouds, occupancy grids, SDF/TSDF grids and meshes.

The dissertation's Section 2.1 introduces these representations: point clouds (2.1.1), voxel grids
holding occupancy or (truncated) signed distances (2.1.2), meshes (2.1.3) and implicit neural
representations such as DeepSDF (2.1.4: :mod:`priors3d.models.implicit`, trained by
:func:`priors3d.train.implicit.fit_implicit_sdf`). This module converts between the explicit ones:

=====================  =========================================  ==========================
from                   to                                         function
=====================  =========================================  ==========================
mesh                   point cloud (points, colours, normals)     :func:`sample_surface`
point cloud + normals  mesh (screened Poisson)                    :func:`points_to_mesh`
point cloud            occupancy grid                             :func:`points_to_occupancy`
watertight mesh        solid occupancy grid                       :func:`mesh_to_occupancy`
watertight mesh        SDF at points / on a grid (metres)         :func:`signed_distance`, :func:`mesh_to_sdf`
SDF (metres)           TSDF (voxel units, clamped)                :func:`sdf_to_tsdf`
SDF / TSDF grid        mesh (marching cubes)                      :func:`marching_cubes`
=====================  =========================================  ==========================

Volumes are numpy arrays or torch tensors indexed [x, y, z] on a :class:`~priors3d.geometry.VoxelGrid`;
value (i, j, k) belongs to the voxel centre ``origin + (idx + 0.5) * voxel_size``. Signed distances are
positive outside (in front of) a surface and negative inside; SDFs are in metres, TSDFs are in voxel
units (Section 2.1.2; the truncation of 3 voxels of Sections 3.4 and 4.5.1).

Signed distances and solid occupancy come from open3d's ray-casting scene: distances to the nearest
triangle, and inside/outside from the parity of ray crossings, decided for each connected part of the
mesh separately (so parts may touch or overlap; the solid is their union). The mesh must therefore be
*watertight*: closed, every edge shared by exactly two triangles, or its inside is not defined. The
functions check ``trimesh.Trimesh.is_watertight`` and raise a ValueError otherwise.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import torch
import trimesh
from skimage import measure

from .geometry import VoxelGrid
from .validation import check_int, check_positive

__all__ = [
    "check_mesh",
    "points_to_occupancy",
    "signed_distance",
    "mesh_to_sdf",
    "mesh_to_occupancy",
    "sdf_to_tsdf",
    "sample_surface",
    "points_to_mesh",
    "marching_cubes",
]

# Rays cast per query point to decide inside/outside (majority vote). One ray can be fooled when it
# grazes an edge or a vertex exactly, which happens on axis-aligned meshes sampled on regular grids.
_SIGN_RAYS = 3


# --- input checks -------------------------------------------------------------------------------
def _to_numpy(volume, name: str) -> np.ndarray:
    if hasattr(volume, "detach"):
        volume = volume.detach().cpu().numpy()
    return np.asarray(volume)


def _check_grid(grid, name: str = "grid") -> VoxelGrid:
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"{name} must be a priors3d.geometry.VoxelGrid, got {type(grid).__name__}")
    return grid


def _check_points(points, name: str = "points") -> np.ndarray:
    """(N, 3) numpy or torch -> (N, 3) float64 numpy; raises naming ``name``."""
    if isinstance(points, trimesh.Trimesh):
        raise TypeError(f"{name} must be an (N, 3) array of points, got a trimesh.Trimesh (use its .vertices or sample_surface)")
    arr = _to_numpy(points, name)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
        raise TypeError(f"{name} must be a numeric (N, 3) array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr.astype(np.float64, copy=False)


def check_mesh(mesh, name: str = "mesh", watertight: bool = False) -> trimesh.Trimesh:
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"{name} must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError(f"{name} has no triangles (got {len(mesh.vertices)} vertices and 0 faces)")
    if watertight and not mesh.is_watertight:
        raise ValueError(
            f"{name} is not watertight (is_watertight=False: some edges do not belong to exactly two triangles), "
            "so its inside is undefined and signed distance or solid occupancy cannot be computed. Merge duplicated "
            "vertices (mesh.merge_vertices()), fill holes (trimesh.repair.fill_holes) or use a closed mesh"
        )
    return mesh


def _raycasting_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    return scene


def _inside(mesh: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    """(N,) bool: the point lies inside at least one closed part of the (watertight) mesh.

    Parts are the connected components of the face adjacency. Testing each part on its own, by ray
    parity, keeps the sign right where parts touch or overlap (two coincident faces would otherwise
    spoil the count); only points in a part's bounding box are cast against it.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    parts = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(faces)), min_len=1)
    inside = np.zeros(len(pts), dtype=bool)
    for part in parts:
        part_faces = faces[part]
        used = np.unique(part_faces)
        lower, upper = vertices[used].min(0), vertices[used].max(0)
        candidates = np.flatnonzero((pts >= lower).all(1) & (pts <= upper).all(1) & ~inside)
        if len(candidates) == 0:
            continue
        remap = np.full(len(vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        scene = _raycasting_scene(vertices[used], remap[part_faces])
        query = o3d.core.Tensor(np.ascontiguousarray(pts[candidates], dtype=np.float32))
        inside[candidates] = scene.compute_occupancy(query, nsamples=_SIGN_RAYS).numpy() > 0.5
    return inside


# --- points -> voxels ----------------------------------------------------------------------------
def points_to_occupancy(points, grid: VoxelGrid) -> np.ndarray:
    """Mark every voxel that contains at least one point (an occupancy grid, Section 2.1.2).

    A point p lies in voxel ``floor((p - origin) / voxel_size)``. Points outside the grid, and rows
    with NaN or infinite coordinates, are ignored.

    Args:
        points: (N, 3) world points in metres, numpy or torch, any real dtype (N may be 0).
        grid: the voxel grid.
    Returns:
        (X, Y, Z) bool numpy array on ``grid``: True = occupied, False = free or unknown.
    """
    grid = _check_grid(grid)
    pts = _check_points(points)
    occupancy = np.zeros(grid.shape, dtype=bool)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts):
        idx = grid.voxel_index(pts)
        idx = idx[grid.contains_index(idx)]
        occupancy[tuple(idx.T)] = True
    return occupancy


# --- meshes -> signed distance and solid occupancy -------------------------------------------------
def signed_distance(mesh: trimesh.Trimesh, points) -> np.ndarray:
    """Signed distance from points to a watertight mesh (Section 2.1.2), in metres.

    The magnitude is the Euclidean distance to the nearest triangle; the sign is negative inside the
    solid and positive outside. Inside/outside is decided per closed part of the mesh (a connected
    component) by casting rays and counting surface crossings (odd = inside, a majority vote over 3
    rays); a point is inside when it is inside any part, so meshes made of touching or overlapping
    closed parts (like the furniture of :mod:`priors3d.synth.demo`) are treated as their union.
    Outside the union the distance is exact; inside touching or overlapping parts it is the distance
    to the nearest face of any part, which can be smaller than the true distance to the union's
    boundary (the sign is still right). A cavity modelled as a separate inner shell counts as inside.

    Args:
        mesh: a watertight trimesh.Trimesh in metres (see the module docstring).
        points: (N, 3) query points in metres, numpy or torch.
    Returns:
        (N,) float32 numpy array of signed distances in metres.
    Raises:
        ValueError: the mesh is not watertight (trimesh's ``is_watertight``), or points is not (N, 3).
    """
    mesh = check_mesh(mesh, watertight=True)
    pts = _check_points(points)
    if len(pts) == 0:
        return np.zeros(0, dtype=np.float32)
    query = o3d.core.Tensor(np.ascontiguousarray(pts, dtype=np.float32))
    distance = _raycasting_scene(mesh.vertices, mesh.faces).compute_distance(query).numpy().astype(np.float32)
    return np.where(_inside(mesh, pts), -distance, distance)


def mesh_to_sdf(mesh: trimesh.Trimesh, grid: VoxelGrid) -> np.ndarray:
    """Signed distance of a watertight mesh sampled at every voxel centre of ``grid`` (Section 2.1.2).

    Args:
        mesh: a watertight trimesh.Trimesh in metres (see the module docstring).
        grid: the voxel grid; values belong to the voxel centres ``grid.centers()``.
    Returns:
        (X, Y, Z) float32 numpy array, metres, positive outside and negative inside the mesh.
    Raises:
        ValueError: the mesh is not watertight (trimesh's ``is_watertight``).
    """
    grid = _check_grid(grid)
    mesh = check_mesh(mesh, watertight=True)
    return signed_distance(mesh, grid.centers().reshape(-1, 3)).reshape(grid.shape)


def mesh_to_occupancy(mesh: trimesh.Trimesh, grid: VoxelGrid) -> np.ndarray:
    """Solid occupancy of a watertight mesh: True where the voxel centre lies inside the mesh.

    Unlike :func:`points_to_occupancy` of surface samples (a hollow shell), the interior is filled. A
    voxel that the surface crosses but whose centre is outside stays False, so thin parts narrower than
    a voxel may vanish; ``mesh_to_occupancy(...) | points_to_occupancy(sample_surface(...)[0], grid)``
    keeps them. Uses the inside test of :func:`signed_distance`, so it equals ``mesh_to_sdf(mesh, grid) < 0``
    except at centres lying exactly on a face (distance 0). A mesh of several closed parts gives the
    union of their solids.

    Args:
        mesh: a watertight trimesh.Trimesh in metres (see the module docstring).
        grid: the voxel grid.
    Returns:
        (X, Y, Z) bool numpy array on ``grid``.
    Raises:
        ValueError: the mesh is not watertight (trimesh's ``is_watertight``).
    """
    grid = _check_grid(grid)
    mesh = check_mesh(mesh, watertight=True)
    return _inside(mesh, grid.centers().reshape(-1, 3)).reshape(grid.shape)


# --- SDF -> TSDF ---------------------------------------------------------------------------------
def sdf_to_tsdf(sdf_metres, voxel_size: float, trunc_voxels: float = 3.0):
    """Truncated signed distance in voxel units: ``clip(sdf / voxel_size, -trunc, +trunc)``.

    The project's TSDF convention (Section 2.1.2; a truncation of 3 voxels as in Sections 3.4 and
    4.5.1): distances are divided by the voxel size, so a value of 1 means "one voxel in front of the
    surface", and everything farther than ``trunc_voxels`` from the surface is clamped to ±trunc. The
    sign is kept: positive outside / in front, negative inside / behind. NaN stays NaN.

    Args:
        sdf_metres: signed distances in metres; a numpy array (any shape, float or int), a Python
            number, or a torch tensor (any shape, any device).
        voxel_size: voxel edge length in metres, > 0.
        trunc_voxels: truncation in voxels, > 0.
    Returns:
        float32 of the same shape: a numpy array for numpy / number input, a torch tensor on the
        input's device for torch input.
    """
    voxel_size = check_positive("voxel_size", voxel_size, "metres")
    trunc = check_positive("trunc_voxels", trunc_voxels, "voxels")
    if isinstance(sdf_metres, torch.Tensor):
        if sdf_metres.dtype == torch.bool or sdf_metres.is_complex():
            raise TypeError(f"sdf_metres must hold real signed distances in metres, got a tensor of dtype {sdf_metres.dtype}")
        return (sdf_metres.to(torch.float32) / voxel_size).clamp(-trunc, trunc)
    sdf = np.asarray(sdf_metres)
    if sdf.dtype == bool or not (np.issubdtype(sdf.dtype, np.floating) or np.issubdtype(sdf.dtype, np.integer)):
        raise TypeError(f"sdf_metres must hold real signed distances in metres, got dtype {sdf.dtype}"
                        + (" (an occupancy grid? convert it to distances first)" if sdf.dtype == bool else ""))
    return np.clip(sdf.astype(np.float64) / voxel_size, -trunc, trunc).astype(np.float32)


# --- mesh <-> points -----------------------------------------------------------------------------
def sample_surface(mesh: trimesh.Trimesh, num_points: int, seed: int = 0, return_faces: bool = False):
    """Sample a coloured, oriented point cloud uniformly over a mesh's surface (Sections 2.1.1, 2.1.3).

    Each point first picks a triangle with probability proportional to its area, then a uniform
    position inside it: with ``u, v ~ U(0, 1)`` and ``s = sqrt(u)`` the barycentric weights
    ``(1 - s, s (1 - v), s v)`` cover the triangle with constant density.

    Colours: vertex colours are interpolated with the same barycentric weights; face colours are
    copied; a mesh without colours gives mid grey (128, 128, 128). Normals are the triangles' unit
    normals (outward for a consistently wound closed mesh).

    Args:
        mesh: a trimesh.Trimesh with at least one triangle of positive area.
        num_points: N >= 1.
        seed: seed of the numpy generator (same seed, same points).
        return_faces: also return the (N,) int64 index of each point's triangle.
    Returns:
        points (N, 3) float64 metres, colors (N, 3) uint8 RGB, normals (N, 3) float64 unit vectors
        [, faces (N,) int64].
    """
    mesh = check_mesh(mesh)
    num_points = check_int("num_points", num_points, 1)
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    total = areas.sum()
    if not (np.isfinite(total) and total > 0):
        raise ValueError(f"mesh has total surface area {total!r}; need a positive area to sample from")
    rng = np.random.default_rng(seed)
    faces = rng.choice(len(areas), size=num_points, p=areas / total)
    u, v = rng.random((2, num_points))
    s = np.sqrt(u)
    bary = np.stack([1.0 - s, s * (1.0 - v), s * v], 1)  # (N, 3)
    corners = np.asarray(mesh.vertices, dtype=np.float64)[mesh.faces[faces]]  # (N, 3 corners, 3 xyz)
    points = np.einsum("nc,ncd->nd", bary, corners)
    kind = mesh.visual.kind
    if kind == "vertex":
        rgb = np.asarray(mesh.visual.vertex_colors[:, :3], dtype=np.float64)[mesh.faces[faces]]
        colors = np.clip(np.rint(np.einsum("nc,ncd->nd", bary, rgb)), 0, 255).astype(np.uint8)
    elif kind == "face":
        colors = np.asarray(mesh.visual.face_colors[faces, :3], dtype=np.uint8)
    else:
        colors = np.full((num_points, 3), 128, dtype=np.uint8)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[faces]
    if return_faces:
        return points, colors, normals, faces.astype(np.int64)
    return points, colors, normals


def points_to_mesh(points, normals, colors=None, depth: int = 7, density_trim: float | None = 1.0) -> trimesh.Trimesh:
    """Reconstruct a mesh from an oriented point cloud by screened Poisson reconstruction (Section 2.1.3).

    Uses open3d's screened Poisson surface reconstruction (Kazhdan and Hoppe 2013) on an octree of
    at most ``2**depth`` cells per side, single-threaded so that the result is reproducible. Poisson
    always returns a closed surface and so invents surface where there were no points (e.g. behind a
    single-view scan). Those vertices have a low *density* (open3d's measure, on a logarithmic scale,
    of how many samples support a vertex); vertices whose density lies more than ``density_trim``
    below the median density are removed, with their triangles. ``density_trim=None`` keeps all.

    Args:
        points: (N, 3) points in metres, N >= 10, numpy or torch.
        normals: (N, 3) normals pointing out of the surface (e.g. from :func:`sample_surface`); their
            length does not matter.
        colors: optional (N, 3) colours, uint8 in [0, 255] or floats in [0, 1]; they are carried to the
            vertices (as uint8 RGBA vertex colours).
        depth: octree depth, 1..12 (7 gives about 128 cells across the points' bounding box).
        density_trim: how far below the median density (log scale) a vertex may lie, > 0, or None.
    Returns:
        trimesh.Trimesh in metres (process=False), with vertex colours when ``colors`` is given.
    """
    pts = _check_points(points, "points")
    nrm = _check_points(normals, "normals")
    if len(pts) < 10:
        raise ValueError(f"points has {len(pts)} rows; Poisson reconstruction needs at least 10 points")
    if nrm.shape != pts.shape:
        raise ValueError(f"normals has shape {nrm.shape}, expected {pts.shape} to match points")
    if not (np.isfinite(pts).all() and np.isfinite(nrm).all()):
        raise ValueError("points and normals must be finite (remove NaN / inf rows first)")
    depth = check_int("depth", depth, 1)
    if depth > 12:
        raise ValueError(f"depth={depth} must be at most 12 (the octree has 2**depth cells per side)")
    if density_trim is not None:
        density_trim = check_positive("density_trim", density_trim, "log-density units, or None")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    if colors is not None:
        rgb = _to_numpy(colors, "colors")
        if rgb.shape != pts.shape:
            raise ValueError(f"colors has shape {rgb.shape}, expected {pts.shape} to match points")
        rgb = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float64)
        if rgb.size and (rgb.min() < 0 or rgb.max() > 1):
            raise ValueError(f"colors must be uint8 in [0, 255] or floats in [0, 1], got values in [{rgb.min()}, {rgb.max()}]")
        pcd.colors = o3d.utility.Vector3dVector(rgb)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        recon, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth, n_threads=1)
    verts = np.asarray(recon.vertices, dtype=np.float64)
    faces = np.asarray(recon.triangles, dtype=np.int64)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if colors is not None and len(verts):
        vc = np.clip(np.rint(np.asarray(recon.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
        mesh.visual.vertex_colors = np.concatenate([vc, np.full((len(vc), 1), 255, np.uint8)], 1)
    if density_trim is not None and len(verts):
        dens = np.asarray(densities, dtype=np.float64)
        keep = dens >= np.median(dens) - density_trim
        if not keep.all():
            mesh.update_faces(keep[mesh.faces].all(1))
            mesh.remove_unreferenced_vertices()
    return mesh


# --- SDF grid -> mesh ----------------------------------------------------------------------------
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
    grid = _check_grid(grid)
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


# --- implicit neural SDF (DeepSDF for one shape) -------------------------------------------------
