"""3D views with pyvista: one place decides how a view is shown.

:func:`show` picks the backend:

1. the one named by the environment variable ``PYVISTA_JUPYTER_BACKEND`` if it is set;
2. ``"server"`` (interactive, trame with server-side rendering) in a notebook opened in a live Jupyter
   server (the server tells its kernels their notebook through ``JPY_SESSION_NAME``);
3. ``"static"`` (a PNG) anywhere else: papermill, nbval, CI, scripts.

Why server-side rendering: pyvista's default ``"trame"`` view also keeps a vtk.js copy of the scene in
the browser, which fetches the scene's data arrays from the kernel's trame server by hash when its
iframe loads. That server frees arrays that only its cache still holds after 20 s, whenever another view
is drawn; JupyterLab loads a cell's iframe only once the cell is on screen, so a notebook with several
views asked for arrays already freed, and the kernel printed ``KeyError`` tracebacks
(``get_cached_data_array``) in a red stderr box under the first view. A server-rendered view streams
images and fetches no arrays.

Remote JupyterLab: with ``PYVISTA_TRAME_SERVER_PROXY_PREFIX=/proxy/`` in the server's environment (``make
lab`` sets it), the views load through Jupyter's own port by jupyter-server-proxy, as pyvista documents,
so forwarding that one port is enough.

A static view renders off-screen and closes its plotter at once. An interactive view keeps its
plotter alive for the widget; ``pyvista.close_all()`` frees them all.
"""

from __future__ import annotations

import os

import numpy as np

# Without a display, VTK's wheel would try X first and print a warning before falling back; EGL
# renders off-screen directly (Mesa's libEGL on a CPU-only machine).
if not os.environ.get("DISPLAY") and "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ:
    os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"

import pyvista as pv  # noqa: E402
import trimesh  # noqa: E402

__all__ = ["jupyter_backend", "is_live_jupyter", "new_plotter", "show", "to_pyvista", "points_to_pyvista",
           "voxel_cubes", "box_outline", "fit_camera", "room_camera"]


def is_live_jupyter() -> bool:
    """True inside an IPython kernel that a Jupyter server started for an open notebook."""
    return _in_kernel() and bool(os.environ.get("JPY_SESSION_NAME")) and not os.environ.get("CI")


def _in_kernel() -> bool:
    """True inside an IPython kernel (a notebook, whether a person or papermill runs it)."""
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    shell = get_ipython()
    return shell is not None and type(shell).__name__ == "ZMQInteractiveShell"


def jupyter_backend() -> str:
    """The pyvista Jupyter backend :func:`show` will use (see the module docstring)."""
    named = os.environ.get("PYVISTA_JUPYTER_BACKEND")
    if named:
        return named
    return "server" if is_live_jupyter() else "static"


def new_plotter(window_size=(640, 480), **kwargs) -> pv.Plotter:
    """A pyvista Plotter that renders off-screen unless it will be shown interactively."""
    off_screen = jupyter_backend() == "static" or not _in_kernel()
    return pv.Plotter(off_screen=off_screen, window_size=list(window_size), **kwargs)


def show(plotter: pv.Plotter, screenshot=None):
    """Show a plotter with the backend of :func:`jupyter_backend`.

    Args:
        plotter: the view to show.
        screenshot: optional path; the view is also saved there as a PNG (headless only).
    Returns:
        In a kernel, what pyvista's ``show`` returns (displayed by Jupyter); in a script, the rendered
        image as an (H, W, 3) uint8 array. Static views close their plotter.
    """
    if not _in_kernel():
        image = plotter.screenshot(screenshot, return_img=True)
        plotter.close()
        return image
    backend = jupyter_backend()
    if backend == "static":
        if screenshot is not None:
            plotter.screenshot(screenshot)
        plotter.show(jupyter_backend="static", auto_close=True)
        return None
    return plotter.show(jupyter_backend=backend)


def to_pyvista(mesh: trimesh.Trimesh) -> pv.PolyData:
    """trimesh mesh -> pyvista PolyData, with vertex colours (uint8 RGB) as point data ``"rgb"``."""
    faces = np.hstack([np.full((len(mesh.faces), 1), 3), mesh.faces]).astype(np.int64).ravel()
    poly = pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64), faces)
    if mesh.visual.kind == "vertex":
        poly.point_data["rgb"] = np.asarray(mesh.visual.vertex_colors[:, :3], dtype=np.uint8)
    return poly


def points_to_pyvista(points, colors=None) -> pv.PolyData:
    """(N, 3) points and optional (N, 3) colours (uint8 or [0, 1] floats) -> PolyData with ``"rgb"``."""
    poly = pv.PolyData(np.asarray(points, dtype=np.float64))
    if colors is not None:
        colors = np.asarray(colors)
        if colors.dtype != np.uint8:
            colors = np.clip(colors * 255.0 if colors.max() <= 1.0 else colors, 0, 255).astype(np.uint8)
        poly.point_data["rgb"] = colors
    return poly


def voxel_cubes(grid, mask, rgb, fill: float = 0.95) -> pv.PolyData:
    """One cube per True voxel of ``mask`` (X, Y, Z) on ``grid`` (a :class:`priors3d.geometry.VoxelGrid`),
    coloured by ``rgb``: (M, 3) uint8 for the M True voxels in C order, or one (3,) colour. Each cube's edge
    is ``fill`` voxels, so neighbours stay visibly separate. Add it with ``scalars="rgb", rgb=True``."""
    idx = np.argwhere(np.asarray(mask))
    cloud = pv.PolyData(grid.index_centers(idx))
    cloud.point_data["rgb"] = np.broadcast_to(np.asarray(rgb, np.uint8), (len(idx), 3)).copy()
    edge = float(grid.voxel_size) * fill
    return cloud.glyph(geom=pv.Cube(x_length=edge, y_length=edge, z_length=edge), scale=False, orient=False)


def box_outline(box) -> pv.PolyData:
    """An axis-aligned box (x0, y0, z0, x1, y1, z1) in metres as a pyvista mesh (add it as a wireframe)."""
    b = [float(v) for v in box]
    return pv.Box(bounds=(b[0], b[3], b[1], b[4], b[2], b[5]))


def fit_camera(plotter: pv.Plotter, lower, upper, margin: float = 0.04) -> None:
    """Frame the box [``lower``, ``upper``] (3 coordinates each, metres) in the plotter's view.

    The camera keeps its viewing direction and up vector; it is centred on the box's picture and moved back
    just far enough that all eight corners fit, leaving ``margin`` of the view free on each side. A corner
    at depth D + z along the view is inside a perspective view of half-angle a when |x| <= tan(a) (D + z)
    (and likewise for y), so D is the largest of |x| / tan(a) - z over the corners; perspective makes the
    picture lopsided, so the centre is corrected a few times.
    """
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if lower.shape != (3,) or upper.shape != (3,) or not (upper >= lower).all():
        raise ValueError(f"lower={lower.tolist()} and upper={upper.tolist()} must be 3 coordinates each, upper >= lower")
    camera = plotter.camera
    forward = np.subtract(camera.focal_point, camera.position)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, camera.up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rows, cols = plotter.shape
    tan_v = np.tan(np.radians(camera.view_angle) / 2) * (1 - margin)
    tan_h = tan_v * (plotter.window_size[0] / cols) / (plotter.window_size[1] / rows)
    corners = np.array(np.meshgrid(*zip(lower, upper), indexing="ij")).reshape(3, -1).T
    centre = (lower + upper) / 2
    for _ in range(5):
        x, y, z = ((corners - centre) @ np.stack([right, up, forward], 1)).T
        distance = max((np.abs(x) / tan_h - z).max(), (np.abs(y) / tan_v - z).max())
        sx, sy = x / (distance + z) / tan_h, y / (distance + z) / tan_v
        centre = centre + distance * ((sx.max() + sx.min()) / 2 * tan_h * right + (sy.max() + sy.min()) / 2 * tan_v * up)
    plotter.camera_position = [centre - distance * forward, centre, up]


def room_camera(plotter: pv.Plotter, lower, upper, height: float = 2.6) -> None:
    """Look at a room with floor corners ``lower`` and ``upper`` (metres; x and y used, z too when given)
    from above and in front of its lower-left corner: every wall but the two nearest is seen from inside,
    the ceiling is not in the way (rooms have none), and :func:`fit_camera` frames the whole room, walls of
    ``height`` metres included (``upper``'s z when it has one)."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    (x0, y0), (x1, y1) = lo[:2], hi[:2]
    top = float(hi[2]) if hi.shape[0] > 2 else height
    sx, sy = x1 - x0, y1 - y0
    plotter.camera_position = [(x0 + sx * 1.25, y0 - sy * 0.55, max(sx, sy) * 1.6),
                               (x0 + sx / 2, y0 + sy / 2, 0.3), (0.0, 0.0, 1.0)]
    fit_camera(plotter, (x0, y0, float(lo[2]) if lo.shape[0] > 2 else 0.0), (x1, y1, top))
