"""Anchors, the matcher and sampler, and the 3D-RPN: layouts, labels, losses and proposals."""

import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from priors3d.geometry.boxes import box_iou, clip_boxes, encode_boxes, nms_3d
from priors3d.nn.matching import IGNORE, NEGATIVE, POSITIVE
from priors3d.nn import (
    AnchorGenerator,
    Matcher,
    RegionProposalNetwork,
    RPNHead,
    anchor_coverage,
    kmeans_anchor_sizes,
    neighbourhood_max,
    sample_labels,
    shape_iou,
    split_anchor_sizes,
)

VOLUME = (24, 24, 24)
SIZES = [np.array([[4.0, 4, 4], [8, 8, 8]]), np.array([[12.0, 12, 12], [16, 8, 8]])]


def planted_sizes(seed=0):
    rng = np.random.default_rng(seed)
    means = np.array([[10.0, 10, 18], [40, 20, 16], [20, 40, 10]])
    return means, np.concatenate([rng.normal(m, 0.05 * m, (80, 3)) for m in means])


# --- anchors -------------------------------------------------------------------------------------


def test_shape_iou_matches_per_pair_formula():
    rng = np.random.default_rng(1)
    a, b = rng.uniform(1, 10, (7, 3)), rng.uniform(1, 10, (5, 3))
    slow = np.array([[np.prod(np.minimum(p, q)) / (np.prod(p) + np.prod(q) - np.prod(np.minimum(p, q))) for q in b] for p in a])
    np.testing.assert_allclose(shape_iou(a, b).numpy(), slow, rtol=1e-12)


def test_kmeans_recovers_planted_shapes_deterministically():
    means, sizes = planted_sizes()
    anchors = kmeans_anchor_sizes(sizes, 3, seed=0)
    assert anchors.shape == (3, 3)
    volumes = anchors.prod(axis=1)
    assert (np.diff(volumes) >= 0).all()
    expected = means[np.argsort(means.prod(axis=1))]
    np.testing.assert_allclose(anchors, expected, rtol=0.03)
    assert np.array_equal(anchors, kmeans_anchor_sizes(sizes, 3, seed=0))
    coverage = anchor_coverage(sizes, anchors)
    assert coverage > 0.8
    assert anchor_coverage(sizes, anchors[:1]) < coverage
    assert anchor_coverage(sizes, kmeans_anchor_sizes(sizes, 6, seed=0)) >= coverage


def test_kmeans_rejects_too_few_distinct_sizes():
    with pytest.raises(ValueError, match="distinct"):
        kmeans_anchor_sizes(np.ones((10, 3)), 2)
    with pytest.raises(ValueError, match="positive"):
        kmeans_anchor_sizes(np.array([[1.0, 2, 0]]), 1)


def test_split_anchor_sizes_by_volume_and_fallback():
    vs = 0.05  # 1 m^3 = 8000 voxels
    anchors = np.array([[10.0, 10, 10], [20, 20, 10], [20, 20, 30], [40, 10, 10]])  # 1000, 4000, 12000, 4000
    small, large = split_anchor_sizes(anchors, vs)
    assert small.tolist() == [[10, 10, 10], [20, 20, 10], [40, 10, 10]]
    assert large.tolist() == [[20, 20, 30]]
    small, large = split_anchor_sizes(anchors[[0, 1, 3]], vs)  # all small: the largest moves up
    assert len(small) == 2 and large.tolist() == [[20, 20, 10]]
    small, large = split_anchor_sizes(anchors * 4, vs)  # all large: the smallest moves down
    assert small.tolist() == [[40, 40, 40]] and len(large) == 3
    with pytest.raises(ValueError, match="at least 2"):
        split_anchor_sizes(anchors[:1], vs)


def test_anchor_generator_order_centres_and_buffers():
    gen = AnchorGenerator(SIZES, stride=4)
    assert gen.num_levels == 2 and gen.num_anchors(0) == 2
    shape = (2, 3, 4)
    anchors = gen.anchors(1, shape)
    assert anchors.shape == (2 * 3 * 4 * 2, 6) and anchors.dtype == torch.float32
    row = 0
    for i in range(shape[0]):  # slow reference: x slowest, anchor fastest
        for j in range(shape[1]):
            for k in range(shape[2]):
                for a, size in enumerate(SIZES[1]):
                    centre = 4 * (np.array([i, j, k]) + 0.5)
                    np.testing.assert_allclose(anchors[row].numpy(), np.r_[centre - size / 2, centre + size / 2])
                    row += 1
    state = gen.state_dict()
    assert set(state) == {"sizes_0", "sizes_1"}
    np.testing.assert_allclose(state["sizes_1"].numpy(), SIZES[1])


def test_levels_may_have_their_own_strides():
    gen = AnchorGenerator(SIZES, stride=[4, 1])
    assert gen.strides == (4, 1)
    np.testing.assert_array_equal(gen.anchors(0, (2, 3, 4)).numpy(), AnchorGenerator(SIZES, 4).anchors(0, (2, 3, 4)).numpy())
    fine = gen.anchors(1, (3, 1, 1)).reshape(3, -1, 6)  # the anchors of cell i are centred on voxel i's centre
    np.testing.assert_allclose(((fine[..., :3] + fine[..., 3:]) / 2)[:, :, 0].numpy(), [[0.5] * 2, [1.5] * 2, [2.5] * 2])
    for bad in ([4], [4, 0], [4, 1.5]):
        with pytest.raises(ValueError, match="one per level"):
            AnchorGenerator(SIZES, stride=bad)


def test_assign_level_picks_the_best_fitting_anchor_shape():
    gen = AnchorGenerator(SIZES, stride=4)
    boxes = torch.tensor([[0.0, 0, 0, 4, 4, 5], [3, 3, 3, 19, 11, 11], [0, 0, 0, 11, 11, 13]])
    assert gen.assign_level(boxes).tolist() == [0, 1, 1]


# --- matcher and sampler ---------------------------------------------------------------------------


RPN_RULE = ([0.15, 0.35], [NEGATIVE, IGNORE, POSITIVE])


def test_matcher_thresholds_and_low_quality_rule():
    iou = torch.tensor([[0.10, 0.35, 0.20, 0.00, 0.30], [0.14, 0.90, 0.15, 0.05, 0.00]])
    matched, labels = Matcher(*RPN_RULE)(iou)
    assert labels.dtype == torch.int8 and matched.dtype == torch.long
    assert labels.tolist() == [0, 1, -1, 0, -1]  # 0.35 is positive, 0.15 is not negative
    assert matched.tolist() == [1, 1, 0, 1, 0]
    _, labels_lq = Matcher(*RPN_RULE, allow_low_quality=True)(iou)
    assert labels_lq.tolist() == [0, 1, -1, 0, -1]  # box 0's best anchor (0.35) is already positive
    iou[0, 1] = 0.2
    _, labels_lq = Matcher(*RPN_RULE, allow_low_quality=True)(iou)
    assert labels_lq.tolist() == [0, 1, -1, 0, 1]  # box 0's best anchor is now anchor 4 (0.30)
    matched, labels = Matcher(*RPN_RULE)(torch.zeros(0, 4))
    assert labels.tolist() == [0, 0, 0, 0] and matched.tolist() == [-1] * 4
    with pytest.raises(ValueError, match="non-decreasing"):
        Matcher([0.3, 0.2], [NEGATIVE, IGNORE, POSITIVE])
    with pytest.raises(ValueError, match="labels"):
        Matcher([0.5], [POSITIVE])


def test_matcher_intervals_against_a_slow_reference():
    """Each IoU gets the label of the interval it falls in, an IoU on a threshold the interval above."""
    thresholds, names = [0.0, 0.5, 0.5], [IGNORE, NEGATIVE, IGNORE, POSITIVE]  # classifier RoIs: bg [0, 0.5)
    iou = torch.tensor([[0.0, 0.2, 0.4999, 0.5, 0.7, 1.0]])
    _, labels = Matcher(thresholds, names)(iou)
    slow = [names[sum(v >= t for t in thresholds)] for v in iou[0].tolist()]
    assert labels.tolist() == slow == [0, 0, 0, 1, 1, 1]
    _, labels = Matcher([0.1, 0.3, 0.5], [IGNORE, NEGATIVE, IGNORE, POSITIVE])(iou)
    assert labels.tolist() == [-1, 0, -1, 1, 1, 1]


def test_sample_labels_balances_and_is_reproducible():
    labels = torch.tensor([1] * 50 + [0] * 100 + [-1] * 30, dtype=torch.int8)
    labels = labels[torch.randperm(180, generator=torch.Generator().manual_seed(0))]
    pos, neg = sample_labels(labels, 64, 0.5, torch.Generator().manual_seed(1))
    assert len(pos) == 32 and len(neg) == 32
    assert (labels[pos] == 1).all() and (labels[neg] == 0).all()
    assert len(set(pos.tolist())) == 32 and len(set(neg.tolist())) == 32
    pos2, neg2 = sample_labels(labels, 64, 0.5, torch.Generator().manual_seed(1))
    assert pos.tolist() == pos2.tolist() and neg.tolist() == neg2.tolist()
    few = torch.tensor([1] * 5 + [0] * 100, dtype=torch.int8)
    pos, neg = sample_labels(few, 64, 0.5, torch.Generator().manual_seed(2))
    assert len(pos) == 5 and len(neg) == 59  # negatives fill the batch
    pos, neg = sample_labels(torch.tensor([0, 0, -1], dtype=torch.int8), 64, 0.5)
    assert len(pos) == 0 and len(neg) == 2


def test_sample_labels_with_matched_boxes_gives_each_box_a_similar_share():
    # box 0 has 200 positive anchors (a table), box 1 has 10 (a trash bin); 32 positives are drawn
    labels = torch.tensor([1] * 210 + [0] * 100, dtype=torch.int8)
    matched = torch.tensor([0] * 200 + [1] * 10 + [-1] * 100)
    small_uniform, small_balanced = [], []
    for seed in range(20):
        pos, _ = sample_labels(labels, 64, 0.5, torch.Generator().manual_seed(seed))
        small_uniform.append(int((matched[pos] == 1).sum()))
        pos, neg = sample_labels(labels, 64, 0.5, torch.Generator().manual_seed(seed), matched_gt=matched)
        assert len(pos) == 32 and len(set(pos.tolist())) == 32 and (labels[pos] == 1).all()
        assert len(neg) == 32 and (labels[neg] == 0).all()
        small_balanced.append(int((matched[pos] == 1).sum()))
    assert np.mean(small_uniform) < 3  # 32 * 10 / 210 = 1.5 expected
    assert np.mean(small_balanced) > 8  # about half the draws while box 1 lasts: nearly all its 10
    again, _ = sample_labels(labels, 64, 0.5, torch.Generator().manual_seed(0), matched_gt=matched)
    first, _ = sample_labels(labels, 64, 0.5, torch.Generator().manual_seed(0), matched_gt=matched)
    assert again.tolist() == first.tolist()
    with pytest.raises(ValueError, match="matched_gt"):
        sample_labels(labels, 64, 0.5, matched_gt=matched[:5])
    with pytest.raises(ValueError, match="matched_gt"):
        sample_labels(labels, 64, 0.5, matched_gt=torch.full((310,), -1))


# --- RPN ---------------------------------------------------------------------------------------------


def test_head_layout_matches_conv_maps_and_anchor_order():
    torch.manual_seed(0)
    head = RPNHead(3, 2, 5)
    x = torch.randn(2, 3, 2, 3, 4)
    logits, deltas = head(x)
    assert logits.shape == (2, 24 * 2, 2) and deltas.shape == (2, 24 * 2, 6)
    with torch.no_grad():
        h = torch.relu(head.conv(x))
        cls_map, box_map = head.cls(h).numpy(), head.bbox(h).numpy()
    logits, deltas = logits.detach().numpy(), deltas.detach().numpy()
    for b, i, j, k, a in np.ndindex(2, 2, 3, 4, 2):
        row = ((i * 3 + j) * 4 + k) * 2 + a
        np.testing.assert_allclose(logits[b, row], cls_map[b, 2 * a : 2 * a + 2, i, j, k], rtol=1e-6)
        np.testing.assert_allclose(deltas[b, row], box_map[b, 6 * a : 6 * a + 6, i, j, k], rtol=1e-6)


def test_constructed_input_lands_on_the_expected_anchor():
    head = RPNHead(1, 2, 1)
    with torch.no_grad():
        for layer in (head.conv, head.cls, head.bbox):
            layer.weight.zero_()
            layer.bias.zero_()
        head.conv.weight[0, 0, 1, 1, 1] = 1.0  # identity
        head.cls.weight[2 * 1 + 1, 0] = 1.0  # object logit of anchor 1
    x = torch.zeros(1, 1, 3, 4, 5)
    x[0, 0, 2, 1, 3] = 1.0
    logits, _ = head(x)
    hits = torch.nonzero(logits[0])
    row = ((2 * 4 + 1) * 5 + 3) * 2 + 1
    assert hits.tolist() == [[row, 1]]
    anchor = AnchorGenerator(SIZES, stride=4).anchors(0, (3, 4, 5))[row]
    np.testing.assert_allclose(((anchor[:3] + anchor[3:]) / 2).numpy(), [10.0, 6.0, 14.0])  # 4 * (cell + 0.5)
    np.testing.assert_allclose((anchor[3:] - anchor[:3]).numpy(), SIZES[0][1])


def make_rpn(**kw):
    torch.manual_seed(0)
    return RegionProposalNetwork([8, 4], SIZES, stride=4, hidden_channels=16, **kw)


def features(seed=0):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(1, 8, 6, 6, 6, generator=gen), torch.randn(1, 4, 6, 6, 6, generator=gen)]


def all_anchors(rpn):
    return torch.cat([rpn.anchor_generator.anchors(level, (6, 6, 6)) for level in range(2)])


def test_intersecting_anchors_are_exactly_those_with_positive_iou():
    gen = AnchorGenerator(SIZES, stride=4)
    g = torch.Generator().manual_seed(4)
    lo = torch.rand(5, 3, generator=g) * 30 - 3  # some boxes reach past the volume
    boxes = torch.cat([lo, lo + 0.5 + torch.rand(5, 3, generator=g) * 6], 1)
    for level, cells in ((0, (6, 5, 4)), (1, (3, 6, 1))):
        anchors = gen.anchors(level, cells)
        mask = gen.intersecting(level, cells, boxes)
        assert mask.shape == (len(anchors),) and 0 < int(mask.sum()) < len(anchors)
        assert torch.equal(mask, (box_iou(boxes, anchors) > 0).any(dim=0))
        assert not gen.intersecting(level, cells, torch.zeros(0, 6)).any()
    with pytest.raises(ValueError, match="boxes"):
        gen.intersecting(0, (2, 2, 2), torch.zeros(3, 5))


@pytest.mark.parametrize("allow_border", [True, False])
def test_anchor_labels_on_the_overlapping_anchors_equal_those_of_the_whole_iou(allow_border):
    rpn = make_rpn(allow_border=allow_border)
    anchors, grids = all_anchors(rpn), [(6, 6, 6), (6, 6, 6)]
    g = torch.Generator().manual_seed(5)
    for count in (0, 1, 4):
        inside = torch.nonzero((anchors[:, :3] >= 0).all(1) & (anchors[:, 3:] <= 24).all(1)).flatten()
        picked = anchors[inside[torch.randint(len(inside), (count,), generator=g)]]
        shrink = 0.3 * torch.rand(count, 6, generator=g)
        gt = torch.cat([picked[:, :3] + shrink[:, :3], picked[:, 3:] - shrink[:, 3:]], 1)  # inside anchors: positives
        whole, subset = rpn.anchor_labels(anchors, gt, VOLUME), rpn.anchor_labels(anchors, gt, VOLUME, grids)
        assert torch.equal(whole[0], subset[0]) and torch.equal(whole[1], subset[1])
        assert count == 0 or (whole[1] == POSITIVE).any()
    with pytest.raises(ValueError, match="grids"):
        rpn.anchor_labels(anchors, gt, VOLUME, [(6, 6, 6), (6, 6, 5)])


def test_gt_equal_to_an_anchor_is_positive_with_zero_target():
    rpn = make_rpn()
    anchors = all_anchors(rpn)
    index = 6 * 6 * 6 * 2 + 37 * 2 + 1  # level 1, cell 37, anchor 1
    gt = anchors[index : index + 1].clone()
    matched, labels = rpn.anchor_labels(anchors, gt, VOLUME)
    assert labels[index] == 1 and matched[index] == 0
    torch.testing.assert_close(encode_boxes(gt[matched[[index]]], anchors[[index]]), torch.zeros(1, 6))
    iou = box_iou(gt, anchors)[0]
    assert labels.tolist() == [1 if v >= 0.35 else 0 if v < 0.15 else -1 for v in iou.tolist()]


@pytest.mark.parametrize("balance_boxes", [False, True])
def test_no_gt_gives_only_negatives_and_finite_loss(balance_boxes):
    rpn = make_rpn(balance_boxes=balance_boxes).train()
    anchors = all_anchors(rpn)
    _, labels = rpn.anchor_labels(anchors, torch.zeros(0, 6), VOLUME)
    assert (labels == 0).all()
    _, losses = rpn(features(), VOLUME, [torch.zeros(0, 6)], torch.Generator().manual_seed(0))
    assert set(losses) == {"loss_rpn_cls", "loss_rpn_box"}
    assert torch.isfinite(losses["loss_rpn_cls"]) and losses["loss_rpn_cls"] > 0
    assert losses["loss_rpn_box"] == 0
    losses["loss_rpn_cls"].backward()  # the graph is intact


def test_allow_border_false_ignores_anchors_leaving_the_volume():
    rpn = make_rpn(allow_border=False)
    anchors = all_anchors(rpn)
    _, labels = rpn.anchor_labels(anchors, torch.tensor([[0.0, 0, 0, 5, 5, 5]]), VOLUME)
    outside = (anchors[:, :3] < 0).any(1) | (anchors[:, 3:] > 24).any(1)
    assert outside.any() and (labels[outside] == -1).all()
    assert (labels[~outside] >= 0).any()


@pytest.mark.parametrize("balance_boxes", [False, True])
def test_loss_falls_and_gt_objectness_rises_when_fitting_one_scene(balance_boxes):
    # few proposals: this test is about the loss
    rpn = make_rpn(pre_nms_train=64, post_nms_train=16, balance_boxes=balance_boxes).train()
    feats = features(1)
    gt = torch.tensor([[2.0, 2, 2, 10, 10, 10], [10, 14, 6, 22, 22, 18]])
    anchors = all_anchors(rpn)
    _, labels = rpn.anchor_labels(anchors, gt, VOLUME)
    positives = torch.nonzero(labels == 1).flatten()
    assert len(positives) >= 2

    def objectness():
        with torch.no_grad():
            logits = torch.cat([head(f)[0][0] for head, f in zip(rpn.heads, feats)])
        return logits.softmax(1)[positives, 1].mean().item()

    before = objectness()
    optimiser = torch.optim.Adam(rpn.parameters(), lr=3e-3)
    totals = []
    for _ in range(50):
        _, losses = rpn(feats, VOLUME, [gt], torch.Generator().manual_seed(0))
        loss = losses["loss_rpn_cls"] + losses["loss_rpn_box"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        totals.append(loss.item())
    assert totals[-1] < 0.3 * totals[0]
    after = objectness()
    assert before < 0.6 and after > 0.9


def test_proposals_sorted_inside_and_nms_clean():
    rpn = make_rpn(post_nms_train=40, nms_train=0.5, post_nms_test=20, nms_test=0.3)
    feats = [torch.cat([f, f.flip(0)]) for f in features(2)]  # batch of two
    for mode, thr, cap in ((True, 0.5, 40), (False, 0.3, 20)):
        rpn.train(mode)
        proposals, losses = rpn(feats, VOLUME)
        assert losses == {} and len(proposals) == 2
        for p in proposals:
            assert 0 < len(p) <= cap
            assert not p.boxes.requires_grad
            assert (p.scores[1:] <= p.scores[:-1]).all()
            assert ((p.boxes[:, 3:] - p.boxes[:, :3]) > 0).all()
            assert (p.boxes >= 0).all() and (p.boxes <= 24).all()
            assert set(p.levels.tolist()) <= {0, 1}
            iou = box_iou(p.boxes, p.boxes) - torch.eye(len(p))
            assert iou.max() <= thr + 1e-6
    rpn.eval()
    _, losses = rpn(feats, VOLUME, [torch.zeros(0, 6)] * 2)
    assert losses == {}  # no losses in evaluation mode


def test_per_shape_candidates_give_every_anchor_shape_its_share_before_nms():
    # 4 shapes (2 per level) on 6^3 cells: 864 anchors. Shape 3's objectness is made the lowest everywhere,
    # so the global top 40 holds none of it; per shape, each keeps its best 10.
    rpn = make_rpn(pre_nms_train=40, pre_nms_per_shape=True)
    anchors = all_anchors(rpn)
    shape_ids = torch.cat([torch.arange(216 * 2) % 2, 2 + torch.arange(216 * 2) % 2])
    assert torch.equal(rpn._shape_ids((shape_ids >= 2).long()), shape_ids)  # derived from the levels
    gen = torch.Generator().manual_seed(1)
    scores = torch.rand(len(anchors), generator=gen) - 5.0 * (shape_ids == 3)
    rows = torch.randperm(len(anchors), generator=gen)[:700]  # the valid anchors, in no order
    chosen = rpn._best_per_shape(rows, scores, shape_ids, 40)
    expected = torch.cat([rows[shape_ids[rows] == k][scores[rows[shape_ids[rows] == k]].topk(10).indices]
                          for k in range(4)])  # the slow rule: each shape's best 10
    assert torch.equal(chosen, expected[scores[expected].argsort(descending=True)])
    assert torch.bincount(shape_ids[chosen], minlength=4).tolist() == [10] * 4
    # end to end: only with per-shape candidates does a low-scoring shape reach the proposals
    logits = torch.stack([torch.zeros(len(anchors)), scores], 1)
    levels, deltas = (shape_ids >= 2).long(), torch.zeros(len(anchors), 6)
    for per_shape in (True, False):
        rpn.pre_nms_per_shape = per_shape
        proposals = rpn._propose(anchors, levels, logits, deltas, VOLUME)
        assert (proposals.scores < 0.05).any() == per_shape  # sigmoid(score - 5) < 0.05: shape 3


def test_peak_candidates_are_the_local_maxima_of_each_anchor_shape():
    # 4 shapes (2 per level) on 6^3 cells. The slow rule: an anchor is a peak when no anchor of its shape in
    # the 3 x 3 x 3 cells around its own scores higher.
    rpn = make_rpn(pre_nms_train=40, pre_nms_peaks=True)
    anchors, grids = all_anchors(rpn), [(6, 6, 6), (6, 6, 6)]
    scores = torch.rand(len(anchors), generator=torch.Generator().manual_seed(2))
    peaks = rpn._peaks(scores, grids)
    grid = scores.reshape(2, 6, 6, 6, 2)  # level, cell x, y, z, the level's shape
    expected = torch.zeros_like(grid, dtype=torch.bool)
    for level, x, y, z, a in itertools.product(range(2), range(6), range(6), range(6), range(2)):
        around = grid[level, max(x - 1, 0):x + 2, max(y - 1, 0):y + 2, max(z - 1, 0):z + 2, a]
        expected[level, x, y, z, a] = grid[level, x, y, z, a] >= around.max()
    assert torch.equal(peaks, expected.reshape(-1)) and 0 < int(peaks.sum()) < len(anchors) // 10
    with pytest.raises(ValueError, match="grids"):
        rpn._peaks(scores, [(6, 6, 6)])
    # end to end: every proposal comes from a peak; without the rule, non-peak anchors are proposed too
    logits = torch.stack([torch.zeros(len(anchors)), scores], 1)
    probabilities = logits.softmax(dim=1)[:, 1]
    peak_scores = set(probabilities[rpn._peaks(probabilities, grids)].tolist())
    levels, deltas = (torch.arange(len(anchors)) >= 432).long(), torch.zeros(len(anchors), 6)
    for rule in (True, False):
        rpn.pre_nms_peaks = rule
        proposals = rpn._propose(anchors, levels, logits, deltas, VOLUME, grids)
        assert len(proposals) > 0
        assert all(s in peak_scores for s in proposals.scores.tolist()) == rule


@pytest.mark.parametrize("shape", [(6, 5, 4, 3), (1, 4, 6, 2), (5, 1, 1, 1)])
def test_neighbourhood_max_is_max_pool3d_of_each_trailing_index(shape):
    values = torch.randint(0, 7, shape, generator=torch.Generator().manual_seed(6)).float()  # many ties
    pooled = F.max_pool3d(values.permute(3, 0, 1, 2)[None], 3, stride=1, padding=1)[0].permute(1, 2, 3, 0)
    assert torch.equal(neighbourhood_max(values), pooled)


def test_peak_proposals_equal_decoding_every_anchor_and_filtering_after():
    # the rule as first written: decode and clip every anchor, keep the non-empty peaks, then the top and NMS
    rpn = make_rpn(pre_nms_train=30, post_nms_train=12, pre_nms_peaks=True).train()
    anchors, grids = all_anchors(rpn), [(6, 6, 6), (6, 6, 6)]
    g = torch.Generator().manual_seed(7)
    logits, deltas = torch.randn(len(anchors), 2, generator=g), 0.5 * torch.randn(len(anchors), 6, generator=g)
    deltas[::5, 3:] = -30.0  # boxes that shrink to nothing: empty after clipping, so they never propose
    levels = (torch.arange(len(anchors)) >= 432).long()
    proposals = rpn._propose(anchors, levels, logits, deltas, VOLUME, grids)
    boxes, scores = clip_boxes(rpn.box_coder.decode(deltas, anchors), VOLUME), logits.softmax(dim=1)[:, 1]
    valid = torch.nonzero(((boxes[:, 3:] - boxes[:, :3]) > 0).all(dim=1) & rpn._peaks(scores, grids)).flatten()
    top = valid[scores[valid].topk(30).indices]
    keep = top[nms_3d(boxes[top], scores[top], rpn.nms_threshold[True], 12)]
    assert len(valid) > 30 and len(keep) == 12 and torch.equal(proposals.boxes, boxes[keep])
    assert torch.equal(proposals.scores, scores[keep]) and torch.equal(proposals.levels, levels[keep])


def test_rpn_without_proposals_gives_the_same_losses():
    rpn = make_rpn().train()
    gt = [torch.tensor([[2.0, 2, 2, 10, 10, 10]])]
    proposals, losses = rpn(features(3), VOLUME, gt, torch.Generator().manual_seed(0))
    none, same = rpn(features(3), VOLUME, gt, torch.Generator().manual_seed(0), propose=False)
    assert len(proposals) == 1 and none == []
    assert all(torch.equal(losses[k], same[k]) for k in losses)


def test_rpn_state_dict_carries_anchor_sizes_and_validates_inputs():
    rpn = make_rpn()
    state = rpn.state_dict()
    np.testing.assert_allclose(state["anchor_generator.sizes_0"].numpy(), SIZES[0])
    other = RegionProposalNetwork([8, 4], [SIZES[0] * 2, SIZES[1]], stride=4, hidden_channels=16)
    other.load_state_dict(state)
    np.testing.assert_allclose(other.anchor_generator.sizes(0).numpy(), SIZES[0])
    with pytest.raises(ValueError, match="levels"):
        rpn(features()[:1], VOLUME)
    with pytest.raises(ValueError, match="in_channels"):
        RegionProposalNetwork([8], SIZES, stride=4)
    assert math.isclose(rpn.smooth_l1_beta, 1 / 9)


def test_split_anchor_sizes_axis_rule_separates_table_3_7():
    voxel = 1.5 / 32
    small = np.array([(8, 8, 9), (14, 14, 11), (14, 14, 20)], float)
    large = np.array([(21, 7, 38), (7, 21, 39), (32, 15, 18), (15, 31, 17), (53, 24, 22), (24, 53, 22),
                      (28, 4, 22), (4, 28, 22), (18, 46, 8), (46, 18, 8), (9, 9, 35)], float)
    got_small, got_large = split_anchor_sizes(np.concatenate([small, large]), voxel, rule="axis")
    np.testing.assert_array_equal(got_small, small)
    np.testing.assert_array_equal(got_large, large)
    by_volume = split_anchor_sizes(np.concatenate([small, large]), voxel)  # the text's 1 m^3 rule
    assert len(by_volume[1]) == 2
    with pytest.raises(ValueError, match="rule='size'"):
        split_anchor_sizes(small, voxel, rule="size")
