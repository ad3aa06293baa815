"""Instance segmentation and detection AP with the ScanNet benchmark's semantics (Section 2.3.2.2,
Eqs. 2.1-2.3; the metric of Tables 3.1-3.5, 3.10, 3.11 and 4.1-4.4: mAP@0.25 and mAP@0.5).

This module reproduces ScanNet's official ``BenchmarkScripts/3d_evaluation/evaluate_semantic_instance.py``
(a port of the Cityscapes evaluation; the version after the void fix of 2018-11-27, ScanNet issue #23).
What is measured, per class and per IoU threshold, pooled over all scans:

1. Size filter (``kind="mask"`` only): GT instances and predictions with fewer than ``min_region_size``
   elements are not evaluated (the benchmark uses 100 mesh vertices; 1 is the default here, for voxels).
   A skipped prediction is not counted at all; a skipped GT instance still matters for rule 3.
2. Matching walks the scan's GT instances of the class in their order (``Instances`` rows; rows read
   from a benchmark GT file come in ascending id, as the script walks them). Each GT instance looks at
   the predictions of its class in their order (``Instances`` rows = the lines of the prediction file)
   and skips those already *taken* by an earlier GT instance. Among the rest, those with IoU (Eq. 2.1)
   *strictly* above the threshold are its candidates:

   - no candidate: the GT instance is missed (a false negative, FN);
   - otherwise the *first* candidate is taken by this GT instance, which becomes one true positive (TP)
     scored with the *highest* confidence among its candidates; every other candidate adds one false
     positive (FP) with its own confidence (the script keeps the higher score of each pair and books
     the lower one as an FP). Only the first candidate is taken: the others stay free, so a prediction
     booked here as a duplicate FP can still be taken by a later GT instance (and counted again).

   The first free candidate is taken even when a later GT instance fits it better, so at thresholds
   below 0.5, where one prediction can exceed the threshold with two GT instances, the order decides
   (e.g. a prediction covering most of two GT instances goes to the one listed first). At 0.5 and above
   a mask exceeds the threshold with at most one of several disjoint GT masks, so the order only
   chooses which duplicate is "taken", never the AP (overlapping GT boxes have no such guarantee).
3. A prediction whose IoU exceeds the threshold with no same-class GT instance (evaluated or too small)
   is an FP, unless it is *ignored*: (its elements in ``void`` + its elements in same-class GT instances
   that are too small) / its size > threshold drops it from the list. ``void`` marks elements whose GT
   label is not an evaluated class (unannotated, wall, floor, other classes). Overlap with a GT instance
   of *another* class is not ignored: such a prediction is an FP. A prediction above the threshold with
   a too-small GT instance only is dropped as well (its ignored share is then above the threshold too).
4. AP integrates the pooled precision/recall curve exactly as the script does
   (:func:`average_precision`: no precision envelope). A class with GT but no counted prediction has
   AP 0; a class without GT has AP NaN and is left out of the mean.

The benchmark's headline "AP" averages the thresholds 0.50, 0.55, ..., 0.90 (0.95 excluded, as the
script's ``np.arange(0.5, 0.95, 0.05)``): pass those as ``iou_thresholds`` and average ``APTable.mean``.

Where this module knowingly differs from the script: the script orders the predictions of a scan by
iterating a dict keyed by mask path, which Python 2 (the script's language) does in hash order and
Python 3 ports in file order; the file order is used here, so a Python-2 run can differ at thresholds
below 0.5 in the rare case that the order matters (rule 2). The script fails with an error when a class
has GT and predictions but every prediction is ignored or skipped; this module gives AP 0 there.

``kind="box"`` evaluates axis-aligned boxes (IoU from :func:`priors3d.geometry.boxes.box_iou`, no +1)
with the same matching and integration and without the element-based parts (void, region sizes), as
3D-SIS's detection numbers (Tables 3.4, 3.5).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..classes import CLASSES

__all__ = [
    "Instances",
    "APTable",
    "average_precision",
    "InstanceMatches",
    "match_instances",
    "match_predictions",
    "evaluate_instances",
    "mask_iou",
    "default_class_names",
    "SCANNET_BENCHMARK_CLASS_IDS",
    "SCANNET_BENCHMARK_CLASS_NAMES",
    "SCANNET_MIN_REGION_SIZE",
]

#: The 18 NYU40 label ids of the ScanNet 3D semantic instance benchmark (no wall, floor or "other").
SCANNET_BENCHMARK_CLASS_IDS: tuple[int, ...] = (3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
#: Their names, in the same order (the columns of Table 3.3).
SCANNET_BENCHMARK_CLASS_NAMES: tuple[str, ...] = (
    "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "picture", "counter",
    "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink", "bathtub", "otherfurniture",
)
#: The benchmark's minimum instance size, in mesh vertices.
SCANNET_MIN_REGION_SIZE = 100

_PRIORS3D_NAMES = {c.id: c.name for c in CLASSES}
_SCANNET_NAMES = dict(zip(SCANNET_BENCHMARK_CLASS_IDS, SCANNET_BENCHMARK_CLASS_NAMES))
# Counts of 0/1 products are exact in float32 up to 2**24 elements; larger scans use float64.
_FLOAT32_EXACT = 2**24


def _as_int_array(value, name: str, ndim: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != ndim or not (np.issubdtype(arr.dtype, np.integer) or (arr.size == 0 and arr.dtype == np.float64)):
        raise ValueError(f"{name} must be a {ndim}-D integer array, got shape {arr.shape} dtype {arr.dtype}")
    return arr.astype(np.int64)


def _as_float_array(value, name: str, shape: tuple) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        raise ValueError(f"{name} must have shape {tuple('*' if s is None else s for s in shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr[~np.isfinite(arr)][:3].tolist()}")
    return arr


@dataclass
class Instances:
    """The instances of one scan, ground truth or predicted.

    Attributes:
        classes: (K,) int64 semantic ids (our ids 3..10, or NYU40 ids for ScanNet files).
        masks: (K, V) bool, one row per instance over the scan's V elements (voxels or mesh vertices,
            flattened in one fixed order shared by the GT and the predictions of the scan).
        boxes: (K, 6) float64 axis-aligned boxes (xmin, ymin, zmin, xmax, ymax, zmax), or None.
            Any unit, as long as GT and predictions share it (needed for ``kind="box"``).
        scores: (K,) float64 confidences, or None (required for predictions).
    """

    classes: np.ndarray
    masks: np.ndarray
    boxes: np.ndarray | None = None
    scores: np.ndarray | None = None

    def __post_init__(self):
        self.classes = _as_int_array(self.classes, "classes", 1)
        if np.any(self.classes < 0):
            raise ValueError(f"classes must be >= 0, got {self.classes[self.classes < 0][:3].tolist()}")
        masks = np.asarray(self.masks)
        if masks.ndim != 2 or masks.dtype != np.bool_ or len(masks) != len(self.classes):
            raise ValueError(f"masks must be a (K, V) = ({len(self.classes)}, V) bool array, got shape {masks.shape} "
                             f"dtype {masks.dtype} (binarise with masks != 0)")
        self.masks = masks
        if self.boxes is not None:
            self.boxes = _as_float_array(self.boxes, "boxes", (len(self.classes), 6))
            if np.any(self.boxes[:, 3:] < self.boxes[:, :3]):
                bad = int(np.flatnonzero(np.any(self.boxes[:, 3:] < self.boxes[:, :3], axis=1))[0])
                raise ValueError(f"boxes[{bad}] = {self.boxes[bad].tolist()} has a max below its min; expected "
                                 "(xmin, ymin, zmin, xmax, ymax, zmax)")
        if self.scores is not None:
            self.scores = _as_float_array(self.scores, "scores", (len(self.classes),))

    def __len__(self) -> int:
        return len(self.classes)

    @property
    def num_elements(self) -> int:
        """V, the number of elements the masks cover."""
        return self.masks.shape[1]

    @property
    def sizes(self) -> np.ndarray:
        """(K,) int64 number of elements in each mask."""
        return self.masks.sum(axis=1, dtype=np.int64)

    @classmethod
    def from_label_volume(cls, instance_volume, classes, boxes=None, scores=None) -> "Instances":
        """Instances from a label volume whose voxels hold instance ids 1..K (0 = no instance).

        Args:
            instance_volume: integer array of any shape, e.g. (X, Y, Z) (``Scan.instance``); flattened in
                C order into the V elements.
            classes: (K,) semantic id of instance id k + 1 in row k (``Scan.instance_classes``).
            boxes, scores: optional (K, 6) and (K,), row k for id k + 1.
        Returns:
            Instances with K rows in id order; an id that no voxel carries gets an empty mask.
        """
        ids = _as_int_array(np.asarray(instance_volume).reshape(-1), "instance_volume", 1)
        classes = _as_int_array(classes, "classes", 1)
        if ids.size and (ids.min() < 0 or ids.max() > len(classes)):
            raise ValueError(f"instance_volume holds ids {ids.min()}..{ids.max()}; expected 0..{len(classes)} "
                             f"(0 = none, 1..K for the K = {len(classes)} classes given)")
        masks = ids[None, :] == np.arange(1, len(classes) + 1)[:, None]
        return cls(classes, masks, boxes, scores)


def default_class_names(class_ids: Sequence[int]) -> tuple[str, ...]:
    """Display names for ``class_ids``: priors3d's names (:mod:`priors3d.classes`) when every id is one of
    ours (0..10); otherwise the ScanNet benchmark's NYU40 names for its 18 ids (our ids 3..10 and NYU40
    3..10 collide, so the choice is made for the whole set) and ``"class <id>"`` for any other id."""
    ids = [int(c) for c in class_ids]
    if all(c in _PRIORS3D_NAMES for c in ids):
        return tuple(_PRIORS3D_NAMES[c] for c in ids)
    return tuple(_SCANNET_NAMES.get(c, f"class {c}") for c in ids)


@dataclass
class APTable:
    """Per-class average precision at several IoU thresholds (the layout of Tables 3.3 / 3.5, transposed).

    Attributes:
        class_ids: (C,) evaluated class ids; class_names: their names.
        thresholds: (T,) IoU thresholds.
        ap: (C, T) float64 AP in [0, 1]; NaN where the class has no GT.
        num_gt: (C,) int64 evaluated GT instances; num_pred: (C,) int64 evaluated predictions (after the
            size filter, before the ignore rule), both pooled over scans.
        kind: "mask" or "box"; min_region_size: the size filter used.
        mean: (T,) float64 mean over the classes with GT (NaN if none), computed from ``ap``.
    """

    class_ids: tuple[int, ...]
    class_names: tuple[str, ...]
    thresholds: tuple[float, ...]
    ap: np.ndarray
    num_gt: np.ndarray
    num_pred: np.ndarray
    kind: str = "mask"
    min_region_size: int = 1
    mean: np.ndarray = field(init=False)

    def __post_init__(self):
        self.class_ids = tuple(int(c) for c in self.class_ids)
        self.class_names = tuple(str(n) for n in self.class_names)
        self.thresholds = tuple(float(t) for t in self.thresholds)
        C, T = len(self.class_ids), len(self.thresholds)
        if len(self.class_names) != C:
            raise ValueError(f"class_names has {len(self.class_names)} entries; expected {C} (one per class id)")
        self.ap = _as_ap_array(self.ap, (C, T))
        self.num_gt = _as_int_array(self.num_gt, "num_gt", 1)
        self.num_pred = _as_int_array(self.num_pred, "num_pred", 1)
        if len(self.num_gt) != C or len(self.num_pred) != C:
            raise ValueError(f"num_gt and num_pred must have {C} entries, got {len(self.num_gt)} and {len(self.num_pred)}")
        has_gt = ~np.isnan(self.ap)
        counts = has_gt.sum(axis=0)
        sums = np.where(has_gt, self.ap, 0.0).sum(axis=0)
        self.mean = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)

    def to_dict(self) -> dict:
        """JSON-able dict with the same fields (NaN written as None)."""
        def clean(values):
            return [None if math.isnan(v) else float(v) for v in values]

        return {
            "class_ids": list(self.class_ids),
            "class_names": list(self.class_names),
            "thresholds": list(self.thresholds),
            "ap": [clean(row) for row in self.ap],
            "num_gt": self.num_gt.tolist(),
            "num_pred": self.num_pred.tolist(),
            "mean": clean(self.mean),
            "kind": self.kind,
            "min_region_size": self.min_region_size,
        }

    def format(self, title: str | None = None) -> str:
        """A markdown table: one row per class (GT count, prediction count, AP in percent at each
        threshold, "n/a" for classes without GT), then the mean row (with the total counts)."""
        def pct(v):
            return "n/a" if math.isnan(v) else f"{100 * v:.1f}"

        head = ["class", "GT", "pred"] + [f"AP@{t:g}" for t in self.thresholds]
        rows = [[name, str(g), str(p)] + [pct(v) for v in row]
                for name, g, p, row in zip(self.class_names, self.num_gt, self.num_pred, self.ap)]
        rows.append(["mean", str(int(self.num_gt.sum())), str(int(self.num_pred.sum()))] + [pct(v) for v in self.mean])
        widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]

        def line(cells):
            padded = [c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))]
            return "| " + " | ".join(padded) + " |"

        rule = "|" + "|".join("-" * (w + 1) + ("-" if i == 0 else ":") for i, w in enumerate(widths)) + "|"
        lines = [line(head), rule] + [line(r) for r in rows]
        if title:
            lines = [title, ""] + lines
        lines += ["", f"AP in %, {self.kind} IoU, min region size {self.min_region_size}; mean over classes with GT."]
        return "\n".join(lines)


def _as_ap_array(value, shape) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"ap must have shape {shape} (classes, thresholds), got {arr.shape}")
    finite = arr[~np.isnan(arr)]
    if np.any((finite < 0) | (finite > 1)):
        raise ValueError(f"ap values must lie in [0, 1] or be NaN, got {finite[(finite < 0) | (finite > 1)][:3].tolist()}")
    return arr


def average_precision(scores, is_tp, num_gt: int) -> float:
    """AP of one class from its pooled ranked detections, integrated as the ScanNet/Cityscapes script
    does (Section 2.3.2.2, Eqs. 2.2 and 2.3).

    The unique scores are the thresholds; at threshold t, precision p = TP / (TP + FP) and recall
    r = TP / num_gt over the detections with score >= t. Ordering these points from high to low recall and
    appending an artificial point (p = 1, r = 0), AP = sum_i p_i (r_{i-1} - r_{i+1}) / 2 with
    r_{-1} = r_0 and r beyond the last point = 0. There is no precision envelope.

    Args:
        scores: (N,) float confidences of the evaluated detections (TPs and FPs; ignored ones left out).
        is_tp: (N,) bool, True for a true positive.
        num_gt: number of GT instances (matched + missed), >= the number of TPs.
    Returns:
        AP in [0, 1]; 0.0 when there are GT but no detections; NaN when num_gt == 0.
    """
    scores = np.asarray(scores, dtype=np.float64)
    is_tp = np.asarray(is_tp)
    if scores.ndim != 1 or is_tp.shape != scores.shape or (is_tp.size and is_tp.dtype != np.bool_):
        raise ValueError(f"scores and is_tp must be (N,) float and (N,) bool, got shapes {scores.shape} and "
                         f"{is_tp.shape} (dtype {is_tp.dtype})")
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite")
    is_tp = is_tp.astype(bool)
    num_tp = int(is_tp.sum())
    if int(num_gt) != num_gt or num_gt < num_tp:
        raise ValueError(f"num_gt={num_gt} must be an integer >= the number of true positives ({num_tp})")
    if num_gt == 0:
        return float("nan")
    if scores.size == 0:
        return 0.0
    order = np.argsort(scores, kind="stable")
    sorted_scores, sorted_tp = scores[order], is_tp[order]
    _, first = np.unique(sorted_scores, return_index=True)  # ascending thresholds -> falling recall
    tp_below = np.concatenate([[0], np.cumsum(sorted_tp)])[first]
    tp = num_tp - tp_below
    precision = np.append(tp / (scores.size - first), 1.0)
    recall = np.append(tp / num_gt, 0.0)
    padded = np.concatenate([recall[:1], recall, [0.0]])
    # The weights sum to at most 1 and precision is at most 1, but in floating point the sum can land an
    # ulp above 1 (nine true positives give 1.0000000000000002), so it is clipped.
    return float(min(precision @ ((padded[:-2] - padded[2:]) / 2), 1.0))


@dataclass(frozen=True)
class InstanceMatches:
    """The outcome of matching one class in one scan at one threshold (:func:`match_instances`).

    Attributes:
        scores: (N,) float64 confidences of the counted entries: one per matched GT instance (the highest
            confidence among its candidates) and one per false positive.
        is_tp: (N,) bool, True for the matched GT instances' entries.
        num_missed: GT instances without a match (false negatives).
        taken_by: (P,) int64 per prediction: the GT column that took it, or -1.
        status: (P,) int8 per prediction: 1 taken by a GT instance, -1 ignored (not counted), 0 otherwise
            (counted as a false positive, once or more).
    """

    scores: np.ndarray
    is_tp: np.ndarray
    num_missed: int
    taken_by: np.ndarray
    status: np.ndarray


def _check_match_inputs(iou, ignore_fraction, threshold):
    iou = np.asarray(iou, dtype=np.float64)
    ignore_fraction = np.asarray(ignore_fraction, dtype=np.float64)
    if iou.ndim != 2 or ignore_fraction.shape != (iou.shape[0],):
        raise ValueError(f"iou must be (P, G) and ignore_fraction (P,), got {iou.shape} and {ignore_fraction.shape}")
    if not (np.all(np.isfinite(iou)) and np.all(np.isfinite(ignore_fraction))):
        raise ValueError("iou and ignore_fraction must be finite")
    if not (isinstance(threshold, (int, float, np.floating, np.integer)) and 0.0 <= float(threshold) < 1.0):
        raise ValueError(f"threshold={threshold!r} must be a number in [0, 1)")
    return iou, ignore_fraction, float(threshold)


def match_instances(iou, scores, ignore_fraction, threshold: float) -> InstanceMatches:
    """Match one class in one scan as the ScanNet benchmark script does (rules 2 and 3 of the module
    docstring): GT instance by GT instance, each takes the first free prediction above the threshold.

    Args:
        iou: (P, G) float IoU between the class's predictions, in file order (not sorted), and its
            evaluated GT instances, in GT order.
        scores: (P,) float confidences of the predictions.
        ignore_fraction: (P,) float, (void overlap + overlap with too-small same-class GT) / size; all
            zeros for boxes.
        threshold: IoU threshold in [0, 1); a match needs IoU > threshold.
    Returns:
        :class:`InstanceMatches`: the (score, TP/FP) entries to pool for :func:`average_precision`, the
        number of missed GT instances and a per-prediction view.
    """
    iou, ignore_fraction, threshold = _check_match_inputs(iou, ignore_fraction, threshold)
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape != (iou.shape[0],) or not np.all(np.isfinite(scores)):
        raise ValueError(f"scores must be ({iou.shape[0]},) finite floats (one per iou row), got shape {scores.shape}")
    num_pred, num_gt = iou.shape
    above = iou > threshold
    taken_by = np.full(num_pred, -1, dtype=np.int64)
    tp_scores, fp_scores, missed = [], [], 0
    for g in range(num_gt):
        candidates = np.flatnonzero(above[:, g] & (taken_by < 0))
        if candidates.size == 0:
            missed += 1
            continue
        taken_by[candidates[0]] = g
        cand_scores = scores[candidates]
        best = int(np.argmax(cand_scores))
        tp_scores.append(cand_scores[best])
        fp_scores.extend(np.delete(cand_scores, best).tolist())
    # Predictions above the threshold with an evaluated GT instance were handled above; the others are
    # FPs unless their ignored share exceeds the threshold.
    unmatched = ~above.any(axis=1)
    ignored = unmatched & (ignore_fraction > threshold)
    false_pos = unmatched & ~ignored
    fp_scores.extend(scores[false_pos].tolist())
    status = np.zeros(num_pred, dtype=np.int8)
    status[ignored] = -1
    status[taken_by >= 0] = 1
    entries = np.array(tp_scores + fp_scores, dtype=np.float64)
    is_tp = np.arange(len(entries)) < len(tp_scores)
    return InstanceMatches(entries, is_tp, missed, taken_by, status)


def match_predictions(iou, ignore_fraction, threshold: float) -> np.ndarray:
    """Per-prediction outcome of :func:`match_instances` (the official GT-order matching).

    Args:
        iou: (P, G) float IoU between the class's predictions, in file order, and its evaluated GT
            instances, in GT order.
        ignore_fraction: (P,) float, (void overlap + overlap with too-small same-class GT) / size.
        threshold: IoU threshold in [0, 1); a match needs IoU > threshold.
    Returns:
        (P,) int8: 1 taken by a GT instance, 0 counted as a false positive, -1 ignored. This view does not
        carry everything AP needs (a matched GT instance is scored with its best candidate's confidence,
        and a duplicate can be counted as an FP and then be taken); use :func:`match_instances` for that.
    """
    iou, ignore_fraction, threshold = _check_match_inputs(iou, ignore_fraction, threshold)
    return match_instances(iou, np.zeros(iou.shape[0]), ignore_fraction, threshold).status


def _scan_overlaps(pred: Instances, gt: Instances, kind: str, void):
    """IoU (P, G), intersections (P, G), sizes (P,), (G,) and void overlap (P,) of one scan."""
    if kind == "box":
        import torch

        from ..geometry.boxes import box_iou

        iou = box_iou(torch.as_tensor(pred.boxes), torch.as_tensor(gt.boxes)).numpy().astype(np.float64)
        zeros_p = np.zeros(len(pred))
        return iou, np.zeros(iou.shape), zeros_p, np.zeros(len(gt)), zeros_p
    dtype = np.float32 if pred.num_elements <= _FLOAT32_EXACT else np.float64
    pm, gm = pred.masks.astype(dtype), gt.masks.astype(dtype)
    inter = (pm @ gm.T).astype(np.float64)
    psize, gsize = pred.sizes.astype(np.float64), gt.sizes.astype(np.float64)
    union = psize[:, None] + gsize[None, :] - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    void_inter = np.zeros(len(pred)) if void is None else (pm @ void.astype(dtype)).astype(np.float64)
    return iou, inter, psize, gsize, void_inter


def mask_iou(pred: Instances, gt: Instances) -> np.ndarray:
    """(P, G) float64 mask IoU (Eq. 2.1) of every prediction with every GT instance of one scan, as the
    evaluation matches them (0 where both masks are empty)."""
    return _scan_overlaps(pred, gt, "mask", None)[0]


def _check_void(void, preds, gts):
    if void is None:
        return [None] * len(gts)
    if len(void) != len(gts):
        raise ValueError(f"void has {len(void)} entries; expected one (V,) bool array per scan ({len(gts)})")
    out = []
    for i, (v, gt) in enumerate(zip(void, gts)):
        v = np.asarray(v)
        if v.shape != (gt.num_elements,) or v.dtype != np.bool_:
            raise ValueError(f"void[{i}] must be a ({gt.num_elements},) bool array, got shape {v.shape} dtype {v.dtype}")
        out.append(v)
    return out


def evaluate_instances(preds: list[Instances], gts: list[Instances], class_ids: Sequence[int],
                       iou_thresholds: Sequence[float] = (0.25, 0.5), kind: str = "mask",
                       void: list[np.ndarray] | None = None, min_region_size: int = 1,
                       class_names: Sequence[str] | None = None) -> APTable:
    """Per-class AP of predicted instances against GT with ScanNet benchmark semantics (module docstring).

    Args:
        preds: one :class:`Instances` per scan, with ``scores`` (and ``boxes`` for ``kind="box"``); rows in
            the prediction file's order, which the matching follows (module docstring, rule 2).
        gts: one :class:`Instances` per scan, same order and element count as ``preds``; rows in GT
            order (ascending benchmark id, as :func:`~priors3d.eval.benchmark_files.read_ground_truth`
            returns them).
        class_ids: the evaluated semantic ids (>= 1); instances of other classes are not evaluated.
        iou_thresholds: thresholds in [0, 1); a match needs IoU strictly above the threshold.
        kind: "mask" (IoU of element sets, Eq. 2.1) or "box" (IoU of the axis-aligned boxes).
        void: optional per-scan (V,) bool, True where the GT label is not an evaluated class (the
            script's void mask, used by the ignore rule); None: no element is void. ``kind="mask"`` only.
        min_region_size: GT and predictions with fewer elements are skipped (``kind="mask"`` only; the
            ScanNet benchmark uses :data:`SCANNET_MIN_REGION_SIZE` vertices).
        class_names: display names; default :func:`default_class_names`.
    Returns:
        :class:`APTable` with (C, T) AP, NaN for classes without GT.
    """
    if kind not in ("mask", "box"):
        raise ValueError(f"kind={kind!r}; expected 'mask' or 'box'")
    if not isinstance(preds, Sequence) or not isinstance(gts, Sequence) or len(preds) != len(gts) or not gts:
        raise ValueError(f"preds and gts must be non-empty lists of equal length (one Instances per scan), got "
                         f"{type(preds).__name__} and {type(gts).__name__}")
    class_ids = tuple(int(c) for c in class_ids)
    if not class_ids or len(set(class_ids)) != len(class_ids) or min(class_ids) < 1:
        raise ValueError(f"class_ids={list(class_ids)} must be distinct ids >= 1 (0 is void)")
    thresholds = tuple(float(t) for t in iou_thresholds)
    if not thresholds or any(not 0.0 <= t < 1.0 for t in thresholds):
        raise ValueError(f"iou_thresholds={list(thresholds)} must be a non-empty list of values in [0, 1)")
    if int(min_region_size) != min_region_size or min_region_size < 1:
        raise ValueError(f"min_region_size={min_region_size} must be an integer >= 1")
    if kind == "box" and (void is not None or min_region_size != 1):
        raise ValueError("void and min_region_size count mask elements; kind='box' takes neither "
                         f"(got void={'given' if void is not None else None}, min_region_size={min_region_size})")
    for i, (p, g) in enumerate(zip(preds, gts)):
        if not isinstance(p, Instances) or not isinstance(g, Instances):
            raise ValueError(f"preds[{i}] and gts[{i}] must be Instances, got {type(p).__name__} and {type(g).__name__}")
        if p.scores is None:
            raise ValueError(f"preds[{i}].scores is None; predictions need confidence scores")
        if kind == "box" and (p.boxes is None or g.boxes is None):
            raise ValueError(f"kind='box' needs boxes, but preds[{i}].boxes or gts[{i}].boxes is None")
        if kind == "mask" and p.num_elements != g.num_elements:
            raise ValueError(f"preds[{i}] masks cover {p.num_elements} elements but gts[{i}] masks cover "
                             f"{g.num_elements}; both must use the scan's elements")
    voids = _check_void(void, preds, gts)
    names = default_class_names(class_ids) if class_names is None else tuple(class_names)

    C, T = len(class_ids), len(thresholds)
    scores = [[[] for _ in range(T)] for _ in range(C)]
    is_tp = [[[] for _ in range(T)] for _ in range(C)]
    num_gt = np.zeros(C, dtype=np.int64)
    num_pred = np.zeros(C, dtype=np.int64)
    for pred, gt, v in zip(preds, gts, voids):
        iou, inter, psize, gsize, void_inter = _scan_overlaps(pred, gt, kind, v)
        big_pred = psize >= min_region_size if kind == "mask" else np.ones(len(pred), dtype=bool)
        big_gt = gsize >= min_region_size if kind == "mask" else np.ones(len(gt), dtype=bool)
        for ci, c in enumerate(class_ids):
            gt_c = gt.classes == c
            valid_gt = np.flatnonzero(gt_c & big_gt)  # GT order: rows as given
            small_gt = gt_c & ~big_gt
            p_idx = np.flatnonzero((pred.classes == c) & big_pred)  # file order: rows as given, not sorted
            num_gt[ci] += len(valid_gt)
            num_pred[ci] += len(p_idx)
            ignored = void_inter[p_idx] + inter[np.ix_(p_idx, np.flatnonzero(small_gt))].sum(axis=1)
            ignore_fraction = np.divide(ignored, psize[p_idx], out=np.zeros(len(p_idx)), where=psize[p_idx] > 0)
            sub_iou = iou[np.ix_(p_idx, valid_gt)]
            for ti, th in enumerate(thresholds):
                m = match_instances(sub_iou, pred.scores[p_idx], ignore_fraction, th)
                scores[ci][ti].append(m.scores)
                is_tp[ci][ti].append(m.is_tp)
    ap = np.array([[average_precision(np.concatenate(scores[ci][ti]), np.concatenate(is_tp[ci][ti]), int(num_gt[ci]))
                    for ti in range(T)] for ci in range(C)])
    return APTable(class_ids, names, thresholds, ap, num_gt, num_pred, kind=kind, min_region_size=int(min_region_size))
