"""How good are per-voxel features before any fine-tuning? Three read-outs for pre-trained 3D backbones.

* **Correspondence retrieval** (:func:`correspondence_retrieval`): for matched voxels of two views of one
  scene, the fraction whose nearest feature (largest dot product) among all voxels of the other view is
  its true match (top-1), or lies within one voxel of it (the 3 x 3 x 3 neighbourhood in the other view's
  grid). Pre-training optimises exactly this ranking, on other pairs.
* **Linear probe** (:func:`linear_probe`): a softmax regression from frozen features to semantic classes,
  trained on the voxels of some frames and scored (mIoU, accuracy) on the voxels of held-out frames. It
  asks whether the classes are linearly separable in feature space, without training the backbone.
* **Instance grouping** (:func:`instance_grouping`): for pairs of object voxels of one view, how well the dot
  product of their features tells pairs on one object from pairs on two (ROC AUC, 0.5 = chance), within
  distance bands so that nearness alone does not count. Chapter 5 argues that scene contexts help
  instance-level tasks most; this read-out asks whether the features already separate objects.

All take ``embed``: a function from a :class:`~priors3d.nn.sparse.SparseTensor` to its (N, C) features.
:func:`batch_statistics_embedding` makes one from a backbone whose BatchNorm layers normalise every view
with its own statistics, the same treatment for a trained and a randomly initialised network.
"""

from __future__ import annotations

import copy
from typing import Callable

import numpy as np
import torch
from scipy.stats import rankdata

from ..nn.sparse import SparseTensor
from ..validation import check_int
from .semantic import confusion_matrix, pixel_accuracy, semantic_iou

__all__ = ["batch_statistics_embedding", "correspondence_retrieval", "linear_probe", "roc_auc",
           "instance_grouping"]


def batch_statistics_embedding(backbone: torch.nn.Module, output: str = "out") -> Callable[[SparseTensor], torch.Tensor]:
    """``embed(view) -> (N, C)`` on the CPU: ``backbone(view)[output]`` without gradients, computed on the
    backbone's device, its BatchNorm layers in train mode (each view normalised by its own statistics) on a
    copy, so the backbone's running statistics and mode are left as they were."""
    net = copy.deepcopy(backbone).train()
    device = next(net.parameters()).device

    @torch.no_grad()
    def embed(view: SparseTensor) -> torch.Tensor:
        return net(view.to(device))[output].cpu()

    return embed


@torch.no_grad()
def correspondence_retrieval(embed, views: list[tuple[SparseTensor, SparseTensor, torch.Tensor]],
                             queries: int = 256, seed: int = 0) -> dict:
    """Top-1 and within-one-voxel retrieval of matched voxels across the two views of each pair.

    Args:
        embed: ``SparseTensor -> (N, C)`` features (dot products rank them).
        views: per pair, (view 0, view 1, matches (K, 2) int64 rows (voxel of view 0, voxel of view 1)).
        queries: matched voxels sampled per pair (all when fewer), seeded by ``(seed, pair)``.
    Returns:
        ``{"top1", "within_voxel"}`` fractions over all queries, ``"queries"`` their count, ``"pairs"``.
    """
    check_int("queries", queries, 1)
    hits, near, total = 0, 0, 0
    for p, (view0, view1, matches) in enumerate(views):
        if len(matches) == 0:
            continue
        generator = torch.Generator().manual_seed(seed * 1_000_003 + p)
        rows = matches[torch.randperm(len(matches), generator=generator)[:queries].to(matches.device)]
        f0, f1 = embed(view0), embed(view1)
        found = (f0[rows[:, 0]] @ f1.T).argmax(dim=1)
        hits += int((found == rows[:, 1]).sum())
        offset = (view1.coords[found, 1:] - view1.coords[rows[:, 1], 1:]).abs().amax(dim=1)
        near += int((offset <= 1).sum())
        total += len(rows)
    if total == 0:
        raise ValueError("no pair of views has a matched voxel; retrieval needs at least one match")
    return {"top1": hits / total, "within_voxel": near / total, "queries": total, "pairs": len(views)}


def linear_probe(train_feats: torch.Tensor, train_labels: torch.Tensor, test_feats: torch.Tensor,
                 test_labels: torch.Tensor, num_classes: int, steps: int = 300, lr: float = 0.05,
                 seed: int = 0) -> dict:
    """Softmax regression from frozen features to classes, trained full-batch with Adam.

    Args:
        train_feats, test_feats: (N, C) float features. train_labels, test_labels: (N,) int64 ids in
            [0, num_classes), 0 = void (ignored in training and scoring).
        num_classes: ids 0..num_classes-1 (void included). steps, lr, seed: the optimisation.
    Returns:
        ``{"miou", "accuracy", "iou": per-class list (ids 1..num_classes-1, NaN where absent),
        "train_voxels", "test_voxels"}`` on the test voxels with a label.
    """
    check_int("steps", steps, 1)
    keep = train_labels > 0
    x, y = train_feats[keep].float(), train_labels[keep]
    if len(x) == 0:
        raise ValueError("train_labels has no labelled (non-void) voxel; the probe needs some")
    mean, std = x.mean(0), x.std(0).clamp_min(1e-6)
    torch.manual_seed(seed)
    layer = torch.nn.Linear(x.shape[1], num_classes)
    optimizer = torch.optim.Adam(layer.parameters(), lr=lr)
    # Class-balanced: each present class weighs the same, so wall and floor do not drown the objects.
    counts = torch.bincount(y, minlength=num_classes).float()
    weight = torch.where(counts > 0, counts.sum() / counts.clamp_min(1) / (counts > 0).sum(), torch.zeros(()))
    for _ in range(steps):
        loss = torch.nn.functional.cross_entropy(layer((x - mean) / std), y, weight=weight)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        logits = layer((test_feats.float() - mean) / std)
        logits[:, 0] = -torch.inf  # void is never predicted
        pred = logits.argmax(1)
    conf = confusion_matrix(pred, test_labels, num_classes)
    iou = semantic_iou(conf)[1:]
    return {"miou": float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan"),
            "accuracy": pixel_accuracy(conf), "iou": [float(v) for v in iou], "train_voxels": int(len(x)),
            "test_voxels": int((test_labels > 0).sum())}


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` (N,) for the (N,) bool labels ``positive``: the probability that
    a random positive scores above a random negative, ties counting one half (Mann-Whitney U from average
    ranks). NaN unless both kinds are present."""
    positive = np.asarray(positive, bool)
    num_pos, num_neg = int(positive.sum()), int((~positive).sum())
    if num_pos == 0 or num_neg == 0:
        return float("nan")
    ranks = rankdata(np.asarray(scores, np.float64))
    return float((ranks[positive].sum() - num_pos * (num_pos + 1) / 2) / (num_pos * num_neg))


@torch.no_grad()
def instance_grouping(embed, views: list[tuple[SparseTensor, torch.Tensor]], band_edges,
                      voxels_per_view: int = 512, seed: int = 0) -> dict:
    """Do the features of one object's voxels agree more than those of two neighbouring objects?

    In each view, up to ``voxels_per_view`` voxels with an instance id (seeded by ``(seed, view)``) form all
    their pairs; a pair's score is the dot product of its two features, its label whether both voxels belong
    to the same instance. Same-instance pairs are nearer on average, and nearby features agree even in a random
    network, so the pairs are split into distance bands ``(band_edges[b], band_edges[b + 1]]`` (voxels) and
    scored by :func:`roc_auc` within each band, over all views.

    Args:
        embed: ``SparseTensor -> (N, C)`` features.
        views: per view, (SparseTensor, (N,) int64 instance id per voxel, 0 = none).
        band_edges: increasing distances in voxels, at least two (pairs beyond the last are not used).
    Returns:
        ``{"auc": the mean over the bands that hold both kinds of pair, "bands": per-band AUC (NaN where one
        kind is missing), "pairs": pairs used, "same": their fraction on one instance}``.
    """
    check_int("voxels_per_view", voxels_per_view, 2)
    edges = np.asarray(band_edges, np.float64)
    if edges.ndim != 1 or len(edges) < 2 or not (np.diff(edges) > 0).all() or edges[0] < 0:
        raise ValueError(f"band_edges={band_edges!r}: expected at least two increasing distances >= 0 (voxels)")
    scores, same, distance = [], [], []
    for v, (view, instances) in enumerate(views):
        objects = torch.nonzero(instances > 0).squeeze(1)
        generator = torch.Generator().manual_seed(seed * 1_000_003 + v)
        objects = objects[torch.randperm(len(objects), generator=generator)[:voxels_per_view]]
        if len(objects) < 2:
            continue
        features = embed(view)[objects]
        first, second = torch.triu_indices(len(objects), len(objects), 1)
        gap = (view.coords[objects[first], 1:] - view.coords[objects[second], 1:]).double().norm(dim=1)
        near = gap <= edges[-1]
        first, second = first[near], second[near]
        scores.append((features[first] * features[second]).sum(1).double().numpy())
        same.append((instances[objects[first]] == instances[objects[second]]).numpy())
        distance.append(gap[near].numpy())
    if not scores:
        raise ValueError("no view has two voxels with an instance id; instance grouping needs objects")
    scores, same, distance = np.concatenate(scores), np.concatenate(same), np.concatenate(distance)
    bands = [roc_auc(scores[m], same[m]) for m in ((distance > lo) & (distance <= hi)
                                                    for lo, hi in zip(edges[:-1], edges[1:]))]
    scored = [b for b in bands if np.isfinite(b)]
    return {"auc": float(np.mean(scored)) if scored else float("nan"), "bands": bands, "pairs": int(len(same)),
            "same": float(same.mean()) if len(same) else float("nan")}
