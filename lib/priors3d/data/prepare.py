"""Training data preparation: frame pairs for Contrastive Scene Contexts, and training chunks.

Two recipes of the dissertation turn a :class:`~priors3d.data.scan.Scan` into training samples:

**Frame pairs (Section 5.6).** Contrastive Scene Contexts pre-trains on pairs of partial views of the
same room. Each frame's depth is back-projected and moved into world coordinates; a pair of frames is
kept when enough of their points lie on the same surface, i.e. when at least ``min_overlap`` (30% in the
dissertation) of the points of one frame find a point of the other within a small distance (2.5 cm in
the dissertation). The matched points are the pair's correspondences, the positives of the contrastive
loss. :func:`overlap_ratios`, :func:`correspondences`, :func:`frame_pairs` and :func:`scan_frame_pairs`
implement this; :func:`pair_threshold` scales the distance with the point spacing of the frame clouds
(their downsampling cell, :func:`frame_point_spacing`, not the coarser TSDF grid voxel).

**Training chunks (Section 4.5.1).** 3D-SIS and RevealNet train on random crops of fixed physical size
(4.5 m x 4.5 m in the floor plane, the full height here), keep only the objects with at least 50% of their
complete geometry inside the crop, and attach at most 5 RGB-D frames, chosen greedily so that they see
as much of the crop's object geometry as possible. :func:`coverage_matrix`, :func:`frame_coverage`,
:func:`select_frames`, :func:`make_chunk`, :func:`chunk_window` and :func:`random_chunk` implement this.

**2D labels for the frames (Section 3.5.1).** The 2D encoder whose features 3D-SIS back-projects is
pre-trained on per-pixel semantic labels. A scan stores labels only in 3D, so
:func:`frame_semantic_labels` derives them the way ScanNet derives its 2D labels from its 3D
annotation: back-project each depth pixel and read the label of the voxel it lands in.

Everything runs on numpy / scipy on the CPU, vectorised over points and voxels (the only Python loops are
over frames and frame pairs); the coverage test is :func:`priors3d.geometry.projection.voxel_pixels`, the
visibility rule the back-projection layer uses too (torch, on the CPU here).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..classes import THING_NAMES, thing_index
from ..geometry.camera import unproject_depth
from ..geometry.grid import VoxelGrid
from ..geometry.projection import check_depth_tolerance, voxel_pixels
from ..validation import check_fraction, check_int, check_positive
from .scan import Scan

__all__ = [
    "DISSERTATION_PAIR_THRESHOLD_M",
    "DISSERTATION_POINT_SPACING_M",
    "MIN_OVERLAP",
    "CHUNK_SIZE_M",
    "MAX_CHUNK_FRAMES",
    "FramePair",
    "pair_threshold",
    "frame_point_spacing",
    "overlap_ratios",
    "correspondences",
    "frame_pairs",
    "scan_frame_pairs",
    "coverage_matrix",
    "frame_coverage",
    "select_frames",
    "make_chunk",
    "chunk_window",
    "random_chunk",
    "chunk_view_coverage",
    "LABEL_FILL_VOXELS",
    "frame_semantic_labels",
]

#: Matching distance of Section 5.6 (2.5 cm) ...
DISSERTATION_PAIR_THRESHOLD_M = 0.025
#: ... used on point clouds quantised at 2 cm.
DISSERTATION_POINT_SPACING_M = 0.02
#: Least share of matched points for a frame pair to be kept (Section 5.6: "at least 30% overlaps").
MIN_OVERLAP = 0.3
#: Physical chunk size (x, y, z) in metres; Section 4.5.1 uses 4.5 m x 4.5 m in the floor plane
#: (and 2.25 m in height); None keeps the scan's full extent along that axis.
CHUNK_SIZE_M = (4.5, 4.5, None)
#: At most this many RGB-D frames per training chunk (Section 4.5.1).
MAX_CHUNK_FRAMES = 5


# --- validation helpers ---------------------------------------------------------------------------
def _cloud(name: str, points) -> np.ndarray:
    if hasattr(points, "detach"):  # torch tensor
        points = points.detach().cpu().numpy()
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an (N, 3) array of numbers, got {type(points).__name__}") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


# --- frame pairs (Section 5.6) ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FramePair:
    """Two overlapping frames of one scan, a training sample of Contrastive Scene Contexts (Section 5.6).

    Attributes:
        i, j: frame indices, ``i < j``.
        overlap: max(share of frame i's points matched in frame j, share of frame j's points matched in
            frame i), in [0, 1]; see :func:`overlap_ratios`.
        correspondences: (K, 2) int64; row ``(a, b)`` says that point ``a`` of frame i has point ``b`` of
            frame j as its nearest neighbour, at most the matching threshold away. Each point of frame i
            appears at most once; K = number of matched points of frame i.
    """

    i: int
    j: int
    overlap: float
    correspondences: np.ndarray


def pair_threshold(voxel_size: float) -> float:
    """Matching distance (metres) for frame pairs whose point clouds are spaced ``voxel_size`` apart.

    Section 5.6 matches points within 2.5 cm on clouds quantised at 2 cm, i.e. at 1.25 point spacings.
    We keep that ratio: ``pair_threshold(v) = 0.025 * v / 0.02 = 1.25 * v``. The reason to scale is that
    two views of one surface, each sampled at spacing v, place their points up to about v apart even
    where they see exactly the same surface; a fixed 2.5 cm on 5 cm synthetic voxels would call most of
    a truly shared surface "not overlapping", while on 1 cm clouds it would match points across small
    gaps. A threshold of a little more than one spacing means "the same surface element". (The public
    PointContrast preprocessing uses the same idea: 1.5 x its 5 cm downsampling voxel.)

    Args:
        voxel_size: point spacing in metres (> 0): the cell the frame clouds were downsampled at
            (:func:`frame_point_spacing` reads it from a scan), not the scan's TSDF grid voxel.
    Returns:
        threshold in metres (float); ``pair_threshold(0.02) == 0.025``.
    """
    voxel_size = check_positive("voxel_size", voxel_size)
    return DISSERTATION_PAIR_THRESHOLD_M * voxel_size / DISSERTATION_POINT_SPACING_M


def _nearest_within(tree: cKDTree, query: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """For each query point: (matched (N,) bool, index (N,) int64 of its nearest tree point, -1 if none
    within ``threshold``; the threshold is inclusive)."""
    if len(query) == 0 or tree.n == 0:
        return np.zeros(len(query), bool), np.full(len(query), -1, np.int64)
    # cKDTree only reports neighbours within distance_upper_bound; nudge it up by one ulp so a point at
    # exactly ``threshold`` is found, then apply the inclusive test ourselves.
    dist, idx = tree.query(query, k=1, distance_upper_bound=float(np.nextafter(threshold, np.inf)))
    matched = dist <= threshold
    return matched, np.where(matched, idx, -1).astype(np.int64)


def overlap_ratios(points_a, points_b, threshold_m: float) -> tuple[float, float]:
    """Shares of two point clouds that lie on their common surface (Section 5.6).

    Args:
        points_a: (Na, 3) world points of one frame (float).
        points_b: (Nb, 3) world points of another frame.
        threshold_m: matching distance in metres (> 0, inclusive).
    Returns:
        (share_a, share_b): share_a = (number of points of A with a point of B within ``threshold_m``) /
        Na, share_b the same with A and B swapped; 0.0 for an empty cloud. The two differ when the
        clouds have different densities or extents; :func:`frame_pairs` scores a pair with the larger.
    """
    a, b = _cloud("points_a", points_a), _cloud("points_b", points_b)
    threshold_m = check_positive("threshold_m", threshold_m)
    ta, tb = cKDTree(a), cKDTree(b)
    ma, _ = _nearest_within(tb, a, threshold_m)
    mb, _ = _nearest_within(ta, b, threshold_m)
    return (float(ma.mean()) if len(a) else 0.0), (float(mb.mean()) if len(b) else 0.0)


def correspondences(points_a, points_b, threshold_m: float) -> np.ndarray:
    """Point correspondences between two frames, as Section 5.6 stores them.

    For each point of A, its nearest neighbour in B, kept when it is at most ``threshold_m`` away.

    Args:
        points_a: (Na, 3) world points; points_b: (Nb, 3) world points; threshold_m: metres (> 0).
    Returns:
        (K, 2) int64 rows ``(index into A, index into B)``, sorted by the A index; K <= Na.
    """
    a, b = _cloud("points_a", points_a), _cloud("points_b", points_b)
    threshold_m = check_positive("threshold_m", threshold_m)
    matched, idx = _nearest_within(cKDTree(b), a, threshold_m)
    rows = np.nonzero(matched)[0]
    return np.stack([rows, idx[rows]], 1).astype(np.int64).reshape(-1, 2)


def frame_pairs(points_per_frame: Sequence, threshold_m: float, min_overlap: float = MIN_OVERLAP) -> list[FramePair]:
    """All overlapping frame pairs of a scan, with their correspondences (Section 5.6).

    For every pair ``i < j`` the overlap is ``max(share_i, share_j)`` of :func:`overlap_ratios`: the share
    of frame i's points that have a point of frame j within ``threshold_m``, or the other way round,
    whichever is larger (as the public PointContrast preprocessing does). Taking the larger direction
    keeps a pair in which a close-up view lies entirely inside a wide view, even though the wide view
    shares only a small part of its points. Pairs with ``overlap >= min_overlap`` (and > 0) are kept. Frames with
    no points never pair. Pairs whose bounding boxes (grown by the threshold) are disjoint are skipped
    without a search.

    Args:
        points_per_frame: sequence of N arrays, each (N_i, 3) float world points (metres) of one frame.
        threshold_m: matching distance in metres (> 0, inclusive); see :func:`pair_threshold`.
        min_overlap: least overlap in [0, 1] (default 0.3, "at least 30% overlaps").
    Returns:
        list of :class:`FramePair`, ordered by (i, j); each pair's correspondences run from frame i to
        frame j (see :func:`correspondences`).
    """
    if isinstance(points_per_frame, np.ndarray) or not isinstance(points_per_frame, Sequence):
        raise ValueError("points_per_frame must be a list (or tuple) of (N_i, 3) arrays, one per frame, "
                         f"got {type(points_per_frame).__name__}")
    clouds = [_cloud(f"points_per_frame[{n}]", p) for n, p in enumerate(points_per_frame)]
    threshold_m = check_positive("threshold_m", threshold_m)
    min_overlap = check_fraction("min_overlap", min_overlap)
    trees = [cKDTree(c) for c in clouds]
    lows = [c.min(0) - threshold_m if len(c) else None for c in clouds]
    highs = [c.max(0) + threshold_m if len(c) else None for c in clouds]
    pairs = []
    for i in range(len(clouds)):
        if not len(clouds[i]):
            continue
        for j in range(i + 1, len(clouds)):
            if not len(clouds[j]) or (lows[i] > highs[j]).any() or (lows[j] > highs[i]).any():
                continue
            mi, idx_i = _nearest_within(trees[j], clouds[i], threshold_m)
            mj, _ = _nearest_within(trees[i], clouds[j], threshold_m)
            overlap = max(float(mi.mean()), float(mj.mean()))
            if overlap < min_overlap or overlap == 0.0:
                continue
            rows = np.nonzero(mi)[0]
            corr = np.stack([rows, idx_i[rows]], 1).astype(np.int64).reshape(-1, 2)
            pairs.append(FramePair(i, j, overlap, corr))
    return pairs


#: Where a scan's ``meta`` records the cell its frame clouds were downsampled at: synthetic scans
#: (``priors3d.synth.build``, ``meta["config"]``) and ScanNet scans (``meta["settings"]``).
_POINT_SPACING_KEYS = (("config", "point_voxel_size"), ("settings", "point_voxel_size"))


def frame_point_spacing(scan: Scan) -> float:
    """The point spacing of a scan's frame clouds: the downsampling cell (metres) they were made with.

    The per-frame clouds are voxel-downsampled at their own cell (``point_voxel_size``: 4 cm in the
    "compact" preset, 8 cm in "tiny"), finer than the TSDF grid (8 cm, 12 cm), so the grid's voxel size
    is not their spacing. The cell is read from ``scan.meta["config"]["point_voxel_size"]`` (synthetic
    scans) or ``scan.meta["settings"]["point_voxel_size"]`` (ScanNet scans).

    Args:
        scan: a :class:`Scan`.
    Returns:
        spacing in metres (float > 0).
    Raises:
        ValueError when the scan records no spacing (or a non-positive one); pass ``threshold_m`` to
        :func:`scan_frame_pairs` for such scans.
    """
    if not isinstance(scan, Scan):
        raise ValueError(f"scan must be a Scan, got {type(scan).__name__}")
    meta = scan.meta if isinstance(scan.meta, dict) else {}
    for section, key in _POINT_SPACING_KEYS:
        block = meta.get(section)
        if isinstance(block, dict) and block.get(key) is not None:
            return check_positive(f"scan {scan.name!r} meta[{section!r}][{key!r}]", block[key])
    raise ValueError(f"scan {scan.name!r} records no point spacing of its frame clouds (expected "
                     "meta['config']['point_voxel_size'] or meta['settings']['point_voxel_size']); pass "
                     "threshold_m, e.g. pair_threshold(<downsampling cell in metres>)")


def scan_frame_pairs(scan: Scan, threshold_m: float | None = None, min_overlap: float = MIN_OVERLAP) -> list[FramePair]:
    """:func:`frame_pairs` on the scan's per-frame point clouds (``scan.frame_points(n)``, Section 5.6).

    Args:
        scan: a :class:`Scan` with ``points`` / ``point_offsets``.
        threshold_m: matching distance in metres; default ``pair_threshold(frame_point_spacing(scan))``,
            1.25 x the spacing of the frame clouds (their downsampling cell, recorded in ``scan.meta``;
            not the TSDF grid's voxel size, which is coarser). Required for scans that record no spacing.
        min_overlap: least overlap in [0, 1] (default 0.3).
    Returns:
        list of :class:`FramePair`; correspondence indices point into ``scan.frame_points(i)`` and
        ``scan.frame_points(j)``.
    """
    if not isinstance(scan, Scan):
        raise ValueError(f"scan must be a Scan, got {type(scan).__name__}")
    if scan.points is None:
        raise ValueError(f"scan {scan.name!r} carries no per-frame point clouds (points is None)")
    if threshold_m is None:
        threshold_m = pair_threshold(frame_point_spacing(scan))
    return frame_pairs([scan.frame_points(n) for n in range(scan.num_frames)], threshold_m, min_overlap)


# --- frame coverage and greedy selection (Section 4.5.1) ------------------------------------------------
def _voxel_mask(scan: Scan, voxel_mask) -> np.ndarray:
    if hasattr(voxel_mask, "detach"):
        voxel_mask = voxel_mask.detach().cpu().numpy()
    mask = np.asarray(voxel_mask)
    if mask.shape != tuple(scan.grid.shape):
        raise ValueError(f"voxel_mask must have the grid's shape {tuple(scan.grid.shape)}, got {mask.shape}")
    if mask.dtype != np.bool_:
        raise ValueError(f"voxel_mask must be a bool array, got dtype {mask.dtype}")
    return mask


def coverage_matrix(scan: Scan, voxel_mask, depth_tolerance: float | None = None) -> np.ndarray:
    """Which frame sees which voxel of a mask: the voxel-to-pixel coverage of Section 4.5.1.

    Voxel ``v`` (its centre) counts as seen by frame ``n`` when it lies in front of the camera
    (camera-frame z > 0), projects inside the image (pixel ``floor(u + 0.5), floor(v + 0.5)``, pixel
    centres at integers, as :mod:`priors3d.geometry.camera`), that pixel has a depth measurement, and the
    voxel's depth agrees with it: ``|z_voxel - depth| <= depth_tolerance``. A voxel behind the measured
    surface is occluded; one clearly in front of it lies in observed free space; neither counts. This is
    ``voxel_pixels(...) >= 0`` of :mod:`priors3d.geometry.projection`, the rule of the back-projection
    layer (Section 3.5.1), so a chunk's frames are picked by the same visibility its features get.

    Args:
        scan: a :class:`Scan` with N frames (``depth`` (N, H, W), ``poses``, ``intrinsics``).
        voxel_mask: (X, Y, Z) bool on ``scan.grid``, e.g. the union of the complete object masks.
        depth_tolerance: metres (> 0); default one voxel edge, ``scan.grid.voxel_size``: a surface voxel's
            centre lies within half a voxel diagonal (0.87 voxels) of the surface it contains.
    Returns:
        (N, V) bool, V = ``voxel_mask.sum()``, columns in the order of ``np.argwhere(voxel_mask)``.
    """
    if not isinstance(scan, Scan):
        raise ValueError(f"scan must be a Scan, got {type(scan).__name__}")
    mask = _voxel_mask(scan, voxel_mask)
    idx = np.argwhere(mask)
    if scan.num_frames == 0:  # such a scan may have no intrinsics
        check_depth_tolerance(depth_tolerance, None)
        return np.zeros((0, len(idx)), dtype=bool)
    pixels = voxel_pixels(scan.depth, scan.poses, scan.intrinsics, scan.grid, depth_tolerance, voxel_indices=idx)
    return (pixels >= 0).numpy()


def frame_coverage(scan: Scan, voxel_mask, depth_tolerance: float | None = None) -> np.ndarray:
    """Number of mask voxels each frame sees (Section 4.5.1); see :func:`coverage_matrix` for the rule.

    Args:
        scan: a :class:`Scan` with N frames; voxel_mask: (X, Y, Z) bool on ``scan.grid``;
        depth_tolerance: metres, default ``scan.grid.voxel_size``.
    Returns:
        (N,) int64 counts.
    """
    return coverage_matrix(scan, voxel_mask, depth_tolerance).sum(1).astype(np.int64)


def _greedy(seen: np.ndarray, max_frames: int) -> np.ndarray:
    covered = np.zeros(seen.shape[1], bool)
    picked = []
    while len(picked) < max_frames and seen.shape[0]:
        gains = (seen & ~covered).sum(1)
        best = int(np.argmax(gains))  # ties: the lowest frame index
        if gains[best] == 0:
            break
        picked.append(best)
        covered |= seen[best]
    return np.asarray(picked, dtype=np.int64)


def select_frames(scan: Scan, voxel_mask, max_frames: int = MAX_CHUNK_FRAMES,
                  depth_tolerance: float | None = None) -> np.ndarray:
    """Greedy choice of at most ``max_frames`` frames that together see the most mask voxels (Section 4.5.1).

    Repeatedly picks the frame that sees the most voxels not yet seen by the frames picked so far (ties go
    to the lower frame index), and stops after ``max_frames`` picks or when no frame adds a voxel. This is
    the standard greedy approximation of maximum coverage. Each voxel of the mask weighs the same, so a big
    object counts more than a small one (the dissertation speaks of the "average voxel-to-pixel coverage
    of the instances" without defining the average further).

    Args:
        scan: a :class:`Scan` with N frames; voxel_mask: (X, Y, Z) bool on ``scan.grid``;
        max_frames: non-negative int (default 5); depth_tolerance: see :func:`coverage_matrix`.
    Returns:
        (K,) int64 frame indices in the order they were picked (most informative first), K <= max_frames;
        empty when the mask is empty or no frame sees it.
    """
    max_frames = check_int("max_frames", max_frames, 0)
    return _greedy(coverage_matrix(scan, voxel_mask, depth_tolerance), max_frames)


# --- training chunks (Section 4.5.1) -----------------------------------------------------------------------
def _chunk_target(chunk: Scan) -> tuple[np.ndarray, str]:
    """Voxels the chunk's frames should see: its objects' complete geometry, else its observed surface."""
    target = np.zeros(chunk.grid.shape, bool)
    for i in range(chunk.num_instances):
        target |= chunk.complete_mask(i)
    if target.any():
        return target, "objects"
    surface = (chunk.weight > 0) & (np.abs(chunk.tsdf) <= 1.0)  # TSDF in voxel units
    return surface, "surface" if surface.any() else "none"


def make_chunk(scan: Scan, start, stop, min_fraction: float = 0.5, max_frames: int = MAX_CHUNK_FRAMES,
               depth_tolerance: float | None = None) -> Scan:
    """The training chunk of ``scan`` on voxel window [start, stop), with its frames (Section 4.5.1).

    1. :meth:`Scan.crop` cuts the volumes and applies the 50% rule: an instance stays when at least
       ``min_fraction`` of its complete voxels lie inside the window (renumbered 1..M'); boxes stay amodal.
    2. :func:`select_frames` picks at most ``max_frames`` frames that see the most voxels of the union
       of the kept instances' complete masks (cut to the chunk). A chunk without kept instances uses its
       observed surface voxels (weight > 0, |tsdf| <= 1 voxel) instead, so it still gets images; a chunk
       with neither gets no frames.
    3. Only the picked frames are kept, in pick order (most informative first, so ``chunk.depth[:k]``
       gives the best k views, e.g. the 1 / 3 / 5-view variants of Table 3.1): their depth, colour, pose
       and whole per-frame point cloud (not cut to the chunk: the images are whole images too).
       ``intrinsics`` are kept.

    Args:
        scan: the :class:`Scan` to cut; start, stop: (3,) voxel indices, as :meth:`VoxelGrid.crop`;
        min_fraction: in (0, 1], default 0.5; max_frames: non-negative int, default 5;
        depth_tolerance: metres, see :func:`coverage_matrix`.
    Returns:
        a new :class:`Scan` on ``scan.grid.crop(start, stop)`` (same voxel size), with ``meta["crop"]`` (from
        :meth:`Scan.crop`) and ``meta["chunk"] = {"frames": original indices of the kept frames,
        "frame_target": "objects" | "surface" | "none"}``.
    """
    if not isinstance(scan, Scan):
        raise ValueError(f"scan must be a Scan, got {type(scan).__name__}")
    max_frames = check_int("max_frames", max_frames, 0)
    check_fraction("min_fraction", min_fraction, low_open=True)
    chunk = scan.crop(start, stop, min_fraction=min_fraction)
    target, kind = _chunk_target(chunk)
    frames = select_frames(chunk, target, max_frames, depth_tolerance)
    meta = copy.deepcopy(chunk.meta)
    meta["chunk"] = {"frames": frames.tolist(), "frame_target": kind}
    points = offsets = None
    if scan.points is not None:
        clouds = [scan.frame_points(int(n)) for n in frames]
        points = np.concatenate(clouds + [np.zeros((0, 3), np.float32)]).astype(np.float32)
        offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds], dtype=np.int64)]).astype(np.int64)
    return dataclasses.replace(
        chunk, depth=scan.depth[frames].copy(), color=scan.color[frames].copy(),
        poses=scan.poses[frames].copy(), points=points, point_offsets=offsets, meta=meta)


def _size_voxels(grid: VoxelGrid, size_m) -> np.ndarray:
    try:
        sizes = list(size_m)
    except TypeError:
        raise ValueError(f"size_m={size_m!r} must be 3 sizes in metres (x, y, z), each a number or None") from None
    if len(sizes) != 3:
        raise ValueError(f"size_m={size_m!r} must hold 3 sizes (x, y, z), got {len(sizes)}")
    voxels = np.asarray(grid.shape, dtype=np.int64).copy()
    for axis, s in enumerate(sizes):
        if s is None:
            continue
        if isinstance(s, bool) or not isinstance(s, (int, float, np.integer, np.floating)) \
                or not math.isfinite(s) or s <= 0:
            raise ValueError(f"size_m={size_m!r}: entry {axis} must be a positive finite number of metres or None")
        n = int(math.floor(s / grid.voxel_size + 0.5))
        if n < 1:
            raise ValueError(f"size_m={size_m!r}: entry {axis} ({s} m) is less than half a voxel "
                             f"({grid.voxel_size} m)")
        voxels[axis] = min(n, voxels[axis])
    return voxels


def chunk_window(grid: VoxelGrid, size_m=CHUNK_SIZE_M, *, rng) -> tuple[np.ndarray, np.ndarray]:
    """A uniformly random voxel window of a fixed physical size inside ``grid`` (Section 4.5.1).

    Each size is rounded to whole voxels (``round(size / voxel_size)``); None, or a size larger than the
    grid, gives the grid's full extent along that axis. The window's start is uniform over all positions
    that keep it inside the grid, per axis (one ``rng.integers`` draw of 3 numbers).

    Args:
        grid: the scan's :class:`VoxelGrid`; size_m: (x, y, z) metres or None (default (4.5, 4.5, None));
        rng: an int seed or a ``numpy.random.Generator``.
    Returns:
        (start, stop): two (3,) int64 voxel indices, as :meth:`VoxelGrid.crop` takes them.
    """
    if not isinstance(grid, VoxelGrid):
        raise ValueError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    size = _size_voxels(grid, size_m)
    rng = _generator(rng)
    start = rng.integers(0, np.asarray(grid.shape, dtype=np.int64) - size + 1).astype(np.int64)
    return start, start + size


def _generator(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(int(rng))
    raise ValueError(f"rng={rng!r} must be a non-negative int seed or a numpy.random.Generator")


def random_chunk(scan: Scan, size_m=CHUNK_SIZE_M, *, rng, min_fraction: float = 0.5,
                 max_frames: int = MAX_CHUNK_FRAMES, depth_tolerance: float | None = None) -> Scan:
    """A random training chunk of ``scan`` (Section 4.5.1): :func:`chunk_window` then :func:`make_chunk`.

    The dissertation trains on random 4.5 m x 4.5 m crops (and 2.25 m high; here the default keeps the
    full room height, z up) with at most 5 greedily chosen images, keeping only objects with 50% of their
    complete geometry inside. The window is drawn uniformly (not biased towards objects), so a chunk may
    hold no object; its frames then cover its observed surface (see :func:`make_chunk`).

    Args:
        scan: the :class:`Scan` to cut.
        size_m: (x, y, z) sizes in metres, each positive or None (full extent); sizes beyond the scan are
            clipped to it. Default (4.5, 4.5, None).
        rng: an int seed or a ``numpy.random.Generator`` (required, keyword): same seed, same chunk.
        min_fraction, max_frames, depth_tolerance: as :func:`make_chunk`.
    Returns:
        a :class:`Scan` on ``scan.grid.crop(start, stop)``; ``meta["crop"]`` holds the window and
        ``meta["chunk"]`` the kept frames and ``size_m``.
    """
    if not isinstance(scan, Scan):
        raise ValueError(f"scan must be a Scan, got {type(scan).__name__}")
    start, stop = chunk_window(scan.grid, size_m, rng=rng)
    chunk = make_chunk(scan, start, stop, min_fraction=min_fraction, max_frames=max_frames,
                       depth_tolerance=depth_tolerance)
    meta = copy.deepcopy(chunk.meta)
    meta["chunk"]["size_m"] = [None if s is None else float(s) for s in size_m]
    return dataclasses.replace(chunk, meta=meta)


def chunk_view_coverage(scans: Sequence[Scan], views=(1, 3, 5), chunks: int = 120, seed: int = 0) -> dict:
    """How much of its objects a training chunk's best k frames see: the colour the k-view variants train with.

    Draws ``chunks`` chunks with :func:`random_chunk` (the scans in turn, one generator seeded ``seed``; its
    frames in pick order, so the first k are the chunk of a k-view variant) and, for each kept object with an
    observed surface, the share of its labelled surface voxels that at least one of the first k frames sees
    (:func:`coverage_matrix`'s rule, the back-projection's). At test time a whole scan is seen by all its
    frames, so this is what separates training from testing for the colour variants.

    Args:
        scans: the :class:`Scan` s to cut (e.g. the train split); views: frame counts k, each 1..5;
        chunks: positive int; seed: the chunks' generator seed.
    Returns:
        {class name or "all": {str(k): {"mean": mean share seen, "none": share of objects no frame sees,
        "objects": count}}}, the classes in thing order, those with no object left out.
    """
    scans = list(scans)
    if not scans or not all(isinstance(s, Scan) for s in scans):
        raise ValueError(f"scans must be a non-empty sequence of Scan, got {type(scans).__name__} of {len(scans)}")
    views = [check_int("views", k, 1) for k in views]
    if not views or max(views) > MAX_CHUNK_FRAMES:
        raise ValueError(f"views={views} must be frame counts between 1 and {MAX_CHUNK_FRAMES}")
    chunks = check_int("chunks", chunks, 1)
    rng = np.random.default_rng(seed)
    seen = {name: {k: [] for k in views} for name in (*THING_NAMES, "all")}
    for c in range(chunks):
        chunk = random_chunk(scans[c % len(scans)], rng=rng, max_frames=max(views))
        for i in range(chunk.num_instances):
            voxels = chunk.instance == i + 1
            if not voxels.any():
                continue
            by_frame = coverage_matrix(chunk, voxels)  # (frames, voxels of the object)
            name = THING_NAMES[thing_index(int(chunk.instance_classes[i]))]
            for k in views:
                share = float(by_frame[:k].any(0).mean()) if len(by_frame) else 0.0
                seen[name][k].append(share)
                seen["all"][k].append(share)
    return {name: {str(k): {"mean": float(np.mean(v)), "none": float(np.mean(np.asarray(v) == 0.0)),
                            "objects": len(v)} for k, v in by_k.items()}
            for name, by_k in seen.items() if by_k[views[0]]}


# --- 2D labels for the frames (Section 3.5.1) ----------------------------------------------------------
#: A pixel whose voxel is unlabelled takes the label of the nearest labelled voxel at most this many
#: voxels away (centre to centre); sqrt(3) reaches exactly the 3 x 3 x 3 neighbourhood.
LABEL_FILL_VOXELS = math.sqrt(3.0)


def _filled_semantic(semantic: np.ndarray, fill_voxels: float) -> np.ndarray:
    """``semantic`` with each void voxel set to its nearest labelled voxel within ``fill_voxels``."""
    labelled = semantic > 0
    if fill_voxels == 0 or not labelled.any() or labelled.all():
        return semantic
    dist, nearest = ndimage.distance_transform_edt(~labelled, return_indices=True)
    filled = semantic[tuple(nearest)]
    filled[dist > fill_voxels + 1e-9] = 0
    return filled


def frame_semantic_labels(scan: Scan, frames=None, fill_voxels: float = LABEL_FILL_VOXELS) -> np.ndarray:
    """Per-pixel semantic labels of a scan's frames, projected from its 3D labels (Section 3.5.1).

    The 2D pre-training of the colour encoder needs label images, which a :class:`Scan` does not
    store. As ScanNet does for its 2D labels, each pixel with a depth measurement is back-projected to
    the world (:func:`~priors3d.geometry.camera.unproject_depth`) and takes the semantic id of the voxel
    it falls in (``scan.semantic``). With noisy depth a point often lands in a voxel just off the
    labelled surface shell (which is about one voxel thick); such a void voxel borrows the label of the
    nearest labelled voxel within ``fill_voxels`` (default sqrt(3): its 3 x 3 x 3 neighbourhood).
    Pixels without depth, outside the grid, or with no labelled voxel near enough are 0 (void).

    On five freshly built compact scans (noise on, 200 frames) these labels agree with the renderer's
    true label images on 97.8% of the pixels with depth (97.1-98.4% per scan; without the fill 91.9%);
    the remaining disagreements lie mostly along object boundaries, where one 8 cm voxel holds two
    surfaces. Pixels that lost their depth to the sensor noise (5-10%, at depth edges) stay void.

    Args:
        scan: a :class:`Scan` with N frames (``depth``, ``poses``, ``intrinsics``).
        frames: frame indices to label (a sequence of ints in [0, N)); None = all frames in order.
        fill_voxels: the fill distance in voxels (>= 0; 0 = read the voxel only).
    Returns:
        (len(frames), H, W) uint8 semantic ids (:mod:`priors3d.classes`; 0 = void).
    """
    if not isinstance(scan, Scan):
        raise ValueError(f"scan must be a Scan, got {type(scan).__name__}")
    fill_voxels = float(fill_voxels) if fill_voxels == 0 else check_positive("fill_voxels", fill_voxels)
    N, H, W = scan.depth.shape
    if frames is None:
        frames = np.arange(N)
    frames = np.asarray(frames)
    if frames.ndim != 1 or (frames.size and (frames.dtype.kind not in "iu" or frames.min() < 0 or frames.max() >= N)):
        raise ValueError(f"frames={frames.tolist()!r} must be a 1D sequence of frame indices in [0, {N})")
    volume = _filled_semantic(scan.semantic, fill_voxels)
    labels = np.zeros((len(frames), H, W), np.uint8)
    for row, n in enumerate(frames):
        points, pixels = unproject_depth(scan.depth[n], scan.intrinsics, scan.poses[n], return_pixels=True)
        idx = scan.grid.voxel_index(points)
        inside = scan.grid.contains_index(idx)
        labels[row, pixels[inside, 1], pixels[inside, 0]] = volume[tuple(idx[inside].T)]
    return labels
