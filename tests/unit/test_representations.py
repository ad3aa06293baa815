"""Tests of priors3d.representations against closed forms and slow, obvious references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from priors3d.geometry import VoxelGrid
from priors3d.models.implicit import ImplicitSDF, implicit_to_mesh, implicit_to_sdf
from priors3d.representations import (
    marching_cubes,
    mesh_to_occupancy,
    mesh_to_sdf,
    points_to_mesh,
    points_to_occupancy,
    sample_surface,
    sdf_to_tsdf,
    signed_distance,
)
from priors3d.train.implicit import fit_implicit_sdf

BOX_CENTER = np.array([0.1, -0.2, 0.3])
BOX_HALF = np.array([0.30, 0.20, 0.15])


def box_mesh() -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=2 * BOX_HALF)
    mesh.apply_translation(BOX_CENTER)
    return mesh


def box_sdf(points: np.ndarray) -> np.ndarray:
    """Closed-form SDF of the axis-aligned box: outside part + inside part."""
    q = np.abs(points - BOX_CENTER) - BOX_HALF
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def icosphere(radius=0.5, subdivisions=3, center=(0.0, 0.0, 0.0)):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(center)
    # Radius of the largest ball inside the polyhedron: the nearest face plane.
    offsets = np.einsum("fd,fd->f", mesh.face_normals, mesh.vertices[mesh.faces[:, 0]] - np.asarray(center))
    return mesh, float(np.abs(offsets).min())


def grid_around(lower, upper, voxel_size):
    return VoxelGrid.from_bounds(np.asarray(lower, float), np.asarray(upper, float), voxel_size)


# --- occupancy from points -------------------------------------------------------------------------
def test_points_to_occupancy_matches_a_loop_and_ignores_outside_points():
    rng = np.random.default_rng(0)
    grid = VoxelGrid((0.5, -1.0, 0.25), 0.1, (6, 5, 4))
    points = rng.uniform(-0.5, 2.0, size=(400, 3)) + np.array([0.5, -1.0, 0.25])
    points[:3] = np.nan
    expected = np.zeros(grid.shape, bool)
    for p in points:
        if not np.isfinite(p).all():
            continue
        idx = np.floor((p - np.array(grid.origin)) / grid.voxel_size).astype(int)
        if ((idx >= 0) & (idx < np.array(grid.shape))).all():
            expected[tuple(idx)] = True
    occupancy = points_to_occupancy(points, grid)
    assert occupancy.dtype == bool and occupancy.shape == grid.shape
    assert 0 < expected.sum() < expected.size  # some inside, some voxels free
    np.testing.assert_array_equal(occupancy, expected)
    np.testing.assert_array_equal(points_to_occupancy(torch.from_numpy(points).float(), grid), expected)
    assert not points_to_occupancy(np.zeros((0, 3)), grid).any()


# --- signed distance and solid occupancy of meshes -------------------------------------------------
def test_mesh_to_sdf_of_a_box_matches_the_closed_form():
    grid = grid_around(BOX_CENTER - 0.5, BOX_CENTER + 0.5, 0.05)
    sdf = mesh_to_sdf(box_mesh(), grid)
    assert sdf.dtype == np.float32 and sdf.shape == grid.shape
    np.testing.assert_allclose(sdf, box_sdf(grid.centers()), atol=1e-5)
    assert (sdf < 0).any() and (sdf > 0).any()


def test_mesh_to_sdf_of_an_icosphere_lies_between_the_inner_and_outer_sphere():
    center = np.array([0.2, 0.1, -0.3])
    mesh, r_in = icosphere(0.5, 3, center)
    grid = grid_around(center - 0.8, center + 0.8, 0.08)
    dist = np.linalg.norm(grid.centers() - center, axis=-1)
    sdf = mesh_to_sdf(mesh, grid)
    # The polyhedron contains the ball of radius r_in and lies inside the ball of radius 0.5.
    assert 0.5 - r_in < 0.01
    assert (sdf >= dist - 0.5 - 1e-5).all()
    assert (sdf <= dist - r_in + 1e-5).all()
    # Points in arbitrary positions, through the point-wise function.
    pts = np.random.default_rng(1).uniform(-1, 1, (500, 3)) + center
    np.testing.assert_allclose(signed_distance(mesh, pts), np.linalg.norm(pts - center, axis=1) - 0.5, atol=0.5 - r_in + 1e-5)


def test_mesh_to_occupancy_is_solid_and_agrees_with_the_sdf_sign():
    grid = grid_around(BOX_CENTER - 0.513, BOX_CENTER + 0.5, 0.04)  # no centre exactly on a face
    occupancy = mesh_to_occupancy(box_mesh(), grid)
    assert occupancy.dtype == bool and occupancy.shape == grid.shape
    inside = (np.abs(grid.centers() - BOX_CENTER) < BOX_HALF).all(-1)
    np.testing.assert_array_equal(occupancy, inside)
    centre_voxel = tuple(grid.voxel_index(BOX_CENTER[None])[0])
    assert occupancy[centre_voxel]  # filled, not only a shell

    mesh, r_in = icosphere(0.5, 3)
    grid = grid_around((-0.7,) * 3, (0.7,) * 3, 0.05)
    occupancy = mesh_to_occupancy(mesh, grid)
    dist = np.linalg.norm(grid.centers(), axis=-1)
    assert occupancy[dist < r_in - 1e-6].all()
    assert not occupancy[dist > 0.5 + 1e-6].any()
    np.testing.assert_array_equal(occupancy, mesh_to_sdf(mesh, grid) < 0)


def test_touching_and_overlapping_parts_give_the_sdf_of_their_union():
    # Two boxes stacked face to face (coincident faces at z = 0.5) and a leg overlapping the lower one,
    # as in the demo room's furniture: ray parity over the whole mesh would miscount.
    bounds = [([0.0, 0.0, 0.0], [1.0, 1.0, 0.5]), ([0.0, 0.0, 0.5], [1.0, 1.0, 1.0]), ([0.4, 0.4, -0.5], [0.6, 0.6, 0.2])]
    mesh = trimesh.util.concatenate([trimesh.creation.box(bounds=np.array(b)) for b in bounds])
    assert mesh.is_watertight
    grid = VoxelGrid((-0.23, -0.23, -0.73), 0.1, (15, 15, 20))
    centres = grid.centers()
    part_sdf = []
    for lower, upper in bounds:
        lower, upper = np.array(lower), np.array(upper)
        q = np.abs(centres - (lower + upper) / 2) - (upper - lower) / 2
        part_sdf.append(np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0))
    union = np.min(part_sdf, axis=0)  # exact outside the union; inside, only its sign is exact
    occupancy = mesh_to_occupancy(mesh, grid)
    np.testing.assert_array_equal(occupancy, union < 0)
    sdf = mesh_to_sdf(mesh, grid)
    np.testing.assert_array_equal(sdf < 0, union < 0)
    np.testing.assert_allclose(sdf[union > 0], union[union > 0], atol=1e-5)


def test_open_mesh_is_rejected_with_a_clear_error():
    box = box_mesh()
    open_box = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)
    grid = grid_around((-0.5,) * 3, (0.5,) * 3, 0.1)
    for fn in (mesh_to_sdf, mesh_to_occupancy):
        with pytest.raises(ValueError, match="mesh is not watertight"):
            fn(open_box, grid)
    with pytest.raises(ValueError, match="watertight"):
        fit_implicit_sdf(open_box, steps=1, progress=False)


# --- TSDF -----------------------------------------------------------------------------------------
def test_sdf_to_tsdf_is_in_voxel_units_and_clamped():
    sdf = np.array([-1.0, -0.02, 0.0, 0.01, 0.025, 0.5])
    expected = np.array([-3.0, -2.0, 0.0, 1.0, 2.5, 3.0], np.float32)
    tsdf = sdf_to_tsdf(sdf, voxel_size=0.01)
    assert isinstance(tsdf, np.ndarray) and tsdf.dtype == np.float32
    np.testing.assert_allclose(tsdf, expected, atol=1e-6)
    np.testing.assert_allclose(sdf_to_tsdf(sdf, 0.01, trunc_voxels=1.5), np.clip(expected, -1.5, 1.5), atol=1e-6)
    tsdf_t = sdf_to_tsdf(torch.tensor(sdf, dtype=torch.float64), 0.01)
    assert isinstance(tsdf_t, torch.Tensor) and tsdf_t.dtype == torch.float32
    np.testing.assert_allclose(tsdf_t.numpy(), expected, atol=1e-6)
    # Sign convention of the project: positive in front of (outside) the surface.
    grid = grid_around(BOX_CENTER - 0.513, BOX_CENTER + 0.5, 0.04)
    tsdf_box = sdf_to_tsdf(mesh_to_sdf(box_mesh(), grid), grid.voxel_size)
    assert tsdf_box.min() == -3.0 and tsdf_box.max() == 3.0
    np.testing.assert_allclose(tsdf_box, np.clip(box_sdf(grid.centers()) / 0.04, -3, 3), atol=1e-4)
    np.testing.assert_array_equal(tsdf_box < 0, mesh_to_occupancy(box_mesh(), grid))


# --- marching cubes -------------------------------------------------------------------------------
def test_marching_cubes_of_an_analytic_sphere_is_in_world_coordinates():
    center, radius = np.array([1.3, -2.1, 0.7]), 0.4
    grid = grid_around(center - 0.6, center + 0.6, 0.03)
    assert np.abs(np.array(grid.origin)).max() > 1  # a far-from-zero origin tests the world offset
    sdf = np.linalg.norm(grid.centers() - center, axis=-1) - radius
    mesh = marching_cubes(sdf, grid)
    assert len(mesh.faces) > 500
    radii = np.linalg.norm(mesh.vertices - center, axis=1)
    assert np.abs(radii - radius).max() < 0.1 * grid.voxel_size  # linear interpolation of a smooth SDF
    np.testing.assert_allclose(mesh.vertices.mean(0), center, atol=2e-3)
    # Works on torch volumes and on TSDFs (units do not move the zero level set).
    mesh_t = marching_cubes(torch.from_numpy(sdf_to_tsdf(sdf, grid.voxel_size)), grid)
    radii_t = np.linalg.norm(mesh_t.vertices - center, axis=1)
    assert np.abs(radii_t - radius).max() < 1e-3


def test_marching_cubes_valid_mask_drops_triangles():
    radius = 0.4
    grid = grid_around((-0.6,) * 3, (0.6,) * 3, 0.04)
    sdf = np.linalg.norm(grid.centers(), axis=-1) - radius
    full = marching_cubes(sdf, grid)
    valid = np.zeros(grid.shape, bool)
    valid[: grid.shape[0] // 2] = True  # x < 0 only
    half = marching_cubes(sdf, grid, valid=valid)
    assert 0 < len(half.faces) < 0.6 * len(full.faces)
    assert half.vertices[:, 0].max() <= 0.0 + 1e-9


# --- mesh <-> points -------------------------------------------------------------------------------
def test_sample_surface_lies_on_the_mesh_with_interpolated_colours():
    mesh = box_mesh()
    vertex_rgb = np.random.default_rng(3).integers(0, 256, (len(mesh.vertices), 3))
    mesh.visual.vertex_colors = np.concatenate([vertex_rgb, np.full((len(vertex_rgb), 1), 255)], 1).astype(np.uint8)
    points, colors, normals, faces = sample_surface(mesh, 3000, seed=5, return_faces=True)
    assert points.shape == (3000, 3) and points.dtype == np.float64
    assert colors.shape == (3000, 3) and colors.dtype == np.uint8
    assert normals.shape == (3000, 3)
    np.testing.assert_allclose(box_sdf(points), 0.0, atol=1e-9)  # on the surface
    np.testing.assert_allclose(normals, mesh.face_normals[faces])
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[faces], points)
    expected = np.einsum("nc,ncd->nd", bary, vertex_rgb[mesh.faces[faces]].astype(float))
    assert np.abs(colors.astype(float) - expected).max() <= 0.5 + 1e-6
    again = sample_surface(mesh, 3000, seed=5)
    np.testing.assert_array_equal(again[0], points)
    assert not np.array_equal(sample_surface(mesh, 3000, seed=6)[0], points)
    # No colours: grey.
    _, grey, _ = sample_surface(box_mesh(), 10)
    assert (grey == 128).all()


def test_sample_surface_is_area_weighted():
    # Two triangles with areas 1 and 3 (m^2).
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [5, 0, 0], [8, 0, 0], [5, 2, 0]], float)
    mesh = trimesh.Trimesh(verts, [[0, 1, 2], [3, 4, 5]], process=False)
    _, _, _, faces = sample_surface(mesh, 20000, seed=0, return_faces=True)
    assert abs(np.mean(faces == 1) - 0.75) < 0.015
    # Uniform inside the triangle: a quarter of the samples fall in the similar half-size corner.
    points, _, _, faces = sample_surface(mesh, 20000, seed=1, return_faces=True)
    first = points[faces == 0]
    assert abs(np.mean(first[:, 0] + first[:, 1] / 2 < 0.5) - 0.25) < 0.02


def test_points_to_mesh_reconstructs_a_sphere_and_carries_colours():
    sphere, _ = icosphere(0.5, 4)
    points, _, normals = sample_surface(sphere, 20000, seed=0)
    colors = np.tile(np.array([[200, 40, 10]], np.uint8), (len(points), 1))
    mesh = points_to_mesh(points, normals, colors, depth=6)
    assert len(mesh.faces) > 1000
    radii = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radii - 0.5).max() < 0.01
    # Complete: every true surface sample is near the reconstruction.
    gap = cKDTree(mesh.vertices).query(points)[0]
    assert gap.max() < 0.03
    assert mesh.visual.kind == "vertex"
    assert np.abs(mesh.visual.vertex_colors[:, :3].astype(int) - [200, 40, 10]).max() <= 1


def test_points_to_mesh_density_trim_removes_invented_surface():
    sphere, _ = icosphere(0.5, 4)
    points, _, normals = sample_surface(sphere, 20000, seed=0)
    upper = points[:, 2] > 0  # a half sphere, as one view would see it
    kept = points_to_mesh(points[upper], normals[upper], depth=6)
    closed = points_to_mesh(points[upper], normals[upper], depth=6, density_trim=None)
    assert (closed.vertices[:, 2] < -0.2).any()  # Poisson closes the surface below
    assert not (kept.vertices[:, 2] < -0.2).any()
    assert (kept.vertices[:, 2] > 0.2).sum() > 0.9 * (closed.vertices[:, 2] > 0.2).sum()


# --- implicit SDF ---------------------------------------------------------------------------------
def test_implicit_sdf_module_shapes_and_normalisation():
    torch.manual_seed(0)
    model = ImplicitSDF(hidden=16, num_layers=4, center=(1.0, 2.0, 3.0), scale=2.0)
    xyz = torch.randn(2, 5, 3)
    out = model(xyz)
    assert out.shape == (2, 5) and out.dtype == torch.float32
    expected = model.normalized_sdf((xyz - torch.tensor([1.0, 2.0, 3.0])) / 2.0) * 2.0
    torch.testing.assert_close(out, expected)
    assert model.layers[model.skip].in_features == 16 + 3  # the DeepSDF skip connection
    assert "center" in model.state_dict() and "scale" in model.state_dict()
    with pytest.raises(ValueError, match="xyz"):
        model(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="num_layers"):
        ImplicitSDF(num_layers=1)


def test_fit_implicit_sdf_on_a_sphere_lowers_the_loss_and_meshes_near_the_sphere():
    radius = 0.3
    sphere, _ = icosphere(radius, 4, center=(0.5, 0.0, 0.2))
    model, losses = fit_implicit_sdf(sphere, steps=150, num_samples=30_000, batch_size=2048, seed=0, progress=False)
    assert len(losses) == 150 and all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < 0.25 * np.mean(losses[:10])
    grid = grid_around(np.array([0.5, 0.0, 0.2]) - 0.45, np.array([0.5, 0.0, 0.2]) + 0.45, 0.02)
    sdf = implicit_to_sdf(model, grid)
    assert sdf.shape == grid.shape and sdf.dtype == np.float32
    mesh = implicit_to_mesh(model, grid)
    assert len(mesh.faces) > 500
    error = np.abs(signed_distance(sphere, mesh.vertices))
    assert error.mean() < 0.004 and error.max() < 0.02
    # Complete: the extracted surface covers the whole sphere.
    samples = sample_surface(sphere, 5000, seed=1)[0]
    assert cKDTree(mesh.vertices).query(samples)[0].max() < 0.03


def test_fit_implicit_sdf_is_reproducible():
    mesh = box_mesh()
    _, a = fit_implicit_sdf(mesh, steps=3, num_samples=2000, batch_size=256, hidden=16, seed=7, progress=False)
    _, b = fit_implicit_sdf(mesh, steps=3, num_samples=2000, batch_size=256, hidden=16, seed=7, progress=False)
    _, c = fit_implicit_sdf(mesh, steps=3, num_samples=2000, batch_size=256, hidden=16, seed=8, progress=False)
    assert a == b and a != c


# --- input validation -----------------------------------------------------------------------------
GRID = VoxelGrid((0.0, 0.0, 0.0), 0.1, (4, 4, 4))


@pytest.mark.parametrize(
    "call, error, name",
    [
        (lambda: points_to_occupancy(np.zeros((5, 2)), GRID), ValueError, "points"),
        (lambda: points_to_occupancy(np.zeros((5, 3)), (0, 0, 0)), TypeError, "grid"),
        (lambda: points_to_occupancy(np.zeros((5, 3), bool), GRID), TypeError, "points"),
        (lambda: mesh_to_sdf(np.zeros((8, 3)), GRID), TypeError, "mesh"),
        (lambda: mesh_to_sdf(trimesh.Trimesh(), GRID), ValueError, "mesh"),
        (lambda: mesh_to_occupancy(box_mesh(), "grid"), TypeError, "grid"),
        (lambda: signed_distance(box_mesh(), np.zeros(3)), ValueError, "points"),
        (lambda: sdf_to_tsdf(np.zeros(3), voxel_size=0.0), ValueError, "voxel_size"),
        (lambda: sdf_to_tsdf(np.zeros(3), voxel_size=0.1, trunc_voxels=-1), ValueError, "trunc_voxels"),
        (lambda: sdf_to_tsdf(np.zeros(3, bool), voxel_size=0.1), TypeError, "sdf_metres"),
        (lambda: sdf_to_tsdf(torch.zeros(3, dtype=torch.bool), voxel_size=0.1), TypeError, "sdf_metres"),
        (lambda: sample_surface(box_mesh(), 0), ValueError, "num_points"),
        (lambda: sample_surface(box_mesh(), 2.5), TypeError, "num_points"),
        (lambda: points_to_mesh(np.zeros((20, 3)), np.zeros((19, 3))), ValueError, "normals"),
        (lambda: points_to_mesh(np.zeros((5, 3)), np.zeros((5, 3))), ValueError, "points"),
        (lambda: points_to_mesh(np.random.rand(20, 3), np.ones((20, 3)), np.full((20, 3), 2.0)), ValueError, "colors"),
        (lambda: points_to_mesh(np.random.rand(20, 3), np.ones((20, 3)), depth=0), ValueError, "depth"),
        (lambda: fit_implicit_sdf(box_mesh(), steps=0, progress=False), ValueError, "steps"),
        (lambda: fit_implicit_sdf(box_mesh(), steps=1, clamp=0, progress=False), ValueError, "clamp"),
        (lambda: implicit_to_sdf(lambda x: x, GRID), TypeError, "model"),
        (lambda: marching_cubes(np.zeros((3, 3, 3)), GRID), ValueError, "volume"),
    ],
)
def test_bad_inputs_raise_errors_that_name_the_argument(call, error, name):
    with pytest.raises(error, match=name):
        call()
