"""priors3d: learning priors from RGB-D data for 3D scene understanding.

A small teaching library behind the notebooks in ``notebooks/``. Conventions (units, frames, grids,
boxes, classes) are those of the project's design: metres, z up, OpenCV cameras with camera-to-world
poses, volumes indexed [x, y, z], TSDF in voxel units.
"""

import os

# open3d, imported by several modules, would otherwise announce its web visualizer in every notebook.
os.environ.setdefault("OPEN3D_DISABLE_WEB_VISUALIZER", "true")

__version__ = "0.1.0"
