"""The 3D region proposal network of 3D-SIS (Section 3.5.3; Table 3.8 rows rpn_*).

Per level, :class:`RPNHead` scores every anchor (object vs background) and regresses Eq. 3.1 deltas.
:class:`RegionProposalNetwork` composes the heads with :class:`~priors3d.nn.anchors.AnchorGenerator`,
:class:`~priors3d.nn.matching.Matcher`, :func:`~priors3d.nn.matching.sample_labels`, the
:class:`~priors3d.geometry.boxes.BoxCoder` (unscaled Eq. 3.1 deltas) and :func:`~priors3d.geometry.boxes.nms_3d`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry.boxes import BoxCoder, box_iou, clip_boxes, nms_3d
from ..validation import check_int
from .anchors import AnchorGenerator
from .blocks import conv3d, norm3d
from .matching import IGNORE, NEGATIVE, POSITIVE, Matcher, sample_labels

__all__ = ["RPNHead", "Proposals", "RegionProposalNetwork", "neighbourhood_max"]


class RPNHead(nn.Module):
    """One level of the 3D-RPN head (Table 3.8: rpn_1, rpn_cls_1, rpn_bbox_1).

    A 3x3x3 convolution (padding 1) with ReLU, then two 1x1x1 convolutions: ``2 * A`` objectness
    logits and ``6 * A`` box deltas per cell. Output channel ``2 * a + c`` is class c (0 background,
    1 object) of anchor a, and channel ``6 * a + d`` is delta d of anchor a. The two 1x1x1 layers
    start from N(0, 0.01^2) weights and zero bias (detectron2's choice; the reference uses PyTorch's
    default init), so an untrained head proposes the anchors themselves with objectness ~0.5.

    Args:
        in_channels: C of the feature map. num_anchors: A anchors per cell. hidden_channels: width
            of the 3x3x3 layer (256 in 3D-SIS and RevealNet).
        norm: a normalisation of :data:`~priors3d.nn.blocks.NORMS` between the 3x3x3 layer and its ReLU
            (None in 3D-SIS; RevealNet's Table 4.11 has InstanceNorm there, norm6 / norm8).
    """

    def __init__(self, in_channels: int, num_anchors: int, hidden_channels: int, norm: str | None = None):
        super().__init__()
        for name, value in (("in_channels", in_channels), ("num_anchors", num_anchors), ("hidden_channels", hidden_channels)):
            check_int(name, value, 1)
        self.num_anchors = int(num_anchors)
        self.conv = conv3d(in_channels, hidden_channels, 3)
        self.norm = nn.Sequential(*norm3d(norm, hidden_channels))
        self.cls = conv3d(hidden_channels, 2 * num_anchors, 1)
        self.bbox = conv3d(hidden_channels, 6 * num_anchors, 1)
        for layer in (self.cls, self.bbox):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (B, C, x, y, z) -> (logits (B, x*y*z*A, 2), deltas (B, x*y*z*A, 6)), rows in the
        :meth:`~priors3d.nn.anchors.AnchorGenerator.anchors` order (cell x, y, z, then anchor)."""
        if x.ndim != 5 or x.shape[1] != self.conv.in_channels:
            raise ValueError(f"x must have shape (B, {self.conv.in_channels}, x, y, z), got {tuple(x.shape)}")
        h = F.relu(self.norm(self.conv(x)))
        batch = x.shape[0]
        logits = self.cls(h).permute(0, 2, 3, 4, 1).reshape(batch, -1, 2)
        deltas = self.bbox(h).permute(0, 2, 3, 4, 1).reshape(batch, -1, 6)
        return logits, deltas


@dataclass
class Proposals:
    """Region proposals of one scan, sorted by descending objectness.

    Attributes:
        boxes: (P, 6) float32, input-voxel units, clipped to the volume, non-empty.
        scores: (P,) float32 objectness probability.
        levels: (P,) int64 anchor level each proposal came from (its RoI-pooling feature map).
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    levels: torch.Tensor

    def __len__(self) -> int:
        return self.boxes.shape[0]


def neighbourhood_max(values: torch.Tensor) -> torch.Tensor:
    """(x, y, z, ...) -> the largest value over the 3 x 3 x 3 cells around each cell (those inside the grid),
    separately for each trailing index: ``max_pool3d`` with kernel 3, stride 1 and padding 1, as one
    running maximum per axis (a maximum is exact, so the values are the same): 0.7 ms against 14.9 ms for
    ``max_pool3d`` on the (A, x, y, z) view of a chunk's 28 x 28 x 20 x 12 scores, one thread."""
    for axis in range(3):
        n = values.shape[axis]
        if n == 1:
            continue
        out = values.clone()
        below, above = out.narrow(axis, 0, n - 1), out.narrow(axis, 1, n - 1)
        below.copy_(torch.maximum(below, values.narrow(axis, 1, n - 1)))
        above.copy_(torch.maximum(above, values.narrow(axis, 0, n - 1)))
        values = out
    return values


class RegionProposalNetwork(nn.Module):
    """3D-RPN over several anchor levels (Sections 3.5.3 and 3.6; reference 1.3-1.7, 1.14).

    Args:
        in_channels: channels of each level's feature map.
        anchor_sizes: (A_l, 3) anchor extents in input voxels per level (Table 3.7; for instance
            from :func:`~priors3d.nn.anchors.kmeans_anchor_sizes` and
            :func:`~priors3d.nn.anchors.split_anchor_sizes`). Kept as buffers of
            :attr:`anchor_generator`, so ``state_dict`` carries them.
        stride: input voxels per feature cell, one integer shared by all levels (4 in 3D-SIS) or one per level
            (:class:`~priors3d.nn.anchors.AnchorGenerator`).
        hidden_channels: width of each head's 3x3x3 layer (256 in Table 3.8; 64 suits a CPU).
        positive_threshold, negative_threshold, allow_low_quality: the :class:`Matcher` (0.35 / 0.15).
        batch_size_per_scan, positive_fraction: anchors sampled per scan for the loss (64, 0.5;
            Section 3.6), jointly over levels as in the reference.
        balance_boxes: draw the positive anchors so that each ground-truth box gets about the same
            share of them (:func:`~priors3d.nn.matching.sample_labels` with ``matched_gt``); False
            (3D-SIS) draws them uniformly, so large boxes, with many positive anchors, dominate.
        pre_nms_train, post_nms_train, nms_train: proposals kept before NMS, after NMS, and the NMS
            IoU threshold in training; ``*_test`` the same in evaluation. The NMS thresholds 0.7 /
            0.3 are the dissertation's (Section 3.6); the reference's benchmark config uses 0.5 / 0.1.
        pre_nms_per_shape: choose the ``pre_nms`` candidates per anchor shape (each of the A shapes of
            all levels keeps its best ``ceil(pre_nms / A)``) instead of the best ``pre_nms`` of all anchors,
            so that a shape whose objects score low (thin displays) still reaches NMS (``docs/3d-sis.md``
            section 7). False: the global top ``pre_nms``, the reference's rule.
        pre_nms_peaks: only anchors whose objectness is the largest of their shape's anchors in the 3 x 3 x 3
            cells around their own (ties all kept) are candidates (:meth:`_peaks`): an object whose anchors
            score high over many cells then gives one candidate per shape instead of hundreds, and a thin
            object's best anchor reaches the candidates (``docs/3d-sis.md`` section 7). False: every anchor,
            the reference's rule.
        smooth_l1_beta: switch point of the Huber (smooth L1) box loss. 1/9 as in Faster R-CNN's RPN;
            the reference uses sigma = 2, i.e. beta = 0.25.
        head_norm: the normalisation inside each :class:`RPNHead` (None; RevealNet: "instance").
        allow_border: True (our default) lets every anchor take part in the loss; False ignores
            anchors not fully inside the volume (min >= 0 and max <= dim), the reference behaviour.
            Our synthetic chunks are small, so requiring large anchors to lie fully inside would
            discard most of them and leave objects near the border without positives.

    Losses (training with ground truth only): ``loss_rpn_cls`` is the two-class cross-entropy,
    averaged over all sampled anchors of the batch; ``loss_rpn_box`` is the smooth L1 between the
    positive anchors' deltas and their :func:`~priors3d.geometry.boxes.encode_boxes` targets, summed
    and divided by the number of sampled anchors (detectron2's normalisation; the reference divides
    by the number of positives per level).
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        anchor_sizes: Sequence,
        stride: int | Sequence[int],
        hidden_channels: int = 64,
        positive_threshold: float = 0.35,
        negative_threshold: float = 0.15,
        allow_low_quality: bool = False,
        batch_size_per_scan: int = 64,
        positive_fraction: float = 0.5,
        balance_boxes: bool = False,
        pre_nms_train: int = 1000,
        post_nms_train: int = 300,
        nms_train: float = 0.7,
        pre_nms_test: int = 1000,
        post_nms_test: int = 100,
        nms_test: float = 0.3,
        smooth_l1_beta: float = 1.0 / 9.0,
        allow_border: bool = True,
        head_norm: str | None = None,
        pre_nms_per_shape: bool = False,
        pre_nms_peaks: bool = False,
    ):
        super().__init__()
        if len(in_channels) != len(anchor_sizes):
            raise ValueError(f"in_channels has {len(in_channels)} levels but anchor_sizes has {len(anchor_sizes)}")
        for name, value in (
            ("batch_size_per_scan", batch_size_per_scan),
            ("pre_nms_train", pre_nms_train),
            ("post_nms_train", post_nms_train),
            ("pre_nms_test", pre_nms_test),
            ("post_nms_test", post_nms_test),
        ):
            check_int(name, value, 1)
        if not smooth_l1_beta >= 0:
            raise ValueError(f"smooth_l1_beta={smooth_l1_beta!r} must be >= 0")
        self.anchor_generator = AnchorGenerator(anchor_sizes, stride)
        self.heads = nn.ModuleList(
            RPNHead(c, self.anchor_generator.num_anchors(level), hidden_channels, head_norm) for level, c in enumerate(in_channels)
        )
        if not 0.0 <= negative_threshold <= positive_threshold <= 1.0:
            raise ValueError(f"thresholds must satisfy 0 <= negative_threshold <= positive_threshold <= 1, got "
                             f"negative_threshold={negative_threshold!r}, positive_threshold={positive_threshold!r}")
        self.matcher = Matcher([negative_threshold, positive_threshold], [NEGATIVE, IGNORE, POSITIVE],
                               allow_low_quality)
        self.box_coder = BoxCoder()
        self.batch_size_per_scan = int(batch_size_per_scan)
        self.positive_fraction = float(positive_fraction)
        self.balance_boxes = bool(balance_boxes)
        self.pre_nms = {True: int(pre_nms_train), False: int(pre_nms_test)}
        self.post_nms = {True: int(post_nms_train), False: int(post_nms_test)}
        self.nms_threshold = {True: float(nms_train), False: float(nms_test)}
        for value in self.nms_threshold.values():
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"NMS thresholds must lie in [0, 1], got nms_train={nms_train!r}, nms_test={nms_test!r}")
        self.smooth_l1_beta = float(smooth_l1_beta)
        self.allow_border = bool(allow_border)
        self.pre_nms_per_shape = bool(pre_nms_per_shape)
        self.pre_nms_peaks = bool(pre_nms_peaks)

    @property
    def num_levels(self) -> int:
        """Number of anchor levels (one feature map and head each)."""
        return self.anchor_generator.num_levels

    def forward(
        self,
        features: Sequence[torch.Tensor],
        volume_shape: Sequence[int],
        gt_boxes: Sequence[torch.Tensor] | None = None,
        generator: torch.Generator | None = None,
        propose: bool = True,
    ) -> tuple[list[Proposals], dict[str, torch.Tensor]]:
        """Propose boxes and, in training, compute the RPN losses.

        Args:
            features: one (B, C_l, x_l, y_l, z_l) tensor per level.
            volume_shape: (X, Y, Z) of the input volume in voxels (proposals are clipped to it).
            gt_boxes: per scan a (G_b, 6) tensor of ground-truth boxes in input voxels, or None.
            generator: CPU ``torch.Generator`` for the anchor sampling (None: torch's global RNG).
            propose: False skips the proposals (a training stage that only reads the losses, as 3D-SIS's
                first); the losses are the same.

        Returns:
            proposals: B :class:`Proposals` (detached), ``post_nms`` at most per scan; ``[]`` without ``propose``.
            losses: ``{"loss_rpn_cls", "loss_rpn_box"}`` when ``self.training`` and ``gt_boxes`` is
                given, else ``{}``.
        """
        if len(features) != self.num_levels:
            raise ValueError(f"features must hold {self.num_levels} levels, got {len(features)}")
        batch = features[0].shape[0]
        if any(f.ndim != 5 or f.shape[0] != batch for f in features):
            raise ValueError(f"features must all be (B, C, x, y, z) with one B, got {[tuple(f.shape) for f in features]}")
        shape = tuple(int(d) for d in volume_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"volume_shape={volume_shape!r} must be 3 positive integers (X, Y, Z)")
        logits, deltas, anchors, levels = [], [], [], []
        for level, (head, f) in enumerate(zip(self.heads, features)):
            lg, dl = head(f)
            logits.append(lg)
            deltas.append(dl)
            anchors.append(self.anchor_generator.anchors(level, f.shape[2:]))
            levels.append(torch.full((anchors[-1].shape[0],), level, dtype=torch.long, device=f.device))
        logits, deltas = torch.cat(logits, 1), torch.cat(deltas, 1)
        anchors, levels = torch.cat(anchors), torch.cat(levels)

        grids = [tuple(int(n) for n in f.shape[2:]) for f in features]
        proposals = [self._propose(anchors, levels, logits[b].detach(), deltas[b].detach(), shape, grids)
                     for b in range(batch)] if propose else []
        losses: dict[str, torch.Tensor] = {}
        if self.training and gt_boxes is not None:
            if len(gt_boxes) != batch:
                raise ValueError(f"gt_boxes must hold one (G, 6) tensor per scan ({batch}), got {len(gt_boxes)}")
            losses = self._losses(anchors, logits, deltas, gt_boxes, shape, generator, grids)
        return proposals, losses

    @torch.no_grad()
    def _propose(self, anchors, levels, logits, deltas, shape, grids=None) -> Proposals:
        """Objectness of every anchor; with ``pre_nms_peaks`` only the peaks go on (``grids``: the (x, y, z)
        cells of each level); decode and clip their boxes, drop empty ones, top ``pre_nms`` by objectness (per
        anchor shape with ``pre_nms_per_shape``), NMS, keep ``post_nms``. Each box is decoded from its own row,
        so decoding only the peaks gives the boxes that decoding every anchor would."""
        mode = self.training
        scores = logits.softmax(dim=1)[:, 1]
        if self.pre_nms_peaks:
            if grids is None:
                raise ValueError("pre_nms_peaks needs grids, the (x, y, z) cells of each level")
            rows = torch.nonzero(self._peaks(scores, grids)).flatten()
            boxes = clip_boxes(self.box_coder.decode(deltas[rows], anchors[rows]), shape)
        else:
            rows, boxes = None, clip_boxes(self.box_coder.decode(deltas, anchors), shape)
        nonempty = torch.nonzero(((boxes[:, 3:] - boxes[:, :3]) > 0).all(dim=1)).flatten()  # rows of boxes
        valid = nonempty if rows is None else rows[nonempty]  # anchor indices, ascending
        if self.pre_nms_per_shape:
            candidates = self._best_per_shape(valid, scores, self._shape_ids(levels), self.pre_nms[mode])
        else:
            candidates = valid[scores[valid].topk(min(self.pre_nms[mode], valid.numel())).indices]
        boxes = boxes[candidates if rows is None else torch.searchsorted(rows, candidates)]
        keep = nms_3d(boxes, scores[candidates], self.nms_threshold[mode], self.post_nms[mode])
        return Proposals(boxes[keep], scores[candidates[keep]], levels[candidates[keep]])

    def _peaks(self, scores, grids) -> torch.Tensor:
        """(N,) bool: the anchors whose score is the largest of their shape's anchors in the 3 x 3 x 3 cells
        around their own (ties all kept); ``scores`` (N,) in :meth:`forward`'s order (levels in turn, cells x, y,
        z, then the anchor), ``grids`` the (x, y, z) cells of each level."""
        masks, start = [], 0
        for level, cells in enumerate(grids):
            count = math.prod(cells) * self.anchor_generator.num_anchors(level)
            level_scores = scores[start:start + count].reshape(*cells, -1)
            masks.append((level_scores >= neighbourhood_max(level_scores)).reshape(-1))
            start += count
        if start != len(scores):
            raise ValueError(f"grids {grids} hold {start} anchors, scores {len(scores)}")
        return torch.cat(masks)

    def _shape_ids(self, levels) -> torch.Tensor:
        """(N,) anchor shape of each anchor, 0 .. A - 1 over all levels, from the (N,) level of each anchor in
        :meth:`forward`'s order (levels in turn, the anchor index fastest within a cell)."""
        counts = torch.tensor([self.anchor_generator.num_anchors(l) for l in range(self.num_levels)],
                              device=levels.device)
        starts = torch.searchsorted(levels, torch.arange(self.num_levels, device=levels.device))
        within = torch.arange(len(levels), device=levels.device) - starts[levels]
        return (counts.cumsum(0) - counts)[levels] + within % counts[levels]

    def _best_per_shape(self, rows, scores, shape_ids, count: int) -> torch.Tensor:
        """Of ``rows`` (anchor indices), the best ``ceil(count / A)`` by score of each of the A anchor shapes,
        best first overall."""
        quota = math.ceil(count / sum(self.anchor_generator.num_anchors(l) for l in range(self.num_levels)))
        rows = rows[scores[rows].argsort(descending=True)]
        ids, grouped = torch.sort(shape_ids[rows], stable=True)  # by shape, best first within each
        start = torch.searchsorted(ids, ids, right=False)  # where each row's shape begins
        chosen = grouped[(torch.arange(len(ids), device=ids.device) - start) < quota]
        return rows[chosen.sort().values]  # back to best first overall

    def anchor_labels(self, anchors: torch.Tensor, gt: torch.Tensor, shape: Sequence[int],
                      grids: Sequence[Sequence[int]] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Match anchors (N, 6) to one scan's ground truth (G, 6) with :attr:`matcher` ->
        (matched_gt (N,) int64, labels (N,) int8); unless ``allow_border``, anchors not inside the
        volume ``shape`` (X, Y, Z) are ignored (label -1) and never count as a box's best anchor.

        ``grids``, the (x, y, z) cells of each level when ``anchors`` are :meth:`forward`'s (every level's
        in turn), computes the IoU only for the anchors that overlap a box
        (:meth:`~priors3d.nn.anchors.AnchorGenerator.intersecting`; a quarter of them in a training chunk)
        and 0 for the rest: the same matrix as :func:`box_iou` of all anchors, at a fraction of the cost."""
        gt = torch.as_tensor(gt, dtype=anchors.dtype, device=anchors.device)
        if gt.ndim != 2 or gt.shape[1] != 6:
            raise ValueError(f"each gt_boxes entry must have shape (G, 6), got {tuple(gt.shape)}")
        if grids is None:
            iou = box_iou(gt, anchors)
        else:
            overlapping = torch.cat([self.anchor_generator.intersecting(level, cells, gt)
                                     for level, cells in enumerate(grids)])
            if overlapping.numel() != anchors.shape[0]:
                raise ValueError(f"grids {list(grids)} hold {overlapping.numel()} anchors, anchors {anchors.shape[0]}")
            columns = torch.nonzero(overlapping).flatten()
            iou = anchors.new_zeros((gt.shape[0], anchors.shape[0]))
            iou[:, columns] = box_iou(gt, anchors[columns])
        if self.allow_border:
            return self.matcher(iou)
        upper = torch.tensor(shape, dtype=anchors.dtype, device=anchors.device)
        inside = (anchors[:, :3] >= 0).all(dim=1) & (anchors[:, 3:] <= upper).all(dim=1)
        iou[:, ~inside] = -1.0  # outside anchors can never be a box's best anchor
        matched, labels = self.matcher(iou)
        labels[~inside] = IGNORE
        return matched, labels

    def _losses(self, anchors, logits, deltas, gt_boxes, shape, generator, grids) -> dict[str, torch.Tensor]:
        # The scans' sampled rows are read from logits and deltas (B, N, .) in one gather each, then split
        # per scan: the same terms, and a backward pass that fills one (B, N, .) gradient instead of B.
        sampled, positives, targets = [], [], []
        for gt in gt_boxes:
            gt = torch.as_tensor(gt, dtype=anchors.dtype, device=anchors.device)
            matched, labels = self.anchor_labels(anchors, gt, shape, grids)
            pos, neg = sample_labels(labels, self.batch_size_per_scan, self.positive_fraction, generator,
                                     matched_gt=matched if self.balance_boxes else None)
            sampled.append(torch.cat([pos, neg]))
            positives.append(pos)
            targets.append(((labels[sampled[-1]] == POSITIVE).long(), self.box_coder.encode(gt[matched[pos]], anchors[pos])))

        def per_scan(values, rows):
            scans = torch.cat([torch.full_like(r, b) for b, r in enumerate(rows)])
            return values[scans, torch.cat(rows)].split([len(r) for r in rows])

        cls_terms = [F.cross_entropy(l, t, reduction="sum") for l, (t, _) in zip(per_scan(logits, sampled), targets)]
        box_terms = [F.smooth_l1_loss(d, t, beta=self.smooth_l1_beta, reduction="sum")
                     for d, (_, t) in zip(per_scan(deltas, positives), targets) if len(t) > 0]
        num_sampled = sum(len(r) for r in sampled)
        denominator = max(num_sampled, 1)
        box_sum = torch.stack(box_terms).sum() if box_terms else deltas.sum() * 0.0
        return {"loss_rpn_cls": torch.stack(cls_terms).sum() / denominator, "loss_rpn_box": box_sum / denominator}
