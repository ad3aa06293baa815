"""Tests of priors3d.synth.build: a synthetic room scanned, fused and annotated into a Scan."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from priors3d.data.scan import Scan, load_scan, save_scan
from priors3d.eval.surface import point_to_mesh_distance
from priors3d.geometry import frame_point_clouds
from priors3d.representations import marching_cubes, mesh_to_occupancy
from priors3d.synth.build import PRESETS, ScanConfig, build_scan, sample_scan_room, scan_grid
from priors3d.synth.rooms import build_room, sample_room

TINY = PRESETS["tiny"]


@pytest.fixture(scope="module")
def spec():
    return sample_scan_room(5, TINY, num_objects=(4, 6))


@pytest.fixture(scope="module")
def clean(spec):
    return build_scan(spec, replace(TINY, noise=False), seed=0, name="clean")


@pytest.fixture(scope="module")
def noisy(spec):
    return build_scan(spec, TINY, seed=0, name="noisy")


def _objects(spec):
    return build_room(spec)


def test_scan_is_valid_and_complete(spec, noisy):
    scan = noisy.validate()
    assert isinstance(scan, Scan)
    assert scan.grid == scan_grid(spec, TINY)
    assert scan.num_frames == TINY.num_frames
    assert scan.depth.shape[1:] == (TINY.image_size[1], TINY.image_size[0])
    assert scan.num_instances == len(spec.objects)  # nothing thinner than the room's grid here
    assert scan.observed.mean() > 0.05
    assert set(np.unique(scan.semantic[scan.instance == 0]).tolist()) <= {0, 1, 2, *scan.instance_classes.tolist()}
    # point clouds: frames 0, k, 2k, ... carry points, the others none
    counts = np.diff(scan.point_offsets)
    assert (counts[::TINY.point_frame_stride] > 0).all()
    assert (np.delete(counts, np.arange(0, scan.num_frames, TINY.point_frame_stride)) == 0).all()
    assert scan.meta["seed"] == 0 and scan.meta["config"] == TINY.to_dict()
    assert scan.meta["scene_spec"] == spec.to_dict()
    assert "timings_s" not in scan.meta


def test_observed_surface_lies_on_the_meshes(spec, clean):
    fused = marching_cubes(clean.tsdf, clean.grid, valid=clean.weight > 0)
    assert len(fused.faces) > 100
    room = trimesh.util.concatenate([o.mesh for o in _objects(spec)])
    d = point_to_mesh_distance(fused.vertices, room)
    vs = clean.grid.voxel_size
    assert d.mean() < 0.5 * vs, d.mean() / vs
    assert np.median(d) < 0.3 * vs


def test_masks_and_boxes(spec, noisy):
    scan, vs = noisy, noisy.grid.voxel_size
    objects = _objects(spec)[2:]
    for i in range(scan.num_instances):
        complete, visible = scan.complete_mask(i), scan.visible_mask(i)
        assert complete.any()
        assert not (visible & ~complete).any()
        box = scan.boxes[i].astype(np.float64)
        centres = scan.grid.index_centers(np.argwhere(complete))
        # every complete voxel touches the box (surface voxels of thin parts may centre just outside)
        assert (centres >= box[:3] - vs / 2 - 1e-6).all() and (centres <= box[3:] + vs / 2 + 1e-6).all()
        # the solid part (voxel centres inside the mesh) is in the mask, with centres inside the box
        mesh = objects[scan.meta["source_instance_ids"][i] - 1].mesh
        np.testing.assert_allclose(box, np.asarray(mesh.bounds).reshape(6), atol=1e-6)
        solid = mesh_to_occupancy(mesh, scan.grid)
        assert not (solid & ~complete).any()
        solid_centres = scan.grid.index_centers(np.argwhere(solid))
        assert (solid_centres >= box[:3]).all() and (solid_centres <= box[3:]).all()
        # visible voxels are observed surface voxels of this instance
        assert (scan.instance[visible] == i + 1).all() and (scan.weight[visible] > 0).all()
    c = scan.completeness
    assert ((c > 0) & (c <= 1)).any()
    assert (c < 1).any()


def test_surface_labels_follow_the_nearest_mesh(spec, noisy):
    scan = noisy
    objects = _objects(spec)
    labelled = np.argwhere(scan.semantic > 0)
    assert len(labelled) > 50
    surface = (scan.weight > 0) & (np.abs(scan.tsdf) < 1)
    assert surface[tuple(labelled.T)].all()
    centres = scan.grid.index_centers(labelled)
    # slow, obvious reference: the distance to every mesh, one at a time
    dist = np.stack([point_to_mesh_distance(centres, o.mesh) for o in objects], 1)
    row_of = {src: row + 1 for row, src in enumerate(scan.meta["source_instance_ids"])}
    sem = scan.semantic[tuple(labelled.T)]
    inst = scan.instance[tuple(labelled.T)]
    for k in range(len(labelled)):
        best = dist[k].min()
        chosen = [j for j, o in enumerate(objects)
                  if o.semantic_id == sem[k] and row_of.get(o.instance_id, 0) == inst[k]]
        assert chosen and dist[k, chosen].min() <= best + 1e-4
    assert (inst[np.isin(sem, [1, 2])] == 0).all()
    assert dist.min(1).max() <= TINY.label_distance_voxels * TINY.voxel_size + 1e-6


def test_same_seed_same_scan_and_bytes(spec, noisy, tmp_path):
    again = build_scan(spec, TINY, seed=0, name="noisy")
    assert again.equals(noisy)
    other = build_scan(spec, TINY, seed=1, name="noisy")
    assert not np.array_equal(other.poses, noisy.poses)
    a, b = save_scan(noisy, tmp_path / "a.npz"), save_scan(again, tmp_path / "b.npz")
    assert a.read_bytes() == b.read_bytes()
    assert load_scan(a).equals(noisy)


def test_config_round_trip_validation_and_presets():
    for cfg in PRESETS.values():
        assert ScanConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="voxel_size"):
        ScanConfig(voxel_size=0)
    with pytest.raises(ValueError, match="room_size_range"):
        ScanConfig(room_size_range=(2.0, 6.0))
    with pytest.raises(ValueError, match="unknown"):
        ScanConfig.from_dict({"voxels": 1})
    with pytest.raises(ValueError, match="lookalike"):
        ScanConfig(lookalike="yes")
    # the option is stored only when on, so the standard presets' stored configuration is unchanged
    assert "lookalike" not in PRESETS["compact"].to_dict() and PRESETS["lookalike"].to_dict()["lookalike"]
    assert {k: v for k, v in PRESETS["lookalike"].to_dict().items() if k != "lookalike"} == PRESETS["compact"].to_dict()
    shelves = [o for seed in range(6) for o in sample_scan_room(seed, PRESETS["lookalike"]).objects
               if o.class_name == "bookshelf"]
    assert shelves and all(o.built_as == "cabinet" for o in shelves)
    # the compact preset keeps its largest room within about 80 x 80 x 40 voxels
    big = sample_room(0, 4, size=(6.0, 6.0), height=2.8)
    assert all(s <= lim for s, lim in zip(scan_grid(big, PRESETS["compact"]).shape, (80, 80, 40)))
    lo, hi = PRESETS["compact"].room_size_range
    for seed in range(5):
        assert all(lo <= s <= hi for s in sample_scan_room(seed, PRESETS["compact"], num_objects=4).size)


def test_timings_and_argument_checks(spec):
    cfg = replace(TINY, num_frames=4, image_size=(32, 24))
    scan = build_scan(spec, cfg, seed=3, name="timed", record_timings=True)
    assert scan.meta["timings_s"]["total"] > 0
    with pytest.raises(ValueError, match="seed"):
        build_scan(spec, cfg, seed=-1, name="x")
    with pytest.raises(TypeError, match="spec"):
        build_scan(spec.to_dict(), cfg, seed=0, name="x")


def test_frame_point_clouds_downsample():
    K = np.array([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]])
    depth = np.full((3, 4, 4), 2.0, np.float32)
    depth[0, 0, 0] = 0.0
    poses = np.repeat(np.eye(4)[None], 3, 0)
    poses[:, :3, 3] = (5.0, 5.0, 0.0)  # every point in the cell [0, 10)^3
    pts, off = frame_point_clouds(depth, K, poses, stride=2, cell=10.0)  # one cell holds every point
    assert off.tolist() == [0, 1, 1, 2] and pts.dtype == np.float32
    np.testing.assert_allclose(pts[1], [5.0, 5.0, 2.0], atol=1e-6)  # the mean of frame 2
    for bad, match in [(dict(stride=0), "stride"), (dict(stride=True), "stride"), (dict(cell=0.0), "cell"),
                       (dict(cell=float("nan")), "cell"), (dict(poses=poses[:2]), "poses"),
                       (dict(depth=depth[0]), "depth")]:
        args = dict(depth=depth, K=K, poses=poses, stride=2, cell=10.0) | bad
        with pytest.raises(ValueError, match=match):
            frame_point_clouds(**args)
