"""The one table of semantic classes used everywhere in priors3d.

Semantic ids (per voxel, per pixel, in files):

- ``0`` is ``void``: no surface, unobserved or unlabelled. It is never predicted as a class.
- ``1`` ``wall`` and ``2`` ``floor`` are *stuff*: they get semantic labels but no instances.
- ``3..10`` are the eight *thing* classes of RevealNet / Scan2CAD (dissertation Section 4.5):
  display, table, bathtub, trashbin, sofa, chair, cabinet, bookshelf.

Detectors work with the contiguous *thing index* ``0..7`` (the order of :data:`THING_NAMES`);
:func:`thing_index` and :func:`semantic_id` convert between the two numberings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "SemanticClass",
    "CLASSES",
    "VOID_ID",
    "THING_NAMES",
    "STUFF_NAMES",
    "NUM_THINGS",
    "THING_IDS",
    "class_by_name",
    "thing_index",
    "semantic_id",
    "color_table",
]


@dataclass(frozen=True)
class SemanticClass:
    """One row of the class table.

    Attributes:
        id: semantic id (0 = void).
        name: lower-case name.
        color: RGB in [0, 255] used by every figure and 3D view.
        is_thing: True for object classes with instances, False for stuff and void.
    """

    id: int
    name: str
    color: tuple[int, int, int]
    is_thing: bool


CLASSES: tuple[SemanticClass, ...] = (
    SemanticClass(0, "void", (0, 0, 0), False),
    SemanticClass(1, "wall", (174, 199, 232), False),
    SemanticClass(2, "floor", (152, 223, 138), False),
    SemanticClass(3, "display", (31, 119, 180), True),
    SemanticClass(4, "table", (255, 127, 14), True),
    SemanticClass(5, "bathtub", (44, 160, 44), True),
    SemanticClass(6, "trashbin", (214, 39, 40), True),
    SemanticClass(7, "sofa", (148, 103, 189), True),
    SemanticClass(8, "chair", (140, 86, 75), True),
    SemanticClass(9, "cabinet", (227, 119, 194), True),
    SemanticClass(10, "bookshelf", (188, 189, 34), True),
)

VOID_ID = 0
THING_NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES if c.is_thing)
STUFF_NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES if not c.is_thing and c.id != VOID_ID)
NUM_THINGS = len(THING_NAMES)
#: Semantic ids of the thing classes (the ones that form instances), in thing-index order.
THING_IDS: tuple[int, ...] = tuple(c.id for c in CLASSES if c.is_thing)

_BY_NAME = {c.name: c for c in CLASSES}


def class_by_name(name: str) -> SemanticClass:
    """Return the class called ``name``; raises ValueError listing the valid names."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ValueError(f"name={name!r} is not a class; expected one of {sorted(_BY_NAME)}") from None


def thing_index(sem_id: int) -> int:
    """Semantic id of a thing class (3..10) -> contiguous thing index (0..7)."""
    if sem_id not in THING_IDS:
        raise ValueError(f"sem_id={sem_id} is not a thing class; expected one of {THING_IDS}")
    return THING_IDS.index(sem_id)


def semantic_id(thing_idx: int) -> int:
    """Contiguous thing index (0..7) -> semantic id (3..10)."""
    if not 0 <= thing_idx < NUM_THINGS:
        raise ValueError(f"thing_idx={thing_idx} out of range; expected 0..{NUM_THINGS - 1}")
    return THING_IDS[thing_idx]


def color_table() -> np.ndarray:
    """Colours indexed by semantic id: (len(CLASSES), 3) uint8 array, row i = colour of id i."""
    return np.array([c.color for c in CLASSES], dtype=np.uint8)
