"""The Scan record: validation, npz + sidecar round trip, damage detection, crops (the 50% rule)."""

import json
import os
import zipfile

import numpy as np
import pytest

from priors3d.classes import class_by_name
from priors3d.data.scan import (
    SCAN_SCHEMA_VERSION,
    Scan,
    ScanFormatError,
    is_valid_scan,
    load_scan,
    pack_mask,
    save_scan,
    sidecar_path,
)
from priors3d.geometry.grid import VoxelGrid
from priors3d.io import save_npz, sha256_file

VS = 0.1
SHAPE = (16, 12, 8)
CHAIR = class_by_name("chair").id
TABLE = class_by_name("table").id


def box_mask(lo, hi):
    m = np.zeros(SHAPE, bool)
    m[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = True
    return m


def make_scan(frames=True, points=True) -> Scan:
    """16x12x8 room with a fully visible chair (x 2..6) and a table (x 9..15) whose far half is hidden."""
    grid = VoxelGrid((-0.8, -0.6, 0.0), VS, SHAPE)
    rng = np.random.default_rng(0)
    tsdf = rng.uniform(-3, 3, SHAPE).astype(np.float32)
    weight = np.zeros(SHAPE, np.float32)
    weight[:, :, :6] = 1.0
    chair = box_mask((2, 2, 0), (6, 6, 4))
    table = box_mask((9, 3, 0), (15, 9, 3))
    chair_vis = chair.copy()
    table_vis = table & (np.arange(16)[:, None, None] < 12)  # x >= 12 unobserved
    semantic = np.zeros(SHAPE, np.uint8)
    semantic[:, :, 0] = 2  # floor
    instance = np.zeros(SHAPE, np.int16)
    for k, (vis, cls) in enumerate([(chair_vis, CHAIR), (table_vis, TABLE)], start=1):
        semantic[vis], instance[vis] = cls, k
    windows = [((2, 2, 0), (6, 6, 4)), ((9, 3, 0), (15, 9, 3))]
    corners = [grid.voxel_to_world(np.array([lo, hi], float)) for lo, hi in windows]
    boxes = np.array([np.r_[lo, hi] for lo, hi in corners], np.float32)
    kwargs = {"meta": {"seed": 7, "spec": {"room": [1.6, 1.2, 0.8]}}}
    if frames:
        n, h, w = 3, 6, 5
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, 0, 3] = np.arange(n)
        kwargs.update(depth=rng.uniform(0.5, 3, (n, h, w)).astype(np.float32),
                      color=rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8), poses=poses,
                      intrinsics=np.array([[5.0, 0, 2.5], [0, 5.0, 3.0], [0, 0, 1]]))
        if points:
            kwargs.update(points=rng.normal(size=(10, 3)).astype(np.float32),
                          point_offsets=np.array([0, 4, 4, 10], np.int64))
    return Scan.from_full_masks("toy", grid, tsdf, weight, semantic, instance,
                                np.array([CHAIR, TABLE], np.int32), boxes, [chair, table],
                                [chair_vis, table_vis], **kwargs)


def assert_same(a: Scan, b: Scan):
    assert a.name == b.name and a.grid == b.grid and a.meta == b.meta
    for key in ("tsdf", "weight", "semantic", "instance", "instance_classes", "boxes", "mask_offsets",
                "depth", "color", "poses", "intrinsics", "points", "point_offsets"):
        x, y = getattr(a, key), getattr(b, key)
        if x is None or y is None:
            assert x is None and y is None, key
            continue
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), key
    for xs, ys in [(a.complete_crops, b.complete_crops), (a.visible_crops, b.visible_crops)]:
        assert len(xs) == len(ys)
        for x, y in zip(xs, ys):
            assert x.dtype == y.dtype == bool and x.shape == y.shape and np.array_equal(x, y)
    assert a.equals(b)


def rewrite_npz(path, change):
    """Rewrite the npz with ``change(arrays)`` applied (keeping the sidecar as it was)."""
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    change(arrays)
    save_npz(path, arrays)


# --- the record -------------------------------------------------------------------------------------
def test_fields_helpers_and_completeness():
    scan = make_scan()
    assert scan.num_instances == 2 and scan.num_frames == 3
    assert scan.instance_ids.tolist() == [1, 2] and scan.instance_ids.dtype == np.int32
    assert scan.observed.dtype == bool and scan.observed.sum() == 16 * 12 * 6
    np.testing.assert_allclose(scan.completeness, [1.0, 0.5])
    assert scan.completeness.dtype == np.float32
    full = scan.complete_mask(1)
    assert full.shape == SHAPE and full.sum() == 6 * 6 * 3 and full[9:15, 3:9, 0:3].all()
    assert (scan.visible_mask(1) <= full).all() and scan.visible_mask(1).sum() == 3 * 6 * 3
    assert scan.frame_points(1).shape == (0, 3) and scan.frame_points(2).shape == (6, 3)
    start, stop = scan.mask_window(0)
    assert start.tolist() == [2, 2, 0] and stop.tolist() == [6, 6, 4]
    off, crop = pack_mask(full)
    assert off.tolist() == [9, 3, 0] and crop.shape == (6, 6, 3)


def test_scan_without_frames_is_allowed():
    scan = make_scan(frames=False)
    assert scan.num_frames == 0 and scan.intrinsics is None and scan.points is None


@pytest.mark.parametrize("change, field, words", [
    (lambda kw: kw.update(tsdf=kw["tsdf"][:-1]), "tsdf", "shape"),
    (lambda kw: kw.update(weight=kw["weight"].astype(np.float64)), "weight", "float64"),
    (lambda kw: kw.update(boxes=kw["boxes"][:1]), "boxes", "(2, 6)"),
    (lambda kw: kw.update(color=kw["color"][:, :-1]), "color", "shape"),
    (lambda kw: kw.update(instance_classes=np.array([CHAIR, 1], np.int32)), "instance_classes", "thing"),
    (lambda kw: kw.update(intrinsics=None), "intrinsics", "None"),
    (lambda kw: kw.update(point_offsets=np.array([0, 4, 10], np.int64)), "point_offsets", "(4,)"),
    (lambda kw: kw.update(mask_offsets=kw["mask_offsets"] + np.array([12, 0, 0], np.int32)),
     "complete_crops[0]", "grid"),
    (lambda kw: kw.update(mask_offsets=kw["mask_offsets"] + np.array([2, 0, 0], np.int32)),
     "complete_crops[0]", "boxes[0]"),
    (lambda kw: kw["visible_crops"].__setitem__(0, np.ones((5, 4, 4), bool)), "visible_crops[0]", "shape"),
])
def test_validation_names_the_field(change, field, words):
    scan = make_scan()
    kw = {k: getattr(scan, k) for k in Scan.__dataclass_fields__}
    kw["complete_crops"], kw["visible_crops"] = list(scan.complete_crops), list(scan.visible_crops)
    change(kw)
    with pytest.raises(ValueError) as err:
        Scan(**kw)
    assert str(err.value).startswith(field) and words in str(err.value)


def test_visible_outside_complete_is_rejected():
    scan = make_scan()
    vis = [v.copy() for v in scan.visible_crops]
    comp = [c.copy() for c in scan.complete_crops]
    comp[1][0, 0, 0] = False  # table's corner voxel is visible but no longer complete
    with pytest.raises(ValueError, match=r"^visible_crops\[1\].*subset"):
        Scan(scan.name, scan.grid, scan.tsdf, scan.weight, scan.semantic, scan.instance,
             scan.instance_classes, scan.boxes, scan.mask_offsets, comp, vis)
    full_vis = [scan.visible_mask(0), scan.visible_mask(1) | scan.complete_mask(0)]
    with pytest.raises(ValueError, match=r"^visible_masks\[1\]"):
        Scan.from_full_masks(scan.name, scan.grid, scan.tsdf, scan.weight, scan.semantic, scan.instance,
                             scan.instance_classes, scan.boxes, [scan.complete_mask(0), scan.complete_mask(1)],
                             full_vis)


def test_instance_label_must_agree_with_semantic():
    scan = make_scan()
    semantic = scan.semantic.copy()
    semantic[scan.instance == 1] = TABLE
    with pytest.raises(ValueError, match="^semantic"):
        Scan(scan.name, scan.grid, scan.tsdf, scan.weight, semantic, scan.instance, scan.instance_classes,
             scan.boxes, scan.mask_offsets, scan.complete_crops, scan.visible_crops)


# --- files --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("frames", [True, False])
def test_round_trip_is_exact(tmp_path, frames):
    scan = make_scan(frames=frames)
    path = save_scan(scan, tmp_path / "toy.npz")
    assert_same(load_scan(path), scan)
    assert_same(load_scan(path, verify=False), scan)
    side = json.loads(sidecar_path(path).read_text())
    assert side["schema_version"] == SCAN_SCHEMA_VERSION and side["npz_sha256"] == sha256_file(path)
    assert side["counts"]["instances"] == 2 and side["instances_per_class"]["chair"] == 1
    assert side["grid"]["shape"] == list(SHAPE) and side["meta"]["seed"] == 7


def test_same_scan_same_bytes(tmp_path):
    a = save_scan(make_scan(), tmp_path / "a.npz")
    b = save_scan(make_scan(), tmp_path / "b.npz")
    assert sha256_file(a) == sha256_file(b)
    assert json.loads(sidecar_path(a).read_text())["npz_sha256"] == sha256_file(b)


def test_missing_file_and_sidecar(tmp_path):
    with pytest.raises(ScanFormatError, match="nope.npz.*not found.*make-data"):
        load_scan(tmp_path / "nope.npz")
    path = save_scan(make_scan(), tmp_path / "toy.npz")
    sidecar_path(path).unlink()
    with pytest.raises(ScanFormatError, match=r"toy\.json is missing"):
        load_scan(path)
    assert load_scan(path, verify=False).num_instances == 2


@pytest.mark.parametrize("verify", [True, False])
def test_corrupted_and_truncated_npz(tmp_path, verify):
    path = save_scan(make_scan(), tmp_path / "toy.npz")
    good = path.read_bytes()
    data = bytearray(good)
    for i in range(len(data) // 3, len(data) // 3 + 16):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ScanFormatError, match="toy.npz"):
        load_scan(path, verify=verify)
    path.write_bytes(good[: len(good) // 2])
    with pytest.raises(ScanFormatError, match="toy.npz"):
        load_scan(path, verify=verify)
    path.write_bytes(b"")
    with pytest.raises(ScanFormatError, match="toy.npz"):
        load_scan(path, verify=verify)


def test_checksum_mismatch(tmp_path):
    path = save_scan(make_scan(), tmp_path / "toy.npz")
    rewrite_npz(path, lambda a: a["tsdf"].__setitem__((0, 0, 0), 0.25))  # still a valid npz
    with pytest.raises(ScanFormatError, match="toy.npz.*SHA-256"):
        load_scan(path)
    assert load_scan(path, verify=False).tsdf[0, 0, 0] == np.float32(0.25)


def test_missing_key_and_wrong_dtype(tmp_path):
    path = save_scan(make_scan(), tmp_path / "toy.npz")
    rewrite_npz(path, lambda a: a.pop("weight"))
    with pytest.raises(ScanFormatError, match=r"toy\.npz.*missing key.*weight"):
        load_scan(path, verify=False)
    save_scan(make_scan(), path)
    rewrite_npz(path, lambda a: a.__setitem__("semantic", a["semantic"].astype(np.int32)))
    with pytest.raises(ScanFormatError, match=r"toy\.npz.*semantic.*uint8.*int32"):
        load_scan(path, verify=False)
    save_scan(make_scan(), path)
    rewrite_npz(path, lambda a: a.__setitem__("tsdf", a["tsdf"][:, :, :4].copy()))
    with pytest.raises(ScanFormatError, match=r"toy\.npz.*tsdf.*shape"):
        load_scan(path, verify=False)
    save_scan(make_scan(), path)
    rewrite_npz(path, lambda a: a.pop("points"))  # optional key, but the header lists it
    with pytest.raises(ScanFormatError, match=r"toy\.npz.*header lists"):
        load_scan(path, verify=False)


@pytest.mark.parametrize("K, words", [
    (np.zeros((3, 3)), "fx=0.0, fy=0.0"),
    (np.array([[5.0, 0, 2.5], [0, -5.0, 3.0], [0, 0, 1]]), "fy=-5.0"),
    (np.array([[5.0, 0, 2.5], [0, 5.0, 3.0], [0, 0, 0]]), "[0.0, 0.0, 0.0]"),
    (np.array([[5.0, 0, 2.5], [0, 5.0, 3.0], [0, 0, np.nan]]), "NaN"),
])
def test_file_with_invalid_intrinsics_is_refused_naming_the_field(tmp_path, K, words):
    path = save_scan(make_scan(), tmp_path / "toy.npz")
    rewrite_npz(path, lambda a: a.__setitem__("intrinsics", K))
    with pytest.raises(ScanFormatError, match=r"toy\.npz.*intrinsics") as err:
        load_scan(path, verify=False)
    assert words in str(err.value) and "fx" in str(err.value)  # the value seen and what a pinhole K holds
    scan = make_scan()
    with pytest.raises(ValueError, match="^intrinsics") as err:
        Scan(**{**{k: getattr(scan, k) for k in Scan.__dataclass_fields__}, "intrinsics": K})
    assert words in str(err.value)


@pytest.mark.parametrize("version, words", [(0, "older"), (SCAN_SCHEMA_VERSION + 1, "newer"), ("x", "integer")])
def test_other_schema_version(tmp_path, version, words):
    path = save_scan(make_scan(), tmp_path / "toy.npz")
    side = json.loads(sidecar_path(path).read_text())
    side["schema_version"] = version
    sidecar_path(path).write_text(json.dumps(side))
    with pytest.raises(ScanFormatError, match=rf"toy\.json.*{words}.*make-data"):
        load_scan(path)
    assert not is_valid_scan(path)


def test_interrupted_save_keeps_the_old_scan(tmp_path, monkeypatch):
    path = save_scan(make_scan(), tmp_path / "toy.npz")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    changed = make_scan()
    changed.tsdf[0, 0, 0] += 1.0

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        save_scan(changed, path)
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no temp files, old pair intact
    assert is_valid_scan(path)
    assert_same(load_scan(path), make_scan())


def test_is_valid_scan(tmp_path):
    path = tmp_path / "toy.npz"
    assert not is_valid_scan(path)
    save_scan(make_scan(), path)
    assert is_valid_scan(path)
    sidecar_path(path).unlink()
    assert not is_valid_scan(path)  # npz written, sidecar not yet: redo
    save_scan(make_scan(), path)
    path.write_bytes(path.read_bytes()[:-10])
    assert not is_valid_scan(path)
    save_scan(make_scan(), path)
    sidecar_path(path).write_text("{not json")
    assert not is_valid_scan(path)


def test_save_rejects_bad_path_and_invalid_scan(tmp_path):
    with pytest.raises(ValueError, match="npz"):
        save_scan(make_scan(), tmp_path / "toy.bin")
    scan = make_scan()
    scan.weight = scan.weight.astype(np.float64)  # modified after construction
    with pytest.raises(ValueError, match="^weight"):
        save_scan(scan, tmp_path / "toy.npz")
    assert not (tmp_path / "toy.npz").exists()


def test_npz_is_a_plain_zip_of_npy(tmp_path):
    path = save_scan(make_scan(), tmp_path / "toy.npz")
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
    assert {"tsdf.npy", "header.npy", "complete_bits.npy", "mask_shapes.npy"} <= names


# --- crops ----------------------------------------------------------------------------------------------
def test_crop_keeps_instances_by_the_half_rule():
    scan = make_scan()
    # x in [0, 11): the chair (x 2..6) lies fully inside; the table (x 9..15) keeps 2/6 < 50%: dropped
    start, stop = (0, 1, 0), (11, 12, 8)
    small = scan.crop(start, stop)
    sl = tuple(slice(a, b) for a, b in zip(start, stop))
    assert small.grid == scan.grid.crop(start, stop)
    for key in ("tsdf", "weight", "semantic"):
        assert np.array_equal(getattr(small, key), getattr(scan, key)[sl]), key
    assert small.num_instances == 1 and small.instance_classes.tolist() == [CHAIR]
    assert np.array_equal(small.boxes[0], scan.boxes[0])  # amodal box unchanged
    assert np.array_equal(small.complete_mask(0), scan.complete_mask(0)[sl])
    assert np.array_equal(small.instance, np.where(scan.instance[sl] == 1, 1, 0).astype(np.int16))
    assert (small.semantic[scan.instance[sl] == 2] == TABLE).all()  # dropped object keeps its class
    assert small.depth is scan.depth and small.meta["crop"] == {"start": [0, 1, 0], "stop": [11, 12, 8],
                                                                "min_fraction": 0.5}
    assert "crop" not in scan.meta

    # x in [6, 16): the chair is gone; the table keeps all of it and is renumbered to 1
    small = scan.crop((6, 0, 0), (16, 12, 8))
    assert small.instance_classes.tolist() == [TABLE] and small.instance.max() == 1
    np.testing.assert_allclose(small.completeness, [0.5])
    assert np.array_equal(small.complete_mask(0), scan.complete_mask(1)[6:16])


def test_crop_at_exactly_half_and_partial_masks():
    scan = make_scan()
    # x in [0, 12): the table's x 9..12 is 3/6 of it: kept at 0.5, dropped at 0.6
    kept = scan.crop((0, 0, 0), (12, 12, 8))
    assert kept.instance_classes.tolist() == [CHAIR, TABLE]
    assert np.array_equal(kept.complete_mask(1), scan.complete_mask(1)[:12])
    assert np.array_equal(kept.visible_mask(1), scan.visible_mask(1)[:12])
    np.testing.assert_allclose(kept.completeness, [1.0, 1.0])  # the hidden half lies outside the crop
    assert scan.crop((0, 0, 0), (12, 12, 8), min_fraction=0.6).num_instances == 1
    with pytest.raises(ValueError, match="min_fraction"):
        scan.crop((0, 0, 0), (12, 12, 8), min_fraction=0.0)
    with pytest.raises(ValueError):
        scan.crop((0, 0, 0), (17, 12, 8))


def test_cropped_scan_round_trips(tmp_path):
    small = make_scan().crop((1, 1, 0), (13, 11, 6))
    assert_same(load_scan(save_scan(small, tmp_path / "crop.npz")), small)
