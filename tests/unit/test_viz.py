"""The shared 3D view helpers: voxel cubes sit on their voxels, box outlines span their boxes."""

import numpy as np
import pytest

from priors3d.geometry.grid import VoxelGrid
from priors3d.viz import box_outline, fit_camera, interact, new_plotter, room_camera, voxel_cubes


def test_voxel_cubes_one_cube_per_voxel_with_its_colour():
    grid = VoxelGrid(origin=(1.0, -2.0, 0.0), voxel_size=0.1, shape=(4, 3, 2))
    mask = np.zeros(grid.shape, bool)
    mask[0, 0, 0] = mask[3, 2, 1] = True
    cubes = voxel_cubes(grid, mask, np.array([[255, 0, 0], [0, 0, 255]], np.uint8))
    assert cubes.n_cells == 2 * 6                                    # six faces per cube
    lo, hi = np.array(cubes.bounds).reshape(3, 2).T
    centers = grid.index_centers(np.argwhere(mask))
    np.testing.assert_allclose(lo, centers[0] - 0.0475, atol=1e-6)
    np.testing.assert_allclose(hi, centers[1] + 0.0475, atol=1e-6)
    assert {tuple(c) for c in cubes.point_data["rgb"]} == {(255, 0, 0), (0, 0, 255)}
    assert voxel_cubes(grid, mask, (9, 9, 9)).point_data["rgb"].min() == 9


def test_box_outline_spans_the_box():
    outline = box_outline([0.5, 1.0, 0.0, 1.5, 3.0, 0.8])
    np.testing.assert_allclose(outline.bounds, [0.5, 1.5, 1.0, 3.0, 0.0, 0.8])


def _in_view(p, points):
    """Each point's largest |x| / (z tan(half angle)) in the camera frame: <= 1 means inside the picture."""
    position, focus, up = (np.asarray(v, float) for v in p.camera_position)
    forward = (focus - position) / np.linalg.norm(focus - position)
    right = np.cross(forward, up) / np.linalg.norm(np.cross(forward, up))
    true_up = np.cross(right, forward)
    tan_v = np.tan(np.radians(p.camera.view_angle) / 2)
    tan_h = tan_v * p.window_size[0] / p.window_size[1]
    rel = np.asarray(points, float) - position
    depth = rel @ forward
    return np.maximum(np.abs(rel @ right) / (depth * tan_h), np.abs(rel @ true_up) / (depth * tan_v))


def test_room_camera_sees_the_whole_room_from_above_a_corner():
    p = new_plotter(window_size=(64, 48))
    room_camera(p, (1.0, 2.0, 0.0), (5.0, 6.0, 2.5))
    position, focus, up = p.camera_position
    assert position[2] > 2.5 and position[1] < 2.0 and position[0] > 5.0 and tuple(up) != (0, 0, 0)
    corners = np.array(np.meshgrid((1.0, 5.0), (2.0, 6.0), (0.0, 2.5), indexing="ij")).reshape(3, -1).T
    fit = _in_view(p, corners)
    assert fit.max() <= 1.0 and fit.max() > 0.9  # every corner inside, and the room fills the picture
    p.close()


def test_fit_camera_keeps_the_direction_and_frames_the_box():
    p = new_plotter(window_size=(80, 40))
    p.camera_position = [(10.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
    fit_camera(p, (-1.0, -3.0, -0.5), (1.0, 3.0, 0.5))
    position, focus, _ = (np.asarray(v) for v in p.camera_position)
    direction = (focus - position) / np.linalg.norm(focus - position)
    np.testing.assert_allclose(direction, (-1.0, 0.0, 0.0), atol=1e-9)
    corners = np.array(np.meshgrid((-1.0, 1.0), (-3.0, 3.0), (-0.5, 0.5), indexing="ij")).reshape(3, -1).T
    assert 0.9 < _in_view(p, corners).max() <= 1.0
    with pytest.raises(ValueError, match="upper >= lower"):
        fit_camera(p, (1, 1, 1), (0, 0, 0))
    p.close()


def test_interact_headless_calls_once_with_the_widget_values():
    import ipywidgets

    calls = []
    result = interact(lambda a, b, c: calls.append((a, b, c)) or "drawn",
                      a=ipywidgets.IntSlider(value=3, min=0, max=9), b=ipywidgets.fixed("kept"), c=0.5)
    assert calls == [(3, "kept", 0.5)] and result == "drawn"
    assert interact(lambda a: calls.append(a), draw_headless=False, a=ipywidgets.IntSlider(value=1)) is None
    assert len(calls) == 1
    with pytest.raises(TypeError, match="function must be callable"):
        interact("explore", a=1)


def test_interact_live_hands_over_to_ipywidgets(monkeypatch):
    import ipywidgets

    import priors3d.viz.widgets as widgets_module

    monkeypatch.setattr(widgets_module, "is_live_jupyter", lambda: True)
    seen = []
    monkeypatch.setattr(ipywidgets, "interact", lambda f, **controls: seen.append(sorted(controls)) or "widget")
    assert interact(lambda a: None, draw_headless=False, a=ipywidgets.IntSlider(value=1)) == "widget"
    assert seen == [["a"]]


def test_live_jupyter_views_render_server_side(monkeypatch):
    """The trame 'server' view fetches no data arrays from the kernel, the 'trame' default does (and a
    late iframe got KeyError tracebacks from trame_vtk's array cache); headless runs stay static."""
    from priors3d.viz import scenes

    monkeypatch.delenv("PYVISTA_JUPYTER_BACKEND", raising=False)
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setenv("JPY_SESSION_NAME", "/tmp/lesson.ipynb")
    monkeypatch.setattr(scenes, "_in_kernel", lambda: True)
    assert scenes.jupyter_backend() == "server"
    monkeypatch.setenv("CI", "true")
    assert scenes.jupyter_backend() == "static"
    monkeypatch.setenv("PYVISTA_JUPYTER_BACKEND", "client")
    assert scenes.jupyter_backend() == "client"
