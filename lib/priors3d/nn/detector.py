"""What the two-stage 3D detectors share (3D-SIS, Chapter 3; RevealNet, Chapter 4): their detection
settings, the frozen colour stream, and the 3D-RPN and RoI head built from those settings.

:class:`DetectorConfig` holds the settings both models read (anchors, colour, anchor association and
sampling, classifier proposals, detection NMS); :class:`priors3d.models.sis.SISConfig` and
:class:`priors3d.models.revealnet.RevealNetConfig` add their own. :class:`ColorDetector` is the base
module: it keeps the frozen 2D encoder (Section 3.5.1: pre-trained, fixed, always in eval mode),
back-projects a sample's frames (:meth:`ColorDetector.color_volume`) and builds the
:class:`~priors3d.nn.rpn.RegionProposalNetwork` and :class:`~priors3d.nn.roi.RoIHead` of its config.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import nn

from ..classes import NUM_THINGS
from ..geometry.boxes import BoxCoder
from ..io import JsonConfig
from .backprojection import freeze_encoder, sample_color_volume
from .blocks import stack_channels_last
from .roi import RoIHead
from .rpn import RegionProposalNetwork

__all__ = ["DetectorConfig", "ColorDetector"]


@dataclass
class DetectorConfig(JsonConfig):
    """The settings shared by the 3D detectors; saved in checkpoints (:class:`~priors3d.io.JsonConfig`), which
    refuse another configuration.

    Anchor sizes are in voxels (x, y, z), a small and a large set (one per RPN level). The sampling values
    are 3D-SIS's measured ones at our scale (``docs/3d-sis.md``): 512 anchors and 64 RoIs per scan (Section
    3.6: 64 and 16), classifier background IoU [0, 0.5), scaled classifier deltas, test-time NMS.
    """

    anchors_small: list = field(default_factory=list)
    anchors_large: list = field(default_factory=list)
    num_classes: int = NUM_THINGS
    voxel_size: float = 0.08
    use_color: bool = True
    color_channels: int = 0
    rpn_hidden: int = 32
    classifier_hidden: tuple = (128, 128, 64)
    # anchor association and sampling (Sections 3.5.3, 3.6)
    rpn_positive: float = 0.35
    rpn_negative: float = 0.15
    rpn_batch: int = 512
    rpn_balance_boxes: bool = True
    rpn_nms_train: float = 0.7
    rpn_nms_test: float = 0.7
    rpn_post_nms_train: int = 128
    rpn_post_nms_test: int = 300
    rpn_pre_nms_per_shape: bool = False  # RegionProposalNetwork.pre_nms_per_shape (docs/3d-sis.md section 7)
    rpn_pre_nms_peaks: bool = False  # RegionProposalNetwork.pre_nms_peaks (docs/3d-sis.md section 7)
    # classifier proposals (Section 3.6: 16 per scan; 64 here) and its detections
    cls_batch: int = 64
    cls_fg_threshold: float = 0.5
    cls_bg_threshold: tuple = (0.0, 0.5)
    classifier_delta_weights: tuple = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0)
    cls_gt_jitter: int = 0  # sample_proposals' gt_jitter: jittered ground-truth RoIs (docs/3d-sis.md section 7)
    roi_align: bool = False  # roi_align_3d instead of roi_pool_3d (docs/3d-sis.md section 7)
    detection_nms: float = 0.3
    score_threshold: float = 0.05
    depth_tolerance: float | None = None


class ColorDetector(nn.Module):
    """Base of the detectors: the config, the frozen colour encoder and the builders of the RPN and RoI head.

    The memory layouts of the network's inputs are class attributes that a subclass (or an instance, to
    compare) sets: ``channels_last_geometry`` and ``channels_last_color`` store the batch's geometry or
    colour volumes with the channels innermost (:func:`~priors3d.nn.blocks.stack_channels_last`), the
    faster layout for oneDNN's convolutions on the CPU; a channels-last colour volume is also the
    back-projection's own order, so it saves that layer's transpose (``docs/3d-sis.md`` section 4).

    Args:
        config: a :class:`DetectorConfig` (both anchor sets non-empty).
        color_encoder: the trained 2D encoder, required when ``config.use_color`` (frozen here).
    """

    channels_last_geometry = False
    channels_last_color = False

    def __init__(self, config: DetectorConfig, color_encoder: nn.Module | None = None):
        super().__init__()
        if not config.anchors_small or not config.anchors_large:
            raise ValueError("config.anchors_small and config.anchors_large must both be non-empty (voxels)")
        if config.use_color and color_encoder is None:
            raise ValueError("config.use_color is True: pass the trained 2D color_encoder")
        self.config = config
        self.color_encoder = freeze_encoder(color_encoder) if config.use_color else None
        self.feature_cache = None

    def train(self, mode: bool = True):
        super().train(mode)
        if self.color_encoder is not None:
            self.color_encoder.eval()
        return self

    def use_feature_cache(self, cache) -> "ColorDetector":
        """Keep the frozen encoder's per-frame features in ``cache`` (a
        :class:`~priors3d.nn.frame_features.FrameFeatureCache`, or None for none); the outputs are the same."""
        self.feature_cache = cache
        return self

    def color_volume(self, sample) -> torch.Tensor | None:
        """(C, X, Y, Z) back-projected 2D features of a detection sample's frames, or None without colour."""
        if self.color_encoder is None:
            return None
        return sample_color_volume(self.color_encoder, sample, self.config.color_channels, self.config.depth_tolerance,
                                   cache=self.feature_cache, channels_last=self.channels_last_color)

    def input_volumes(self, samples) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The network inputs of samples of one shape: geometry (B, 2, X, Y, Z) and the back-projected
        colour (B, C, X, Y, Z) or None, each in the layout its class attribute names."""
        def stack(volumes, channels_last: bool):
            return stack_channels_last(volumes) if channels_last else torch.stack(volumes)

        colors = [self.color_volume(s) for s in samples]
        geometry = stack([s.geometry for s in samples], self.channels_last_geometry)
        return geometry, None if colors[0] is None else stack(colors, self.channels_last_color)

    def _build_rpn(self, in_channels: Sequence[int], stride: int | Sequence[int], head_norm: str | None = None,
                   anchors: Sequence | None = None) -> RegionProposalNetwork:
        """The 3D-RPN of the config on feature maps of ``in_channels`` at ``stride`` input voxels per cell (one
        for every level, or one per level); ``anchors``: the (A_l, 3) sizes of each level, by default the
        config's small and large ones."""
        cfg = self.config
        if anchors is None:
            anchors = [cfg.anchors_small, cfg.anchors_large]
        anchors = [torch.tensor(a, dtype=torch.float32) for a in anchors]
        return RegionProposalNetwork(
            list(in_channels), anchors, stride=stride, hidden_channels=cfg.rpn_hidden,
            positive_threshold=cfg.rpn_positive, negative_threshold=cfg.rpn_negative,
            batch_size_per_scan=cfg.rpn_batch, balance_boxes=cfg.rpn_balance_boxes,
            nms_train=cfg.rpn_nms_train, nms_test=cfg.rpn_nms_test,
            post_nms_train=cfg.rpn_post_nms_train, post_nms_test=cfg.rpn_post_nms_test, head_norm=head_norm,
            pre_nms_per_shape=cfg.rpn_pre_nms_per_shape, pre_nms_peaks=cfg.rpn_pre_nms_peaks)

    def _build_roi_head(self, in_channels: int, stride: int, level_to_map: Sequence[int],
                        rpn: RegionProposalNetwork) -> RoIHead:
        """The RoI head of the config, pooling 4 x 4 x 4 (Section 3.5.3) from two maps at ``stride``, the map of
        each anchor level given by ``level_to_map``."""
        cfg = self.config
        return RoIHead(
            in_channels, cfg.num_classes, spatial_scales=[1.0 / stride] * 2, level_to_map=tuple(level_to_map),
            pooled_size=4, hidden=tuple(cfg.classifier_hidden), box_coder=BoxCoder(cfg.classifier_delta_weights),
            batch_size=cfg.cls_batch, fg_threshold=cfg.cls_fg_threshold, bg_threshold=tuple(cfg.cls_bg_threshold),
            score_threshold=cfg.score_threshold, nms=cfg.detection_nms, level_of_boxes=rpn.anchor_generator.assign_level,
            align=cfg.roi_align, gt_jitter=cfg.cls_gt_jitter)
