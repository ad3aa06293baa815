"""Ray-cast rendering: depth along z, interpolated colours, mesh ids."""

import numpy as np
import pytest
import trimesh

from priors3d.eval import point_to_mesh_distance
from priors3d.geometry import intrinsics_from_fov, look_at, unproject_depth
from priors3d.synth.demo import demo_room, demo_trajectory
from priors3d.synth.scanner import MeshScene, render_rgbd


def plane(z, rgb_left, rgb_right):
    verts = np.array([[-5, -5, z], [5, -5, z], [5, 5, z], [-5, 5, z]], float)
    mesh = trimesh.Trimesh(verts, [[0, 1, 2], [0, 2, 3]], process=False)
    mesh.visual.vertex_colors = np.array([rgb_left + [255], rgb_right + [255], rgb_right + [255], rgb_left + [255]], np.uint8)
    return mesh


def test_depth_is_z_not_ray_length():
    K = intrinsics_from_fov(64, 48, 70.0)
    out = render_rgbd(plane(2.0, [0, 0, 0], [0, 0, 0]), K, np.eye(4), 64, 48)
    np.testing.assert_allclose(out["depth"], 2.0, rtol=1e-5)
    assert (out["mesh_id"] == 0).all()


def test_colours_interpolate_between_vertices():
    K = intrinsics_from_fov(64, 48, 70.0)
    out = render_rgbd(plane(2.0, [0, 0, 0], [200, 100, 0]), K, np.eye(4), 64, 48)
    red = out["color"][24, :, 0].astype(float)
    assert np.all(np.diff(red) >= 0) and red[-1] > red[0] + 10  # grows to the right (+x)
    centre_x = 2.0 * (31.5 - K[0, 2]) / K[0, 0]
    assert abs(red[31] - 200 * (centre_x + 5) / 10) <= 2


def test_misses_have_zero_depth_and_id_minus_one():
    K = intrinsics_from_fov(32, 24, 60.0)
    out = render_rgbd(plane(2.0, [9, 9, 9], [9, 9, 9]), K, look_at([0, 0, 0], [0, 0, -1], up=(0, 1, 0)), 32, 24)
    assert (out["depth"] == 0).all() and (out["mesh_id"] == -1).all()


def test_demo_frames_back_project_onto_the_meshes():
    objects = demo_room()
    scene = MeshScene([o.mesh for o in objects])
    K = intrinsics_from_fov(80, 60, 60.0)
    pose = demo_trajectory(4)[1]
    out = scene.render(K, pose, 80, 60)
    assert (out["depth"] > 0).all()
    assert len(np.unique(out["mesh_id"])) >= 3
    points = unproject_depth(out["depth"], K, pose)
    truth = trimesh.util.concatenate([o.mesh for o in objects])
    assert point_to_mesh_distance(points, truth).max() < 1e-3


def test_bad_meshes_raise():
    with pytest.raises(TypeError, match="meshes"):
        MeshScene([])
