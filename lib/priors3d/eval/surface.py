"""Distances between surfaces: point sets, or meshes measured point-to-triangle.

Open3D, trimesh and SciPy are imported inside the functions that use them, so ``import priors3d.eval``
(and the ``eval-instances`` command, which needs none of them) stays fast.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh

__all__ = ["chamfer_distance", "point_to_mesh_distance", "mesh_chamfer_distance"]


def _check_points(p, name: str) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"{name} must be a non-empty (N, 3) array, got shape {p.shape}")
    return p


def _summary(d_ab: np.ndarray, d_ba: np.ndarray) -> dict:
    return {
        "a_to_b": float(d_ab.mean()),
        "b_to_a": float(d_ba.mean()),
        "chamfer": float((d_ab.mean() + d_ba.mean()) / 2),
        "a_to_b_p95": float(np.percentile(d_ab, 95)),
        "b_to_a_p95": float(np.percentile(d_ba, 95)),
    }


def chamfer_distance(points_a, points_b) -> dict:
    """Symmetric Chamfer distance between two point sets, in their units (metres).

    Args:
        points_a: (N, 3) points; points_b: (M, 3) points; both non-empty.
    Returns:
        dict with ``a_to_b`` (mean distance from each point of a to its nearest point of b),
        ``b_to_a``, ``chamfer`` (their average) and ``a_to_b_p95`` / ``b_to_a_p95`` (95th percentiles).
    """
    from scipy.spatial import cKDTree

    a, b = _check_points(points_a, "points_a"), _check_points(points_b, "points_b")
    return _summary(cKDTree(b).query(a)[0], cKDTree(a).query(b)[0])


def point_to_mesh_distance(points, mesh: trimesh.Trimesh) -> np.ndarray:
    """(N,) float64 distance from each of (N, 3) ``points`` to the nearest point on ``mesh``'s triangles."""
    import open3d as o3d
    import trimesh

    points = _check_points(points, "points")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh must be a trimesh.Trimesh with at least one face, got {type(mesh).__name__}"
                         + (f" with {len(mesh.faces)} faces" if isinstance(mesh, trimesh.Trimesh) else ""))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


def mesh_chamfer_distance(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh, num_samples: int = 50000, seed: int = 0) -> dict:
    """Chamfer distance between two meshes: ``num_samples`` area-uniform samples of each surface,
    measured to the other mesh's triangles (no sampling floor, unlike point-to-point). Same keys as
    :func:`chamfer_distance`."""
    import trimesh

    for name, m in (("mesh_a", mesh_a), ("mesh_b", mesh_b)):
        if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
            raise ValueError(f"{name} must be a trimesh.Trimesh with at least one face, got {type(m).__name__}"
                             + (f" with {len(m.faces)} faces" if isinstance(m, trimesh.Trimesh) else ""))
    pa = trimesh.sample.sample_surface(mesh_a, num_samples, seed=seed)[0]
    pb = trimesh.sample.sample_surface(mesh_b, num_samples, seed=seed + 1)[0]
    return _summary(point_to_mesh_distance(pa, mesh_b), point_to_mesh_distance(pb, mesh_a))
