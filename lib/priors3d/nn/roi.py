"""The RoI head of the detectors (Sections 3.5.3, 3.6; Table 3.8 cls_*, Table 4.11's classification MLP).

Small single-purpose pieces, composed by :class:`RoIHead`:

- :func:`sample_proposals` labels proposals against the ground truth with a
  :class:`~priors3d.nn.matching.Matcher` and draws the classifier's mini-batch, with
  :class:`~priors3d.geometry.boxes.BoxCoder` targets;
- :func:`roi_pool_3d` max-pools each RoI's crop of one feature map to P x P x P cells (Section 3.5.3), and
  :func:`roi_align_3d` max-pools trilinear samples at the RoI's own, unrounded bin positions instead
  (Mask R-CNN's RoIAlign in 3D, an option: ``docs/3d-sis.md`` section 7); :class:`MultiLevelRoIPool` pools
  each RoI from the map of its anchor level (3D-SIS pools every RoI from its last map; RevealNet pools small
  anchors' RoIs from F2 and large ones' from F3);
- :class:`BoxClassifier` scores classes and regresses class-specific Eq. 3.1 deltas;
- :func:`classifier_losses` and :func:`decode_detections` train it and read it out.

Class labels: thing indices 0..K-1 (:mod:`priors3d.classes`, K = 8 by default) and **background
= K**, the last logit (detectron2's convention), so a thing index is also its logit and its row of
class-specific deltas.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..classes import NUM_THINGS
from ..geometry.boxes import BoxCoder, box_centers_sizes, box_iou, boxes_from_centers_sizes, clip_boxes, nms_3d
from ..validation import check_int
from .matching import IGNORE, NEGATIVE, POSITIVE, Matcher, random_subset

__all__ = [
    "roi_pool_3d",
    "roi_align_3d",
    "jitter_boxes",
    "MultiLevelRoIPool",
    "ProposalTargets",
    "sample_proposals",
    "BoxClassifier",
    "classifier_losses",
    "decode_detections",
    "RoIHead",
]


def _check_boxes(boxes, name: str) -> torch.Tensor:
    if not isinstance(boxes, torch.Tensor) or boxes.ndim != 2 or boxes.shape[1] != 6:
        raise ValueError(f"{name} must be a (N, 6) tensor, got {getattr(boxes, 'shape', type(boxes).__name__)}")
    return boxes


def _check_pool_inputs(features, boxes, batch_index, spatial_scale, output_size) -> list[int]:
    """Validate the arguments of :func:`roi_pool_3d` / :func:`roi_align_3d`; returns the batch index as a list."""
    if not isinstance(features, torch.Tensor) or features.ndim != 5:
        raise ValueError(f"features must be a (B, C, x, y, z) tensor, got {getattr(features, 'shape', None)}")
    _check_boxes(boxes, "boxes")
    if not isinstance(batch_index, torch.Tensor) or batch_index.shape != (boxes.shape[0],) or batch_index.is_floating_point():
        raise ValueError(
            f"batch_index must be an integer tensor of shape ({boxes.shape[0]},), got {getattr(batch_index, 'shape', None)}"
        )
    if not (math.isfinite(spatial_scale) and spatial_scale > 0):
        raise ValueError(f"spatial_scale={spatial_scale!r} must be positive")
    if int(output_size) != output_size or output_size < 1:
        raise ValueError(f"output_size={output_size!r} must be a positive integer")
    batch_list = batch_index.tolist()
    if any(not 0 <= b < features.shape[0] for b in batch_list):
        raise ValueError(f"batch_index values must lie in [0, {features.shape[0]}), got {sorted(set(batch_list))}")
    return batch_list


def roi_pool_3d(
    features: torch.Tensor, boxes: torch.Tensor, batch_index: torch.Tensor, spatial_scale: float, output_size: int = 4
) -> torch.Tensor:
    """Fast R-CNN max RoI pooling in 3D (Section 3.5.3: 4 x 4 x 4 blocks; reference 1.9).

    Args:
        features: (B, C, x, y, z) feature map.
        boxes: (R, 6) RoIs in input-voxel units.
        batch_index: (R,) int64, the scan of each RoI.
        spatial_scale: feature cells per input voxel (1/4 for stride 4).
        output_size: P, cells per axis of the output.

    Returns:
        (R, C, P, P, P), differentiable w.r.t. ``features`` (the gradient reaches each bin's argmax).

    Per axis the RoI covers cells [floor(x0 * s), ceil(x1 * s)), at least one cell, clipped to
    the map; bin p of a crop of L cells covers [floor(p * L / P), ceil((p + 1) * L / P)), exactly
    :func:`torch.nn.functional.adaptive_max_pool3d` on the crop. A RoI that misses the map pools
    to 0. (The reference clips each bin rather than the crop; the two agree for RoIs inside the
    map, which clipped RPN proposals are whenever the volume is a multiple of the stride.)
    """
    batch_list = _check_pool_inputs(features, boxes, batch_index, spatial_scale, output_size)
    dims = features.shape[2:]
    crops = []
    for r, (box, b) in enumerate(zip(boxes.detach().cpu().tolist(), batch_list)):
        window = []
        for d in range(3):
            start = math.floor(box[d] * spatial_scale)
            end = max(math.ceil(box[d + 3] * spatial_scale), start + 1)
            window.append((min(max(start, 0), dims[d]), min(max(end, 0), dims[d])))
        if all(hi > lo for lo, hi in window):
            crops.append((r, b, window))
    return _RoIMaxPool.apply(features, crops, boxes.shape[0], int(output_size))


def roi_align_3d(
    features: torch.Tensor, boxes: torch.Tensor, batch_index: torch.Tensor, spatial_scale: float, output_size: int = 4,
    samples: int = 2,
) -> torch.Tensor:
    """RoIAlign in 3D: the P x P x P bins of each RoI, each the max over ``samples``^3 trilinear samples.

    Args and result as :func:`roi_pool_3d`, plus ``samples`` points per bin and axis (2). The bins split the
    RoI's own extent in feature cells (``box * spatial_scale``, not rounded to cells); point q of bin p lies at
    ``lo + (hi - lo) * (p + (q + 0.5) / samples) / P`` on each axis. A cell's value sits at its centre, and
    the map is 0 outside (``grid_sample``, ``align_corners=False``, zero padding). So a box edge that moves by
    less than a cell changes the pooled features, which :func:`roi_pool_3d`'s whole-cell crops cannot show.
    Differentiable w.r.t. ``features``.
    """
    _check_pool_inputs(features, boxes, batch_index, spatial_scale, output_size)
    size, n = int(output_size), check_int("samples", samples, 1)
    channels, dims = features.shape[1], features.shape[2:]
    out = features.new_zeros((boxes.shape[0], channels) + (size,) * 3)
    if boxes.shape[0] == 0:
        return out
    steps = (torch.arange(size * n, dtype=features.dtype, device=features.device) + 0.5) / (size * n)  # (P n,)
    scaled = boxes.to(features.dtype) * spatial_scale
    lo, hi = scaled[:, :3], scaled[:, 3:]
    coords = lo[:, :, None] + (hi - lo)[:, :, None] * steps  # (R, 3, P n) in cells
    dim = torch.tensor(dims, dtype=features.dtype, device=features.device)
    norm = 2.0 * coords / dim[None, :, None] - 1.0  # grid_sample's align_corners=False units
    m = size * n
    for b in batch_index.unique().tolist():
        rows = torch.nonzero(batch_index == b).flatten()
        g = norm[rows]
        gx = g[:, 0, :, None, None].expand(-1, m, m, m)
        gy = g[:, 1, None, :, None].expand(-1, m, m, m)
        gz = g[:, 2, None, None, :].expand(-1, m, m, m)
        grid = torch.stack([gz, gy, gx], dim=-1).reshape(1, len(rows) * m, m, m, 3)  # grid_sample wants (W, H, D)
        sampled = F.grid_sample(features[b:b + 1], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled.reshape(channels, len(rows), m, m, m).transpose(0, 1)
        out[rows] = F.max_pool3d(sampled, n).to(out.dtype)
    return out


class _RoIMaxPool(torch.autograd.Function):
    """Max pooling of crops of a (B, C, x, y, z) map to (R, C, P, P, P) (rows of RoIs without a crop are 0),
    with a backward that adds each bin's gradient at its argmax into one zero map, in order (deterministic;
    autograd through each crop's slice would fill and add a whole map per RoI, most of a RevealNet step's
    RoI cost).

    crops: ``(row, scan, ((x0, x1), (y0, y1), (z0, z1)))`` per RoI that has cells.
    """

    @staticmethod
    def forward(ctx, features, crops, rows: int, size: int):
        B, C, X, Y, Z = features.shape
        out = features.new_zeros((rows, C) + (size,) * 3)
        cells = []  # per crop: the index of each output cell's maximum in the flattened (B, C, X, Y, Z) map
        channel_offset = torch.arange(C, device=features.device).view(-1, 1, 1, 1) * (X * Y * Z)
        for r, b, ((x0, x1), (y0, y1), (z0, z1)) in crops:
            out[r], index = F.adaptive_max_pool3d(features[b, :, x0:x1, y0:y1, z0:z1], size, return_indices=True)
            dy, dz = y1 - y0, z1 - z0
            x, y, z = index // (dy * dz) + x0, index // dz % dy + y0, index % dz + z0
            cells.append(b * C * X * Y * Z + channel_offset + (x * Y + y) * Z + z)
        ctx.shape, ctx.rows = features.shape, [r for r, _, _ in crops]
        ctx.save_for_backward(torch.stack(cells).flatten() if cells else torch.zeros(0, dtype=torch.long))
        return out

    @staticmethod
    def backward(ctx, grad):
        (cells,) = ctx.saved_tensors
        grad_features = grad.new_zeros(ctx.shape.numel())
        if ctx.rows:
            grad_features.index_add_(0, cells, grad[ctx.rows].reshape(-1))
        return grad_features.view(ctx.shape), None, None, None


@dataclass
class ProposalTargets:
    """The classifier's mini-batch of one scan (from :func:`sample_proposals`), S RoIs.

    Attributes:
        boxes: (S, 6) RoIs in input voxels (proposals, and ground-truth boxes when added).
        labels: (S,) int64 thing index 0..K-1, or K for background.
        matched_gt: (S,) int64 index of the matched ground-truth box, -1 for background.
        box_targets: (S, 6) the box coder's targets (Eq. 3.1 deltas times its weights) of the matched box
            relative to the RoI; zeros for background.
        ious: (S,) best IoU of each RoI with the ground truth.
        indices: (S,) int64 index of each RoI among the candidates ``cat([proposals, gt_boxes, jittered])``
            (gt appended only when ``add_gt``, jittered copies only with ``gt_jitter``), to gather other
            per-candidate data such as levels.
    """

    boxes: torch.Tensor
    labels: torch.Tensor
    matched_gt: torch.Tensor
    box_targets: torch.Tensor
    ious: torch.Tensor
    indices: torch.Tensor

    def __len__(self) -> int:
        return self.boxes.shape[0]

    @staticmethod
    def cat(parts: Sequence["ProposalTargets"]) -> "ProposalTargets":
        """The targets of several scans as one batch (fields concatenated in order)."""
        return ProposalTargets(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(ProposalTargets)})


def jitter_boxes(boxes: torch.Tensor, copies: int, scale: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """``copies`` randomly moved and resized copies of each box: (G, 6) -> (G * copies, 6), box by box.

    On each axis the centre moves by ``u * size`` and the size is multiplied by ``exp(v)``, u and v uniform in
    [-scale, scale], drawn in float64 from ``generator``. With scale 0.2 about 72 % of the copies keep IoU >= 0.5
    with their box and none falls below 0.3.
    """
    check_int("copies", copies, 1)
    g = len(boxes)
    noise = (torch.rand((g, copies, 6), generator=generator, dtype=torch.float64) * 2 - 1) * scale
    noise = noise.to(boxes).reshape(g * copies, 6)
    centre, size = (t.repeat_interleave(copies, dim=0) for t in box_centers_sizes(boxes))
    return boxes_from_centers_sizes(centre + noise[:, :3] * size, size * torch.exp(noise[:, 3:]))


def sample_proposals(
    proposals: torch.Tensor,
    gt_boxes: torch.Tensor,
    gt_labels: torch.Tensor,
    batch_size: int = 16,
    fg_fraction: float = 0.5,
    fg_threshold: float = 0.5,
    bg_threshold: tuple[float, float] = (0.0, 0.2),
    add_gt: bool = True,
    generator: torch.Generator | None = None,
    *,
    num_classes: int = NUM_THINGS,
    box_coder: BoxCoder | None = None,
    gt_jitter: int = 0,
    jitter_scale: float = 0.2,
) -> ProposalTargets:
    """Label proposals and draw the classifier's mini-batch (Section 3.6: 16 per scan; reference 1.8).

    Args:
        proposals: (P, 6) RPN proposals (detached) in input voxels.
        gt_boxes: (G, 6) ground-truth boxes; gt_labels: (G,) int64 thing index 0..K-1.
        batch_size: RoIs per scan. fg_fraction: at most ``round(batch_size * fg_fraction)`` foreground.
        fg_threshold: foreground when the best IoU >= this (0.5).
        bg_threshold: background when the best IoU lies in [lo, hi) ((0.0, 0.2), the reference's;
            :class:`~priors3d.models.sis.SISConfig` uses (0.0, 0.5)).
        add_gt: append the ground-truth boxes to the candidates (the reference's USE_GT).
        generator: CPU ``torch.Generator`` (None: torch's global RNG). num_classes: K (background = K).
        box_coder: encodes the box targets (None: plain Eq. 3.1 deltas).
        gt_jitter, jitter_scale: append ``gt_jitter`` copies of each ground-truth box moved and resized by
            :func:`jitter_boxes` (0: none, the reference). Every object, a thin one too, then has candidates at
            IoU around 0.5 on both sides, so the class's box regression and its IoU ranking see examples
            where the proposals alone would give almost only the ground-truth box itself (``docs/3d-sis.md``
            section 7).

    The labels come from ``Matcher([lo, hi, fg_threshold], [IGNORE, NEGATIVE, IGNORE, POSITIVE])``.
    Foreground is drawn without replacement, background fills the rest, with replacement when too
    few. As in the reference, when there is no background the whole batch is foreground (with
    replacement if needed), and the reverse. G == 0 makes every candidate background (IoU 0). With no
    candidate in either range the result is empty (S = 0).
    """
    _check_boxes(proposals, "proposals")
    _check_boxes(gt_boxes, "gt_boxes")
    if not isinstance(gt_labels, torch.Tensor) or gt_labels.shape != (gt_boxes.shape[0],) or gt_labels.is_floating_point():
        raise ValueError(
            f"gt_labels must be an integer tensor of shape ({gt_boxes.shape[0]},), got {getattr(gt_labels, 'shape', None)}"
        )
    if gt_labels.numel() and not bool(((gt_labels >= 0) & (gt_labels < num_classes)).all()):
        raise ValueError(f"gt_labels must be thing indices in [0, {num_classes}), got {gt_labels.tolist()}")
    check_int("batch_size", batch_size, 1)
    check_int("gt_jitter", gt_jitter, 0)
    if not (math.isfinite(jitter_scale) and jitter_scale >= 0):
        raise ValueError(f"jitter_scale={jitter_scale!r} must be a number >= 0")
    if not 0.0 <= fg_fraction <= 1.0:
        raise ValueError(f"fg_fraction={fg_fraction!r} must lie in [0, 1]")
    lo, hi = bg_threshold
    if not 0.0 <= lo <= hi <= fg_threshold <= 1.0:
        raise ValueError(
            f"bg_threshold={bg_threshold!r} must be (lo, hi) with 0 <= lo <= hi <= fg_threshold={fg_threshold!r} <= 1"
        )
    coder = box_coder or BoxCoder()
    gt_boxes = gt_boxes.to(proposals)
    gt_labels = gt_labels.to(device=proposals.device, dtype=torch.long)
    candidates = torch.cat([proposals, gt_boxes]) if add_gt else proposals
    if gt_jitter and len(gt_boxes):
        candidates = torch.cat([candidates, jitter_boxes(gt_boxes, gt_jitter, jitter_scale, generator)])
    best_iou, best_gt = Matcher.best(box_iou(gt_boxes, candidates))
    labels = Matcher([lo, hi, fg_threshold], [IGNORE, NEGATIVE, IGNORE, POSITIVE]).label(best_iou)
    fg = torch.nonzero(labels == POSITIVE).flatten()
    bg = torch.nonzero(labels == NEGATIVE).flatten()

    if fg.numel() and bg.numel():
        num_fg = min(fg.numel(), int(round(batch_size * fg_fraction)))
        fg = random_subset(fg, num_fg, generator)
        num_bg = int(batch_size) - num_fg
        bg = random_subset(bg, num_bg, generator, replace=bg.numel() < num_bg)
    elif fg.numel():
        fg = random_subset(fg, int(batch_size), generator, replace=fg.numel() < batch_size)
    elif bg.numel():
        bg = random_subset(bg, int(batch_size), generator, replace=bg.numel() < batch_size)

    indices = torch.cat([fg, bg])
    sampled_labels = torch.cat([gt_labels[best_gt[fg]], torch.full_like(bg, int(num_classes))])
    matched = torch.cat([best_gt[fg], torch.full_like(bg, -1)])
    box_targets = candidates.new_zeros((indices.numel(), 6))
    if fg.numel():
        box_targets[: fg.numel()] = coder.encode(gt_boxes[best_gt[fg]], candidates[fg])
    return ProposalTargets(candidates[indices], sampled_labels, matched, box_targets, best_iou[indices], indices)


class BoxClassifier(nn.Module):
    """Classification head on RoI-pooled features (Table 3.8: cls_1..cls_3, cls_cls, cls_bbox).

    Flatten, then fully connected layers of widths ``hidden`` (256, 256, 128) each followed by
    ReLU, then ``num_classes + 1`` class logits (background last) and ``num_classes * 6``
    class-specific Eq. 3.1 deltas. The output layers start from N(0, 0.01^2) (logits) and
    N(0, 0.001^2) (deltas) weights with zero bias, as in detectron2.

    Args:
        in_channels: C of the pooled features. pooled_size: P. num_classes: K thing classes.
        hidden: widths of the hidden layers.
    """

    def __init__(
        self, in_channels: int, pooled_size: int = 4, *, num_classes: int = NUM_THINGS, hidden: Sequence[int] = (256, 256, 128)
    ):
        super().__init__()
        for name, value in (("in_channels", in_channels), ("pooled_size", pooled_size), ("num_classes", num_classes)):
            check_int(name, value, 1)
        if len(hidden) < 1 or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in hidden):
            raise ValueError(f"hidden={hidden!r} must be one or more positive integers")
        self.in_channels, self.pooled_size, self.num_classes = int(in_channels), int(pooled_size), int(num_classes)
        widths = [self.in_channels * self.pooled_size**3, *(int(h) for h in hidden)]
        layers: list[nn.Module] = [nn.Flatten()]
        for w_in, w_out in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(w_in, w_out), nn.ReLU(inplace=True)]
        self.mlp = nn.Sequential(*layers)
        self.cls = nn.Linear(widths[-1], self.num_classes + 1)
        self.bbox = nn.Linear(widths[-1], self.num_classes * 6)
        nn.init.normal_(self.cls.weight, std=0.01)
        nn.init.normal_(self.bbox.weight, std=0.001)
        nn.init.zeros_(self.cls.bias)
        nn.init.zeros_(self.bbox.bias)

    def forward(self, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pooled features (R, C, P, P, P) -> (logits (R, K + 1), deltas (R, K, 6))."""
        expected = (self.in_channels,) + (self.pooled_size,) * 3
        if pooled.ndim != 5 or tuple(pooled.shape[1:]) != expected:
            raise ValueError(f"pooled must have shape (R, {', '.join(map(str, expected))}), got {tuple(pooled.shape)}")
        h = self.mlp(pooled)
        return self.cls(h), self.bbox(h).view(-1, self.num_classes, 6)


def classifier_losses(
    logits: torch.Tensor,
    deltas: torch.Tensor,
    targets: ProposalTargets,
    class_weights: torch.Tensor | None = None,
    beta: float = 1.0,
) -> dict[str, torch.Tensor]:
    """Classifier losses (Section 3.5.3; reference 1.14).

    Args:
        logits: (S, K + 1); deltas: (S, K, 6) from :class:`BoxClassifier`; targets: the S RoIs.
        class_weights: optional (K + 1,) cross-entropy weights (the reference weights classes;
            torch then normalises by the summed weights of the targets).
        beta: smooth L1 switch point (1.0, the reference's sigma = 1).

    Returns:
        ``loss_cls``: cross-entropy over the S RoIs; ``loss_box``: smooth L1 between the
        foreground RoIs' deltas of their ground-truth class and ``box_targets``, summed and divided
        by S. Both are 0 (and keep the graph) when S = 0.
    """
    num = logits.shape[0]
    if logits.ndim != 2 or deltas.shape != (num, logits.shape[1] - 1, 6):
        raise ValueError(f"logits (S, K+1) and deltas (S, K, 6) disagree: {tuple(logits.shape)}, {tuple(deltas.shape)}")
    num_classes = deltas.shape[1]
    if len(targets) != num:
        raise ValueError(f"targets hold {len(targets)} RoIs but logits hold {num}")
    if num == 0:
        zero = logits.sum() * 0.0 + deltas.sum() * 0.0
        return {"loss_cls": zero, "loss_box": zero}
    loss_cls = F.cross_entropy(logits, targets.labels, weight=class_weights)
    fg = torch.nonzero(targets.labels < num_classes).flatten()
    predicted = deltas[fg, targets.labels[fg]]
    loss_box = F.smooth_l1_loss(predicted, targets.box_targets[fg], beta=beta, reduction="sum") / num
    return {"loss_cls": loss_cls, "loss_box": loss_box}


@torch.no_grad()
def decode_detections(
    logits: torch.Tensor,
    deltas: torch.Tensor,
    proposals: torch.Tensor,
    volume_shape: Sequence[int],
    score_threshold: float = 0.05,
    nms: float | None = None,
    box_coder: BoxCoder | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Classified, refined boxes from the classifier outputs of one scan's R RoIs.

    Each RoI takes its most probable object class (of the K; background is not a candidate) with that
    class's softmax probability over all K + 1 as its score, so an RoI whose background probability is
    highest still yields a low-scoring detection: average precision ranks every hypothesis, and a
    proposal on a half-seen object often has background as its single most probable label. The box is
    the RoI refined with that class's deltas (``box_coder.decode``, the coder the classifier was trained
    with; None: plain Eq. 3.1),
    clipped to ``volume_shape`` (X, Y, Z), and dropped when degenerate (rounded min >= rounded max on
    an axis, as the reference) or when its score is below ``score_threshold`` (0.05 keeps the
    low-confidence detections that average precision needs; the reference keeps > 0.5).
    ``nms``: optional per-class IoU threshold; None (default) applies none, as the reference.

    Args:
        logits: (R, K + 1); deltas: (R, K, 6); proposals: (R, 6) RoIs in input voxels.

    Returns:
        (boxes (D, 6) float in input voxels, labels (D,) int64 thing index, scores (D,) softmax
        probability of the predicted class), sorted by descending score.
    """
    _check_boxes(proposals, "proposals")
    num = proposals.shape[0]
    if logits.ndim != 2 or logits.shape[0] != num or deltas.shape != (num, logits.shape[1] - 1, 6):
        raise ValueError(
            f"logits (R, K+1), deltas (R, K, 6) and proposals (R, 6) disagree: "
            f"{tuple(logits.shape)}, {tuple(deltas.shape)}, {tuple(proposals.shape)}"
        )
    if nms is not None and not 0.0 <= nms <= 1.0:
        raise ValueError(f"nms={nms!r} must be None or lie in [0, 1]")
    num_classes = deltas.shape[1]
    scores, labels = logits.softmax(dim=1)[:, :num_classes].max(dim=1)
    keep = torch.nonzero(scores >= score_threshold).flatten()
    coder = box_coder or BoxCoder()
    boxes = clip_boxes(coder.decode(deltas[keep, labels[keep]], proposals[keep]), volume_shape)
    rounded = torch.round(boxes)
    solid = (rounded[:, :3] < rounded[:, 3:]).all(dim=1)
    boxes, labels, scores = boxes[solid], labels[keep][solid], scores[keep][solid]
    if nms is not None:
        per_class = [torch.nonzero(labels == c).flatten() for c in labels.unique()]
        kept = [idx[nms_3d(boxes[idx], scores[idx], nms)] for idx in per_class]
        selected = torch.cat(kept) if kept else labels.new_zeros(0)
        boxes, labels, scores = boxes[selected], labels[selected], scores[selected]
    order = torch.argsort(scores, descending=True, stable=True)
    return boxes[order], labels[order], scores[order]


class MultiLevelRoIPool(nn.Module):
    """:func:`roi_pool_3d` (or :func:`roi_align_3d`) over several feature maps: each RoI is pooled from the map
    of its level.

    Args:
        spatial_scales: feature cells per input voxel of each feature map (1 / stride).
        level_to_map: for each anchor level, the index of the feature map its RoIs pool from; 3D-SIS
            pools both levels from its last map (``(1, 1)``), RevealNet small from F2 and large from F3.
        output_size: P, cells per axis.
        align: pool with :func:`roi_align_3d` instead of :func:`roi_pool_3d` (False, the dissertation's).

    forward: features (one (B, C, x_m, y_m, z_m) tensor per map, one C), boxes (R, 6) input voxels,
    batch_index (R,) int64, levels (R,) int64 anchor level -> (R, C, P, P, P), RoIs in input order.
    """

    def __init__(self, spatial_scales: Sequence[float], level_to_map: Sequence[int], output_size: int = 4,
                 align: bool = False):
        super().__init__()
        self.align = bool(align)
        self.spatial_scales = [float(v) for v in spatial_scales]
        self.level_to_map = [int(m) for m in level_to_map]
        if any(not (math.isfinite(v) and v > 0) for v in self.spatial_scales):
            raise ValueError(f"spatial_scales={spatial_scales!r} must be positive numbers")
        if not self.level_to_map or any(not 0 <= m < len(self.spatial_scales) for m in self.level_to_map):
            raise ValueError(f"level_to_map={level_to_map!r} must name feature maps 0..{len(self.spatial_scales) - 1}")
        self.output_size = check_int("output_size", output_size, 1)

    def forward(self, features: Sequence[torch.Tensor], boxes: torch.Tensor, batch_index: torch.Tensor,
                levels: torch.Tensor) -> torch.Tensor:
        if len(features) != len(self.spatial_scales):
            raise ValueError(f"features holds {len(features)} maps; this pooler has {len(self.spatial_scales)} scales")
        if {f.shape[1] for f in features} != {features[0].shape[1]}:
            raise ValueError(f"every feature map must have one channel count, got {[f.shape[1] for f in features]}")
        _check_boxes(boxes, "boxes")
        if not isinstance(levels, torch.Tensor) or levels.shape != (boxes.shape[0],):
            raise ValueError(f"levels must be a tensor of shape ({boxes.shape[0]},), got {getattr(levels, 'shape', None)}")
        if levels.numel() and not bool(((levels >= 0) & (levels < len(self.level_to_map))).all()):
            raise ValueError(f"levels must lie in [0, {len(self.level_to_map)}), got {sorted(set(levels.tolist()))}")
        maps = torch.tensor(self.level_to_map, dtype=torch.long, device=levels.device)[levels]
        out = features[0].new_zeros((boxes.shape[0], features[0].shape[1]) + (self.output_size,) * 3)
        pool = roi_align_3d if self.align else roi_pool_3d
        for m in maps.unique().tolist():
            rows = torch.nonzero(maps == m).flatten()
            out[rows] = pool(features[m], boxes[rows], batch_index[rows], self.spatial_scales[m],
                             self.output_size).to(out.dtype)  # one dtype under autocast
        return out


class RoIHead(nn.Module):
    """sample -> pool -> classify -> loss / decode: the second stage of a two-stage 3D detector.

    Args:
        in_channels: C of the pooled feature maps. num_classes: K thing classes.
        spatial_scales, level_to_map: the :class:`MultiLevelRoIPool` (one scale per feature map, one map
            per anchor level). pooled_size: P (4, Section 3.5.3).
        hidden: widths of the :class:`BoxClassifier`'s hidden layers.
        box_coder: the classifier's :class:`~priors3d.geometry.boxes.BoxCoder` (its weights scale the
            box targets in training and the deltas when decoding).
        batch_size, fg_fraction, fg_threshold, bg_threshold, add_gt, gt_jitter: :func:`sample_proposals` per
            scan.
        score_threshold, nms: :func:`decode_detections` (per-class NMS of the final detections).
        level_of_boxes: callable (N, 6) boxes -> (N,) anchor level, for ground-truth boxes (and their jittered
            copies) appended to the candidates (e.g. :meth:`~priors3d.nn.anchors.AnchorGenerator.assign_level`);
            None gives them level 0.
        align: the :class:`MultiLevelRoIPool` pools with :func:`roi_align_3d`.
    """

    def __init__(self, in_channels: int, num_classes: int, *, spatial_scales: Sequence[float],
                 level_to_map: Sequence[int], pooled_size: int = 4, hidden: Sequence[int] = (256, 256, 128),
                 box_coder: BoxCoder | None = None, batch_size: int = 16, fg_fraction: float = 0.5,
                 fg_threshold: float = 0.5, bg_threshold: tuple[float, float] = (0.0, 0.2), add_gt: bool = True,
                 score_threshold: float = 0.05, nms: float | None = None, level_of_boxes=None, align: bool = False,
                 gt_jitter: int = 0):
        super().__init__()
        self.pooler = MultiLevelRoIPool(spatial_scales, level_to_map, pooled_size, align)
        self.classifier = BoxClassifier(in_channels, pooled_size, num_classes=num_classes, hidden=hidden)
        self.box_coder = box_coder or BoxCoder()
        self.num_classes = int(num_classes)
        self.sampling = dict(batch_size=batch_size, fg_fraction=fg_fraction, fg_threshold=fg_threshold,
                             bg_threshold=tuple(bg_threshold), add_gt=add_gt, gt_jitter=int(gt_jitter))
        self.score_threshold, self.nms = float(score_threshold), nms
        self.level_of_boxes = level_of_boxes

    def _levels(self, proposals, targets: ProposalTargets) -> torch.Tensor:
        """(S,) anchor level of each sampled RoI: its proposal's level; for the added boxes (the ground truth and
        its jittered copies, whose candidate index is >= P) :attr:`level_of_boxes` of the box, or 0 without it."""
        added = targets.indices >= len(proposals)
        levels = targets.indices.new_zeros(len(targets))
        levels[~added] = proposals.levels[targets.indices[~added]]
        if self.level_of_boxes is not None and bool(added.any()):
            levels[added] = torch.as_tensor(self.level_of_boxes(targets.boxes[added]), dtype=torch.long,
                                            device=levels.device)
        return levels

    def sample(self, proposals: Sequence, gt_boxes: Sequence[torch.Tensor], gt_labels: Sequence[torch.Tensor],
               generator: torch.Generator | None = None) -> tuple[ProposalTargets, torch.Tensor, torch.Tensor]:
        """The batch's RoIs: (targets of all scans, batch_index (S,), levels (S,))."""
        targets, batch_index, levels = [], [], []
        for b, (props, boxes, labels) in enumerate(zip(proposals, gt_boxes, gt_labels)):
            t = sample_proposals(props.boxes, boxes, labels, generator=generator, num_classes=self.num_classes,
                                 box_coder=self.box_coder, **self.sampling)
            targets.append(t)
            batch_index.append(torch.full((len(t),), b, dtype=torch.long))
            levels.append(self._levels(props, t))
        return ProposalTargets.cat(targets), torch.cat(batch_index), torch.cat(levels)

    def losses(self, features: Sequence[torch.Tensor], proposals: Sequence, gt_boxes: Sequence[torch.Tensor],
               gt_labels: Sequence[torch.Tensor], generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``loss_cls`` and ``loss_box`` (:func:`classifier_losses`) over the sampled RoIs of a batch.

        Args:
            features: the feature maps (B, C, ...) the pooler reads. proposals: B
                :class:`~priors3d.nn.rpn.Proposals`. gt_boxes: B (G_b, 6); gt_labels: B (G_b,) thing indices.
        """
        if not len(proposals) == len(gt_boxes) == len(gt_labels):
            raise ValueError(f"proposals ({len(proposals)}), gt_boxes ({len(gt_boxes)}) and gt_labels "
                             f"({len(gt_labels)}) must hold one entry per scan")
        targets, batch_index, levels = self.sample(proposals, gt_boxes, gt_labels, generator)
        pooled = self.pooler(features, targets.boxes, batch_index.to(targets.boxes.device), levels)
        logits, deltas = self.classifier(pooled)
        return classifier_losses(logits, deltas, targets)

    @torch.no_grad()
    def predict(self, features: Sequence[torch.Tensor], proposals: Sequence,
                volume_shape: Sequence[int]) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per scan (boxes (D, 6), labels (D,) thing index, scores (D,)) by :func:`decode_detections`."""
        results = []
        for b, props in enumerate(proposals):
            batch_index = torch.full((len(props),), b, dtype=torch.long, device=props.boxes.device)
            pooled = self.pooler(features, props.boxes, batch_index, props.levels)
            logits, deltas = self.classifier(pooled)
            results.append(decode_detections(logits, deltas, props.boxes, volume_shape,
                                             score_threshold=self.score_threshold, nms=self.nms,
                                             box_coder=self.box_coder))
        return results
