"""Semantic segmentation metrics: confusion matrix, per-class IoU and mean IoU.

The 2D pre-training of the colour encoder (Section 3.5.1) is a semantic segmentation task; it is
measured, as on the ScanNet and NYUv2 benchmarks, by the intersection over union of each class,
``IoU_c = TP_c / (TP_c + FP_c + FN_c)``, counted over all pixels (or voxels) of a split at once, and
their mean over the classes (mIoU). Pixels whose ground truth is the ignore label (void, id 0) do not
count at all: a prediction there is neither right nor wrong.

All functions accept numpy arrays or torch tensors (on any device) of integer labels.
"""

from __future__ import annotations

import numpy as np

from ..validation import check_int

__all__ = ["confusion_matrix", "semantic_iou", "mean_iou", "pixel_accuracy"]


def _labels(name: str, values):
    """Flat int64 labels (numpy, or torch on the input's device) and the input's shape."""
    if hasattr(values, "detach"):  # torch tensor
        import torch

        values = values.detach()
        if values.is_floating_point() or values.is_complex() or values.dtype == torch.bool:
            raise ValueError(f"{name} must hold integer labels, got dtype {values.dtype}")
        return values.reshape(-1).long(), tuple(values.shape)
    arr = np.asarray(values)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{name} must hold integer labels, got dtype {arr.dtype}")
    return arr.reshape(-1).astype(np.int64), arr.shape


def confusion_matrix(pred, gt, num_classes: int, ignore_index: int | None = 0) -> np.ndarray:
    """Counts of (true class, predicted class) pairs over all elements.

    Args:
        pred: predicted ids, any shape, integers in [0, num_classes) (numpy or torch).
        gt: true ids, the same shape, integers in [0, num_classes).
        num_classes: C.
        ignore_index: elements whose ``gt`` equals it are left out (default 0, void); None keeps all.
    Returns:
        (C, C) int64 numpy array ``conf``; ``conf[i, j]`` = elements of true class i predicted as j
        (rows are the ground truth).
    """
    num_classes = check_int("num_classes", num_classes, 1)
    (p, p_shape), (g, g_shape) = _labels("pred", pred), _labels("gt", gt)
    if p_shape != g_shape:
        raise ValueError(f"pred and gt must have the same shape, got {p_shape} and {g_shape}")
    if type(p) is not type(g):  # one numpy, one torch: count on the CPU in numpy
        p, g = (v if isinstance(v, np.ndarray) else v.cpu().numpy() for v in (p, g))
    if ignore_index is not None:
        keep = g != ignore_index
        p, g = p[keep], g[keep]
    for name, v in (("pred", p), ("gt", g)):
        if len(v) and (int(v.min()) < 0 or int(v.max()) >= num_classes):
            raise ValueError(f"{name} holds ids in [{int(v.min())}, {int(v.max())}], expected [0, {num_classes})")
    flat = g * num_classes + p
    if isinstance(flat, np.ndarray):
        counts = np.bincount(flat, minlength=num_classes * num_classes)
    else:
        import torch

        counts = torch.bincount(flat, minlength=num_classes * num_classes).cpu().numpy()
    return counts.astype(np.int64).reshape(num_classes, num_classes)


def _conf(conf) -> np.ndarray:
    conf = np.asarray(conf.cpu() if hasattr(conf, "cpu") else conf)
    if conf.ndim != 2 or conf.shape[0] != conf.shape[1] or conf.dtype.kind not in "iu" or (conf < 0).any():
        raise ValueError(f"conf must be a square (C, C) matrix of non-negative integer counts, got shape "
                         f"{conf.shape} and dtype {conf.dtype}")
    return conf.astype(np.int64)


def semantic_iou(conf) -> np.ndarray:
    """Per-class IoU = TP / (TP + FP + FN) from a confusion matrix (rows ground truth).

    Args:
        conf: (C, C) non-negative integer counts, as :func:`confusion_matrix` returns.
    Returns:
        (C,) float64; NaN for a class that occurs neither in the ground truth nor in the predictions.
    """
    conf = _conf(conf)
    tp = np.diag(conf).astype(np.float64)
    union = conf.sum(0) + conf.sum(1) - np.diag(conf)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / np.maximum(union, 1), np.nan)


def pixel_accuracy(conf) -> float:
    """Share of counted elements whose prediction is right, ``trace(conf) / conf.sum()`` (NaN if empty)."""
    conf = _conf(conf)
    total = conf.sum()
    return float(np.trace(conf) / total) if total else float("nan")


def mean_iou(pred, gt, num_classes: int, ignore_index: int | None = 0, class_ids=None) -> float:
    """Mean IoU over classes (the mIoU of the segmentation benchmarks).

    Args:
        pred, gt, num_classes, ignore_index: as :func:`confusion_matrix`.
        class_ids: the classes to average over; default every class except ``ignore_index``.
    Returns:
        the mean of :func:`semantic_iou` over ``class_ids``, skipping NaN classes (absent from both
        prediction and ground truth); NaN when all of them are absent.
    """
    iou = semantic_iou(confusion_matrix(pred, gt, num_classes, ignore_index))
    if class_ids is None:
        class_ids = [c for c in range(num_classes) if c != ignore_index]
    ids = np.asarray(list(class_ids), dtype=np.int64)
    if ids.size == 0 or ids.min() < 0 or ids.max() >= num_classes:
        raise ValueError(f"class_ids={ids.tolist()} must be a non-empty list of ids in [0, {num_classes})")
    chosen = iou[ids]
    return float(np.nanmean(chosen)) if np.isfinite(chosen).any() else float("nan")
