"""Evaluation metrics. :mod:`.surface`: distances between reconstructed and true surfaces."""

from .surface import chamfer_distance, mesh_chamfer_distance, point_to_mesh_distance

__all__ = ["chamfer_distance", "mesh_chamfer_distance", "point_to_mesh_distance"]
