"""Virtual RGB-D scanning: render labelled depth and colour images of meshes with open3d's ray casting
(CPU), move a virtual hand-held sensor through a room, and corrupt its depth like a real one.

Three pieces, each usable alone:

- :class:`MeshScene` renders one view: each pixel casts one ray through its centre (OpenCV pinhole,
  pixel centres at integer coordinates). Depth is metres along the camera's z axis (the convention of
  :mod:`priors3d.geometry.camera`), 0 where the ray hits nothing. Colour is the hit triangle's vertex
  colours interpolated barycentrically; optional per-mesh semantic and instance ids give label images;
  the hit triangle's normal (world frame, turned towards the camera) feeds the noise model.
- :func:`scan_trajectory` walks a smooth loop through a room at hand height, looking at points of
  interest in turn, like a person scanning with a hand-held sensor; :func:`kinect_intrinsics` gives the
  pinhole camera of a Kinect-class depth sensor at any image size.
- :class:`DepthNoise` turns a perfect depth map into a sensor-like one: distance- and angle-dependent
  Gaussian noise, disparity quantisation, and missing pixels at grazing angles, at depth
  discontinuities, out of range and at random.

Why this matters for the models of the dissertation: real scans (ScanNet) are incomplete and noisy
because of how they are captured. A person walks through the room once; what the sensor never sees
(the backs of furniture standing against walls, undersides, space hidden behind other objects) stays
unobserved, and what it sees is noisy and full of holes near edges and at oblique surfaces. Scanning the
synthetic rooms this way gives the synthetic scans the same kind of gaps (that RevealNet learns to fill)
and the same kind of noise.
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np
import open3d as o3d
import trimesh

from ..geometry import check_depth, check_intrinsics, check_pose, intrinsics, look_at, pixel_grid

__all__ = [
    "MeshScene",
    "render_rgbd",
    "scene_from_objects",
    "kinect_intrinsics",
    "KINECT_FOCAL_640",
    "scan_trajectory",
    "DepthNoise",
]


def _ray_directions(K: np.ndarray, T: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H * W, 3) float64 world-frame ray directions through the pixel centres, scaled so that their
    camera-frame z component is 1 (so a ray's hit parameter t is the z-depth)."""
    uv = pixel_grid(height, width).reshape(-1, 2)
    dirs_cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], 1)
    return dirs_cam @ T[:3, :3].T


def _as_int_ids(ids, count: int, name: str):
    if ids is None:
        return None
    try:
        arr = np.asarray(ids)
    except Exception:  # noqa: BLE001 - anything that is not array-like
        raise ValueError(f"{name} must be a list of {count} integers, one per mesh") from None
    if arr.shape != (count,) or not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool) or count == 0:
        raise ValueError(f"{name} must be a list of {count} integers, one per mesh, got {ids!r}")
    if arr.min() < np.iinfo(np.int32).min or arr.max() > np.iinfo(np.int32).max:
        raise ValueError(f"{name} must fit in int32, got {ids!r}")
    return arr.astype(np.int32)


class MeshScene:
    """A set of meshes prepared once for ray casting; :meth:`render` renders any number of views.

    Args:
        meshes: one trimesh.Trimesh or a list of them (world frame, metres). Meshes without vertex
            colours render mid grey.
        semantic_ids: optional per-mesh semantic class ids (:mod:`priors3d.classes`; use ids >= 1,
            since 0 marks "void" where nothing is hit). With them, :meth:`render` also returns a
            ``semantic`` image.
        instance_ids: optional per-mesh instance ids (0 = no instance, e.g. walls and floor). With
            them, :meth:`render` also returns an ``instance`` image.
    Raises:
        TypeError for meshes that are not trimesh meshes; ValueError when an id list does not hold
        one integer per mesh.
    """

    def __init__(self, meshes, semantic_ids=None, instance_ids=None):
        meshes = [meshes] if isinstance(meshes, trimesh.Trimesh) else list(meshes)
        if not meshes or not all(isinstance(m, trimesh.Trimesh) for m in meshes):
            raise TypeError("meshes must be a trimesh.Trimesh or a non-empty list of them")
        self._semantic = _as_int_ids(semantic_ids, len(meshes), "semantic_ids")
        self._instance = _as_int_ids(instance_ids, len(meshes), "instance_ids")
        self._scene = o3d.t.geometry.RaycastingScene()
        self._faces, self._colors = [], []
        for mesh in meshes:
            verts = o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32))
            tris = o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32))
            self._scene.add_triangles(verts, tris)
            self._faces.append(np.asarray(mesh.faces, dtype=np.int64))
            if mesh.visual.kind == "vertex":
                rgb = np.asarray(mesh.visual.vertex_colors[:, :3], dtype=np.float32)
            else:
                rgb = np.full((len(mesh.vertices), 3), 128.0, dtype=np.float32)
            self._colors.append(rgb)

    def render(self, K, cam_to_world, width: int, height: int) -> dict:
        """Render one view.

        Args:
            K: (3, 3) intrinsics; cam_to_world: (4, 4) pose; width, height: image size in pixels.
        Returns:
            dict with

            - ``depth`` (H, W) float32 metres along the camera's z axis (0 = no hit);
            - ``color`` (H, W, 3) uint8;
            - ``mesh_id`` (H, W) int32 index of the mesh hit (-1 = none);
            - ``normal`` (H, W, 3) float32 unit normal of the hit triangle in the world frame, turned
              to face the camera (its dot product with the viewing ray is <= 0); zeros on a miss;
            - ``semantic`` (H, W) int32 semantic id of the mesh hit, 0 (void) on a miss: only when
              the scene was built with ``semantic_ids``;
            - ``instance`` (H, W) int32 instance id of the mesh hit, 0 (none) on a miss: only when
              the scene was built with ``instance_ids``.
        """
        K = check_intrinsics(K)
        T = check_pose(cam_to_world)
        dirs = _ray_directions(K, T, width, height)  # keeps d_z = 1 in the camera frame: t_hit is z-depth
        rays = np.concatenate([np.broadcast_to(T[:3, 3], dirs.shape), dirs], 1).astype(np.float32)
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        geom = hit["geometry_ids"].numpy().astype(np.int64)
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        bary = hit["primitive_uvs"].numpy()
        ok = np.isfinite(t)
        depth = np.where(ok, t, 0.0).astype(np.float32)
        mesh_id = np.where(ok, geom, -1).astype(np.int32)
        color = np.zeros((len(t), 3), dtype=np.float32)
        for g in np.unique(geom[ok]):
            sel = ok & (geom == g)
            tri = self._faces[g][prim[sel]]
            w = np.concatenate([1.0 - bary[sel].sum(1, keepdims=True), bary[sel]], 1)
            color[sel] = np.einsum("nk,nkc->nc", w, self._colors[g][tri])
        normal = np.where(ok[:, None], hit["primitive_normals"].numpy(), 0.0).astype(np.float64)
        length = np.linalg.norm(normal, axis=1, keepdims=True)
        normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
        normal[np.einsum("nc,nc->n", normal, dirs) > 0] *= -1.0  # face the camera
        out = {
            "depth": depth.reshape(height, width),
            "color": np.clip(color, 0, 255).astype(np.uint8).reshape(height, width, 3),
            "mesh_id": mesh_id.reshape(height, width),
            "normal": normal.astype(np.float32).reshape(height, width, 3),
        }
        safe = np.where(ok, geom, 0)
        if self._semantic is not None:
            out["semantic"] = np.where(ok, self._semantic[safe], 0).astype(np.int32).reshape(height, width)
        if self._instance is not None:
            out["instance"] = np.where(ok, self._instance[safe], 0).astype(np.int32).reshape(height, width)
        return out


def render_rgbd(meshes, K, cam_to_world, width: int, height: int) -> dict:
    """Render one view of ``meshes``; see :meth:`MeshScene.render` (build a MeshScene for many views)."""
    return MeshScene(meshes).render(K, cam_to_world, width, height)


def scene_from_objects(objects) -> MeshScene:
    """A labelled :class:`MeshScene` of room objects.

    Args:
        objects: a non-empty list of objects with ``.mesh`` (trimesh.Trimesh), ``.semantic_id`` and
            ``.instance_id`` (ints), e.g. :func:`priors3d.synth.demo.demo_room` or the room sampler's
            objects. Mesh i of the scene (``mesh_id`` i) is ``objects[i]``.
    Returns:
        a MeshScene whose renders include ``semantic`` and ``instance`` images.
    """
    objects = list(objects)
    if not objects:
        raise ValueError("objects must be a non-empty list of objects with .mesh, .semantic_id, .instance_id")
    for i, obj in enumerate(objects):
        for attr in ("mesh", "semantic_id", "instance_id"):
            if not hasattr(obj, attr):
                raise ValueError(f"objects[{i}] has no attribute {attr!r}")
    return MeshScene([o.mesh for o in objects],
                     semantic_ids=[int(o.semantic_id) for o in objects],
                     instance_ids=[int(o.instance_id) for o in objects])


# --------------------------------------------------------------------------------------- intrinsics

#: Focal length in pixels of ScanNet's depth camera at 640 x 480 (its ``intrinsic_depth.txt`` files hold
#: fx = fy ~ 577.6-577.9, cx ~ 319.5, cy ~ 239.5; the scans were captured with a Structure sensor).
#: It equals a horizontal field of view of 2 atan(320 / 577.87) ~ 57.9 degrees, which matches the
#: 57 x 43 degree field of view of the Kinect v1 depth camera in Microsoft's specification and the
#: ~58 degrees of the Structure sensor.
KINECT_FOCAL_640 = 577.87


def kinect_intrinsics(width: int = 640, height: int = 480) -> np.ndarray:
    """Pinhole intrinsics of a Kinect-class depth sensor (Kinect v1 / Structure sensor, as in ScanNet)
    for a ``width`` x ``height`` image.

    The focal length is ScanNet's depth focal length, fx = fy = 577.87 px at 640 x 480
    (:data:`KINECT_FOCAL_640`), scaled with the image width: horizontal field of view
    2 atan(320 / 577.87) = 57.9 degrees (Kinect v1 specification: 57 degrees horizontal, 43 vertical).
    Pixels are square and the principal point is the image centre ((W - 1) / 2, (H - 1) / 2), so a
    4:3 image also gets the sensor's vertical field of view (45.1 degrees); other aspect ratios keep
    the horizontal one.

    Returns (3, 3) float64. Raises ValueError for a non-positive or non-integer size.
    """
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, Real) or int(value) != value or value <= 0:
            raise ValueError(f"{name}={value!r} must be a positive integer")
    f = KINECT_FOCAL_640 * width / 640.0
    return intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


# --------------------------------------------------------------------------------------- trajectory

def _as_rng(rng, name: str = "rng") -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, Integral) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(int(rng))
    raise ValueError(f"{name} must be a numpy Generator or a non-negative integer seed, got {rng!r}")


def _smooth_noise(rng: np.random.Generator, n: int, channels: int, sigma_frames: float) -> np.ndarray:
    """(n, channels) zero-mean noise with unit standard deviation, smoothed over ~sigma_frames frames
    (a Gaussian low-pass filter of white noise): the slow wobble of a hand."""
    radius = int(math.ceil(3 * sigma_frames))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    kernel /= np.sqrt((kernel ** 2).sum())  # unit variance after filtering
    white = rng.normal(size=(n + 2 * radius, channels))
    return np.stack([np.convolve(white[:, c], kernel, mode="valid") for c in range(channels)], 1)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def scan_trajectory(room_size, targets, num_frames: int, rng, height_range=(1.3, 1.7), coverage: float = 1.0,
                    wall_margin: float = 0.5, dwell: float = 0.5, position_jitter: float = 0.02,
                    angle_jitter_deg: float = 1.0, max_pitch_deg: float = 70.0) -> np.ndarray:
    """Camera-to-world poses of a person scanning a room with a hand-held depth sensor.

    The room interior is [0, sx] x [0, sy] x [0, height] (world z up, floor at z = 0). The person walks
    once along a smooth closed loop around the room's centre: an ellipse whose half-axes are a random
    55-85% of the space left inside the wall margin, wobbled by two low random harmonics of at most 15%,
    so the whole loop stays at least ``wall_margin`` from every wall. ``coverage`` is the fraction of
    the loop that is walked (from a random start, in a random direction). The hand height drifts
    smoothly within ``height_range``.

    The gaze visits the targets in turn, ordered by their bearing from the room's centre in the walking
    direction, starting with the one nearest the start. The walk is split into equal parts, one per
    visited target: the camera rests on its target for the central ``dwell`` fraction of each part and
    turns smoothly (a smoothstep in yaw and pitch) to the next target in between. With ``coverage`` < 1
    only the first ``max(1, round(coverage * M))`` targets are visited. The camera never looks more than
    ``max_pitch_deg`` down nor less than 5 degrees down (people scan with the sensor slightly pitched down),
    and it never rolls except for the jitter. On top comes small, smooth hand-held jitter: a low-pass
    filtered random wobble of position (standard deviation ``position_jitter`` m per axis) and of yaw,
    pitch and roll (``angle_jitter_deg``); jittered positions are kept inside the margin and the height
    range.

    What stays unseen, by construction: the camera stays inside the loop, at least ``wall_margin`` from
    the walls and between ``height_range`` above the floor, looking down. So the backs of furniture
    standing against a wall, the undersides of tables and seats, the tops of tall objects above hand
    height, and whatever is hidden behind other objects from every point of the loop are never observed,
    as in a real hand-held scan (ScanNet). Lower ``coverage`` leaves more unseen.

    Args:
        room_size: (sx, sy, height) of the room interior in metres.
        targets: (M, 3) points of interest (e.g. object centres), world frame, M >= 1.
        num_frames: number of poses N >= 1. Give a few frames per visited target (N >= 4 M is plenty)
            so that every target gets frames that rest on it.
        rng: numpy Generator or an integer seed; same seed, same poses.
        height_range: (low, high) camera height range in metres, 0 < low <= high < room height.
        coverage: fraction of the loop walked, in (0, 1].
        wall_margin: least distance from the camera centres to the walls (m), > 0.
        dwell: fraction of each target's share of the walk spent looking straight at it, in [0, 1).
        position_jitter: hand-held position wobble in metres (standard deviation), >= 0.
        angle_jitter_deg: hand-held rotation wobble in degrees (standard deviation), >= 0.
        max_pitch_deg: the steepest downward look in degrees, in [5, 85].
    Returns:
        (N, 4, 4) float64 camera-to-world poses (OpenCV camera axes, as :func:`priors3d.geometry.look_at`).
    Raises:
        ValueError naming the argument that is invalid, including a room too small for the margin.
    """
    size = np.asarray(room_size, dtype=np.float64) if np.ndim(room_size) == 1 else None
    if size is None or size.shape != (3,) or not np.isfinite(size).all() or (size <= 0).any():
        raise ValueError(f"room_size={room_size!r} must be three positive numbers (sx, sy, height)")
    try:
        targets = np.asarray(targets, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("targets must be an (M, 3) array of points") from None
    if targets.ndim == 1 and targets.shape == (3,):
        targets = targets[None]
    if targets.ndim != 2 or targets.shape[1] != 3 or len(targets) == 0 or not np.isfinite(targets).all():
        raise ValueError(f"targets must be a finite (M, 3) array with M >= 1, got shape {targets.shape}")
    if isinstance(num_frames, bool) or not isinstance(num_frames, Integral) or num_frames < 1:
        raise ValueError(f"num_frames={num_frames!r} must be a positive integer")
    rng = _as_rng(rng)
    sx, sy, sz = size
    try:
        low, high = (float(h) for h in height_range)
    except (TypeError, ValueError):
        raise ValueError(f"height_range={height_range!r} must be two numbers (low, high)") from None
    if not (0 < low <= high < sz):
        raise ValueError(f"height_range={height_range!r} must satisfy 0 < low <= high < room height {sz}")
    if not (isinstance(coverage, Real) and 0 < coverage <= 1):
        raise ValueError(f"coverage={coverage!r} must lie in (0, 1]")
    if not (isinstance(wall_margin, Real) and wall_margin > 0):
        raise ValueError(f"wall_margin={wall_margin!r} must be a positive number of metres")
    if min(sx, sy) <= 2 * wall_margin + 0.2:
        raise ValueError(f"room_size={room_size!r} is too small for wall_margin={wall_margin} "
                         "(each side must exceed 2 * wall_margin + 0.2 m)")
    if not (isinstance(dwell, Real) and 0 <= dwell < 1):
        raise ValueError(f"dwell={dwell!r} must lie in [0, 1)")
    for name, value in (("position_jitter", position_jitter), ("angle_jitter_deg", angle_jitter_deg)):
        if not (isinstance(value, Real) and value >= 0 and math.isfinite(value)):
            raise ValueError(f"{name}={value!r} must be a non-negative number")
    if not (isinstance(max_pitch_deg, Real) and 5 <= max_pitch_deg <= 85):
        raise ValueError(f"max_pitch_deg={max_pitch_deg!r} must lie in [5, 85] degrees")

    n = int(num_frames)
    centre = np.array([sx / 2, sy / 2])
    free = np.array([sx / 2 - wall_margin, sy / 2 - wall_margin])  # half-extent of the allowed box
    # the loop: an ellipse with random half-axes, wobbled by harmonics 2 and 3 (total amplitude <= 15%)
    axes = free * rng.uniform(0.55, 0.85, 2)
    amp = rng.uniform(0.0, 0.075, 2)
    phase_h = rng.uniform(0, 2 * np.pi, 2)
    start = rng.uniform(0, 2 * np.pi)
    direction = rng.choice([-1.0, 1.0])
    s = np.arange(n) / n if coverage == 1 else np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    phi = start + direction * 2 * np.pi * coverage * s
    radius = 1 + amp[0] * np.sin(2 * phi + phase_h[0]) + amp[1] * np.sin(3 * phi + phase_h[1])
    xy = centre + radius[:, None] * axes * np.stack([np.cos(phi), np.sin(phi)], 1)
    # the hand height drifts slowly (one to two oscillations over the walk) within the range
    mid, half = (low + high) / 2, (high - low) / 2
    drift = rng.uniform(0.5, 1.0) * half * np.sin(2 * np.pi * rng.uniform(1.0, 2.0) * s + rng.uniform(0, 2 * np.pi))
    eyes = np.concatenate([xy, (mid + drift)[:, None]], 1)
    jitter = _smooth_noise(rng, n, 6, sigma_frames=3.0)
    eyes = eyes + position_jitter * jitter[:, :3]
    eyes[:, 0] = np.clip(eyes[:, 0], wall_margin, sx - wall_margin)
    eyes[:, 1] = np.clip(eyes[:, 1], wall_margin, sy - wall_margin)
    eyes[:, 2] = np.clip(eyes[:, 2], low, high)

    # the gaze schedule: targets in bearing order along the walk, starting nearest the start bearing
    bearing = np.arctan2(targets[:, 1] - centre[1], targets[:, 0] - centre[0])
    ahead = np.mod(direction * (bearing - start) + np.pi / 8, 2 * np.pi)  # a little behind still counts as first
    order = np.argsort(ahead, kind="stable")
    visited = targets[order[:max(1, int(round(coverage * len(targets))))]]
    m = len(visited)
    progress = (np.arange(n) / max(n - 1, 1)) * m - 0.5  # in [-0.5, m - 0.5]; target k rests around k
    k0 = np.floor(progress).astype(int)
    frac = progress - k0
    blend = _smoothstep((frac - dwell / 2) / max(1 - dwell, 1e-9)) if dwell < 1 else np.zeros(n)
    a, b = visited[np.clip(k0, 0, m - 1)], visited[np.clip(k0 + 1, 0, m - 1)]

    def yaw_pitch(points):
        d = points - eyes
        return np.arctan2(d[:, 1], d[:, 0]), np.arctan2(d[:, 2], np.linalg.norm(d[:, :2], axis=1))

    yaw_a, pitch_a = yaw_pitch(a)
    yaw_b, pitch_b = yaw_pitch(b)
    turn = np.mod(yaw_b - yaw_a + np.pi, 2 * np.pi) - np.pi  # the shorter way round ...
    for i in range(1, n):  # ... but never flipping sides in the middle of one turn
        if k0[i] == k0[i - 1]:
            turn[i] += 2 * np.pi * np.round((turn[i - 1] - turn[i]) / (2 * np.pi))
    yaw = yaw_a + blend * turn
    pitch = pitch_a + blend * (pitch_b - pitch_a)
    jit = np.radians(angle_jitter_deg) * jitter[:, 3:]
    pitch = np.clip(pitch + jit[:, 1], -np.radians(max_pitch_deg), -np.radians(5.0))
    yaw = yaw + jit[:, 0]
    roll = jit[:, 2]
    poses = np.empty((n, 4, 4))
    for i in range(n):
        forward = np.array([np.cos(pitch[i]) * np.cos(yaw[i]), np.cos(pitch[i]) * np.sin(yaw[i]), np.sin(pitch[i])])
        T = look_at(eyes[i], eyes[i] + forward)
        c, s_ = np.cos(roll[i]), np.sin(roll[i])
        T[:3, :3] = T[:3, :3] @ np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])  # roll about the optical axis
        poses[i] = T
    return poses


# --------------------------------------------------------------------------------------- depth noise

class DepthNoise:
    """A depth-sensor noise model for Kinect-class structured-light sensors (Kinect v1, Structure
    sensor, PrimeSense), applied to perfect rendered depth with :meth:`apply`.

    In order, :meth:`apply`

    1. adds Gaussian noise along the ray with the axial noise model of Nguyen, Izadi and Lovell,
       "Modeling Kinect Sensor Noise for Improved 3D Reconstruction and Tracking" (3DIMPVT 2012):
       sigma(z, theta) = a + b (z - z0)^2 + c / sqrt(z) * theta^2 / (pi/2 - theta)^2 metres, with
       their fitted values a = 0.0012, b = 0.0019, z0 = 0.4 m, c = 0.0001 (z in metres, theta the
       angle between the ray and the surface normal): about 1.5 mm at 1 m, 8 mm at 2.5 m, 2.5 cm at 4 m,
       growing quickly towards grazing angles;
    2. quantises depth the way a disparity sensor does: disparity d = f B / z is rounded to steps of
       ``disparity_step`` pixels, so depth steps grow with z^2 (step ~ z^2 * step / (f B)). The values
       f = 580 px, B = 7.5 cm and 1/8-pixel disparity steps are those of the Kinect v1 analysed by
       Khoshelham and Oude Elberink, "Accuracy and Resolution of Kinect Depth Data for Indoor Mapping
       Applications" (Sensors 2012): steps of about 3 mm at 1 m, 2.6 cm at 3 m and 7 cm at 5 m, as they
       report;
    3. drops (sets to 0) the pixels that a real sensor fails to measure: the surface is seen more
       obliquely than ``max_incidence_deg``; the depth jumps to a 4-neighbour by more than
       ``edge_threshold`` times the nearer depth (occlusion edges, where the projector's pattern is
       shadowed or smeared), widened by ``edge_width`` pixels; out of the sensor's range
       [``min_depth``, ``max_depth``]; and a random ``dropout`` fraction of the rest.

    The grazing angle and the edges are judged on the input (clean) depth and normals. Lateral noise
    (the jitter of edges in the image plane in Nguyen et al.) is not modelled; the edge dropout stands
    in for most of its visible effect. All random draws come from the ``rng`` given to :meth:`apply`.

    Args:
        enabled: False turns the model off: :meth:`apply` returns the depth unchanged (float32); see
            :meth:`off`.
        sigma_base: a, the noise floor in metres (>= 0).
        sigma_quadratic: b, the quadratic growth with distance in metres per square metre (>= 0).
        sigma_ref_depth: z0, the depth of least noise in metres (>= 0).
        sigma_angle: c, the weight of the incidence-angle term in metres * sqrt(metre) (>= 0).
        focal_px: the sensor's focal length f in pixels at its native resolution (> 0); it sets the
            quantisation, independent of the resolution of the rendered image.
        baseline: the projector-camera baseline B in metres (> 0).
        disparity_step: the disparity resolution in pixels (> 0), or None for no quantisation.
        max_incidence_deg: pixels whose surface is seen at a larger angle between the ray and the
            normal are dropped, in (0, 90]; 90 keeps all. Needs normals.
        edge_threshold: relative depth jump |z_p - z_q| / min(z_p, z_q) between 4-neighbours above
            which both pixels are dropped (> 0), or None for no edge dropout.
        edge_width: extra pixels dropped around each edge (a square dilation of this radius), >= 0.
        min_depth, max_depth: the sensor's working range in metres (0 <= min_depth < max_depth);
            depths outside it are dropped. Kinect v1 measures from about 0.4 m (near mode) and its data
            is of little use beyond 4-5 m.
        dropout: probability of dropping any other valid pixel, in [0, 1).
    Raises:
        ValueError naming the parameter that is out of range.
    """

    def __init__(self, enabled: bool = True, sigma_base: float = 0.0012, sigma_quadratic: float = 0.0019,
                 sigma_ref_depth: float = 0.4, sigma_angle: float = 0.0001, focal_px: float = 580.0,
                 baseline: float = 0.075, disparity_step: float | None = 0.125, max_incidence_deg: float = 75.0,
                 edge_threshold: float | None = 0.05, edge_width: int = 0, min_depth: float = 0.4,
                 max_depth: float = 5.0, dropout: float = 0.005):
        if not isinstance(enabled, (bool, np.bool_)):
            raise ValueError(f"enabled={enabled!r} must be True or False")

        def number(name, value, low=None, high=None, low_open=False, high_open=False, optional=False):
            if optional and value is None:
                return None
            if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
                raise ValueError(f"{name}={value!r} must be a finite number")
            bad = (low is not None and (value <= low if low_open else value < low)) or \
                  (high is not None and (value >= high if high_open else value > high))
            if bad:
                lo = "-inf" if low is None else f"{low}"
                hi = "inf" if high is None else f"{high}"
                raise ValueError(f"{name}={value!r} must lie in {'(' if low_open else '['}{lo}, {hi}{')' if high_open else ']'}")
            return float(value)

        self.enabled = bool(enabled)
        self.sigma_base = number("sigma_base", sigma_base, 0.0)
        self.sigma_quadratic = number("sigma_quadratic", sigma_quadratic, 0.0)
        self.sigma_ref_depth = number("sigma_ref_depth", sigma_ref_depth, 0.0)
        self.sigma_angle = number("sigma_angle", sigma_angle, 0.0)
        self.focal_px = number("focal_px", focal_px, 0.0, low_open=True)
        self.baseline = number("baseline", baseline, 0.0, low_open=True)
        self.disparity_step = number("disparity_step", disparity_step, 0.0, low_open=True, optional=True)
        self.max_incidence_deg = number("max_incidence_deg", max_incidence_deg, 0.0, 90.0, low_open=True)
        self.edge_threshold = number("edge_threshold", edge_threshold, 0.0, low_open=True, optional=True)
        if isinstance(edge_width, bool) or not isinstance(edge_width, Integral) or edge_width < 0:
            raise ValueError(f"edge_width={edge_width!r} must be a non-negative integer")
        self.edge_width = int(edge_width)
        self.min_depth = number("min_depth", min_depth, 0.0)
        self.max_depth = number("max_depth", max_depth, 0.0, low_open=True)
        if self.min_depth >= self.max_depth:
            raise ValueError(f"min_depth={min_depth!r} must be smaller than max_depth={max_depth!r}")
        self.dropout = number("dropout", dropout, 0.0, 1.0, high_open=True)

    @classmethod
    def off(cls) -> "DepthNoise":
        """A model that changes nothing (``enabled=False``): perfect depth, for comparisons."""
        return cls(enabled=False)

    def __repr__(self) -> str:
        keys = ("enabled", "sigma_base", "sigma_quadratic", "sigma_ref_depth", "sigma_angle", "focal_px", "baseline",
                "disparity_step", "max_incidence_deg", "edge_threshold", "edge_width", "min_depth", "max_depth",
                "dropout")
        return f"DepthNoise({', '.join(f'{k}={getattr(self, k)!r}' for k in keys)})"

    def sigma(self, z, theta=0.0):
        """Axial noise standard deviation (metres) at depth ``z`` (m) and incidence angle ``theta``
        (radians, in [0, pi/2)), Nguyen et al. 2012; arrays broadcast."""
        z = np.asarray(z, dtype=np.float64)
        theta = np.minimum(np.asarray(theta, dtype=np.float64), np.radians(89.0))
        angular = self.sigma_angle / np.sqrt(np.maximum(z, 1e-6)) * theta ** 2 / (np.pi / 2 - theta) ** 2
        return self.sigma_base + self.sigma_quadratic * (z - self.sigma_ref_depth) ** 2 + angular

    def quantise(self, z):
        """Depth (m) rounded to the nearest disparity step: z -> f B / (round(f B / (z s)) s); 0 stays 0."""
        z = np.asarray(z, dtype=np.float64)
        if self.disparity_step is None:
            return z.copy()
        fb = self.focal_px * self.baseline
        with np.errstate(divide="ignore", invalid="ignore"):
            steps = np.round(fb / (z * self.disparity_step))
            out = np.where((z > 0) & (steps > 0), fb / (steps * self.disparity_step), 0.0)
        return out

    def incidence(self, normal, K, cam_to_world):
        """(H, W) angle in radians between each pixel's viewing ray and the world-frame ``normal``
        (H, W, 3) (either orientation); pi/2 where the normal is zero (no hit)."""
        K = check_intrinsics(K)
        T = check_pose(cam_to_world)
        h, w = normal.shape[:2]
        dirs = _ray_directions(K, T, w, h).reshape(h, w, 3)
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        length = np.linalg.norm(normal, axis=-1)
        cos = np.abs(np.einsum("hwc,hwc->hw", dirs, normal)) / np.maximum(length, 1e-12)
        return np.where(length > 0, np.arccos(np.clip(cos, 0.0, 1.0)), np.pi / 2)

    def edge_mask(self, depth):
        """(H, W) bool: pixels at a depth discontinuity (relative jump to a valid 4-neighbour above
        ``edge_threshold``), dilated by ``edge_width``. All False without an edge threshold."""
        depth = np.asarray(depth, dtype=np.float64)
        edge = np.zeros(depth.shape, dtype=bool)
        if self.edge_threshold is None:
            return edge
        for axis in (0, 1):
            a = depth[:-1] if axis == 0 else depth[:, :-1]
            b = depth[1:] if axis == 0 else depth[:, 1:]
            with np.errstate(divide="ignore", invalid="ignore"):
                jump = (a > 0) & (b > 0) & (np.abs(a - b) > self.edge_threshold * np.minimum(a, b))
            if axis == 0:
                edge[:-1] |= jump
                edge[1:] |= jump
            else:
                edge[:, :-1] |= jump
                edge[:, 1:] |= jump
        r = self.edge_width
        if r:
            padded = np.pad(edge, r)
            grown = np.zeros_like(edge)
            for dv in range(2 * r + 1):
                for du in range(2 * r + 1):
                    grown |= padded[dv:dv + edge.shape[0], du:du + edge.shape[1]]
            edge = grown
        return edge

    def apply(self, depth, normal=None, K=None, cam_to_world=None, rng=0) -> np.ndarray:
        """A noisy copy of a perfect depth map.

        Args:
            depth: (H, W) depth in metres along z (0, negative, NaN, inf = no measurement).
            normal: optional (H, W, 3) world-frame surface normals (``MeshScene.render(...)["normal"]``);
                with ``K`` and ``cam_to_world`` it gives each pixel's incidence angle (angle-dependent
                noise and grazing-angle dropout). Without it every surface counts as seen head-on.
            K: (3, 3) intrinsics of the depth map; needed with ``normal``.
            cam_to_world: (4, 4) pose of the depth map; needed with ``normal``.
            rng: numpy Generator or a non-negative integer seed.
        Returns:
            (H, W) float32 noisy depth in metres, 0 where the sensor gives no measurement. With the
            model off, the (validated) input depth unchanged.
        Raises:
            ValueError naming the argument with a wrong shape or type.
        """
        depth = check_depth(depth)
        rng = _as_rng(rng)
        theta = np.zeros(depth.shape)
        if normal is not None:
            normal = np.asarray(normal, dtype=np.float64)
            if normal.shape != depth.shape + (3,):
                raise ValueError(f"normal must have shape {depth.shape + (3,)} to match depth, got {normal.shape}")
            if K is None or cam_to_world is None:
                raise ValueError("K and cam_to_world must be given with normal (to know each pixel's ray)")
            theta = self.incidence(np.nan_to_num(normal), K, cam_to_world)
        elif K is not None:
            check_intrinsics(K)
        if cam_to_world is not None:
            check_pose(cam_to_world)
        if not self.enabled:
            return depth
        valid = depth > 0
        z = depth.astype(np.float64)
        noise = rng.standard_normal(z.shape) * self.sigma(np.where(valid, z, 1.0), theta)
        noisy = np.where(valid, z + noise, 0.0)
        noisy = self.quantise(np.maximum(noisy, 0.0))
        keep = valid & (noisy > 0)
        if normal is not None:
            keep &= theta <= np.radians(self.max_incidence_deg)
        keep &= ~self.edge_mask(depth)
        keep &= (z >= self.min_depth) & (z <= self.max_depth)
        if self.dropout > 0:
            keep &= rng.random(z.shape) >= self.dropout
        return np.where(keep, noisy, 0.0).astype(np.float32)
