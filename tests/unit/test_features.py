"""Read-outs of frozen features: correspondence retrieval (top-1 and within one voxel), the linear probe,
instance grouping (ROC AUC per distance band), and the batch-statistics embedding that leaves the backbone
untouched."""

import itertools

import numpy as np
import pytest
import torch

from priors3d.eval.features import (batch_statistics_embedding, correspondence_retrieval, instance_grouping,
                                    linear_probe, roc_auc)
from priors3d.nn.sparse import SparseTensor
from priors3d.nn.sparse_unet import SparseResUNet


def line_view(n: int, feats: torch.Tensor) -> SparseTensor:
    """n voxels along x at (0, i, 0, 0), with the given (n, C) features."""
    coords = torch.zeros(n, 4, dtype=torch.int64)
    coords[:, 1] = torch.arange(n)
    return SparseTensor(coords, feats)


def features_of(view):
    return torch.nn.functional.normalize(view.feats, dim=1)


def test_retrieval_is_perfect_for_shared_features_and_counts_near_misses():
    torch.manual_seed(0)
    n = 40
    f = torch.randn(n, 16)
    perm = torch.randperm(n)
    view0, view1 = line_view(n, f), line_view(n, f[perm])  # voxel perm[j] of view 0 is voxel j of view 1
    matches = torch.stack([perm, torch.arange(n)], 1)
    r = correspondence_retrieval(features_of, [(view0, view1, matches)], queries=100)
    assert r == {"top1": 1.0, "within_voxel": 1.0, "queries": n, "pairs": 1}
    # every match points one voxel past the true one: no top-1 hit, all within one voxel
    shifted = torch.stack([torch.arange(n - 1), torch.arange(1, n)], 1)
    same = line_view(n, f)
    r = correspondence_retrieval(features_of, [(same, same, shifted)])
    assert r["top1"] == 0.0 and r["within_voxel"] == 1.0 and r["queries"] == n - 1


def test_retrieval_of_unrelated_features_is_near_chance():
    torch.manual_seed(1)
    n = 400
    view0, view1 = line_view(n, torch.randn(n, 8)), line_view(n, torch.randn(n, 8))
    matches = torch.stack([torch.arange(n), torch.arange(n)], 1)
    r = correspondence_retrieval(features_of, [(view0, view1, matches)], queries=n)
    assert r["top1"] < 0.05 and r["within_voxel"] < 0.1
    with pytest.raises(ValueError, match="no pair"):
        correspondence_retrieval(features_of, [(view0, view1, matches[:0])])


def test_linear_probe_separates_separable_classes_and_ignores_void():
    torch.manual_seed(2)
    labels = torch.randint(1, 5, (2000,))
    feats = torch.nn.functional.one_hot(labels, 5).float() + 0.05 * torch.randn(2000, 5)
    labels_with_void = labels.clone()
    labels_with_void[:100] = 0  # void voxels are neither trained on nor scored
    r = linear_probe(feats[:1000], labels_with_void[:1000], feats[1000:], labels[1000:], num_classes=5)
    assert r["miou"] > 0.99 and r["accuracy"] > 0.99 and r["train_voxels"] == 900 and r["test_voxels"] == 1000
    assert len(r["iou"]) == 4
    noise = linear_probe(torch.randn(1000, 5), labels[:1000], torch.randn(1000, 5), labels[1000:], num_classes=5)
    assert noise["miou"] < 0.4


def test_batch_statistics_embedding_leaves_the_backbone_as_it_was():
    torch.manual_seed(3)
    net = SparseResUNet(3, 8, stem=8, planes=(8,) * 8).eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    coords = torch.cat([torch.zeros(600, 1, dtype=torch.int64), torch.randint(0, 48, (600, 3))], 1).unique(dim=0)
    view = SparseTensor(coords, torch.rand(len(coords), 3))
    embed = batch_statistics_embedding(net)
    out = embed(view)
    assert out.shape == (len(coords), 8) and not out.requires_grad
    assert ((out.norm(dim=1) - 1).abs() < 1e-5).float().mean() > 0.95  # unit length (a zero vector stays 0)
    assert not net.training and all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    # per-view statistics: a view's features do not depend on another view seen before
    torch.testing.assert_close(embed(view), out)


def test_roc_auc_counts_ordered_pairs_with_ties_as_half():
    rng = np.random.default_rng(4)
    scores = rng.integers(0, 5, 60).astype(float)  # many ties
    positive = rng.random(60) < 0.4
    pos, neg = scores[positive], scores[~positive]
    by_hand = np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(pos, neg)])
    assert roc_auc(scores, positive) == pytest.approx(by_hand, abs=1e-12)
    assert roc_auc([3.0, 2.0, 1.0], [True, True, False]) == 1.0 and roc_auc([1.0, 2.0], [True, False]) == 0.0
    assert np.isnan(roc_auc([1.0, 2.0], [True, True]))


def two_objects_view(feats_of_instance):
    """Two 6-voxel objects side by side along x (ids 1 and 2), a wall voxel (id 0) beyond them."""
    instances = torch.tensor([1] * 6 + [2] * 6 + [0])
    coords = torch.zeros(13, 4, dtype=torch.int64)
    coords[:, 1] = torch.arange(13)
    return SparseTensor(coords, feats_of_instance(instances)), instances


def test_instance_grouping_rewards_features_that_name_the_object_not_its_place():
    edges = [0, 2, 4, 8, 16]
    one_hot = two_objects_view(lambda ids: torch.nn.functional.one_hot(ids, 3).float())
    r = instance_grouping(features_of, [one_hot], edges)
    assert r["auc"] == 1.0 and r["pairs"] == 66 and r["same"] == pytest.approx(30 / 66)  # the wall voxel is left out
    assert np.isnan(r["bands"][3])  # beyond 8 voxels every pair of the two objects is on two of them
    # features that only say where a voxel is (x mod 4 as one of four unit vectors): a pair's score is set by
    # its distance, so within bands one voxel wide they cannot tell one object from two; one wide band can
    place = two_objects_view(lambda ids: torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])[
        torch.arange(13) % 4])
    assert instance_grouping(features_of, [place], range(13))["auc"] == 0.5
    assert instance_grouping(features_of, [place], [0, 12])["auc"] != 0.5
    # two chairs of one class with the class's feature: features that name the class do not group instances
    same_class = two_objects_view(lambda ids: torch.ones(len(ids), 4))
    assert instance_grouping(features_of, [same_class], edges)["auc"] == 0.5
    with pytest.raises(ValueError, match="band_edges"):
        instance_grouping(features_of, [one_hot], [2, 1])
    with pytest.raises(ValueError, match="no view"):
        instance_grouping(features_of, [(one_hot[0], torch.zeros(13, dtype=torch.int64))], edges)
