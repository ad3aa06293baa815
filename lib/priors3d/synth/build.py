"""Scan assembly: turn one synthetic room into a :class:`~priors3d.data.scan.Scan`.

:func:`build_scan` plays the whole capture and annotation pipeline of a real dataset on a synthetic
room (Section 4.5.1 of the dissertation describes the data the models consume):

1. **Capture.** The room of a :class:`~priors3d.synth.rooms.SceneSpec` is built, a virtual person walks
   through it with a hand-held depth sensor (:func:`~priors3d.synth.scanner.scan_trajectory`, looking
   at the objects' box centres in turn), and every pose is rendered to depth, colour and labels. With
   ``config.noise`` the depth is corrupted by :class:`~priors3d.synth.scanner.DepthNoise` (its default,
   Kinect-like parameters); that noisy depth is what gets fused and stored.
2. **Reconstruction.** The frames are fused into a TSDF (:class:`~priors3d.fusion.TSDFVolume`, a
   truncation of ``config.trunc_voxels``, 3 as in Section 4.5.1) on a grid that covers the room
   interior plus ``config.margin_voxels`` on every side, so that the floor (z = 0) and the inner wall
   faces have voxels on both sides of them (a zero crossing). The grid's origin is at
   ``-margin_voxels * voxel_size`` on every axis, so the floor and the walls at x = 0 and y = 0 lie
   exactly on voxel faces.
3. **Surface labels.** A voxel is an *observed surface voxel* when ``weight > 0`` and
   ``|tsdf| < 1`` (its centre lies within one voxel of the fused surface). Each one takes the labels
   of the nearest mesh of the room (one closest-point query against all meshes at once): semantic 1
   (wall) or 2 (floor) with instance 0 for the room shell, the object's class and instance for a piece
   of furniture. A surface voxel whose nearest mesh is farther than ``config.label_distance_voxels``
   (noise, fusion artefacts) stays unlabelled (0, 0).
4. **Amodal annotations**, per object:

   - *box*: the bounds of the object's mesh (metres, float32), the complete extent whether seen or not;
   - *complete mask*: the voxels occupied by the object's full geometry, defined as the **union** of
     (a) its solid occupancy (:func:`~priors3d.representations.mesh_to_occupancy`: voxel centres inside
     the closed mesh) and (b) the voxels its surface passes through (found from dense, seeded surface
     samples, at least ``config.surface_samples_per_voxel`` per voxel-sized patch of surface). Part (b)
     keeps parts thinner than a voxel (table tops, display panels, chair legs), which (a) alone would
     lose at these voxel sizes; it also means a complete voxel's centre can lie up to half a voxel
     outside the box (the voxel still touches the box, as :class:`Scan` requires);
   - *visible mask*: the complete-mask voxels that are observed surface voxels labelled with this
     object. It is a subset of the complete mask by construction; the solid interior is never
     "visible", and nor is any surface the sensor never saw (backs against walls, undersides, tops
     above eye level), so completeness = visible / complete is below 1.

   Objects whose complete mask is empty are dropped and the rest renumbered 1..M in spec order;
   ``meta["source_instance_ids"]`` maps each row back to the spec's object (instance id = index + 1).
5. **Frames and point clouds.** The scan keeps every frame's (noisy) depth, colour and pose and the
   intrinsics. For Contrastive Scene Contexts every ``point_frame_stride``-th frame (0, k, 2k, ...) is
   back-projected to world coordinates and voxel-downsampled at ``point_voxel_size`` (the mean of the
   points in each occupied cell, cells in sorted order; :func:`~priors3d.geometry.frame_point_clouds`);
   the other frames own no points (empty ranges of ``point_offsets``).

Everything is seeded: the same ``(spec, config, seed)`` gives identical arrays and, through
:func:`~priors3d.data.scan.save_scan`, identical bytes. Per-stage wall-clock timings change from run to
run, so they enter ``meta`` only on request (``record_timings=True``).

Presets (:data:`PRESETS`) scale the dissertation's data down for a CPU: it uses 4.69 cm voxels and
328 x 256 colour images (Sections 3.4 and 4.5.1); ``"compact"`` uses 8 cm voxels, 192 x 144 images and
40 frames with rooms of at most 6 x 6 m (grid at most 79 x 79 x 39 voxels), ``"tiny"`` 12 cm voxels,
96 x 72 images and 16 frames with rooms of at most 4.5 x 4.5 m, for tests and ``data_small``.
``"lookalike"`` is compact with every bookshelf built in a cabinet's shape (``ScanConfig.lookalike``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields, replace
from numbers import Integral, Real

import numpy as np
import open3d as o3d

from ..data.scan import Scan
from ..fusion import TSDFVolume
from ..geometry import VoxelGrid, frame_point_clouds
from ..representations import mesh_to_occupancy, sample_surface
from .furniture import LOOKALIKES
from .rooms import ROOM_SIZE_RANGE, SceneSpec, build_room, sample_room
from .scanner import DepthNoise, kinect_intrinsics, scan_trajectory, scene_from_objects

__all__ = ["ScanConfig", "PRESETS", "LOOKALIKE_SHAPES", "scan_grid", "sample_scan_room", "build_scan"]


@dataclass(frozen=True)
class ScanConfig:
    """How a room is scanned and annotated; JSON-serialisable (:meth:`to_dict` / :meth:`from_dict`).

    The dissertation's data (Section 3.4 for 3D-SIS, Section 4.5.1 for RevealNet) uses voxels of
    about 4.69 cm, a truncation of 3 voxels and 328 x 256 colour images; the presets in
    :data:`PRESETS` coarsen this so
    that a scan is built in a second or two on a laptop CPU.

    Attributes:
        voxel_size: TSDF voxel edge in metres (dissertation: 0.0469).
        trunc_voxels: TSDF truncation in voxels (dissertation: 3).
        image_size: (width, height) of the rendered frames in pixels (dissertation: 328 x 256). The
            camera is :func:`~priors3d.synth.scanner.kinect_intrinsics` at that size.
        num_frames: frames rendered along the trajectory.
        coverage: fraction of the walking loop covered, in (0, 1] (see ``scan_trajectory``).
        noise: corrupt the depth with :class:`DepthNoise` (default parameters) when True; perfect
            depth when False.
        margin_voxels: voxels added around the room interior on every side (>= 1, so that the floor
            and walls have voxels behind them).
        room_size_range: (min, max) interior side in metres that :func:`sample_scan_room` draws from,
            within :data:`~priors3d.synth.rooms.ROOM_SIZE_RANGE`; it bounds the grid size.
            :func:`build_scan` itself accepts any room.
        point_frame_stride: every k-th frame gets a point cloud (k >= 1).
        point_voxel_size: cell size in metres of the voxel downsampling of each frame's points.
        label_distance_voxels: an observed surface voxel is labelled with the nearest mesh only when
            that mesh is at most this many voxels from its centre.
        surface_samples_per_voxel: surface samples per voxel-face area (voxel_size^2) of an object's
            surface, used to find the voxels the surface passes through.
        lookalike: build every bookshelf with a cabinet's shape and sizes, in wood colours
            (:data:`~priors3d.synth.furniture.LOOKALIKES`), so that the two classes differ only in
            colour. :meth:`to_dict` leaves it out while False, so the stored configuration of the
            standard presets is the one they had before the option existed.
    """

    voxel_size: float = 0.08
    trunc_voxels: float = 3.0
    image_size: tuple = (192, 144)
    num_frames: int = 40
    coverage: float = 1.0
    noise: bool = True
    margin_voxels: int = 2
    room_size_range: tuple = (3.0, 6.0)
    point_frame_stride: int = 4
    point_voxel_size: float = 0.04
    label_distance_voxels: float = 1.5
    surface_samples_per_voxel: float = 8.0
    lookalike: bool = False

    def __post_init__(self):
        def positive(name, integer=False, low=0.0):
            value = getattr(self, name)
            ok = (isinstance(value, Integral) if integer else isinstance(value, Real)) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or value < low or (low == 0.0 and value <= 0):
                kind = "integer" if integer else "number"
                raise ValueError(f"ScanConfig.{name}={value!r} must be a finite {kind} "
                                 f"{'> 0' if low == 0.0 else f'>= {low}'}")
            object.__setattr__(self, name, int(value) if integer else float(value))

        for name in ("voxel_size", "trunc_voxels", "point_voxel_size", "label_distance_voxels",
                     "surface_samples_per_voxel"):
            positive(name)
        for name in ("num_frames", "point_frame_stride"):
            positive(name, integer=True, low=1)
        positive("margin_voxels", integer=True, low=1)
        if not (isinstance(self.coverage, Real) and 0 < self.coverage <= 1):
            raise ValueError(f"ScanConfig.coverage={self.coverage!r} must lie in (0, 1]")
        object.__setattr__(self, "coverage", float(self.coverage))
        for name in ("noise", "lookalike"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"ScanConfig.{name}={getattr(self, name)!r} must be True or False")
            object.__setattr__(self, name, bool(getattr(self, name)))
        size = tuple(self.image_size) if isinstance(self.image_size, (tuple, list)) else ()
        if len(size) != 2 or not all(isinstance(s, Integral) and not isinstance(s, bool) and s >= 8 for s in size):
            raise ValueError(f"ScanConfig.image_size={self.image_size!r} must be (width, height), integers >= 8")
        object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))
        rr = tuple(self.room_size_range) if isinstance(self.room_size_range, (tuple, list)) else ()
        lo, hi = ROOM_SIZE_RANGE
        if len(rr) != 2 or not all(isinstance(r, Real) for r in rr) or not lo <= rr[0] <= rr[1] <= hi:
            raise ValueError(f"ScanConfig.room_size_range={self.room_size_range!r} must be (min, max) "
                             f"with {lo} <= min <= max <= {hi} metres")
        object.__setattr__(self, "room_size_range", (float(rr[0]), float(rr[1])))

    def to_dict(self) -> dict:
        """Plain JSON types (tuples become lists); :meth:`from_dict` inverts it."""
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        d["room_size_range"] = list(self.room_size_range)
        if not self.lookalike:
            del d["lookalike"]
        return d

    @classmethod
    def from_dict(cls, data: dict) -> "ScanConfig":
        """Inverse of :meth:`to_dict`; raises ValueError naming unknown keys (missing keys take defaults)."""
        if not isinstance(data, dict):
            raise ValueError(f"data must be a dict, got {type(data).__name__}")
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"data: unknown ScanConfig keys {sorted(unknown)}")
        data = dict(data)
        for key in ("image_size", "room_size_range"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)


#: The standard configurations. ``"compact"``: the synthetic training data (a 6 x 6 x 2.8 m room
#: gives a 79 x 79 x 39 grid). ``"tiny"``: a very small, fast scan for tests and ``data_small``.
#: ``"lookalike"``: compact scans in which bookshelves have the cabinets' shape (``ScanConfig.lookalike``),
#: for the experiment of docs/3d-sis.md section 7 (does colour help detection when geometry cannot tell
#: two classes apart?).
PRESETS = {
    "compact": ScanConfig(voxel_size=0.08, image_size=(192, 144), num_frames=40, margin_voxels=2,
                          room_size_range=(3.0, 6.0), point_frame_stride=4, point_voxel_size=0.04),
    "tiny": ScanConfig(voxel_size=0.12, image_size=(96, 72), num_frames=16, margin_voxels=2,
                       room_size_range=(3.0, 4.5), point_frame_stride=4, point_voxel_size=0.08),
}
PRESETS["lookalike"] = replace(PRESETS["compact"], lookalike=True)
#: ``"dense-clouds"``: compact scans whose frame clouds are downsampled at 2 cm, Section 5.6's quantisation,
#: instead of 4 cm: about 4x the points per frame (a pair has about 4,600 voxel matches against 1,200), for
#: Contrastive Scene Contexts with more sampled matches than the 4 cm clouds hold (docs/csc.md section 10).
PRESETS["dense-clouds"] = replace(PRESETS["compact"], point_voxel_size=0.02)


#: The shapes that ``ScanConfig.lookalike`` gives to classes: every pair of
#: :data:`~priors3d.synth.furniture.LOOKALIKES` (a bookshelf built as a cabinet).
LOOKALIKE_SHAPES = {class_name: shape for class_name, shape in LOOKALIKES}


def scan_grid(spec: SceneSpec, config: ScanConfig) -> VoxelGrid:
    """The grid of a scan: the room interior ``[0, sx] x [0, sy] x [0, height]`` grown by
    ``config.margin_voxels`` voxels on every side, origin at ``-margin * voxel_size`` per axis."""
    m = config.margin_voxels * config.voxel_size
    (sx, sy), sz = spec.size, spec.height
    return VoxelGrid.from_bounds((-m, -m, -m), (sx + m, sy + m, sz + m), config.voxel_size)


def sample_scan_room(seed: int, config: ScanConfig, num_objects=(4, 12), classes=None) -> SceneSpec:
    """A room for ``config``: side lengths uniform in ``config.room_size_range`` (drawn from ``seed``),
    then :func:`~priors3d.synth.rooms.sample_room` with that fixed size and the same seed (and, with
    ``config.lookalike``, the shapes of :data:`LOOKALIKE_SHAPES`)."""
    if isinstance(seed, bool) or not isinstance(seed, Integral) or seed < 0:
        raise ValueError(f"seed={seed!r} must be a non-negative integer")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5CA1E]))
    lo, hi = config.room_size_range
    size = tuple(round(float(s), 3) for s in rng.uniform(lo, hi, 2))
    shapes = LOOKALIKE_SHAPES if config.lookalike else None
    return sample_room(int(seed), num_objects, size=size, classes=classes, shapes=shapes)


def _complete_mask(mesh, grid: VoxelGrid, samples_per_voxel: float, seed: int) -> np.ndarray:
    """Solid occupancy of ``mesh`` united with the voxels its surface passes through, (X, Y, Z) bool."""
    mask = np.zeros(grid.shape, dtype=bool)
    lower, upper = np.asarray(mesh.bounds[0]), np.asarray(mesh.bounds[1])
    start, stop = grid.index_window(lower, upper)
    if (stop <= start).any():
        return mask
    sub = grid.crop(start, stop)
    local = mesh_to_occupancy(mesh, sub)
    n = int(min(max(256, math.ceil(samples_per_voxel * mesh.area / grid.voxel_size ** 2)), 400_000))
    points = sample_surface(mesh, n, seed=seed)[0]
    idx = sub.voxel_index(points)
    idx = idx[sub.contains_index(idx)]
    local[tuple(idx.T)] = True
    mask[start[0]:stop[0], start[1]:stop[1], start[2]:stop[2]] = local
    return mask


def build_scan(spec: SceneSpec, config: ScanConfig, seed: int, name: str, *,
               record_timings: bool = False) -> Scan:
    """Scan one room and annotate it (see the module docstring for each step and definition).

    Args:
        spec: the room (:func:`sample_scan_room` or :func:`~priors3d.synth.rooms.sample_room`).
        config: a :class:`ScanConfig`, e.g. ``PRESETS["compact"]``.
        seed: non-negative int; seeds the trajectory and the depth noise (independent streams).
        name: the scan's name, e.g. ``"synth_00042"``.
        record_timings: add ``meta["timings_s"]`` (seconds per stage). Off by default, because the
            timings differ between runs and would make the saved bytes differ.
    Returns:
        a validated :class:`~priors3d.data.scan.Scan` with frames, per-frame point clouds and
        ``meta`` = ``{"generator", "scene_spec", "config", "seed", "source_instance_ids"}``
        (+ ``"timings_s"``).
    Raises:
        TypeError / ValueError for a wrong spec, config, seed or name.
    """
    if not isinstance(spec, SceneSpec):
        raise TypeError(f"spec must be a SceneSpec, got {type(spec).__name__}")
    if not isinstance(config, ScanConfig):
        raise TypeError(f"config must be a ScanConfig, got {type(config).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, Integral) or seed < 0:
        raise ValueError(f"seed={seed!r} must be a non-negative integer")
    if not isinstance(name, str) or not name:
        raise ValueError(f"name={name!r} must be a non-empty string")
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str):
        nonlocal clock
        now = time.perf_counter()
        timings[stage] = round(now - clock, 4)
        clock = now

    # 1. capture -----------------------------------------------------------------------------------
    objects = build_room(spec)
    scene = scene_from_objects(objects)
    (sx, sy), sz = spec.size, spec.height
    traj_seq, noise_seq = np.random.SeedSequence(int(seed)).spawn(2)
    targets = np.array([m.mesh.bounds.mean(0) for m in objects if m.instance_id > 0]).reshape(-1, 3)
    if len(targets) == 0:  # an empty room: look at the floor in the middle
        targets = np.array([[sx / 2, sy / 2, 0.0]])
    poses = scan_trajectory((sx, sy, sz), targets, config.num_frames, np.random.default_rng(traj_seq),
                            coverage=config.coverage)
    width, height = config.image_size
    K = kinect_intrinsics(width, height)
    noise = DepthNoise() if config.noise else DepthNoise.off()
    noise_rng = np.random.default_rng(noise_seq)
    grid = scan_grid(spec, config)
    volume = TSDFVolume(grid, trunc_voxels=config.trunc_voxels)
    n = len(poses)
    depth = np.zeros((n, height, width), np.float32)
    color = np.zeros((n, height, width, 3), np.uint8)
    lap("setup")
    render_s = fuse_s = 0.0
    for i, pose in enumerate(poses):
        t0 = time.perf_counter()
        view = scene.render(K, pose, width, height)
        depth[i] = noise.apply(view["depth"], view["normal"], K, pose, rng=noise_rng)
        color[i] = view["color"]
        t1 = time.perf_counter()
        volume.integrate(depth[i], K, pose)
        fuse_s += time.perf_counter() - t1
        render_s += t1 - t0
    timings["render"], timings["fuse"] = round(render_s, 4), round(fuse_s, 4)
    clock = time.perf_counter()
    tsdf = volume.tsdf.cpu().numpy().astype(np.float32)
    weight = volume.weight.cpu().numpy().astype(np.float32)

    # 3. surface labels from the nearest mesh ----------------------------------------------------
    surface = (weight > 0) & (np.abs(tsdf) < 1.0)
    idx = np.argwhere(surface)
    raw_instance = np.zeros(grid.shape, np.int32)  # spec instance ids (before renumbering)
    semantic = np.zeros(grid.shape, np.uint8)
    if len(idx):
        rc = o3d.t.geometry.RaycastingScene()
        for obj in objects:
            rc.add_triangles(o3d.core.Tensor(np.asarray(obj.mesh.vertices, np.float32)),
                             o3d.core.Tensor(np.asarray(obj.mesh.faces, np.uint32)))
        centres = grid.index_centers(idx)
        closest = rc.compute_closest_points(o3d.core.Tensor(centres.astype(np.float32)))
        gid = closest["geometry_ids"].numpy().astype(np.int64)
        dist = np.linalg.norm(closest["points"].numpy().astype(np.float64) - centres, axis=1)
        keep = dist <= config.label_distance_voxels * config.voxel_size
        sem_lut = np.array([o.semantic_id for o in objects], np.int64)
        inst_lut = np.array([o.instance_id for o in objects], np.int64)
        idx, gid = idx[keep], gid[keep]
        semantic[tuple(idx.T)] = sem_lut[gid]
        raw_instance[tuple(idx.T)] = inst_lut[gid]
    lap("labels")

    # 4. amodal annotations ----------------------------------------------------------------------
    classes, boxes, completes, visibles, source_ids = [], [], [], [], []
    for obj in objects:
        if obj.instance_id <= 0:
            continue
        complete = _complete_mask(obj.mesh, grid, config.surface_samples_per_voxel, seed=obj.instance_id)
        if not complete.any():
            continue
        completes.append(complete)
        visibles.append(complete & (raw_instance == obj.instance_id))
        classes.append(obj.semantic_id)
        boxes.append(np.asarray(obj.mesh.bounds, np.float64).reshape(6))
        source_ids.append(int(obj.instance_id))
    lut = np.zeros(len(objects) + 1, np.int16)  # spec instance id -> row id 1..M (0 for dropped)
    for row, src in enumerate(source_ids):
        lut[src] = row + 1
    instance = lut[raw_instance]
    lap("annotations")

    # 5. per-frame point clouds ------------------------------------------------------------------
    points, offsets = frame_point_clouds(depth, K, poses, config.point_frame_stride, config.point_voxel_size)
    lap("points")

    meta = {
        "generator": "priors3d.synth.build",
        "scene_spec": spec.to_dict(),
        "config": config.to_dict(),
        "seed": int(seed),
        "source_instance_ids": source_ids,
    }
    scan = Scan.from_full_masks(
        name, grid, tsdf, weight, semantic, instance,
        np.array(classes, np.int32).reshape(-1), np.array(boxes, np.float32).reshape(-1, 6),
        completes, visibles,
        depth=depth, color=color, poses=np.ascontiguousarray(poses, np.float64), intrinsics=K.astype(np.float64),
        points=points, point_offsets=offsets, meta=meta,
    )
    lap("assemble")
    if record_timings:
        timings["total"] = round(sum(timings.values()), 4)
        scan.meta["timings_s"] = timings
    return scan
