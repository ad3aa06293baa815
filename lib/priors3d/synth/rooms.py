"""Random furnished rooms: a rectangular room with 4-12 pieces of furniture placed by simple rules.

Two steps, as for single pieces of furniture (:mod:`priors3d.synth.furniture`), so that a room is a
few numbers in a JSON file and can be rebuilt exactly:

1. :func:`sample_room` draws a :class:`SceneSpec` (room size, wall height, colours and the list of
   :class:`~priors3d.synth.furniture.FurnitureSpec`) from a seed;
2. :func:`build_room` turns the spec into coloured meshes, one :class:`SceneObject` per floor, walls
   and piece of furniture. The same spec always gives the same vertices, faces and colours, and the
   spec survives JSON (:meth:`SceneSpec.to_json` / :meth:`SceneSpec.from_json`).

The room (metres, world z up)
-----------------------------
- The interior is ``[0, sx] x [0, sy]`` with ``sx, sy`` uniform in ``[3, 7]`` (:data:`ROOM_SIZE_RANGE`)
  and walls of height uniform in ``[2.4, 2.8]`` (:data:`WALL_HEIGHT_RANGE`). The floor is at z = 0.
- As in the demo room (:mod:`priors3d.synth.demo`) the floor is a slab of thickness
  :data:`WALL_THICKNESS` (0.1 m) just below z = 0, the four walls are boxes of that thickness just
  outside the interior, and there is no ceiling (a view from above sees inside). The walls at x = 0
  and x = sx are a shade darker than those at y = 0 and y = sy, so that corners show.
- Floor and wall colours are drawn from small palettes (:data:`FLOOR_PALETTE`, :data:`WALL_PALETTE`)
  and jittered by N(0, 6) per channel.
- :func:`build_room` returns floor, walls (both stuff, ``instance_id`` 0), then the objects with
  instance ids ``1..N`` in the order of :attr:`SceneSpec.objects`.

Placement rules of :func:`sample_room`
--------------------------------------
The number of objects N is drawn uniformly from ``num_objects = (lo, hi)`` (inclusive) and exactly N
are placed. Objects come in *groups*; the next group's lead class is drawn with the weights of
:data:`GROUP_WEIGHTS` (restricted to ``classes``), its furniture from
:func:`~priors3d.synth.furniture.sample_furniture`, and its position by rejection sampling
(:data:`TRIES_PER_OBJECT` candidate positions per piece). All tests use axis-aligned footprints
(:meth:`FurnitureSpec.footprint`):

1. **Inside.** Every footprint lies inside the interior.
2. **Clearance.** Any two footprints are at least :data:`CLEARANCE` (0.05 m) apart, so no two boxes
   intersect -- except a display and the table it stands on.
3. **Wall pieces** (cabinet, bookshelf, bathtub): the back (local +y) touches a wall exactly and the
   front faces into the room (a quarter turn chosen per wall); the position along the wall is
   uniform. A strip of :data:`FRONT_ACCESS` (0.5 m) in front of them stays free of other
   footprints, so that doors can open and a person can stand there.
4. **Tables** stand free on the floor, turned by a random quarter turn. No other group's footprint
   may come within :data:`TABLE_PASSAGE` (0.5 m) of a table.
5. **Chairs** only come with a table: 1-4 are asked for (fewer if fewer objects remain), at most one
   per side of the table, facing the table (their front towards it), centred within the table's
   extent along that side, :data:`CHAIR_GAP` (0.05-0.20 m) away from its edge. A chair that does not
   fit (rules 1, 2, 6) is dropped, so a table may end up with fewer chairs or none.
6. **Displays** only come with a table (probability 0.5 when objects remain): they stand on the
   table top (``z_offset`` = the table's height), their footprint within the top inset by
   :data:`DISPLAY_INSET`, facing the table's first chair if it has one, else a random side.
7. **Sofas** stand free on the floor facing the room centre (the nearest quarter turn), with
   :data:`FRONT_ACCESS` free in front of them.
8. **Trash bins** stand anywhere on the floor with the plain clearance (next to a wall or a piece).
9. **Walkable margin.** A square of side :data:`CAMERA_ZONE` (0.8 m) at the room centre is kept free
   of every footprint (:meth:`SceneSpec.camera_zone`): a virtual camera can always stand there and
   look around. Floor-standing footprints cover at most :data:`MAX_COVERAGE` (45 %) of the floor, so
   that paths remain between the pieces.

If a group cannot be placed, another lead class is drawn (at most :data:`MAX_GROUP_FAILURES` times
per room); if the room still falls short of N objects the whole room is drawn again (at most
``max_attempts`` times, with a new room size unless ``size`` is fixed) and then
:class:`RoomSamplingError` is raised. Everything comes from one ``numpy.random.Generator`` seeded by
``seed``: the same seed and arguments give the same JSON and the same meshes.
"""

from __future__ import annotations

import json
import numbers
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh

from ..classes import THING_NAMES, class_by_name
from ..io import check_keys
from ..validation import check_in_range, check_positive
from .furniture import LOOKALIKES, FurnitureSpec, build_furniture, sample_furniture

__all__ = [
    "SceneObject",
    "SceneSpec",
    "RoomSamplingError",
    "sample_room",
    "build_room",
    "colored_box",
    "front_direction",
    "ROOM_SIZE_RANGE",
    "WALL_HEIGHT_RANGE",
    "WALL_THICKNESS",
    "CLEARANCE",
    "FRONT_ACCESS",
    "TABLE_PASSAGE",
    "CHAIR_GAP",
    "DISPLAY_INSET",
    "CAMERA_ZONE",
    "MAX_COVERAGE",
    "GROUP_WEIGHTS",
    "WALL_CLASSES",
    "FLOOR_PALETTE",
    "WALL_PALETTE",
]

# --- documented constants ------------------------------------------------------------------------------
ROOM_SIZE_RANGE = (3.0, 7.0)  #: interior side lengths sx, sy (metres), uniform
WALL_HEIGHT_RANGE = (2.4, 2.8)  #: wall height (metres), uniform
WALL_THICKNESS = 0.1  #: floor slab and wall thickness, outside the interior (metres)
CLEARANCE = 0.05  #: minimum gap between any two footprints (metres)
FRONT_ACCESS = 0.5  #: free strip in front of wall pieces and sofas (metres)
TABLE_PASSAGE = 0.5  #: free ring around a table, for other groups (metres)
CHAIR_GAP = (0.05, 0.20)  #: gap between a chair's front edge and its table (metres), uniform
DISPLAY_INSET = 0.03  #: a display's footprint stays this far inside the table top (metres)
CAMERA_ZONE = 0.8  #: side of the free square at the room centre (metres)
MAX_COVERAGE = 0.45  #: largest fraction of the floor covered by footprints
TRIES_PER_OBJECT = 40  #: candidate positions tried per piece
MAX_GROUP_FAILURES = 8  #: groups that may fail to fit before a room is drawn again
#: Weights of the lead class of the next group (chairs and displays come with tables).
GROUP_WEIGHTS = {"table": 0.26, "cabinet": 0.16, "bookshelf": 0.15, "sofa": 0.12, "trashbin": 0.16,
                 "bathtub": 0.15}
#: Classes placed with their back against a wall.
WALL_CLASSES = ("cabinet", "bookshelf", "bathtub")
FLOOR_PALETTE = {"oak": (150, 110, 70), "birch": (195, 165, 125), "grey_tile": (160, 160, 155),
                 "blue_carpet": (105, 115, 135), "terracotta": (165, 95, 65)}
WALL_PALETTE = {"white": (236, 236, 230), "cream": (236, 226, 200), "pale_grey": (210, 212, 216),
                "pale_blue": (200, 214, 230), "sage": (200, 214, 194)}
_COLOR_JITTER = 6.0
_X_WALL_SHADE = 0.94  # walls at x = 0 and x = sx are this much darker

# Front direction (local -y) after q counter-clockwise quarter turns about +z.
_FRONT = ((0, -1), (1, 0), (0, 1), (-1, 0))


def front_direction(rotation_quarter_turns: int) -> tuple[int, int]:
    """The world (dx, dy) unit vector a piece's front faces after ``rotation_quarter_turns``
    counter-clockwise quarter turns (0: -y, 1: +x, 2: +y, 3: -x)."""
    q = rotation_quarter_turns
    if isinstance(q, bool) or not isinstance(q, numbers.Integral) or not 0 <= q <= 3:
        raise ValueError(f"rotation_quarter_turns={q!r} must be an integer in 0..3")
    return _FRONT[int(q)]


def _turns_facing(direction) -> int:
    return _FRONT.index(tuple(direction))


class RoomSamplingError(RuntimeError):
    """:func:`sample_room` could not place the requested objects within its bounded retries."""


# --- records ------------------------------------------------------------------------------------------------
@dataclass
class SceneObject:
    """One mesh of a room: its semantic class name, instance id (0 for stuff) and mesh.

    Attributes:
        name: class name of :mod:`priors3d.classes` (``"floor"``, ``"wall"`` or a thing class).
        instance_id: 0 for floor and walls, ``1..N`` for the objects.
        mesh: trimesh.Trimesh in world metres with uint8 RGBA vertex colours.
    """

    name: str
    instance_id: int
    mesh: trimesh.Trimesh

    @property
    def semantic_id(self) -> int:
        """Semantic id of :attr:`name` (:func:`priors3d.classes.class_by_name`)."""
        return class_by_name(self.name).id


def _check_rgb(value, name: str) -> tuple[int, int, int]:
    ok = (isinstance(value, (list, tuple, np.ndarray)) and len(value) == 3
          and all(isinstance(c, numbers.Integral) and not isinstance(c, bool) and 0 <= c <= 255 for c in value))
    if not ok:
        raise ValueError(f"{name}={value!r} must be three integers in 0..255 (RGB)")
    return tuple(int(c) for c in value)


@dataclass
class SceneSpec:
    """Everything needed to rebuild one room exactly; JSON-serialisable.

    Attributes:
        size: interior (sx, sy) in metres; the interior is ``[0, sx] x [0, sy]``.
        height: wall height in metres.
        floor_color, wall_color: RGB ints in 0..255.
        objects: the furniture, in instance order (instance id = index + 1).
        seed: the seed :func:`sample_room` drew the room with (``sample_room(seed, ...)`` with the same
            other arguments gives the same spec again); 0 for hand-made specs.
    """

    size: tuple[float, float]
    height: float
    floor_color: tuple[int, int, int]
    wall_color: tuple[int, int, int]
    objects: list = field(default_factory=list)
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.size, (list, tuple, np.ndarray)) or len(self.size) != 2:
            raise ValueError(f"size={self.size!r} must be two numbers (sx, sy) in metres")
        self.size = (check_positive("size[0]", self.size[0], "metres"), check_positive("size[1]", self.size[1], "metres"))
        self.height = check_positive("height", self.height, "metres")
        self.floor_color = _check_rgb(self.floor_color, "floor_color")
        self.wall_color = _check_rgb(self.wall_color, "wall_color")
        if not isinstance(self.objects, (list, tuple)):
            raise ValueError(f"objects must be a list of FurnitureSpec, got {type(self.objects).__name__}")
        for i, obj in enumerate(self.objects):
            if not isinstance(obj, FurnitureSpec):
                raise ValueError(f"objects[{i}] must be a FurnitureSpec, got {type(obj).__name__}")
        self.objects = list(self.objects)
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral) or self.seed < 0:
            raise ValueError(f"seed={self.seed!r} must be a non-negative integer")
        self.seed = int(self.seed)

    # -- geometry without meshes
    def object_boxes(self) -> np.ndarray:
        """(N, 6) float64 world boxes (xmin, ymin, zmin, xmax, ymax, zmax) of the objects, in instance order."""
        return np.array([obj.box() for obj in self.objects], dtype=np.float64).reshape(-1, 6)

    def camera_zone(self) -> tuple[float, float, float, float]:
        """The free square at the room centre (xmin, ymin, xmax, ymax) that :func:`sample_room` keeps
        clear of furniture (rule 9), so that a camera can stand there."""
        cx, cy, h = self.size[0] / 2, self.size[1] / 2, CAMERA_ZONE / 2
        return (cx - h, cy - h, cx + h, cy + h)

    # -- JSON
    def to_dict(self) -> dict:
        """Plain Python types only: ``json.dumps`` works on it; :meth:`from_dict` inverts it."""
        return {
            "size": [float(self.size[0]), float(self.size[1])],
            "height": float(self.height),
            "floor_color": [int(c) for c in self.floor_color],
            "wall_color": [int(c) for c in self.wall_color],
            "objects": [obj.to_dict() for obj in self.objects],
            "seed": int(self.seed),
        }

    @classmethod
    def from_dict(cls, data: dict) -> SceneSpec:
        """Inverse of :meth:`to_dict`; raises ValueError naming missing or unknown keys."""
        check_keys(data, {"size", "height", "floor_color", "wall_color", "objects", "seed"})
        return cls(
            size=tuple(data["size"]),
            height=data["height"],
            floor_color=tuple(data["floor_color"]),
            wall_color=tuple(data["wall_color"]),
            objects=[FurnitureSpec.from_dict(obj) for obj in data["objects"]],
            seed=data["seed"],
        )

    def to_json(self, **kwargs) -> str:
        """The spec as a JSON string (keys sorted, so equal specs give equal strings)."""
        return json.dumps(self.to_dict(), sort_keys=True, **kwargs)

    @classmethod
    def from_json(cls, text: str) -> SceneSpec:
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))


# --- building -------------------------------------------------------------------------------------------
def colored_box(lower, upper, rgb) -> trimesh.Trimesh:
    """A closed box spanning [lower, upper] (metres) with uniform uint8 RGBA vertex colour ``rgb``."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    mesh = trimesh.creation.box(extents=upper - lower)
    mesh.apply_translation((lower + upper) / 2)
    mesh.visual.vertex_colors = np.tile([*rgb, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    return mesh


def build_room(spec: SceneSpec) -> list[SceneObject]:
    """The room's meshes: floor, walls (stuff, instance id 0), then one mesh per object (ids 1..N).

    Args:
        spec: a :class:`SceneSpec` (e.g. from :func:`sample_room` or :meth:`SceneSpec.from_json`).
    Returns:
        list of :class:`SceneObject`: ``[floor, wall, objects...]``. Meshes have float64 vertices
        (V, 3) in world metres, int64 faces and uint8 RGBA vertex colours. The floor slab spans
        ``[-t, sx + t] x [-t, sy + t] x [-t, 0]`` and the four walls ``[0, height]`` in z just outside
        the interior (``t`` = :data:`WALL_THICKNESS`). The same spec gives identical meshes.
    """
    if not isinstance(spec, SceneSpec):
        raise TypeError(f"spec must be a SceneSpec, got {type(spec).__name__}")
    (sx, sy), sz, t = spec.size, spec.height, WALL_THICKNESS
    floor = colored_box((-t, -t, -t), (sx + t, sy + t, 0.0), spec.floor_color)
    x_wall = tuple(int(round(c * _X_WALL_SHADE)) for c in spec.wall_color)
    walls = trimesh.util.concatenate([
        colored_box((-t, -t, 0.0), (0.0, sy + t, sz), x_wall),
        colored_box((sx, -t, 0.0), (sx + t, sy + t, sz), x_wall),
        colored_box((0.0, -t, 0.0), (sx, 0.0, sz), spec.wall_color),
        colored_box((0.0, sy, 0.0), (sx, sy + t, sz), spec.wall_color),
    ])
    scene = [SceneObject("floor", 0, floor), SceneObject("wall", 0, walls)]
    scene += [SceneObject(obj.class_name, i + 1, build_furniture(obj)) for i, obj in enumerate(spec.objects)]
    return scene


# --- sampling helpers -----------------------------------------------------------------------------------------
def _overlap(a, b) -> bool:
    """Do two rectangles (xmin, ymin, xmax, ymax) overlap with positive area?"""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _grow(r, d: float):
    return (r[0] - d, r[1] - d, r[2] + d, r[3] + d)


def _front_strip(r, q: int, depth: float):
    dx, dy = _FRONT[q]
    if dx > 0:
        return (r[2], r[1], r[2] + depth, r[3])
    if dx < 0:
        return (r[0] - depth, r[1], r[0], r[3])
    if dy > 0:
        return (r[0], r[3], r[2], r[3] + depth)
    return (r[0], r[1] - depth, r[2], r[1])


def _area(r) -> float:
    return (r[2] - r[0]) * (r[3] - r[1])


@dataclass
class _Placed:
    footprint: tuple
    keep_free: list  # rectangles other groups' footprints must not overlap
    group: int


class _Layout:
    """The footprints placed so far and the tests of the module docstring's rules 1, 2 and 9."""

    def __init__(self, size):
        self.sx, self.sy = size
        cx, cy, h = self.sx / 2, self.sy / 2, CAMERA_ZONE / 2
        self.zone = (cx - h, cy - h, cx + h, cy + h)
        self.placed: list[_Placed] = []
        self.covered = 0.0

    def fits(self, footprint, keep_free, group: int) -> bool:
        x0, y0, x1, y1 = footprint
        if x0 < 0.0 or y0 < 0.0 or x1 > self.sx or y1 > self.sy:
            return False
        if _overlap(footprint, self.zone):
            return False
        if self.covered + _area(footprint) > MAX_COVERAGE * self.sx * self.sy:
            return False
        grown = _grow(footprint, CLEARANCE)
        for other in self.placed:
            if _overlap(grown, other.footprint):
                return False
            if other.group != group and (any(_overlap(footprint, r) for r in other.keep_free)
                                         or any(_overlap(other.footprint, r) for r in keep_free)):
                return False
        return True

    def add(self, footprint, keep_free, group: int) -> None:
        self.placed.append(_Placed(footprint, keep_free, group))
        self.covered += _area(footprint)


def _along(rng, lo: float, hi: float) -> float | None:
    """Uniform in [lo, hi]; None when the interval is empty."""
    if hi < lo:
        return None
    return float(rng.uniform(lo, hi)) if hi > lo else float(lo)


def _place_against_wall(spec: FurnitureSpec, layout: _Layout, rng, group: int) -> FurnitureSpec | None:
    """Rule 3: back against one of the four walls, front into the room."""
    sx, sy = layout.sx, layout.sy
    w, d = spec.params["width"], spec.params["depth"]
    for _ in range(TRIES_PER_OBJECT):
        wall = int(rng.integers(4))  # 0: y = 0, 1: x = sx, 2: y = sy, 3: x = 0
        if wall == 0:
            q, along = 2, _along(rng, w / 2, sx - w / 2)
            pos = None if along is None else (along, d / 2)
        elif wall == 1:
            q, along = 3, _along(rng, w / 2, sy - w / 2)
            pos = None if along is None else (sx - d / 2, along)
        elif wall == 2:
            q, along = 0, _along(rng, w / 2, sx - w / 2)
            pos = None if along is None else (along, sy - d / 2)
        else:
            q, along = 1, _along(rng, w / 2, sy - w / 2)
            pos = None if along is None else (d / 2, along)
        if pos is None:
            continue
        cand = replace(spec, position=pos, rotation_quarter_turns=q)
        fp = cand.footprint()
        keep = [_front_strip(fp, q, FRONT_ACCESS)]
        if layout.fits(fp, keep, group):
            layout.add(fp, keep, group)
            return cand
    return None


def _place_free(spec: FurnitureSpec, layout: _Layout, rng, group: int, kind: str) -> FurnitureSpec | None:
    """Rules 4, 7, 8: a table, sofa or trash bin anywhere on the floor."""
    sx, sy = layout.sx, layout.sy
    for _ in range(TRIES_PER_OBJECT):
        q = int(rng.integers(4))
        w, d = spec.params["width"], spec.params["depth"]
        hx, hy = (d / 2, w / 2) if q % 2 else (w / 2, d / 2)
        x, y = _along(rng, hx, sx - hx), _along(rng, hy, sy - hy)
        if x is None or y is None:
            continue
        if kind == "sofa":  # face the room centre: the quarter turn nearest to the direction
            dx, dy = sx / 2 - x, sy / 2 - y
            direction = ((1 if dx > 0 else -1), 0) if abs(dx) >= abs(dy) else (0, (1 if dy > 0 else -1))
            q = _turns_facing(direction)
            hx, hy = (d / 2, w / 2) if q % 2 else (w / 2, d / 2)
            if not (hx <= x <= sx - hx and hy <= y <= sy - hy):
                continue
        cand = replace(spec, position=(x, y), rotation_quarter_turns=q)
        fp = cand.footprint()
        if kind == "table":
            keep = [_grow(fp, TABLE_PASSAGE)]
        elif kind == "sofa":
            keep = [_front_strip(fp, q, FRONT_ACCESS)]
        else:
            keep = []
        if layout.fits(fp, keep, group):
            layout.add(fp, keep, group)
            return cand
    return None


# the four sides of a table, as the direction from the table towards a chair on that side
_SIDES = ((0, -1), (0, 1), (-1, 0), (1, 0))


def _place_chairs(table: FurnitureSpec, count: int, layout: _Layout, rng, group: int) -> tuple[list, list]:
    """Rule 5: up to ``count`` chairs, one per side, facing the table; those that do not fit are dropped.
    Returns the placed chairs and, for each, its side (direction from the table to the chair)."""
    tx0, ty0, tx1, ty1 = table.footprint()
    chairs, sides = [], []
    for side in rng.permutation(len(_SIDES))[:count]:
        out = _SIDES[int(side)]
        spec = sample_furniture("chair", rng)
        w, d = spec.params["width"], spec.params["depth"]
        q = _turns_facing((-out[0], -out[1]))  # the front faces back towards the table
        for _ in range(5):
            gap = float(rng.uniform(*CHAIR_GAP))
            if out[0] == 0:  # a chair on the -y or +y side: world size (w, d)
                x = _along(rng, tx0 + w / 2, tx1 - w / 2)
                y = ty0 - gap - d / 2 if out[1] < 0 else ty1 + gap + d / 2
            else:  # a chair on the -x or +x side: world size (d, w)
                y = _along(rng, ty0 + w / 2, ty1 - w / 2)
                x = tx0 - gap - d / 2 if out[0] < 0 else tx1 + gap + d / 2
            if x is None or y is None:
                break
            cand = replace(spec, position=(x, y), rotation_quarter_turns=q)
            fp = cand.footprint()
            if layout.fits(fp, [], group):
                layout.add(fp, [], group)
                chairs.append(cand)
                sides.append(out)
                break
    return chairs, sides


def _place_display(table: FurnitureSpec, chair_sides: list, rng) -> FurnitureSpec | None:
    """Rule 6: on the table top, within it, facing the first chair (else a random side)."""
    spec = sample_furniture("display", rng)
    tx0, ty0, tx1, ty1 = table.footprint()
    top = table.box()[5]
    first = _turns_facing(chair_sides[0]) if chair_sides else int(rng.integers(4))
    w, d = spec.params["width"], spec.params["depth"]
    for q in (first, (first + 2) % 4, (first + 1) % 4, (first + 3) % 4):
        hx, hy = (d / 2, w / 2) if q % 2 else (w / 2, d / 2)
        x = _along(rng, tx0 + DISPLAY_INSET + hx, tx1 - DISPLAY_INSET - hx)
        y = _along(rng, ty0 + DISPLAY_INSET + hy, ty1 - DISPLAY_INSET - hy)
        if x is not None and y is not None:
            return replace(spec, position=(x, y), rotation_quarter_turns=q, z_offset=top)
    return None


def _sample_color(rng, palette: dict) -> tuple[int, int, int]:
    names = sorted(palette)
    base = np.asarray(palette[names[int(rng.integers(len(names)))]], dtype=float)
    return tuple(int(c) for c in np.clip(np.rint(base + rng.normal(0.0, _COLOR_JITTER, 3)), 0, 255))


def _try_room(rng, n: int, size, height, leads: list, weights: np.ndarray, classes: set, shapes: dict):
    """One attempt at a room of exactly ``n`` objects; None when it falls short."""
    if size is None:
        size = (float(rng.uniform(*ROOM_SIZE_RANGE)), float(rng.uniform(*ROOM_SIZE_RANGE)))
    if height is None:
        height = float(rng.uniform(*WALL_HEIGHT_RANGE))
    floor_color, wall_color = _sample_color(rng, FLOOR_PALETTE), _sample_color(rng, WALL_PALETTE)
    layout = _Layout(size)
    objects, failures, group = [], 0, 0
    while len(objects) < n:
        if failures > MAX_GROUP_FAILURES:
            return None
        lead = leads[int(rng.choice(len(leads), p=weights))]
        spec = sample_furniture(lead, rng, shape=shapes.get(lead))
        group += 1
        if lead in WALL_CLASSES:
            placed = _place_against_wall(spec, layout, rng, group)
        else:
            placed = _place_free(spec, layout, rng, group, lead)
        if placed is None:
            failures += 1
            continue
        objects.append(placed)
        if lead != "table":
            continue
        remaining = n - len(objects)
        sides = []
        if "chair" in classes and remaining > 0:
            wanted = int(rng.integers(1, 5))
            chairs, sides = _place_chairs(placed, min(wanted, remaining), layout, rng, group)
            objects += chairs
        remaining = n - len(objects)
        if "display" in classes and remaining > 0 and rng.uniform() < 0.5:
            display = _place_display(placed, sides, rng)
            if display is not None:
                objects.append(display)
    return SceneSpec(size=size, height=height, floor_color=floor_color, wall_color=wall_color,
                     objects=objects)


def _check_num_objects(num_objects) -> tuple[int, int]:
    def is_int(v):
        return isinstance(v, numbers.Integral) and not isinstance(v, bool)

    if is_int(num_objects):
        num_objects = (num_objects, num_objects)
    if (not isinstance(num_objects, (tuple, list)) or len(num_objects) != 2 or not all(map(is_int, num_objects))
            or not 1 <= num_objects[0] <= num_objects[1]):
        raise ValueError(f"num_objects={num_objects!r} must be an integer >= 1 or a pair (lo, hi) of integers "
                         "with 1 <= lo <= hi")
    return int(num_objects[0]), int(num_objects[1])


def sample_room(seed, num_objects=(4, 12), *, size=None, height=None, classes=None, shapes=None,
                max_attempts: int = 20) -> SceneSpec:
    """Draw a furnished rectangular room by the rules of the module docstring.

    Args:
        seed: a non-negative int, or a ``numpy.random.Generator`` (advanced by one draw, which becomes the
            room's seed). The room depends only on this seed and the other arguments.
        num_objects: ``(lo, hi)``, inclusive, or one int: the number of objects N is uniform in it.
        size: optional fixed interior ``(sx, sy)``, each in :data:`ROOM_SIZE_RANGE`; drawn otherwise.
        height: optional fixed wall height in :data:`WALL_HEIGHT_RANGE`; drawn otherwise.
        classes: optional subset of :data:`priors3d.classes.THING_NAMES` allowed in the room; chairs and
            displays need ``"table"`` too. Default: all eight.
        shapes: optional ``{class: shape}``: every piece of that class is built with the shape's parts
            and sizes (:data:`~priors3d.synth.furniture.LOOKALIKES` lists the pairs, e.g.
            ``{"bookshelf": "cabinet"}``). The random stream then differs, so the same seed gives
            another room than without ``shapes``.
        max_attempts: how many times a room that falls short of N is drawn again.
    Returns:
        a :class:`SceneSpec` with N objects; build it with :func:`build_room`.
    Raises:
        ValueError: a bad argument (the message names it, its value and what was expected).
        RoomSamplingError: N objects could not be placed in ``max_attempts`` attempts.
    """
    if isinstance(seed, np.random.Generator):
        seed = int(seed.integers(0, 2**31 - 1))
    elif isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed={seed!r} must be a non-negative integer or a numpy.random.Generator")
    seed = int(seed)
    lo, hi = _check_num_objects(num_objects)
    if size is not None:
        if not isinstance(size, (tuple, list, np.ndarray)) or len(size) != 2:
            raise ValueError(f"size={size!r} must be a pair (sx, sy) of metres in {list(ROOM_SIZE_RANGE)}")
        size = (check_in_range("size[0]", size[0], *ROOM_SIZE_RANGE, unit="metres"),
                check_in_range("size[1]", size[1], *ROOM_SIZE_RANGE, unit="metres"))
    if height is not None:
        height = check_in_range("height", height, *WALL_HEIGHT_RANGE, unit="metres")
    if classes is None:
        classes = set(THING_NAMES)
    else:
        if isinstance(classes, str) or not all(isinstance(c, str) for c in classes):
            raise ValueError(f"classes={classes!r} must be a list of class names from {list(THING_NAMES)}")
        classes = set(classes)
        unknown = classes - set(THING_NAMES)
        if unknown or not classes:
            raise ValueError(f"classes={sorted(classes)!r} must be a non-empty subset of {list(THING_NAMES)}")
        if classes & {"chair", "display"} and "table" not in classes:
            raise ValueError(f"classes={sorted(classes)!r}: chairs and displays are only placed with tables; "
                             "expected 'table' among them")
    shapes = {} if shapes is None else shapes
    if not isinstance(shapes, dict) or not all((c, v) in LOOKALIKES for c, v in shapes.items()):
        raise ValueError(f"shapes={shapes!r} must be a dict {{class: shape}} of lookalike pairs; expected pairs "
                         f"of {[f'{c}: {v}' for c, v in LOOKALIKES]}")
    if isinstance(max_attempts, bool) or not isinstance(max_attempts, numbers.Integral) or max_attempts < 1:
        raise ValueError(f"max_attempts={max_attempts!r} must be a positive integer")
    leads = [c for c in GROUP_WEIGHTS if c in classes]
    weights = np.array([GROUP_WEIGHTS[c] for c in leads])
    weights = weights / weights.sum()

    rng = np.random.default_rng(seed)
    n = int(rng.integers(lo, hi + 1))
    for _ in range(int(max_attempts)):
        room = _try_room(rng, n, size, height, leads, weights, classes, shapes)
        if room is not None:
            room.seed = seed
            return room
    where = f"a {size[0]:.2f} x {size[1]:.2f} m room" if size is not None else "rooms of random size"
    raise RoomSamplingError(
        f"could not place num_objects={n} objects (classes {sorted(classes)}) in {where} within "
        f"max_attempts={max_attempts} attempts (seed={seed}); ask for fewer objects, a larger room or more classes")
