"""The contrastive objective of Contrastive Scene Contexts (Section 5.3): scene-context partitions and the
PointInfoNCE loss (Eqs. 5.1-5.4).

Two views of a scan give N matched point pairs (i, j): ``query[i]`` is the feature of point i in view 1 and
``key[i]`` that of its match in view 2. PointInfoNCE makes each query pick its own key among the keys of
the other sampled pairs. Scene contexts restrict those negatives: around each anchor (a view-1 point) the
space is cut into P partitions by the relative angle and distance of the other points (Eqs. 5.1, 5.2), one
loss is computed per partition with only that partition's keys as negatives (Eq. 5.3), and the P losses
are averaged. P = 1 is PointContrast.

Two partition schemes (:func:`scene_context_partitions`):

- ``"angular"``, the dissertation's (Fig. 5.2): P = 1, 2 or 4 uniform bins of the azimuth of k around i
  in the horizontal plane (our world is z up), and P = 8 the 4 azimuth bins times two distance rings
  split at ``radius``.
- ``"released"``, the fast variant the public pre-training scripts run (their ``fast_partition``): always
  4 partitions, {near: inner < d <= outer, far: d > outer} x {above: dz > 0, below: dz < 0}; points with
  d <= inner or dz = 0 are no anchor's negatives. The scripts use inner = 2 and outer = 20 voxels.

The public scripts' full partition (azimuth times an angle in the y-z plane times rings) is not built: the
released checkpoints were trained with it, the released scripts run the fast one, and the dissertation's
figure shows the angular one.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..validation import check_int, check_positive

__all__ = ["SCHEMES", "scene_context_partitions", "point_info_nce", "num_partitions"]

#: Partition schemes of :func:`scene_context_partitions`.
SCHEMES = ("angular", "released")

#: The released scripts' radii of the fast 4-partition scheme, in voxels.
RELEASED_RADII = (2.0, 20.0)


def num_partitions(scheme: str, partitions: int = 8) -> int:
    """How many partitions ``scheme`` makes: ``partitions`` (1, 2, 4 or 8) for "angular", 4 for "released"."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme={scheme!r}; expected one of {SCHEMES}")
    if scheme == "released":
        return 4
    if partitions not in (1, 2, 4, 8):
        raise ValueError(f"partitions={partitions!r}; the angular scheme makes 1, 2, 4 or 8 (Fig. 5.2)")
    return int(partitions)


def scene_context_partitions(xyz: torch.Tensor, scheme: str = "angular", partitions: int = 8,
                             radius: float = 20.0, inner: float = RELEASED_RADII[0],
                             outer: float = RELEASED_RADII[1]) -> torch.Tensor:
    """Partition of every point k relative to every anchor i (Eqs. 5.1, 5.2, Fig. 5.2).

    Args:
        xyz: (N, 3) float point coordinates (z up), in the units of the radii (voxels, as the public code).
        scheme: "angular" (the dissertation's) or "released" (the public scripts' fast one); see the module.
        partitions: P of the angular scheme: 1, 2 or 4 azimuth bins, or 8 (4 bins x 2 rings split at ``radius``).
        inner, outer: radii of the released scheme.
    Returns:
        (N, N) int64 partition of k (column) around anchor i (row), in [0, P), or -1 where k is no negative of
        i: k = i, and in the released scheme d <= inner or dz = 0.
    """
    if xyz.ndim != 2 or xyz.shape[1] != 3 or not xyz.is_floating_point():
        raise ValueError(f"xyz must be an (N, 3) float tensor, got {tuple(xyz.shape)} {xyz.dtype}")
    p = num_partitions(scheme, partitions)
    # N x N work in int8 where it can be (ids are at most 8): the float -> int8 cast truncates as .long()
    # would, so the result is the same bit for bit, in about half the time of an int64 pass.
    dx, dy, dz = (xyz[None, :, a] - xyz[:, None, a] for a in range(3))  # (N, N) each: x_k - x_i
    if scheme == "angular":
        check_positive("radius", radius)
        bins = 4 if p == 8 else p
        if bins == 1:
            part = torch.zeros(dx.shape, dtype=torch.int8, device=xyz.device)
        else:
            azimuth = torch.remainder(torch.atan2(dy, dx), 2 * math.pi)  # Eq. 5.2, in [0, 2 pi)
            part = (azimuth * (bins / (2 * math.pi))).to(torch.int8).clamp_(max=bins - 1)
        if p == 8:
            part += (_distance(dx, dy, dz) >= radius).to(torch.int8) * bins
    else:
        check_positive("inner", inner)
        check_positive("outer", outer)
        if not inner < outer:
            raise ValueError(f"inner={inner} must be below outer={outer}")
        distance = _distance(dx, dy, dz)
        part = (distance > outer).to(torch.int8) * 2 + (dz < 0).to(torch.int8)
        part.masked_fill_((distance <= inner) | (dz == 0), -1)
    return part.long().fill_diagonal_(-1)


def _distance(dx: torch.Tensor, dy: torch.Tensor, dz: torch.Tensor) -> torch.Tensor:
    """Eq. 5.1, sqrt(dx^2 + dy^2 + dz^2), summed in that order with one scratch tensor (no fused
    multiply-add, so it equals the plain expression bit for bit); overwrites ``dx``."""
    scratch = torch.mul(dy, dy)
    dx.mul_(dx).add_(scratch)
    return dx.add_(torch.mul(dz, dz, out=scratch)).sqrt_()


def point_info_nce(query: torch.Tensor, key: torch.Tensor, temperature: float = 0.4,
                   partitions: torch.Tensor | None = None, partition_count: int = 1) -> torch.Tensor:
    """PointInfoNCE (Eq. 5.4) of N matched pairs, averaged over ``partition_count`` partitions (Section 5.3).

    Loss of partition p: the mean over anchors i of ``-log softmax_k(query_i . key_k / temperature)[i]``,
    the softmax over the positive k = i and the keys k with ``partitions[i, k] == p``. An anchor with no
    negative in p adds 0 (its positive alone). The result is the mean of the P partition losses,
    as the public code (Eq. 5.4 sums over pairs; the mean only rescales).

    Args:
        query: (N, C) view-1 features; key: (N, C) view-2 features of their matches (row i matches row i).
        temperature: tau (the released scripts: 0.4; the dissertation's configs: 0.07).
        partitions: (N, N) int64 from :func:`scene_context_partitions`, or None: every other key is a
            negative (PointContrast, P = 1).
        partition_count: P, the number of partitions (the loss divides by it even where one is empty).
    Returns:
        a scalar tensor.
    """
    if query.ndim != 2 or query.shape != key.shape:
        raise ValueError(f"query and key must both be (N, C), got {tuple(query.shape)} and {tuple(key.shape)}")
    temperature = check_positive("temperature", temperature)
    n = len(query)
    logits = query @ key.T / temperature
    target = torch.arange(n, device=query.device)
    if partitions is None:
        return F.cross_entropy(logits, target)
    check_int("partition_count", partition_count, 1)
    if partitions.shape != (n, n):
        raise ValueError(f"partitions must be ({n}, {n}), got {tuple(partitions.shape)}")
    if n and int(partitions.max()) >= partition_count:
        raise ValueError(f"partitions holds id {int(partitions.max())}, but partition_count={partition_count}: "
                         f"expected ids -1 .. {partition_count - 1} (pass the count of the scheme that made them)")
    # All P softmaxes in one pass over the N x N scores: each anchor's exponentials (shifted by its row's
    # largest score, for stability) are summed per partition with one scatter, and every partition's
    # denominator gets the positive's term; -1 entries (and the diagonal) go to a discarded extra bin.
    shift = logits.detach().amax(dim=1, keepdim=True)
    scaled = torch.exp(logits - shift)
    bins = torch.where(partitions >= 0, partitions, partition_count).fill_diagonal_(partition_count)
    sums = scaled.new_zeros((n, partition_count + 1)).scatter_add_(1, bins, scaled)[:, :partition_count]
    positive = logits.diagonal()[:, None]
    denominators = sums + torch.exp(positive - shift)
    return (torch.log(denominators) + shift - positive).mean()
