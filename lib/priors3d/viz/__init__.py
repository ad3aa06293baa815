"""Figures and 3D views: pyvista scenes with one display helper (:func:`show`), and
:func:`interact`, sliders that draw once when no front end is there to move them."""

from .scenes import (box_outline, fit_camera, is_live_jupyter, jupyter_backend, new_plotter, points_to_pyvista, room_camera, show,
                     to_pyvista, voxel_cubes)
from .widgets import interact

__all__ = ["is_live_jupyter", "jupyter_backend", "new_plotter", "points_to_pyvista", "show", "to_pyvista",
           "voxel_cubes", "box_outline", "fit_camera", "room_camera", "interact"]
