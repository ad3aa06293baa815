"""Tests of priors3d.synth.furniture: closed parts, documented sizes, exact rebuilds, colours, hollowness."""

from __future__ import annotations

import json

import numpy as np
import pytest

from priors3d.classes import THING_NAMES
from priors3d.representations import signed_distance
from priors3d.synth.furniture import (
    LOOKALIKES,
    PALETTES,
    PARAM_RANGES,
    SIZE_RANGES,
    FurnitureSpec,
    build_furniture,
    build_furniture_parts,
    sample_furniture,
)

SEEDS = (0, 1, 2, 3)
TOL = 1e-9


def _spec(name, seed, **placement):
    return sample_furniture(name, np.random.default_rng(seed), **placement)


def _mean_colour(spec) -> np.ndarray:
    return build_furniture(spec).visual.vertex_colors[:, :3].astype(float).mean(0)


def test_every_thing_class_has_ranges_and_palettes():
    assert set(SIZE_RANGES) == set(PARAM_RANGES) == set(PALETTES) == set(THING_NAMES)


@pytest.mark.parametrize("name", THING_NAMES)
@pytest.mark.parametrize("seed", SEEDS)
def test_parts_are_closed_and_coloured(name, seed):
    spec = _spec(name, seed)
    parts = build_furniture_parts(spec)
    assert len(parts) >= 2
    names = [part_name for part_name, _ in parts]
    assert len(set(names)) == len(names)
    for part_name, mesh in parts:
        assert mesh.is_watertight, part_name
        assert mesh.volume > 0, part_name
    mesh = build_furniture(spec)
    assert mesh.is_watertight
    assert mesh.body_count == len(parts)  # each connected component is one closed part
    colours = mesh.visual.vertex_colors
    assert mesh.visual.kind == "vertex"
    assert colours.dtype == np.uint8 and colours.shape == (len(mesh.vertices), 4)
    assert (colours[:, 3] == 255).all()


@pytest.mark.parametrize("name", THING_NAMES)
@pytest.mark.parametrize("seed", SEEDS)
def test_size_within_documented_ranges_and_on_the_floor(name, seed):
    turns = seed % 4
    spec = _spec(name, seed, position=(1.5, -2.0), rotation_quarter_turns=turns)
    lower, upper = build_furniture(spec).bounds
    sx, sy, sz = upper - lower
    width, depth = (sy, sx) if turns % 2 else (sx, sy)
    for key, value in (("width", width), ("depth", depth), ("height", sz)):
        lo, hi = SIZE_RANGES[name][key]
        assert lo - TOL <= value <= hi + TOL, (key, value)
    for key, (lo, hi) in PARAM_RANGES[name].items():
        if key in spec.params:
            assert lo <= spec.params[key] <= hi, key
    assert lower[2] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose((lower[:2] + upper[:2]) / 2, (1.5, -2.0), atol=1e-9)
    np.testing.assert_allclose(np.concatenate([lower, upper]), spec.box(), atol=1e-9)
    np.testing.assert_allclose(spec.footprint(), np.concatenate([lower[:2], upper[:2]]), atol=1e-9)


def test_z_offset_lifts_the_piece():
    spec = _spec("display", 5, position=(0.0, 0.0), z_offset=0.74)
    lower, upper = build_furniture(spec).bounds
    assert lower[2] == pytest.approx(0.74)
    assert upper[2] == pytest.approx(0.74 + spec.params["height"])


def test_quarter_turn_makes_the_front_face_plus_x():
    # A chair's back is at +y in the local frame; one counter-clockwise quarter turn moves it to -x.
    spec = _spec("chair", 0, rotation_quarter_turns=1)
    back = dict(build_furniture_parts(spec))["back"]
    seat = dict(build_furniture_parts(spec))["seat"]
    assert back.bounds[0, 0] == pytest.approx(seat.bounds[0, 0])
    assert back.bounds[1, 0] < seat.bounds[1, 0]


@pytest.mark.parametrize("name", THING_NAMES)
def test_same_spec_same_mesh_and_json_round_trip(name):
    spec = _spec(name, 7, position=(0.3, 0.4), rotation_quarter_turns=3)
    a, b = build_furniture(spec), build_furniture(spec)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.visual.vertex_colors, b.visual.vertex_colors)
    again = FurnitureSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again == spec
    c = build_furniture(again)
    np.testing.assert_array_equal(a.vertices, c.vertices)
    np.testing.assert_array_equal(a.faces, c.faces)
    np.testing.assert_array_equal(a.visual.vertex_colors, c.visual.vertex_colors)


@pytest.mark.parametrize("name", THING_NAMES)
def test_same_seed_same_spec_different_seeds_differ(name):
    assert _spec(name, 11) == _spec(name, 11)
    sizes = {tuple(round(v, 9) for v in _spec(name, seed).size()) for seed in range(5)}
    assert len(sizes) == 5


def _nearest_mean_accuracy(class_a, class_b, train_seeds, test_seeds) -> float:
    means = {c: np.mean([_mean_colour(_spec(c, s)) for s in train_seeds], axis=0) for c in (class_a, class_b)}
    correct = total = 0
    for c in (class_a, class_b):
        for s in test_seeds:
            colour = _mean_colour(_spec(c, s))
            guess = min(means, key=lambda k: np.linalg.norm(colour - means[k]))
            correct += guess == c
            total += 1
    return correct / total


def test_colour_separates_cabinets_from_bookshelves():
    cab = np.mean([_mean_colour(_spec("cabinet", s)) for s in range(10)], axis=0)
    shelf = np.mean([_mean_colour(_spec("bookshelf", s)) for s in range(10)], axis=0)
    assert np.linalg.norm(cab - shelf) > 60.0
    assert _nearest_mean_accuracy("cabinet", "bookshelf", range(10), range(100, 110)) == 1.0


def test_lookalike_bookshelf_is_a_wooden_cabinet():
    shelf = sample_furniture("bookshelf", np.random.default_rng(5), shape="cabinet")
    cabinet = sample_furniture("cabinet", np.random.default_rng(5))
    assert shelf.built_as == "cabinet" and shelf.semantic_id != cabinet.semantic_id
    assert shelf.params == cabinet.params  # the same draws: the same sizes, doors and handles
    shelf_parts = build_furniture_parts(shelf)
    cabinet_parts = build_furniture_parts(FurnitureSpec(**{**vars(shelf), "class_name": "cabinet", "shape": None}))
    assert [n for n, _ in shelf_parts] == [n for n, _ in cabinet_parts]
    for (_, a), (_, b) in zip(shelf_parts, cabinet_parts):
        np.testing.assert_array_equal(a.vertices, b.vertices)
    # the body wears a wood of the bookshelf's palette (jittered), not a cabinet paint
    woods = np.array(list(LOOKALIKES["bookshelf", "cabinet"]["paint"].values()), float)
    paints = np.array(list(PALETTES["cabinet"]["paint"].values()), float)
    body = np.array(shelf.colors["paint"], float)
    assert np.linalg.norm(woods - body, axis=1).min() < np.linalg.norm(paints - body, axis=1).min()
    assert FurnitureSpec.from_dict(json.loads(json.dumps(shelf.to_dict()))) == shelf
    assert "shape" not in cabinet.to_dict()  # a piece of its own shape is stored as before lookalikes


def test_only_lookalike_pairs_take_another_shape():
    with pytest.raises(ValueError, match="shape='chair'"):
        sample_furniture("bookshelf", np.random.default_rng(0), shape="chair")
    with pytest.raises(ValueError, match="shape='cabinet' for a sofa"):
        FurnitureSpec("sofa", shape="cabinet")


def test_colour_separates_trash_bins_from_small_cabinets():
    def saturation(rgb):
        return (rgb.max() - rgb.min()) / max(rgb.max(), 1.0)

    small_cabinets = [s for s in range(200) if _spec("cabinet", s).params["height"] < 0.8][:10]
    bins = [_mean_colour(_spec("trashbin", s)) for s in range(10)]
    cabinets = [_mean_colour(_spec("cabinet", s)) for s in small_cabinets]
    # plastic bins are saturated, painted cabinets muted: one threshold separates every instance
    assert min(saturation(c) for c in bins) > 0.6 > max(saturation(c) for c in cabinets)
    assert np.linalg.norm(np.mean(bins, 0) - np.mean(cabinets, 0)) > 40.0


@pytest.mark.parametrize("seed", (0, 1))
def test_trash_bin_is_hollow(seed):
    spec = _spec("trashbin", seed, position=(2.0, 1.0), rotation_quarter_turns=1)
    mesh = build_furniture(spec)
    p = spec.params
    r, h = p["width"] / 2, p["height"]
    x, y = spec.position
    inside_bin = [x, y, h / 2]
    in_wall = [x + r - p["wall_thickness"] / 2, y, h / 2]
    in_bottom = [x, y, p["bottom_thickness"] / 2]
    sdf = signed_distance(mesh, np.array([inside_bin, in_wall, in_bottom]))
    assert sdf[0] > 0.1 * r
    assert sdf[1] < 0 and sdf[2] < 0


@pytest.mark.parametrize("seed", (0, 1))
def test_bathtub_is_hollow(seed):
    spec = _spec("bathtub", seed, position=(-1.0, 3.0))
    mesh = build_furniture(spec)
    p = spec.params
    x, y = spec.position
    w, wt, bot, h = p["width"], p["wall_thickness"], p["bottom_thickness"], p["height"]
    basin = [x, y, (bot + h) / 2]
    in_wall = [x + w / 2 - wt / 2, y, h / 2]
    in_bottom = [x, y, bot / 2]
    sdf = signed_distance(mesh, np.array([basin, in_wall, in_bottom]))
    assert sdf[0] > 0.1
    assert sdf[1] < 0 and sdf[2] < 0


def test_solid_classes_are_solid_where_expected():
    spec = _spec("cabinet", 0)
    p = spec.params
    sdf = signed_distance(build_furniture(spec), np.array([[0.0, p["depth"] / 4, p["height"] / 2]]))
    assert sdf[0] < 0


def test_unknown_class_lists_the_valid_ones():
    with pytest.raises(ValueError, match="class_name.*bookshelf"):
        sample_furniture("bed", np.random.default_rng(0))
    with pytest.raises(ValueError, match="class_name"):
        FurnitureSpec("wall")


@pytest.mark.parametrize("turns", (4, -1, 1.5, True, "1"))
def test_bad_quarter_turns(turns):
    with pytest.raises(ValueError, match="rotation_quarter_turns"):
        sample_furniture("chair", np.random.default_rng(0), rotation_quarter_turns=turns)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"position": (0.0,)}, "position"),
        ({"position": (0.0, float("nan"))}, "position"),
        ({"position": "ab"}, "position"),
        ({"z_offset": float("inf")}, "z_offset"),
    ],
)
def test_bad_placement(kwargs, word):
    with pytest.raises(ValueError, match=word):
        sample_furniture("table", np.random.default_rng(0), **kwargs)


def test_bad_rng_and_bad_params():
    with pytest.raises(TypeError, match="rng"):
        sample_furniture("table", 0)
    spec = _spec("sofa", 0)
    broken = FurnitureSpec.from_dict({**spec.to_dict(), "params": {**spec.params, "arm_height": 2.0}})
    with pytest.raises(ValueError, match="arm_height"):
        build_furniture(broken)
    params = dict(spec.params)
    del params["seat_height"]
    with pytest.raises(ValueError, match="seat_height"):
        build_furniture(FurnitureSpec.from_dict({**spec.to_dict(), "params": params}))
    with pytest.raises(ValueError, match="fabric"):
        build_furniture(FurnitureSpec.from_dict({**spec.to_dict(), "colors": {}}))
    with pytest.raises(ValueError, match="seed"):
        FurnitureSpec.from_dict({**spec.to_dict(), "seed": -3})
    with pytest.raises(ValueError, match="missing keys"):
        FurnitureSpec.from_dict({"class_name": "sofa"})
