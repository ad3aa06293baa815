"""Figures and 3D views: pyvista scenes with one display helper (:func:`show`)."""

from .scenes import is_live_jupyter, jupyter_backend, new_plotter, points_to_pyvista, show, to_pyvista

__all__ = ["is_live_jupyter", "jupyter_backend", "new_plotter", "points_to_pyvista", "show", "to_pyvista"]
