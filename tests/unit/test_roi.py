"""3D RoI pooling, proposal targets, the box classifier, its losses and detection decoding."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from priors3d.geometry.boxes import BoxCoder, box_iou, decode_boxes, encode_boxes
from priors3d.nn import (
    BoxClassifier,
    ProposalTargets,
    classifier_losses,
    decode_detections,
    jitter_boxes,
    roi_align_3d,
    roi_pool_3d,
    sample_proposals,
)
from priors3d.nn.roi import MultiLevelRoIPool, RoIHead
from priors3d.nn.rpn import Proposals


def slow_roi_pool(features, boxes, batch_index, scale, P):
    """Triple loop over bins with the Fast R-CNN bin rule written out (numpy, one bin at a time)."""
    features = features.numpy()
    R, (B, C, *dims) = len(boxes), features.shape
    out = np.zeros((R, C, P, P, P), dtype=features.dtype)
    for r in range(R):
        box, b = boxes[r].tolist(), int(batch_index[r])
        starts, lengths = [], []
        for d in range(3):
            s = math.floor(box[d] * scale)
            e = max(math.ceil(box[d + 3] * scale), s + 1)
            s, e = min(max(s, 0), dims[d]), min(max(e, 0), dims[d])
            starts.append(s)
            lengths.append(e - s)
        if min(lengths) <= 0:
            continue
        for p in range(P):
            for q in range(P):
                for t in range(P):
                    lo = [starts[d] + math.floor(i * lengths[d] / P) for d, i in enumerate((p, q, t))]
                    hi = [starts[d] + math.ceil((i + 1) * lengths[d] / P) for d, i in enumerate((p, q, t))]
                    cell = features[b, :, lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
                    out[r, :, p, q, t] = cell.reshape(C, -1).max(axis=1)
    return torch.from_numpy(out)


def test_roi_pool_matches_slow_reference():
    gen = torch.Generator().manual_seed(0)
    features = torch.randn(2, 3, 7, 6, 5, generator=gen)
    lo = torch.rand(12, 3, generator=gen) * 24 - 2
    boxes = torch.cat([lo, lo + torch.rand(12, 3, generator=gen) * 14], 1)
    boxes = torch.cat([boxes, torch.tensor([[-9.0, 0, 0, -5, 4, 4], [30, 1, 1, 33, 9, 9], [8.0, 8, 8, 8, 8, 8]])])
    batch_index = torch.randint(2, (15,), generator=gen)
    for P in (2, 4):
        out = roi_pool_3d(features, boxes, batch_index, 0.25, P)
        assert out.shape == (15, 3, P, P, P)
        torch.testing.assert_close(out, slow_roi_pool(features, boxes, batch_index, 0.25, P))
    assert (out[12:14] == 0).all()  # the two RoIs outside the map
    assert (out[14] == features[batch_index[14], :, 2:3, 2:3, 2:3]).all()  # a point RoI pools one cell


def test_roi_pool_gradient_reaches_only_bin_maxima():
    gen = torch.Generator().manual_seed(1)
    features = torch.randn(1, 2, 6, 6, 6, generator=gen, requires_grad=True)
    boxes = torch.tensor([[0.0, 0, 0, 24, 24, 24], [4, 4, 4, 13, 10, 21]])
    out = roi_pool_3d(features, boxes, torch.zeros(2, dtype=torch.long), 0.25, 2)
    out.sum().backward()
    expected = torch.zeros_like(features)
    for r, box in enumerate(boxes.tolist()):
        for c, p, q, t in np.ndindex(2, 2, 2, 2):  # locate each bin's argmax by brute force
            value = out[r, c, p, q, t].item()
            hits = torch.nonzero(features[0, c] == value)
            assert len(hits) == 1
            expected[(0, c, *hits[0].tolist())] += 1
    torch.testing.assert_close(features.grad, expected)
    assert (features.grad > 0).sum() < features.numel() / 2


@pytest.mark.parametrize("pool", [roi_pool_3d, roi_align_3d])
def test_roi_pool_gradient_passes_gradcheck_and_is_the_same_on_two_threads(pool):
    gen = torch.Generator().manual_seed(2)
    features = torch.randn(2, 3, 5, 4, 6, dtype=torch.float64, generator=gen, requires_grad=True)
    lo = torch.rand(9, 3, generator=gen, dtype=torch.float64) * 16
    boxes = torch.cat([lo, lo + 2 + torch.rand(9, 3, generator=gen, dtype=torch.float64) * 10], 1)
    batch_index = torch.tensor([0, 1, 0, 1, 0, 0, 1, 1, 0])  # overlapping RoIs share maxima
    assert torch.autograd.gradcheck(lambda f: pool(f, boxes, batch_index, 0.25, 2), (features,))
    g = torch.randn(9, 3, 2, 2, 2, dtype=torch.float64, generator=gen)
    previous = torch.get_num_threads()
    grads = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            grads.append(torch.autograd.grad(pool(features, boxes, batch_index, 0.25, 2), features, g)[0])
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(grads[0], grads[1])


def test_roi_pool_validates_inputs():
    f = torch.zeros(1, 2, 4, 4, 4)
    with pytest.raises(ValueError, match="batch_index"):
        roi_pool_3d(f, torch.zeros(2, 6), torch.zeros(3, dtype=torch.long), 0.25)
    with pytest.raises(ValueError, match="batch_index"):
        roi_pool_3d(f, torch.zeros(1, 6), torch.ones(1, dtype=torch.long), 0.25)
    with pytest.raises(ValueError, match="spatial_scale"):
        roi_pool_3d(f, torch.zeros(1, 6), torch.zeros(1, dtype=torch.long), 0.0)


def slow_roi_align(features, boxes, batch_index, scale, P, n):
    """Each bin's max over its n^3 sample points, each point interpolated from its 8 neighbouring cell centres
    (a cell's value sits at its centre; cells outside the map count 0), one point at a time in numpy."""
    features = features.numpy()
    R, (B, C, *dims) = len(boxes), features.shape
    out = np.full((R, C, P, P, P), -np.inf)

    def value(b, point):
        base = [math.floor(u - 0.5) for u in point]
        total = np.zeros(C)
        for corner in np.ndindex(2, 2, 2):
            cell = [i + c for i, c in zip(base, corner)]
            if all(0 <= i < n_d for i, n_d in zip(cell, dims)):
                weight = np.prod([1 - abs(u - 0.5 - i) for u, i in zip(point, cell)])
                total += weight * features[b, :, cell[0], cell[1], cell[2]]
        return total

    for r in range(R):
        box, b = boxes[r].tolist(), int(batch_index[r])
        lo, hi = [box[d] * scale for d in range(3)], [box[d + 3] * scale for d in range(3)]
        for bins in np.ndindex(P, P, P):
            for q in np.ndindex(n, n, n):
                point = [lo[d] + (hi[d] - lo[d]) * (bins[d] + (q[d] + 0.5) / n) / P for d in range(3)]
                out[r, :, bins[0], bins[1], bins[2]] = np.maximum(out[r, :, bins[0], bins[1], bins[2]], value(b, point))
    return torch.from_numpy(out)


def test_roi_align_matches_slow_reference():
    gen = torch.Generator().manual_seed(3)
    features = torch.randn(2, 3, 7, 6, 5, dtype=torch.float64, generator=gen)
    lo = torch.rand(8, 3, generator=gen, dtype=torch.float64) * 24 - 2
    boxes = torch.cat([lo, lo + 0.5 + torch.rand(8, 3, generator=gen, dtype=torch.float64) * 12], 1)
    boxes = torch.cat([boxes, torch.tensor([[-9.0, 0, 0, -5, 4, 4]], dtype=torch.float64)])
    batch_index = torch.randint(2, (9,), generator=gen)
    for P, n in ((2, 1), (2, 2), (4, 2)):
        out = roi_align_3d(features, boxes, batch_index, 0.25, P, samples=n)
        assert out.shape == (9, 3, P, P, P)
        torch.testing.assert_close(out, slow_roi_align(features, boxes, batch_index, 0.25, P, n))
    assert (out[8] == 0).all()  # a RoI outside the map reads zeros


def test_roi_align_is_roi_pool_on_whole_cells_and_follows_edges_below_a_cell():
    gen = torch.Generator().manual_seed(4)
    features = torch.randn(1, 2, 8, 8, 8, generator=gen)
    boxes = torch.tensor([[0.0, 0, 0, 16, 16, 16]])  # the whole map at stride 2: bins of 2 x 2 x 2 cells
    batch = torch.zeros(1, dtype=torch.long)
    # two samples per axis land on the bins' cell centres, so their max is the max over the cells
    torch.testing.assert_close(roi_align_3d(features, boxes, batch, 0.5, 4, samples=2),
                               roi_pool_3d(features, boxes, batch, 0.5, 4))
    nudged = boxes - torch.tensor([0.0, 0, 0, 0.6, 0, 0])  # the far x edge moves 0.3 cells: the same crop
    assert torch.equal(roi_pool_3d(features, nudged, batch, 0.5, 4), roi_pool_3d(features, boxes, batch, 0.5, 4))
    assert not torch.allclose(roi_align_3d(features, nudged, batch, 0.5, 4), roi_align_3d(features, boxes, batch, 0.5, 4))


def test_roi_align_validates_inputs():
    f = torch.zeros(1, 2, 4, 4, 4)
    with pytest.raises(ValueError, match="samples"):
        roi_align_3d(f, torch.zeros(1, 6), torch.zeros(1, dtype=torch.long), 0.25, samples=0)
    with pytest.raises(ValueError, match="spatial_scale"):
        roi_align_3d(f, torch.zeros(1, 6), torch.zeros(1, dtype=torch.long), 0.0)
    with pytest.raises(ValueError, match="batch_index"):
        roi_align_3d(f, torch.zeros(1, 6), torch.ones(1, dtype=torch.long), 0.25)


GT = torch.tensor([[0.0, 0, 0, 10, 10, 10], [20, 20, 20, 30, 30, 30]])
LABELS = torch.tensor([3, 5])


def shifted(box, dx):
    return box + torch.tensor([dx, 0, 0, dx, 0, 0])


def proposal_set():
    # IoU with gt 0: shift by s gives (10 - s) / (10 + s)
    fg = [shifted(GT[0], s) for s in (0.5, 1.0, 2.0)] + [shifted(GT[1], -1.0)]  # IoU 0.90, 0.82, 0.67, 0.82
    mid = [shifted(GT[0], 4.0)]  # IoU 0.43: neither fg nor bg
    bg = [shifted(GT[0], 8.0), torch.tensor([40.0, 40, 40, 44, 44, 44])]  # IoU 0.11 and 0
    return torch.stack(fg + mid + bg)


def test_sample_proposals_labels_targets_and_counts():
    proposals = proposal_set()
    t = sample_proposals(proposals, GT, LABELS, batch_size=8, generator=torch.Generator().manual_seed(0))
    assert isinstance(t, ProposalTargets) and len(t) == 8
    fg = t.labels < 8
    assert fg.sum() == 4 and (t.labels[~fg] == 8).all()  # 4 fg of the 6 candidates (4 + 2 gt), 4 bg
    assert len(set(t.indices[fg].tolist())) == 4  # fg without replacement
    assert set(t.indices[~fg].tolist()) <= {5, 6}  # bg with replacement from the two bg proposals
    assert 4 not in t.indices.tolist()  # the ambiguous proposal is never drawn
    candidates = torch.cat([proposals, GT])
    torch.testing.assert_close(t.boxes, candidates[t.indices])
    torch.testing.assert_close(t.ious, box_iou(t.boxes, GT).max(1).values)
    assert (t.matched_gt[~fg] == -1).all()
    assert (t.labels[fg] == LABELS[t.matched_gt[fg]]).all()
    torch.testing.assert_close(decode_boxes(t.box_targets[fg], t.boxes[fg]), GT[t.matched_gt[fg]], atol=1e-5, rtol=0)
    assert (t.box_targets[~fg] == 0).all()
    again = sample_proposals(proposals, GT, LABELS, batch_size=8, generator=torch.Generator().manual_seed(0))
    assert again.indices.tolist() == t.indices.tolist()


def test_sample_proposals_fallbacks():
    proposals = proposal_set()
    only_fg = sample_proposals(proposals[:4], GT, LABELS, batch_size=16, add_gt=False)
    assert len(only_fg) == 16 and (only_fg.labels < 8).all()  # with replacement
    only_bg = sample_proposals(proposals[5:], GT, LABELS, batch_size=16, add_gt=False)
    assert len(only_bg) == 16 and (only_bg.labels == 8).all()
    no_gt = sample_proposals(proposals, torch.zeros(0, 6), torch.zeros(0, dtype=torch.long), batch_size=4)
    assert len(no_gt) == 4 and (no_gt.labels == 8).all() and (no_gt.matched_gt == -1).all() and (no_gt.ious == 0).all()
    nothing = sample_proposals(proposals[4:5], GT, LABELS, add_gt=False)
    assert len(nothing) == 0 and nothing.box_targets.shape == (0, 6)
    custom = sample_proposals(proposals, GT, LABELS, batch_size=4, num_classes=6)
    assert set(custom.labels.tolist()) <= {3, 5, 6}
    with pytest.raises(ValueError, match="gt_labels"):
        sample_proposals(proposals, GT, torch.tensor([3, 9]))


def test_jitter_boxes_moves_and_resizes_each_box_within_the_scale():
    gen = torch.Generator().manual_seed(6)
    boxes = torch.tensor([[10.0, 10, 10, 13, 18, 16], [0, 0, 0, 20, 12, 10]])
    copies = jitter_boxes(boxes, 500, 0.2, gen)
    assert copies.shape == (1000, 6)
    source = boxes.repeat_interleave(500, 0)
    size, new_size = source[:, 3:] - source[:, :3], copies[:, 3:] - copies[:, :3]
    shift = ((copies[:, :3] + copies[:, 3:]) - (source[:, :3] + source[:, 3:])) / 2 / size
    ratio = new_size / size
    assert shift.abs().max() <= 0.2 + 1e-6 and shift.abs().max() > 0.19  # uniform over the whole range
    assert ratio.min() >= math.exp(-0.2) - 1e-6 and ratio.max() <= math.exp(0.2) + 1e-6
    iou = box_iou(boxes, copies).max(0).values
    assert 0.6 < (iou >= 0.5).float().mean() < 0.85 and iou.min() > 0.3  # the docstring's figures
    assert torch.equal(copies, jitter_boxes(boxes, 500, 0.2, torch.Generator().manual_seed(6)))
    with pytest.raises(ValueError, match="copies"):
        jitter_boxes(boxes, 0, 0.2)


def test_sample_proposals_appends_jittered_ground_truth_with_their_own_targets():
    proposals = proposal_set()
    t = sample_proposals(proposals, GT, LABELS, batch_size=64, bg_threshold=(0.0, 0.5), gt_jitter=20,
                         generator=torch.Generator().manual_seed(1))
    jittered = t.indices >= len(proposals) + len(GT)
    assert jittered.any() and (t.indices < len(proposals) + len(GT) * 21).all()
    fg = t.labels < 8
    assert (jittered & fg).any() and (jittered & ~fg).any()  # jittered copies on both sides of IoU 0.5
    torch.testing.assert_close(t.ious, box_iou(t.boxes, GT).max(1).values)
    moved = jittered & fg
    assert (t.box_targets[moved] != 0).any(dim=1).all()  # unlike the ground-truth boxes themselves
    torch.testing.assert_close(decode_boxes(t.box_targets[fg], t.boxes[fg]), GT[t.matched_gt[fg]], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="gt_jitter"):
        sample_proposals(proposals, GT, LABELS, gt_jitter=-1)
    with pytest.raises(ValueError, match="jitter_scale"):
        sample_proposals(proposals, GT, LABELS, gt_jitter=2, jitter_scale=-0.1)


def test_box_classifier_shapes_and_layers():
    head = BoxClassifier(5, 4, num_classes=8)
    logits, deltas = head(torch.randn(3, 5, 4, 4, 4))
    assert logits.shape == (3, 9) and deltas.shape == (3, 8, 6)
    widths = [m.out_features for m in head.mlp if isinstance(m, torch.nn.Linear)]
    assert widths == [256, 256, 128] and head.mlp[1].in_features == 5 * 64
    with pytest.raises(ValueError, match="pooled"):
        head(torch.randn(3, 5, 2, 2, 2))


def test_classifier_losses_match_closed_form():
    gen = torch.Generator().manual_seed(2)
    logits = torch.randn(4, 4, generator=gen, requires_grad=True)  # K = 3
    deltas = torch.randn(4, 3, 6, generator=gen, requires_grad=True)
    labels = torch.tensor([2, 0, 3, 3])
    box_targets = torch.cat([torch.randn(2, 6, generator=gen), torch.zeros(2, 6)])
    targets = ProposalTargets(torch.zeros(4, 6), labels, torch.tensor([0, 1, -1, -1]), box_targets, torch.zeros(4), torch.arange(4))
    losses = classifier_losses(logits, deltas, targets)
    nll = -torch.log_softmax(logits, 1)[torch.arange(4), labels]
    torch.testing.assert_close(losses["loss_cls"], nll.mean())
    manual = sum(F.smooth_l1_loss(deltas[i, labels[i]], box_targets[i], beta=1.0, reduction="sum") for i in (0, 1)) / 4
    torch.testing.assert_close(losses["loss_box"], manual)
    weights = torch.tensor([1.0, 2.0, 3.0, 0.5])
    weighted = classifier_losses(logits, deltas, targets, class_weights=weights)["loss_cls"]
    torch.testing.assert_close(weighted, (nll * weights[labels]).sum() / weights[labels].sum())
    (losses["loss_cls"] + losses["loss_box"]).backward()
    assert deltas.grad[2:].abs().sum() == 0 and deltas.grad[0, 2].abs().sum() > 0 and deltas.grad[0, 0].abs().sum() == 0
    none = torch.zeros(0, dtype=torch.long)
    empty = ProposalTargets(torch.zeros(0, 6), none, none, torch.zeros(0, 6), torch.zeros(0), none)
    zeros = classifier_losses(logits[:0], deltas[:0], empty)
    assert zeros["loss_cls"] == 0 and zeros["loss_box"] == 0 and zeros["loss_cls"].requires_grad


def test_decode_detections_refines_filters_and_sorts():
    K = 3
    proposals = torch.tensor(
        [[0.0, 0, 0, 4, 4, 4], [10, 10, 10, 14, 14, 14], [2, 2, 2, 6, 6, 6], [20, 20, 20, 20.3, 24, 24], [1, 1, 1, 5, 5, 5]]
    )
    logits = torch.full((5, K + 1), -10.0)
    logits[0, 1] = 5.0  # class 1, confident
    logits[1, 3] = 5.0  # background: dropped
    logits[2, 0] = 2.0  # class 0
    logits[2, 2] = 1.5
    logits[3, 2] = 5.0  # degenerate box (0.3 voxels thick): dropped
    logits[4, :] = 0.0
    logits[4, 0] = 0.1  # class 0 with score 0.26: kept at threshold 0.05, dropped at 0.3
    deltas = torch.zeros(5, K, 6)
    deltas[0, 1, 0] = 0.5  # shift x by half the size of the RoI: 2 voxels
    deltas[0, 0, 0] = -9.0  # another class's deltas must not be used
    boxes, labels, scores = decode_detections(logits, deltas, proposals, (32, 32, 32))
    assert boxes.shape == (3, 6) and labels.dtype == torch.long and labels.tolist() == [1, 0, 0]
    assert (scores[1:] <= scores[:-1]).all()
    torch.testing.assert_close(boxes[0], torch.tensor([2.0, 0, 0, 6, 4, 4]))
    torch.testing.assert_close(scores[1], torch.softmax(logits[2], 0)[0])
    _, labels, _ = decode_detections(logits, deltas, proposals, (32, 32, 32), score_threshold=0.3)
    assert len(labels) == 2
    boxes, _, _ = decode_detections(logits, deltas, proposals, (5, 32, 32))
    assert boxes[0, 3] == 5.0  # clipped to the volume
    _, labels, _ = decode_detections(logits, deltas, proposals, (32, 32, 32), nms=0.3)
    assert len(labels) == 3
    _, labels, _ = decode_detections(logits, deltas, proposals, (32, 32, 32), nms=0.2)
    assert labels.tolist() == [1, 0]  # RoIs 2 and 4 overlap (IoU 0.27), both class 0


def test_box_coder_weights_scale_the_targets_and_are_undone_when_decoding():
    """With weights w the head is trained towards w * d; decoding divides by w and recovers the box."""
    coder = BoxCoder((10.0, 10.0, 10.0, 5.0, 5.0, 5.0))
    proposal = torch.tensor([[2.0, 2, 2, 8, 6, 7]])
    gt = torch.tensor([[2.5, 1.5, 2.0, 8.5, 6.5, 8.0]])
    d = encode_boxes(gt, proposal)
    torch.testing.assert_close(coder.encode(gt, proposal), torch.tensor(coder.weights) * d)
    t = sample_proposals(proposal, gt, torch.tensor([1]), batch_size=1, add_gt=False, num_classes=3, box_coder=coder)
    torch.testing.assert_close(t.box_targets, coder.encode(gt, proposal))
    deltas = torch.zeros(1, 3, 6)
    deltas[0, 1] = coder.encode(gt, proposal)[0]
    logits = torch.tensor([[-5.0, 5.0, -5.0, -5.0]])
    assert classifier_losses(logits, deltas, t)["loss_box"] == 0
    boxes, _, _ = decode_detections(logits, deltas, proposal, (16, 16, 16), box_coder=coder)
    torch.testing.assert_close(boxes, gt)
    unscaled, _, _ = decode_detections(logits, deltas, proposal, (16, 16, 16))
    assert not torch.allclose(unscaled, gt)
    with pytest.raises(ValueError, match="weights"):
        BoxCoder((1.0, 1.0, 0.0, 1, 1, 1))


def test_multilevel_pool_reads_each_rois_map():
    torch.manual_seed(0)
    fine, coarse = torch.randn(2, 3, 16, 16, 16), torch.randn(2, 3, 8, 8, 8)
    boxes = torch.tensor([[0.0, 0, 0, 8, 8, 8], [4, 4, 4, 16, 12, 14], [2, 2, 2, 6, 6, 6]])
    batch, levels = torch.tensor([0, 1, 1]), torch.tensor([0, 1, 0])
    pooler = MultiLevelRoIPool([1.0, 0.5], level_to_map=(0, 1), output_size=2)
    out = pooler([fine, coarse], boxes, batch, levels)
    for r, (m, scale) in enumerate([(fine, 1.0), (coarse, 0.5), (fine, 1.0)]):
        torch.testing.assert_close(out[r:r + 1], roi_pool_3d(m, boxes[r:r + 1], batch[r:r + 1], scale, 2))
    last_only = MultiLevelRoIPool([1.0, 0.5], level_to_map=(1, 1), output_size=2)([fine, coarse], boxes, batch, levels)
    torch.testing.assert_close(last_only, roi_pool_3d(coarse, boxes, batch, 0.5, 2))
    with pytest.raises(ValueError, match="levels"):
        pooler([fine, coarse], boxes, batch, torch.tensor([0, 2, 0]))


def test_roi_head_composes_sampling_pooling_and_the_classifier_losses():
    torch.manual_seed(0)
    features = [torch.randn(1, 4, 8, 8, 8), torch.randn(1, 4, 8, 8, 8)]
    proposals = torch.stack([shifted(GT[0], 1.0), shifted(GT[1], -1.0), torch.tensor([12.0, 0, 16, 20, 8, 24])])
    props = Proposals(proposals, torch.ones(3), torch.tensor([0, 1, 0]))
    coder = BoxCoder((10.0, 10.0, 10.0, 5.0, 5.0, 5.0))
    head = RoIHead(4, 8, spatial_scales=[0.25, 0.25], level_to_map=(0, 1), pooled_size=2, hidden=(16,),
                   box_coder=coder, batch_size=8, bg_threshold=(0.0, 0.5), level_of_boxes=lambda b: torch.ones(len(b)))
    losses = head.losses(features, [props], [GT], [LABELS], generator=torch.Generator().manual_seed(3))
    # the same by hand
    t = sample_proposals(proposals, GT, LABELS, batch_size=8, bg_threshold=(0.0, 0.5), box_coder=coder,
                         generator=torch.Generator().manual_seed(3))
    levels = torch.cat([props.levels, torch.ones(len(GT), dtype=torch.long)])[t.indices]
    pooled = torch.cat([roi_pool_3d(features[int(l)], t.boxes[r:r + 1], torch.zeros(1, dtype=torch.long), 0.25, 2)
                        for r, l in enumerate(levels)])
    expected = classifier_losses(*head.classifier(pooled), t)
    for k in expected:
        torch.testing.assert_close(losses[k], expected[k])
    (boxes, labels, scores), = head.predict(features, [props], (32, 32, 32))
    logits, deltas = head.classifier(torch.cat([roi_pool_3d(features[int(l)], proposals[r:r + 1],
                                                            torch.zeros(1, dtype=torch.long), 0.25, 2)
                                                for r, l in enumerate(props.levels)]))
    ref = decode_detections(logits, deltas, proposals, (32, 32, 32), box_coder=coder)
    torch.testing.assert_close(boxes, ref[0])


def test_decode_detections_keeps_the_best_object_class_when_background_wins():
    proposals = torch.tensor([[0.0, 0, 0, 4, 4, 4]])
    logits = torch.log(torch.tensor([[0.1, 0.3, 0.0001, 0.5999]]))  # background (last) most probable
    boxes, labels, scores = decode_detections(logits, torch.zeros(1, 3, 6), proposals, (8, 8, 8))
    assert labels.tolist() == [1] and torch.allclose(scores, torch.tensor([0.3]))
    assert len(decode_detections(logits, torch.zeros(1, 3, 6), proposals, (8, 8, 8), score_threshold=0.35)[0]) == 0


def test_pooled_features_train_the_classifier_end_to_end():
    """One toy scan: two objects with different feature patterns; the head learns to tell them apart."""
    torch.manual_seed(0)
    features = 0.01 * torch.randn(1, 4, 8, 8, 8)
    features[0, 0, 0:3, 0:3, 0:3] = 1.0
    features[0, 1, 5:8, 5:8, 5:8] = 1.0
    gt = torch.tensor([[0.0, 0, 0, 12, 12, 12], [20, 20, 20, 32, 32, 32]])
    labels = torch.tensor([0, 1])
    proposals = torch.stack([shifted(gt[0], 1.0), shifted(gt[1], -1.0), torch.tensor([12.0, 0, 16, 20, 8, 24])])
    head = BoxClassifier(4, 2, num_classes=2, hidden=(32, 32, 16))
    optimiser = torch.optim.Adam(head.parameters(), lr=5e-3)
    history = []
    for step in range(80):
        # add_gt=False: at this coarse pooling a gt box and its shifted proposal pool identical features
        targets = sample_proposals(
            proposals, gt, labels, batch_size=8, add_gt=False, generator=torch.Generator().manual_seed(step), num_classes=2
        )
        pooled = roi_pool_3d(features, targets.boxes, torch.zeros(len(targets), dtype=torch.long), 0.25, 2)
        losses = classifier_losses(*head(pooled), targets)
        loss = losses["loss_cls"] + losses["loss_box"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        history.append(loss.item())
    assert history[-1] < 0.2 * history[0]
    with torch.no_grad():
        pooled = roi_pool_3d(features, proposals, torch.zeros(3, dtype=torch.long), 0.25, 2)
        boxes, labels, _ = decode_detections(*head(pooled), proposals, (32, 32, 32))
    assert sorted(labels.tolist()) == [0, 1]
    assert (box_iou(boxes, gt).max(1).values > 0.9).all()  # refined beyond the proposals' 0.85


def test_roi_head_gives_added_boxes_their_level_and_pools_them_with_align():
    torch.manual_seed(1)
    features = [torch.randn(1, 4, 8, 8, 8), torch.randn(1, 4, 8, 8, 8)]
    proposals = torch.stack([shifted(GT[0], 1.0), shifted(GT[1], -1.0), torch.tensor([12.0, 0, 16, 20, 8, 24])])
    props = Proposals(proposals, torch.ones(3), torch.tensor([1, 0, 1]))
    wide = lambda b: ((b[:, 3] - b[:, 0]) > 10).long()  # noqa: E731 - level 1 for boxes wider than 10 voxels
    head = RoIHead(4, 8, spatial_scales=[0.25, 0.25], level_to_map=(0, 1), pooled_size=2, hidden=(16,),
                   batch_size=32, bg_threshold=(0.0, 0.5), level_of_boxes=wide, align=True, gt_jitter=6)
    targets, batch_index, levels = head.sample([props], [GT], [LABELS], generator=torch.Generator().manual_seed(2))
    added = targets.indices >= len(proposals)
    assert added.any() and (~added).any() and (targets.indices >= len(proposals) + len(GT)).any()
    assert torch.equal(levels[~added], props.levels[targets.indices[~added]])
    assert torch.equal(levels[added], wide(targets.boxes[added]))
    assert set(levels[added].tolist()) == {0, 1}  # the jittered copies fall on both sides of the rule
    losses = head.losses(features, [props], [GT], [LABELS], generator=torch.Generator().manual_seed(2))
    pooled = torch.cat([roi_align_3d(features[int(l)], targets.boxes[r:r + 1], torch.zeros(1, dtype=torch.long), 0.25, 2)
                        for r, l in enumerate(levels)])
    expected = classifier_losses(*head.classifier(pooled), targets)
    for k in expected:
        torch.testing.assert_close(losses[k], expected[k])
