"""Anchor boxes for the 3D-RPN (Section 3.5.2, Tables 3.6 and 3.7).

Anchor *sizes* are (A, 3) extents in input voxels. :func:`kmeans_anchor_sizes` clusters ground-truth
box sizes into k anchor sizes, :func:`split_anchor_sizes` splits them into the small (< 1 m^3) and
large levels of 3D-SIS, and :class:`AnchorGenerator` places every level's sizes at every cell of
its feature map.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from ..geometry.boxes import box_iou, boxes_from_centers_sizes
from ..validation import check_int

__all__ = ["shape_iou", "kmeans_anchor_sizes", "anchor_coverage", "SPLIT_RULES", "split_anchor_sizes", "AnchorGenerator"]


def _as_sizes(sizes, name: str) -> np.ndarray:
    if isinstance(sizes, torch.Tensor):
        sizes = sizes.detach().cpu().numpy()
    arr = np.asarray(sizes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3) of box extents, got {arr.shape}")
    if not (np.isfinite(arr).all() and (arr > 0).all()):
        raise ValueError(f"{name} must be finite and positive on every axis")
    return arr


def shape_iou(sizes, anchor_sizes) -> torch.Tensor:
    """IoU of box *shapes*: sizes (N, 3) against anchor sizes (K, 3), both centred on the origin.

    Returns (N, K) float64 (float32 for float32 tensors). This is the similarity used to cluster
    anchors and to pick the level of a box; it ignores position.
    """
    s = torch.as_tensor(sizes, dtype=torch.float64) if not isinstance(sizes, torch.Tensor) else sizes
    a = torch.as_tensor(anchor_sizes, dtype=s.dtype, device=s.device)
    return box_iou(boxes_from_centers_sizes(torch.zeros_like(s), s), boxes_from_centers_sizes(torch.zeros_like(a), a))


def _kmeans_pp_init(sizes: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding with the 1 - IoU distance: each next centre is drawn with probability
    proportional to its squared distance to the nearest chosen centre."""
    centres = [sizes[rng.integers(len(sizes))]]
    for _ in range(1, k):
        dist = 1.0 - shape_iou(sizes, np.stack(centres)).numpy().max(axis=1)
        weights = dist**2
        centres.append(sizes[rng.choice(len(sizes), p=weights / weights.sum())])
    return np.stack(centres)


def _lloyd(sizes: np.ndarray, centres: np.ndarray, iterations: int) -> np.ndarray:
    """Lloyd iterations with the 1 - IoU distance; returns the (k, 3) centres."""
    assign = None
    for _ in range(iterations):
        dist = 1.0 - shape_iou(sizes, centres).numpy()
        new_assign = dist.argmin(axis=1)
        if assign is not None and np.array_equal(new_assign, assign):
            break
        assign = new_assign
        own_dist = dist[np.arange(len(sizes)), assign]
        for j in range(len(centres)):
            members = assign == j
            if members.any():
                centres[j] = sizes[members].mean(axis=0)
            else:
                farthest = own_dist.argmax()
                centres[j] = sizes[farthest]
                own_dist[farthest] = -1.0  # a second empty cluster takes the next farthest size
    return centres


def kmeans_anchor_sizes(sizes, k: int, seed: int = 0, iterations: int = 100, n_init: int = 5) -> np.ndarray:
    """Cluster ground-truth box sizes (N, 3) in voxels into ``k`` anchor sizes -> (k, 3) float64.

    Section 3.5.2 picks the anchors by "k-means on the ground-truth boxes" (k = 14 for ScanNet,
    Table 3.7). We use the usual detector form of it (YOLOv2): the distance between a size and a
    centre is ``1 - IoU`` of the two boxes centred on the origin, so a large box is not penalised
    more than a small one for the same relative mismatch. Seeding is k-means++ from
    ``np.random.default_rng(seed)``; each Lloyd step moves a centre to the mean size of its members,
    and a centre that loses all members jumps to the size farthest from its own centre. Stops when
    the assignment is stable or after ``iterations`` steps. k-means only finds a local optimum, so
    it runs ``n_init`` times (successive seedings from the same generator) and keeps the result with
    the best :func:`anchor_coverage`. Deterministic for a given seed. The result is sorted by
    volume (smallest first).
    """
    sizes = _as_sizes(sizes, "sizes")
    for name, value in (("k", k), ("iterations", iterations), ("n_init", n_init)):
        check_int(name, value, 1)
    distinct = len(np.unique(sizes, axis=0))
    if distinct < k:
        raise ValueError(f"k={k} anchors need at least {k} distinct box sizes, got {distinct}")
    rng = np.random.default_rng(seed)
    best, best_coverage = None, -1.0
    for _ in range(int(n_init)):
        centres = _lloyd(sizes, _kmeans_pp_init(sizes, int(k), rng), int(iterations))
        coverage = anchor_coverage(sizes, centres)
        if coverage > best_coverage:
            best, best_coverage = centres, coverage
    order = np.lexsort((best[:, 2], best[:, 1], best[:, 0], best.prod(axis=1)))
    return best[order]


def anchor_coverage(sizes, anchors) -> float:
    """Mean over boxes (N, 3) of the best shape IoU with any anchor size (K, 3): a number in [0, 1]
    saying how well the anchor set covers the ground-truth shapes."""
    sizes, anchors = _as_sizes(sizes, "sizes"), _as_sizes(anchors, "anchors")
    return float(shape_iou(sizes, anchors).max(dim=1).values.mean())


#: Rules of :func:`split_anchor_sizes`: "volume" (Section 3.5.2's text: small below 1 m^3) and "axis"
#: (large when any side exceeds 1.125 m, Chapter 4's rule, which is what separates Table 3.7's two sets).
SPLIT_RULES = ("volume", "axis")


def split_anchor_sizes(anchor_sizes, voxel_size: float, small_volume_m3: float = 1.0, *, rule: str = "volume",
                       large_axis_m: float = 1.125) -> tuple[np.ndarray, np.ndarray]:
    """Split anchor sizes (k, 3) in voxels into (small (k_s, 3), large (k_l, 3)) at ``voxel_size`` metres.

    ``rule="volume"`` (3D-SIS, Section 3.5.2): small anchors have a volume below ``small_volume_m3``
    (1 m^3). ``rule="axis"`` (RevealNet, Section 4.4.2): an anchor is large when any side exceeds
    ``large_axis_m`` (1.125 m); lesson 05 shows that this, not the volume, separates Table 3.7's sets.
    Small anchors go to the feature map with the smaller receptive field. Both levels must be
    non-empty, so when every anchor falls on one side the one nearest the threshold (the largest of
    all-small, the smallest of all-large, by the rule's measure) moves to the other level; this needs
    k >= 2. Each output keeps the input order.
    """
    sizes = _as_sizes(anchor_sizes, "anchor_sizes")
    if rule not in SPLIT_RULES:
        raise ValueError(f"rule={rule!r}; expected one of {SPLIT_RULES}")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size={voxel_size!r} must be a positive number of metres")
    if not small_volume_m3 > 0:
        raise ValueError(f"small_volume_m3={small_volume_m3!r} must be positive")
    if not large_axis_m > 0:
        raise ValueError(f"large_axis_m={large_axis_m!r} must be positive (metres)")
    if len(sizes) < 2:
        raise ValueError(f"anchor_sizes needs at least 2 anchors to fill two levels, got {len(sizes)}")
    if rule == "volume":
        measure = sizes.prod(axis=1) * voxel_size**3
        small = measure < small_volume_m3
    else:
        measure = sizes.max(axis=1) * voxel_size
        small = measure <= large_axis_m
    if small.all():
        small[measure.argmax()] = False
    elif not small.any():
        small[measure.argmin()] = True
    return sizes[small], sizes[~small]


class AnchorGenerator(nn.Module):
    """Anchor boxes on the cells of one or more feature maps (Section 3.5.2, reference 1.3).

    Args:
        sizes_per_level: one (A_l, 3) array or tensor of anchor extents in input voxels per level.
            Stored as buffers ``sizes_<l>`` (float32), so they travel with ``state_dict`` and
            ``.to(device)``.
        stride: input voxels per feature cell (4 in 3D-SIS, both levels): one integer for every level, or one
            per level (a finer map for the small anchors, ``docs/3d-sis.md`` section 7).

    An anchor of cell (i, j, k) of a level of stride s is centred at ``s * (cell + 0.5)``, the centre of the
    input block the cell covers. (The reference centres it at ``stride * cell``, half a cell towards
    the origin; with continuous voxel coordinates the block centre is the consistent choice.)
    """

    def __init__(self, sizes_per_level: Sequence, stride: int | Sequence[int]):
        super().__init__()
        if len(sizes_per_level) < 1:
            raise ValueError("sizes_per_level must hold at least one level")
        strides = [stride] * len(sizes_per_level) if np.isscalar(stride) else list(stride)
        if len(strides) != len(sizes_per_level) or any(int(s) != s or s < 1 for s in strides):
            raise ValueError(f"stride={stride!r} must be a positive integer or one per level "
                             f"({len(sizes_per_level)})")
        self.strides = tuple(int(s) for s in strides)
        self._num_levels = len(sizes_per_level)
        for level, sizes in enumerate(sizes_per_level):
            arr = _as_sizes(sizes, f"sizes_per_level[{level}]")
            self.register_buffer(f"sizes_{level}", torch.as_tensor(arr, dtype=torch.float32))

    @property
    def num_levels(self) -> int:
        """Number of anchor levels (feature maps)."""
        return self._num_levels

    def sizes(self, level: int) -> torch.Tensor:
        """Anchor sizes of ``level``: (A_l, 3) float32 voxels."""
        if not 0 <= level < self._num_levels:
            raise ValueError(f"level={level!r} must lie in [0, {self._num_levels})")
        return getattr(self, f"sizes_{level}")

    def num_anchors(self, level: int) -> int:
        """A_l, the number of anchors per cell at ``level``."""
        return self.sizes(level).shape[0]

    def anchors(self, level: int, feature_shape: Sequence[int]) -> torch.Tensor:
        """All anchors of ``level`` on a feature map of ``feature_shape`` (x, y, z) cells.

        Returns (x*y*z*A_l, 6) float32 boxes in input voxels on the buffers' device, ordered by
        cell x (slowest), then y, then z, then anchor index (fastest): row
        ``((i * y + j) * z + k) * A_l + a``, the order in which :class:`~priors3d.nn.rpn.RPNHead`
        flattens its outputs.
        """
        axes, half = self._cell_centres(level, feature_shape), 0.5 * self.sizes(level)[None]
        centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 1, 3)
        return torch.cat([centres - half, centres + half], dim=-1).reshape(-1, 6)

    def intersecting(self, level: int, feature_shape: Sequence[int], boxes) -> torch.Tensor:
        """(x*y*z*A_l,) bool in :meth:`anchors`' order: the anchors whose box overlaps at least one of
        ``boxes`` (G, 6) on every axis (``min(hi) - max(lo) > 0``), so that every other anchor has IoU 0
        with all of them. The test runs per axis on the (cells, A_l) extents, with the same floating-point
        values as :meth:`anchors`, and is joined over the axes by broadcasting: no (G, N) IoU is formed.
        """
        b = torch.as_tensor(boxes, dtype=torch.float32, device=self.sizes_0.device)
        if b.ndim != 2 or b.shape[1] != 6:
            raise ValueError(f"boxes must have shape (G, 6), got {tuple(b.shape)}")
        half = 0.5 * self.sizes(level)  # (A, 3)
        overlap = []
        for axis, centres in enumerate(self._cell_centres(level, feature_shape)):
            lo, hi = centres[:, None] - half[:, axis], centres[:, None] + half[:, axis]  # (cells, A)
            upper = torch.minimum(hi[None], b[:, None, None, axis + 3])
            overlap.append(upper - torch.maximum(lo[None], b[:, None, None, axis]) > 0)  # (G, cells, A)
        ox, oy, oz = overlap
        joined = ox[:, :, None, None] & oy[:, None, :, None] & oz[:, None, None]  # (G, x, y, z, A)
        return joined.any(dim=0).reshape(-1)

    def _cell_centres(self, level: int, feature_shape: Sequence[int]) -> list[torch.Tensor]:
        """The anchor centres of ``level`` along each axis of a ``feature_shape`` (x, y, z) map: 3 float32
        tensors of ``stride * (cell + 0.5)`` input voxels, the level's stride."""
        device = self.sizes(level).device
        shape = tuple(feature_shape)
        if len(shape) != 3 or any(int(n) != n or n < 1 for n in shape):
            raise ValueError(f"feature_shape={feature_shape!r} must be 3 positive integers (x, y, z)")
        stride = self.strides[level]
        return [(torch.arange(n, device=device, dtype=torch.float32) + 0.5) * stride for n in shape]

    def assign_level(self, boxes) -> torch.Tensor:
        """Level whose anchor shapes fit each box (N, 6) best (highest :func:`shape_iou`) -> (N,) long.

        Used to pool ground-truth boxes appended to the proposals from the level that would have
        proposed them (the reference's rule "all extents <= 20 voxels -> level 1" in general form).
        """
        b = torch.as_tensor(boxes, dtype=torch.float32, device=self.sizes_0.device)
        if b.ndim != 2 or b.shape[1] != 6:
            raise ValueError(f"boxes must have shape (N, 6), got {tuple(b.shape)}")
        best = torch.stack(
            [shape_iou(b[:, 3:] - b[:, :3], self.sizes(level)).max(dim=1).values for level in range(self._num_levels)],
            dim=1,
        )
        return best.argmax(dim=1)

    def extra_repr(self) -> str:
        counts = [self.num_anchors(level) for level in range(self._num_levels)]
        return f"strides={self.strides}, anchors_per_level={counts}"
