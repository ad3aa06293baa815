"""TSDF fusion: a slow per-voxel reference, surfaces of known meshes, Open3D, and bad input."""

import warnings

import numpy as np
import pytest
import torch
import trimesh

from priors3d.bench.fusion import Open3DBlockFusion
from priors3d.eval import mesh_chamfer_distance, point_to_mesh_distance
from priors3d.fusion import FusionInputWarning, TSDFVolume
from priors3d.representations import marching_cubes
from priors3d.geometry import VoxelGrid, intrinsics, intrinsics_from_fov, invert_pose, look_at
from priors3d.synth.demo import demo_grid, demo_room, demo_trajectory
from priors3d.synth.scanner import MeshScene


def reference_fusion(grid, frames, trunc):
    """The textbook loop, one voxel at a time (slow, obvious)."""
    tsdf = np.full(grid.shape, trunc, np.float64)
    weight = np.zeros(grid.shape, np.float64)
    centres = grid.centers()
    for depth, K, pose in frames:
        w2c = invert_pose(pose)
        h, w = depth.shape
        for idx in np.ndindex(*grid.shape):
            q = w2c[:3, :3] @ centres[idx] + w2c[:3, 3]
            if q[2] <= 0:
                continue
            u = int(np.round(K[0, 0] * q[0] / q[2] + K[0, 2]))
            v = int(np.round(K[1, 1] * q[1] / q[2] + K[1, 2]))
            if not (0 <= u < w and 0 <= v < h):
                continue
            d = depth[v, u]
            if not (np.isfinite(d) and d > 0):
                continue
            sdf = (d - q[2]) / grid.voxel_size
            if sdf < -trunc:
                continue
            tsdf[idx] = (tsdf[idx] * weight[idx] + min(sdf, trunc)) / (weight[idx] + 1)
            weight[idx] += 1
    return tsdf, weight


def test_matches_slow_reference_on_random_frames():
    rng = np.random.default_rng(0)
    grid = VoxelGrid((-0.4, -0.4, 0.6), 0.1, (8, 8, 6))
    K = intrinsics(20.0, 22.0, 7.5, 5.5)
    frames = []
    for i in range(3):
        depth = rng.uniform(0.8, 1.4, size=(12, 16)).astype(np.float32)
        depth[rng.random(depth.shape) < 0.1] = [0.0, np.nan, -1.0, np.inf][i % 4]
        pose = look_at(rng.normal(0, 0.05, 3), [0.0, 0.0, 1.0], up=(0, -1, 0))
        frames.append((depth, K, pose))
    vol = TSDFVolume(grid, trunc_voxels=3.0)
    for depth, K_, pose in frames:
        vol.integrate(depth, K_, pose)
    tsdf, weight = reference_fusion(grid, frames, 3.0)
    assert weight.sum() > 100  # the test exercises real updates
    np.testing.assert_array_equal(vol.weight.numpy(), weight)
    np.testing.assert_allclose(vol.tsdf.numpy(), tsdf, atol=1e-4)


def test_running_average_of_two_planes():
    grid = VoxelGrid((-0.5, -0.5, 0.5), 0.1, (10, 10, 10))
    K = intrinsics(50.0, 50.0, 31.5, 31.5)
    vol = TSDFVolume(grid, trunc_voxels=3.0)
    pose = np.eye(4)
    vol.integrate(np.full((64, 64), 1.0, np.float32), K, pose)
    vol.integrate(np.full((64, 64), 1.1, np.float32), K, pose)
    z = grid.centers()[5, 5, :, 2]
    expected = (np.clip((1.0 - z) / 0.1, None, 3) + np.clip((1.1 - z) / 0.1, None, 3)) / 2
    seen = vol.weight[5, 5].numpy() == 2
    assert seen.sum() >= 6
    np.testing.assert_allclose(vol.tsdf[5, 5].numpy()[seen], expected[seen], atol=1e-5)


def test_colour_is_fused():
    grid = VoxelGrid((-0.5, -0.5, 0.5), 0.1, (10, 10, 10))
    K = intrinsics(50.0, 50.0, 31.5, 31.5)
    vol = TSDFVolume(grid, color=True)
    colour = np.zeros((64, 64, 3), np.uint8)
    colour[..., 0] = 200
    vol.integrate(np.full((64, 64), 1.0, np.float32), K, np.eye(4), colour)
    observed = vol.observed.numpy()
    np.testing.assert_allclose(vol.color.numpy()[observed], np.broadcast_to([200 / 255, 0, 0], (observed.sum(), 3)), atol=1e-6)


def test_invalid_depth_never_changes_the_volume():
    grid = VoxelGrid((-0.5, -0.5, 0.5), 0.1, (10, 10, 10))
    K = intrinsics(50.0, 50.0, 31.5, 31.5)
    vol = TSDFVolume(grid)
    vol.integrate(np.full((64, 64), 1.0, np.float32), K, np.eye(4))
    tsdf, weight = vol.tsdf.clone(), vol.weight.clone()
    bad = np.zeros((64, 64), np.float32)
    bad[:16], bad[16:32], bad[32:48] = np.nan, -2.0, np.inf
    assert vol.integrate(bad, K, look_at([0.1, 0, 0], [0, 0, 1.0], up=(0, -1, 0))) == 0
    assert torch.equal(vol.tsdf, tsdf) and torch.equal(vol.weight, weight)
    # Half invalid: voxels whose pixel is invalid keep their values; the others change.
    half = np.full((64, 64), 0.9, np.float32)
    half[:, :32] = np.nan
    vol.integrate(half, K, np.eye(4))
    x = grid.centers()[..., 0]
    left = x < -0.05  # projects onto columns < 32 (the invalid half)
    assert torch.equal(vol.weight[left], weight[left])
    assert torch.equal(vol.tsdf[left], tsdf[left])
    assert (vol.weight[~left] > weight[~left]).any()


def _sphere_frames(sphere, num_views, size=(160, 120)):
    K = intrinsics_from_fov(*size, 60.0)
    scene = MeshScene(sphere)
    frames = []
    for i in range(num_views):
        a = 2 * np.pi * i / num_views
        eye = [1.6 * np.cos(a), 1.6 * np.sin(a), 0.6 * (-1) ** i]
        pose = look_at(eye, [0.0, 0.0, 0.0])
        frames.append((scene.render(K, pose, *size)["depth"], K, pose))
    return frames


def test_fused_sphere_is_within_half_a_voxel_of_the_true_surface():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    grid = VoxelGrid.from_bounds((-0.7,) * 3, (0.7,) * 3, 0.04)
    vol = TSDFVolume(grid)
    for frame in _sphere_frames(sphere, 12):
        vol.integrate(*frame)
    mesh = vol.extract_mesh()
    dist = mesh_chamfer_distance(mesh, sphere)
    assert dist["chamfer"] < 0.5 * grid.voxel_size, dist
    assert dist["b_to_a_p95"] < grid.voxel_size, dist  # complete: every part of the sphere was seen


def test_fused_room_is_accurate_and_matches_open3d():
    objects = demo_room()
    truth = trimesh.util.concatenate([o.mesh for o in objects])
    scene = MeshScene([o.mesh for o in objects])
    K = intrinsics_from_fov(160, 120, 60.0)
    grid = demo_grid(0.08)
    ours, ref = TSDFVolume(grid), Open3DBlockFusion(grid)
    for pose in demo_trajectory(20):
        depth = scene.render(K, pose, 160, 120)["depth"]
        ours.integrate(depth, K, pose)
        ref.integrate(depth, K, pose)
    mesh = ours.extract_mesh()
    # Accuracy: what was reconstructed lies on the true surface (parts never seen are not there).
    accuracy = point_to_mesh_distance(mesh.sample(20000, seed=0), truth)
    assert accuracy.mean() < 0.5 * grid.voxel_size
    # Open3D's VoxelBlockGrid on the same frames and grid.
    tsdf_ref, weight_ref = ref.to_dense()
    mesh_ref = marching_cubes(tsdf_ref, grid, valid=weight_ref > 0)
    assert mesh_chamfer_distance(mesh, mesh_ref)["chamfer"] < 0.5 * grid.voxel_size
    # Voxel by voxel where both saw a voxel equally often: the same arithmetic up to float32 rounding
    # of the projection (which can flip the nearest pixel for a voxel exactly between two pixels).
    ours_t, ours_w = ours.tsdf.numpy(), ours.weight.numpy()
    same = (weight_ref > 0) & (ours_w == weight_ref)
    assert same.sum() > 0.5 * (weight_ref > 0).sum()
    diff = np.abs(ours_t - tsdf_ref)[same]
    assert np.quantile(diff, 0.995) < 1e-3, np.quantile(diff, [0.5, 0.99, 0.995, 1])
    assert diff.max() < 0.1
    # The block grid only allocates blocks near the surface; ours also carves free space.
    assert (ours_w > 0).sum() > (weight_ref > 0).sum()


@pytest.mark.parametrize(
    "depth, K, pose, error, message",
    [
        (np.ones((4, 4, 1), np.float32), np.eye(3), np.eye(4), ValueError, "depth must be a 2D"),
        (np.ones((4, 4), np.int32), np.eye(3), np.eye(4), TypeError, "float"),
        (np.ones((4, 4), np.float32), np.eye(2), np.eye(4), ValueError, r"K must have shape \(3, 3\)"),
        (np.ones((4, 4), np.float32), np.diag([0.0, 1.0, 1.0]), np.eye(4), ValueError, "positive focal"),
        (np.ones((4, 4), np.float32), np.eye(3), np.eye(4)[:3], ValueError, r"cam_to_world must have shape \(4, 4\)"),
        (np.ones((4, 4), np.float32), np.eye(3), np.diag([1.0, 1.0, np.inf, 1.0]), ValueError, "cam_to_world must be finite"),
        (np.ones((4, 4), np.float32), np.eye(3), np.diag([2.0, 1.0, 1.0, 1.0]), ValueError, "cam_to_world must be rigid"),
    ],
)
def test_bad_input_raises_naming_the_argument(depth, K, pose, error, message):
    vol = TSDFVolume(VoxelGrid((0, 0, 0), 0.1, (2, 2, 2)))
    with pytest.raises(error, match=message):
        vol.integrate(depth, K, pose)


def test_colour_arguments_are_checked():
    K = intrinsics(10.0, 10.0, 1.5, 1.5)
    with pytest.raises(ValueError, match="color is required"):
        TSDFVolume(VoxelGrid((0, 0, 0), 0.1, (2, 2, 2)), color=True).integrate(np.ones((4, 4), np.float32), K, np.eye(4))
    with pytest.raises(ValueError, match="color must have shape"):
        TSDFVolume(VoxelGrid((0, 0, 0), 0.1, (2, 2, 2)), color=True).integrate(np.ones((4, 4), np.float32), K, np.eye(4), np.zeros((4, 3, 3)))
    with pytest.raises(ValueError, match="trunc_voxels"):
        TSDFVolume(VoxelGrid((0, 0, 0), 0.1, (2, 2, 2)), trunc_voxels=0)


def test_voxels_on_the_camera_plane_are_skipped():
    # The voxel centre (0, 0, 0) sits at the camera centre: z = 0 projects to NaN, which must not
    # become a pixel index.
    grid = VoxelGrid((-0.25, -0.25, -0.25), 0.1, (5, 5, 5))
    K = intrinsics(10.0, 10.0, 3.5, 3.5)
    vol = TSDFVolume(grid)
    vol.integrate(np.full((8, 8), 0.2, np.float32), K, np.eye(4))
    assert vol.weight[2, 2, 2] == 0 and vol.weight[2, 2, 3] == 1


# --- inputs that are accepted but probably wrong -------------------------------------------------------
def _plane_setup():
    """A 1 m x 1 m x 1 m grid 0.5..1.5 m in front of a camera at the origin looking along +z."""
    grid = VoxelGrid((-0.5, -0.5, 0.5), 0.1, (10, 10, 10))
    return grid, intrinsics(50.0, 50.0, 31.5, 31.5), np.full((64, 64), 1.0, np.float32)


def test_float_millimetre_depth_warns_with_the_divide_hint():
    grid, K, depth = _plane_setup()
    vol = TSDFVolume(grid)
    with pytest.warns(FusionInputWarning, match=r"median of 1000.*metres.*depth / 1000") as record:
        vol.integrate(depth * 1000.0, K, np.eye(4))
    assert record[0].filename == __file__  # points at the caller of integrate, not into the library
    with warnings.catch_warnings():
        warnings.simplefilter("error", FusionInputWarning)
        vol.integrate(depth * 1000.0, K, np.eye(4))  # once per volume: no second warning
        far = depth.copy()
        far[:8] = 50.0  # a few far pixels (a window, a long corridor) are not millimetres
        TSDFVolume(grid).integrate(far, K, np.eye(4))


def test_world_to_camera_pose_warns_that_no_voxel_was_updated():
    scene = MeshScene([o.mesh for o in demo_room()])
    K = intrinsics_from_fov(80, 60, 60.0)
    pose = demo_trajectory(12)[0]
    depth = scene.render(K, pose, 80, 60)["depth"]
    assert TSDFVolume(demo_grid(0.1)).integrate(depth, K, pose) > 0
    vol = TSDFVolume(demo_grid(0.1))
    with pytest.warns(FusionInputWarning, match=r"updated 0 voxels.*camera-to-world.*invert_pose") as record:
        assert vol.integrate(depth, K, invert_pose(pose)) == 0  # world-to-camera by mistake
    assert record[0].filename == __file__
    assert vol.frames_integrated == 1 and not vol.observed.any()
    # A camera that looks away from the grid, and one whose view of the grid is hidden behind a wall
    # 0.2 m in front of it (every voxel lies beyond the truncation behind the surface).
    grid, K, _ = _plane_setup()
    for depth, pose in [(np.full((64, 64), 2.0, np.float32), look_at([0, 0, 3.0], [0, 0, 6.0], up=(0, -1, 0))),
                        (np.full((64, 64), 0.2, np.float32), np.eye(4))]:
        with pytest.warns(FusionInputWarning, match="updated 0 voxels"):
            assert TSDFVolume(grid).integrate(depth, K, pose) == 0


def test_float_colour_in_0_255_is_refused_naming_the_range():
    grid, K, depth = _plane_setup()
    colour = np.zeros((64, 64, 3), np.float32)
    colour[..., 0] = 200.0
    with pytest.raises(ValueError, match=r"color holds float values in \[0, 200\].*\[0, 1\].*/ 255"):
        TSDFVolume(grid, color=True).integrate(depth, K, np.eye(4), colour)
    with pytest.raises(ValueError, match=r"color holds float values in \[-0.5, -0.5\].*\[0, 1\]"):
        TSDFVolume(grid, color=True).integrate(depth, K, np.eye(4), np.full((64, 64, 3), -0.5, np.float32))
    with pytest.raises(TypeError, match="color must be uint8.*int64"):
        TSDFVolume(grid, color=True).integrate(depth, K, np.eye(4), colour.astype(np.int64))
    vol = TSDFVolume(grid, color=True)
    vol.integrate(depth, K, np.eye(4), colour / 255.0)
    assert vol.color[vol.observed][:, 0].max() == pytest.approx(200 / 255)


def test_normal_frames_warn_nothing():
    """The demo room (with colour) and a synthetic scan fuse without a FusionInputWarning."""
    from priors3d.synth.build import PRESETS, build_scan, sample_scan_room

    objects = demo_room()
    scene = MeshScene([o.mesh for o in objects])
    K = intrinsics_from_fov(80, 60, 60.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FusionInputWarning)
        vol = TSDFVolume(demo_grid(0.1), color=True)
        for pose in demo_trajectory(12):
            view = scene.render(K, pose, 80, 60)
            assert vol.integrate(view["depth"], K, pose, view["color"]) > 0
        config = PRESETS["tiny"]
        scan = build_scan(sample_scan_room(0, config), config, 0, "normal")
    assert scan.observed.any()
