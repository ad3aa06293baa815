"""Parametric furniture: one builder for each of the eight thing classes, made of simple closed parts.

The eight object classes are those of RevealNet / Scan2CAD used throughout the dissertation's
Chapter 4 (Section 4.5 trains on them; Tables 4.1-4.3 report them): display, table, bathtub,
trashbin, sofa, chair, cabinet, bookshelf (:data:`priors3d.classes.THING_NAMES`). Each piece of
furniture is built from trimesh primitives (boxes, cylinders, annuli) so that a learner can see
what a "shape prior" of each class is: a chair is four legs, a seat and a back; a bathtub is a
hollow box; a trash bin an open tube on a disc.

Two steps, so that a scene can be stored as a few numbers and rebuilt exactly:

1. :func:`sample_furniture` draws a :class:`FurnitureSpec` (dimensions, colours and a texture seed)
   from a ``numpy.random.Generator``;
2. :func:`build_furniture` (or :func:`build_furniture_parts`, part by part) turns the spec into a
   coloured mesh. The same spec always gives the same vertices, faces and colours; the spec
   survives JSON (:meth:`FurnitureSpec.to_dict` / :meth:`FurnitureSpec.from_dict`).

Frames and conventions (metres, world z up, floor at z = 0):

- In its *local frame* a piece spans ``[-width/2, width/2] x [-depth/2, depth/2] x [0, height]``
  exactly (its parts touch each face of that box). Its front faces -y: a chair's back, a sofa's
  back and a bookshelf's back panel are at +y; cabinet doors and a display's screen face -y.
- The world mesh is the local one rotated by ``90 deg * rotation_quarter_turns`` counter-clockwise
  about +z (seen from above; one quarter turn makes the front face +x), then moved so that the
  footprint's centre is at ``position`` (x, y) and the bottom at ``z_offset`` (0 on the floor; e.g.
  a table's height for a display standing on it). For odd quarter turns width and depth swap in
  the world's axis-aligned box (:meth:`FurnitureSpec.box`, :meth:`FurnitureSpec.footprint`).
- Every part is a closed (watertight) mesh with its own vertices; parts may touch or overlap, and
  :func:`priors3d.representations.signed_distance` treats the whole as the union of their solids.
  Hollow classes (bathtub, trashbin) really are hollow: the basin is outside the solid.
- Colours are per-vertex uint8 RGBA (alpha 255), constant over each part.

Dimension ranges (metres) sampled by :func:`sample_furniture`, uniformly, independently unless
noted (all in :data:`PARAM_RANGES`; the overall box in :data:`SIZE_RANGES`):

=========  ==================  ============  ============  =================================================
class      width (x)           depth (y)     height (z)    other parameters
=========  ==================  ============  ============  =================================================
chair      0.40-0.55           0.42-0.55     0.78-1.00     seat height 0.40-0.48, seat 0.04-0.06 thick,
                                                           legs 0.03-0.05 square, back 0.03-0.06 thick
table      0.80-1.80           0.60-1.00     0.70-0.78     top 0.03-0.06 thick made of 3-6 planks,
                                                           legs 0.04-0.08 square, inset 0.00-0.08
sofa       1.40-2.40           0.80-1.00     0.75-0.95     seat height 0.40-0.48, arms 0.12-0.25 wide and
                                                           0.55-0.70 high, back 0.15-0.25 thick, seat
                                                           cushions 0.10-0.16 thick, back cushions
                                                           0.10-0.14 thick, 2-3 cushions
bookshelf  0.60-1.20           0.25-0.40     1.20-2.00     boards 0.018-0.030 thick, one compartment per
                                                           0.28-0.38 of height (3-6), books inside
cabinet    0.40-1.20           0.35-0.60     0.50-1.20     doors 0.015-0.025 thick (1 door below 0.6 m wide,
                                                           else 2), handles 0.025 proud of the doors
display    0.45-0.80           0.15-0.25     0.30-0.70     screen height 0.55-0.62 x width, screen
                                                           0.02-0.05 thick, stand gap 0.05-0.15, base
                                                           0.015-0.025 thick and 0.35-0.50 x width wide
trashbin   0.24-0.40 (= diam.) = width       0.30-0.60     wall 0.006-0.012, bottom 0.010-0.020 thick
bathtub    1.40-1.80           0.70-0.85     0.50-0.62     walls 0.05-0.10, bottom 0.05-0.10 thick
=========  ==================  ============  ============  =================================================

Colour palettes (RGB, :data:`PALETTES`), chosen so that classes that look alike in geometry differ in
colour; :func:`sample_furniture` picks one entry per material and jitters it by N(0, 8) per
channel, and :func:`build_furniture` jitters each part a little more (seeded by the spec): a common
brightness offset N(0, 4) plus N(0, 2) per channel:

- ``cabinet``: *painted*, plain: white, light/mid grey, cream, pastel blue, sage, pastel pink;
  handles metal (silver, black, brass). Versus ``bookshelf``: *wood* (birch, oak, cherry, walnut,
  dark) filled with books of random colours (hue uniform, saturation 0.35-0.85, value 0.30-0.85).
- ``trashbin``: *saturated plastic*: red, blue, green, yellow, orange. Versus small cabinets in
  muted paint.
- ``table``: wood top whose planks alternate lighter/darker (a simple "grain"); legs wood or metal.
- ``chair``: seat and back in plastic/fabric colours (red, blue, green, black, white) or wood;
  legs metal or wood.
- ``sofa``: muted upholstery (grey, charcoal, beige, navy, olive, brown leather, teal); cushions a
  shade lighter than the frame.
- ``display``: housing black, dark grey or silver; the screen near-black glass.
- ``bathtub``: enamel white, ivory or pale aqua; the basin floor a shade darker.

Lookalikes (:data:`LOOKALIKES`): a piece can be built with *another* class's shape, keeping its own
class. The one pair is a bookshelf with a cabinet's sizes, body, doors and handles, painted in the
bookshelf's woods (handles metal); next to the painted cabinets, colour is then the only cue that tells
the two classes apart (the ``lookalike`` data preset, :data:`priors3d.synth.build.PRESETS`, built for
the question whether colour helps detection; docs/3d-sis.md section 7).
"""

from __future__ import annotations

import colorsys
import math
import numbers
from dataclasses import dataclass, field

import numpy as np
import trimesh

from ..classes import THING_NAMES, class_by_name
from ..io import check_keys

__all__ = [
    "FurnitureSpec",
    "LOOKALIKES",
    "SIZE_RANGES",
    "PARAM_RANGES",
    "PALETTES",
    "sample_furniture",
    "build_furniture",
    "build_furniture_parts",
]

# --- documented ranges ------------------------------------------------------------------------------
#: Overall extent of each class in its local frame, metres: {"width" (x), "depth" (y), "height" (z)}.
SIZE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "chair": {"width": (0.40, 0.55), "depth": (0.42, 0.55), "height": (0.78, 1.00)},
    "table": {"width": (0.80, 1.80), "depth": (0.60, 1.00), "height": (0.70, 0.78)},
    "sofa": {"width": (1.40, 2.40), "depth": (0.80, 1.00), "height": (0.75, 0.95)},
    "bookshelf": {"width": (0.60, 1.20), "depth": (0.25, 0.40), "height": (1.20, 2.00)},
    "cabinet": {"width": (0.40, 1.20), "depth": (0.35, 0.60), "height": (0.50, 1.20)},
    "display": {"width": (0.45, 0.80), "depth": (0.15, 0.25), "height": (0.30, 0.70)},
    "trashbin": {"width": (0.24, 0.40), "depth": (0.24, 0.40), "height": (0.30, 0.60)},
    "bathtub": {"width": (1.40, 1.80), "depth": (0.70, 0.85), "height": (0.50, 0.62)},
}

#: Every sampled continuous parameter (metres, or a fraction where the name says so), per class.
PARAM_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "chair": {"width": (0.40, 0.55), "depth": (0.42, 0.55), "height": (0.78, 1.00),
              "seat_height": (0.40, 0.48), "seat_thickness": (0.04, 0.06), "leg_size": (0.03, 0.05),
              "back_thickness": (0.03, 0.06)},
    "table": {"width": (0.80, 1.80), "depth": (0.60, 1.00), "height": (0.70, 0.78),
              "top_thickness": (0.03, 0.06), "leg_size": (0.04, 0.08), "leg_inset": (0.00, 0.08)},
    "sofa": {"width": (1.40, 2.40), "depth": (0.80, 1.00), "height": (0.75, 0.95),
             "seat_height": (0.40, 0.48), "arm_width": (0.12, 0.25), "arm_height": (0.55, 0.70),
             "back_thickness": (0.15, 0.25), "cushion_thickness": (0.10, 0.16),
             "back_cushion_thickness": (0.10, 0.14)},
    "bookshelf": {"width": (0.60, 1.20), "depth": (0.25, 0.40), "height": (1.20, 2.00),
                  "board_thickness": (0.018, 0.030), "shelf_spacing": (0.28, 0.38)},
    "cabinet": {"width": (0.40, 1.20), "depth": (0.35, 0.60), "height": (0.50, 1.20),
                "door_thickness": (0.015, 0.025)},
    "display": {"width": (0.45, 0.80), "depth": (0.15, 0.25), "screen_aspect": (0.55, 0.62),
                "screen_thickness": (0.02, 0.05), "stand_height": (0.05, 0.15),
                "base_thickness": (0.015, 0.025), "base_width_fraction": (0.35, 0.50)},
    "trashbin": {"width": (0.24, 0.40), "height": (0.30, 0.60), "wall_thickness": (0.006, 0.012),
                 "bottom_thickness": (0.010, 0.020)},
    "bathtub": {"width": (1.40, 1.80), "depth": (0.70, 0.85), "height": (0.50, 0.62),
                "wall_thickness": (0.05, 0.10), "bottom_thickness": (0.05, 0.10)},
}

_WOOD = {"birch": (214, 186, 140), "oak": (176, 132, 84), "cherry": (150, 84, 56),
         "walnut": (110, 74, 48), "dark": (80, 56, 40)}
_METAL = {"silver": (190, 190, 195), "black": (35, 35, 38), "brass": (180, 150, 80)}

#: Base colours (RGB, 0..255) per class and material; see the module docstring.
PALETTES: dict[str, dict[str, dict[str, tuple[int, int, int]]]] = {
    "cabinet": {
        "paint": {"white": (236, 236, 232), "light_grey": (205, 207, 209), "mid_grey": (165, 168, 171),
                  "cream": (238, 228, 200), "pastel_blue": (186, 206, 226), "sage": (190, 210, 185),
                  "pastel_pink": (232, 200, 204)},
        "handle": _METAL,
    },
    "bookshelf": {"wood": _WOOD},
    "trashbin": {
        "plastic": {"red": (210, 30, 35), "blue": (25, 80, 200), "green": (30, 160, 60),
                    "yellow": (240, 200, 20), "orange": (240, 120, 20)},
    },
    "table": {"wood": _WOOD, "legs": {**_WOOD, "black_metal": (35, 35, 38), "silver": (190, 190, 195)}},
    "chair": {
        "seat": {"red": (180, 40, 40), "blue": (40, 70, 160), "green": (60, 130, 70), "black": (40, 40, 42),
                 "white": (225, 225, 222), **_WOOD},
        "legs": {"silver": (190, 190, 195), "black": (35, 35, 38), **_WOOD},
    },
    "sofa": {
        "fabric": {"grey": (128, 128, 132), "charcoal": (70, 72, 78), "beige": (196, 180, 150),
                   "navy": (45, 60, 100), "olive": (110, 115, 70), "brown_leather": (105, 65, 40),
                   "teal": (40, 110, 115)},
    },
    "display": {
        "housing": {"black": (25, 25, 28), "dark_grey": (60, 62, 66), "silver": (170, 172, 176)},
        "screen": {"glass": (12, 14, 22)},
    },
    "bathtub": {"enamel": {"white": (245, 245, 242), "ivory": (240, 235, 220), "pale_aqua": (215, 235, 235)}},
}

#: (class, shape) -> palette: the pairs for which a piece of ``class`` may be built with the parts and
#: sizes of ``shape`` (:attr:`FurnitureSpec.shape`), and the colours (per material of ``shape``) it then wears.
LOOKALIKES: dict[tuple[str, str], dict[str, dict[str, tuple[int, int, int]]]] = {
    ("bookshelf", "cabinet"): {"paint": _WOOD, "handle": _METAL},
}

_SAMPLE_JITTER = 8.0  # std of the per-instance colour jitter (0..255 units)
_PART_JITTER = 4.0  # std of the per-part colour jitter
_HANDLE_PROUD = 0.025  # how far cabinet handles stand out of the doors, metres
_CYLINDER_SECTIONS = 32  # a multiple of 4, so that the polygon reaches +-radius on x and y exactly


# --- the record ---------------------------------------------------------------------------------------
@dataclass
class FurnitureSpec:
    """Everything needed to rebuild one piece of furniture exactly; JSON-serialisable.

    Attributes:
        class_name: one of :data:`priors3d.classes.THING_NAMES`.
        params: dimensions in metres (``width``, ``depth``, ``height`` of the local box, plus the
            class's own parameters of :data:`PARAM_RANGES` and small integer counts such as
            ``num_planks``); floats and ints only.
        colors: base colour per material, e.g. ``{"paint": [236, 236, 232], "handle": [...]}``,
            RGB ints in 0..255.
        rotation_quarter_turns: 0..3, counter-clockwise quarter turns about +z.
        position: (x, y) of the footprint's centre in the world, metres.
        z_offset: height of the piece's bottom above the floor, metres (0 = on the floor).
        seed: seeds the per-part colour jitter and the layout of details (books on a bookshelf).
        shape: None (the piece has its own class's shape), or the class whose parts and parameters
            build it, a pair of :data:`LOOKALIKES` (a bookshelf shaped as a cabinet). Its semantic
            class stays ``class_name``. Omitted from :meth:`to_dict` when None, so the rooms of every
            dataset made before lookalikes existed read back unchanged.
    """

    class_name: str
    params: dict = field(default_factory=dict)
    colors: dict = field(default_factory=dict)
    rotation_quarter_turns: int = 0
    position: tuple[float, float] = (0.0, 0.0)
    z_offset: float = 0.0
    seed: int = 0
    shape: str | None = None

    def __post_init__(self):
        _check_class_name(self.class_name)
        _check_shape(self.class_name, self.shape)
        q = self.rotation_quarter_turns
        if isinstance(q, bool) or not isinstance(q, numbers.Integral) or not 0 <= q <= 3:
            raise ValueError(f"rotation_quarter_turns={q!r} must be an integer in 0..3")
        self.rotation_quarter_turns = int(q)
        pos = np.asarray(self.position, dtype=float) if _is_numeric_seq(self.position) else None
        if pos is None or pos.shape != (2,) or not np.isfinite(pos).all():
            raise ValueError(f"position={self.position!r} must be two finite numbers (x, y) in metres")
        self.position = (float(pos[0]), float(pos[1]))
        if not isinstance(self.z_offset, numbers.Real) or not math.isfinite(self.z_offset):
            raise ValueError(f"z_offset={self.z_offset!r} must be a finite number of metres")
        self.z_offset = float(self.z_offset)
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral) or self.seed < 0:
            raise ValueError(f"seed={self.seed!r} must be a non-negative integer")
        self.seed = int(self.seed)
        if not isinstance(self.params, dict):
            raise ValueError(f"params must be a dict, got {type(self.params).__name__}")
        if not isinstance(self.colors, dict):
            raise ValueError(f"colors must be a dict, got {type(self.colors).__name__}")

    # -- geometry of the box, without building the mesh
    def size(self) -> tuple[float, float, float]:
        """World extent (sx, sy, sz) in metres: width and depth swap for odd quarter turns."""
        w, d, h = _need(self.params, self.built_as, "width", "depth", "height")
        return (d, w, h) if self.rotation_quarter_turns % 2 else (w, d, h)

    def box(self) -> tuple[float, float, float, float, float, float]:
        """World axis-aligned box (xmin, ymin, zmin, xmax, ymax, zmax) in metres (the project's box
        convention); equals the built mesh's bounds up to float rounding."""
        sx, sy, sz = self.size()
        x, y = self.position
        return (x - sx / 2, y - sy / 2, self.z_offset, x + sx / 2, y + sy / 2, self.z_offset + sz)

    def footprint(self) -> tuple[float, float, float, float]:
        """World footprint on the floor (xmin, ymin, xmax, ymax) in metres, for placement."""
        x0, y0, _, x1, y1, _ = self.box()
        return (x0, y0, x1, y1)

    @property
    def built_as(self) -> str:
        """The class whose builder and parameters make the mesh: ``shape``, else ``class_name``."""
        return self.shape or self.class_name

    @property
    def semantic_id(self) -> int:
        """Semantic id of the class (3..10, :mod:`priors3d.classes`)."""
        return class_by_name(self.class_name).id

    # -- JSON
    def to_dict(self) -> dict:
        """Plain Python types only (str, int, float, lists, dicts): ``json.dumps`` works on it."""
        return {
            "class_name": self.class_name,
            "params": {k: (int(v) if isinstance(v, numbers.Integral) else float(v)) for k, v in self.params.items()},
            "colors": {k: [int(c) for c in v] for k, v in self.colors.items()},
            "rotation_quarter_turns": int(self.rotation_quarter_turns),
            "position": [float(self.position[0]), float(self.position[1])],
            "z_offset": float(self.z_offset),
            "seed": int(self.seed),
            **({"shape": self.shape} if self.shape is not None else {}),
        }

    @classmethod
    def from_dict(cls, data: dict) -> FurnitureSpec:
        """Inverse of :meth:`to_dict`; raises ValueError naming a missing or unknown key."""
        keys = {"class_name", "params", "colors", "rotation_quarter_turns", "position", "z_offset", "seed"}
        check_keys(data, keys | ({"shape"} & set(data) if isinstance(data, dict) else set()))
        return cls(
            class_name=data["class_name"],
            params=dict(data["params"]),
            colors={k: [int(c) for c in v] for k, v in data["colors"].items()},
            rotation_quarter_turns=data["rotation_quarter_turns"],
            position=tuple(data["position"]),
            z_offset=data["z_offset"],
            seed=data["seed"],
            shape=data.get("shape"),
        )


def _is_numeric_seq(value) -> bool:
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - anything not array-like is simply not a position
        return False
    return arr.dtype.kind in "iuf"


def _check_class_name(name) -> str:
    if name not in THING_NAMES:
        raise ValueError(f"class_name={name!r} is not a furniture class; expected one of {list(THING_NAMES)}")
    return name


def _check_shape(class_name: str, shape) -> None:
    if shape is not None and (class_name, shape) not in LOOKALIKES:
        pairs = [f"{c} as {s}" for c, s in LOOKALIKES]
        raise ValueError(f"shape={shape!r} for a {class_name}: expected None or a lookalike pair of LOOKALIKES "
                         f"({', '.join(pairs)})")


# --- sampling --------------------------------------------------------------------------------------------
def _uniform(rng: np.random.Generator, class_name: str, key: str) -> float:
    lo, hi = PARAM_RANGES[class_name][key]
    return float(rng.uniform(lo, hi))


def _pick_color(rng: np.random.Generator, palette: dict) -> list[int]:
    names = sorted(palette)
    base = np.asarray(palette[names[int(rng.integers(len(names)))]], dtype=float)
    return [int(c) for c in np.clip(np.rint(base + rng.normal(0.0, _SAMPLE_JITTER, 3)), 0, 255)]


def sample_furniture(
    class_name: str,
    rng: np.random.Generator,
    position=(0.0, 0.0),
    rotation_quarter_turns: int = 0,
    z_offset: float = 0.0,
    shape: str | None = None,
) -> FurnitureSpec:
    """Draw one piece of furniture of ``class_name``: dimensions from :data:`PARAM_RANGES`, colours
    from :data:`PALETTES` and a seed for its details (module docstring).

    Placement (``position``, ``rotation_quarter_turns``, ``z_offset``) is the caller's choice (a room
    sampler); the defaults put the piece at the origin, unrotated, on the floor.

    Args:
        class_name: one of :data:`priors3d.classes.THING_NAMES`.
        rng: a ``numpy.random.Generator`` (e.g. ``np.random.default_rng(seed)``); it is advanced.
        shape: None, or the class whose parameters and parts build the piece (a pair of
            :data:`LOOKALIKES`, e.g. ``"cabinet"`` for a bookshelf); its colours then come from that
            pair's palette.
    Returns:
        a :class:`FurnitureSpec`; build it with :func:`build_furniture`.
    Raises:
        ValueError: unknown class name (listing the valid ones) or bad placement arguments.
        TypeError: ``rng`` is not a ``numpy.random.Generator``.
    """
    _check_class_name(class_name)
    _check_shape(class_name, shape)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    built_as = shape or class_name
    params = {key: _uniform(rng, built_as, key) for key in PARAM_RANGES[built_as]}
    pal = PALETTES[class_name] if shape is None else LOOKALIKES[class_name, shape]
    colors = {material: _pick_color(rng, pal[material]) for material in sorted(pal)}
    if built_as == "table":
        params["num_planks"] = int(rng.integers(3, 7))
    elif built_as == "sofa":
        params["num_cushions"] = 3 if params["width"] > 1.9 else 2
    elif built_as == "bookshelf":
        inner = params["height"] - 4 * params["board_thickness"]
        params["num_compartments"] = int(np.clip(round(inner / params["shelf_spacing"]), 3, 6))
    elif built_as == "cabinet":
        params["num_doors"] = 1 if params["width"] < 0.6 else 2
    elif built_as == "display":
        params["screen_height"] = params["width"] * params.pop("screen_aspect")
        params["height"] = params["base_thickness"] + params["stand_height"] + params["screen_height"]
    elif built_as == "trashbin":
        params["depth"] = params["width"]
    seed = int(rng.integers(0, 2**31 - 1))
    return FurnitureSpec(class_name, params, colors, rotation_quarter_turns, tuple(position), z_offset, seed, shape)


# --- primitives (local frame) ------------------------------------------------------------------------------
class _Parts:
    """Collects named, coloured parts; each colour gets the per-part jitter of the spec's seed."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.items: list[tuple[str, trimesh.Trimesh]] = []

    def _colour(self, rgb, shade: float = 0.0) -> np.ndarray:
        # mostly a change of brightness, a little of hue: parts of one material stay one material
        jitter = self.rng.normal(0.0, _PART_JITTER) + self.rng.normal(0.0, _PART_JITTER / 2, 3)
        c = np.asarray(rgb, dtype=float) * (1.0 + shade) + jitter
        return np.append(np.clip(np.rint(c), 0, 255), 255).astype(np.uint8)

    def _add(self, name: str, mesh: trimesh.Trimesh, rgb, shade: float) -> None:
        mesh.visual.vertex_colors = np.tile(self._colour(rgb, shade), (len(mesh.vertices), 1))
        self.items.append((name, mesh))

    def box(self, name, lower, upper, rgb, shade: float = 0.0) -> None:
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        mesh = trimesh.creation.box(extents=upper - lower)
        mesh.apply_translation((lower + upper) / 2)
        self._add(name, mesh, rgb, shade)

    def cylinder(self, name, centre_xy, radius, z0, z1, rgb, shade: float = 0.0) -> None:
        mesh = trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=_CYLINDER_SECTIONS)
        mesh.apply_translation((centre_xy[0], centre_xy[1], (z0 + z1) / 2))
        self._add(name, mesh, rgb, shade)

    def annulus(self, name, centre_xy, r_in, r_out, z0, z1, rgb, shade: float = 0.0) -> None:
        mesh = trimesh.creation.annulus(r_min=r_in, r_max=r_out, height=z1 - z0, sections=_CYLINDER_SECTIONS)
        mesh.apply_translation((centre_xy[0], centre_xy[1], (z0 + z1) / 2))
        self._add(name, mesh, rgb, shade)


def _need(p: dict, cls: str, *keys: str) -> list[float]:
    values = []
    for key in keys:
        if key not in p:
            raise ValueError(f"params of a {cls} need {key!r}; got keys {sorted(p)}")
        v = p[key]
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v < 0:
            raise ValueError(f"params[{key!r}]={v!r} must be a finite non-negative number")
        values.append(float(v))
    return values


def _less(small: float, small_name: str, big: float, big_name: str) -> None:
    if not small < big:
        raise ValueError(f"params[{small_name!r}]={small} must be less than {big_name}={big}")


def _chair(p, c, parts: _Parts) -> None:
    w, d, h, sh, st, leg, bt = _need(p, "chair", "width", "depth", "height", "seat_height", "seat_thickness",
                                     "leg_size", "back_thickness")
    _less(sh, "seat_height", h, "height")
    _less(st, "seat_thickness", sh, "seat_height")
    x, y = w / 2, d / 2
    for i, (sx, sy) in enumerate(((-1, -1), (1, -1), (-1, 1), (1, 1))):
        cx, cy = sx * (x - leg / 2), sy * (y - leg / 2)
        parts.box(f"leg_{i}", (cx - leg / 2, cy - leg / 2, 0.0), (cx + leg / 2, cy + leg / 2, sh - st), c["legs"])
    parts.box("seat", (-x, -y, sh - st), (x, y, sh), c["seat"])
    parts.box("back", (-x, y - bt, sh), (x, y, h), c["seat"], shade=-0.05)


def _table(p, c, parts: _Parts) -> None:
    w, d, h, tt, leg, inset = _need(p, "table", "width", "depth", "height", "top_thickness", "leg_size", "leg_inset")
    n = int(p.get("num_planks", 1))
    if n < 1:
        raise ValueError(f"params['num_planks']={n} must be at least 1")
    _less(tt, "top_thickness", h, "height")
    x, y = w / 2, d / 2
    edges = np.linspace(-y, y, n + 1)
    for i in range(n):  # planks along x, alternating lighter / darker: a simple wood grain
        parts.box(f"plank_{i}", (-x, edges[i], h - tt), (x, edges[i + 1], h), c["wood"], shade=0.06 * (-1) ** i)
    for i, (sx, sy) in enumerate(((-1, -1), (1, -1), (-1, 1), (1, 1))):
        cx, cy = sx * (x - inset - leg / 2), sy * (y - inset - leg / 2)
        parts.box(f"leg_{i}", (cx - leg / 2, cy - leg / 2, 0.0), (cx + leg / 2, cy + leg / 2, h - tt), c["legs"])


def _sofa(p, c, parts: _Parts) -> None:
    w, d, h, sh, aw, ah, bt, ct, bct = _need(p, "sofa", "width", "depth", "height", "seat_height", "arm_width",
                                             "arm_height", "back_thickness", "cushion_thickness",
                                             "back_cushion_thickness")
    n = int(p.get("num_cushions", 2))
    _less(ah, "arm_height", h, "height")
    _less(ct, "cushion_thickness", sh, "seat_height")
    _less(2 * aw, "2 * arm_width", w, "width")
    _less(bt + bct, "back_thickness + back_cushion_thickness", d, "depth")
    _less(sh, "seat_height", h - 0.05, "height - 0.05 (top of the back cushions)")
    x, y = w / 2, d / 2
    xi = x - aw  # inner half width, between the arms
    fabric = c["fabric"]
    parts.box("base", (-xi, -y, 0.0), (xi, y - bt, sh - ct), fabric, shade=-0.08)
    parts.box("back", (-xi, y - bt, 0.0), (xi, y, h), fabric)
    parts.box("arm_left", (-x, -y, 0.0), (-xi, y, ah), fabric)
    parts.box("arm_right", (xi, -y, 0.0), (x, y, ah), fabric)
    edges = np.linspace(-xi, xi, n + 1)
    for i in range(n):
        parts.box(f"seat_cushion_{i}", (edges[i], -y, sh - ct), (edges[i + 1], y - bt, sh), fabric, shade=0.10)
        parts.box(f"back_cushion_{i}", (edges[i], y - bt - bct, sh), (edges[i + 1], y - bt, h - 0.05),
                  fabric, shade=0.10)


def _bookshelf(p, c, parts: _Parts) -> None:
    w, d, h, b = _need(p, "bookshelf", "width", "depth", "height", "board_thickness")
    n = int(p.get("num_compartments", 4))
    if n < 1:
        raise ValueError(f"params['num_compartments']={n} must be at least 1")
    x, y = w / 2, d / 2
    back_t, plinth = 0.01, 3 * b
    _less(plinth + b + n * 0.1, "plinth + boards + 0.1 m per compartment", h, "height")
    wood = c["wood"]
    parts.box("side_left", (-x, -y, 0.0), (-x + b, y, h), wood)
    parts.box("side_right", (x - b, -y, 0.0), (x, y, h), wood)
    parts.box("back_panel", (-x + b, y - back_t, 0.0), (x - b, y, h), wood, shade=-0.15)
    parts.box("bottom", (-x + b, -y, 0.0), (x - b, y - back_t, plinth), wood)
    parts.box("top", (-x + b, -y, h - b), (x - b, y - back_t, h), wood)
    gap = (h - b - plinth - (n - 1) * b) / n  # height of one compartment
    floors = [plinth + i * (gap + b) for i in range(n)]
    for i in range(1, n):
        parts.box(f"shelf_{i}", (-x + b, -y, floors[i] - b), (x - b, y - back_t, floors[i]), wood,
                  shade=0.04 * (-1) ** i)
    rng = parts.rng
    inner_depth = d - back_t
    for i, z0 in enumerate(floors):  # books stand against the back panel, left to right
        left, right = -x + b, x - b
        stop = left + (right - left) * rng.uniform(0.5, 1.0)
        xb, k = left + rng.uniform(0.0, 0.03), 0
        while True:
            t = rng.uniform(0.015, 0.05)
            if xb + t > stop:
                break
            bh = gap * rng.uniform(0.65, 0.92)
            bd = inner_depth * rng.uniform(0.70, 0.95)
            hue, sat, val = rng.uniform(0, 1), rng.uniform(0.35, 0.85), rng.uniform(0.30, 0.85)
            rgb = [255 * v for v in colorsys.hsv_to_rgb(hue, sat, val)]
            parts.box(f"book_{i}_{k}", (xb, y - back_t - bd, z0), (xb + t, y - back_t, z0 + bh), rgb)
            xb += t + (rng.uniform(0.02, 0.08) if rng.uniform() < 0.08 else 0.0)
            k += 1


def _cabinet(p, c, parts: _Parts) -> None:
    w, d, h, dt = _need(p, "cabinet", "width", "depth", "height", "door_thickness")
    n = int(p.get("num_doors", 1))
    if n < 1:
        raise ValueError(f"params['num_doors']={n} must be at least 1")
    _less(dt + _HANDLE_PROUD, "door_thickness + handle", d, "depth")
    x, y = w / 2, d / 2
    front = -y + _HANDLE_PROUD + dt  # the body's front face; doors and handles lie in front of it
    parts.box("body", (-x, front, 0.0), (x, y, h), c["paint"])
    gap, margin = 0.004, 0.02
    edges = np.linspace(-x + margin, x - margin, n + 1)
    hz0, hz1 = h * 0.55, min(h * 0.55 + 0.12, h - margin - 0.01)
    for i in range(n):
        x0, x1 = edges[i] + gap / 2, edges[i + 1] - gap / 2
        parts.box(f"door_{i}", (x0, front - dt, margin), (x1, front, h - margin), c["paint"], shade=0.03)
        # the handle sits near the edge where the door opens: the middle for two doors
        hx = x1 - 0.04 if (n == 1 or i % 2 == 0) else x0 + 0.04
        parts.box(f"handle_{i}", (hx - 0.008, -y, hz0), (hx + 0.008, front - dt, hz1), c["handle"])


def _display(p, c, parts: _Parts) -> None:
    w, d, h, sh, st, gap, bt, bwf = _need(p, "display", "width", "depth", "height", "screen_height",
                                          "screen_thickness", "stand_height", "base_thickness",
                                          "base_width_fraction")
    if not math.isclose(bt + gap + sh, h, rel_tol=0, abs_tol=1e-9):
        raise ValueError(f"params['height']={h} must equal base_thickness + stand_height + screen_height")
    _less(st + 0.06, "screen_thickness + 0.06 (the neck)", d, "depth")
    x, y = w / 2, d / 2
    housing = c["housing"]
    bw = w * bwf / 2
    parts.box("base", (-bw, -y, 0.0), (bw, y, bt), housing, shade=-0.05)
    sy0, sy1 = -st / 2, st / 2
    z0 = bt + gap
    parts.box("neck", (-0.025, sy1 - 0.005, bt), (0.025, sy1 + 0.025, z0 + sh / 2), housing)
    parts.box("housing", (-x, sy0, z0), (x, sy1, h), housing)
    bezel = 0.012
    parts.box("screen", (-x + bezel, sy0 - 0.002, z0 + bezel), (x - bezel, sy0 + 0.002, h - bezel), c["screen"])


def _trashbin(p, c, parts: _Parts) -> None:
    w, d, h, wt, bot = _need(p, "trashbin", "width", "depth", "height", "wall_thickness", "bottom_thickness")
    if not math.isclose(w, d, rel_tol=0, abs_tol=1e-9):
        raise ValueError(f"params['depth']={d} must equal width={w} (a round bin)")
    _less(wt, "wall_thickness", w / 2, "width / 2")
    _less(bot, "bottom_thickness", h, "height")
    r = w / 2
    parts.annulus("wall", (0.0, 0.0), r - wt, r, 0.0, h, c["plastic"])
    parts.cylinder("bottom", (0.0, 0.0), r - wt / 2, 0.0, bot, c["plastic"], shade=-0.15)


def _bathtub(p, c, parts: _Parts) -> None:
    w, d, h, wt, bot = _need(p, "bathtub", "width", "depth", "height", "wall_thickness", "bottom_thickness")
    _less(2 * wt, "2 * wall_thickness", min(w, d), "min(width, depth)")
    _less(bot, "bottom_thickness", h, "height")
    x, y = w / 2, d / 2
    enamel = c["enamel"]
    parts.box("bottom", (-x + wt, -y + wt, 0.0), (x - wt, y - wt, bot), enamel, shade=-0.06)
    parts.box("wall_front", (-x, -y, 0.0), (x, -y + wt, h), enamel)
    parts.box("wall_back", (-x, y - wt, 0.0), (x, y, h), enamel)
    parts.box("wall_left", (-x, -y + wt, 0.0), (-x + wt, y - wt, h), enamel)
    parts.box("wall_right", (x - wt, -y + wt, 0.0), (x, y - wt, h), enamel)


_BUILDERS = {"chair": _chair, "table": _table, "sofa": _sofa, "bookshelf": _bookshelf, "cabinet": _cabinet,
             "display": _display, "trashbin": _trashbin, "bathtub": _bathtub}
_MATERIALS = {name: sorted(PALETTES[name]) for name in _BUILDERS}


def _world_transform(spec: FurnitureSpec) -> np.ndarray:
    """4x4 local -> world: an exact quarter-turn rotation about z (entries 0, +-1), then a shift."""
    cos, sin = ((1, 0), (0, 1), (-1, 0), (0, -1))[spec.rotation_quarter_turns]
    transform = np.eye(4)
    transform[:2, :2] = [[cos, -sin], [sin, cos]]
    transform[:3, 3] = (spec.position[0], spec.position[1], spec.z_offset)
    return transform


# --- building ------------------------------------------------------------------------------------------------
def build_furniture_parts(spec: FurnitureSpec) -> list[tuple[str, trimesh.Trimesh]]:
    """The parts of a piece of furniture, placed in the world, in building order.

    Args:
        spec: a :class:`FurnitureSpec` (e.g. from :func:`sample_furniture`).
    Returns:
        list of ``(part_name, mesh)``: each mesh is a closed (watertight) trimesh.Trimesh with float64
        vertices (V, 3) in metres, int64 faces (F, 3) and uint8 RGBA vertex colours (V, 4), placed at
        the spec's position, rotation and z offset. Names are e.g. ``"leg_0"``, ``"seat"``, ``"book_2_7"``.
    Raises:
        ValueError: a parameter or colour is missing or inconsistent (the message names it).
    """
    if not isinstance(spec, FurnitureSpec):
        raise TypeError(f"spec must be a FurnitureSpec, got {type(spec).__name__}")
    _check_class_name(spec.class_name)
    colors = {}
    for material in _MATERIALS[spec.built_as]:
        rgb = spec.colors.get(material)
        if rgb is None or np.shape(rgb) != (3,):
            raise ValueError(f"colours[{material!r}] of a {spec.built_as} must be an RGB triple; got {rgb!r}")
        colors[material] = [float(v) for v in rgb]
    parts = _Parts(np.random.default_rng(spec.seed))
    _BUILDERS[spec.built_as](spec.params, colors, parts)
    transform = _world_transform(spec)
    for _, mesh in parts.items:
        mesh.apply_transform(transform)
    return parts.items


def build_furniture(spec: FurnitureSpec) -> trimesh.Trimesh:
    """One coloured mesh of a piece of furniture: its parts (:func:`build_furniture_parts`) concatenated.

    The same spec gives the same vertices, faces and colours every time. Parts keep their own vertices,
    so each connected component is one closed part and the mesh is watertight as a whole.

    Args:
        spec: a :class:`FurnitureSpec`.
    Returns:
        trimesh.Trimesh: vertices (V, 3) float64 in world metres, faces (F, 3) int64, vertex colours
        (V, 4) uint8 RGBA. Its bounds equal ``spec.box()`` (up to float rounding).
    """
    return trimesh.util.concatenate([mesh for _, mesh in build_furniture_parts(spec)])
