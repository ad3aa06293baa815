"""Semantic segmentation with the pre-training backbone: the downstream network of Chapter 5's fine-tuning.

As in the public code, the fine-tuned network is the pre-training's sparse Res-UNet
(:class:`~priors3d.nn.sparse_unet.SparseResUNet`) with its last 1 x 1 x 1 layer giving class logits instead
of the 32-d contrastive features (not normalised). :meth:`SparseSegmenter.from_pretrained` copies every
pre-trained weight but that last layer's, which starts afresh; a network built with the same seed and no
copy is the "from scratch" baseline.

Loss: cross-entropy over the voxels that hold a labelled point (:class:`~priors3d.data.labelled.LabelledFrame`),
a voxel taking the most frequent label among its labelled points; void (0) is ignored, as the benchmark
ignores its unlabelled points.

Instance segmentation (``SegmenterConfig.offsets``, Section 5.6's "clustering algorithm", after PointGroup):
an offset head on the penultimate features (as the public code's: 1 x 1 layer, BatchNorm, ReLU, 1 x 1 layer
to 3) predicts each voxel's vector to its instance centre in metres. Its losses are PointGroup's voting-centre
losses, over the voxels holding a labelled point of an instance: L1, the mean of ``sum |pred - gt|``, and
direction, the mean of ``-cos(pred, gt)``, each weighted 1 beside the cross-entropy. ``gt`` runs from the voxel's
centre to the instance centre (the public code starts it at the voxel's corner). A voxel takes the most
frequent instance id of its labelled points. At test time :func:`cluster_instances` groups the shifted voxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..classes import CLASSES, THING_IDS
from ..io import JsonConfig
from ..nn.sparse import SparseTensor, voxel_mode, voxelize
from ..nn.sparse_unet import SparseResUNet
from ..validation import check_positive

__all__ = ["STAGES", "SegmenterConfig", "SparseSegmenter", "predicted_classes", "cluster_instances"]

#: Fine-tuning is one stage.
STAGES = ("finetune",)


@dataclass
class SegmenterConfig(JsonConfig):
    """The network's shape (as :class:`~priors3d.models.csc.CSCConfig`'s backbone) and its classes;
    ``voxel_size`` in metres; ``offsets``: add the instance-centre offset head (module docstring)."""

    voxel_size: float = 0.04
    in_channels: int = 3
    num_classes: int = len(CLASSES)
    stem: int = 16
    planes: tuple = (16, 32, 64, 64, 64, 48, 32, 32)
    layers: tuple = (1, 1, 1, 1, 1, 1, 1, 1)
    bn_momentum: float = 0.05
    offsets: bool = False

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
        width = config.planes[-1]
        self.offset_head = nn.Sequential(nn.Linear(width, width), nn.BatchNorm1d(width, momentum=config.bn_momentum),
                                         nn.ReLU(), nn.Linear(width, 3)) if config.offsets else None

    @classmethod
    def from_pretrained(cls, pretrained: nn.Module, num_classes: int = len(CLASSES),
                        offsets: bool = False) -> "SparseSegmenter":
        """A segmenter with every weight of ``pretrained`` (a :class:`~priors3d.models.csc.ContrastiveSceneContexts`)
        but its final projection's and the offset head's (with ``offsets``), which keep this network's fresh
        initialisation (seed torch first)."""
        c = pretrained.config
        model = cls(SegmenterConfig(voxel_size=c.voxel_size, in_channels=c.in_channels, num_classes=num_classes,
                                    stem=c.stem, planes=tuple(c.planes), layers=tuple(c.layers),
                                    bn_momentum=c.bn_momentum, offsets=offsets))
        own = model.backbone.state_dict()
        copied = {k: v for k, v in pretrained.backbone.state_dict().items() if not k.startswith("project.")}
        own.update(copied)
        model.backbone.load_state_dict(own)
        return model.to(next(pretrained.parameters()).device)

    def forward(self, x: SparseTensor) -> torch.Tensor:
        """(N, num_classes) logits of a voxelised view's N voxels."""
        return self.backbone(x)["out"]

    def outputs(self, x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(N, num_classes) logits and (N, 3) offsets to the instance centres in metres (None without the
        offset head) of a voxelised view's N voxels."""
        out = self.backbone(x)
        return out["out"], None if self.offset_head is None else self.offset_head(out["features"])

    def losses(self, samples, stage: str = "finetune", generator: torch.Generator | None = None) -> dict:
        """``{"loss_ce": cross-entropy over the labelled voxels}`` of a batch of
        :class:`~priors3d.data.labelled.LabelledFrame` voxelised together (batch index = item), with the offset
        head also ``"loss_offset"`` and ``"loss_direction"`` (module docstring; the items need instance
        targets); each 0 (with a gradient of zeros) when no voxel holds its label. ``generator`` is unused:
        nothing is sampled."""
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
        logits, votes = self.outputs(view)
        losses = {"loss_ce": nn.functional.cross_entropy(logits, target, ignore_index=0)
                  if bool((target > 0).any()) else logits.sum() * 0.0}
        if votes is None:
            return losses
        if any(s.instances is None for s in samples):
            raise ValueError("the offset head needs instance targets; make the dataset with instances=True")
        # instance ids made unique over the batch (item k's id i -> i + k * stride), then one centre per voxel
        stride = max(int(s.instances.max()) if len(s.instances) else 0 for s in samples) + 1
        instance = np.concatenate([np.where(s.instances > 0, s.instances + k * stride, 0)
                                   for k, s in enumerate(samples)])
        centres = np.concatenate([s.centres for s in samples]).astype(np.float32)
        voxel_instance = voxel_mode(inverse[rows], instance, len(view.coords))
        held = voxel_instance > 0
        if not bool(held.any()):
            zero = votes.sum() * 0.0
            return {**losses, "loss_offset": zero, "loss_direction": zero}
        table = torch.zeros(int(instance.max()) + 1, 3, device=device)
        table[torch.as_tensor(instance, device=device)] = torch.from_numpy(centres).to(device)
        voxel_centres = (view.coords[held, 1:].to(votes.dtype) + 0.5) * self.config.voxel_size
        gt = table[voxel_instance[held]] - voxel_centres
        pred = votes[held]
        losses["loss_offset"] = (pred - gt).abs().sum(1).mean()
        losses["loss_direction"] = -nn.functional.cosine_similarity(pred, gt, dim=1, eps=1e-8).mean()
        return losses


def predicted_classes(logits: torch.Tensor) -> torch.Tensor:
    """(N,) int64 predicted class of each of N voxels from its (N, C) logits: void (0) is never predicted."""
    return logits[:, 1:].argmax(1) + 1


def cluster_instances(coords: torch.Tensor, logits: torch.Tensor, offsets: torch.Tensor, voxel_size: float,
                      radius: float = 1.5, min_voxels: int = 10) -> tuple[list, np.ndarray, np.ndarray]:
    """Instances of one view from its voxels' predictions (Section 5.6, after PointGroup's breadth-first search).

    Each voxel of a predicted thing class (:data:`~priors3d.classes.THING_IDS`) moves from its centre by its
    offset; two moved voxels within ``radius`` voxels of each other (1.5, the public code's 3 cm at 2 cm
    voxels) with the same predicted class (:func:`predicted_classes`) are linked, and each connected group of
    at least ``min_voxels`` voxels is an instance of that class, scored by the mean raw logit of the class over
    its voxels (the public code's validation). The public code keeps groups of 50 voxels at 2 cm and then
    proposals of 100; our frames at 4 cm hold a quarter as many voxels per area, and the evaluation skips
    regions under 10 voxels, so 10 is the default.

    Args:
        coords: (N, 3) int voxel coordinates; logits: (N, C) class logits (void never predicted);
        offsets: (N, 3) metres; voxel_size: metres.
    Returns:
        (K,) list of (n_k,) int64 voxel rows, (K,) int64 semantic ids, (K,) float64 scores.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    logits = logits.detach().cpu()
    labels = predicted_classes(logits).numpy()
    things = np.flatnonzero(np.isin(labels, THING_IDS))
    moved = (coords.cpu().numpy()[things] + 0.5) + offsets.detach().cpu().numpy()[things] / voxel_size
    pairs = cKDTree(moved).query_pairs(radius, output_type="ndarray") if len(things) else np.zeros((0, 2), int)
    pairs = pairs[labels[things][pairs[:, 0]] == labels[things][pairs[:, 1]]]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(things), len(things)))
    _, component = connected_components(graph, directed=False)
    groups, classes, scores = [], [], []
    for c in np.unique(component):
        rows = things[component == c]
        if len(rows) >= min_voxels:
            cls = int(labels[rows[0]])
            groups.append(rows)
            classes.append(cls)
            scores.append(float(logits[rows, cls].mean()))
    return groups, np.array(classes, np.int64), np.array(scores, np.float64)
