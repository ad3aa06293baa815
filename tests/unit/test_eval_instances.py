"""Instance / detection AP with ScanNet benchmark semantics, the benchmark file format and the CLI.

Expected APs are computed by hand with the benchmark's integration,
AP = sum_i p_i (r_{i-1} - r_{i+1}) / 2 over the points ordered from high to low recall plus (p=1, r=0).
"""

import json
import math

import numpy as np
import pytest

from priors3d.cli import main
from priors3d.eval import (
    APTable,
    BenchmarkFileError,
    Instances,
    average_precision,
    default_class_names,
    evaluate_folders,
    evaluate_instances,
    ground_truth_ids,
    match_instances,
    match_predictions,
    read_ground_truth,
    read_predictions,
    write_ground_truth,
    write_predictions,
)


def masks_of(v, *element_lists):
    """(K, v) bool masks from lists of element indices."""
    m = np.zeros((len(element_lists), v), dtype=bool)
    for k, elements in enumerate(element_lists):
        m[k, list(elements)] = True
    return m


# ---------------------------------------------------------------- slow, obvious references


def slow_average_precision(scores, is_tp, num_gt):
    if num_gt == 0:
        return math.nan
    if len(scores) == 0:
        return 0.0
    points = []  # (precision, recall) from the lowest threshold (highest recall) up
    for t in sorted(set(scores)):
        tp = sum(1 for s, y in zip(scores, is_tp) if s >= t and y)
        fp = sum(1 for s, y in zip(scores, is_tp) if s >= t and not y)
        points.append((tp / (tp + fp), tp / num_gt))
    points.append((1.0, 0.0))
    ap = 0.0
    for i, (p, _) in enumerate(points):
        r_before = points[i - 1][1] if i > 0 else points[0][1]
        r_after = points[i + 1][1] if i + 1 < len(points) else 0.0
        ap += p * (r_before - r_after) / 2
    return ap


def np_box_iou(a, b):
    out = np.zeros((len(a), len(b)))
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            inter = np.prod(np.clip(np.minimum(x[3:], y[3:]) - np.maximum(x[:3], y[:3]), 0, None))
            union = np.prod(x[3:] - x[:3]) + np.prod(y[3:] - y[:3]) - inter
            out[i, j] = inter / union if union > 0 else 0.0
    return out


def slow_iou_sets(a, b):
    return len(a & b) / len(a | b) if a | b else 0.0


def official_evaluate(preds, gts, class_ids, thresholds, kind="mask", void=None, min_size=1):
    """The official script's loops with Python sets: GT by GT (rows in order), predictions in file order
    (rows in order); the first free one above the threshold is taken, each further one gives the GT the
    higher score and an FP with the lower one. Returns (C, T) AP, num_gt, num_pred."""
    ap = np.zeros((len(class_ids), len(thresholds)))
    num_gt, num_pred = [0] * len(class_ids), [0] * len(class_ids)
    for ci, c in enumerate(class_ids):
        for ti, th in enumerate(thresholds):
            scores, flags, n_gt, n_pred = [], [], 0, 0
            for s, (pred, gt) in enumerate(zip(preds, gts)):
                gsets = [set(np.flatnonzero(m)) for m in gt.masks]
                psets = [set(np.flatnonzero(m)) for m in pred.masks]
                voids = set(np.flatnonzero(void[s])) if void is not None else set()
                big = (lambda st: len(st) >= min_size) if kind == "mask" else (lambda st: True)
                same = [g for g in range(len(gt)) if gt.classes[g] == c]
                valid = [g for g in same if big(gsets[g])]
                cand = [p for p in range(len(pred)) if pred.classes[p] == c and big(psets[p])]
                n_gt += len(valid)
                n_pred += len(cand)

                def iou(p, g):
                    if kind == "box":
                        return np_box_iou(pred.boxes[p:p + 1], gt.boxes[g:g + 1])[0, 0]
                    return slow_iou_sets(psets[p], gsets[g])

                used = set()
                for g in valid:
                    kept = None
                    for p in cand:
                        if p in used or iou(p, g) <= th:
                            continue
                        if kept is None:
                            kept = pred.scores[p]
                            used.add(p)
                        else:
                            scores.append(min(kept, pred.scores[p]))
                            flags.append(False)
                            kept = max(kept, pred.scores[p])
                    if kept is not None:
                        scores.append(kept)
                        flags.append(True)
                for p in cand:
                    if any(iou(p, g) > th for g in same):
                        continue
                    ignored = 0 if kind == "box" else (
                        len(psets[p] & voids) + sum(len(psets[p] & gsets[g]) for g in same if g not in valid))
                    if ignored / (len(psets[p]) or 1) <= th:
                        scores.append(pred.scores[p])
                        flags.append(False)
            ap[ci, ti] = slow_average_precision(scores, flags, n_gt)
            num_gt[ci], num_pred[ci] = n_gt, n_pred
    return ap, num_gt, num_pred


def random_scan(rng, v=48, num_gt=5, num_pred=7, classes=(3, 4, 5), boxes=False, merge=0.0):
    """Disjoint GT from a random label vector; predictions perturb GT masks or are random blobs; with
    probability ``merge`` a prediction covers parts of two GT instances (where GT order matters)."""
    label = rng.integers(0, num_gt + 1, size=v)
    gt_masks = label[None, :] == np.arange(1, num_gt + 1)[:, None]
    gt_classes = rng.choice(classes, size=num_gt)
    pm, pc = [], []
    for _ in range(num_pred):
        if merge and rng.random() < merge:
            a = rng.integers(num_gt)
            others = [g for g in range(num_gt) if g != a and gt_classes[g] == gt_classes[a]] or [(a + 1) % num_gt]
            b = rng.choice(others)
            m = (gt_masks[a] & (rng.random(v) < rng.uniform(0.3, 1))) | (gt_masks[b] & (rng.random(v) < rng.uniform(0.3, 1)))
            c = gt_classes[a]
        elif rng.random() < 0.7:
            g = rng.integers(num_gt)
            m = gt_masks[g] ^ (rng.random(v) < rng.uniform(0, 0.15))
            c = gt_classes[g] if rng.random() < 0.85 else rng.choice(classes)
        else:
            m = rng.random(v) < rng.uniform(0.02, 0.3)
            c = rng.choice(classes)
        pm.append(m)
        pc.append(c)
    scores = np.round(rng.random(num_pred), 1)  # repeated scores exercise the tie handling
    gb = pb = None
    if boxes:
        lo = rng.uniform(0, 4, size=(num_gt, 3))
        gb = np.concatenate([lo, lo + rng.uniform(0.2, 2, size=(num_gt, 3))], axis=1)
        src = gb[rng.integers(num_gt, size=num_pred)]
        pb = src + rng.normal(0, 0.25, size=src.shape)
        pb[:, 3:] = np.maximum(pb[:, 3:], pb[:, :3] + 0.05)
    void = (label == 0) & (rng.random(v) < 0.6)
    return Instances(pc, np.array(pm), pb, scores), Instances(gt_classes, gt_masks, gb), void


# ---------------------------------------------------------------- average_precision


def test_average_precision_hand_computed_cases():
    assert average_precision([0.7], [True], 1) == 1.0
    assert average_precision([0.9, 0.8], [True, True], 2) == pytest.approx(1.0)
    # FP ranked first, then two TPs: points (2/3, 1), (1/2, 1/2), (0, 0), (1, 0)
    # -> 2/3 * (1 - 1/2)/2 + 1/2 * (1 - 0)/2 + 0 + 1 * (0 - 0)/2 = 5/12
    assert average_precision([0.9, 0.8, 0.7], [False, True, True], 2) == pytest.approx(5 / 12)
    # one TP, one GT missed: points (1, 1/2), (1, 0) -> 1 * 1/4 + 1 * 1/4
    assert average_precision([0.9], [True], 2) == pytest.approx(0.5)
    # a TP and an FP with the same score share one threshold: (1/2, 1), (1, 0) -> 1/2 * 1/2 + 1 * 1/2
    assert average_precision([0.5, 0.5], [True, False], 1) == pytest.approx(0.75)
    assert average_precision([0.9, 0.1], [False, False], 3) == 0.0
    assert average_precision([], [], 3) == 0.0
    assert math.isnan(average_precision([], [], 0))
    assert math.isnan(average_precision([0.4], [False], 0))
    # perfect rankings never exceed 1 (nine TPs summed to 1.0000000000000002 before the clip, and the
    # AP table rejected it)
    perfect = [average_precision(np.linspace(1, 0.1, n), np.ones(n, bool), n) for n in range(1, 60)]
    assert max(perfect) == 1.0 and min(perfect) > 1 - 1e-12


def test_average_precision_matches_slow_reference():
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(0, 12))
        scores = np.round(rng.random(n), 1)
        flags = rng.random(n) < 0.6
        num_gt = int(flags.sum() + rng.integers(0, 3))
        got, want = average_precision(scores, flags, num_gt), slow_average_precision(list(scores), list(flags), num_gt)
        assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want, abs=1e-12)


def test_average_precision_rejects_bad_input():
    with pytest.raises(ValueError, match="num_gt=1"):
        average_precision([0.5, 0.6], [True, True], 1)
    with pytest.raises(ValueError, match="is_tp"):
        average_precision([0.5, 0.6], [True], 2)
    with pytest.raises(ValueError, match="finite"):
        average_precision([np.nan], [True], 1)


# ---------------------------------------------------------------- matching semantics


def test_perfect_predictions_give_ap_one_at_both_thresholds():
    rng = np.random.default_rng(1)
    preds, gts = [], []
    for _ in range(3):
        volume = rng.integers(0, 4, size=(4, 3, 2))
        classes = np.array([3, 4, 3])
        gts.append(Instances.from_label_volume(volume, classes))
        preds.append(Instances.from_label_volume(volume, classes, scores=rng.random(3)))
    table = evaluate_instances(preds, gts, [3, 4])
    np.testing.assert_allclose(table.ap, np.ones((2, 2)))
    np.testing.assert_allclose(table.mean, [1.0, 1.0])
    assert table.num_gt.tolist() == [6, 3] and table.num_pred.tolist() == [6, 3]


def test_false_positive_ranked_first():
    gt = Instances([3, 3], masks_of(12, [0, 1, 2], [3, 4, 5]))
    pred = Instances([3, 3, 3], masks_of(12, [8, 9, 10], [0, 1, 2], [3, 4, 5]), scores=[0.9, 0.8, 0.7])
    table = evaluate_instances([pred], [gt], [3])
    np.testing.assert_allclose(table.ap, [[5 / 12, 5 / 12]])


def test_duplicate_prediction_is_a_false_positive():
    gt = Instances([3, 3], masks_of(10, [0, 1, 2, 3], [5, 6, 7, 8]))
    # two predictions on GT 0 (0.9 and 0.8), one on GT 1 ranked below the duplicate (0.7)
    pred = Instances([3, 3, 3], masks_of(10, [0, 1, 2, 3], [0, 1, 2], [5, 6, 7, 8]), scores=[0.9, 0.8, 0.7])
    # points: (2/3, 1), (1/2, 1/2), (1, 1/2), (1, 0) -> 2/3 * 1/4 + 1/2 * 1/4 + 1/4 + 1/4 = 19/24
    np.testing.assert_allclose(evaluate_instances([pred], [gt], [3]).ap, [[19 / 24, 19 / 24]])
    iou = np.array([[1.0, 0.0], [0.75, 0.0], [0.0, 1.0]])
    assert match_predictions(iou, np.zeros(3), 0.5).tolist() == [1, 0, 1]


def test_class_without_gt_is_nan_and_left_out_of_the_mean():
    gt = Instances([3, 4], masks_of(10, [0, 1, 2], [4, 5, 6]))
    pred = Instances([3, 5, 4], masks_of(10, [0, 1, 2], [7, 8], [0, 1, 2]), scores=[0.9, 0.8, 0.7])
    table = evaluate_instances([pred], [gt], [3, 4, 5])
    assert table.ap[0].tolist() == [1.0, 1.0] and table.ap[1].tolist() == [0.0, 0.0]
    assert np.isnan(table.ap[2]).all() and table.num_pred[2] == 1 and table.num_gt[2] == 0
    np.testing.assert_array_equal(table.mean, [0.5, 0.5])
    d = table.to_dict()
    assert d["ap"][2] == [None, None] and json.loads(json.dumps(d)) == d
    assert "n/a" in table.format()
    assert np.isnan(evaluate_instances([pred], [gt], [5]).mean).all()


def test_gt_without_predictions_gives_zero():
    gt = Instances([3], masks_of(6, [0, 1]))
    pred = Instances([4], masks_of(6, [0, 1]), scores=[0.9])
    table = evaluate_instances([pred], [gt], [3, 4])
    assert table.ap[0].tolist() == [0.0, 0.0] and np.isnan(table.ap[1]).all()


def test_void_and_small_gt_predictions_are_ignored_not_false_positives():
    v = 20
    gt = Instances([3, 3, 4], masks_of(v, range(0, 5), [6], range(14, 18)))
    void = np.zeros(v, dtype=bool)
    void[8:13] = True
    pred = Instances([3, 3, 3, 3], masks_of(v, range(8, 13), [6, 7], range(14, 18), range(0, 5)),
                     scores=[0.9, 0.8, 0.7, 0.6])
    # min_region_size 2: GT 1 (one element) is too small. Pred 0 lies on void, pred 1 is half on the small
    # GT (1/2 > 0.25 ignored at 0.25; 1/2 is not > 0.5, so an FP at 0.5); pred 2 overlaps only a GT of
    # another class: an FP at both thresholds. Pred 3 is the TP.
    table = evaluate_instances([pred], [gt], [3], void=[void], min_region_size=2)
    # 0.25: ranked (FP 0.7, TP 0.6): points (1/2, 1), (0, 0), (1, 0) -> 1/2 * 1/2 + 0 + 0 = 1/4
    # 0.5: ranked (FP 0.8, FP 0.7, TP 0.6): (1/3, 1), (0, 0), (0, 0), (1, 0) -> 1/3 * 1/2 = 1/6
    np.testing.assert_allclose(table.ap, [[1 / 4, 1 / 6]])
    assert table.num_gt.tolist() == [1] and table.num_pred.tolist() == [4]
    # without the void mask pred 0 is an FP too: 0.25: (1/3, 1), (0, 0), (0, 0), (1, 0) -> 1/6
    np.testing.assert_allclose(evaluate_instances([pred], [gt], [3], min_region_size=2).ap[0, 0], 1 / 6)


def test_iou_must_exceed_the_threshold_strictly():
    gt = Instances([3], masks_of(8, [0, 1, 2, 3]), boxes=[[0, 0, 0, 2, 1, 1]])
    pred = Instances([3], masks_of(8, [0, 1]), boxes=[[0, 0, 0, 1, 1, 1]], scores=[0.9])  # IoU exactly 0.5
    for kind in ("mask", "box"):
        table = evaluate_instances([pred], [gt], [3], iou_thresholds=(0.25, 0.5, 0.49), kind=kind)
        assert table.ap.tolist() == [[1.0, 0.0, 1.0]], kind


def test_box_kind_uses_boxes_and_mask_kind_uses_masks():
    # the prediction's box equals the GT box but its mask covers other elements
    gt = Instances([3], masks_of(10, [0, 1, 2]), boxes=[[0, 0, 0, 1, 1, 1]])
    pred = Instances([3], masks_of(10, [5, 6, 7]), boxes=[[0, 0, 0, 1, 1, 1]], scores=[0.5])
    assert evaluate_instances([pred], [gt], [3], kind="box").ap.tolist() == [[1.0, 1.0]]
    assert evaluate_instances([pred], [gt], [3], kind="mask").ap.tolist() == [[0.0, 0.0]]
    with pytest.raises(ValueError, match="kind='box' takes neither"):
        evaluate_instances([pred], [gt], [3], kind="box", min_region_size=5)
    with pytest.raises(ValueError, match="needs boxes"):
        evaluate_instances([pred], [Instances([3], masks_of(10, [0]))], [3], kind="box")
    with pytest.raises(ValueError, match="kind="):
        evaluate_instances([pred], [gt], [3], kind="points")


def test_official_gt_order_at_025_one_prediction_over_two_instances():
    # 8 points, GT A = 0..3 and B = 4..7 of one class. p1 (0.9) covers 0,1,2 and all of B: IoU 3/8 with A,
    # 4/7 with B; p2 (0.5) is B. The script walks the GT: A takes p1 (its first candidate above 0.25),
    # B takes p2 (p1 is taken): two TPs, AP@0.25 = 1. (Confidence order would give p1 to B, its best
    # match, book p2 as a duplicate and miss A: AP 0.5.)
    gt = Instances([3, 3], masks_of(8, range(0, 4), range(4, 8)),
                   boxes=[[0, 0, 0, 1, 1, 1], [1, 0, 0, 2, 1, 1]])
    # the boxes repeat the case: p1 has IoU 0.6 / 2.0 = 0.3 with A and 1 / 1.6 with B, p2 is B
    pred = Instances([3, 3], masks_of(8, [0, 1, 2, 4, 5, 6, 7], range(4, 8)),
                     boxes=[[0.4, 0, 0, 2, 1, 1], [1, 0, 0, 2, 1, 1]], scores=[0.9, 0.5])
    for kind in ("mask", "box"):
        table = evaluate_instances([pred], [gt], [3], iou_thresholds=(0.25, 0.5), kind=kind)
        # at 0.5 only B is matched (p1 with B, then p2 a duplicate FP): TP 0.9, FP 0.5, A missed -> 1/2
        np.testing.assert_allclose(table.ap, [[1.0, 0.5]], err_msg=kind)
        np.testing.assert_allclose(table.ap, official_evaluate([pred], [gt], [3], (0.25, 0.5), kind)[0])
    iou = np.array([[3 / 8, 4 / 7], [0.0, 1.0]])
    m = match_instances(iou, [0.9, 0.5], np.zeros(2), 0.25)
    assert m.taken_by.tolist() == [0, 1] and m.num_missed == 0 and m.is_tp.tolist() == [True, True]
    assert match_predictions(iou, np.zeros(2), 0.25).tolist() == [1, 1]


def test_first_candidate_is_taken_and_the_gt_keeps_the_best_score():
    # GT A = 0..3, B = 4..7. p_all (0.9) covers both (IoU 1/2 each), p_a (0.5) is A.
    gt = Instances([3, 3], masks_of(8, range(0, 4), range(4, 8)))
    p_all, p_a = list(range(8)), list(range(4))
    listed_first = Instances([3, 3], masks_of(8, p_all, p_a), scores=[0.9, 0.5])
    a_first = Instances([3, 3], masks_of(8, p_a, p_all), scores=[0.5, 0.9])
    # p_all listed first: A takes it, scored 0.9, p_a is a duplicate FP (0.5); B finds p_all taken and is
    # missed: entries TP 0.9, FP 0.5, one miss -> (1/2, 1/2), (1, 1/2), (1, 0) -> 1/2
    # p_a listed first: A takes p_a but is scored 0.9 (its best candidate), p_all is booked as a
    # duplicate FP (0.5 = min) yet stays free, and B takes it: TP 0.9, FP 0.5, TP 0.9 -> 1
    for pred, expected in ((listed_first, 0.5), (a_first, 1.0)):
        table = evaluate_instances([pred], [gt], [3], iou_thresholds=(0.25,))
        assert table.ap[0, 0] == pytest.approx(expected)
        assert table.ap[0, 0] == pytest.approx(official_evaluate([pred], [gt], [3], (0.25,))[0][0, 0])
    m = match_instances(np.array([[1.0, 0.0], [0.5, 0.5]]), [0.5, 0.9], np.zeros(2), 0.25)
    assert m.taken_by.tolist() == [0, 1] and m.num_missed == 0
    assert sorted(zip(m.scores.tolist(), m.is_tp.tolist())) == [(0.5, False), (0.9, True), (0.9, True)]


def test_match_instances_validates_its_inputs():
    with pytest.raises(ValueError, match="ignore_fraction"):
        match_instances(np.zeros((2, 1)), [0.1, 0.2], np.zeros(3), 0.5)
    with pytest.raises(ValueError, match="scores must be"):
        match_instances(np.zeros((2, 1)), [0.1], np.zeros(2), 0.5)
    with pytest.raises(ValueError, match="threshold=1.0"):
        match_predictions(np.zeros((2, 1)), np.zeros(2), 1.0)
    empty = match_instances(np.zeros((0, 3)), [], np.zeros(0), 0.5)
    assert empty.num_missed == 3 and empty.scores.size == 0


@pytest.mark.parametrize("merge", [0.0, 0.4])
def test_randomized_against_the_official_loops(merge):
    rng = np.random.default_rng(2)
    two_gt_candidates = 0  # predictions above 0.25 with two same-class GT instances (order matters)
    for trial in range(6):
        scans = [random_scan(rng, boxes=True, merge=merge) for _ in range(3)]
        preds, gts, voids = zip(*scans)
        thresholds = (0.25, 0.5, 0.75)
        for kind, void, min_size in (("mask", list(voids), 3), ("mask", None, 1), ("box", None, 1)):
            table = evaluate_instances(list(preds), list(gts), [3, 4, 5], thresholds, kind=kind, void=void,
                                       min_region_size=min_size)
            ap, n_gt, n_pred = official_evaluate(preds, gts, [3, 4, 5], thresholds, kind, void, min_size)
            np.testing.assert_allclose(table.ap, ap, atol=1e-12, err_msg=f"trial {trial} {kind}")
            assert table.num_gt.tolist() == n_gt and table.num_pred.tolist() == n_pred
        for pred, gt, _ in scans:
            for p in range(len(pred)):
                same = [g for g in range(len(gt)) if gt.classes[g] == pred.classes[p]]
                ious = [slow_iou_sets(set(np.flatnonzero(pred.masks[p])), set(np.flatnonzero(gt.masks[g])))
                        for g in same]
                two_gt_candidates += sum(i > 0.25 for i in ious) >= 2
    assert merge == 0.0 or two_gt_candidates > 0


# ---------------------------------------------------------------- containers and validation


def test_instances_validate_their_fields():
    with pytest.raises(ValueError, match="masks must be a"):
        Instances([3], np.ones((1, 4), dtype=np.int64))
    with pytest.raises(ValueError, match="masks must be a"):
        Instances([3, 4], np.ones((1, 4), dtype=bool))
    with pytest.raises(ValueError, match="classes must be a 1-D integer"):
        Instances([3.5], np.ones((1, 4), dtype=bool))
    with pytest.raises(ValueError, match="scores must have shape"):
        Instances([3], np.ones((1, 4), dtype=bool), scores=[0.1, 0.2])
    with pytest.raises(ValueError, match=r"boxes\[0\]"):
        Instances([3], np.ones((1, 4), dtype=bool), boxes=[[1, 0, 0, 0, 1, 1]])
    empty = Instances([], np.zeros((0, 5), dtype=bool), scores=[])
    assert len(empty) == 0 and empty.num_elements == 5
    inst = Instances.from_label_volume(np.array([[0, 2], [2, 0]]), [4, 7])
    assert inst.classes.tolist() == [4, 7] and inst.masks.tolist() == [[False] * 4, [False, True, True, False]]
    with pytest.raises(ValueError, match="instance_volume holds ids"):
        Instances.from_label_volume(np.array([0, 3]), [4, 7])


def test_evaluate_instances_rejects_bad_arguments():
    gt = Instances([3], masks_of(4, [0]))
    pred = Instances([3], masks_of(4, [0]), scores=[1.0])
    with pytest.raises(ValueError, match="scores is None"):
        evaluate_instances([gt], [gt], [3])
    with pytest.raises(ValueError, match=r"gts\[0\] masks cover 5"):
        evaluate_instances([pred], [Instances([3], masks_of(5, [0]))], [3])
    with pytest.raises(ValueError, match="iou_thresholds"):
        evaluate_instances([pred], [gt], [3], iou_thresholds=(1.0,))
    with pytest.raises(ValueError, match="class_ids"):
        evaluate_instances([pred], [gt], [0, 3])
    with pytest.raises(ValueError, match=r"void\[0\]"):
        evaluate_instances([pred], [gt], [3], void=[np.zeros(3, dtype=bool)])
    with pytest.raises(ValueError, match="min_region_size"):
        evaluate_instances([pred], [gt], [3], min_region_size=0)
    with pytest.raises(ValueError, match="non-empty lists"):
        evaluate_instances([], [], [3])


def test_class_names_and_table_format():
    assert default_class_names([3, 10]) == ("display", "bookshelf")
    assert default_class_names([3, 39, 41]) == ("cabinet", "otherfurniture", "class 41")
    table = APTable([3, 4], ["display", "table"], [0.25, 0.5], [[1.0, 0.5], [0.25, np.nan]], [2, 1], [3, 1])
    np.testing.assert_array_equal(table.mean, [0.625, 0.5])
    text = table.format(title="Table 3.3 style")
    lines = text.splitlines()
    assert lines[0] == "Table 3.3 style"
    assert lines[2].split("|")[1:-1] == [" class   ", " GT ", " pred ", " AP@0.25 ", " AP@0.5 "]
    assert [c.strip() for c in lines[4].split("|")[1:-1]] == ["display", "2", "3", "100.0", "50.0"]
    assert [c.strip() for c in lines[6].split("|")[1:-1]] == ["mean", "3", "4", "62.5", "50.0"]
    with pytest.raises(ValueError, match="ap must have shape"):
        APTable([3], ["display"], [0.5], [[0.5, 0.5]], [1], [1])


# ---------------------------------------------------------------- benchmark files


def write_scans(tmp_path, scans, label_ids=None):
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    for s, (pred, gt, _) in enumerate(scans):
        write_predictions(pred_dir, f"scene{s:04d}_00", pred, label_ids=label_ids)
        write_ground_truth(gt_dir, f"scene{s:04d}_00", ground_truth_ids(gt))
    return pred_dir, gt_dir


def test_round_trip_through_benchmark_files(tmp_path):
    rng = np.random.default_rng(4)
    scans = [random_scan(rng) for _ in range(3)]
    pred_dir, gt_dir = write_scans(tmp_path, scans)
    assert (pred_dir / "predicted_masks" / "scene0001_00_006.txt").is_file()
    preds, gts, voids = [], [], []
    for s, (pred, gt, _) in enumerate(scans):
        back = read_predictions(pred_dir, f"scene{s:04d}_00")
        np.testing.assert_array_equal(back.masks, pred.masks)
        np.testing.assert_array_equal(back.classes, pred.classes)
        np.testing.assert_array_equal(back.scores, pred.scores)
        gt_back, void = read_ground_truth(gt_dir, f"scene{s:04d}_00", [3, 4, 5])
        # read back in ascending id (class * 1000 + row + 1); empty instances have no element to be written on
        order = np.argsort(gt.classes * 1000 + np.arange(len(gt)))
        order = order[gt.masks[order].any(axis=1)]
        np.testing.assert_array_equal(gt_back.masks, gt.masks[order])
        np.testing.assert_array_equal(gt_back.classes, gt.classes[order])
        np.testing.assert_array_equal(void, ~gt.masks.any(axis=0))
        preds.append(pred)
        gts.append(gt)
        voids.append(void)
    for min_size in (1, 3):
        from_files = evaluate_folders(pred_dir, gt_dir, [3, 4, 5], min_region_size=min_size)
        direct = evaluate_instances(preds, gts, [3, 4, 5], void=voids, min_region_size=min_size)
        np.testing.assert_array_equal(from_files.ap, direct.ap)
        assert from_files.num_gt.tolist() == direct.num_gt.tolist()


def test_ground_truth_encoding_and_void(tmp_path):
    gt = Instances([1, 3, 5], masks_of(6, [0], [1, 2], [4]))
    ids = ground_truth_ids(gt)
    assert ids.tolist() == [1001, 3002, 3002, 0, 5003, 0]
    write_ground_truth(tmp_path, "s", ids)
    assert (tmp_path / "s.txt").read_text() == "1001\n3002\n3002\n0\n5003\n0\n"
    inst, void = read_ground_truth(tmp_path, "s", [3, 5])
    assert inst.classes.tolist() == [3, 5] and inst.masks.tolist() == [[0, 1, 1, 0, 0, 0], [0, 0, 0, 0, 1, 0]]
    assert void.tolist() == [True, False, False, True, False, True]  # wall (label 1) and unannotated
    with pytest.raises(ValueError, match="overlap on 1 elements"):
        ground_truth_ids(Instances([3, 3], masks_of(3, [0, 1], [1])))
    with pytest.raises(ValueError, match="classes must be >= 1"):
        ground_truth_ids(Instances([0], masks_of(3, [0])))
    assert ground_truth_ids(Instances([], np.zeros((0, 3), dtype=bool))).tolist() == [0, 0, 0]
    (tmp_path / "bad.txt").write_text("1001\n-3\n")
    with pytest.raises(BenchmarkFileError, match="line 2: id -3"):
        read_ground_truth(tmp_path, "bad", [1])


def test_label_ids_override_what_is_written(tmp_path):
    pred = Instances([3, 4], masks_of(4, [0], [1]), scores=[0.5, 0.25])
    write_predictions(tmp_path, "s", pred, label_ids=np.array([36, 5]))
    assert (tmp_path / "s.txt").read_text().splitlines() == ["predicted_masks/s_000.txt 36 0.5",
                                                             "predicted_masks/s_001.txt 5 0.25"]
    assert (tmp_path / "predicted_masks" / "s_001.txt").read_text() == "0\n1\n0\n0\n"
    with pytest.raises(ValueError, match="label_ids"):
        write_predictions(tmp_path, "s", pred, label_ids=[36])
    with pytest.raises(ValueError, match="scene="):
        write_predictions(tmp_path, "../s", pred)


@pytest.mark.parametrize("line, message", [
    ("predicted_masks/m.txt 3", "expected 3 fields"),
    ("predicted_masks/m.txt 3 0.5 extra", "expected 3 fields"),
    ("predicted_masks/m.txt chair 0.5", "must be numbers"),
    ("predicted_masks/m.txt 3 high", "must be numbers"),
    ("predicted_masks/m.txt 3.5 0.5", "non-negative integer"),
    ("predicted_masks/m.txt 3 nan", "must be finite"),
    ("predicted_masks/missing.txt 3 0.5", "not found"),
    ("predicted_masks/bad.txt 3 0.5", r"bad.txt, line 3: '1.0' is not an integer"),
    ("predicted_masks/short.txt 3 0.5", "has 3 values; expected 4"),
    ("/etc/passwd 3 0.5", "is absolute"),
    ("../outside.txt 3 0.5", "contains '..'"),
    ("predicted_masks/../../outside.txt 3 0.5", "contains '..'"),
    ("link/outside.txt 3 0.5", "outside"),
    ("predicted_masks/m.txt 3 0.5\npredicted_masks/m.txt 4 0.5", r"line 2: mask path .* already used on line 1"),
])
def test_malformed_prediction_files_are_rejected(tmp_path, line, message):
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    (pred_dir / "predicted_masks").mkdir(parents=True)
    (pred_dir / "predicted_masks" / "m.txt").write_text("1\n1\n0\n0\n")
    (pred_dir / "predicted_masks" / "bad.txt").write_text("1\n0\n1.0\n0\n")
    (pred_dir / "predicted_masks" / "short.txt").write_text("1\n0\n0\n")
    (tmp_path / "outside.txt").write_text("1\n1\n0\n0\n")
    (pred_dir / "link").symlink_to(tmp_path)
    (pred_dir / "scene.txt").write_text("predicted_masks/m.txt 3 0.9\n" + line + "\n")
    write_ground_truth(gt_dir, "scene", np.array([3001, 3001, 0, 0]))
    with pytest.raises(BenchmarkFileError, match=message):
        evaluate_folders(pred_dir, gt_dir, [3, 4])


def test_folder_errors(tmp_path):
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    pred_dir.mkdir()
    gt_dir.mkdir()
    with pytest.raises(BenchmarkFileError, match="holds no prediction files"):
        evaluate_folders(pred_dir, gt_dir, [3])
    with pytest.raises(BenchmarkFileError, match="is not a folder"):
        evaluate_folders(tmp_path / "nope", gt_dir, [3])
    write_predictions(pred_dir, "scene", Instances([3], masks_of(4, [0]), scores=[0.5]))
    (pred_dir / "semantic_instance_evaluation.txt").write_text("results of an earlier run\n")
    with pytest.raises(BenchmarkFileError, match="no ground truth file"):
        evaluate_folders(pred_dir, gt_dir, [3])
    write_ground_truth(gt_dir, "scene", np.array([3001, 0, 0, 0]))
    assert evaluate_folders(pred_dir, gt_dir, [3]).ap.tolist() == [[1.0, 1.0]]
    (pred_dir / "empty.txt").write_text("")
    write_ground_truth(gt_dir, "empty", np.array([3001, 0, 0, 0]))
    assert evaluate_folders(pred_dir, gt_dir, [3]).ap.tolist() == [[0.5, 0.5]]


# ---------------------------------------------------------------- CLI


def test_cli_eval_instances(tmp_path, capsys):
    rng = np.random.default_rng(5)
    scans = [random_scan(rng) for _ in range(2)]
    pred_dir, gt_dir = write_scans(tmp_path, scans)
    out = tmp_path / "ap.json"
    assert main(["eval-instances", "--pred", str(pred_dir), "--gt", str(gt_dir), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    expected = evaluate_folders(pred_dir, gt_dir, list(range(3, 11)))
    rows = {line.split("|")[1].strip(): line for line in printed.splitlines() if line.startswith("| ")}
    assert {"display", "table", "bathtub", "bookshelf", "mean"} <= set(rows)
    assert rows["table"].split("|")[4].strip() == f"{100 * expected.ap[1, 0]:.1f}"
    result = json.loads(out.read_text())
    assert result["ap"] == expected.to_dict()["ap"] and result["min_region_size"] == 1

    # scannet18: NYU40 names and the benchmark's 100-vertex minimum (every instance here is smaller)
    assert main(["eval-instances", "--pred", str(pred_dir), "--gt", str(gt_dir), "--classes", "scannet18",
                 "--json", str(out)]) == 0
    assert "| cabinet" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["min_region_size"] == 100 and all(v is None for v in result["mean"])
    assert main(["eval-instances", "--pred", str(pred_dir), "--gt", str(gt_dir), "--classes", "scannet18",
                 "--min-region-size", "1", "--json", str(out)]) == 0
    assert "| bed" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["min_region_size"] == 1 and result["mean"][0] == expected.mean[0]

    assert main(["eval-instances", "--pred", str(tmp_path / "nope"), "--gt", str(gt_dir)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: pred_dir=") and err.count("\n") == 1
    assert main(["eval-instances", "--pred", str(pred_dir), "--gt", str(gt_dir), "--min-region-size", "0"]) == 2
    assert "min_region_size=0" in capsys.readouterr().err
