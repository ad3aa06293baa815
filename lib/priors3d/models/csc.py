"""Contrastive Scene Contexts pre-training (Chapter 5, Section 5.3), scaled to the compact synthetic scans.

One training step on a batch of frame pairs (:class:`~priors3d.data.pairs.PairSample`):

1. Each view's points are voxelised (:func:`~priors3d.nn.sparse.voxelize`, colour features averaged per
   voxel); all first views of the batch form one sparse tensor, all second views another.
2. The sparse Res-UNet (:class:`~priors3d.nn.sparse_unet.SparseResUNet`) gives each voxel a unit-length
   feature; the two views run as two batches (as the public code), so BatchNorm sees one view at a time.
3. The point matches become voxel matches (each view-0 voxel keeps one of its points' matches, chosen at
   random), and up to ``num_matches`` of them are sampled per scene without replacement.
4. PointInfoNCE (Eq. 5.4) per scene over its sampled matches, with the negatives of each anchor restricted
   to its scene-context partition (:func:`~priors3d.nn.contrastive.scene_context_partitions`) computed on
   the view-0 voxels' world coordinates; ``partitions = 1`` is PointContrast. The scenes' losses are
   averaged.

Every setting is a field of :class:`CSCConfig`; the measured decisions are recorded in ``docs/csc.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..data.pairs import PairSample
from ..io import JsonConfig
from ..nn.contrastive import RELEASED_RADII, SCHEMES, num_partitions, point_info_nce, scene_context_partitions
from ..nn.sparse import SparseTensor, voxelize
from ..nn.sparse_unet import SparseResUNet
from ..validation import check_int, check_positive

__all__ = ["STAGES", "CSCConfig", "ContrastiveSceneContexts", "PairViews", "pair_views"]

#: Pre-training is one stage.
STAGES = ("pretrain",)


@dataclass
class CSCConfig(JsonConfig):
    """Every knob of the pre-training; saved in checkpoints.

    ``voxel_size`` in metres (the public code: 2.5 cm; here the frame clouds' 4 cm spacing). The partition
    radii are in metres: ``ring_radius`` splits the dissertation's 8 partitions into two rings;
    ``inner`` / ``outer`` are the released fast scheme's 2 and 20 voxels of 2.5 cm (5 cm, 50 cm).
    """

    voxel_size: float = 0.04
    in_channels: int = 3
    out_channels: int = 32
    stem: int = 16
    planes: tuple = (16, 32, 64, 64, 64, 48, 32, 32)
    layers: tuple = (1, 1, 1, 1, 1, 1, 1, 1)
    bn_momentum: float = 0.05
    scheme: str = "angular"
    partitions: int = 8
    ring_radius: float = 0.5
    inner: float = RELEASED_RADII[0] * 0.025
    outer: float = RELEASED_RADII[1] * 0.025
    temperature: float = 0.4
    num_matches: int = 1024

    def __post_init__(self):
        check_positive("voxel_size", self.voxel_size, "metres")
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme={self.scheme!r}; expected one of {SCHEMES}")
        num_partitions(self.scheme, self.partitions)  # validates the count
        check_positive("temperature", self.temperature)
        check_int("num_matches", self.num_matches, 1)


@dataclass
class PairViews:
    """A batch of frame pairs, voxelised. B scenes.

    Attributes:
        views: two :class:`SparseTensor` (batch index = scene), colour features.
        matches: (K, 2) int64 rows (voxel of view 0, voxel of view 1), one per view-0 voxel with a match.
        world: (N_0, 3) float32 mean world position (metres) of each view-0 voxel's points.
    """

    views: tuple
    matches: torch.Tensor
    world: torch.Tensor


def pair_views(samples: list[PairSample], voxel_size: float, generator: torch.Generator,
               device="cpu") -> PairViews:
    """Voxelise both views of every sample on ``device``, and turn point matches into voxel matches (each
    view-0 voxel keeps one of its points' matches, the one at a random position in a permutation drawn from
    ``generator``, a CPU generator)."""
    views, inverses = [], []
    for v in range(2):
        points = torch.from_numpy(np.concatenate([s.points[v] for s in samples])).to(device)
        colors = torch.from_numpy(np.concatenate([s.colors[v] for s in samples])).to(device)
        batch = torch.repeat_interleave(torch.arange(len(samples)),
                                        torch.tensor([len(s.points[v]) for s in samples])).to(device)
        tensor, inverse = voxelize(points, voxel_size, colors, batch)
        views.append(tensor)
        inverses.append(inverse)
    offsets = [np.cumsum([0] + [len(s.points[v]) for s in samples]) for v in range(2)]
    point_matches = torch.from_numpy(np.concatenate(
        [s.matches + [offsets[0][b], offsets[1][b]] for b, s in enumerate(samples)]).reshape(-1, 2)).to(device)
    voxel_matches = torch.stack([inverses[0][point_matches[:, 0]], inverses[1][point_matches[:, 1]]], dim=1)
    order = torch.randperm(len(voxel_matches), generator=generator).to(device)
    shuffled = voxel_matches[order]
    _, first = np.unique(shuffled[:, 0].cpu().numpy(), return_index=True)  # one match per view-0 voxel
    world_points = torch.from_numpy(np.concatenate([s.world[0] for s in samples])).to(device).double()
    counts = torch.bincount(inverses[0], minlength=len(views[0].coords)).double()
    world = torch.zeros(len(views[0].coords), 3, dtype=torch.float64, device=device).index_add(
        0, inverses[0], world_points)
    return PairViews(tuple(views), shuffled[torch.from_numpy(first).to(device)], (world / counts[:, None]).float())


class ContrastiveSceneContexts(nn.Module):
    """The pre-training model: a sparse Res-UNet and the scene-context PointInfoNCE loss (Section 5.3).

    Args:
        config: a :class:`CSCConfig`.
    """

    def __init__(self, config: CSCConfig):
        super().__init__()
        self.config = config
        self.backbone = SparseResUNet(config.in_channels, config.out_channels, stem=config.stem,
                                      planes=config.planes, layers=config.layers, normalize=True,
                                      bn_momentum=config.bn_momentum)

    def forward(self, x: SparseTensor) -> dict:
        """Backbone features of a voxelised view (:meth:`SparseResUNet.forward`)."""
        return self.backbone(x)

    def partitions(self, world: torch.Tensor) -> tuple[torch.Tensor | None, int]:
        """(N, N) partitions of N anchors' world positions (metres) and their count; None for PointContrast."""
        cfg = self.config
        count = num_partitions(cfg.scheme, cfg.partitions)
        if cfg.scheme == "angular" and count == 1:
            return None, 1
        return scene_context_partitions(world.double(), cfg.scheme, cfg.partitions, radius=cfg.ring_radius,
                                        inner=cfg.inner, outer=cfg.outer), count

    def losses(self, samples, stage: str = "pretrain", generator: torch.Generator | None = None) -> dict:
        """``{"loss_nce": the mean over scenes of their PointInfoNCE}`` for a batch of :class:`PairSample`.

        Scenes with fewer than two voxel matches add nothing (a loss needs a negative to be defined).
        """
        if stage not in STAGES:
            raise ValueError(f"stage={stage!r} is not a stage; expected one of {STAGES}")
        samples = [samples] if isinstance(samples, PairSample) else list(samples)
        generator = torch.Generator().manual_seed(0) if generator is None else generator
        batch = pair_views(samples, self.config.voxel_size, generator, device=next(self.parameters()).device)
        out = [self.backbone(view)["out"] for view in batch.views]
        scene_of = batch.views[0].coords[batch.matches[:, 0], 0]
        terms = []
        for b in range(len(samples)):
            rows = batch.matches[scene_of == b]
            if len(rows) < 2:
                continue
            if len(rows) > self.config.num_matches:
                rows = rows[torch.randperm(len(rows), generator=generator)[:self.config.num_matches]]
            parts, count = self.partitions(batch.world[rows[:, 0]])
            terms.append(point_info_nce(out[0][rows[:, 0]], out[1][rows[:, 1]], self.config.temperature,
                                        parts, count))
        loss = torch.stack(terms).mean() if terms else out[0].sum() * 0.0
        return {"loss_nce": loss}
