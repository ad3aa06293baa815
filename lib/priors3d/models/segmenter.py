"""Semantic segmentation with the pre-training backbone: the downstream network of Chapter 5's fine-tuning.

As in the public code, the fine-tuned network is the pre-training's sparse Res-UNet
(:class:`~priors3d.nn.sparse_unet.SparseResUNet`) with its last 1 x 1 x 1 layer giving class logits instead
of the 32-d contrastive features (not normalised). :meth:`SparseSegmenter.from_pretrained` copies every
pre-trained weight but that last layer's, which starts afresh; a network built with the same seed and no
copy is the "from scratch" baseline.

Loss: cross-entropy over the voxels that hold a labelled point (:class:`~priors3d.data.labelled.LabelledFrame`),
a voxel taking the most frequent label among its labelled points; void (0) is ignored, as the benchmark
ignores its unlabelled points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..classes import CLASSES
from ..io import JsonConfig
from ..nn.sparse import SparseTensor, voxel_mode, voxelize
from ..nn.sparse_unet import SparseResUNet
from ..validation import check_positive

__all__ = ["STAGES", "SegmenterConfig", "SparseSegmenter"]

#: Fine-tuning is one stage.
STAGES = ("finetune",)


@dataclass
class SegmenterConfig(JsonConfig):
    """The network's shape (as :class:`~priors3d.models.csc.CSCConfig`'s backbone) and its classes;
    ``voxel_size`` in metres."""

    voxel_size: float = 0.04
    in_channels: int = 3
    num_classes: int = len(CLASSES)
    stem: int = 16
    planes: tuple = (16, 32, 64, 64, 64, 48, 32, 32)
    layers: tuple = (1, 1, 1, 1, 1, 1, 1, 1)
    bn_momentum: float = 0.05

    def __post_init__(self):
        check_positive("voxel_size", self.voxel_size, "metres")


class SparseSegmenter(nn.Module):
    """Per-voxel class logits from a sparse Res-UNet.

    Args:
        config: a :class:`SegmenterConfig`.
    """

    def __init__(self, config: SegmenterConfig):
        super().__init__()
        self.config = config
        self.backbone = SparseResUNet(config.in_channels, config.num_classes, stem=config.stem,
                                      planes=config.planes, layers=config.layers, normalize=False,
                                      bn_momentum=config.bn_momentum)

    @classmethod
    def from_pretrained(cls, pretrained: nn.Module, num_classes: int = len(CLASSES)) -> "SparseSegmenter":
        """A segmenter with every weight of ``pretrained`` (a :class:`~priors3d.models.csc.ContrastiveSceneContexts`)
        but its final projection's, which keeps this network's fresh initialisation (seed torch first)."""
        c = pretrained.config
        model = cls(SegmenterConfig(voxel_size=c.voxel_size, in_channels=c.in_channels, num_classes=num_classes,
                                    stem=c.stem, planes=tuple(c.planes), layers=tuple(c.layers),
                                    bn_momentum=c.bn_momentum))
        own = model.backbone.state_dict()
        copied = {k: v for k, v in pretrained.backbone.state_dict().items() if not k.startswith("project.")}
        own.update(copied)
        model.backbone.load_state_dict(own)
        return model.to(next(pretrained.parameters()).device)

    def forward(self, x: SparseTensor) -> torch.Tensor:
        """(N, num_classes) logits of a voxelised view's N voxels."""
        return self.backbone(x)["out"]

    def losses(self, samples, stage: str = "finetune", generator: torch.Generator | None = None) -> dict:
        """``{"loss_ce": cross-entropy over the labelled voxels}`` of a batch of
        :class:`~priors3d.data.labelled.LabelledFrame` voxelised together (batch index = item); 0 (with a
        gradient of zeros) when no voxel holds a label. ``generator`` is unused: nothing is sampled."""
        if stage not in STAGES:
            raise ValueError(f"stage={stage!r} is not a stage; expected one of {STAGES}")
        device = next(self.parameters()).device
        points = torch.from_numpy(np.concatenate([s.points for s in samples])).to(device)
        colors = torch.from_numpy(np.concatenate([s.colors for s in samples])).to(device)
        sizes = [len(s.points) for s in samples]
        batch = torch.repeat_interleave(torch.arange(len(samples)), torch.tensor(sizes)).to(device)
        view, inverse = voxelize(points, self.config.voxel_size, colors, batch)
        offsets = np.cumsum([0] + sizes[:-1])
        rows = torch.from_numpy(np.concatenate([s.labelled + o for s, o in zip(samples, offsets)])).to(device)
        ids = torch.from_numpy(np.concatenate([s.labels for s in samples])).to(device)
        target = voxel_mode(inverse[rows], ids, len(view.coords))
        logits = self(view)
        if not bool((target > 0).any()):
            return {"loss_ce": logits.sum() * 0.0}
        return {"loss_ce": nn.functional.cross_entropy(logits, target, ignore_index=0)}
