"""The back-projection layer (Sections 3.5.1, 4.4.1), its visibility rule and its benchmark (Table 4.8)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import priors3d.geometry.projection as projection
from priors3d.bench.backprojection import run_backprojection_benchmark
from priors3d.cli import main
from priors3d.data.prepare import coverage_matrix
from priors3d.data.scan import load_scan
from priors3d.geometry.camera import intrinsics, invert_pose, look_at, project_points, transform_points
from priors3d.geometry.grid import VoxelGrid
from priors3d.geometry.projection import voxel_pixels
from priors3d.nn import BackProjection, backproject_features, backproject_features_reference

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"


# --- fixtures -------------------------------------------------------------------------------------------
def plane_views(seed=0, num_views=5, H=30, W=40):
    """A 6x5x4 grid of 10 cm voxels; a slanted plane through its centre; cameras 1.2-1.8 m away looking at
    the centre from random directions. Each depth map is the plane's depth (ray-plane intersection) with
    a few pixels made invalid (0, NaN, inf, negative), so some voxels are visible and many are not."""
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (6, 5, 4))
    centre = np.array([0.3, 0.25, 0.2])
    normal = np.array([1.0, 0.4, 0.3]) / np.linalg.norm([1.0, 0.4, 0.3])
    K = intrinsics(30.0, 30.0, (W - 1) / 2, (H - 1) / 2)
    poses, depths = [], []
    for _ in range(num_views):
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2]) + 0.2
        direction /= np.linalg.norm(direction)
        if direction @ normal < 0:  # view the plane from its front side
            direction -= 2 * (direction @ normal) * normal
        eye = centre + direction * rng.uniform(1.2, 1.8)
        pose = look_at(eye, centre + rng.normal(scale=0.05, size=3))
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ pose[:3, :3].T
        t = ((centre - eye) @ normal) / (rays @ normal)
        depth = np.where(t > 0, t, 0.0).astype(np.float32)
        bad = rng.random((H, W)) < 0.05
        depth[bad] = rng.choice([0.0, np.nan, np.inf, -1.0], size=int(bad.sum()))
        poses.append(pose)
        depths.append(depth)
    return np.stack(depths), np.stack(poses), K, grid


def one_voxel(depth_value=1.0, H=16, W=16):
    """One 10 cm voxel (centre (0.05, 0.05, 0.05)) and one camera with the world's axes, 1 m in front of
    it and shifted so that the centre sits at camera coordinates (0.021, -0.013, 1.0). With f = 100 and
    principal point (7.5, 7.5) it projects to u = 9.6, v = 6.2: pixel column 10, row 6, index 6 * 16 + 10."""
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (1, 1, 1))
    pose = np.eye(4)
    pose[:3, 3] = [0.05 - 0.021, 0.05 + 0.013, 0.05 - 1.0]
    depth = np.zeros((1, H, W), np.float32)
    depth[0, 6, 10] = depth_value
    return depth, pose[None], intrinsics(100.0, 100.0, 7.5, 7.5), grid


def per_view_reference(depth, poses, K, grid, voxel_indices, tol):
    """The numpy coverage rule as coverage_matrix wrote it before sharing voxel_pixels: one view at a time."""
    centres = grid.index_centers(voxel_indices)
    V, H, W = depth.shape
    out = np.full((V, len(centres)), -1, np.int64)
    for n in range(V):
        cam = transform_points(centres, invert_pose(poses[n]))
        front = np.nonzero(cam[:, 2] > 0)[0]
        uv, z = project_points(cam[front], K)
        u, v = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        col, row = u[inside].astype(np.int64), v[inside].astype(np.int64)
        d = depth[n, row, col].astype(np.float64)
        ok = np.isfinite(d) & (d > 0) & (np.abs(z[inside] - d) <= tol)
        out[n, front[inside][ok]] = (row * W + col)[ok]
    return out


# --- the visibility rule ----------------------------------------------------------------------------------
def test_one_voxel_by_hand():
    depth, poses, K, grid = one_voxel(1.0)
    assert voxel_pixels(depth, poses, K, grid).tolist() == [[6 * 16 + 10]]
    # within the +-1 voxel (10 cm) tolerance, inclusive of a 9 cm gap; beyond it free space or occluded
    for d, seen in ((1.09, True), (0.91, True), (1.2, False), (0.85, False), (0.0, False), (np.nan, False)):
        depth, poses, K, grid = one_voxel(d)
        assert (voxel_pixels(depth, poses, K, grid)[0, 0] >= 0) == seen, d
    depth, poses, K, grid = one_voxel(1.2)
    assert voxel_pixels(depth, poses, K, grid, depth_tolerance=0.25)[0, 0] == 106
    # the camera turned around: the voxel is behind it (z = -1) and never visible, even with a tolerance
    # so loose that the depth test alone would pass
    flipped = poses.copy()
    flipped[0, :3, :3] = np.diag([1.0, -1.0, -1.0])
    everywhere = np.ones_like(depth)
    assert voxel_pixels(everywhere, poses, K, grid, depth_tolerance=5.0)[0, 0] == 106
    assert voxel_pixels(everywhere, flipped, K, grid, depth_tolerance=5.0).tolist() == [[-1]]


def test_voxel_pixels_matches_the_slow_reference_on_random_views():
    for seed in range(3):
        depth, poses, K, grid = plane_views(seed)
        pixels = voxel_pixels(depth, poses, K, grid)
        _, ref = backproject_features_reference(torch.zeros(len(depth), 1, 4, 5), depth, poses, K, grid,
                                                return_pixels=True)
        assert pixels.dtype == torch.int64 and pixels.shape == (5, grid.num_voxels)
        assert torch.equal(pixels, ref)
        assert 0 < int((pixels >= 0).sum()) < pixels.numel() // 2  # some visible, most not
        np.testing.assert_array_equal(pixels.numpy(), per_view_reference(depth, poses, K, grid,
                                                                         np.argwhere(np.ones(grid.shape)), 0.1))


def rough_room_views(seed, num_views=6, H=48, W=64, tol=None):
    """A 40 x 36 x 24 grid of 5 cm voxels and views of a rough scene: each depth map is a random stack of
    fronto-parallel blocks between 0.3 and 4 m (steps in depth everywhere), with invalid pixels. The
    principal point is off-centre, so the shell's bound is tested at the image's far corners, and the
    cameras stand inside and around the grid."""
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.05, (40, 36, 24))
    K = intrinsics(50.0, 54.0, 0.3 * W, 0.7 * H)
    poses, depths = [], []
    for _ in range(num_views):
        eye = rng.uniform([-0.5, -0.5, 0.2], [2.5, 2.3, 1.5])
        pose = look_at(eye, rng.uniform([0.5, 0.5, 0.2], [1.5, 1.3, 1.0]))
        depth = np.full((H, W), rng.uniform(2.0, 4.0), np.float32)
        for _ in range(12):
            r, c = rng.integers(0, H), rng.integers(0, W)
            depth[r:r + rng.integers(2, 20), c:c + rng.integers(2, 25)] = rng.uniform(0.3, 4.0)
        bad = rng.random((H, W)) < 0.05
        depth[bad] = rng.choice([0.0, np.nan, np.inf, -1.0], size=int(bad.sum()))
        poses.append(pose)
        depths.append(depth)
    return np.stack(depths), np.stack(poses), K, grid


@pytest.mark.parametrize("tol", [None, 0.02, 0.3])
def test_only_voxels_outside_the_surface_shell_are_skipped(tol):
    """voxel_pixels tests only the voxels of surface_shell; the table equals the numpy rule's over all voxels,
    every visible voxel lies in the shell, and at the default tolerance the shell leaves most of the grid out
    (so that skipping could go wrong)."""
    for seed in range(3):
        depth, poses, K, grid = rough_room_views(seed)
        used = grid.voxel_size if tol is None else tol
        pixels = voxel_pixels(depth, poses, K, grid, depth_tolerance=tol)
        reference = per_view_reference(depth, poses, K, grid, np.argwhere(np.ones(grid.shape)), used)
        np.testing.assert_array_equal(pixels.numpy(), reference)
        seen = torch.as_tensor((reference >= 0).any(0)).reshape(grid.shape)
        shell = projection.surface_shell(torch.as_tensor(depth), poses, K, grid, used)
        assert int(seen.sum()) > 200 and bool(shell[seen].all())
        if tol is None:
            assert float(shell.float().mean()) < 0.5


def test_voxel_indices_select_columns_and_chunking_changes_nothing(monkeypatch):
    depth, poses, K, grid = plane_views(1)
    full = voxel_pixels(torch.as_tensor(depth), torch.as_tensor(poses), K, grid)
    idx = np.random.default_rng(0).integers(0, grid.shape, size=(50, 3))
    linear = np.ravel_multi_index(tuple(idx.T), grid.shape)
    assert torch.equal(voxel_pixels(depth, poses, K, grid, voxel_indices=idx), full[:, linear])
    assert voxel_pixels(depth, poses, K, grid, voxel_indices=np.zeros((0, 3), np.int64)).shape == (5, 0)
    monkeypatch.setattr(projection, "MAX_PAIRS_PER_CHUNK", 7)  # one view per chunk
    assert torch.equal(voxel_pixels(depth, poses, K, grid), full)


def test_coverage_matrix_is_the_shared_rule_on_a_sample_scan():
    scan = load_scan(sorted((SAMPLE / "train").glob("*.npz"))[0])
    mask = (scan.weight > 0) & (np.abs(scan.tsdf) <= 1.0)
    idx = np.argwhere(mask)
    seen = coverage_matrix(scan, mask)
    pixels = voxel_pixels(scan.depth, scan.poses, scan.intrinsics, scan.grid, voxel_indices=idx)
    np.testing.assert_array_equal(seen, (pixels >= 0).numpy())
    np.testing.assert_array_equal(pixels.numpy(), per_view_reference(scan.depth, scan.poses, scan.intrinsics,
                                                                     scan.grid, idx, scan.grid.voxel_size))
    assert seen.any(1).all()  # every frame sees some surface
    # the same rule on the whole grid, in C order
    full = voxel_pixels(scan.depth, scan.poses, scan.intrinsics, scan.grid)
    assert torch.equal(full[:, np.ravel_multi_index(tuple(idx.T), scan.grid.shape)], pixels)


# --- the layer ------------------------------------------------------------------------------------------
def test_layer_matches_the_slow_reference_on_random_views():
    for seed in range(2):
        depth, poses, K, grid = plane_views(seed)
        features = torch.randn(5, 3, 4, 5, generator=torch.Generator().manual_seed(seed))  # stride 8 on 30x40
        out = backproject_features(features, depth, poses, K, grid)
        ref = backproject_features_reference(features, depth, poses, K, grid)
        assert out.shape == (3, 6, 5, 4) and out.dtype == torch.float32
        assert torch.equal(out, ref)
        seen = (voxel_pixels(depth, poses, K, grid) >= 0).any(0).reshape(grid.shape)
        assert (out[:, ~seen] == 0).all() and (out[:, seen] != 0).any()


def test_stride_mapping_reads_the_right_feature_cell():
    depth, poses, K, grid = one_voxel(1.0)  # pixel row 6, column 10 of a 16 x 16 image
    cells = torch.arange(2 * 2 * 2, dtype=torch.float32).reshape(1, 2, 2, 2) + 1  # stride 8: 2 x 2 cells
    # row 6 -> cell row floor(6 * 2 / 16) = 0; column 10 -> cell column floor(10 * 2 / 16) = 1
    assert backproject_features(cells, depth, poses, K, grid).flatten().tolist() == [2.0, 6.0]
    full = torch.arange(16 * 16, dtype=torch.float32).reshape(1, 1, 16, 16)  # full resolution
    assert backproject_features(full, depth, poses, K, grid).item() == 106
    odd = torch.arange(3 * 3, dtype=torch.float32).reshape(1, 1, 3, 3)  # h = w = 3: floor(6*3/16)=1, floor(10*3/16)=1
    assert backproject_features(odd, depth, poses, K, grid).item() == 4


def test_occluded_and_free_space_voxels_get_zero():
    # two voxels behind each other, at camera depths 1.0 and 1.1 m (pixels (6, 10) and (6, 9)); the
    # measured surface around both pixels is at 1.0 m: the front voxel lies on it, the back one is hidden
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (1, 1, 2))
    pose = np.eye(4)
    pose[:3, 3] = [0.05 - 0.021, 0.05 + 0.013, 0.05 - 1.0]
    K = intrinsics(100.0, 100.0, 7.5, 7.5)
    depth = np.zeros((1, 16, 16), np.float32)
    depth[0, 5:8, 8:11] = 1.0
    assert voxel_pixels(depth, pose[None], K, grid, depth_tolerance=0.05).tolist() == [[6 * 16 + 10, -1]]
    features = torch.full((1, 2, 16, 16), 3.0)
    out = backproject_features(features, depth, pose[None], K, grid, depth_tolerance=0.05)
    assert out[:, 0, 0, 0].tolist() == [3.0, 3.0] and out[:, 0, 0, 1].tolist() == [0.0, 0.0]
    # the same surface pushed 30 cm behind both voxels: both lie in observed free space
    assert (backproject_features(features, depth + 0.3, pose[None], K, grid) == 0).all()


def test_unseen_views_contribute_zero_to_the_max():
    depth, poses, K, grid = one_voxel(1.0)
    both = (np.concatenate([depth, depth]), np.concatenate([poses, poses]))
    blind = (np.concatenate([depth, np.zeros_like(depth)]), both[1])  # the second view has no depth
    features = torch.tensor([-2.0, -5.0]).reshape(2, 1, 1, 1)
    assert backproject_features(features[:1], depth, poses, K, grid).item() == -2.0  # one view, seen
    assert backproject_features(features, *both, K, grid).item() == -2.0  # seen by all: max of negatives
    assert backproject_features(features, *blind, K, grid).item() == 0.0  # the blind view's 0 wins
    assert backproject_features_reference(features, *blind, K, grid).item() == 0.0
    assert backproject_features(-features, *blind, K, grid).item() == 2.0


def test_no_views_give_zeros():
    depth, poses, K, grid = plane_views(0)
    features = torch.randn(0, 4, 4, 5, dtype=torch.float64)
    out = backproject_features(features, depth[:0], poses[:0], K, grid)
    assert out.shape == (4, 6, 5, 4) and out.dtype == torch.float64 and (out == 0).all()
    assert torch.equal(backproject_features_reference(features, depth[:0], poses[:0], K, grid), out)
    with pytest.raises(ValueError, match="depth_tolerance"):
        backproject_features(features, depth[:0], poses[:0], K, grid, depth_tolerance=0.0)


def test_views_per_batch_and_module_give_the_same_result():
    depth, poses, K, grid = plane_views(2, num_views=7)
    features = torch.randn(7, 3, 4, 5, generator=torch.Generator().manual_seed(0))
    expected = backproject_features(features, depth, poses, K, grid)
    for k in (1, 2, 3, 7, 50):
        assert torch.equal(backproject_features(features, depth, poses, K, grid, views_per_batch=k), expected), k
    layer = BackProjection(views_per_batch=2)
    assert list(layer.parameters()) == [] and "views_per_batch=2" in repr(layer)
    assert torch.equal(layer(features, depth, poses, K, grid), expected)
    assert torch.equal(BackProjection(depth_tolerance=0.3)(features, depth, poses, K, grid),
                       backproject_features(features, depth, poses, K, grid, depth_tolerance=0.3))


def test_the_channels_last_volume_is_the_same_volume_with_the_channels_innermost():
    depth, poses, K, grid = plane_views(3, num_views=4)
    features = torch.randn(4, 6, 4, 5, generator=torch.Generator().manual_seed(2))
    default = backproject_features(features, depth, poses, K, grid)
    last = backproject_features(features, depth, poses, K, grid, channels_last=True)
    assert torch.equal(last, default) and default.is_contiguous()
    assert last.stride(0) == 1 and last.movedim(0, -1).is_contiguous()  # (X, Y, Z, C) rows in memory


def test_gradient_flows_to_the_winning_view_and_matches_the_reference():
    depth, poses, K, grid = plane_views(0, num_views=3)
    small = grid.crop((1, 1, 0), (5, 4, 3))
    features = torch.randn(3, 2, 4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1),
                           requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: backproject_features(f, depth, poses, K, small), (features,))
    weights = torch.randn(2, *small.shape, dtype=torch.float64)
    (grad,) = torch.autograd.grad((backproject_features(features, depth, poses, K, small) * weights).sum(), features)
    (ref,) = torch.autograd.grad((backproject_features_reference(features, depth, poses, K, small) * weights).sum(),
                                 features)
    assert torch.allclose(grad, ref) and grad.abs().sum() > 0
    # one seen voxel, one view: its gradient lands on exactly the feature cell that view reads
    d1, p1, K1, g1 = one_voxel(1.0)
    f1 = torch.rand(1, 2, 2, 2, dtype=torch.float64, requires_grad=True)
    backproject_features(f1, d1, p1, K1, g1).sum().backward()
    expected = torch.zeros_like(f1)
    expected[0, :, 0, 1] = 1.0
    assert torch.equal(f1.grad, expected)


def test_device_follows_the_features():
    depth, poses, K, grid = plane_views(0)
    features = torch.randn(5, 2, 4, 5)
    out = backproject_features(features, torch.as_tensor(depth), torch.as_tensor(poses), K, grid)
    assert out.device == features.device
    if torch.cuda.is_available():
        gpu = backproject_features(features.cuda(), depth, poses, K, grid)
        assert gpu.is_cuda and torch.equal(gpu.cpu(), out)


@pytest.mark.parametrize("call, name", [
    (lambda d, p, K, g, f: voxel_pixels(d[0], p, K, g), "depth"),
    (lambda d, p, K, g, f: voxel_pixels(np.zeros(d.shape, np.int32), p, K, g), "depth"),
    (lambda d, p, K, g, f: voxel_pixels(d, p[:-1], K, g), "poses"),
    (lambda d, p, K, g, f: voxel_pixels(d, np.concatenate([p[:2], 2 * p[2:3], p[3:]]), K, g), r"poses\[2\]"),
    (lambda d, p, K, g, f: voxel_pixels(d, p, K[:2], g), "K"),
    (lambda d, p, K, g, f: voxel_pixels(d, p, K, "grid"), "grid"),
    (lambda d, p, K, g, f: voxel_pixels(d, p, K, g, depth_tolerance=-0.1), "depth_tolerance"),
    (lambda d, p, K, g, f: voxel_pixels(d, p, K, g, voxel_indices=np.zeros((3, 2), np.int64)), "voxel_indices"),
    (lambda d, p, K, g, f: voxel_pixels(d, p, K, g, voxel_indices=np.zeros((3, 3))), "voxel_indices"),
    (lambda d, p, K, g, f: voxel_pixels(d, p, K, g, voxel_indices=[[0, 0, 4]]), "voxel_indices"),
    (lambda d, p, K, g, f: backproject_features(f[0], d, p, K, g), "features"),
    (lambda d, p, K, g, f: backproject_features(f.long(), d, p, K, g), "features"),
    (lambda d, p, K, g, f: backproject_features(f, d[:-1], p, K, g), "depth"),
    (lambda d, p, K, g, f: backproject_features(f, d, p[:-1], K, g, views_per_batch=1), "poses"),
    (lambda d, p, K, g, f: backproject_features(f, d, p, K, g, views_per_batch=0), "views_per_batch"),
    (lambda d, p, K, g, f: BackProjection(depth_tolerance=float("nan")), "depth_tolerance"),
    (lambda d, p, K, g, f: BackProjection(views_per_batch=True), "views_per_batch"),
])
def test_validation_names_the_argument(call, name):
    depth, poses, K, grid = plane_views(0)
    with pytest.raises(ValueError, match=name):
        call(depth, poses, K, grid, torch.randn(5, 2, 4, 5))


# --- the benchmark ---------------------------------------------------------------------------------------
def test_benchmark_and_cli_on_a_sample_scan(tmp_path, capsys):
    (tmp_path / "test").mkdir()
    source = sorted((SAMPLE / "train").glob("*.npz"))[0]
    for suffix in (".npz", ".json"):
        shutil.copy(source.with_suffix(suffix), tmp_path / "test" / source.with_suffix(suffix).name)
    result = run_backprojection_benchmark(data_dir=tmp_path, channels=4, rounds=1, crop_voxels=4)
    s = result["settings"]
    assert s["views"] == 16 and s["image"] == [96, 72] and s["feature_map"] == [12, 9]
    assert len(result["seconds_per_round"]["all_views"]) == 1 and result["ratio_per_view_over_all_views"] > 0
    assert result["reference_crop"]["agree"] and result["reference_crop"]["visible_pairs"] > 0
    assert result["reference_crop"]["grid_shape"] == [4, 4, 4]
    assert 0 < result["voxels_seen"] <= result["visible_pairs"]
    assert result["dissertation_table_4_8"]["color_projection_s"] == 1.43
    out = tmp_path / "bp.json"
    assert main(["bench", "backprojection", "--data-dir", str(tmp_path), "--channels", "2", "--rounds", "1",
                 "--crop-voxels", "3", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Table 4.8" in printed and "ratio one-at-a-time / all-at-once" in printed
    assert json.loads(out.read_text())["settings"]["channels"] == 2
    assert main(["bench", "backprojection", "--data-dir", str(tmp_path), "--stride", "0"]) == 2
