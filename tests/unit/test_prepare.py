"""Training data preparation: CSC frame pairs (Section 5.6), frame coverage and chunks (Section 4.5.1)."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from priors3d.classes import THING_NAMES, class_by_name, thing_index
from priors3d.data.prepare import (
    FramePair,
    chunk_view_coverage,
    chunk_window,
    correspondences,
    coverage_matrix,
    frame_coverage,
    frame_pairs,
    frame_point_spacing,
    make_chunk,
    overlap_ratios,
    pair_threshold,
    random_chunk,
    scan_frame_pairs,
    select_frames,
)
from priors3d.data.datasets import load_split
from priors3d.data.scan import Scan
from priors3d.geometry.camera import intrinsics, look_at
from priors3d.geometry.grid import VoxelGrid

CHAIR = class_by_name("chair").id
TABLE = class_by_name("table").id


# --- frame pairs ----------------------------------------------------------------------------------------
def forty_twenty(seed=0):
    """A: 10 points, 4 of them with a partner in B 1 cm away; B: 20 points (shuffled), those 4 partners
    plus 16 points 5 m away. So 40% of A and 20% of B are matched at a 2.5 cm threshold."""
    a = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], 1)
    partners = a[:4] + [0.01, 0.0, 0.0]
    far = np.stack([np.arange(16.0), np.full(16, 5.0), np.zeros(16)], 1)
    b_sorted = np.concatenate([partners, far])
    perm = np.random.default_rng(seed).permutation(20)  # b[k] = b_sorted[perm[k]]
    b = b_sorted[perm]
    where = np.argsort(perm)  # where[m] = position in b of b_sorted[m]
    return a, b, where[:4]


def test_overlap_is_the_larger_direction():
    a, b, _ = forty_twenty()
    assert overlap_ratios(a, b, 0.025) == pytest.approx((0.4, 0.2))
    assert overlap_ratios(b, a, 0.025) == pytest.approx((0.2, 0.4))
    far = a + 100.0
    pairs = frame_pairs([a, b, far], 0.025)
    assert len(pairs) == 1 and isinstance(pairs[0], FramePair)
    assert (pairs[0].i, pairs[0].j) == (0, 1) and pairs[0].overlap == pytest.approx(0.4)
    # the other frame order gives the same overlap (max of both directions)
    (swapped,) = frame_pairs([b, a], 0.025)
    assert swapped.overlap == pytest.approx(0.4)


def test_pairs_below_min_overlap_are_dropped():
    a, b, _ = forty_twenty()
    assert len(frame_pairs([a, b], 0.025, min_overlap=0.4)) == 1  # inclusive
    assert frame_pairs([a, b], 0.025, min_overlap=0.41) == []
    d = np.concatenate([a[:2] + [0.0, 0.01, 0.0], a[:8] + [0.0, 3.0, 0.0]])  # 20% each way
    assert overlap_ratios(a, d, 0.025) == pytest.approx((0.2, 0.2))
    assert frame_pairs([a, d], 0.025) == []  # default min_overlap 0.3
    assert frame_pairs([a, np.zeros((0, 3)), b], 0.025)[0].j == 2  # an empty frame never pairs


def test_correspondences_index_correctly_and_lie_within_threshold():
    a, b, where = forty_twenty(seed=3)
    (pair,) = frame_pairs([a, b], 0.025)
    corr = pair.correspondences
    assert corr.dtype == np.int64 and corr.shape == (4, 2)
    assert corr[:, 0].tolist() == [0, 1, 2, 3] and corr[:, 1].tolist() == where.tolist()
    assert (np.linalg.norm(a[corr[:, 0]] - b[corr[:, 1]], axis=1) <= 0.025).all()
    np.testing.assert_array_equal(correspondences(a, b, 0.025), corr)
    (swapped,) = frame_pairs([b, a], 0.025)  # correspondences run from frame i (= b) to frame j (= a)
    expected = np.stack([where, np.arange(4)], 1)
    np.testing.assert_array_equal(swapped.correspondences, expected[np.argsort(where)])


def test_correspondences_match_brute_force():
    rng = np.random.default_rng(1)
    a, b, thr = rng.uniform(0, 1, (200, 3)), rng.uniform(0, 1, (150, 3)), 0.08
    dist = np.linalg.norm(a[:, None] - b[None], axis=-1)  # the slow, obvious reference
    nn, d = dist.argmin(1), dist.min(1)
    rows = np.nonzero(d <= thr)[0]
    np.testing.assert_array_equal(correspondences(a, b, thr), np.stack([rows, nn[rows]], 1))
    assert overlap_ratios(a, b, thr) == pytest.approx(((d <= thr).mean(), (dist.min(0) <= thr).mean()))


def test_threshold_is_inclusive():
    a, b = np.zeros((1, 3)), np.array([[0.5, 0.0, 0.0]])
    assert overlap_ratios(a, b, 0.5) == (1.0, 1.0)
    assert overlap_ratios(a, b, 0.4999) == (0.0, 0.0)


def test_pair_threshold_scales_with_spacing():
    assert pair_threshold(0.02) == pytest.approx(0.025)
    assert pair_threshold(0.05) == pytest.approx(0.0625)
    assert pair_threshold(0.04) == pytest.approx(2 * pair_threshold(0.02))
    for bad in (0, -0.02, float("nan"), "x"):
        with pytest.raises(ValueError, match="voxel_size"):
            pair_threshold(bad)


def cloud_scan(clouds, voxel_size=0.02, meta=None):
    """A minimal Scan whose frames carry ``clouds`` (grid of ``voxel_size``)."""
    n = len(clouds)
    return Scan("pairs", VoxelGrid((0, 0, 0), voxel_size, (2, 2, 2)), np.zeros((2, 2, 2), np.float32),
                np.zeros((2, 2, 2), np.float32), np.zeros((2, 2, 2), np.uint8), np.zeros((2, 2, 2), np.int16),
                depth=np.zeros((n, 2, 2), np.float32), color=np.zeros((n, 2, 2, 3), np.uint8),
                poses=np.tile(np.eye(4), (n, 1, 1)), intrinsics=intrinsics(2.0, 2.0, 0.5, 0.5),
                points=np.concatenate(clouds).astype(np.float32),
                point_offsets=np.cumsum([0] + [len(c) for c in clouds]).astype(np.int64), meta=meta or {})


def test_scan_frame_pairs_uses_the_frame_clouds():
    a, b, _ = forty_twenty()
    clouds = [a, b, a + 100.0]
    # the frame clouds are spaced 2 cm, the grid is coarser: the default threshold is 1.25 x 2 cm
    scan = cloud_scan(clouds, voxel_size=0.1, meta={"config": {"point_voxel_size": 0.02}})
    (pair,) = scan_frame_pairs(scan)
    (ref,) = frame_pairs(clouds, 0.025)
    assert (pair.i, pair.j) == (0, 1) and pair.overlap == pytest.approx(ref.overlap)
    np.testing.assert_array_equal(pair.correspondences, ref.correspondences)
    assert scan_frame_pairs(scan, threshold_m=0.001) == []
    with pytest.raises(ValueError, match="point clouds"):
        scan_frame_pairs(Scan("nopts", scan.grid, scan.tsdf, scan.weight, scan.semantic, scan.instance))


def test_scan_frame_pairs_threshold_follows_the_point_spacing_not_the_grid():
    # clouds downsampled at 4 cm inside an 8 cm grid (the "compact" preset): the threshold is
    # 1.25 x 4 cm = 5 cm. Partners 4.5 cm away match; partners 7 cm away (within 1.25 x the 8 cm grid
    # voxel, 10 cm) do not.
    a = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], 1)
    near, far = a + [0.0, 0.045, 0.0], a + [0.0, 0.07, 0.0]
    meta = {"config": {"point_voxel_size": 0.04, "voxel_size": 0.08}}
    assert frame_point_spacing(cloud_scan([a, near], 0.08, meta)) == 0.04
    (pair,) = scan_frame_pairs(cloud_scan([a, near], 0.08, meta))
    assert pair.overlap == 1.0 and len(pair.correspondences) == 10
    assert scan_frame_pairs(cloud_scan([a, far], 0.08, meta)) == []
    assert len(frame_pairs([a, far], pair_threshold(0.08))) == 1  # what the grid-based default gave
    # ScanNet scans record it in meta["settings"]
    scannet = cloud_scan([a, near], 0.08, {"settings": {"point_voxel_size": 0.04}})
    assert frame_point_spacing(scannet) == 0.04 and len(scan_frame_pairs(scannet)) == 1
    # no recorded spacing: an error that says what to pass, unless threshold_m is given
    bare = cloud_scan([a, near], 0.08)
    with pytest.raises(ValueError, match=r"records no point spacing.*pass threshold_m"):
        scan_frame_pairs(bare)
    assert len(scan_frame_pairs(bare, threshold_m=0.05)) == 1
    with pytest.raises(ValueError, match="point_voxel_size"):
        frame_point_spacing(cloud_scan([a], 0.08, {"config": {"point_voxel_size": -1}}))
    with pytest.raises(ValueError, match="scan must be a Scan"):
        frame_point_spacing("scan")


def test_committed_sample_pairs_use_its_point_spacing():
    from priors3d.data.datasets import load_split

    scan = load_split(Path(__file__).resolve().parents[2] / "data_small" / "scans", "train", limit=1)[0]
    spacing = scan.meta["config"]["point_voxel_size"]
    assert frame_point_spacing(scan) == spacing < scan.grid.voxel_size
    clouds = [scan.frame_points(n) for n in range(scan.num_frames)]
    expected = frame_pairs(clouds, pair_threshold(spacing), min_overlap=0.0)
    got = scan_frame_pairs(scan, min_overlap=0.0)
    assert [(p.i, p.j, p.overlap) for p in got] == [(p.i, p.j, p.overlap) for p in expected]


@pytest.mark.parametrize("call, name", [
    (lambda: frame_pairs(np.zeros((2, 4, 3)), 0.1), "points_per_frame"),
    (lambda: frame_pairs([np.zeros((4, 3)), np.zeros((4, 2))], 0.1), r"points_per_frame\[1\]"),
    (lambda: frame_pairs([np.full((1, 3), np.nan)], 0.1), r"points_per_frame\[0\]"),
    (lambda: frame_pairs([np.zeros((4, 3))], 0.0), "threshold_m"),
    (lambda: frame_pairs([np.zeros((4, 3))], 0.1, min_overlap=1.5), "min_overlap"),
    (lambda: overlap_ratios(np.zeros((4, 3)), np.zeros(3), 0.1), "points_b"),
    (lambda: correspondences(np.zeros((4, 3)), np.zeros((4, 3)), -1), "threshold_m"),
])
def test_pair_validation_names_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


# --- frame coverage and selection --------------------------------------------------------------------
def coverage_scan():
    """10^3 grid of 10 cm voxels; mask = a 4x4 front layer at x index 5 (centres x = 0.55) and a 4x2 back
    layer at x index 8 (x = 0.85). Frames (32x32, f = 32): 0 looks at the front layer from x = -1 (depth
    map: a wall at x = 0.55, so the back layer is hidden); 1 looks away; 2 looks at the back layer from
    x = 2 (wall at x = 0.85, hiding the front layer); 3 is frame 0 moved 2 cm sideways; 4 is frame 0
    without any depth measurement."""
    shape = (10, 10, 10)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, shape)
    mask = np.zeros(shape, bool)
    mask[5, 3:7, 3:7] = True
    mask[8, 3:7, 3:5] = True
    c = (0.5, 0.5, 0.5)
    poses = np.stack([look_at((-1, 0.5, 0.5), c), look_at((-1, 0.5, 0.5), (-2, 0.5, 0.5)),
                      look_at((2, 0.5, 0.5), c), look_at((-1, 0.52, 0.5), (0.5, 0.52, 0.5)),
                      look_at((-1, 0.5, 0.5), c)])
    depth = np.stack([np.full((32, 32), d, np.float32) for d in (1.55, 1.55, 1.15, 1.55, 0.0)])
    scan = Scan("cover", grid, np.zeros(shape, np.float32), np.zeros(shape, np.float32),
                np.zeros(shape, np.uint8), np.zeros(shape, np.int16), depth=depth,
                color=np.zeros((5, 32, 32, 3), np.uint8), poses=poses, intrinsics=intrinsics(32, 32, 15.5, 15.5))
    return scan, mask


def test_frame_coverage_skips_occluded_and_unseen_voxels():
    scan, mask = coverage_scan()
    counts = frame_coverage(scan, mask)
    assert counts.dtype == np.int64 and counts.tolist() == [16, 0, 8, 16, 0]
    seen = coverage_matrix(scan, mask)
    idx = np.argwhere(mask)
    front, back = idx[:, 0] == 5, idx[:, 0] == 8
    assert seen.shape == (5, 24) and seen[0, front].all() and not seen[0, back].any()
    assert seen[2, back].all() and not seen[2, front].any()
    # a tolerance beyond the 30 cm gap between the layers no longer tells occlusion apart
    assert frame_coverage(scan, mask, depth_tolerance=0.5).tolist() == [24, 0, 24, 24, 0]
    assert frame_coverage(scan, np.zeros_like(mask)).tolist() == [0] * 5


def test_select_frames_is_greedy_and_stops_without_gain():
    scan, mask = coverage_scan()
    picked = select_frames(scan, mask)
    assert picked.dtype == np.int64 and picked.tolist() == [0, 2]  # 3 and the rest add nothing
    assert select_frames(scan, mask, max_frames=1).tolist() == [0]
    assert select_frames(scan, mask, max_frames=0).tolist() == []
    assert select_frames(scan, np.zeros_like(mask)).tolist() == []


@pytest.mark.parametrize("call, name", [
    (lambda s, m: frame_coverage(s, m[:-1]), "voxel_mask"),
    (lambda s, m: frame_coverage(s, m.astype(np.uint8)), "voxel_mask"),
    (lambda s, m: frame_coverage(s, m, depth_tolerance=0), "depth_tolerance"),
    (lambda s, m: select_frames(s, m, max_frames=-1), "max_frames"),
    (lambda s, m: select_frames(s, m, max_frames=2.5), "max_frames"),
    (lambda s, m: coverage_matrix("scan", m), "scan"),
])
def test_coverage_validation_names_the_argument(call, name):
    scan, mask = coverage_scan()
    with pytest.raises(ValueError, match=name):
        call(scan, mask)


# --- chunks -------------------------------------------------------------------------------------------------
def chunk_scan():
    """20x8x6 grid of 25 cm voxels (5 m x 2 m x 1.5 m). A chair fills x 4..14, y 1..3, z 0..2 and a table
    x 6..16, y 5..7, z 0..2 (voxel indices, both 10 voxels long in x). Three top-down or upward frames of
    32x32 pixels (f = 16) above the chair's part at x < 10: 0 looks up (away), 1 looks down onto a floor-
    parallel surface 2.6 m below the camera (z = 0.4: the chair's top layer, centres z = 0.375, agrees;
    its bottom layer, 0.25 m lower, is hidden), 2 looks down without depth. Frame clouds hold 3, 5, 2 points."""
    shape = (20, 8, 6)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.25, shape)
    windows = [((4, 1, 0), (14, 3, 2)), ((6, 5, 0), (16, 7, 2))]
    masks = []
    for lo, hi in windows:
        m = np.zeros(shape, bool)
        m[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = True
        masks.append(m)
    semantic, instance = np.zeros(shape, np.uint8), np.zeros(shape, np.int16)
    for k, (m, cls) in enumerate(zip(masks, (CHAIR, TABLE)), start=1):
        semantic[m], instance[m] = cls, k
    boxes = np.array([np.r_[grid.voxel_to_world(np.array([lo, hi], float)).ravel()] for lo, hi in windows],
                     np.float32)
    rng = np.random.default_rng(0)
    eye = (1.75, 0.5, 3.0)
    poses = np.stack([look_at(eye, (1.75, 0.5, 5.0), up=(0, 1, 0)), look_at(eye, (1.75, 0.5, 0.0), up=(0, 1, 0)),
                      look_at(eye, (1.75, 0.5, 0.0), up=(0, 1, 0))])
    depth = np.stack([np.full((32, 32), d, np.float32) for d in (2.6, 2.6, 0.0)])
    sizes = [3, 5, 2]
    scan = Scan.from_full_masks(
        "chunky", grid, rng.uniform(-3, 3, shape).astype(np.float32), np.ones(shape, np.float32), semantic,
        instance, np.array([CHAIR, TABLE], np.int32), boxes, masks, masks,
        depth=depth, color=rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8), poses=poses,
        intrinsics=intrinsics(16, 16, 15.5, 15.5), points=rng.normal(size=(10, 3)).astype(np.float32),
        point_offsets=np.cumsum([0] + sizes).astype(np.int64), meta={"seed": 1})
    return scan


def test_make_chunk_applies_the_50_percent_rule_and_keeps_selected_frames():
    scan = chunk_scan()
    chunk = make_chunk(scan, (0, 0, 0), (10, 8, 6))  # chair 6/10 inside -> kept; table 4/10 -> dropped
    assert chunk.instance_classes.tolist() == [CHAIR]
    assert chunk.grid == scan.grid.crop((0, 0, 0), (10, 8, 6)) and chunk.grid.voxel_size == scan.grid.voxel_size
    sl = (slice(0, 10), slice(0, 8), slice(0, 6))
    for key in ("tsdf", "weight", "semantic"):
        np.testing.assert_array_equal(getattr(chunk, key), getattr(scan, key)[sl])
    assert set(np.unique(chunk.instance).tolist()) == {0, 1}
    assert chunk.meta["chunk"] == {"frames": [1], "frame_target": "objects"} and chunk.meta["seed"] == 1
    assert chunk.num_frames == 1
    np.testing.assert_array_equal(chunk.poses, scan.poses[[1]])
    np.testing.assert_array_equal(chunk.depth, scan.depth[[1]])
    np.testing.assert_array_equal(chunk.color, scan.color[[1]])
    np.testing.assert_array_equal(chunk.points, scan.frame_points(1))
    assert chunk.point_offsets.tolist() == [0, 5]
    # the frame sees the 6x2 top layer of the chair's part in the chunk, not its hidden bottom layer
    assert frame_coverage(chunk, chunk.complete_mask(0)).tolist() == [12]
    # a stricter rule drops the chair too
    assert make_chunk(scan, (0, 0, 0), (10, 8, 6), min_fraction=0.7).num_instances == 0


def test_chunk_without_objects_falls_back_to_the_observed_surface():
    scan = chunk_scan()
    start, stop = (16, 0, 0), (20, 8, 6)  # neither object reaches x >= 16
    chunk = make_chunk(scan, start, stop)
    crop = scan.crop(start, stop)
    surface = (crop.weight > 0) & (np.abs(crop.tsdf) <= 1.0)
    assert chunk.num_instances == 0 and chunk.meta["chunk"]["frame_target"] == "surface"
    assert chunk.meta["chunk"]["frames"] == select_frames(crop, surface).tolist() != []
    unobserved = dataclasses.replace(scan, weight=np.zeros_like(scan.weight))
    empty = make_chunk(unobserved, start, stop)
    assert empty.meta["chunk"] == {"frames": [], "frame_target": "none"}
    assert empty.num_frames == 0 and empty.points.shape == (0, 3) and empty.point_offsets.tolist() == [0]


def test_random_chunk_follows_the_rule_and_slices_the_scan():
    scan = chunk_scan()
    starts = set()
    for seed in range(8):
        chunk = random_chunk(scan, (2.5, 2.0, None), rng=seed)
        start = np.array(chunk.meta["crop"]["start"])
        stop = np.array(chunk.meta["crop"]["stop"])
        assert (stop - start).tolist() == [10, 8, 6]
        starts.add(int(start[0]))
        sl = tuple(slice(int(a), int(b)) for a, b in zip(start, stop))
        assert chunk.grid == scan.grid.crop(start, stop)
        np.testing.assert_array_equal(chunk.tsdf, scan.tsdf[sl])
        np.testing.assert_array_equal(chunk.semantic, scan.semantic[sl])
        fractions = [scan.complete_mask(i)[sl].sum() / scan.complete_mask(i).sum() for i in range(2)]
        expected = [cls for f, cls in zip(fractions, (CHAIR, TABLE)) if f >= 0.5]
        assert chunk.instance_classes.tolist() == expected
        frames = chunk.meta["chunk"]["frames"]
        assert len(frames) <= 5 and chunk.num_frames == len(frames)
        np.testing.assert_array_equal(chunk.poses, scan.poses[frames])
        assert chunk.meta["chunk"]["size_m"] == [2.5, 2.0, None]
    assert len(starts) > 1


def test_random_chunk_is_reproducible():
    scan = chunk_scan()
    a = random_chunk(scan, (2.5, 2.0, None), rng=5)
    assert a.equals(random_chunk(scan, (2.5, 2.0, None), rng=5))
    assert a.equals(random_chunk(scan, (2.5, 2.0, None), rng=np.random.default_rng(5)))
    s1, e1 = chunk_window(scan.grid, (2.5, 2.0, None), rng=5)
    assert s1.dtype == np.int64 and s1.tolist() == a.meta["crop"]["start"] and e1.tolist() == a.meta["crop"]["stop"]


def test_chunk_sizes_round_and_clip():
    scan = chunk_scan()
    assert random_chunk(scan, (100.0, 100.0, None), rng=0).grid == scan.grid  # larger than the scan: clipped
    start, stop = chunk_window(scan.grid, (1.0, None, 0.6), rng=0)  # 4 voxels, full 8, round(2.4) = 2
    assert (stop - start).tolist() == [4, 8, 2]
    assert chunk_window(scan.grid, rng=0)[1].tolist()[1:] == [8, 6]  # default 4.5 x 4.5 x full, clipped


@pytest.mark.parametrize("size", [(0, 2.0, None), (-1.0, 2.0, None), (2.0, 2.0), (float("nan"), 2.0, None),
                                  (0.1, 2.0, None), ("2", 2.0, None), None, 3.0])
def test_bad_sizes_raise(size):
    with pytest.raises(ValueError, match="size_m"):
        random_chunk(chunk_scan(), size, rng=0)


@pytest.mark.parametrize("kwargs, name", [
    ({"rng": None}, "rng"), ({"rng": -1}, "rng"), ({"rng": 0, "max_frames": -1}, "max_frames"),
    ({"rng": 0, "min_fraction": 0.0}, "min_fraction"), ({"rng": 0, "depth_tolerance": -1.0}, "depth_tolerance"),
])
def test_random_chunk_validation_names_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        random_chunk(chunk_scan(), (2.5, 2.0, None), **kwargs)


SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"


def test_chunk_view_coverage_counts_what_the_first_frames_see():
    scans = load_split(SAMPLE, "train")
    result = chunk_view_coverage(scans, views=(1, 5), chunks=4, seed=3)
    # by hand: the same chunks, each object's surface voxels seen by the first k of its frames
    rng, shares = np.random.default_rng(3), {1: {}, 5: {}}
    for c in range(4):
        chunk = random_chunk(scans[c % len(scans)], rng=rng)
        for i in range(chunk.num_instances):
            voxels = chunk.instance == i + 1
            if voxels.any():
                name = THING_NAMES[thing_index(int(chunk.instance_classes[i]))]
                for k in (1, 5):
                    seen = coverage_matrix(chunk, voxels)[:k].any(0)
                    shares[k].setdefault(name, []).append(seen.mean())
    assert set(result) == set(shares[1]) | {"all"}
    for name in shares[1]:
        for k in (1, 5):
            entry = result[name][str(k)]
            assert entry["objects"] == len(shares[k][name])
            assert entry["mean"] == pytest.approx(np.mean(shares[k][name]))
            assert entry["none"] == pytest.approx(np.mean(np.asarray(shares[k][name]) == 0))
        assert result[name]["5"]["mean"] >= result[name]["1"]["mean"]  # more frames never see less
    assert result["all"]["1"]["objects"] == sum(len(v) for v in shares[1].values())
    assert 0 < result["all"]["1"]["mean"] < result["all"]["5"]["mean"] <= 1


@pytest.mark.parametrize("kwargs, name", [({"views": (0,)}, "views"), ({"views": (6,)}, "views"),
                                          ({"chunks": 0}, "chunks"), ({"scans": []}, "scans")])
def test_chunk_view_coverage_validation_names_the_argument(kwargs, name):
    arguments = {"scans": load_split(SAMPLE, "train", limit=1), **kwargs}
    with pytest.raises(ValueError, match=name):
        chunk_view_coverage(**arguments)
