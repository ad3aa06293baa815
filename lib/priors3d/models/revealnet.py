"""RevealNet: semantic instance completion of RGB-D scans (Chapter 4), scaled to the compact synthetic scans.

RevealNet detects the objects of a partial scan and predicts each one's *complete* geometry, seen and unseen,
in one forward pass (Fig. 4.2):

1. **Colour features** (Section 4.4.1): the frozen 2D encoder's features back-projected into the grid, as
   in 3D-SIS (:func:`priors3d.nn.backprojection.sample_color_volume`).
2. **One encoder-decoder backbone** (Table 4.10, :class:`RevealNetBackbone`): a geometry and a colour stream
   (a stride-2 convolution and a ResBlock each, Table 4.9), concatenated (F1), a combine convolution and
   ResBlock (F2), an encoder block (F3), and a decoder back to the input resolution with skip connections:
   a transposed convolution and ResBlock (F4), concatenated with F1, and another (F5). A 1x1x1 convolution
   of F5 gives the scene-level completion proxy.
3. **Detection** (Section 4.4.2): anchors from k-means on the amodal boxes, small ones on F2 and large
   ones on F3, the 3D-RPN (:class:`~priors3d.nn.rpn.RegionProposalNetwork`, InstanceNorm in its hidden
   layer as Table 4.11), and the RoI head (:class:`~priors3d.nn.roi.RoIHead`) pooling each RoI from F2 or
   F3 by its anchor level, with class-specific box refinement.
4. **Completion** (Section 4.4.3, :class:`~priors3d.nn.mask.CompletionHead`): F5 cropped by each box, five
   resolution-keeping convolutions (kernels 9, 7, 5, 3, 1), one occupancy channel per class; the box's
   class channel is its complete mask.

The five losses of Section 4.4 are summed with weight 1: objectness and box Huber (RPN), classification
cross entropy and box refinement (RoI head), instance completion BCE over the pairs with IoU >= 0.5 and the
ground-truth boxes (Section 4.5.2) against m'_i, the complete mask inside both boxes, and the global proxy
BCE of F5 against the union of the complete objects.

Every setting is a field of :class:`RevealNetConfig`; the reductions against Tables 4.9-4.11 and the
measured decisions are recorded in ``docs/revealnet.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..data.datasets import GEOMETRY_CHANNELS, DetectionSample, padded_shape
from ..geometry.boxes import box_iou, clip_boxes
from ..nn.anchors import kmeans_anchor_sizes, split_anchor_sizes
from ..nn.blocks import Bottleneck3d, conv3d, norm3d
from ..nn.detector import ColorDetector, DetectorConfig
from ..nn.mask import CompletionHead, box_logits, box_window, mask_targets
from ..nn.matching import IGNORE, POSITIVE, Matcher

__all__ = ["RevealNetConfig", "RevealNetBackbone", "RevealNet", "Completions", "STAGES", "proxy_target",
           "anchors_from_amodal_boxes"]

#: RevealNet trains jointly, end to end, in one stage (Section 4.5.2).
STAGES = ("joint",)


@dataclass
class RevealNetConfig(DetectorConfig):
    """Every knob of RevealNet: the shared detection settings of :class:`~priors3d.nn.detector.DetectorConfig`
    (3D-SIS's measured sampling) and the backbone and completion settings; saved in checkpoints, which
    refuse another configuration.

    Anchor sizes are in voxels (x, y, z): small ones (no side above 1.125 m) on F2, large ones on F3.
    ``use_completion=False`` is the *no compl* ablation (no completion head and no proxy),
    ``use_proxy=False`` the *no proxy* one, ``use_color=False`` *no color*.
    """

    classifier_hidden: tuple = (128, 64, 64)  # Table 4.11: (256, 128, 128)
    use_completion: bool = True
    use_proxy: bool = True
    # backbone widths (Table 4.10: 32, 128, 64, 32) and the encoder's second stride (Table 4.10: 2)
    stream_width: int = 16
    encoder_width: int = 32
    skip_width: int = 16
    decoder_width: int = 8  # 16 before 2026-12-17: 0.63x the training time, same accuracy (docs/revealnet.md §2)
    combine_stride: int = 1
    norm: str = "instance"
    # completion (Section 4.4.3; Table 4.11's head width: 64)
    completion_width: int = 8
    completion_batch: int = 8  # pairs per chunk; 16 before, with decoder_width (docs/revealnet.md §2)
    completion_iou: float = 0.5
    completion_context: int = 0
    completion_threshold: float = 0.5
    completion_pos_weight: float = 1.0


def _conv_block(conv: nn.Module, norm: str, width: int) -> nn.Sequential:
    """A convolution, its normalisation, ReLU and a ResBlock (one row group of Table 4.10)."""
    return nn.Sequential(conv, *norm3d(norm, width), nn.ReLU(inplace=True), Bottleneck3d(width, norm=norm))


class RevealNetBackbone(nn.Module):
    """The unified encoder-decoder of Table 4.10: five feature maps F1..F5 and the proxy logits.

    With s = ``combine_stride`` (2 in Table 4.10, 1 by default here: see ``docs/revealnet.md``):

    forward: geometry (B, 2, X, Y, Z), color (B, C, X, Y, Z) or None, X, Y, Z multiples of 2 s ->
    ``{"F1": (B, 2 w_s or w_s, X/2, ...), "F2", "F3": (B, w_e, X/(2 s), ...), "F4": (B, w_k, X/2, ...),
    "F5": (B, w_d, X, Y, Z), "proxy": (B, 1, X, Y, Z) logits}``.
    """

    def __init__(self, config: RevealNetConfig):
        super().__init__()
        n, ws, we, wk, wd = config.norm, config.stream_width, config.encoder_width, config.skip_width, config.decoder_width
        s = int(config.combine_stride)
        if s not in (1, 2):
            raise ValueError(f"combine_stride={config.combine_stride!r} must be 1 or 2")
        self.stride = 2 * s
        self.geometry = _conv_block(nn.Conv3d(GEOMETRY_CHANNELS, ws, 2, stride=2), n, ws)  # geometry0 .. block0
        self.color = None
        f1 = ws
        if config.use_color:
            self.color = _conv_block(nn.Conv3d(config.color_channels, ws, 2, stride=2), n, ws)  # color1 .. block1
            f1 += ws
        down = nn.Conv3d(f1, we, 2, stride=2) if s == 2 else conv3d(f1, we, 3)
        self.combine = _conv_block(down, n, we)  # combine2 .. block2 (F2)
        self.encoder = _conv_block(conv3d(we, we, 3), n, we)  # encoder3 .. block3 (F3)
        up = nn.ConvTranspose3d(we, wk, 2, stride=2) if s == 2 else conv3d(we, wk, 3)
        self.skip = _conv_block(up, n, wk)  # skip4 .. block4 (F4)
        self.decoder = _conv_block(nn.ConvTranspose3d(f1 + wk, wd, 2, stride=2), n, wd)  # concat5 .. block5 (F5)
        self.proxy = nn.Conv3d(wd, 1, 1)  # proxy5

    def forward(self, geometry, color=None) -> dict:
        if geometry.ndim != 5 or any(d % self.stride for d in geometry.shape[2:]):
            raise ValueError(f"geometry must be (B, 2, X, Y, Z) with X, Y, Z multiples of {self.stride}, "
                             f"got {tuple(geometry.shape)} (pad it: DetectionSample.padded)")
        f1 = self.geometry(geometry)
        if self.color is not None:
            if color is None:
                raise ValueError("this backbone uses colour; pass color (B, C, X, Y, Z)")
            f1 = torch.cat([f1, self.color(color)], dim=1)
        f2 = self.combine(f1)
        f3 = self.encoder(f2)
        f4 = self.skip(f3)
        f5 = self.decoder(torch.cat([f1, f4], dim=1))
        return {"F1": f1, "F2": f2, "F3": f3, "F4": f4, "F5": f5, "proxy": self.proxy(f5)}


@dataclass
class Completions:
    """RevealNet's output for one scan. D detections; boxes in voxel units of the sample's grid.

    Attributes:
        boxes: (D, 6) float32 amodal boxes; labels: (D,) int64 thing index; scores: (D,) float32.
        masks: (D, X, Y, Z) bool complete geometry of each detection (inside its box), or None
            (``with_masks=False``, or the *no compl* ablation).
        proxy: (X, Y, Z) float32 probability of the scene-level completion proxy, or None.
    """

    boxes: torch.Tensor
    labels: torch.Tensor
    scores: torch.Tensor
    masks: torch.Tensor | None = None
    proxy: torch.Tensor | None = None


def proxy_target(samples) -> torch.Tensor:
    """(B, 1, X, Y, Z) float32 target of the global completion proxy (Section 4.4.3): 1 where any complete
    object of the sample is, the union of ``DetectionSample.complete``, else 0."""
    return torch.stack([s.complete.any(dim=0) for s in samples]).float()[:, None]


class RevealNet(ColorDetector):
    """The RevealNet network: colour back-projection, unified backbone, 3D-RPN, RoI head, completion head.

    Args:
        config: a :class:`RevealNetConfig` (anchors must be set).
        color_encoder: the frozen 2D encoder (required when ``config.use_color``), kept in eval mode.
    """

    # the colour volume channels-last: no transpose after back-projection, a faster first colour convolution;
    # the InstanceNorm after it returns torch's default layout, which the rest of the network keeps
    channels_last_color = True

    def __init__(self, config: RevealNetConfig, color_encoder: nn.Module | None = None):
        super().__init__(config, color_encoder)
        self.backbone = RevealNetBackbone(config)
        stride, w = self.backbone.stride, config.encoder_width
        self.rpn = self._build_rpn([w, w], stride, head_norm=config.norm)
        self.roi_head = self._build_roi_head(w, stride, (0, 1), self.rpn)  # small RoIs pool F2, large F3
        self.completion = None
        if config.use_completion:
            self.completion = CompletionHead(config.decoder_width, config.num_classes, config.completion_width,
                                             norm=config.norm)
        self.completion_matcher = Matcher([config.completion_iou], [IGNORE, POSITIVE])

    def features(self, samples) -> tuple[dict, tuple]:
        """Backbone maps of samples of one shape (a multiple of the backbone's stride) and that shape."""
        shapes = {tuple(s.geometry.shape[1:]) for s in samples}
        if len(shapes) != 1:
            raise ValueError(f"samples must share one volume shape to be batched, got {sorted(shapes)}")
        geometry, color = self.input_volumes(samples)
        return self.backbone(geometry, color), shapes.pop()

    # --- training -------------------------------------------------------------------------------------
    def losses(self, samples, stage: str = "joint", generator: torch.Generator | None = None) -> dict:
        """The losses of Section 4.4 on a batch of chunks (amodal boxes, complete masks), summed by the loop.

        Args:
            samples: a :class:`DetectionSample` or a list of them, made with ``boxes="amodal"`` and
                ``complete_masks=True``, of one shape that is a multiple of the backbone's stride
                (:class:`~priors3d.data.datasets.ChunkDataset` pads to even sizes).
            stage: "joint", the only stage.
            generator: CPU generator for the anchor, RoI and completion sampling.
        Returns:
            ``loss_rpn_cls``, ``loss_rpn_box``, ``loss_cls``, ``loss_box`` and, with completion,
            ``loss_completion`` (mean BCE over the batch's pairs) and, with the proxy, ``loss_proxy``.
        """
        if stage not in STAGES:
            raise ValueError(f"stage={stage!r} is not a stage; expected one of {STAGES}")
        samples = [samples] if isinstance(samples, DetectionSample) else list(samples)
        if self.config.use_completion and any(s.complete is None for s in samples):
            raise ValueError("RevealNet trains on complete masks: make samples with complete_masks=True")
        shapes = {tuple(s.geometry.shape[1:]) for s in samples}
        if len(shapes) == 1:  # pad to the backbone's stride (unobserved voxels at the high end)
            target = padded_shape(shapes.pop(), self.backbone.stride)
            samples = [s.padded(target) for s in samples]
        maps, shape = self.features(samples)
        levels = [maps["F2"], maps["F3"]]
        # Amodal boxes may leave a chunk; the network sees only the chunk, so it regresses their clipped part.
        gt_boxes = [clip_boxes(s.boxes, shape) for s in samples]
        proposals, losses = self.rpn(levels, shape, gt_boxes, generator=generator)
        losses.update(self.roi_head.losses(levels, proposals, gt_boxes, [s.labels for s in samples],
                                           generator=generator))
        if self.completion is None:
            return losses
        terms = [self._completion_terms(maps["F5"][b], s, gt, p.boxes, generator)
                 for b, (s, gt, p) in enumerate(zip(samples, gt_boxes, proposals))]
        terms = [t for per_scan in terms for t in per_scan]
        losses["loss_completion"] = torch.stack(terms).mean() if terms else maps["F5"].sum() * 0.0
        if self.config.use_proxy:
            losses["loss_proxy"] = F.binary_cross_entropy_with_logits(maps["proxy"], proxy_target(samples))
        return losses

    def _completion_terms(self, f5, sample, gt, proposal_boxes, generator) -> list[torch.Tensor]:
        """Per-pair BCE against m'_i for the proposals with IoU >= completion_iou to an object and the objects'
        own boxes (with their ground-truth classes), at most ``completion_batch`` pairs per scan."""
        cfg = self.config
        if len(gt) == 0:
            return []
        candidates = torch.cat([proposal_boxes.detach(), gt])
        matched, labels = self.completion_matcher(box_iou(gt, candidates))
        keep = torch.nonzero(labels == POSITIVE).flatten()
        if len(keep) > cfg.completion_batch:
            keep = keep[torch.randperm(len(keep), generator=generator)[:cfg.completion_batch]]
        boxes, matched = candidates[keep], matched[keep]
        logits = self.box_completion_logits(f5, boxes, sample.labels[matched])
        targets = mask_targets(boxes, gt, matched, sample.complete)
        pos_weight = f5.new_tensor(cfg.completion_pos_weight)
        return [F.binary_cross_entropy_with_logits(l, t, pos_weight=pos_weight)
                for (_, l), t in zip(logits, targets) if l.numel() > 1]

    def box_completion_logits(self, f5, boxes, classes) -> list[tuple[tuple, torch.Tensor]]:
        """Completion logits of each box's class channel over its window (:func:`~priors3d.nn.mask.box_logits`
        on F5 (C, X, Y, Z) with ``completion_context``); windows of one voxel give an empty tensor
        (InstanceNorm needs more than one value)."""
        windows = [box_window(b, f5.shape[1:]) for b in boxes]
        solid = [r for r, (lo, hi) in enumerate(windows) if np.prod([h - l for l, h in zip(lo, hi)]) > 1]
        out = [(lo, f5.new_zeros((0, 0, 0))) for lo, _ in windows]
        if solid:
            rows = torch.tensor(solid, dtype=torch.long)
            for r, result in zip(solid, box_logits(self.completion, (f5,), boxes[rows], classes[rows],
                                                   context=self.config.completion_context)):
                out[r] = result
        return out

    # --- inference ------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, sample: DetectionSample, with_masks: bool = True) -> Completions:
        """Detect and complete the objects of a whole scan or chunk in one forward pass.

        The volume is padded to a multiple of the backbone's stride (unobserved voxels at the high end);
        proposals, classification and per-class NMS as 3D-SIS's (``rpn_nms_test``, ``score_threshold``,
        ``detection_nms``), boxes clipped to the scan, and, if ``with_masks`` and the model completes,
        each detection's complete mask: its class channel inside its box above ``completion_threshold``.
        """
        was_training = self.training
        self.eval()
        try:
            shape = tuple(sample.geometry.shape[1:])
            padded = sample.padded(padded_shape(shape, self.backbone.stride))
            maps, volume = self.features([padded])
            levels = [maps["F2"], maps["F3"]]
            proposals, _ = self.rpn(levels, volume)
            boxes, labels, scores = self.roi_head.predict(levels, proposals, volume)[0]
            boxes = clip_boxes(boxes, shape)
            solid = (torch.round(boxes[:, :3]) < torch.round(boxes[:, 3:])).all(dim=1)
            boxes, labels, scores = boxes[solid], labels[solid], scores[solid]
            crop = (slice(0, shape[0]), slice(0, shape[1]), slice(0, shape[2]))
            proxy = torch.sigmoid(maps["proxy"][0, 0][crop]) if self.completion is not None else None
            masks = None
            if with_masks and self.completion is not None:
                masks = torch.zeros((len(boxes),) + shape, dtype=torch.bool, device=boxes.device)
                for d, (lo, logits) in enumerate(self.box_completion_logits(maps["F5"][0], boxes, labels)):
                    if logits.numel():
                        region = tuple(slice(l, l + n) for l, n in zip(lo, logits.shape))
                        masks[d][region] = torch.sigmoid(logits) > self.config.completion_threshold
            return Completions(boxes, labels, scores, masks, proxy)
        finally:
            self.train(was_training)


def anchors_from_amodal_boxes(box_sizes_voxels: np.ndarray, voxel_size: float, k: int = 9, seed: int = 0):
    """Small and large anchor sizes (voxels) from training amodal box sizes: k-means with k = 9 (Section 4.5.1),
    large when any side exceeds 1.125 m (Section 4.4.2)."""
    sizes = kmeans_anchor_sizes(np.asarray(box_sizes_voxels, dtype=np.float64), k, seed=seed)
    small, large = split_anchor_sizes(sizes, voxel_size, rule="axis")
    return np.asarray(small).tolist(), np.asarray(large).tolist()
