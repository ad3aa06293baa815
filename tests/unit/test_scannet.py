"""ScanNet readers, on small files that the tests write themselves (no download)."""

import json
import struct
import tracemalloc
import zlib

import numpy as np
import pytest

from priors3d.classes import class_by_name
from priors3d.data.scannet import (
    ScanNetFormatError,
    instance_labels,
    iter_sens_frames,
    read_aggregation,
    read_label_map,
    read_mesh,
    read_segments,
    read_sens,
    read_sens_header,
    scannet_class_id,
    write_sens,
)

H, W = 12, 16  # colour
HD, WD = 6, 8  # depth
N = 5
NAME = "StructureSensor"
# byte offsets of header fields for NAME (version 4, uint64 length, name, 4 x 64-byte matrices, ...)
OFF_NAME_LEN = 4
OFF_COMP = 12 + len(NAME) + 256
OFF_SIZES = OFF_COMP + 8
OFF_SHIFT = OFF_SIZES + 16
OFF_NFRAMES = OFF_SHIFT + 4
HEADER_BYTES = OFF_NFRAMES + 8


def _id(i):
    return class_by_name(i).id


def _rotz(a, t):
    T = np.eye(4)
    c, s = np.cos(a), np.sin(a)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


@pytest.fixture
def sens(tmp_path):
    rng = np.random.default_rng(0)
    # smooth colour images (JPEG-friendly) that differ per frame
    yy, xx = np.mgrid[0:H, 0:W]
    color = np.stack([np.stack([xx * 10 + 20 * i, yy * 15, np.full_like(xx, 40 * i)], -1)
                      for i in range(N)]).astype(np.uint8)
    depth = rng.integers(0, 5000, size=(N, HD, WD)).astype(np.uint16)
    depth[:, 0, 0] = 0
    poses = np.stack([_rotz(0.3 * i, [0.1 * i, -0.2, 1.5]) for i in range(N)])
    poses[3] = -np.inf  # lost tracking, as ScanNet stores it
    Kc = np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]])
    Kd = np.array([[10.0, 0, 3.5], [0, 10.5, 2.5], [0, 0, 1]])
    ext = _rotz(0.1, [0.02, 0, 0])
    path = write_sens(tmp_path / "scene.sens", color, depth, poses, Kc, Kd, sensor_name=NAME,
                      extrinsic_depth=ext, timestamps_color=np.arange(N) * 1000 + 7,
                      timestamps_depth=np.arange(N) * 1000 + 9)
    return dict(path=path, color=color, depth=depth, poses=poses, Kc=Kc, Kd=Kd, ext=ext)


def test_sens_round_trip(sens):
    d = read_sens(sens["path"])
    assert (d.version, d.sensor_name, d.num_frames) == (4, NAME, N)
    assert (d.color_width, d.color_height, d.depth_width, d.depth_height) == (W, H, WD, HD)
    assert (d.color_compression_name, d.depth_compression_name, d.depth_shift) == ("jpeg", "zlib_ushort", 1000.0)
    np.testing.assert_allclose(d.K_color, sens["Kc"], rtol=1e-6)
    np.testing.assert_allclose(d.K_depth, sens["Kd"], rtol=1e-6)
    assert d.intrinsic_color.shape == (4, 4) and d.intrinsic_color[3, 3] == 1
    np.testing.assert_allclose(d.extrinsic_depth, sens["ext"], atol=1e-6)
    np.testing.assert_array_equal(d.extrinsic_color, np.eye(4))
    assert d.cam_to_world.shape == (N, 4, 4) and d.cam_to_world.dtype == np.float64
    np.testing.assert_array_equal(d.valid, [True, True, True, False, True])
    ok = d.valid
    np.testing.assert_allclose(d.cam_to_world[ok], sens["poses"][ok], atol=1e-6)
    assert np.isneginf(d.cam_to_world[3]).all()
    np.testing.assert_array_equal(d.timestamps_color, np.arange(N) * 1000 + 7)
    np.testing.assert_array_equal(d.timestamps_depth, np.arange(N) * 1000 + 9)
    assert d.color.shape == (N, H, W, 3) and d.color.dtype == np.uint8
    err = np.abs(d.color.astype(int) - sens["color"].astype(int))
    assert err.mean() < 4 and err.max() < 40  # lossy JPEG
    assert d.depth.shape == (N, HD, WD) and d.depth.dtype == np.float32
    np.testing.assert_array_equal(d.depth, sens["depth"].astype(np.float32) / np.float32(1000))
    np.testing.assert_array_equal(np.rint(d.depth * 1000).astype(np.uint16), sens["depth"])  # exact


def test_sens_raw_colour_is_exact_and_float_depth_is_quantised(tmp_path, sens):
    color = sens["color"][:2]
    depth_m = np.array([[[0.5, np.nan], [-1, 2.0004]]] * 2, dtype=np.float32)
    p = write_sens(tmp_path / "raw.sens", color, depth_m, sens["poses"][:2], sens["Kc"], sens["Kd"],
                   color_compression="raw")
    d = read_sens(p)
    np.testing.assert_array_equal(d.color, color)
    np.testing.assert_array_equal(d.depth[0], np.array([[500, 0], [0, 2000]], np.float32) / np.float32(1000))


def test_sens_frame_skip_and_max_frames(sens):
    d = read_sens(sens["path"], frame_skip=2)
    np.testing.assert_array_equal(d.frame_indices, [0, 2, 4])
    np.testing.assert_array_equal(d.depth, sens["depth"][[0, 2, 4]].astype(np.float32) / np.float32(1000))
    d = read_sens(sens["path"], frame_skip=2, max_frames=2)
    np.testing.assert_array_equal(d.frame_indices, [0, 2])
    d = read_sens(sens["path"], max_frames=0)
    assert d.color.shape == (0, H, W, 3) and d.depth.shape == (0, HD, WD) and d.num_frames == N
    frames = list(iter_sens_frames(sens["path"], frame_skip=3))
    assert [f.index for f in frames] == [0, 3] and [f.valid for f in frames] == [True, False]
    assert read_sens_header(sens["path"]).num_frames == N
    for bad in (dict(frame_skip=0), dict(frame_skip=1.5), dict(max_frames=-1)):
        with pytest.raises(ValueError):
            read_sens(sens["path"], **bad)


def _patched(tmp_path, src, offset, fmt, value, name="bad.sens"):
    data = bytearray(src.read_bytes())
    struct.pack_into(fmt, data, offset, value)
    p = tmp_path / name
    p.write_bytes(bytes(data))
    return p


@pytest.mark.parametrize(
    "offset, fmt, value, field",
    [
        (0, "<I", 3, "version"),
        (OFF_NAME_LEN, "<Q", 2**62, "sensor_name length"),
        (OFF_COMP, "<i", 7, "color_compression_type"),
        (OFF_COMP, "<i", -1, "color_compression_type"),
        (OFF_COMP + 4, "<i", 2, "depth_compression_type"),  # occi: known but unsupported
        (OFF_SIZES, "<I", 2**31, "color_width"),
        (OFF_SIZES + 12, "<I", 0, "depth_height"),
        (OFF_SIZES, "<I", 16000, "color_width*color_height"),  # each side ok, product too large
        (OFF_SHIFT, "<f", 0.0, "depth_shift"),
        (OFF_NFRAMES, "<Q", 2**60, "num_frames"),
    ],
)
def test_malformed_header_raises_naming_field(tmp_path, sens, offset, fmt, value, field):
    if field == "color_width*color_height":
        data = bytearray(sens["path"].read_bytes())
        struct.pack_into("<II", data, OFF_SIZES, 16000, 16000)
        p = tmp_path / "bad.sens"
        p.write_bytes(bytes(data))
    else:
        p = _patched(tmp_path, sens["path"], offset, fmt, value)
    tracemalloc.start()
    try:
        with pytest.raises(ScanNetFormatError, match=f"field {field.replace('*', '[*]')}=") as e:
            read_sens(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(p) in str(e.value)
    assert peak < 20 * 2**20  # never allocated anything near the absurd sizes
    assert isinstance(e.value, ValueError)


def test_truncated_and_corrupt_frames(tmp_path, sens):
    data = sens["path"].read_bytes()
    p = tmp_path / "cut.sens"
    p.write_bytes(data[: len(data) - 200])  # cuts into the last frame
    with pytest.raises(ScanNetFormatError, match=r"frame\[4\]") as e:
        read_sens(p)
    assert str(p) in str(e.value)
    assert len(read_sens(p, max_frames=4).frame_indices) == 4  # earlier frames still readable
    p.write_bytes(data[: HEADER_BYTES - 3])
    with pytest.raises(ScanNetFormatError, match="truncated"):
        read_sens(p)
    # a huge per-frame byte count in frame 0 (colour size at header + 64 + 16 bytes)
    p = _patched(tmp_path, sens["path"], HEADER_BYTES + 64 + 16, "<Q", 2**40, "huge.sens")
    with pytest.raises(ScanNetFormatError, match=r"frame\[0\]\.color_size_bytes="):
        read_sens(p)
    # a corrupt zlib stream in frame 0: flip the bytes of the depth payload
    c_len, d_len = struct.unpack_from("<QQ", data, HEADER_BYTES + 64 + 16)
    start = HEADER_BYTES + 96 + c_len
    bad = bytearray(data)
    bad[start:start + d_len] = bytes(d_len)
    p.write_bytes(bytes(bad))
    with pytest.raises(ScanNetFormatError, match=r"frame\[0\]\.depth="):
        read_sens(p)


def test_depth_that_inflates_too_much_is_rejected(tmp_path, sens):
    # a zlib bomb: far more than HD*WD*2 bytes once inflated; rejected without inflating it all
    data = sens["path"].read_bytes()
    c_len, d_len = struct.unpack_from("<QQ", data, HEADER_BYTES + 64 + 16)
    bomb = zlib.compress(bytes(50_000_000))
    start = HEADER_BYTES + 96 + c_len
    new = bytearray(data[:start] + bomb + data[start + d_len:])
    struct.pack_into("<Q", new, HEADER_BYTES + 64 + 24, len(bomb))
    p = tmp_path / "bomb.sens"
    p.write_bytes(bytes(new))
    with pytest.raises(ScanNetFormatError, match=r"frame\[0\]\.depth=.*inflate"):
        read_sens(p)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_sens(tmp_path / "nope.sens")


# ---------------------------------------------------------------------------------------------------


VERTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5]], dtype=np.float32)
COLS = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [10, 20, 30, 255]], dtype=np.uint8)
FACES = np.array([[0, 1, 2], [1, 3, 2]])


def test_read_mesh_ascii_ply(tmp_path):
    lines = ["ply", "format ascii 1.0", f"element vertex {len(VERTS)}", "property float x", "property float y",
             "property float z", "property uchar red", "property uchar green", "property uchar blue",
             "property uchar alpha", f"element face {len(FACES)}", "property list uchar int vertex_indices",
             "end_header"]
    lines += [" ".join(map(str, [*v, *c])) for v, c in zip(VERTS.tolist(), COLS.tolist())]
    lines += ["3 " + " ".join(map(str, f)) for f in FACES.tolist()]
    p = tmp_path / "m.ply"
    p.write_text("\n".join(lines) + "\n")
    mesh = read_mesh(p)
    np.testing.assert_allclose(mesh.vertices, VERTS)
    np.testing.assert_array_equal(mesh.visual.vertex_colors, COLS)
    np.testing.assert_array_equal(mesh.faces, FACES)


def test_read_mesh_binary_ply_like_scannet(tmp_path):
    # the layout of ScanNet's *_vh_clean_2.ply: binary little endian, float xyz + uchar rgba
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(VERTS)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
              f"element face {len(FACES)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    body = b"".join(struct.pack("<3f4B", *v, *c) for v, c in zip(VERTS.tolist(), COLS.tolist()))
    body += b"".join(struct.pack("<B3i", 3, *f) for f in FACES.tolist())
    p = tmp_path / "scene_vh_clean_2.ply"
    p.write_bytes(header + body)
    mesh = read_mesh(p)
    np.testing.assert_allclose(mesh.vertices, VERTS)
    np.testing.assert_array_equal(mesh.visual.vertex_colors, COLS)
    np.testing.assert_array_equal(mesh.faces, FACES)


def test_read_mesh_errors(tmp_path):
    p = tmp_path / "nocol.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                 "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(ScanNetFormatError, match="colour") as e:
        read_mesh(p)
    assert str(p) in str(e.value)
    assert len(read_mesh(p, require_colors=False).vertices) == 3
    with pytest.raises(FileNotFoundError):
        read_mesh(tmp_path / "none.ply")


# ---------------------------------------------------------------------------------------------------

LABELS_TSV = (
    "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\n"
    "1\twall\twall\t100\t1\t12\twall\twall\n"
    "2\tchair\tchair\t50\t5\t4\tchair\tchair\n"
    "3\tfloor\tfloor\t40\t2\t5\tfloor\tfloor\n"
    "4\ttrash can\ttrash can\t30\t39\t6\tgarbage bin\totherfurniture\n"
    "5\tdesk\tdesk\t20\t14\t10\tdesk\tdesk\n"
    "6\tbed\tbed\t10\t4\t1\tbed\tbed\n"
    "7\tmonitor\tmonitor\t9\t40\t7\tmonitor\totherprop\n"
    "8\tunlabelled thing\tthing\t1\t\t\t\t\n"
)


def _write(tmp_path, name, obj):
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


def test_labels_segments_aggregation_to_our_classes(tmp_path):
    tsv = _write(tmp_path, "scannetv2-labels.combined.tsv", LABELS_TSV)
    lm = read_label_map(tsv)
    assert lm["chair"] == 5 and lm["trash can"] == 39 and "unlabelled thing" not in lm
    assert read_label_map(tsv, value="nyu40class")["desk"] == "desk"
    assert read_label_map(tsv, key="category", value="eigen13id")["trash can"] == 6

    #            v0 v1 v2 v3  v4  v5 v6 v7 v8 v9 v10
    seg = [7, 7, 3, 3, 11, 20, 20, 5, 9, 8, 42]
    segs = _write(tmp_path, "scene_vh_clean_2.0.010000.segs.json",
                  {"params": {"kThresh": "0.0001"}, "sceneId": "scene0000_00", "segIndices": seg})
    groups = [
        {"id": 0, "objectId": 0, "label": "wall", "segments": [7]},
        {"id": 1, "objectId": 1, "label": "chair", "segments": [3, 11]},
        {"id": 2, "objectId": 2, "label": "trash can", "segments": [20]},
        {"id": 3, "objectId": 3, "label": "desk", "segments": [5, 999]},  # 999: no such segment
        {"id": 4, "objectId": 4, "label": "bed", "segments": [9]},  # NYU40 bed: not our class
        {"id": 5, "objectId": 5, "label": "mystery", "segments": [8]},  # not in the label map
        {"id": 6, "objectId": 6, "label": "floor", "segments": []},
    ]
    agg = _write(tmp_path, "scene.aggregation.json", {"sceneId": "scene0000_00", "segGroups": groups})
    seg_ids = read_segments(segs, num_vertices=len(seg))
    assert seg_ids.dtype == np.int64 and seg_ids.tolist() == seg
    objs = read_aggregation(agg)
    assert [o.object_id for o in objs] == list(range(7)) and objs[1].segments.tolist() == [3, 11]
    sem, inst = instance_labels(seg_ids, objs, lm)
    assert sem.dtype == inst.dtype == np.int64
    v, c, t, tb = _id("void"), _id("chair"), _id("table"), _id("trashbin")
    np.testing.assert_array_equal(sem, [_id("wall"), _id("wall"), c, c, c, tb, tb, t, v, v, v])
    np.testing.assert_array_equal(inst, [0, 0, 2, 2, 2, 3, 3, 4, 0, 0, 0])


def test_class_rule():
    assert scannet_class_id("cabinet", 3) == _id("cabinet")
    assert scannet_class_id("sofa", 6) == _id("sofa")
    assert scannet_class_id("table", 7) == _id("table")
    assert scannet_class_id("bookshelf", 10) == _id("bookshelf")
    assert scannet_class_id("tv", 25) == _id("display")
    assert scannet_class_id("computer monitor", 40) == _id("display")
    assert scannet_class_id("bathtub", 36) == _id("bathtub")
    assert scannet_class_id(" Trash Can ", None) == _id("trashbin")
    assert scannet_class_id("box", 29) == _id("void")
    assert scannet_class_id(None, None) == _id("void")


@pytest.mark.parametrize(
    "name, content, match",
    [
        ("a.segs.json", {"sceneId": "x"}, "segIndices"),
        ("b.segs.json", {"segIndices": [1, "a"]}, "segIndices"),
        ("c.segs.json", {"segIndices": [1, -2]}, "segIndices"),
        ("d.segs.json", "{not json", "not valid JSON"),
        ("e.aggregation.json", {"sceneId": "x"}, "segGroups"),
        ("f.aggregation.json", {"segGroups": [{"objectId": 0, "segments": [1]}]}, "label"),
        ("g.aggregation.json", {"segGroups": [{"objectId": 0, "label": "a", "segments": 5}]}, "segments"),
        ("h.aggregation.json", {"segGroups": [{"objectId": 0, "label": "a", "segments": []}] * 2}, "repeated"),
        ("i.aggregation.json", {"segGroups": [{"objectId": "0", "label": "a", "segments": []}]}, "objectId"),
    ],
)
def test_bad_json_names_file_and_key(tmp_path, name, content, match):
    p = _write(tmp_path, name, content)
    reader = read_segments if name.endswith("segs.json") else read_aggregation
    with pytest.raises(ScanNetFormatError, match=match) as e:
        reader(p)
    assert str(p) in str(e.value)


def test_bad_label_map_and_lengths(tmp_path):
    p = _write(tmp_path, "l.tsv", "id\tcategory\n1\tchair\n")
    with pytest.raises(ScanNetFormatError, match="raw_category") as e:
        read_label_map(p)
    assert str(p) in str(e.value)
    p = _write(tmp_path, "dup.tsv", "raw_category\tnyu40id\nchair\t5\nchair\t6\n")
    with pytest.raises(ScanNetFormatError, match="conflicts"):
        read_label_map(p)
    segs = _write(tmp_path, "s.segs.json", {"segIndices": [0, 1, 2]})
    with pytest.raises(ScanNetFormatError, match="length"):
        read_segments(segs, num_vertices=4)
    with pytest.raises(ValueError, match="seg_ids"):
        instance_labels(np.zeros((2, 2), np.int64), [], {})


# ----------------------------------------------------------------------------------------------------
# scan_from_scannet on a tiny fake scene: a floor and two boxes (a chair and a table)
# ----------------------------------------------------------------------------------------------------

SCENE = "scene0999_00"
# the chair's faces lie off the voxel grid (the grid's faces are multiples of 0.1 m), the table's on it
CHAIR_BOX = np.array([0.83, 1.23, 0.0, 1.36, 1.74, 0.83])
TABLE_BOX = np.array([1.8, 1.1, 0.0, 2.7, 1.8, 0.7])
FAKE_VOXEL = 0.1
INVALID_FRAME = 2  # its pose is -inf (lost tracking)
FAKE_FRAMES = 6
LABELS = ("id\traw_category\tcategory\tcount\tnyu40id\tnyu40class\n"
          "1\tchair\tchair\t10\t5\tchair\n2\ttable\ttable\t10\t7\ttable\n3\tfloor\tfloor\t10\t2\tfloor\n")
INFO = "colorHeight = 72\ncolorWidth = 96\nsceneType = Office\n"  # no axisAlignment, as in scans_test
# the rotated scene stores everything in ALIGNMENT^-1 of the true room, and names ALIGNMENT in <scene>.txt
ALIGNMENT = _rotz(np.radians(30.0), [1.4, -0.6, 0.0])


def _box_mesh(b, subdivisions=4):
    import trimesh

    m = trimesh.creation.box(extents=b[3:] - b[:3])
    m.apply_translation((b[3:] + b[:3]) / 2)
    for _ in range(subdivisions):  # dense vertices, as ScanNet's meshes have
        m = m.subdivide()
    return m


def _floor_mesh(size=3.0, step=0.1):
    import trimesh

    n = int(round(size / step)) + 1
    xs = np.linspace(0, size, n)
    xx, yy = np.meshgrid(xs, xs, indexing="ij")
    verts = np.stack([xx.ravel(), yy.ravel(), np.zeros(n * n)], 1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + n, i.ravel() + n + 1, i.ravel() + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return trimesh.Trimesh(verts, faces, process=False)


def _write_scene(scene_dir, room, transform=None, annotated=True, info=INFO):
    """Write a scene folder of ``room`` (from :func:`_fake_room`), everything moved by ``transform``
    (4x4, as a scene that is not axis-aligned stores it); without annotation files when not ``annotated``."""
    scene_dir.mkdir(parents=True)
    T = np.eye(4) if transform is None else transform
    mesh = room["mesh"].copy()
    mesh.apply_transform(T)
    mesh.export(scene_dir / f"{SCENE}_vh_clean_2.ply", file_type="ply")
    poses = np.einsum("ij,njk->nik", T, room["poses"])  # -inf stays non-finite
    poses[INVALID_FRAME] = -np.inf
    write_sens(scene_dir / f"{SCENE}.sens", room["color"], room["depth"], poses, room["Kc"], room["Kd"])
    if info is not None:
        (scene_dir / f"{SCENE}.txt").write_text(info)
    if annotated:
        (scene_dir / f"{SCENE}_vh_clean_2.0.010000.segs.json").write_text(
            json.dumps({"sceneId": SCENE, "segIndices": room["seg"].tolist()}))
        groups = [{"objectId": 0, "label": "table", "segments": [37]},
                  {"objectId": 1, "label": "floor", "segments": [11]},
                  {"objectId": 2, "label": "chair", "segments": [205]}]
        (scene_dir / f"{SCENE}.aggregation.json").write_text(json.dumps({"sceneId": SCENE, "segGroups": groups}))
    return scene_dir


@pytest.fixture(scope="module")
def fake_room():
    import trimesh
    from priors3d.geometry import look_at
    from priors3d.synth.scanner import MeshScene, kinect_intrinsics

    parts = [_floor_mesh(), _box_mesh(CHAIR_BOX), _box_mesh(TABLE_BOX)]
    mesh = trimesh.util.concatenate(parts)
    counts = [len(p.vertices) for p in parts]
    rgb = np.concatenate([np.tile(c, (n, 1)) for c, n in zip([[120, 120, 120, 255], [200, 40, 40, 255],
                                                               [40, 40, 200, 255]], counts)]).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=rgb)
    seg = np.concatenate([np.full(n, s) for s, n in zip([11, 205, 37], counts)])
    # frames: depth 64 x 48 (the Kinect focal length), colour 96 x 72 with another principal point
    wd, hd, wc, hc = 64, 48, 96, 72
    Kd = kinect_intrinsics(wd, hd)
    Kc = kinect_intrinsics(wc, hc)
    Kc[0, 2] += 1.0
    target = np.array([1.75, 1.45, 0.35])
    poses, depth, color = [], [], []
    scene = MeshScene(mesh)
    for a in np.linspace(-2.0, 2.0, FAKE_FRAMES):  # an arc in front of the boxes
        eye = target + np.array([2.2 * np.sin(a) * 0.6, -2.2 * np.cos(a * 0.5), 1.2])
        T = look_at(eye, target)
        poses.append(T)
        depth.append(scene.render(Kd, T, wd, hd)["depth"])
        color.append(scene.render(Kc, T, wc, hc)["color"])
    raw_depth = np.rint(np.stack(depth) * 1000).astype(np.uint16)  # millimetres, as ScanNet
    return dict(mesh=mesh, seg=seg, poses=np.stack(poses), depth=raw_depth, color=np.stack(color), Kc=Kc, Kd=Kd)


@pytest.fixture(scope="module")
def fake_scene(tmp_path_factory, fake_room):
    # ScanNet's download layout: <root>/scans/<scene>/..., the label map in <root>
    root = tmp_path_factory.mktemp("scannet")
    scene_dir = _write_scene(root / "scans" / SCENE, fake_room)
    (root / "scannetv2-labels.combined.tsv").write_text(LABELS)
    poses = fake_room["poses"].copy()
    poses[INVALID_FRAME] = -np.inf
    return dict(dir=scene_dir, root=root, Kd=fake_room["Kd"], poses=poses)


@pytest.fixture(scope="module")
def fake_scan(fake_scene):
    from priors3d.data.scannet import scan_from_scannet

    return scan_from_scannet(fake_scene["dir"], voxel_size=FAKE_VOXEL, frame_skip=1)


def test_scan_from_scannet_instances_and_boxes(fake_scan):
    scan = fake_scan.validate()
    assert scan.name == SCENE and scan.meta["source"] == "scannet" and scan.meta["scene"] == SCENE
    assert scan.meta["annotated"] is True and scan.meta["files"]["info"] == f"{SCENE}.txt"
    # instances renumbered 1..M in objectId order (table is object 0, chair object 2; the floor has none)
    assert scan.instance_classes.tolist() == [_id("table"), _id("chair")]
    assert scan.meta["source_object_ids"] == [0, 2] and scan.meta["source_labels"] == ["table", "chair"]
    assert set(np.unique(scan.instance).tolist()) == {0, 1, 2}
    vs = scan.grid.voxel_size
    for i, true_box in enumerate([TABLE_BOX, CHAIR_BOX]):
        np.testing.assert_allclose(scan.boxes[i], true_box, atol=1e-6)  # the vertices' bounds
        visible, complete = scan.visible_mask(i), scan.complete_mask(i)
        np.testing.assert_array_equal(visible, complete)  # no complete geometry: completeness 1
        # the masks: the instance's voxels that touch its box (all of them where the box is on the grid)
        assert (complete <= (scan.instance == i + 1)).all()
        centres = scan.grid.index_centers(np.argwhere(complete))
        assert len(centres) > 10
        assert (centres >= scan.boxes[i, :3] - vs).all() and (centres <= scan.boxes[i, 3:] + vs).all()
    np.testing.assert_array_equal(scan.complete_mask(0), scan.instance == 1)  # the table, on the grid
    np.testing.assert_allclose(scan.completeness, 1.0)
    assert "1 by definition" in scan.meta["completeness"]


def test_scan_from_scannet_surface_labels(fake_scan):
    scan = fake_scan
    surface = (scan.weight > 0) & (np.abs(scan.tsdf) < 1)
    centres = scan.grid.centers()
    lo, hi = CHAIR_BOX[:3], CHAIR_BOX[3:]
    # voxels whose centre lies just outside a chair side face, well above the floor
    near_chair = (((centres >= lo - 0.5 * FAKE_VOXEL) & (centres <= hi + 0.5 * FAKE_VOXEL)).all(-1)
                  & (centres[..., 2] > 0.2) & surface)
    assert near_chair.sum() > 5
    assert (scan.semantic[near_chair] == _id("chair")).mean() > 0.9
    floor_far = surface & (centres[..., 2] < 0.1) & (np.linalg.norm(centres[..., :2] - [0.3, 0.3], axis=-1) < 0.25)
    if floor_far.any():
        assert (scan.semantic[floor_far] == _id("floor")).all()
    assert (scan.instance[scan.semantic == _id("floor")] == 0).all()
    # the table's faces lie exactly on voxel faces (x = 1.8 with the origin at -0.2): every table voxel
    # must still get its instance (float32 rounding of the box must not cut it off)
    table = scan.semantic == _id("table")
    assert table.sum() > 20 and (scan.instance[table] == 1).all()


def test_scan_from_scannet_off_grid_voxels_keep_their_instance(fake_scan):
    # bug: surface voxels whose centres lie 0.5-1 voxel past a face of an off-grid box kept the class
    # but got instance 0, because only the voxels touching the box were given the instance
    scan = fake_scan
    chair = scan.semantic == _id("chair")
    centres = scan.grid.centers()[chair]
    past = np.maximum(CHAIR_BOX[:3] - centres, centres - CHAIR_BOX[3:]).max(-1)  # metres beyond the box
    assert (past > 0.5 * FAKE_VOXEL).sum() > 5  # the case is there: voxels that do not touch the box
    assert (scan.instance[chair] == 2).all()  # every chair voxel carries the chair's instance
    thing = np.isin(scan.semantic, [_id("chair"), _id("table")])
    lut = np.concatenate([[0], scan.instance_classes])
    assert (scan.instance[thing] > 0).all() and (lut[scan.instance[thing]] == scan.semantic[thing]).all()


def test_label_map_is_found_in_the_download_root(fake_scene, tmp_path):
    import shutil

    from priors3d.data.scannet import scannet_scene_files

    # <root>/scans/<scene>: the label map sits two levels up
    assert scannet_scene_files(fake_scene["dir"]).label_map == fake_scene["root"] / "scannetv2-labels.combined.tsv"
    # nowhere above the scene: the error names every folder searched and the argument to pass
    scene_dir = tmp_path / "a" / "b" / SCENE
    shutil.copytree(fake_scene["dir"], scene_dir)
    with pytest.raises(ValueError, match="label_map_path") as e:
        scannet_scene_files(scene_dir)
    for folder in [scene_dir, *scene_dir.parents]:
        assert f"{folder}," in str(e.value) or f"{folder}." in str(e.value)
    (tmp_path / "scannetv2-labels.combined.tsv").write_text(LABELS)  # three levels up
    assert scannet_scene_files(scene_dir).label_map == tmp_path / "scannetv2-labels.combined.tsv"


def test_scene_without_annotations_loads_unlabelled(fake_room, fake_scan, tmp_path):
    from priors3d.data.scan import load_scan, save_scan
    from priors3d.data.scannet import scan_from_scannet, scannet_scene_files

    # a test scene: .sens, <scene>.txt and mesh only, and no label map anywhere above it
    scene_dir = _write_scene(tmp_path / "scans_test" / SCENE, fake_room, annotated=False)
    files = scannet_scene_files(scene_dir)
    assert not files.annotated and files.segments is files.aggregation is files.label_map is None
    scan = scan_from_scannet(scene_dir, voxel_size=FAKE_VOXEL, frame_skip=1)
    assert scan.meta["annotated"] is False and scan.meta["files"]["aggregation"] is None
    assert scan.num_instances == 0 and scan.boxes.shape == (0, 6)
    assert not scan.semantic.any() and not scan.instance.any()
    # the reconstruction and the frames are those of the annotated scene
    assert scan.grid == fake_scan.grid
    np.testing.assert_array_equal(scan.tsdf, fake_scan.tsdf)
    np.testing.assert_array_equal(scan.weight, fake_scan.weight)
    np.testing.assert_array_equal(scan.depth, fake_scan.depth)
    np.testing.assert_array_equal(scan.points, fake_scan.points)
    assert load_scan(save_scan(scan, tmp_path / "s.npz")).equals(scan)
    with pytest.raises(ScanNetFormatError, match="label map"):  # a given label map must still exist
        scannet_scene_files(scene_dir, label_map_path=tmp_path / "none.tsv")


def test_axis_alignment_gives_the_boxes_of_the_aligned_room(fake_room, fake_scan, tmp_path):
    from priors3d.data.scannet import scan_from_scannet

    # the room as a scan that is not axis-aligned stores it, with axisAlignment undoing the rotation
    info = INFO + "axisAlignment = " + " ".join(f"{v:.9f}" for v in ALIGNMENT.ravel()) + "\n"
    scene_dir = _write_scene(tmp_path / "scans" / SCENE, fake_room, transform=np.linalg.inv(ALIGNMENT), info=info)
    (tmp_path / "scannetv2-labels.combined.tsv").write_text(LABELS)
    aligned = scan_from_scannet(scene_dir, voxel_size=FAKE_VOXEL, frame_skip=1)
    assert aligned.instance_classes.tolist() == fake_scan.instance_classes.tolist()
    np.testing.assert_allclose(aligned.boxes, fake_scan.boxes, atol=1e-5)
    np.testing.assert_allclose(aligned.meta["axis_alignment"], ALIGNMENT, atol=1e-8)
    assert "axisAlignment" in aligned.meta["world_frame"] and aligned.meta["settings"]["axis_align"] is True
    # the poses are aligned too, so that the fused surface lies where the aligned mesh does
    np.testing.assert_allclose(aligned.poses, fake_scan.poses, atol=1e-5)
    for i in range(2):
        assert abs(int((aligned.instance == i + 1).sum()) - int((fake_scan.instance == i + 1).sum())) <= 3
    # as stored, the rotated boxes are loose
    stored = scan_from_scannet(scene_dir, voxel_size=FAKE_VOXEL, frame_skip=1, axis_align=False)
    assert stored.meta["axis_alignment"] is None and stored.meta["settings"]["axis_align"] is False
    sizes = lambda b: np.prod(b[:, 3:] - b[:, :3], axis=1)  # noqa: E731
    assert (sizes(stored.boxes) > 1.3 * sizes(fake_scan.boxes)).all()
    with pytest.raises(ValueError, match="axis_align"):
        scan_from_scannet(scene_dir, axis_align="yes")


def test_scene_info_and_axis_alignment_files(tmp_path):
    from priors3d.data.scannet import read_axis_alignment, read_scene_info

    p = _write(tmp_path, "s.txt", "axisAlignment = " + " ".join(map(str, ALIGNMENT.ravel())) + "\n\nsceneType = Lab\n")
    assert read_scene_info(p)["sceneType"] == "Lab"
    np.testing.assert_allclose(read_axis_alignment(p), ALIGNMENT)
    assert read_axis_alignment(_write(tmp_path, "n.txt", "sceneType = Lab\n")) is None
    for name, text, match in [("a.txt", "axisAlignment = 1 0 0\n", "16 finite"),
                              ("b.txt", "axisAlignment = " + " ".join(["2"] * 16) + "\n", "rigid"),
                              ("c.txt", "axisAlignment = 1 x\n", "16 numbers"),
                              ("d.txt", "sceneType\n", "key = value"),
                              ("e.txt", "a = 1\na = 2\n", "twice")]:
        with pytest.raises(ScanNetFormatError, match=match) as e:
            read_axis_alignment(_write(tmp_path, name, text))
        assert str(tmp_path / name) in str(e.value)
    with pytest.raises(FileNotFoundError):
        read_scene_info(tmp_path / "none.txt")


def test_scan_from_scannet_v2_aggregation_name_and_round_trip(fake_scene, fake_scan, tmp_path):
    import shutil

    from priors3d.data.scan import load_scan, save_scan
    from priors3d.data.scannet import scan_from_scannet

    scene_dir = tmp_path / SCENE
    shutil.copytree(fake_scene["dir"], scene_dir)
    (scene_dir / f"{SCENE}.aggregation.json").rename(scene_dir / f"{SCENE}_vh_clean.aggregation.json")
    scan = scan_from_scannet(scene_dir, voxel_size=FAKE_VOXEL, frame_skip=1,
                             label_map_path=fake_scene["root"] / "scannetv2-labels.combined.tsv")
    assert scan.meta["files"]["aggregation"] == f"{SCENE}_vh_clean.aggregation.json"
    np.testing.assert_array_equal(scan.instance, fake_scan.instance)
    assert load_scan(save_scan(scan, tmp_path / "s.npz")).equals(scan)


def test_scan_from_scannet_frames(fake_scene, fake_scan):
    from priors3d.data.scannet import scan_from_scannet

    scan = fake_scan
    expected = [i for i in range(FAKE_FRAMES) if i != INVALID_FRAME]
    assert scan.meta["frame_indices"] == expected and scan.meta["skipped_invalid_pose"] == [INVALID_FRAME]
    assert scan.depth.shape == (len(expected), 48, 64) and scan.color.shape == (len(expected), 48, 64, 3)
    np.testing.assert_allclose(scan.poses, fake_scene["poses"][expected], atol=1e-5)
    np.testing.assert_allclose(scan.intrinsics, fake_scene["Kd"], rtol=1e-6)
    assert np.isfinite(scan.poses).all()
    assert scan.point_offsets.shape == (len(expected) + 1,) and len(scan.points) > 0
    # resampled colour: the chair is red, the table blue, wherever the depth image sees them
    assert scan.color.max() > 150

    skip2 = scan_from_scannet(fake_scene["dir"], voxel_size=0.2, frame_skip=2, image_size=(32, 24))
    assert skip2.meta["frame_indices"] == [0, 4] and skip2.meta["skipped_invalid_pose"] == [INVALID_FRAME]
    assert skip2.depth.shape == (2, 24, 32)
    np.testing.assert_allclose(skip2.intrinsics[0, 0], fake_scene["Kd"][0, 0] / 2, rtol=1e-6)
    np.testing.assert_allclose(skip2.intrinsics[:2, 2], [15.5, 11.5], rtol=1e-6)
    assert skip2.meta["settings"]["image_size"] == [32, 24]
    first = scan_from_scannet(fake_scene["dir"], voxel_size=0.2, frame_skip=3, max_frames=1, name="x")
    assert first.name == "x" and first.meta["frame_indices"] == [0]


def test_scan_from_scannet_missing_files(fake_scene, tmp_path):
    import shutil

    from priors3d.data.scannet import scan_from_scannet

    scene_dir = tmp_path / SCENE
    shutil.copytree(fake_scene["dir"], scene_dir)
    segs = f"{SCENE}_vh_clean_2.0.010000.segs.json"
    (scene_dir / segs).unlink()
    with pytest.raises(ScanNetFormatError, match=segs):
        scan_from_scannet(scene_dir)
    shutil.copy(fake_scene["dir"] / segs, scene_dir / segs)
    with pytest.raises(ScanNetFormatError, match="scannetv2-labels.combined.tsv"):  # not in tmp_path
        scan_from_scannet(scene_dir)
    with pytest.raises(ScanNetFormatError, match="aggregation"):
        (scene_dir / f"{SCENE}.aggregation.json").unlink()
        scan_from_scannet(scene_dir, label_map_path=fake_scene["root"] / "scannetv2-labels.combined.tsv")
    with pytest.raises(ValueError, match="voxel_size"):
        scan_from_scannet(fake_scene["dir"], voxel_size=0)
