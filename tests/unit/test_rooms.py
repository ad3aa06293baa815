"""Tests of priors3d.synth.rooms: ranges, placement rules, exact rebuilds, JSON, argument checks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from priors3d.classes import class_by_name
from priors3d.synth.furniture import FurnitureSpec
from priors3d.synth.rooms import (
    CAMERA_ZONE,
    CHAIR_GAP,
    CLEARANCE,
    ROOM_SIZE_RANGE,
    WALL_CLASSES,
    WALL_HEIGHT_RANGE,
    RoomSamplingError,
    SceneObject,
    SceneSpec,
    build_room,
    front_direction,
    sample_room,
)

SEEDS = range(60)
TOL = 1e-9


@pytest.fixture(scope="module")
def rooms():
    return [sample_room(seed) for seed in SEEDS]


def _overlap3(a, b) -> bool:
    return all(a[i] < b[i + 3] - TOL and b[i] < a[i + 3] - TOL for i in range(3))


def _footprint_gap(a, b) -> float:
    """Gap between two footprints (xmin, ymin, xmax, ymax); negative when they overlap."""
    return max(b[0] - a[2], a[0] - b[2], b[1] - a[3], a[1] - b[3])


def _on_top_of(display: FurnitureSpec, table: FurnitureSpec) -> bool:
    d, t = display.box(), table.box()
    return (abs(d[2] - t[5]) < TOL and t[0] - TOL <= d[0] and d[3] <= t[3] + TOL
            and t[1] - TOL <= d[1] and d[4] <= t[4] + TOL)


def test_room_size_height_and_count(rooms):
    for room in rooms:
        assert all(ROOM_SIZE_RANGE[0] <= s <= ROOM_SIZE_RANGE[1] for s in room.size)
        assert WALL_HEIGHT_RANGE[0] <= room.height <= WALL_HEIGHT_RANGE[1]
        assert 4 <= len(room.objects) <= 12
    counts = {len(room.objects) for room in rooms}
    assert len(counts) > 3  # the count really varies


def test_requested_count_is_respected():
    for seed in range(10):
        assert len(sample_room(seed, num_objects=(2, 3)).objects) in (2, 3)
        assert len(sample_room(seed, num_objects=7).objects) == 7


def test_every_box_inside_the_room(rooms):
    for room in rooms:
        sx, sy = room.size
        for box in room.object_boxes():
            assert box[0] >= -TOL and box[1] >= -TOL and box[2] >= -TOL
            assert box[3] <= sx + TOL and box[4] <= sy + TOL and box[5] <= room.height


def test_no_two_boxes_intersect_except_display_on_its_table(rooms):
    for room in rooms:
        for a, b in itertools.combinations(room.objects, 2):
            pair = {a.class_name, b.class_name}
            if pair == {"display", "table"}:
                display, table = (a, b) if a.class_name == "display" else (b, a)
                if _on_top_of(display, table):
                    continue
            assert not _overlap3(a.box(), b.box()), (room.seed, a.class_name, b.class_name)
            if "display" not in pair:  # floor-standing pieces keep the clearance
                assert _footprint_gap(a.footprint(), b.footprint()) >= CLEARANCE - TOL


def test_displays_stand_on_a_table(rooms):
    seen = 0
    for room in rooms:
        tables = [o for o in room.objects if o.class_name == "table"]
        for display in (o for o in room.objects if o.class_name == "display"):
            seen += 1
            assert display.z_offset > 0.6
            assert any(_on_top_of(display, t) for t in tables)
    assert seen > 5


def test_wall_pieces_have_their_back_against_a_wall_facing_in(rooms):
    seen = 0
    for room in rooms:
        sx, sy = room.size
        for obj in (o for o in room.objects if o.class_name in WALL_CLASSES):
            seen += 1
            x0, y0, _, x1, y1, _ = obj.box()
            dx, dy = front_direction(obj.rotation_quarter_turns)
            # the back face (opposite the front) lies on the wall the front points away from
            back = {(0, 1): abs(y0), (0, -1): abs(y1 - sy), (1, 0): abs(x0), (-1, 0): abs(x1 - sx)}[(dx, dy)]
            assert back < 1e-6, (room.seed, obj.class_name)
            assert obj.z_offset == 0.0
    assert seen > 20


def test_chairs_face_a_nearby_table(rooms):
    seen = 0
    for room in rooms:
        tables = [o for o in room.objects if o.class_name == "table"]
        for chair in (o for o in room.objects if o.class_name == "chair"):
            seen += 1
            c = chair.footprint()
            dx, dy = front_direction(chair.rotation_quarter_turns)
            ok = False
            for table in tables:
                t = table.footprint()
                gap = _footprint_gap(c, t)
                if not CHAIR_GAP[0] - TOL <= gap <= CHAIR_GAP[1] + TOL:
                    continue
                # the table lies in front of the chair, and the chair is within the table's span
                if dx:
                    in_front = (t[0] >= c[2] - TOL) if dx > 0 else (t[2] <= c[0] + TOL)
                    within = t[1] - TOL <= c[1] and c[3] <= t[3] + TOL
                else:
                    in_front = (t[1] >= c[3] - TOL) if dy > 0 else (t[3] <= c[1] + TOL)
                    within = t[0] - TOL <= c[0] and c[2] <= t[2] + TOL
                ok = ok or (in_front and within)
            assert ok, (room.seed, chair.position)
    assert seen > 20


def test_chairs_per_table_at_most_four(rooms):
    # chairs follow their table in the list; count the run of chairs after each table
    for room in rooms:
        names = [o.class_name for o in room.objects]
        for i, name in enumerate(names):
            if name == "table":
                run = list(itertools.takewhile(lambda n: n == "chair", names[i + 1:]))
                assert len(run) <= 4


def test_camera_zone_is_free(rooms):
    for room in rooms:
        zone = room.camera_zone()
        assert zone[2] - zone[0] == pytest.approx(CAMERA_ZONE)
        for obj in room.objects:
            assert _footprint_gap(obj.footprint(), zone) >= -TOL


def test_same_seed_same_room_and_meshes():
    a, b = sample_room(11), sample_room(11)
    assert a.to_json() == b.to_json()
    assert a.seed == 11
    for x, y in zip(build_room(a), build_room(b), strict=True):
        assert (x.name, x.instance_id) == (y.name, y.instance_id)
        np.testing.assert_array_equal(x.mesh.vertices, y.mesh.vertices)
        np.testing.assert_array_equal(x.mesh.faces, y.mesh.faces)
        np.testing.assert_array_equal(x.mesh.visual.vertex_colors, y.mesh.visual.vertex_colors)


def test_different_seeds_differ(rooms):
    assert len({room.to_json() for room in rooms}) == len(rooms)


def test_generator_seed_is_recorded():
    room = sample_room(np.random.default_rng(5))
    assert sample_room(room.seed).to_json() == room.to_json()


def test_json_round_trip_rebuilds_identical_meshes():
    spec = sample_room(3)
    again = SceneSpec.from_json(spec.to_json())
    assert again.to_json() == spec.to_json()
    assert SceneSpec.from_dict(spec.to_dict()).to_dict() == spec.to_dict()
    for x, y in zip(build_room(spec), build_room(again), strict=True):
        np.testing.assert_array_equal(x.mesh.vertices, y.mesh.vertices)
        np.testing.assert_array_equal(x.mesh.visual.vertex_colors, y.mesh.visual.vertex_colors)


def test_build_room_order_ids_and_bounds():
    spec = sample_room(2)
    scene = build_room(spec)
    assert all(isinstance(o, SceneObject) for o in scene)
    assert [o.name for o in scene[:2]] == ["floor", "wall"]
    assert [o.instance_id for o in scene] == [0, 0] + list(range(1, len(spec.objects) + 1))
    assert [o.name for o in scene[2:]] == [o.class_name for o in spec.objects]
    assert scene[0].semantic_id == class_by_name("floor").id
    assert scene[2].semantic_id == spec.objects[0].semantic_id
    sx, sy = spec.size
    floor, wall = scene[0].mesh, scene[1].mesh
    np.testing.assert_allclose(floor.bounds, [[-0.1, -0.1, -0.1], [sx + 0.1, sy + 0.1, 0.0]])
    np.testing.assert_allclose(wall.bounds, [[-0.1, -0.1, 0.0], [sx + 0.1, sy + 0.1, spec.height]])
    for obj, furniture in zip(scene[2:], spec.objects, strict=True):
        np.testing.assert_allclose(obj.mesh.bounds.ravel(), furniture.box(), atol=1e-9)
        assert obj.mesh.visual.vertex_colors.dtype == np.uint8


def test_fixed_size_height_and_classes():
    room = sample_room(1, num_objects=(5, 5), size=(4.0, 3.5), height=2.5, classes=["cabinet", "bookshelf"])
    assert room.size == (4.0, 3.5) and room.height == 2.5
    assert {o.class_name for o in room.objects} <= {"cabinet", "bookshelf"}


def test_shapes_build_bookshelves_as_cabinets():
    room = sample_room(2, num_objects=(6, 6), classes=["cabinet", "bookshelf"], shapes={"bookshelf": "cabinet"})
    shelves = [o for o in room.objects if o.class_name == "bookshelf"]
    assert shelves and all(o.shape == "cabinet" for o in shelves)
    assert all(o.shape is None for o in room.objects if o.class_name == "cabinet")
    assert SceneSpec.from_dict(room.to_dict()).to_dict() == room.to_dict()


@pytest.mark.parametrize("kwargs, word", [
    (dict(shapes={"sofa": "cabinet"}), "shapes"),
    (dict(shapes=["bookshelf"]), "shapes"),
    (dict(seed=-1), "seed"),
    (dict(seed=1.5), "seed"),
    (dict(num_objects=(5, 3)), "num_objects"),
    (dict(num_objects=(0, 3)), "num_objects"),
    (dict(num_objects="many"), "num_objects"),
    (dict(size=(2.0, 4.0)), "size[0]"),
    (dict(size=(4.0, 9.0)), "size[1]"),
    (dict(size=4.0), "size"),
    (dict(height=3.5), "height"),
    (dict(classes=["lamp"]), "classes"),
    (dict(classes=["chair"]), "classes"),
    (dict(max_attempts=0), "max_attempts"),
])
def test_bad_arguments_name_the_argument(kwargs, word):
    kwargs = {"seed": 0, **kwargs}
    with pytest.raises(ValueError, match=word.replace("[", r"\[").replace("]", r"\]")):
        sample_room(**kwargs)


def test_bad_spec_fields_raise():
    good = sample_room(0).to_dict()
    with pytest.raises(ValueError, match="height"):
        SceneSpec.from_dict({**good, "height": -1.0})
    with pytest.raises(ValueError, match="floor_color"):
        SceneSpec.from_dict({**good, "floor_color": [300, 0, 0]})
    with pytest.raises(ValueError, match="missing keys"):
        SceneSpec.from_dict({k: v for k, v in good.items() if k != "size"})
    with pytest.raises(ValueError, match="objects"):
        SceneSpec(size=(4, 4), height=2.5, floor_color=(1, 2, 3), wall_color=(1, 2, 3), objects=["chair"])
    with pytest.raises(TypeError, match="spec"):
        build_room("room")


@pytest.mark.parametrize("kwargs", [
    dict(num_objects=12, size=(3.0, 3.0), classes=["bathtub"]),
    dict(num_objects=(40, 40), max_attempts=3),
])
def test_impossible_requests_raise_a_clear_error(kwargs):
    with pytest.raises(RoomSamplingError, match="could not place"):
        sample_room(0, **kwargs)
