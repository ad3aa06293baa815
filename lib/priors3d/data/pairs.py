"""Pre-training samples of Contrastive Scene Contexts (Section 5.6): the two views of a frame pair,
augmented and coloured, with their point matches.

A scan's frame pairs (:func:`~priors3d.data.prepare.scan_frame_pairs`: at least 30 % of one frame's points
on the other's surface) are the training items. Item ``(pair, seed)`` gives, per view, the frame's points
moved by a random rigid transform of its own and their colours, and the matches between the views, as the
public pre-training's data loader does:

- **Colour** of a frame point: the pixel of its own frame it projects to (the frame clouds are
  back-projected from that frame's depth, then averaged per cell, so the point lands on or beside the
  pixels it came from), as RGB / 255 - 0.5, with a small random colour jitter.
- **Augmentation**, independently per view: rotations about x and y within +-pi/64 and about z within
  +-pi, multiplied in a random order, then a translation that centres the cloud (the public loader's
  ``sample_random_trans_z``).
- **Matches**: for every point of view 0, the points of view 1 within ``match_radius`` (1.5 point spacings,
  the public code's 1.5 voxels) in the world frame; one of them is chosen uniformly at random.

The views stay point clouds here; the model voxelises them (:func:`priors3d.nn.sparse.voxelize`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..geometry.camera import invert_pose, project_points, transform_points
from ..validation import check_positive
from .prepare import MIN_OVERLAP, FramePair, frame_point_spacing, scan_frame_pairs
from .scan import Scan

__all__ = ["MATCH_RADIUS_SPACINGS", "MAX_TILT", "PairSample", "frame_colors", "frame_labels", "frame_instances",
           "random_view_transform", "augmented_frame", "match_points", "FramePairDataset"]

#: Matching radius in point spacings (the public code: 1.5 voxels).
MATCH_RADIUS_SPACINGS = 1.5
#: Largest tilt about x and y of a view's random rotation (the public loader: pi / 64).
MAX_TILT = np.pi / 64


@dataclass
class PairSample:
    """One pre-training item: two augmented views of overlapping frames and their matches.

    Attributes:
        points: two (P_v, 3) float32 arrays, the views' points after their own random transform (metres).
        colors: two (P_v, 3) float32 arrays, RGB / 255 - 0.5 after jitter.
        world: two (P_v, 3) float32 arrays, the same points in the world frame (for the scene-context
            partitions, which the public code computes in the un-augmented frame).
        matches: (K, 2) int64 rows (point of view 0, its chosen match in view 1).
        scan: the scan's name; frames: the pair's frame indices (i, j).
    """

    points: tuple
    colors: tuple
    world: tuple
    matches: np.ndarray
    scan: str
    frames: tuple

    def to(self, device) -> "PairSample":
        """The sample itself: its arrays stay numpy and the model moves what it builds from them to its own
        device (:func:`priors3d.models.csc.pair_views`); here so that trainers treat every item alike."""
        return self


def frame_colors(scan: Scan, n: int) -> np.ndarray:
    """(P_n, 3) uint8 colour of each point of frame ``n``'s cloud: the pixel of frame ``n`` it projects to
    (nearest pixel centre, clamped to the image)."""
    points = scan.frame_points(n).astype(np.float64)
    if len(points) == 0:
        return np.zeros((0, 3), np.uint8)
    uv, _ = project_points(transform_points(points, invert_pose(scan.poses[n])), scan.intrinsics)
    height, width = scan.color.shape[1:3]
    cols = np.clip(np.floor(uv[:, 0] + 0.5), 0, width - 1).astype(np.int64)
    rows = np.clip(np.floor(uv[:, 1] + 0.5), 0, height - 1).astype(np.int64)
    return scan.color[n][rows, cols]


def _nearest_labelled_voxel(scan: Scan, n: int) -> tuple[np.ndarray, np.ndarray]:
    """For each point of frame ``n``'s cloud, the (3,) index of the nearest voxel with a semantic label
    within one voxel size: (P_n,) bool found, (F, 3) int64 indices of the found points' voxels."""
    points = scan.frame_points(n).astype(np.float64)
    labelled = np.argwhere(scan.semantic > 0)
    if len(points) == 0 or len(labelled) == 0:
        return np.zeros(len(points), bool), np.zeros((0, 3), np.int64)
    distance, nearest = cKDTree(scan.grid.index_centers(labelled)).query(
        points, distance_upper_bound=float(scan.grid.voxel_size))
    found = np.isfinite(distance)
    return found, labelled[nearest[found]]


def frame_labels(scan: Scan, n: int) -> np.ndarray:
    """(P_n,) int64 semantic id of each point of frame ``n``'s cloud: the id of the nearest labelled voxel
    centre of ``scan.semantic`` within one voxel size, 0 (void) where there is none. Pre-training never reads
    labels; the linear probe of the pre-trained features does."""
    found, voxels = _nearest_labelled_voxel(scan, n)
    labels = np.zeros(len(found), np.int64)
    labels[found] = scan.semantic[tuple(voxels.T)]
    return labels


def frame_instances(scan: Scan, n: int) -> np.ndarray:
    """(P_n,) int64 instance id of each point of frame ``n``'s cloud: ``scan.instance`` at the same nearest
    labelled voxel as :func:`frame_labels`, 0 where that voxel belongs to no instance (walls, floor) or there
    is none. For the instance read-out of the pre-trained features."""
    found, voxels = _nearest_labelled_voxel(scan, n)
    ids = np.zeros(len(found), np.int64)
    ids[found] = scan.instance[tuple(voxels.T)]
    return ids


def _rotation(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def random_view_transform(points: np.ndarray, rng: np.random.Generator, max_tilt: float = MAX_TILT) -> np.ndarray:
    """(4, 4) random rigid transform of one view: rotations about x and y within +-``max_tilt`` and about z
    within +-pi, multiplied in a random order, then the translation that moves the rotated cloud's
    centroid to the origin. points: (P, 3) the view's world points."""
    factors = [_rotation(0, rng.uniform(-max_tilt, max_tilt)), _rotation(1, rng.uniform(-max_tilt, max_tilt)),
               _rotation(2, rng.uniform(-np.pi, np.pi))]
    rotation = np.eye(3)
    for k in rng.permutation(3):
        rotation = factors[k] @ rotation
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = -(points @ rotation.T).mean(0) if len(points) else 0.0
    return transform


def augmented_frame(scan: Scan, n: int, rng: np.random.Generator, color_jitter: float,
                    augment: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``n``'s cloud as a training view: (P, 3) float32 points moved by :func:`random_view_transform`
    (unmoved without ``augment``), (P, 3) float32 colours RGB / 255 - 0.5 shifted by a jitter of standard
    deviation ``color_jitter`` (drawn after the transform), the (P, 3) float64 world points and the (4, 4)
    transform (world to view)."""
    xyz = scan.frame_points(n).astype(np.float64)
    transform = random_view_transform(xyz, rng) if augment else np.eye(4)
    shift = rng.normal(0.0, color_jitter, 3) if color_jitter else 0.0
    rgb = np.clip(frame_colors(scan, n) / 255.0 + shift, 0.0, 1.0) - 0.5
    return transform_points(xyz, transform).astype(np.float32), rgb.astype(np.float32), xyz, transform


def match_points(points0: np.ndarray, points1: np.ndarray, radius: float, rng: np.random.Generator) -> np.ndarray:
    """(K, 2) int64 matches: each point of ``points0`` (P0, 3) with at least one point of ``points1`` (P1, 3)
    within ``radius`` (inclusive, same frame and units), and one of those chosen uniformly at random;
    rows sorted by the view-0 index."""
    radius = check_positive("radius", radius)
    if len(points0) == 0 or len(points1) == 0:
        return np.zeros((0, 2), np.int64)
    neighbours = cKDTree(points1).query_ball_point(points0, r=radius)
    rows = [(a, hits[rng.integers(len(hits))]) for a, hits in enumerate(neighbours) if hits]
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


class FramePairDataset(torch.utils.data.Dataset):
    """The frame pairs of a list of scans as pre-training items (:class:`PairSample`).

    Item ``i`` of epoch ``e`` is pair ``i`` (in scan order, then by frames) with its augmentation, jitter and
    match choice drawn with the seed ``(seed, e, i)``: reproducible, and resumable through
    :func:`~priors3d.train.loop.dataset_item` (call :meth:`set_epoch` before each epoch).

    Args:
        scans: the :class:`Scan` records, each with per-frame point clouds.
        min_overlap: least overlap of a pair (Section 5.6: 0.3).
        match_radius: metres; default 1.5 x the scans' point spacing (:func:`frame_point_spacing`).
        augment: apply the random view transforms (False: both views in the world frame).
        color_jitter: standard deviation of the per-view colour shift added to RGB / 255 (the public loader
            jitters colours too).
        seed: base seed.
    """

    def __init__(self, scans: Sequence[Scan], min_overlap: float = MIN_OVERLAP, match_radius: float | None = None,
                 augment: bool = True, color_jitter: float = 0.05, seed: int = 0):
        if len(scans) == 0:
            raise ValueError("scans is empty; expected at least one Scan")
        self.scans = list(scans)
        spacing = frame_point_spacing(self.scans[0])
        self.match_radius = check_positive("match_radius", MATCH_RADIUS_SPACINGS * spacing
                                           if match_radius is None else match_radius)
        self.augment = bool(augment)
        self.color_jitter = float(color_jitter)
        if self.color_jitter < 0:
            raise ValueError(f"color_jitter={color_jitter!r} must be >= 0")
        self.seed = int(seed)
        self.epoch = 0
        self.pairs: list[tuple[int, FramePair]] = [(s, pair) for s, scan in enumerate(self.scans)
                                                   for pair in scan_frame_pairs(scan, min_overlap=min_overlap)]
        if not self.pairs:
            raise ValueError(f"no frame pair of the {len(self.scans)} scans overlaps by min_overlap={min_overlap}")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> PairSample:
        if not 0 <= index < len(self):
            raise IndexError(f"index={index} out of range for {len(self)} pairs")
        rng = np.random.default_rng([self.seed, self.epoch, index])
        s, pair = self.pairs[index]
        scan = self.scans[s]
        points, colors, world = [], [], []
        for n in (pair.i, pair.j):
            moved, rgb, xyz, _ = augmented_frame(scan, n, rng, self.color_jitter, self.augment)
            points.append(moved)
            colors.append(rgb)
            world.append(xyz.astype(np.float32))
        matches = match_points(world[0].astype(np.float64), world[1].astype(np.float64), self.match_radius, rng)
        return PairSample(tuple(points), tuple(colors), tuple(world), matches, scan.name, (pair.i, pair.j))
