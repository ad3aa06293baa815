"""A small fixed demo room and a hand-held-like camera loop, for the first lessons, tests and the
fusion benchmark.

The room is 5 m x 5 m with 2.8 m walls and no ceiling (so a view from above shows the inside), floor
at z = 0, world z up, spanning [0, 5] x [0, 5] in x and y. It holds a table, a chair, a cabinet
against a wall and a trash bin, each as coloured trimesh meshes. Every mesh carries its semantic
class (:mod:`priors3d.classes`).
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..geometry import VoxelGrid, look_at
from .rooms import SceneObject, colored_box

__all__ = ["demo_room", "demo_grid", "demo_trajectory", "ROOM_SIZE"]

ROOM_SIZE = (5.0, 5.0, 2.8)


def _cylinder(centre_xy, radius, height, rgb) -> trimesh.Trimesh:
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=32)
    mesh.apply_translation((centre_xy[0], centre_xy[1], height / 2))
    mesh.visual.vertex_colors = np.tile([*rgb, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    return mesh


def _merge(parts) -> trimesh.Trimesh:
    return trimesh.util.concatenate(parts)


def demo_room() -> list[SceneObject]:
    """The demo room's meshes: floor, four walls (stuff) and four objects (things, ids 1..4)."""
    sx, sy, sz = ROOM_SIZE
    t = 0.1  # wall thickness, outside the room's interior
    floor = colored_box((-t, -t, -t), (sx + t, sy + t, 0.0), (150, 140, 120))
    walls = _merge([
        colored_box((-t, -t, 0), (0, sy + t, sz), (200, 200, 190)),
        colored_box((sx, -t, 0), (sx + t, sy + t, sz), (200, 200, 190)),
        colored_box((0, -t, 0), (sx, 0, sz), (190, 195, 200)),
        colored_box((0, sy, 0), (sx, sy + t, sz), (190, 195, 200)),
    ])
    wood = (150, 100, 60)
    table = _merge([colored_box((1.6, 2.0, 0.70), (3.0, 2.9, 0.75), wood)] + [
        colored_box((x, y, 0.0), (x + 0.06, y + 0.06, 0.70), wood) for x in (1.65, 2.89) for y in (2.05, 2.79)
    ])
    red = (170, 40, 40)
    chair = _merge([colored_box((2.05, 1.35, 0.42), (2.50, 1.80, 0.47), red),
                    colored_box((2.05, 1.30, 0.47), (2.50, 1.35, 0.95), red)] + [
        colored_box((x, y, 0.0), (x + 0.04, y + 0.04, 0.42), (60, 60, 60)) for x in (2.06, 2.45) for y in (1.36, 1.75)
    ])
    cabinet = _merge([colored_box((0.0, 3.6, 0.0), (0.5, 4.8, 1.1), (230, 230, 225)),
                      colored_box((0.5, 3.7, 0.5), (0.53, 3.75, 0.7), (80, 80, 80)),
                      colored_box((0.5, 4.65, 0.5), (0.53, 4.7, 0.7), (80, 80, 80))])
    trash = _cylinder((4.4, 0.6), 0.18, 0.45, (60, 120, 70))
    return [
        SceneObject("floor", 0, floor),
        SceneObject("wall", 0, walls),
        SceneObject("table", 1, table),
        SceneObject("chair", 2, chair),
        SceneObject("cabinet", 3, cabinet),
        SceneObject("trashbin", 4, trash),
    ]


def demo_trajectory(num_frames: int, radius: float = 1.4, height: float = 1.5, seed: int = 0) -> np.ndarray:
    """Camera-to-world poses of a person walking once around the room centre, looking outwards
    and slightly down at the furniture, with small random wobble (seeded).

    Returns (num_frames, 4, 4) float64.
    """
    if int(num_frames) != num_frames or num_frames < 1:
        raise ValueError(f"num_frames={num_frames!r} must be a positive integer")
    rng = np.random.default_rng(seed)
    cx, cy = ROOM_SIZE[0] / 2, ROOM_SIZE[1] / 2
    poses = []
    for i in range(int(num_frames)):
        a = 2 * np.pi * i / num_frames
        eye = np.array([cx + radius * np.cos(a), cy + radius * np.sin(a), height]) + rng.normal(0, 0.03, 3)
        look = a + 2.4 + rng.normal(0, 0.05)  # across the room, past the centre
        target = np.array([cx + 1.8 * np.cos(look), cy + 1.8 * np.sin(look), 0.6 + rng.normal(0, 0.05)])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def demo_grid(voxel_size: float = 0.04, margin_voxels: int = 3) -> VoxelGrid:
    """A grid over the demo room with ``margin_voxels`` beyond the floor and walls on every side, so
    that the surfaces at the room's boundary have voxels on both sides (a zero crossing)."""
    margin = margin_voxels * voxel_size
    return VoxelGrid.from_bounds((-margin,) * 3, np.asarray(ROOM_SIZE) + margin, voxel_size)
