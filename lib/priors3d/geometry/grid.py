"""Regular voxel grids.

Voxel (i, j, k) covers ``origin + [i, i+1) * voxel_size`` per axis; its centre is
``origin + (idx + 0.5) * voxel_size``. Volumes on a grid are arrays or tensors indexed [x, y, z] with
the grid's ``shape``. *Voxel coordinates* are continuous: a point at voxel coordinate c lies in voxel
floor(c), and voxel centres sit at half-integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VoxelGrid"]


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned regular grid in world coordinates (metres).

    Args:
        origin: (3,) world position of the grid's minimum corner.
        voxel_size: edge length of a cubic voxel, metres, > 0.
        shape: (X, Y, Z) number of voxels per axis, each >= 1.
    """

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self):
        origin = np.asarray(self.origin, dtype=np.float64)
        if origin.shape != (3,) or not np.isfinite(origin).all():
            raise ValueError(f"origin={self.origin!r} must be 3 finite numbers")
        if not (np.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(f"voxel_size={self.voxel_size!r} must be a positive number of metres")
        shape = tuple(int(s) for s in self.shape)
        if len(shape) != 3 or min(shape) < 1 or shape != tuple(self.shape):
            raise ValueError(f"shape={self.shape!r} must be 3 positive integers (X, Y, Z)")
        object.__setattr__(self, "origin", tuple(float(o) for o in origin))
        object.__setattr__(self, "voxel_size", float(self.voxel_size))
        object.__setattr__(self, "shape", shape)

    @classmethod
    def from_bounds(cls, lower, upper, voxel_size: float) -> "VoxelGrid":
        """Smallest grid with minimum corner ``lower`` whose voxels cover the box [lower, upper]."""
        lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
        if lower.shape != (3,) or upper.shape != (3,) or not (upper > lower).all():
            raise ValueError(f"bounds must be two 3-vectors with upper > lower, got {lower.tolist()}, {upper.tolist()}")
        if not voxel_size > 0:
            raise ValueError(f"voxel_size={voxel_size!r} must be positive")
        shape = np.maximum(np.ceil((upper - lower) / voxel_size - 1e-9), 1).astype(int)
        return cls(tuple(lower), voxel_size, tuple(int(s) for s in shape))

    # --- derived quantities -------------------------------------------------------------------
    @property
    def origin_array(self) -> np.ndarray:
        """Origin as a (3,) float64 array."""
        return np.asarray(self.origin)

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space box (lower, upper) covered by the grid, each (3,) float64."""
        lower = self.origin_array
        return lower, lower + np.asarray(self.shape) * self.voxel_size

    def world_to_grid_matrix(self) -> np.ndarray:
        """(4, 4) matrix taking homogeneous world points to continuous voxel coordinates."""
        M = np.eye(4) / self.voxel_size
        M[3, 3] = 1.0
        M[:3, 3] = -self.origin_array / self.voxel_size
        return M

    # --- conversions --------------------------------------------------------------------------
    def world_to_voxel(self, points) -> np.ndarray:
        """(N, 3) world points -> (N, 3) continuous voxel coordinates (float64)."""
        return (_points(points) - self.origin_array) / self.voxel_size

    def voxel_to_world(self, coords) -> np.ndarray:
        """(N, 3) continuous voxel coordinates -> (N, 3) world points (float64)."""
        return _points(coords, "coords") * self.voxel_size + self.origin_array

    def voxel_index(self, points) -> np.ndarray:
        """(N, 3) world points -> (N, 3) int64 index of the voxel containing each (may be outside)."""
        return np.floor(self.world_to_voxel(points)).astype(np.int64)

    def index_centers(self, indices) -> np.ndarray:
        """(N, 3) integer voxel indices -> (N, 3) world centres."""
        return self.voxel_to_world(np.asarray(indices, dtype=np.float64) + 0.5)

    def centers(self) -> np.ndarray:
        """World centres of all voxels: (X, Y, Z, 3) float64."""
        axes = [self.origin[a] + (np.arange(self.shape[a]) + 0.5) * self.voxel_size for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1)

    def contains_index(self, indices) -> np.ndarray:
        """(N, 3) integer indices -> (N,) bool, True where the index lies inside the grid."""
        indices = np.asarray(indices)
        return ((indices >= 0) & (indices < np.asarray(self.shape))).all(-1)

    def contains(self, points) -> np.ndarray:
        """(N, 3) world points -> (N,) bool, True where the point lies inside the grid's bounds."""
        return self.contains_index(self.voxel_index(points))

    # --- cropping -----------------------------------------------------------------------------
    def crop(self, start, stop) -> "VoxelGrid":
        """Sub-grid of voxel indices [start, stop) per axis; slice volumes with the same ranges.

        Raises ValueError when the range is empty or leaves the grid.
        """
        start, stop = np.asarray(start, dtype=np.int64), np.asarray(stop, dtype=np.int64)
        if start.shape != (3,) or stop.shape != (3,):
            raise ValueError(f"start and stop must be 3 integers each, got {start.tolist()}, {stop.tolist()}")
        if (start < 0).any() or (stop > np.asarray(self.shape)).any() or (stop <= start).any():
            raise ValueError(f"crop [{start.tolist()}, {stop.tolist()}) must be non-empty and inside shape {self.shape}")
        origin = self.origin_array + start * self.voxel_size
        return VoxelGrid(tuple(origin), self.voxel_size, tuple(int(s) for s in stop - start))

    def index_window(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        """Index range [start, stop) of the voxels overlapping the world box [lower, upper], clipped
        to the grid; ``stop <= start`` on some axis means the box misses the grid."""
        lo = np.floor(self.world_to_voxel(np.asarray(lower, dtype=np.float64)[None]))[0]
        hi = np.floor(self.world_to_voxel(np.asarray(upper, dtype=np.float64)[None]))[0] + 1
        shape = np.asarray(self.shape)
        return np.clip(lo, 0, shape).astype(np.int64), np.clip(hi, 0, shape).astype(np.int64)


def _points(points, name: str = "points") -> np.ndarray:
    if hasattr(points, "detach"):
        points = points.detach().cpu().numpy()
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr
