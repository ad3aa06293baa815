"""Ray-cast rendering: depth along z, interpolated colours, mesh ids."""

import numpy as np
import pytest
import trimesh

from priors3d.eval import point_to_mesh_distance
from priors3d.geometry import intrinsics_from_fov, look_at, unproject_depth
from priors3d.synth.demo import demo_room, demo_trajectory
from priors3d.synth.scanner import (DepthNoise, MeshScene, kinect_intrinsics, render_rgbd, scan_trajectory,
                                    scene_from_objects)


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


# ---------------------------------------------------------------- labels, normals, tilted cameras

def test_depth_of_a_plane_seen_by_a_tilted_camera_is_analytic():
    K = intrinsics_from_fov(48, 36, 60.0)
    pose = look_at([0.3, -1.0, 1.5], [0.5, 1.0, 0.0])  # pitched down at the floor z = 0
    out = render_rgbd(plane(0.0, [0, 0, 0], [0, 0, 0]), K, pose, 48, 36)
    v, u = np.mgrid[0:36, 0:48]
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    rays = rays_cam @ pose[:3, :3].T
    z = -pose[2, 3] / rays[..., 2]  # the ray reaches z = 0 at parameter z (its camera-frame z is 1)
    hit = (z > 0) & (np.abs(pose[0, 3] + z * rays[..., 0]) < 5) & (np.abs(pose[1, 3] + z * rays[..., 1]) < 5)
    assert hit.mean() > 0.5
    np.testing.assert_allclose(out["depth"][hit], z[hit], rtol=1e-4)
    np.testing.assert_allclose(out["normal"][hit], np.broadcast_to([0, 0, 1], (hit.sum(), 3)), atol=1e-5)
    assert (out["normal"][~hit] == 0).all()


def test_normals_face_the_camera_from_either_side():
    K = intrinsics_from_fov(16, 12, 50.0)
    below = look_at([0, 0, -2.0], [0, 0.1, 0.0], up=(0, 1, 0))  # sees the plane's back side
    out = render_rgbd(plane(0.0, [0, 0, 0], [0, 0, 0]), K, below, 16, 12)
    assert (out["depth"] > 0).all()
    np.testing.assert_allclose(out["normal"].reshape(-1, 3), np.tile([0, 0, -1.0], (16 * 12, 1)), atol=1e-5)


def two_boxes():
    left = trimesh.creation.box(extents=(1, 1, 1))
    left.apply_translation((-0.8, 0, 3))
    right = trimesh.creation.box(extents=(1, 1, 1))
    right.apply_translation((0.8, 0, 4))
    return [left, right]


def test_semantic_and_instance_images_follow_the_mesh_hit():
    K = intrinsics_from_fov(40, 30, 70.0)
    scene = MeshScene(two_boxes(), semantic_ids=[7, 3], instance_ids=[1, 2])
    out = scene.render(K, np.eye(4), 40, 30)
    mid = out["mesh_id"]
    assert set(np.unique(mid)) == {-1, 0, 1}
    np.testing.assert_array_equal(out["semantic"], np.select([mid == 0, mid == 1], [7, 3], 0))
    np.testing.assert_array_equal(out["instance"], np.select([mid == 0, mid == 1], [1, 2], 0))
    assert out["semantic"].dtype == np.int32 and out["instance"].dtype == np.int32
    # the front faces of both boxes face the camera along -z
    front = (mid >= 0) & (np.abs(out["depth"] - np.where(mid == 0, 2.5, 3.5)) < 1e-4)
    np.testing.assert_allclose(out["normal"][front], np.broadcast_to([0, 0, -1.0], (front.sum(), 3)), atol=1e-5)
    assert "semantic" not in MeshScene(two_boxes()).render(K, np.eye(4), 40, 30)


def test_scene_from_objects_labels_the_demo_room():
    objects = demo_room()
    scene = scene_from_objects(objects)
    K = intrinsics_from_fov(40, 30, 60.0)
    out = scene.render(K, demo_trajectory(4)[2], 40, 30)
    sem_of = np.array([o.semantic_id for o in objects])
    inst_of = np.array([o.instance_id for o in objects])
    np.testing.assert_array_equal(out["semantic"], sem_of[out["mesh_id"]])
    np.testing.assert_array_equal(out["instance"], inst_of[out["mesh_id"]])
    with pytest.raises(ValueError, match="objects"):
        scene_from_objects([])


def test_bad_ids_raise():
    with pytest.raises(ValueError, match="semantic_ids"):
        MeshScene(two_boxes(), semantic_ids=[1])
    with pytest.raises(ValueError, match="instance_ids"):
        MeshScene(two_boxes(), instance_ids=[1.5, 2.0])


def test_kinect_intrinsics_match_scannet_depth_camera():
    K = kinect_intrinsics(640, 480)
    assert K[0, 0] == pytest.approx(577.87) and K[1, 1] == K[0, 0]
    assert (K[0, 2], K[1, 2]) == (319.5, 239.5)
    assert np.degrees(2 * np.arctan(320 / K[0, 0])) == pytest.approx(57.9, abs=0.1)
    assert kinect_intrinsics(80, 60)[0, 0] == pytest.approx(577.87 / 8)
    with pytest.raises(ValueError, match="width"):
        kinect_intrinsics(0, 480)


# ---------------------------------------------------------------- trajectories

ROOM = (5.0, 4.0, 2.8)
TARGETS = np.array([[0.4, 0.4, 0.5], [4.5, 0.5, 0.4], [4.6, 3.5, 0.8], [0.5, 3.6, 1.0], [2.5, 2.0, 0.4]])


def test_trajectory_is_a_plausible_hand_held_scan():
    poses = scan_trajectory(ROOM, TARGETS, 60, np.random.default_rng(3))
    assert poses.shape == (60, 4, 4)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (60, 4)))
    eyes = poses[:, :3, 3]
    assert (eyes[:, 2] >= 1.3).all() and (eyes[:, 2] <= 1.7).all()
    assert (eyes[:, :2] >= 0.5).all() and (eyes[:, 0] <= 4.5).all() and (eyes[:, 1] <= 3.5).all()
    steps = np.linalg.norm(np.diff(eyes, axis=0), axis=1)
    assert steps.max() < 0.35 and steps.max() < 3 * np.median(steps)
    axes = poses[:, :3, 2]
    turn = np.degrees(np.arccos(np.clip((axes[1:] * axes[:-1]).sum(1), -1, 1)))
    assert turn.max() < 60.0 and np.median(turn) < 10.0  # turns between targets take several frames
    assert (axes[:, 2] < 0).all()  # pitched down
    for target in TARGETS:
        to = target - eyes
        to /= np.linalg.norm(to, axis=1, keepdims=True)
        assert np.degrees(np.arccos(np.clip((to * axes).sum(1), -1, 1))).min() < 5.0


def test_trajectory_is_seeded_and_coverage_limits_the_walk():
    a = scan_trajectory(ROOM, TARGETS, 30, 7)
    np.testing.assert_array_equal(a, scan_trajectory(ROOM, TARGETS, 30, np.random.default_rng(7)))
    assert not np.allclose(a, scan_trajectory(ROOM, TARGETS, 30, 8))

    def walked(poses):
        return np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()

    assert walked(scan_trajectory(ROOM, TARGETS, 30, 7, coverage=0.3)) < 0.6 * walked(a)


@pytest.mark.parametrize("kwargs, name", [
    (dict(room_size=(5, 4)), "room_size"),
    (dict(room_size=(1.0, 4, 2.8)), "room_size"),
    (dict(targets=np.zeros((0, 3))), "targets"),
    (dict(num_frames=0), "num_frames"),
    (dict(rng="seed"), "rng"),
    (dict(height_range=(1.7, 1.3)), "height_range"),
    (dict(height_range=(1.3, 3.0)), "height_range"),
    (dict(coverage=0.0), "coverage"),
    (dict(wall_margin=-0.1), "wall_margin"),
])
def test_bad_trajectory_arguments_raise(kwargs, name):
    args = dict(room_size=ROOM, targets=TARGETS, num_frames=10, rng=0) | kwargs
    with pytest.raises(ValueError, match=name):
        scan_trajectory(**args)


# ---------------------------------------------------------------- depth noise

def test_noise_off_returns_the_depth_unchanged():
    depth = np.random.default_rng(0).uniform(0.5, 4.0, (20, 30)).astype(np.float32)
    for model in (DepthNoise.off(), DepthNoise(enabled=False)):
        np.testing.assert_array_equal(model.apply(depth, rng=1), depth)


def flat(z, shape=(40, 40)):
    return np.full(shape, z, np.float32)


def test_noise_grows_with_distance_and_is_seeded():
    model = DepthNoise(disparity_step=None, edge_threshold=None, dropout=0.0, max_depth=6.0)
    errors = []
    for z in (0.8, 2.0, 3.5, 5.0):
        noisy = model.apply(flat(z, (100, 100)), rng=0)
        assert (noisy > 0).all()
        errors.append(np.abs(noisy - z).mean())
        assert np.std(noisy - z) == pytest.approx(model.sigma(z), rel=0.1)
    assert np.all(np.diff(errors) > 0)
    full = DepthNoise()
    depth = np.tile(np.linspace(1.0, 1.5, 30, dtype=np.float32), (30, 1))  # a gentle ramp, no edges
    assert (full.apply(depth, rng=5) > 0).mean() > 0.9
    np.testing.assert_array_equal(full.apply(depth, rng=5), full.apply(depth, rng=np.random.default_rng(5)))
    assert not np.array_equal(full.apply(depth, rng=5), full.apply(depth, rng=6))


def test_quantisation_steps_grow_with_the_square_of_depth():
    model = DepthNoise(sigma_base=0, sigma_quadratic=0, sigma_angle=0, edge_threshold=None, dropout=0.0)
    steps = []
    for z in (1.0, 2.0, 4.0):
        ramp = np.linspace(z, z * 1.05, 2000, dtype=np.float32)[None]
        levels = np.unique(model.apply(ramp, rng=0))
        steps.append(np.median(np.diff(levels)))
        assert np.abs(model.apply(ramp, rng=0) - ramp).max() <= 0.51 * steps[-1] * 1.06
    expected = np.array([1.0, 4.0, 16.0]) * 0.125 / (580 * 0.075)
    np.testing.assert_allclose(steps, expected, rtol=0.1)


def test_grazing_angle_pixels_are_dropped():
    K = intrinsics_from_fov(64, 48, 60.0)
    scene = MeshScene(plane(0.0, [0, 0, 0], [0, 0, 0]))
    pose = look_at([0, -3.0, 1.0], [0, 0, 0.0])  # the floor seen ever more obliquely towards the top
    out = scene.render(K, pose, 64, 48)
    model = DepthNoise(sigma_base=0, sigma_quadratic=0, sigma_angle=0, disparity_step=None, edge_threshold=None,
                       dropout=0.0, max_depth=100.0, max_incidence_deg=75.0)
    noisy = model.apply(out["depth"], out["normal"], K, pose, rng=0)
    theta = np.degrees(model.incidence(out["normal"], K, pose))
    hit = out["depth"] > 0
    assert (hit & (theta > 76)).any() and (hit & (theta < 74)).any()
    assert (noisy[hit & (theta > 75.01)] == 0).all()
    np.testing.assert_allclose(noisy[hit & (theta < 74.99)], out["depth"][hit & (theta < 74.99)], rtol=1e-6)


def test_depth_edge_pixels_are_dropped():
    depth = flat(3.0, (20, 20))
    depth[5:15, 5:15] = 1.5  # a box in front of a wall
    model = DepthNoise(sigma_base=0, sigma_quadratic=0, sigma_angle=0, disparity_step=None, dropout=0.0)
    noisy = model.apply(depth, rng=0)
    edge = np.zeros_like(depth, bool)
    edge[4:16, 4:16] = True
    edge[6:14, 6:14] = False
    edge[[4, 4, 15, 15], [4, 15, 4, 15]] = False  # corners touch the box only diagonally
    np.testing.assert_array_equal(noisy == 0, edge)
    wider = DepthNoise(sigma_base=0, sigma_quadratic=0, sigma_angle=0, disparity_step=None, dropout=0.0, edge_width=1)
    assert (wider.apply(depth, rng=0) == 0).sum() > edge.sum()


def test_random_dropout_and_range():
    model = DepthNoise(dropout=0.1, edge_threshold=None)
    noisy = model.apply(flat(2.0, (100, 100)), rng=0)
    assert 0.07 < (noisy == 0).mean() < 0.13
    assert (DepthNoise().apply(flat(0.3), rng=0) == 0).all() and (DepthNoise().apply(flat(6.0), rng=0) == 0).all()


@pytest.mark.parametrize("kwargs, name", [
    (dict(sigma_base=-1.0), "sigma_base"), (dict(baseline=0.0), "baseline"), (dict(dropout=1.0), "dropout"),
    (dict(max_incidence_deg=95), "max_incidence_deg"), (dict(edge_width=-1), "edge_width"),
    (dict(min_depth=3.0, max_depth=2.0), "min_depth"), (dict(enabled="yes"), "enabled"),
    (dict(disparity_step=0.0), "disparity_step"),
])
def test_bad_noise_parameters_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        DepthNoise(**kwargs)


def test_bad_noise_inputs_raise():
    model = DepthNoise()
    with pytest.raises(ValueError, match="depth"):
        model.apply(np.ones(5), rng=0)
    with pytest.raises(ValueError, match="normal"):
        model.apply(flat(1.0), np.zeros((3, 3, 3)), np.eye(3), np.eye(4), rng=0)
    with pytest.raises(ValueError, match="K and cam_to_world"):
        model.apply(flat(1.0), np.zeros((40, 40, 3)), rng=0)
    with pytest.raises(ValueError, match="rng"):
        model.apply(flat(1.0), rng="x")
