"""Sparse 3D convolution written with plain torch operations (the backbone of Contrastive Scene Contexts,
Chapter 5), differentiable through autograd, on the CPU or any torch device.

A scan at 2-5 cm occupies a few per cent of its bounding grid, so the networks of Chapter 5 store and
convolve only the occupied voxels. The pieces, each usable on its own:

- :class:`SparseTensor`: integer voxel coordinates ``(N, 4)`` = (batch, x, y, z) and features ``(N, C)``.
- :func:`voxelize`: points to a sparse tensor (features averaged per voxel) and the map back to points;
  :func:`voxel_mode`: per-point ids (labels, instances) to the most frequent id of each voxel.
- :func:`coordinate_keys` and :class:`CoordinateIndex`: each coordinate's row found in a dense table over
  the bounding box, or, for a box too large for one, by binary search in the sorted packed keys (the role a
  hash table plays in MinkowskiEngine and spconv).
- Kernel maps: for each kernel offset, the pairs (input row, output row) it connects.
- Convolutions as *gather -> matmul -> scatter* per kernel offset: :class:`SubmanifoldConv3d` (the output
  sites are the input sites), :class:`SparseConv3d` (stride 2: a 2 x 2 x 2 cell becomes one coarse site)
  and :class:`SparseConvTranspose3d` (back onto the finer sites of a skip connection).
- :class:`SparseBatchNorm`, :class:`SparseReLU` (on the features) and :func:`global_pool` (per scan).

On its active set each layer equals the dense ``torch.nn.functional`` operation on the volume that is zero
at every empty voxel (tested in float64, forward and backward): ``conv3d`` with ``padding = k // 2`` for the
submanifold convolution, ``conv3d`` with kernel 2 and stride 2, and ``conv_transpose3d`` with kernel 2 and
stride 2. Within one kernel offset every output row receives at most one input row, so the scatter
(``index_add_``) never adds two values into one place: results do not depend on the number of threads.

Weights are stored as ``(K, C_in, C_out)``, one matrix per kernel offset, offsets ordered as the dense
kernel's indices (x slowest, z fastest); ``dense_weight()`` gives the dense layer's weight.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import torch
from torch import nn

from ..validation import check_int, check_positive

__all__ = ["SparseTensor", "CoordinateIndex", "coordinate_keys", "voxelize", "voxel_mode", "kernel_offsets",
           "SubmanifoldConv3d", "SparseConv3d", "SparseConvTranspose3d", "SparseBatchNorm", "SparseReLU",
           "global_pool", "AXIS_BITS", "DENSE_TABLE_CELLS", "TABLE_MARGIN"]

#: Bits per spatial axis in a packed coordinate key: coordinates in [-2^17, 2^17) voxels (2.6 km at 2 cm);
#: the batch index takes the remaining bits below the sign (up to 511 scans per batch).
AXIS_BITS = 18
_HALF = 1 << (AXIS_BITS - 1)
_MAX_BATCH = (1 << (63 - 3 * AXIS_BITS)) - 1


def coordinate_keys(coords: torch.Tensor) -> torch.Tensor:
    """(N,) int64 key per (N, 4) int64 coordinate (batch, x, y, z): ``batch``, then each axis shifted by
    2^17 into 18 bits. Distinct coordinates have distinct keys, and keys sort by batch first.
    Raises ValueError for coordinates outside [-2^17, 2^17) or a batch index outside [0, 511]."""
    if coords.ndim != 2 or coords.shape[1] != 4 or coords.dtype != torch.int64:
        raise ValueError(f"coords must be an (N, 4) int64 tensor (batch, x, y, z), got {tuple(coords.shape)} "
                         f"{coords.dtype}")
    if len(coords):
        xyz, batch = coords[:, 1:], coords[:, 0]
        if int(xyz.min()) < -_HALF or int(xyz.max()) >= _HALF:
            raise ValueError(f"coords span [{int(xyz.min())}, {int(xyz.max())}] voxels; expected [-{_HALF}, {_HALF})")
        if int(batch.min()) < 0 or int(batch.max()) > _MAX_BATCH:
            raise ValueError(f"batch indices span [{int(batch.min())}, {int(batch.max())}]; expected [0, {_MAX_BATCH}]")
    key = coords[:, 0]
    for axis in range(1, 4):
        key = (key << AXIS_BITS) | (coords[:, axis] + _HALF)
    return key


#: Largest bounding box (cells) that :class:`CoordinateIndex` covers with a dense table (int64: 128 MB).
DENSE_TABLE_CELLS = 1 << 24
#: Empty cells the dense table keeps around the box on each spatial side, so that the neighbours of every
#: site within this many voxels per axis are one read each (:meth:`CoordinateIndex.neighbours`).
TABLE_MARGIN = 2


class CoordinateIndex:
    """Row lookup in one set of unique coordinates.

    When the coordinates' bounding box (batch included, widened by :data:`TABLE_MARGIN` voxels on each
    spatial side) holds at most :data:`DENSE_TABLE_CELLS` cells, a dense table over it holds each cell's row
    (-1 for an empty cell) and a query is one read; otherwise the packed keys (:func:`coordinate_keys`) are
    sorted once and a query is a binary search.

    Args:
        coords: (N, 4) int64 unique coordinates.
    """

    def __init__(self, coords: torch.Tensor):
        keys = coordinate_keys(coords)  # validates the coordinates
        self.coords = coords
        self.table = None
        if len(coords):
            margin = torch.tensor([0, TABLE_MARGIN, TABLE_MARGIN, TABLE_MARGIN], device=coords.device)
            self.lower = coords.min(0).values - margin
            self.extent = coords.max(0).values + margin - self.lower + 1
            if int(torch.prod(self.extent.double())) <= DENSE_TABLE_CELLS:
                self.cells = self._cells(coords)
                self.table = torch.full((int(torch.prod(self.extent)),), -1, dtype=torch.int64, device=coords.device)
                self.table[self.cells] = torch.arange(len(coords), device=coords.device)
                if int((self.table >= 0).sum()) != len(coords):
                    raise ValueError("coords must be unique (one row per voxel); merge duplicates first, e.g. with "
                                     "voxelize")
                return
        self.sorted_keys, self.order = torch.sort(keys)
        if len(keys) > 1 and bool((self.sorted_keys[1:] == self.sorted_keys[:-1]).any()):
            raise ValueError("coords must be unique (one row per voxel); merge duplicates first, e.g. with voxelize")

    def _cells(self, coords: torch.Tensor) -> torch.Tensor:
        """Row-major cell number of (M, 4) coordinates inside the table's box (others are clamped into it)."""
        e = self.extent
        local = torch.minimum((coords - self.lower).clamp(min=0), e - 1)
        return ((local[:, 0] * e[1] + local[:, 1]) * e[2] + local[:, 2]) * e[3] + local[:, 3]

    def lookup(self, queries: torch.Tensor) -> torch.Tensor:
        """(M,) int64 row of each (M, 4) query coordinate, -1 where it is not in the set."""
        if self.table is not None:
            local = queries - self.lower
            inside = ((local >= 0) & (local < self.extent)).all(dim=1)
            return torch.where(inside, self.table[self._cells(queries)], -1)
        keys = coordinate_keys(queries)
        if len(self.sorted_keys) == 0:
            return torch.full_like(keys, -1)
        at = torch.searchsorted(self.sorted_keys, keys).clamp(max=len(self.sorted_keys) - 1)
        return torch.where(self.sorted_keys[at] == keys, self.order[at], torch.full_like(keys, -1))

    def neighbours(self, offsets: torch.Tensor) -> torch.Tensor:
        """(K, N) row of each indexed site moved by each of the (K, 3) spatial offsets, -1 where empty: with the
        dense table and offsets within :data:`TABLE_MARGIN`, one addition of a cell offset and one read."""
        if self.table is not None and (len(offsets) == 0 or int(offsets.abs().max()) <= TABLE_MARGIN):
            e = self.extent
            step = (offsets[:, 0] * e[2] + offsets[:, 1]) * e[3] + offsets[:, 2]
            return self.table[self.cells[None, :] + step[:, None]]
        pad = offsets.new_zeros((len(offsets), 1))
        moves = torch.cat([pad, offsets], dim=1)
        return torch.stack([self.lookup(self.coords + move) for move in moves]) if len(offsets) else \
            torch.zeros((0, len(self.coords)), dtype=torch.int64, device=self.coords.device)


@dataclass(eq=False)
class SparseTensor:
    """Features on occupied voxels. N sites, C channels.

    Attributes:
        coords: (N, 4) int64 unique (batch, x, y, z); x, y, z in units of this tensor's voxels.
        feats: (N, C) floating point features, row i at ``coords[i]``.
        stride: size of one of these voxels in input voxels (1; 2 after one stride-2 convolution, ...).
        cache: the coordinate index and kernel maps of these coordinates, shared by every tensor on them
            (:meth:`with_feats`), so the layers that follow each other on one set build their maps once.
    """

    coords: torch.Tensor
    feats: torch.Tensor
    stride: int = 1
    cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        if self.feats.ndim != 2 or len(self.feats) != len(self.coords):
            raise ValueError(f"feats must be (N, C) with N = {len(self.coords)} rows of coords, "
                             f"got {tuple(self.feats.shape)}")
        if self.coords.device != self.feats.device:
            raise ValueError(f"coords on {self.coords.device} and feats on {self.feats.device}: use one device")

    def with_feats(self, feats: torch.Tensor) -> "SparseTensor":
        """A tensor on the same coordinates (and cache) with other (N, C') features."""
        return SparseTensor(self.coords, feats, self.stride, self.cache)

    def to(self, device) -> "SparseTensor":
        """The tensor on ``device`` (itself when already there; the cache is rebuilt on the new device)."""
        if self.coords.device == torch.device(device):
            return self
        return SparseTensor(self.coords.to(device), self.feats.to(device), self.stride)

    @property
    def index(self) -> CoordinateIndex:
        if "index" not in self.cache:
            self.cache["index"] = CoordinateIndex(self.coords)
        return self.cache["index"]

    @property
    def batch_size(self) -> int:
        return int(self.coords[:, 0].max()) + 1 if len(self.coords) else 0

    def dense(self, shape: tuple[int, int, int], batch_size: int | None = None) -> torch.Tensor:
        """(B, C, X, Y, Z) volume with the features at their voxels and 0 elsewhere (coords must lie inside
        ``shape``); for checks and pictures, not for the networks."""
        b = self.batch_size if batch_size is None else int(batch_size)
        xyz = self.coords[:, 1:]
        if len(xyz) and (int(xyz.min()) < 0 or any(int(xyz[:, a].max()) >= shape[a] for a in range(3))):
            raise ValueError(f"coords span {xyz.min(0).values.tolist()}..{xyz.max(0).values.tolist()}, "
                             f"outside shape={tuple(shape)}")
        volume = self.feats.new_zeros((b,) + tuple(shape) + (self.feats.shape[1],))
        volume = volume.index_put((self.coords[:, 0], xyz[:, 0], xyz[:, 1], xyz[:, 2]), self.feats)
        return volume.permute(0, 4, 1, 2, 3)


def voxelize(points: torch.Tensor, voxel_size: float, feats: torch.Tensor | None = None,
             batch: torch.Tensor | None = None) -> tuple[SparseTensor, torch.Tensor]:
    """Points to a sparse tensor: voxel ``floor(p / voxel_size)`` of the world frame, the mean of the
    features of the points inside each voxel.

    Args:
        points: (P, 3) float coordinates in metres. voxel_size: metres.
        feats: (P, C) float features (default: a single channel of ones, occupancy).
        batch: (P,) int64 scan index of each point (default: all 0).
    Returns:
        the :class:`SparseTensor` (rows sorted by coordinate key) and ``inverse`` (P,) int64, the row of each
        point's voxel: ``tensor.feats[inverse]`` carries voxel features back to the points.
    """
    voxel_size = check_positive("voxel_size", voxel_size, "metres")
    if points.ndim != 2 or points.shape[1] != 3 or not points.is_floating_point():
        raise ValueError(f"points must be a (P, 3) float tensor, got {tuple(points.shape)} {points.dtype}")
    if feats is None:
        feats = points.new_ones((len(points), 1))
    if feats.ndim != 2 or len(feats) != len(points):
        raise ValueError(f"feats must be (P, C) with P = {len(points)}, got {tuple(feats.shape)}")
    if batch is None:
        batch = torch.zeros(len(points), dtype=torch.int64, device=points.device)
    if batch.shape != (len(points),):
        raise ValueError(f"batch must be ({len(points)},) scan indices, got {tuple(batch.shape)}")
    coords = torch.cat([batch.long()[:, None], torch.floor(points / voxel_size).long()], dim=1)
    keys, inverse = torch.unique(coordinate_keys(coords), return_inverse=True)
    first = torch.full((len(keys),), len(points), dtype=torch.int64, device=points.device)
    first = first.scatter_reduce(0, inverse, torch.arange(len(points), device=points.device), reduce="amin")
    counts = torch.bincount(inverse, minlength=len(keys)).to(feats.dtype)
    means = feats.new_zeros((len(keys), feats.shape[1])).index_add(0, inverse, feats) / counts[:, None]
    return SparseTensor(coords[first], means), inverse


def voxel_mode(inverse: torch.Tensor, point_ids, num_voxels: int) -> torch.Tensor:
    """(V,) int64 most frequent of the points' non-negative ``point_ids`` (P,) (numpy or torch) in each voxel;
    ``inverse``: (P,) voxel row of each point (:func:`voxelize`). Ties go to the smaller id; a voxel without
    points gets 0."""
    ids = torch.as_tensor(point_ids, dtype=torch.int64, device=inverse.device)
    if ids.shape != inverse.shape:
        raise ValueError(f"point_ids must be ({len(inverse)},) like inverse, got {tuple(ids.shape)}")
    counts = torch.zeros(num_voxels, int(ids.max()) + 1 if len(ids) else 1, dtype=torch.int64, device=inverse.device)
    counts.index_put_((inverse, ids), torch.ones(len(inverse), dtype=torch.int64, device=inverse.device),
                      accumulate=True)
    return counts.argmax(1)


def kernel_offsets(kernel: int, centred: bool = True) -> torch.Tensor:
    """(kernel^3, 3) int64 offsets in the order of a dense kernel's indices (x slowest): ``-r .. r`` per axis
    for an odd centred kernel (r = kernel // 2), ``0 .. kernel - 1`` otherwise."""
    start = -(kernel // 2) if centred else 0
    return torch.tensor(list(itertools.product(range(start, start + kernel), repeat=3)), dtype=torch.int64)


def _init_weight(weight: torch.Tensor) -> None:
    """The initialisation of ``nn.Conv3d`` (Kaiming uniform with a = sqrt(5): bound 1 / sqrt(fan_in))."""
    fan_in = weight.shape[0] * weight.shape[1]
    nn.init.uniform_(weight, -1.0 / math.sqrt(fan_in), 1.0 / math.sqrt(fan_in))


def _convolve(feats: torch.Tensor, weight: torch.Tensor, pairs: list, rows_out: int) -> torch.Tensor:
    """Sum over kernel offsets k of ``feats[in_k] @ weight[k]`` scattered to rows ``out_k``:
    feats (N_in, C_in), weight (K, C_in, C_out), pairs K (in_k, out_k) int64 row pairs, or None for an
    offset that maps every row onto itself (the centre of a submanifold kernel) -> (rows_out, C_out)."""
    out = feats.new_zeros((rows_out, weight.shape[2]))
    for k, pair in enumerate(pairs):
        if pair is None:
            out = out + feats @ weight[k]
        elif len(pair[0]):
            out.index_add_(0, pair[1], torch.index_select(feats, 0, pair[0]) @ weight[k])
    return out


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel: int, bias: bool):
        super().__init__()
        self.in_channels = check_int("in_channels", in_channels, 1)
        self.out_channels = check_int("out_channels", out_channels, 1)
        self.kernel = kernel
        self.weight = nn.Parameter(torch.empty(kernel ** 3, self.in_channels, self.out_channels))
        _init_weight(self.weight)
        self.bias = nn.Parameter(torch.zeros(self.out_channels)) if bias else None

    def _check(self, x: SparseTensor) -> None:
        if x.feats.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__} expects {self.in_channels} input channels, got {x.feats.shape[1]}")

    def _finish(self, out: torch.Tensor) -> torch.Tensor:
        return out if self.bias is None else out + self.bias

    def dense_weight(self) -> torch.Tensor:
        """The weight as ``torch.nn.functional.conv3d``'s (C_out, C_in, k, k, k)."""
        k = self.kernel
        return self.weight.reshape(k, k, k, self.in_channels, self.out_channels).permute(4, 3, 0, 1, 2)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel={self.kernel}, bias={self.bias is not None}"


class SubmanifoldConv3d(_SparseConvBase):
    """Submanifold sparse convolution: outputs on exactly the input sites, each the sum over the occupied
    sites of its ``kernel``^3 neighbourhood (odd kernel; 'same' padding). The sites never dilate, so a
    thin surface stays thin through the network.

    forward: SparseTensor (N, C_in) -> SparseTensor (N, C_out) on the same coordinates.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: int = 3, bias: bool = False):
        check_int("kernel", kernel, 1)
        if kernel % 2 == 0:
            raise ValueError(f"kernel={kernel} must be odd: a submanifold convolution is centred on each site")
        super().__init__(in_channels, out_channels, kernel, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        key = ("submanifold", self.kernel)
        if key not in x.cache:
            # Offset -d connects the same sites as +d the other way round: look up half of the offsets, mirror
            # the rest (offset k's mirror is K - 1 - k in kernel_offsets' order); the centre maps rows to rows.
            offsets = kernel_offsets(self.kernel).to(x.coords.device)
            count = len(offsets)
            pairs = [None] * count
            found = x.index.neighbours(offsets[:count // 2])
            for k in range(count // 2):
                hit = torch.nonzero(found[k] >= 0).squeeze(1)
                pairs[k] = (found[k].index_select(0, hit), hit)
                pairs[count - 1 - k] = (hit, pairs[k][0])
            x.cache[key] = pairs
        return x.with_feats(self._finish(_convolve(x.feats, self.weight, x.cache[key], len(x.coords))))


def _coarse_coords(coords: torch.Tensor) -> torch.Tensor:
    """(N, 4) coordinates one level coarser: x, y, z floor-divided by 2, batch kept (rows not unique)."""
    return torch.cat([coords[:, :1], torch.div(coords[:, 1:], 2, rounding_mode="floor")], dim=1)


class SparseConv3d(_SparseConvBase):
    """Strided sparse convolution, kernel 2 and stride 2: every 2 x 2 x 2 cell that holds an occupied site
    becomes one coarse site, the sum over its occupied sites of their own offset's weight.

    forward: SparseTensor (N, C_in) with stride s -> SparseTensor (M, C_out) with stride 2 s, M <= N.
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__(in_channels, out_channels, 2, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        if "down" not in x.cache:
            keys, inverse = torch.unique(coordinate_keys(_coarse_coords(x.coords)), return_inverse=True)
            coarse = x.coords.new_empty((len(keys), 4))
            coarse[inverse] = _coarse_coords(x.coords)
            offsets = x.coords[:, 1:] - 2 * coarse[inverse, 1:]
            slot = (offsets[:, 0] * 4 + offsets[:, 1] * 2 + offsets[:, 2])  # kernel_offsets(2, False) order
            rows = torch.arange(len(x.coords), device=x.coords.device)
            pairs = [(rows[slot == k], inverse[slot == k]) for k in range(8)]
            x.cache["down"] = (coarse, pairs, {})
        coarse, pairs, coarse_cache = x.cache["down"]
        out = self._finish(_convolve(x.feats, self.weight, pairs, len(coarse)))
        return SparseTensor(coarse, out, 2 * x.stride, coarse_cache)


class SparseConvTranspose3d(_SparseConvBase):
    """Transposed sparse convolution, kernel 2 and stride 2, onto given finer sites (a U-Net's skip
    connection): each fine site receives its coarse parent's features times the weight of its offset in
    the parent's cell.

    forward: x SparseTensor (M, C_in) with stride 2 s, target SparseTensor with stride s whose every site has
    a parent in x -> SparseTensor (N, C_out) on the target's coordinates.
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__(in_channels, out_channels, 2, bias)

    def forward(self, x: SparseTensor, target: SparseTensor) -> SparseTensor:
        self._check(x)
        if x.stride != 2 * target.stride:
            raise ValueError(f"target must be one level finer than x: x.stride={x.stride}, target.stride={target.stride}")
        key = ("up", id(x.cache))
        if key not in target.cache or target.cache[key][0] is not x.cache:
            parent = x.index.lookup(_coarse_coords(target.coords))
            if bool((parent < 0).any()):
                raise ValueError(f"{int((parent < 0).sum())} target sites have no parent site in x")
            offsets = target.coords[:, 1:] - 2 * _coarse_coords(target.coords)[:, 1:]
            slot = offsets[:, 0] * 4 + offsets[:, 1] * 2 + offsets[:, 2]
            rows = torch.arange(len(target.coords), device=target.coords.device)
            target.cache[key] = (x.cache, [(parent[slot == k], rows[slot == k]) for k in range(8)])
        out = self._finish(_convolve(x.feats, self.weight, target.cache[key][1], len(target.coords)))
        return target.with_feats(out)

    def dense_weight(self) -> torch.Tensor:
        """The weight as ``conv_transpose3d``'s (C_in, C_out, 2, 2, 2) (use it with ``stride=2``)."""
        return self.weight.reshape(2, 2, 2, self.in_channels, self.out_channels).permute(3, 4, 0, 1, 2)


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the occupied sites of the whole batch (not over empty space), per channel.

    forward: SparseTensor (N, C) -> SparseTensor (N, C)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(super().forward(x.feats))


class SparseReLU(nn.Module):
    """ReLU on the features. forward: SparseTensor (N, C) -> SparseTensor (N, C)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(torch.relu(x.feats))


def global_pool(x: SparseTensor, mode: str = "mean") -> torch.Tensor:
    """(B, C) mean or max of each scan's features over its occupied sites ("mean" / "max")."""
    if mode not in ("mean", "max"):
        raise ValueError(f"mode={mode!r}; expected 'mean' or 'max'")
    batch = x.coords[:, 0]
    rows = [x.feats[batch == b] for b in range(x.batch_size)]
    return torch.stack([r.mean(0) if mode == "mean" else r.max(0).values for r in rows])
