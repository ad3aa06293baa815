"""Distances between surfaces given as point sets (e.g. samples of a reconstructed and a true mesh)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["chamfer_distance"]


def chamfer_distance(points_a, points_b) -> dict:
    """Symmetric Chamfer distance between two point sets, in their units (metres).

    Args:
        points_a: (N, 3) points; points_b: (M, 3) points; both non-empty.
    Returns:
        dict with ``a_to_b`` (mean distance from each point of a to its nearest point of b),
        ``b_to_a``, ``chamfer`` (their average) and ``a_to_b_p95`` / ``b_to_a_p95`` (95th percentiles).
    """
    a, b = (np.asarray(p, dtype=np.float64) for p in (points_a, points_b))
    for name, p in (("points_a", a), ("points_b", b)):
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ValueError(f"{name} must be a non-empty (N, 3) array, got shape {p.shape}")
    d_ab = cKDTree(b).query(a)[0]
    d_ba = cKDTree(a).query(b)[0]
    return {
        "a_to_b": float(d_ab.mean()),
        "b_to_a": float(d_ba.mean()),
        "chamfer": float((d_ab.mean() + d_ba.mean()) / 2),
        "a_to_b_p95": float(np.percentile(d_ab, 95)),
        "b_to_a_p95": float(np.percentile(d_ba, 95)),
    }
