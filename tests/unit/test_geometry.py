"""Cameras and voxel grids: round trips, conventions and input validation."""

import numpy as np
import pytest
import torch

from priors3d.geometry import (
    VoxelGrid,
    check_pose,
    intrinsics,
    intrinsics_from_fov,
    invert_pose,
    look_at,
    pixel_grid,
    project_points,
    transform_points,
    unproject_depth,
)


def random_pose(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    return T


def test_intrinsics_from_fov_matches_closed_form():
    K = intrinsics_from_fov(320, 240, 90.0)
    assert K[0, 0] == pytest.approx(160.0)  # tan(45 deg) = 1: half the width
    assert K[1, 1] == pytest.approx(160.0)
    assert (K[0, 2], K[1, 2]) == (159.5, 119.5)


def test_unproject_then_project_returns_pixel_grid():
    rng = np.random.default_rng(0)
    K = intrinsics(200.0, 210.0, 80.3, 59.7)
    depth = rng.uniform(0.5, 4.0, size=(120, 160)).astype(np.float32)
    pose = random_pose(rng)
    world, pixels = unproject_depth(depth, K, pose, return_pixels=True)
    cam = transform_points(world, invert_pose(pose))
    uv, z = project_points(cam, K)
    np.testing.assert_allclose(uv, pixel_grid(120, 160).reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(uv, pixels, atol=1e-6)
    np.testing.assert_allclose(z, depth.reshape(-1), rtol=1e-6)


def test_project_points_accepts_torch():
    K = intrinsics(100.0, 100.0, 50.0, 40.0)
    pts = np.array([[0.1, -0.2, 2.0], [0.0, 0.0, 1.0]])
    uv_np, _ = project_points(pts, K)
    uv_t, _ = project_points(torch.tensor(pts), torch.tensor(K))
    np.testing.assert_allclose(uv_t.numpy(), uv_np)
    np.testing.assert_allclose(uv_np[1], [50.0, 40.0])


def test_unproject_skips_invalid_depth():
    K = intrinsics(100.0, 100.0, 2.0, 2.0)
    depth = np.ones((5, 5), np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2], depth[3, 3] = 0.0, -1.0, np.nan, np.inf
    points, pixels = unproject_depth(depth, K, return_pixels=True)
    assert len(points) == 21
    assert not any((u == v) and u < 4 for u, v in pixels)


def test_world_camera_round_trip_is_exact():
    rng = np.random.default_rng(1)
    pose = random_pose(rng)
    pts = rng.normal(size=(100, 3))
    back = transform_points(transform_points(pts, invert_pose(pose)), pose)
    np.testing.assert_allclose(back, pts, atol=1e-12)
    np.testing.assert_allclose(invert_pose(pose) @ pose, np.eye(4), atol=1e-12)


def test_look_at_points_z_at_target_and_keeps_up():
    eye, target = np.array([1.0, 2.0, 1.5]), np.array([3.0, 2.5, 0.5])
    T = look_at(eye, target)
    check_pose(T)
    cam_target = transform_points(target[None], invert_pose(T))[0]
    np.testing.assert_allclose(cam_target[:2], 0.0, atol=1e-12)
    assert cam_target[2] > 0
    above = transform_points((target + [0, 0, 1.0])[None], invert_pose(T))[0]
    assert above[1] < 0  # world up appears upwards in the image (smaller v)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: intrinsics(-1.0, 1.0, 0.0, 0.0), "positive focal"),
        (lambda: intrinsics_from_fov(0, 10, 60), "width"),
        (lambda: check_pose(np.eye(3)), "shape"),
        (lambda: check_pose(np.diag([1.0, 1.0, 2.0, 1.0])), "rigid"),
        (lambda: check_pose(np.full((4, 4), np.nan)), "finite"),
        (lambda: unproject_depth(np.ones((2, 2, 2)), np.eye(3)), "2D"),
        (lambda: look_at([0, 0, 0], [0, 0, 1]), "parallel"),
    ],
)
def test_camera_errors_name_the_problem(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_grid_conversions_and_centres():
    grid = VoxelGrid((-1.0, 0.5, 2.0), 0.25, (4, 3, 2))
    centres = grid.centers()
    assert centres.shape == (4, 3, 2, 3)
    np.testing.assert_allclose(centres[0, 0, 0], [-0.875, 0.625, 2.125])
    np.testing.assert_allclose(grid.world_to_voxel(centres.reshape(-1, 3)) % 1.0, 0.5)
    idx = grid.voxel_index(centres.reshape(-1, 3))
    np.testing.assert_array_equal(idx.reshape(4, 3, 2, 3), np.stack(np.meshgrid(*map(np.arange, (4, 3, 2)), indexing="ij"), -1))
    np.testing.assert_allclose(grid.voxel_to_world(grid.world_to_voxel(centres.reshape(-1, 3))), centres.reshape(-1, 3))
    lower, upper = grid.bounds
    np.testing.assert_allclose(upper, [0.0, 1.25, 2.5])
    M = grid.world_to_grid_matrix()
    np.testing.assert_allclose((M @ np.append(upper, 1.0))[:3], [4, 3, 2])
    assert grid.contains(np.array([[-0.99, 0.6, 2.1], [0.0, 0.6, 2.1]])).tolist() == [True, False]


def test_grid_from_bounds_and_crop():
    grid = VoxelGrid.from_bounds((0, 0, 0), (1.0, 0.5, 0.3), 0.1)
    assert grid.shape == (10, 5, 3)
    sub = grid.crop((2, 1, 0), (5, 4, 2))
    assert sub.shape == (3, 3, 2)
    np.testing.assert_allclose(sub.centers(), grid.centers()[2:5, 1:4, 0:2])
    start, stop = grid.index_window((0.25, -1.0, 0.05), (0.45, 0.12, 0.05))
    assert start.tolist() == [2, 0, 0] and stop.tolist() == [5, 2, 1]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(origin=(0, 0), voxel_size=0.1, shape=(1, 1, 1)), "origin"),
        (dict(origin=(0, 0, 0), voxel_size=0.0, shape=(1, 1, 1)), "voxel_size"),
        (dict(origin=(0, 0, 0), voxel_size=0.1, shape=(1, 0, 1)), "shape"),
    ],
)
def test_grid_validates(kwargs, message):
    with pytest.raises(ValueError, match=message):
        VoxelGrid(**kwargs)


def test_grid_crop_outside_raises():
    with pytest.raises(ValueError, match="crop"):
        VoxelGrid((0, 0, 0), 1.0, (2, 2, 2)).crop((0, 0, 0), (3, 1, 1))
