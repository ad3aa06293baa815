"""Read-outs of frozen features: correspondence retrieval (top-1 and within one voxel), the linear probe,
and the batch-statistics embedding that leaves the backbone untouched."""

import pytest
import torch

from priors3d.eval.features import batch_statistics_embedding, correspondence_retrieval, linear_probe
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
