"""Virtual RGB-D scanning: render depth and colour images of meshes with open3d's ray casting (CPU).

Each pixel casts one ray through its centre. Depth is metres along the camera's z axis (the
convention of :mod:`priors3d.geometry.camera`), 0 where the ray hits nothing. Colour is the hit
triangle's vertex colours interpolated barycentrically.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from ..geometry import check_intrinsics, check_pose, pixel_grid

__all__ = ["MeshScene", "render_rgbd"]


class MeshScene:
    """A set of meshes prepared once for ray casting; :meth:`render` renders any number of views.

    Args:
        meshes: one trimesh.Trimesh or a list of them (world frame, metres). Meshes without vertex
            colours render mid grey.
    """

    def __init__(self, meshes):
        meshes = [meshes] if isinstance(meshes, trimesh.Trimesh) else list(meshes)
        if not meshes or not all(isinstance(m, trimesh.Trimesh) for m in meshes):
            raise TypeError("meshes must be a trimesh.Trimesh or a non-empty list of them")
        self._scene = o3d.t.geometry.RaycastingScene()
        self._faces, self._colors = [], []
        for mesh in meshes:
            verts = o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32))
            tris = o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32))
            self._scene.add_triangles(verts, tris)
            self._faces.append(np.asarray(mesh.faces, dtype=np.int64))
            if mesh.visual.kind == "vertex":
                rgb = np.asarray(mesh.visual.vertex_colors[:, :3], dtype=np.float32)
            else:
                rgb = np.full((len(mesh.vertices), 3), 128.0, dtype=np.float32)
            self._colors.append(rgb)

    def render(self, K, cam_to_world, width: int, height: int) -> dict:
        """Render one view.

        Args:
            K: (3, 3) intrinsics; cam_to_world: (4, 4) pose; width, height: image size in pixels.
        Returns:
            dict with ``depth`` (H, W) float32 metres (0 = no hit), ``color`` (H, W, 3) uint8 and
            ``mesh_id`` (H, W) int32 index of the mesh hit (-1 = none).
        """
        K = check_intrinsics(K)
        T = check_pose(cam_to_world)
        uv = pixel_grid(height, width).reshape(-1, 2)
        dirs_cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], 1)
        dirs = dirs_cam @ T[:3, :3].T  # keeps d_z = 1 in the camera frame, so t_hit is z-depth
        rays = np.concatenate([np.broadcast_to(T[:3, 3], dirs.shape), dirs], 1).astype(np.float32)
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        geom = hit["geometry_ids"].numpy().astype(np.int64)
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        bary = hit["primitive_uvs"].numpy()
        ok = np.isfinite(t)
        depth = np.where(ok, t, 0.0).astype(np.float32)
        mesh_id = np.where(ok, geom, -1).astype(np.int32)
        color = np.zeros((len(t), 3), dtype=np.float32)
        for g in np.unique(geom[ok]):
            sel = ok & (geom == g)
            tri = self._faces[g][prim[sel]]
            w = np.concatenate([1.0 - bary[sel].sum(1, keepdims=True), bary[sel]], 1)
            color[sel] = np.einsum("nk,nkc->nc", w, self._colors[g][tri])
        return {
            "depth": depth.reshape(height, width),
            "color": np.clip(color, 0, 255).astype(np.uint8).reshape(height, width, 3),
            "mesh_id": mesh_id.reshape(height, width),
        }


def render_rgbd(meshes, K, cam_to_world, width: int, height: int) -> dict:
    """Render one view of ``meshes``; see :meth:`MeshScene.render` (build a MeshScene for many views)."""
    return MeshScene(meshes).render(K, cam_to_world, width, height)
