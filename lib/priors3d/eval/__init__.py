"""Evaluation metrics. :mod:`.surface`: distances between reconstructed and true surfaces."""

from .surface import chamfer_distance

__all__ = ["chamfer_distance"]
