"""IoU association (thresholds -> labels) and balanced sampling (Sections 3.5.3 and 3.6).

:class:`Matcher` turns an IoU matrix between ground-truth boxes and candidates (anchors, proposals) into
per-candidate labels (1 positive, 0 negative, -1 ignored); :func:`sample_labels` draws a balanced
mini-batch from them. The RPN (:class:`~priors3d.nn.rpn.RegionProposalNetwork`), the classifier's RoI
sampler (:func:`~priors3d.nn.roi.sample_proposals`) and the mask RoIs of 3D-SIS all use both.
"""

from __future__ import annotations

import torch

__all__ = ["POSITIVE", "NEGATIVE", "IGNORE", "Matcher", "sample_labels", "random_subset"]

POSITIVE, NEGATIVE, IGNORE = 1, 0, -1


class Matcher:
    """Label each column of an IoU matrix by its best IoU, in intervals cut at ``thresholds``.

    ``thresholds`` t_1 <= ... <= t_n cut [0, 1] into n + 1 intervals [-inf, t_1), [t_1, t_2), ...,
    [t_n, inf), and ``labels`` (n + 1 values, each 1 positive, 0 negative or -1 ignored) names them. An
    IoU equal to a threshold falls into the interval above it. The one piece behind every IoU -> label
    step of the detectors:

    - 3D-RPN anchors (Section 3.5.3): ``Matcher([0.15, 0.35], [NEGATIVE, IGNORE, POSITIVE])``, negative
      below 0.15 and positive from 0.35 (the dissertation writes "IoU > 0.35"; the reference code
      compares with >=);
    - classifier RoIs (Section 3.6): ``Matcher([lo, hi, fg], [IGNORE, NEGATIVE, IGNORE, POSITIVE])``,
      background in [lo, hi) and foreground from ``fg``;
    - mask RoIs: ``Matcher([0.5], [IGNORE, POSITIVE])``.

    Args:
        thresholds: non-decreasing IoU values in [0, 1].
        labels: len(thresholds) + 1 values from {POSITIVE, NEGATIVE, IGNORE}.
        allow_low_quality: also make positive, for each ground-truth box, the column(s) with its highest
            IoU (the Faster R-CNN rule, commented out in the 3D-SIS code), so that every box with some
            overlap gets at least one positive. Off by default, as in 3D-SIS.
    """

    def __init__(self, thresholds, labels, allow_low_quality: bool = False):
        thresholds = [float(t) for t in thresholds]
        labels = [int(v) for v in labels]
        if any(not 0.0 <= t <= 1.0 for t in thresholds) or thresholds != sorted(thresholds):
            raise ValueError(f"thresholds={thresholds!r} must be non-decreasing IoU values in [0, 1]")
        if len(labels) != len(thresholds) + 1 or any(v not in (POSITIVE, NEGATIVE, IGNORE) for v in labels):
            raise ValueError(f"labels={labels!r} must hold len(thresholds) + 1 = {len(thresholds) + 1} values from "
                             f"{{{POSITIVE} positive, {NEGATIVE} negative, {IGNORE} ignored}}")
        self.thresholds, self.labels = thresholds, labels
        self.allow_low_quality = bool(allow_low_quality)

    def __call__(self, iou: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Match columns (anchors, proposals) to rows (ground-truth boxes).

        Args:
            iou: (G, N) IoU of G ground-truth boxes with N candidates.

        Returns:
            matched_gt: (N,) int64, the index of each column's highest-IoU ground-truth box (the first
                on ties); all -1 when G == 0.
            labels: (N,) int8, the label of the interval of the column's best IoU; G == 0 counts as IoU 0.
        """
        best_iou, matched_gt = self.best(iou)
        labels = self.label(best_iou)
        num_gt, num_candidates = iou.shape
        if self.allow_low_quality and num_gt > 0 and num_candidates > 0:
            per_gt_best = iou.max(dim=1, keepdim=True).values
            is_best = (iou == per_gt_best) & (per_gt_best > 0)
            labels[is_best.any(dim=0)] = POSITIVE
        return matched_gt, labels

    @staticmethod
    def best(iou: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(G, N) IoU -> (best IoU (N,), index of that ground-truth box (N,) int64); G == 0 gives IoU 0, index -1."""
        if not isinstance(iou, torch.Tensor) or iou.ndim != 2:
            raise ValueError(f"iou must be a (G, N) tensor, got {getattr(iou, 'shape', type(iou).__name__)}")
        if iou.shape[0] == 0:
            return iou.new_zeros(iou.shape[1]), torch.full((iou.shape[1],), -1, dtype=torch.long, device=iou.device)
        return iou.max(dim=0)

    def label(self, best_iou: torch.Tensor) -> torch.Tensor:
        """(N,) best IoUs -> (N,) int8 labels of their intervals."""
        bounds = torch.tensor(self.thresholds, dtype=best_iou.dtype, device=best_iou.device)
        interval = torch.bucketize(best_iou, bounds, right=True)
        return torch.tensor(self.labels, dtype=torch.int8, device=best_iou.device)[interval]

    def __repr__(self) -> str:
        return (f"Matcher(thresholds={self.thresholds}, labels={self.labels}, "
                f"allow_low_quality={self.allow_low_quality})")


def random_subset(
    candidates: torch.Tensor, count: int, generator: torch.Generator | None, replace: bool = False
) -> torch.Tensor:
    """``count`` entries of the 1-D tensor ``candidates``, drawn uniformly (without replacement unless
    ``replace``) with ``generator`` (a CPU generator; None uses torch's global one). Result on the
    candidates' device."""
    n = candidates.numel()
    if count < 0 or (not replace and count > n) or (replace and count > 0 and n == 0):
        raise ValueError(f"cannot draw count={count} from {n} candidates (replace={replace})")
    if replace:
        picks = torch.randint(n, (count,), generator=generator)
    else:
        picks = torch.randperm(n, generator=generator)[:count]
    return candidates[picks.to(candidates.device)]


def sample_labels(
    labels: torch.Tensor,
    batch_size: int,
    positive_fraction: float,
    generator: torch.Generator | None = None,
    matched_gt: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Balanced sample of labelled anchors (Section 3.6: 64 anchors per scan, at most half positive).

    Args:
        labels: (N,) int8 from :class:`Matcher` (1 positive, 0 negative, -1 ignored).
        batch_size: anchors to draw in total.
        positive_fraction: at most ``int(batch_size * positive_fraction)`` of them positive;
            negatives fill the rest (fewer when too few exist).
        generator: CPU ``torch.Generator`` for reproducible draws; None uses torch's global RNG.
        matched_gt: (N,) int64 ground-truth index of each anchor (:class:`Matcher`'s first output), or
            None. Given, the positives are drawn with probability inversely proportional to the number
            of positive anchors of their box, so that every box gets about the same share: a table
            has about 200 positive anchors and a trash bin 13, and a uniform draw trains the RPN mostly
            on large objects. None draws the positives uniformly, as 3D-SIS does.

    Returns:
        (pos_idx, neg_idx): int64 indices into ``labels``, draws without replacement (negatives uniform).
    """
    if not isinstance(labels, torch.Tensor) or labels.ndim != 1:
        raise ValueError(f"labels must be a 1-D tensor, got {getattr(labels, 'shape', type(labels).__name__)}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r} must be a positive integer")
    if not 0.0 <= positive_fraction <= 1.0:
        raise ValueError(f"positive_fraction={positive_fraction!r} must lie in [0, 1]")
    if matched_gt is not None and (not isinstance(matched_gt, torch.Tensor) or matched_gt.shape != labels.shape):
        raise ValueError(f"matched_gt must be a tensor of the labels' shape {tuple(labels.shape)}, "
                         f"got {getattr(matched_gt, 'shape', type(matched_gt).__name__)}")
    positives = torch.nonzero(labels == POSITIVE).flatten()
    negatives = torch.nonzero(labels == NEGATIVE).flatten()
    num_pos = min(positives.numel(), int(batch_size * positive_fraction))
    num_neg = min(negatives.numel(), int(batch_size) - num_pos)
    if matched_gt is None or num_pos == 0:
        pos = random_subset(positives, num_pos, generator)
    else:
        box_of = matched_gt[positives]
        if bool((box_of < 0).any()):
            raise ValueError("matched_gt must give a ground-truth index >= 0 for every positive anchor")
        weights = 1.0 / torch.bincount(box_of).double()[box_of]
        picks = torch.multinomial(weights.cpu(), num_pos, replacement=False, generator=generator)
        pos = positives[picks.to(positives.device)]
    return pos, random_subset(negatives, num_neg, generator)
