"""Axis-aligned 3D boxes: volume, IoU, greedy NMS, Eq. 3.1 box deltas, metre/voxel conversion.

A box is a row ``(x0, y0, z0, x1, y1, z1)`` with min corner first. Inside networks boxes are in
*voxel units* of the input volume (voxel i spans [i, i+1)); files and user-facing APIs use metres
(:func:`boxes_metres_to_voxels` and :func:`boxes_voxels_to_metres` convert with a
:class:`~priors3d.geometry.grid.VoxelGrid`).

Coordinates are continuous, so sizes are ``max - min`` with no "+1" (the pixel-inclusive
convention of old detectors). A box whose size is <= 0 on some axis is *empty*: volume 0, IoU 0
with everything.

All functions take torch tensors ``(N, 6)``; numpy arrays and nested lists are accepted too and
converted with ``torch.as_tensor`` (integer input becomes float32). Results follow the input's
device and floating dtype.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .grid import VoxelGrid

__all__ = [
    "DELTA_LOG_SIZE_CLAMP",
    "BoxCoder",
    "box_volume",
    "box_iou",
    "box_centers_sizes",
    "boxes_from_centers_sizes",
    "clip_boxes",
    "nms_3d",
    "encode_boxes",
    "decode_boxes",
    "boxes_metres_to_voxels",
    "boxes_voxels_to_metres",
]

DELTA_LOG_SIZE_CLAMP = math.log(1000.0 / 16)
"""Upper bound on the log-size deltas in :func:`decode_boxes` (a box grows at most 62.5x per axis),
the usual guard of 2D detectors (Faster R-CNN, detectron2) against ``exp`` overflow early in
training."""


def _as_boxes(boxes, name: str) -> torch.Tensor:
    """Tensor (N, 6) of a floating dtype; raises ValueError naming ``name`` otherwise."""
    t = torch.as_tensor(boxes)
    if not t.is_floating_point():
        t = t.to(torch.float32)
    if t.ndim != 2 or t.shape[1] != 6:
        raise ValueError(f"{name} must have shape (N, 6), got {tuple(t.shape)}")
    return t


def _as_vectors(x, name: str) -> torch.Tensor:
    t = torch.as_tensor(x)
    if not t.is_floating_point():
        t = t.to(torch.float32)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(t.shape)}")
    return t


def box_volume(boxes) -> torch.Tensor:
    """Volumes of boxes (N, 6) -> (N,), same dtype; empty boxes (size <= 0 on an axis) give 0."""
    b = _as_boxes(boxes, "boxes")
    return (b[:, 3:] - b[:, :3]).clamp(min=0).prod(dim=1)


def box_iou(a, b) -> torch.Tensor:
    """Pairwise intersection over union of boxes a (N, 6) and b (M, 6) -> (N, M).

    Sizes are ``max - min`` (no +1), as the IoU the 3D-SIS reference uses for anchor association
    and proposal targets (Section 3.5.3). Pairs whose union is empty give 0, never NaN. The dtype
    is the promoted dtype of the inputs.
    """
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    dtype = torch.promote_types(a.dtype, b.dtype)
    a, b = a.to(dtype), b.to(dtype)
    at, bt = a.T.contiguous(), b.T.contiguous()  # (6, N), (6, M): one contiguous row per coordinate
    inter = a.new_ones((a.shape[0], b.shape[0]))
    for d in range(3):
        hi = torch.minimum(at[d + 3, :, None], bt[d + 3, None, :])
        lo = torch.maximum(at[d, :, None], bt[d, None, :])
        inter = inter * (hi - lo).clamp(min=0)
    union = box_volume(a)[:, None] + box_volume(b)[None, :] - inter
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(dtype).tiny), torch.zeros_like(inter))


def box_centers_sizes(boxes) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes (N, 6) -> (centres (N, 3), sizes (N, 3)); size = max - min, centre = min + size / 2."""
    b = _as_boxes(boxes, "boxes")
    return (b[:, :3] + b[:, 3:]) * 0.5, b[:, 3:] - b[:, :3]


def boxes_from_centers_sizes(centers, sizes) -> torch.Tensor:
    """Centres (N, 3) and sizes (N, 3) -> boxes (N, 6) = (centre - size / 2, centre + size / 2)."""
    c, s = _as_vectors(centers, "centers"), _as_vectors(sizes, "sizes")
    if c.shape != s.shape:
        raise ValueError(f"centers {tuple(c.shape)} and sizes {tuple(s.shape)} must have the same shape")
    return torch.cat([c - 0.5 * s, c + 0.5 * s], dim=1)


def clip_boxes(boxes, shape) -> torch.Tensor:
    """Clamp boxes (N, 6) in voxel units to the volume [0, X] x [0, Y] x [0, Z] -> (N, 6).

    ``shape`` is the volume's (X, Y, Z) in voxels; the upper bound is the dimension itself (the
    far face of the last voxel), as in the 3D-SIS reference.
    """
    b = _as_boxes(boxes, "boxes")
    dims = tuple(shape)
    if len(dims) != 3 or any(int(d) != d or d < 1 for d in dims):
        raise ValueError(f"shape={shape!r} must be 3 positive integers (X, Y, Z)")
    upper = torch.tensor(dims * 2, dtype=b.dtype, device=b.device)
    return torch.minimum(b.clamp(min=0), upper)


#: Rows of each block of the IoU matrix in :func:`nms_3d`.
NMS_BLOCK = 256


def nms_3d(boxes, scores, iou_threshold: float, max_keep: int | None = None) -> torch.Tensor:
    """Greedy class-agnostic non-maximum suppression of 3D boxes (Sections 3.5.3 and 3.6).

    Visits boxes (N, 6) in descending ``scores`` (N,) (ties keep input order) and keeps a box when
    its IoU with every already kept box is <= ``iou_threshold``; stops after ``max_keep`` boxes.
    Returns an int64 tensor of kept indices into ``boxes``, in descending score.

    The IoU is :func:`box_iou` (no +1). The 3D-SIS reference NMS uses the pixel-inclusive +1
    convention of old 2D detectors; our coordinates are continuous, so we use one IoU everywhere.
    The IoU matrix is built in blocks of :data:`NMS_BLOCK` rows (each block's boxes against the boxes
    from the block on), only as far as the greedy pass reaches: with ``max_keep`` met early, a fraction
    of the (N, N) matrix.
    """
    b = _as_boxes(boxes, "boxes")
    s = torch.as_tensor(scores, device=b.device)
    if s.shape != (b.shape[0],):
        raise ValueError(f"scores must have shape ({b.shape[0]},) to match boxes, got {tuple(s.shape)}")
    if not 0.0 <= float(iou_threshold) <= 1.0:
        raise ValueError(f"iou_threshold={iou_threshold!r} must lie in [0, 1]")
    if max_keep is not None and (int(max_keep) != max_keep or max_keep < 0):
        raise ValueError(f"max_keep={max_keep!r} must be a non-negative integer or None")
    order = torch.argsort(s, descending=True, stable=True)
    n = b.shape[0]
    limit = n if max_keep is None else min(int(max_keep), n)
    ordered = b[order]
    suppressed = np.zeros(n, dtype=bool)
    kept: list[int] = []
    for start in range(0, n, NMS_BLOCK):
        if len(kept) >= limit:
            break
        stop = min(start + NMS_BLOCK, n)
        overlaps = (box_iou(ordered[start:stop], ordered[start:]) > iou_threshold).cpu().numpy()
        for i in range(start, stop):
            if len(kept) >= limit:
                break
            if suppressed[i]:
                continue
            kept.append(i)
            suppressed[start:] |= overlaps[i - start]
    return order[torch.as_tensor(kept, dtype=torch.long, device=b.device)]


def encode_boxes(gt, anchors) -> torch.Tensor:
    """Regression targets of Eq. 3.1: boxes ``gt`` (N, 6) relative to ``anchors`` (N, 6) -> (N, 6).

    Per axis, ``d_c = (c - c_a) / s_a`` (centre offset in anchor sizes) and ``d_s = ln(s / s_a)``
    (log size ratio), ordered (dx, dy, dz, dw, dh, dl). No target normalisation (as the reference).
    Both inputs must have positive sizes on every axis. :func:`decode_boxes` is the exact inverse.
    """
    g, a = _as_boxes(gt, "gt"), _as_boxes(anchors, "anchors")
    if g.shape != a.shape:
        raise ValueError(f"gt {tuple(g.shape)} and anchors {tuple(a.shape)} must have the same shape")
    gc, gs = box_centers_sizes(g)
    ac, asz = box_centers_sizes(a)
    for name, size in (("gt", gs), ("anchors", asz)):
        if not bool((size > 0).all()):
            raise ValueError(f"{name} must have positive sizes on every axis to be encoded (Eq. 3.1)")
    return torch.cat([(gc - ac) / asz, torch.log(gs / asz)], dim=1)


def decode_boxes(deltas, anchors) -> torch.Tensor:
    """Apply Eq. 3.1 deltas (N, 6) to ``anchors`` (N, 6) -> boxes (N, 6), the inverse of
    :func:`encode_boxes`: ``c = d_c * s_a + c_a``, ``s = exp(d_s) * s_a``.

    The log-size deltas are clamped from above at :data:`DELTA_LOG_SIZE_CLAMP` = ln(1000 / 16)
    before ``exp``, so an untrained head cannot produce infinite boxes; targets of real boxes lie
    far below it, so the round trip with :func:`encode_boxes` is exact.
    """
    d, a = _as_boxes(deltas, "deltas"), _as_boxes(anchors, "anchors")
    if d.shape != a.shape:
        raise ValueError(f"deltas {tuple(d.shape)} and anchors {tuple(a.shape)} must have the same shape")
    ac, asz = box_centers_sizes(a.to(d.dtype))
    centres = d[:, :3] * asz + ac
    sizes = torch.exp(d[:, 3:].clamp(max=DELTA_LOG_SIZE_CLAMP)) * asz
    return boxes_from_centers_sizes(centres, sizes)


class BoxCoder:
    """Eq. 3.1 box coder with a target scale: ``encode`` gives ``weights * d`` for the deltas ``d`` of
    :func:`encode_boxes`, ``decode`` divides by ``weights`` and applies :func:`decode_boxes`.

    Args:
        weights: 6 positive scales (dx, dy, dz, dw, dh, dl); None or all ones is the plain Eq. 3.1 coder
            (the RPN's). The 3D-SIS classifier uses (10, 10, 10, 5, 5, 5), Faster R-CNN's target
            normalisation in 3D (see ``docs/3d-sis.md``).
    """

    def __init__(self, weights=None):
        w = (1.0,) * 6 if weights is None else tuple(float(v) for v in weights)
        if len(w) != 6 or not all(math.isfinite(v) and v > 0 for v in w):
            raise ValueError(f"weights={weights!r} must be 6 positive numbers or None")
        self.weights = w

    def _scale(self, like: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.weights, dtype=like.dtype, device=like.device)

    def encode(self, gt, references) -> torch.Tensor:
        """Targets (N, 6) of boxes ``gt`` (N, 6) relative to ``references`` (N, 6): ``weights * d``."""
        deltas = encode_boxes(gt, references)
        return deltas if self.weights == (1.0,) * 6 else deltas * self._scale(deltas)

    def decode(self, deltas, references) -> torch.Tensor:
        """Boxes (N, 6) from predicted ``deltas`` (N, 6) (in encoded, scaled units) on ``references`` (N, 6)."""
        d = _as_boxes(deltas, "deltas")
        return decode_boxes(d if self.weights == (1.0,) * 6 else d / self._scale(d), references)

    def __repr__(self) -> str:
        return f"BoxCoder(weights={self.weights})"


def _grid_affine(boxes, grid: VoxelGrid, name: str):
    """(boxes as array or tensor (N, 6), origin tiled to 6, voxel size) in the boxes' own type."""
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    origin6 = np.tile(grid.origin_array, 2)
    if isinstance(boxes, torch.Tensor):
        b = _as_boxes(boxes, name)
        return b, torch.as_tensor(origin6, dtype=b.dtype, device=b.device)
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 6:
        raise ValueError(f"{name} must have shape (N, 6), got {b.shape}")
    return b, origin6


def boxes_metres_to_voxels(boxes_m, grid: VoxelGrid):
    """World boxes in metres (N, 6) -> voxel-unit boxes of ``grid``: ``(b - origin) / voxel_size``.

    numpy in (float64 out) or torch in (same dtype and device out).
    """
    b, origin6 = _grid_affine(boxes_m, grid, "boxes_m")
    return (b - origin6) / grid.voxel_size


def boxes_voxels_to_metres(boxes_v, grid: VoxelGrid):
    """Voxel-unit boxes of ``grid`` (N, 6) -> world boxes in metres: ``b * voxel_size + origin``.

    numpy in (float64 out) or torch in (same dtype and device out).
    """
    b, origin6 = _grid_affine(boxes_v, grid, "boxes_v")
    return b * grid.voxel_size + origin6
