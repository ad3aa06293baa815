"""3D-SIS: semantic instance segmentation of RGB-D scans (Chapter 3), scaled to the compact synthetic scans.

The model (Fig. 3.2, Table 3.8):

1. **Colour features** (Section 3.5.1): a frozen 2D encoder (:class:`priors3d.nn.enet.ENetEncoder`,
   pre-trained on 2D semantic segmentation) turns each RGB frame into a coarse feature map, and the
   back-projection layer (:func:`priors3d.nn.backprojection.backproject_features`) lifts it into the voxel
   grid, max-pooled over views.
2. **Detection backbone** (Section 3.5.2): a geometry stream on the TSDF and a colour stream on the
   back-projected features, each a downsampling convolution and residual bottlenecks, joined by
   concatenation; a combine block gives the first feature map (small anchors), one more block with a
   max-pool gives the second, with a larger receptive field (large anchors).
3. **3D-RPN** (Section 3.5.3, :class:`priors3d.nn.rpn.RegionProposalNetwork`) on both maps, then **3D RoI
   pooling** to 4 x 4 x 4 and the **classification head** (:class:`priors3d.nn.roi.RoIHead`).
4. **Mask backbone and head** (Sections 3.5.2, 3.5.4, :class:`priors3d.nn.mask.MaskBackbone`) at full
   resolution on geometry and colour, run on each box's padded window (overlapping windows joined); the
   box's class channel is its mask.

Every setting is a field of :class:`SISConfig`. The reductions against Table 3.8 (8 cm voxels, stride 2,
narrower layers, BatchNorm) and the measured decisions behind the settings that differ from the
dissertation (anchors drawn per box, 64 RoIs per scan, classifier background IoU [0, 0.5), scaled box
deltas, test-time NMS, mask loss weight, observed-surface boxes) are recorded, with their measurements, in
``docs/3d-sis.md``. Three detection options differ from :class:`DetectorConfig`'s defaults, which
RevealNet keeps: proposals pre-selected at local score peaks, RoIAlign instead of RoI max pooling, and
four jittered copies of each ground-truth box among the classifier's RoIs (``docs/3d-sis.md`` section 7).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..data.datasets import GEOMETRY_CHANNELS, DetectionSample
from ..geometry.boxes import box_iou
from ..nn.anchors import kmeans_anchor_sizes, split_anchor_sizes
from ..nn.blocks import Bottleneck3d, conv_relu
from ..nn.detector import ColorDetector, DetectorConfig
from ..nn.mask import MaskBackbone, box_mask_logits, mask_targets
from ..nn.matching import IGNORE, POSITIVE, Matcher

__all__ = ["SISConfig", "SISBackbone", "SIS3D", "Detections", "window_masks", "thin_anchor_split", "STAGES"]

#: Training stages of Section 3.6, each keeping the losses before it (1:1).
STAGES = ("rpn", "classifier", "mask")


@dataclass
class SISConfig(DetectorConfig):
    """Every knob of the 3D-SIS model: the shared detection settings of
    :class:`~priors3d.nn.detector.DetectorConfig` and the backbone and mask settings; saved in checkpoints,
    which refuse another configuration. Small anchors have a volume below 1 m^3 (Section 3.5.2).
    """

    geometry_widths: tuple = (16, 32)
    color_width: int = 16
    combine_width: int = 32
    mask_branch_width: int = 8
    mask_width: int = 16
    stride: int = 2
    batch_norm: bool = True
    # masks (Section 3.5.4)
    mask_batch: int = 16
    mask_iou: float = 0.5
    mask_threshold: float = 0.5
    mask_pos_weight: float = 3.0
    # detection options that 3D-SIS adopts and RevealNet does not yet: measured with two seeds on every
    # variant in docs/3d-sis.md section 7 (detection mAP@0.5 +2.7 to +11.7, masks +1.1 to +16.1)
    rpn_pre_nms_peaks: bool = True
    roi_align: bool = True
    cls_gt_jitter: int = 4
    # thin anchors at full resolution: the small anchors whose shortest side is at most ``thin_anchor_side``
    # metres form a third RPN level at stride 1, on a map of ``fine_width`` channels (None: none;
    # SISBackbone, docs/3d-sis.md section 7)
    thin_anchor_side: float | None = None
    fine_width: int = 16


class SISBackbone(nn.Module):
    """Detection backbone (Table 3.8 geo_*, color_*, combine_*): two feature maps at ``stride``.

    forward: geometry (B, 2, X, Y, Z), color (B, C, X, Y, Z) or None ->
    [level1 (B, F, x, y, z), level2 (B, F, x, y, z)] with x = floor(X / stride) etc. With
    ``config.thin_anchor_side`` a third map follows at full resolution for the thin anchors, fine
    (B, fine_width, X, Y, Z): two 3x3x3 convolutions of 8 channels on the geometry, concatenated with level1
    upsampled to the input grid (nearest), joined by a 1x1x1 convolution. The colour reaches it through level1.
    """

    def __init__(self, config: SISConfig):
        super().__init__()
        g1, g2 = config.geometry_widths
        s, bn = config.stride, "batch" if config.batch_norm else None
        self.geometry = nn.Sequential(
            conv_relu(GEOMETRY_CHANNELS, g1, s, stride=s, norm=bn),  # geo_1
            Bottleneck3d(g1, norm=bn), Bottleneck3d(g1, norm=bn),  # geo_2 .. geo_7
            conv_relu(g1, g2, 3, norm=bn),  # geo_8 (stride 1 here)
            Bottleneck3d(g2, norm=bn), Bottleneck3d(g2, norm=bn),  # geo_9 .. geo_14
        )
        c = config.color_width
        self.color = None
        joined = g2
        if config.use_color:
            self.color = nn.Sequential(
                conv_relu(config.color_channels, c, s, stride=s, norm=bn),  # color_1
                Bottleneck3d(c, norm=bn), nn.MaxPool3d(3, 1, 1),  # color_2 .. color_5
                conv_relu(c, c, 3, norm=bn),  # color_6 (stride 1 here)
                Bottleneck3d(c, norm=bn), nn.MaxPool3d(3, 1, 1),  # color_7 .. color_10
            )
            joined += c
        w = config.combine_width
        self.level1 = nn.Sequential(conv_relu(joined, w, 3, norm=bn), Bottleneck3d(w, norm=bn))  # combine_1..4
        self.level2 = nn.Sequential(Bottleneck3d(w, norm=bn), nn.MaxPool3d(3, 1, 1))  # combine_5 .. combine_8
        self.fine_geometry = self.fine = None
        if config.thin_anchor_side is not None:
            self.fine_geometry = nn.Sequential(conv_relu(GEOMETRY_CHANNELS, 8, 3, norm=bn), conv_relu(8, 8, 3, norm=bn))
            self.fine = conv_relu(w + 8, config.fine_width, 1, norm=bn)

    def forward(self, geometry, color=None):
        x = self.geometry(geometry)
        if self.color is not None:
            if color is None:
                raise ValueError("this backbone uses colour; pass color (B, C, X, Y, Z)")
            x = torch.cat([x, self.color(color)], dim=1)
        f1 = self.level1(x)
        maps = [f1, self.level2(f1)]
        if self.fine is not None:
            up = F.interpolate(f1, size=tuple(geometry.shape[2:]), mode="nearest")
            maps.append(self.fine(torch.cat([up, self.fine_geometry(geometry)], dim=1)))
        return maps


def thin_anchor_split(anchors_small, voxel_size: float, thin_side: float) -> tuple[list, list]:
    """The small anchor sizes (A, 3) in voxels split into (the others, the thin ones): thin when the shortest
    side is at most ``thin_side`` metres. Both parts must be non-empty."""
    small = torch.as_tensor(anchors_small, dtype=torch.float64)
    sides = small.min(dim=1).values * voxel_size  # (A,) shortest side of each anchor, metres
    thin = sides <= thin_side
    if thin.all() or not thin.any():
        raise ValueError(f"thin_anchor_side={thin_side!r} m makes {int(thin.sum())} of the {len(small)} small anchors "
                         f"thin (their shortest sides: {[round(v, 3) for v in sides.tolist()]} m); expected some but not all")
    return small[~thin].tolist(), small[thin].tolist()


@dataclass
class Detections:
    """Final detections of one scan. D detections; boxes in voxel units of the sample's grid.

    Attributes:
        boxes: (D, 6) float32; labels: (D,) int64 thing index; scores: (D,) float32 class probability;
        masks: (D, X, Y, Z) bool per-voxel instance masks (None before the mask stage is trained).
        mask_windows: where the masks come from, per detection ``(lo, probabilities)``: the start (3 ints) of
            its box window and the (dx, dy, dz) float32 object probabilities over it (None without masks);
            :meth:`thresholded` cuts them at another threshold without a second forward pass.
    """

    boxes: torch.Tensor
    labels: torch.Tensor
    scores: torch.Tensor
    masks: torch.Tensor | None = None
    mask_windows: list | None = None

    def thresholded(self, threshold: float) -> "Detections":
        """These detections with masks of the voxels whose object probability is above ``threshold``."""
        if self.mask_windows is None:
            raise ValueError("these detections have no mask probabilities (mask_windows is None); "
                             "predict them with with_masks=True")
        masks = window_masks(self.mask_windows, tuple(self.masks.shape[1:]), threshold, self.masks.device)
        return replace(self, masks=masks)


def window_masks(windows, shape, threshold: float, device=None) -> torch.Tensor:
    """(D, X, Y, Z) bool masks of ``shape`` from D ``(lo, probabilities)`` windows: True where a probability is
    above ``threshold``, False outside each window."""
    masks = torch.zeros((len(windows),) + tuple(shape), dtype=torch.bool, device=device)
    for d, (lo, probabilities) in enumerate(windows):
        if probabilities.numel():
            region = tuple(slice(l, l + n) for l, n in zip(lo, probabilities.shape))
            masks[d][region] = probabilities > threshold
    return masks


class SIS3D(ColorDetector):
    """The 3D-SIS network: colour back-projection, detection backbone, 3D-RPN, RoI classifier, masks.

    Args:
        config: a :class:`SISConfig` (anchors must be set).
        color_encoder: the frozen 2D encoder (required when ``config.use_color``); it is kept in eval mode
            and receives no gradient (Section 3.5.1; the public code freezes it too).
    """

    # the whole network runs channels-last (its BatchNorm and convolutions keep the layout): 0.82-0.87x the
    # step time of torch's default layout on the CPU (docs/3d-sis.md section 4)
    channels_last_geometry = channels_last_color = True

    def __init__(self, config: SISConfig, color_encoder: nn.Module | None = None):
        super().__init__(config, color_encoder)
        self.backbone = SISBackbone(config)
        w = config.combine_width
        if config.thin_anchor_side is None:
            self.rpn = self._build_rpn([w, w], config.stride)
        else:  # a third level: the thin anchors at stride 1 on the fine map
            small, thin = thin_anchor_split(config.anchors_small, config.voxel_size, config.thin_anchor_side)
            self.rpn = self._build_rpn([w, w, config.fine_width], [config.stride, config.stride, 1],
                                       anchors=[small, config.anchors_large, thin])
        # Every RoI pools from the last feature map, as Table 3.8's cls_1 reads the end of the backbone.
        self.roi_head = self._build_roi_head(w, config.stride, (1,) * self.rpn.num_levels, self.rpn)
        self.mask_matcher = Matcher([config.mask_iou], [IGNORE, POSITIVE])
        self.mask_backbone = MaskBackbone(GEOMETRY_CHANNELS, config.color_channels if config.use_color else 0,
                                          config.num_classes, config.mask_branch_width, config.mask_width)

    # --- training -------------------------------------------------------------------------------------
    def losses(self, samples, stage: str, generator: torch.Generator | None = None) -> dict:
        """Training losses of a batch for a stage of Section 3.6 (each stage keeps the earlier losses).

        Args:
            samples: a :class:`DetectionSample` or a list of them with one volume shape (pad chunks with
                :meth:`DetectionSample.padded`, as :class:`~priors3d.data.datasets.ChunkDataset` does).
            stage: one of :data:`STAGES`.
            generator: CPU generator for the anchor, proposal and mask sampling.
        Returns:
            a dict of scalar tensors: ``loss_rpn_cls``, ``loss_rpn_box`` (summed over the batch's sampled
            anchors and divided by their number); from stage "classifier" on also ``loss_cls``,
            ``loss_box`` (over the batch's sampled RoIs, ``cls_batch`` per scan); in stage "mask" also ``loss_mask``
            (mean over scans).
        """
        if stage not in STAGES:
            raise ValueError(f"stage={stage!r} is not a stage; expected one of {STAGES}")
        samples = [samples] if isinstance(samples, DetectionSample) else list(samples)
        shapes = {tuple(s.geometry.shape[1:]) for s in samples}
        if len(shapes) != 1:
            raise ValueError(f"samples must share one volume shape to be batched, got {sorted(shapes)}")
        shape = shapes.pop()
        geometry, color = self.input_volumes(samples)
        features = self.backbone(geometry, color)
        proposals, losses = self.rpn(features, shape, [s.boxes for s in samples], generator=generator,
                                     propose=stage != "rpn")
        if stage == "rpn":
            return losses
        losses.update(self.roi_head.losses(features[:2], proposals, [s.boxes for s in samples],
                                           [s.labels for s in samples], generator=generator))
        if stage == "mask":
            colors = [None] * len(samples) if color is None else list(color)
            terms = [self._mask_loss(s, g, c, p.boxes, generator)
                     for s, g, c, p in zip(samples, geometry, colors, proposals)]
            losses["loss_mask"] = torch.stack(terms).mean()
        return losses

    def _mask_loss(self, sample, geometry, color, proposal_boxes, generator) -> torch.Tensor:
        """BCE of the class channel on boxes with IoU >= mask_iou to an object, plus the objects' own boxes,
        with object voxels weighted ``mask_pos_weight`` against empty ones (``docs/3d-sis.md``).
        geometry (2, X, Y, Z) and color (C, X, Y, Z) or None: the sample's network inputs."""
        cfg = self.config
        gt = sample.boxes
        if len(gt) == 0:
            return sample.geometry.new_zeros(())
        candidates = torch.cat([proposal_boxes.detach(), gt])
        matched, labels = self.mask_matcher(box_iou(gt, candidates))
        keep = torch.nonzero(labels == POSITIVE).flatten()
        if len(keep) > cfg.mask_batch:
            keep = keep[torch.randperm(len(keep), generator=generator)[:cfg.mask_batch]]
        boxes, matched = candidates[keep], matched[keep]
        logits = box_mask_logits(self.mask_backbone, geometry, color, boxes, sample.labels[matched])
        targets = mask_targets(boxes, gt, matched, sample.instance)
        pos_weight = sample.geometry.new_tensor(cfg.mask_pos_weight)
        terms = [F.binary_cross_entropy_with_logits(l, t, pos_weight=pos_weight)
                 for (_, l), t in zip(logits, targets) if l.numel() > 0]
        return torch.stack(terms).mean() if terms else sample.geometry.new_zeros(())

    # --- inference ------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, sample: DetectionSample, with_masks: bool = True) -> Detections:
        """Detect objects in a whole scan or chunk in one forward pass (Section 3.9).

        Proposals (NMS ``rpn_nms_test``, 0.7, keeping ``rpn_post_nms_test``, 300), RoI classification with
        class-specific box refinement, detections with a class probability above ``score_threshold`` (low,
        so that average precision sees the whole ranking) reduced by per-class NMS (``detection_nms``), and,
        if ``with_masks``, each detection's mask: its class channel inside its box, above ``mask_threshold``
        (the probabilities kept in ``mask_windows``).
        """
        was_training = self.training
        self.eval()
        try:
            cfg = self.config
            geometry, color = self.input_volumes([sample])
            features = self.backbone(geometry, color)
            shape = tuple(sample.geometry.shape[1:])
            proposals, _ = self.rpn(features, shape)
            boxes, labels, scores = self.roi_head.predict(features[:2], proposals, shape)[0]
            if not with_masks:
                return Detections(boxes, labels, scores)
            windows = [(lo, torch.sigmoid(crop)) for lo, crop in
                       box_mask_logits(self.mask_backbone, geometry[0], None if color is None else color[0], boxes,
                                       labels)]
            masks = window_masks(windows, shape, cfg.mask_threshold, geometry.device)
            return Detections(boxes, labels, scores, masks, windows)
        finally:
            self.train(was_training)


def anchors_from_boxes(box_sizes_voxels: np.ndarray, voxel_size: float, k: int = 14, seed: int = 0):
    """Small and large anchor sizes (voxels) from training box sizes: k-means, split at 1 m^3 (Section 3.5.2)."""
    sizes = kmeans_anchor_sizes(np.asarray(box_sizes_voxels, dtype=np.float64), k, seed=seed)
    small, large = split_anchor_sizes(sizes, voxel_size)
    return np.asarray(small).tolist(), np.asarray(large).tolist()
