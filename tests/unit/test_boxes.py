"""3D boxes: IoU and NMS against slow per-pair references, Eq. 3.1 round trips, conversions."""

import math

import numpy as np
import pytest
import torch

from priors3d.geometry import VoxelGrid
from priors3d.geometry import boxes as boxes_module
from priors3d.geometry.boxes import (
    DELTA_LOG_SIZE_CLAMP,
    box_centers_sizes,
    box_iou,
    box_volume,
    boxes_from_centers_sizes,
    boxes_metres_to_voxels,
    boxes_voxels_to_metres,
    clip_boxes,
    decode_boxes,
    encode_boxes,
    nms_3d,
)


def random_boxes(gen, n, span=20.0, max_size=8.0):
    lo = torch.rand(n, 3, generator=gen) * span
    return torch.cat([lo, lo + 0.5 + torch.rand(n, 3, generator=gen) * max_size], 1)


def slow_iou(a, b):
    """One pair at a time, plain Python floats."""
    out = np.zeros((len(a), len(b)))
    for i, p in enumerate(a.tolist()):
        for j, q in enumerate(b.tolist()):
            inter = 1.0
            for d in range(3):
                inter *= max(0.0, min(p[d + 3], q[d + 3]) - max(p[d], q[d]))
            vp = math.prod(max(0.0, p[d + 3] - p[d]) for d in range(3))
            vq = math.prod(max(0.0, q[d + 3] - q[d]) for d in range(3))
            union = vp + vq - inter
            out[i, j] = inter / union if union > 0 else 0.0
    return out


def slow_nms(boxes, scores, thr):
    order = sorted(range(len(scores)), key=lambda i: -float(scores[i]))
    kept = []
    for i in order:
        if all(slow_iou(boxes[i : i + 1], boxes[k : k + 1])[0, 0] <= thr for k in kept):
            kept.append(i)
    return kept


def test_volume_and_iou_closed_forms():
    a = torch.tensor([[0.0, 0, 0, 2, 2, 2]])
    b = torch.tensor([[1.0, 1, 1, 3, 3, 3], [0, 0, 0, 2, 2, 2], [2, 0, 0, 4, 2, 2], [0, 0, 0, 1, 2, 2]])
    assert box_volume(b).tolist() == [8.0, 8.0, 8.0, 4.0]
    # overlap 1 voxel of 8 + 8 - 1; identical; touching faces; half contained
    np.testing.assert_allclose(box_iou(a, b)[0].numpy(), [1 / 15, 1.0, 0.0, 0.5], rtol=1e-6)


def test_iou_matches_slow_reference_on_random_boxes():
    gen = torch.Generator().manual_seed(0)
    a, b = random_boxes(gen, 37), random_boxes(gen, 23)
    iou = box_iou(a, b)
    assert iou.shape == (37, 23) and iou.dtype == torch.float32
    np.testing.assert_allclose(iou.numpy(), slow_iou(a, b), atol=1e-6)
    assert (iou > 0).any() and (iou == 0).any()  # the sample exercises both cases
    np.testing.assert_allclose(box_iou(b, a).numpy(), iou.T.numpy(), atol=1e-7)


def test_empty_boxes_give_zero_iou_without_nan():
    a = torch.tensor([[1.0, 1, 1, 1, 3, 3], [2, 2, 2, 1, 1, 1], [0, 0, 0, 2, 2, 2]])
    iou = box_iou(a, a)
    assert torch.isfinite(iou).all()
    assert iou[:2].abs().sum() == 0 and iou[:, :2].abs().sum() == 0
    assert iou[2, 2] == 1.0
    assert box_volume(a)[:2].tolist() == [0.0, 0.0]
    assert box_iou(torch.zeros(0, 6), a).shape == (0, 3)


def test_iou_accepts_numpy_and_promotes_dtype():
    a = np.array([[0.0, 0, 0, 2, 2, 2]])
    iou = box_iou(a, torch.tensor([[0.0, 0, 0, 1, 2, 2]]))
    assert iou.dtype == torch.float64 and iou.item() == pytest.approx(0.5)
    assert box_iou([[0, 0, 0, 2, 2, 2]], [[0, 0, 0, 2, 2, 1]]).item() == pytest.approx(0.5)


def test_centers_sizes_round_trip():
    gen = torch.Generator().manual_seed(1)
    b = random_boxes(gen, 10)
    c, s = box_centers_sizes(b)
    np.testing.assert_allclose(c.numpy(), ((b[:, :3] + b[:, 3:]) / 2).numpy())
    np.testing.assert_allclose(s.numpy(), (b[:, 3:] - b[:, :3]).numpy())
    np.testing.assert_allclose(boxes_from_centers_sizes(c, s).numpy(), b.numpy(), atol=1e-5)


def test_clip_boxes_upper_bound_is_the_dimension():
    b = torch.tensor([[-3.0, 2, 5, 40, 7, 8], [1, -1, -2, 2, 50, 60]])
    out = clip_boxes(b, (32, 16, 24))
    assert out.tolist() == [[0.0, 2, 5, 32, 7, 8], [1, 0, 0, 2, 16, 24]]
    assert b[0, 0] == -3.0  # input untouched


def test_nms_matches_slow_greedy_reference():
    gen = torch.Generator().manual_seed(2)
    centres = random_boxes(gen, 30, span=12.0)  # 30 objects, 4 jittered detections of each
    jittered = centres.repeat(4, 1) + 0.6 * torch.randn(120, 6, generator=gen)
    boxes = torch.cat([torch.minimum(jittered[:, :3], jittered[:, 3:]), torch.maximum(jittered[:, :3], jittered[:, 3:])], 1)
    scores = torch.rand(120, generator=gen)
    for thr in (0.1, 0.3, 0.7):
        keep = nms_3d(boxes, scores, thr)
        assert keep.dtype == torch.long
        assert keep.tolist() == slow_nms(boxes, scores, thr)
        assert (scores[keep][1:] <= scores[keep][:-1]).all()
        iou = box_iou(boxes[keep], boxes[keep]) - torch.eye(len(keep))
        assert iou.max() <= thr
    assert 0 < len(nms_3d(boxes, scores, 0.1)) < len(nms_3d(boxes, scores, 0.7)) < 120


@pytest.mark.parametrize("block", [1, 7, 256])
def test_nms_in_blocks_of_rows_keeps_what_the_whole_matrix_keeps(monkeypatch, block):
    # 120 boxes cross the block boundaries for blocks of 1 and 7 rows; the IoU rows and so the greedy pass
    # must not depend on where a block starts, nor on max_keep stopping inside a block
    gen = torch.Generator().manual_seed(3)
    centres = random_boxes(gen, 30, span=12.0)
    jittered = centres.repeat(4, 1) + 0.6 * torch.randn(120, 6, generator=gen)
    boxes = torch.cat([torch.minimum(jittered[:, :3], jittered[:, 3:]), torch.maximum(jittered[:, :3], jittered[:, 3:])], 1)
    scores = torch.rand(120, generator=gen)
    monkeypatch.setattr(boxes_module, "NMS_BLOCK", block)
    for thr in (0.1, 0.5):
        greedy = slow_nms(boxes, scores, thr)
        assert nms_3d(boxes, scores, thr).tolist() == greedy
        for cap in (1, 9, len(greedy)):
            assert nms_3d(boxes, scores, thr, max_keep=cap).tolist() == greedy[:cap]


def test_nms_threshold_is_inclusive_and_max_keep_truncates():
    boxes = torch.tensor([[0.0, 0, 0, 2, 2, 2], [0, 0, 0, 2, 2, 1], [10, 10, 10, 11, 11, 11]])
    scores = torch.tensor([0.9, 0.8, 0.1])
    assert nms_3d(boxes, scores, 0.5).tolist() == [0, 1, 2]  # IoU exactly 0.5 is kept
    assert nms_3d(boxes, scores, 0.49).tolist() == [0, 2]
    assert nms_3d(boxes, scores, 0.5, max_keep=2).tolist() == [0, 1]
    assert nms_3d(torch.zeros(0, 6), torch.zeros(0), 0.5).tolist() == []


def test_encode_decode_closed_form_and_round_trip():
    anchor = torch.tensor([[0.0, 0, 0, 4, 2, 8]])
    gt = torch.tensor([[1.0, 0, 0, 5, 4, 4]])
    d = encode_boxes(gt, anchor)
    # centres (2,1,4) -> (3,2,2); sizes (4,2,8) -> (4,4,4)
    np.testing.assert_allclose(d[0].numpy(), [1 / 4, 1 / 2, -2 / 8, 0.0, math.log(2), math.log(0.5)], rtol=1e-6)
    np.testing.assert_allclose(decode_boxes(d, anchor).numpy(), gt.numpy(), atol=1e-6)

    gen = torch.Generator().manual_seed(3)
    gts, anchors = random_boxes(gen, 200), random_boxes(gen, 200)
    np.testing.assert_allclose(decode_boxes(encode_boxes(gts, anchors), anchors).numpy(), gts.numpy(), atol=1e-5)
    deltas = 0.5 * torch.randn(200, 6, generator=gen)
    np.testing.assert_allclose(encode_boxes(decode_boxes(deltas, anchors), anchors).numpy(), deltas.numpy(), atol=1e-5)


def test_encode_rejects_empty_boxes_and_decode_clamps_log_sizes():
    anchor = torch.tensor([[0.0, 0, 0, 2, 2, 2]])
    with pytest.raises(ValueError, match="gt"):
        encode_boxes(torch.tensor([[0.0, 0, 0, 0, 1, 1]]), anchor)
    with pytest.raises(ValueError, match="anchors"):
        encode_boxes(anchor, torch.tensor([[0.0, 0, 0, 1, 1, -1]]))
    huge = decode_boxes(torch.tensor([[0.0, 0, 0, 50.0, 0, 0]]), anchor)
    assert torch.isfinite(huge).all()
    assert (huge[0, 3] - huge[0, 0]).item() == pytest.approx(2 * math.exp(DELTA_LOG_SIZE_CLAMP), rel=1e-5)


def test_metre_voxel_conversion_round_trip_numpy_and_torch():
    grid = VoxelGrid((1.0, -2.0, 0.5), 0.05, (40, 40, 20))
    b_m = np.array([[1.0, -2.0, 0.5, 1.5, -1.0, 1.0]])
    b_v = boxes_metres_to_voxels(b_m, grid)
    assert isinstance(b_v, np.ndarray) and b_v.dtype == np.float64
    np.testing.assert_allclose(b_v, [[0, 0, 0, 10, 20, 10]], atol=1e-9)
    np.testing.assert_allclose(boxes_voxels_to_metres(b_v, grid), b_m, atol=1e-12)
    t = boxes_metres_to_voxels(torch.tensor(b_m, dtype=torch.float32), grid)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    np.testing.assert_allclose(t.numpy(), b_v, atol=1e-4)
    # the voxel box (i..i+1) holds the world span of voxel i
    lower, _ = grid.bounds
    corner = boxes_voxels_to_metres(np.array([[3.0, 4, 5, 4, 5, 6]]), grid)[0, :3]
    np.testing.assert_allclose(corner, lower + np.array([3, 4, 5]) * 0.05)


@pytest.mark.parametrize(
    "call",
    [
        lambda: box_iou(torch.zeros(3, 4), torch.zeros(2, 6)),
        lambda: box_volume(torch.zeros(6)),
        lambda: boxes_from_centers_sizes(torch.zeros(2, 3), torch.zeros(3, 3)),
        lambda: clip_boxes(torch.zeros(1, 6), (4, 4)),
        lambda: nms_3d(torch.zeros(2, 6), torch.zeros(3), 0.5),
        lambda: nms_3d(torch.zeros(2, 6), torch.zeros(2), 1.5),
        lambda: encode_boxes(torch.ones(2, 6), torch.ones(3, 6)),
        lambda: boxes_metres_to_voxels(np.zeros((2, 5)), VoxelGrid((0, 0, 0), 0.1, (2, 2, 2))),
    ],
)
def test_invalid_inputs_raise(call):
    with pytest.raises(ValueError):
        call()


def test_integer_boxes_become_float32():
    vol = box_volume([[0, 0, 0, 2, 3, 4]])
    assert vol.dtype == torch.float32 and vol.item() == 24.0
