"""One ScanNet scene folder in, one validated :class:`~priors3d.data.scan.Scan` out.

:func:`scannet_scene_files` finds a scene's files, :func:`scan_from_scannet` reads and fuses them,
built the way the synthetic scans are (:mod:`priors3d.synth.build`). Because ScanNet has no complete
object geometry (that needs Scan2CAD's CAD alignments), its complete masks equal its visible masks.

Where the files are (ScanNet's download script lays them out so):

- ``<root>/scans/<scene>/`` (training and validation scenes) holds ``<scene>.sens``, ``<scene>.txt``,
  ``<scene>_vh_clean_2.ply``, ``<scene>_vh_clean_2.0.010000.segs.json`` and
  ``<scene>.aggregation.json`` (the v2 release names it ``<scene>_vh_clean.aggregation.json``);
- ``<root>/scans_test/<scene>/`` (test scenes) holds the ``.sens``, the ``.txt`` and the mesh, but no
  annotation files: such a scene loads without labels (see :func:`scan_from_scannet`);
- ``<root>/scannetv2-labels.combined.tsv`` is the label map; it is looked for in the scene folder,
  then in every folder above it up to the filesystem root, unless ``label_map_path`` names it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ...classes import CLASSES
from ...fusion import TSDFVolume
from ...geometry import VoxelGrid, check_pose, frame_point_clouds, transform_points
from ..scan import Scan
from .annotations import (instance_labels, read_aggregation, read_axis_alignment, read_label_map, read_mesh,
                          read_segments)
from .errors import ScanNetFormatError
from .sens import SensFrame, _check_skip, iter_sens_frames, read_sens_header

__all__ = ["LABEL_MAP_NAME", "ScanNetScene", "scannet_scene_files", "scan_from_scannet"]

LABEL_MAP_NAME = "scannetv2-labels.combined.tsv"


class ScanNetScene(NamedTuple):
    """The files of one ScanNet scene folder (see :func:`scannet_scene_files`).

    ``segments``, ``aggregation`` and ``label_map`` are None for a scene without annotation files (a
    test scene, :attr:`annotated` False); ``info`` (``<scene>.txt``) is None when the folder has none.
    """

    name: str
    sens: Path
    mesh: Path
    segments: Path | None
    aggregation: Path | None
    label_map: Path | None
    info: Path | None

    @property
    def annotated(self) -> bool:
        """True when the scene has its segments, aggregation and label map (a training scene)."""
        return self.aggregation is not None


def _need(path: Path, what: str) -> Path:
    if not path.is_file():
        raise ScanNetFormatError(f"{path}: missing {what} file (expected {path.name} in {path.parent})")
    return path


def _find_label_map(scene_dir: Path) -> Path:
    """``scannetv2-labels.combined.tsv`` in ``scene_dir`` or the nearest folder above it (up to the
    filesystem root); raises ScanNetFormatError listing every folder searched when there is none."""
    start = Path(os.path.abspath(scene_dir))  # absolute, symbolic links kept as the user named them
    searched = [start, *start.parents]
    for folder in searched:
        if (folder / LABEL_MAP_NAME).is_file():
            return folder / LABEL_MAP_NAME
    raise ScanNetFormatError(
        f"{scene_dir}: missing label map file {LABEL_MAP_NAME}; looked in {', '.join(map(str, searched))}. "
        f"Pass label_map_path=<path of {LABEL_MAP_NAME}> (it ships in the root of the ScanNet download)")


def scannet_scene_files(scene_dir, label_map_path=None) -> ScanNetScene:
    """Locate the files of a ScanNet scene folder ``sceneXXXX_XX/`` (named after the folder).

    Always needed: ``<scene>.sens`` and ``<scene>_vh_clean_2.ply``. Optional: ``<scene>.txt`` (its
    ``axisAlignment``). The annotations are ``<scene>_vh_clean_2.0.010000.segs.json``,
    ``<scene>.aggregation.json`` (or, as in the ScanNet v2 release, ``<scene>_vh_clean.aggregation.json``)
    and the label map: ``label_map_path`` when given, else ``scannetv2-labels.combined.tsv`` in the
    scene folder or the nearest folder above it, up to the filesystem root (ScanNet's download puts it
    in ``<root>/``, beside ``scans/``). A folder without any of the segments and aggregation files is
    a scene without annotations (``scans_test``): its ``segments``, ``aggregation`` and ``label_map``
    are None and no label map is looked for (a given ``label_map_path`` must still exist).

    Raises ScanNetFormatError naming the first file that is missing (for the label map: every folder
    searched, and the argument to pass), or a folder that is not a directory.
    """
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise ScanNetFormatError(f"{scene_dir}: missing scene folder (expected a directory sceneXXXX_XX)")
    name = scene_dir.name
    sens = _need(scene_dir / f"{name}.sens", "RGB-D stream")
    mesh = _need(scene_dir / f"{name}_vh_clean_2.ply", "mesh")
    info = scene_dir / f"{name}.txt"
    info = info if info.is_file() else None
    label_map = None if label_map_path is None else _need(Path(label_map_path), "label map")
    segs = scene_dir / f"{name}_vh_clean_2.0.010000.segs.json"
    agg_candidates = [scene_dir / f"{name}.aggregation.json", scene_dir / f"{name}_vh_clean.aggregation.json"]
    agg = next((p for p in agg_candidates if p.is_file()), None)
    if agg is None and not segs.is_file():  # a test scene: no annotations at all
        return ScanNetScene(name, sens, mesh, None, None, None, info)
    _need(segs, "segments")
    if agg is None:
        raise ScanNetFormatError(f"{agg_candidates[0]}: missing aggregation file (expected "
                                 f"{agg_candidates[0].name} or {agg_candidates[1].name} in {scene_dir})")
    return ScanNetScene(name, sens, mesh, segs, agg, label_map or _find_label_map(scene_dir), info)


def _scaled_intrinsics(K: np.ndarray, src_size, dst_size) -> np.ndarray:
    """Intrinsics of an image resized from ``src_size`` to ``dst_size`` ((width, height) each).

    Integer pixel coordinates are pixel centres (as :func:`~priors3d.synth.scanner.kinect_intrinsics`),
    so ``u' + 0.5 = (u + 0.5) * s``: ``f' = f s`` and ``c' = (c + 0.5) s - 0.5`` per axis."""
    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    out = K.copy()
    out[0, 0], out[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    out[0, 2], out[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    return out


def _resize_nearest(image: np.ndarray, size) -> np.ndarray:
    """Nearest-neighbour resize of an (H, W, ...) image to ``size`` = (width, height), pixel centres aligned."""
    h, w = image.shape[:2]
    rows = np.minimum(((np.arange(size[1]) + 0.5) * h / size[1]).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(size[0]) + 0.5) * w / size[0]).astype(np.int64), w - 1)
    return image[rows[:, None], cols[None, :]]


def _color_lookup(K_color: np.ndarray, K_out: np.ndarray, color_size, out_size):
    """Pixel (rows, cols) of the colour image seen by each output pixel, and where it exists.

    The colour and depth cameras of ScanNet share their centre and axes (identity extrinsics in the
    released .sens files), so the two images differ only by their pinhole matrices: the output pixel
    ``(u, v)`` looks along the ray ``K_out^-1 (u, v, 1)``, which the colour camera images at
    ``K_color K_out^-1 (u, v, 1)``; the nearest colour pixel is taken (0 = black outside the image)."""
    u = np.arange(out_size[0], dtype=np.float64)
    v = np.arange(out_size[1], dtype=np.float64)
    uc = (u - K_out[0, 2]) / K_out[0, 0] * K_color[0, 0] + K_color[0, 2]
    vc = (v - K_out[1, 2]) / K_out[1, 1] * K_color[1, 1] + K_color[1, 2]
    cols, rows = np.rint(uc).astype(np.int64), np.rint(vc).astype(np.int64)
    ok_c = (cols >= 0) & (cols < color_size[0])
    ok_r = (rows >= 0) & (rows < color_size[1])
    return np.clip(rows, 0, color_size[1] - 1), np.clip(cols, 0, color_size[0] - 1), ok_r[:, None] & ok_c[None, :]


def _frame_pose_ok(frame: SensFrame) -> bool:
    """True when the frame's (4, 4) pose is a finite rigid transform (ScanNet stores -inf where
    tracking was lost)."""
    if not frame.valid:
        return False
    try:
        check_pose(frame.cam_to_world)
    except ValueError:
        return False
    return True


class _Frames(NamedTuple):
    """The kept frames (N of them, H x W pixels each)."""

    depth: np.ndarray  # (N, H, W) float32 metres, 0 = no measurement
    color: np.ndarray  # (N, H, W, 3) uint8 RGB on the depth camera's pixels
    poses: np.ndarray  # (N, 4, 4) float64 camera-to-world, as stored (then aligned by _align)
    K: np.ndarray  # (3, 3) float64 intrinsics of the (resized) depth camera
    size: tuple  # (W, H)
    indices: list  # N frame indices in the .sens
    skipped: list  # indices read but dropped for an invalid pose


def _read_frames(sens_path: Path, frame_skip: int, max_frames, image_size) -> _Frames:
    """Step 1: frames ``0, k, 2k, ...`` with a usable pose (at most ``max_frames``), on the depth
    camera's pixels (resized by nearest neighbour to ``image_size`` = (W, H) when given), colour
    resampled onto them. Returns :class:`_Frames`; ValueError when no frame has a usable pose."""
    header = read_sens_header(sens_path)
    K_depth, K_color = header.K_depth, header.K_color
    depth_size = (header.depth_width, header.depth_height)
    out_size = image_size or depth_size
    K = _scaled_intrinsics(K_depth, depth_size, out_size) if out_size != depth_size else K_depth.copy()
    rows, cols, inside = _color_lookup(K_color, K, (header.color_width, header.color_height), out_size)
    depths, colors, poses, kept, skipped = [], [], [], [], []
    for frame in iter_sens_frames(sens_path, frame_skip=frame_skip):
        if max_frames is not None and len(kept) >= max_frames:
            break
        if not _frame_pose_ok(frame):
            skipped.append(frame.index)
            continue
        d = frame.depth if out_size == depth_size else _resize_nearest(frame.depth, out_size)
        c = frame.color[rows[:, None], cols[None, :]]
        c[~inside] = 0
        depths.append(np.ascontiguousarray(d, np.float32))
        colors.append(np.ascontiguousarray(c, np.uint8))
        poses.append(frame.cam_to_world)
        kept.append(frame.index)
    if not kept:
        raise ValueError(f"{sens_path}: no frame with a valid pose among those read "
                         f"(frame_skip={frame_skip}, {len(skipped)} skipped for invalid poses)")
    return _Frames(np.stack(depths), np.stack(colors), np.stack(poses).astype(np.float64), K, tuple(out_size),
                   kept, skipped)


class _MeshLabels(NamedTuple):
    """The mesh's V vertices and their annotation."""

    vertices: np.ndarray  # (V, 3) float64 metres
    semantic: np.ndarray  # (V,) int64 class ids (all 0 without annotations)
    instance: np.ndarray  # (V,) int64 object_id + 1 for thing objects, else 0
    objects: list  # the AggregatedObjects (empty without annotations)


def _mesh_labels(files: ScanNetScene) -> _MeshLabels:
    """The mesh's (V, 3) vertices and, for an annotated scene, their (V,) semantic and instance ids
    (:func:`instance_labels`); a scene without annotations gets zeros and no objects."""
    vertices = np.asarray(read_mesh(files.mesh, require_colors=False).vertices, dtype=np.float64)
    if not files.annotated:
        zeros = np.zeros(len(vertices), np.int64)
        return _MeshLabels(vertices, zeros, zeros.copy(), [])
    seg_ids = read_segments(files.segments, num_vertices=len(vertices))
    objects = read_aggregation(files.aggregation)
    semantic, instance = instance_labels(seg_ids, objects, read_label_map(files.label_map))
    return _MeshLabels(vertices, semantic, instance, objects)


def _align(alignment, mesh: _MeshLabels, frames: _Frames) -> tuple[_MeshLabels, _Frames]:
    """Apply ``alignment`` ((4, 4) rigid, or None: no change) to the (V, 3) vertices (``A p``) and to
    the (N, 4, 4) camera-to-world poses (``A T``), so that fusion and labels share one frame."""
    if alignment is None:
        return mesh, frames
    return (mesh._replace(vertices=transform_points(mesh.vertices, alignment)),
            frames._replace(poses=np.ascontiguousarray(alignment @ frames.poses)))


def _reconstruct(vertices: np.ndarray, frames: _Frames, voxel_size: float, trunc_voxels: float,
                 margin_voxels: int, device) -> tuple[VoxelGrid, np.ndarray, np.ndarray]:
    """Step 2: fuse the frames into a TSDF on the grid covering the (V, 3) vertices' bounds plus
    ``margin_voxels`` voxels per side, origin snapped to a multiple of ``voxel_size``.
    Returns the grid and its (X, Y, Z) float32 ``tsdf`` and ``weight``."""
    margin = margin_voxels * voxel_size
    lower = np.floor(vertices.min(0) / voxel_size) * voxel_size - margin
    upper = vertices.max(0) + margin
    grid = VoxelGrid.from_bounds(lower, upper, voxel_size)
    volume = TSDFVolume(grid, trunc_voxels=trunc_voxels, device=device)
    for n in range(len(frames.depth)):
        volume.integrate(frames.depth[n], frames.K, frames.poses[n])
    return grid, volume.tsdf.cpu().numpy().astype(np.float32), volume.weight.cpu().numpy().astype(np.float32)


def _surface_labels(grid: VoxelGrid, tsdf: np.ndarray, weight: np.ndarray, mesh: _MeshLabels,
                    max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 3: each observed surface voxel (``weight > 0``, ``|tsdf| < 1``) takes the labels of its
    nearest vertex when that lies within ``max_distance`` metres of its centre.
    Returns (X, Y, Z) uint8 semantic ids and (X, Y, Z) int64 raw instance ids (object_id + 1)."""
    semantic = np.zeros(grid.shape, np.uint8)
    raw_instance = np.zeros(grid.shape, np.int64)
    idx = np.argwhere((weight > 0) & (np.abs(tsdf) < 1.0))
    if len(idx):
        dist, nearest = cKDTree(mesh.vertices).query(grid.index_centers(idx), k=1)
        keep = dist <= max_distance
        idx, nearest = idx[keep], nearest[keep]
        semantic[tuple(idx.T)] = mesh.semantic[nearest].astype(np.uint8)
        raw_instance[tuple(idx.T)] = mesh.instance[nearest]
    return semantic, raw_instance


def _vertex_box(vertices: np.ndarray) -> np.ndarray:
    """The (6,) float32 bounds (min, max) of (K, 3) vertices; a flat extent gets max just above min."""
    box = np.concatenate([vertices.min(0), vertices.max(0)]).astype(np.float32)
    for a in range(3):
        if box[3 + a] <= box[a]:
            box[3 + a] = np.nextafter(box[a], np.float32(np.inf))
    return box


def _box_window(grid: VoxelGrid, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index range [lo, hi) ((3,) int64 each, clipped to the grid) of the voxels whose closed extent
    touches the closed (6,) box, as :class:`Scan` checks mask windows; the small tolerance absorbs
    float32 rounding of a face that lies exactly on a voxel boundary (Scan allows 1e-3 voxels)."""
    origin, shape = grid.origin_array, np.asarray(grid.shape)
    lo = np.ceil((box[:3].astype(np.float64) - origin) / grid.voxel_size - 1e-4) - 1
    hi = np.floor((box[3:].astype(np.float64) - origin) / grid.voxel_size + 1e-4) + 1
    return np.clip(lo, 0, shape).astype(np.int64), np.clip(hi, 0, shape).astype(np.int64)


class _Instances(NamedTuple):
    """The M kept instances."""

    instance: np.ndarray  # (X, Y, Z) int16 row id 1..M of every voxel labelled from the object's vertices
    classes: np.ndarray  # (M,) int32 thing class ids
    boxes: np.ndarray  # (M, 6) float32 vertex bounds, metres
    masks: list  # M (X, Y, Z) bool: the instance's voxels that touch its box
    source_ids: list  # M objectIds
    source_labels: list  # M raw labels
    dropped: list  # objectIds of objects without a labelled voxel touching their box


def _instances(grid: VoxelGrid, mesh: _MeshLabels, raw_instance: np.ndarray) -> _Instances:
    """Step 4: boxes from each thing object's vertices, masks, and the (X, Y, Z) raw instance ids
    (object_id + 1) renumbered 1..M in objectId order (:class:`_Instances`)."""
    label_of = {o.object_id: o.label for o in mesh.objects}
    lut = np.zeros(int(raw_instance.max(initial=0)) + 1, np.int16)  # object_id + 1 -> row id (0: dropped)
    classes, boxes, masks, source_ids, source_labels, dropped = [], [], [], [], [], []
    for raw_id in np.unique(mesh.instance[mesh.instance > 0]):
        box = _vertex_box(mesh.vertices[mesh.instance == raw_id])
        lo, hi = _box_window(grid, box)
        mask = np.zeros(grid.shape, bool)
        if (hi > lo).all():
            window = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
            mask[window] = raw_instance[window] == raw_id
        if not mask.any():
            dropped.append(int(raw_id) - 1)
            continue
        masks.append(mask)
        classes.append(int(mesh.semantic[mesh.instance == raw_id][0]))
        boxes.append(box)
        source_ids.append(int(raw_id) - 1)
        source_labels.append(label_of[int(raw_id) - 1])
        lut[raw_id] = len(masks)
    thing_ids = {c.id for c in CLASSES if c.is_thing}
    assert all(c in thing_ids for c in classes)  # instance_labels gives instances to things only
    return _Instances(lut[raw_instance], np.array(classes, np.int32).reshape(-1),
                      np.array(boxes, np.float32).reshape(-1, 6), masks, source_ids, source_labels, dropped)


def _check_number(value, label: str, integer: bool = False) -> None:
    """ValueError naming ``label`` unless ``value`` is a positive finite number (or an integer >= 1)."""
    kind_ok = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
    if isinstance(value, bool) or not kind_ok or not math.isfinite(value) or value < (1 if integer else 0) \
            or (not integer and value == 0):
        raise ValueError(f"{label}={value!r} must be a positive {'integer' if integer else 'finite number'}")


def _check_image_size(image_size):
    """None, or ``image_size`` as a (width, height) tuple of positive ints; ValueError otherwise."""
    if image_size is None:
        return None
    size = tuple(image_size) if isinstance(image_size, (tuple, list)) else ()
    if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 1
                                 for s in size):
        raise ValueError(f"image_size={image_size!r} must be None or (width, height), positive integers")
    return int(size[0]), int(size[1])


def _meta(files: ScanNetScene, settings: dict, frames: _Frames, inst: _Instances, alignment) -> dict:
    """The scan's JSON ``meta`` (see :func:`scan_from_scannet`)."""
    if alignment is not None:
        frame = "ScanNet world frame turned by the axisAlignment of <scene>.txt (metres, z up, walls along x and y)"
    elif settings["axis_align"]:
        frame = "ScanNet world frame as stored (metres, z up): <scene>.txt has no axisAlignment"
    else:
        frame = "ScanNet world frame as stored (metres, z up): axis_align=False"
    return {
        "generator": "priors3d.data.scannet.scan_from_scannet",
        "source": "scannet",
        "scene": files.name,
        "annotated": files.annotated,
        "files": {k: None if getattr(files, k) is None else str(getattr(files, k).name)
                  for k in ("sens", "mesh", "segments", "aggregation", "label_map", "info")},
        "settings": {**settings, "image_size": list(frames.size)},
        "frame_indices": [int(i) for i in frames.indices],
        "skipped_invalid_pose": [int(i) for i in frames.skipped],
        "source_object_ids": inst.source_ids,
        "source_labels": inst.source_labels,
        "dropped_object_ids": inst.dropped,
        "axis_alignment": None if alignment is None else alignment.tolist(),
        "world_frame": frame,
        "completeness": "1 by definition: complete mask = visible mask = the instance's observed surface "
                        "voxels that touch its box (ScanNet has no complete object geometry without "
                        "Scan2CAD); boxes are the bounds of the instance's mesh vertices",
    }


def scan_from_scannet(
    scene_dir,
    voxel_size: float = 0.08,
    frame_skip: int = 20,
    max_frames: int | None = None,
    trunc_voxels: float = 3.0,
    image_size=None,
    name: str | None = None,
    *,
    label_map_path=None,
    axis_align: bool = True,
    margin_voxels: int = 2,
    label_distance_voxels: float = 1.5,
    point_frame_stride: int = 1,
    point_voxel_size: float = 0.04,
    device="cpu",
):
    """Build a :class:`~priors3d.data.scan.Scan` from a real ScanNet scene folder.

    The same five steps as the synthetic scans (:mod:`priors3d.synth.build`), with ScanNet's files as
    the source:

    1. **Frames.** The ``.sens`` stream is read with ``frame_skip`` (frames 0, k, 2k, ...); frames whose
       pose is not a finite rigid transform (ScanNet stores -inf where tracking was lost) are skipped,
       and at most ``max_frames`` usable frames are kept (None: all). The depth camera defines the
       scan's camera: depth at its own resolution, or resized to ``image_size`` = (width, height) by
       nearest neighbour (no depth is invented by interpolation) with correspondingly scaled
       intrinsics. Colour is resampled (nearest) onto the same pixels through the two pinhole matrices,
       assuming, as in ScanNet's releases, that colour and depth share centre and axes; colour pixels
       outside the colour image are black.
    2. **Reconstruction.** With ``axis_align`` (the default) and an ``axisAlignment`` line in
       ``<scene>.txt``, that rigid 4 x 4 matrix ``A`` is applied first, as ScanNet detection pipelines do: to
       the mesh vertices (``A p``, hence to the boxes) and to the camera poses (``A T``), so the fused
       volume, the labels and the boxes share the aligned frame, in which the room's walls run along x
       and y and the boxes are tight. Without the line (test scenes) or with ``axis_align=False`` the
       stored frame is kept. ScanNet's world frame is otherwise the project's (metres, z up), so no
       axis change is applied. The kept frames are fused into a TSDF (:class:`~priors3d.fusion.TSDFVolume`,
       truncation ``trunc_voxels``) on a grid covering the mesh's bounds plus ``margin_voxels`` voxels
       on every side, its origin snapped to a multiple of ``voxel_size``.
    3. **Surface labels.** An observed surface voxel (``weight > 0`` and ``|tsdf| < 1``, as in the
       synthetic scans) takes the labels of its nearest mesh vertex (any vertex, annotated or not, so
       unannotated surface stays void instead of borrowing a neighbour's label) when that vertex lies
       within ``label_distance_voxels`` voxels of its centre; else it stays (0, 0). The per-vertex
       labels come from :func:`~priors3d.data.scannet.instance_labels` (classes by
       :func:`~priors3d.data.scannet.scannet_class_id`). This relies on the mesh being dense relative
       to the voxels (``vh_clean_2`` meshes have vertices a few cm apart).
    4. **Instances.** Thing objects of the aggregation that own at least one vertex and at least one
       labelled surface voxel touching their box are renumbered 1..M in ``objectId`` order
       (``meta["source_object_ids"]`` maps rows back; the others are listed in
       ``meta["dropped_object_ids"]`` and their voxels keep their class with instance 0). Every
       surface voxel labelled from an object's vertices carries its instance in ``instance``, also
       where the voxel's centre lies up to ``label_distance_voxels`` past a face of its box. The *box*
       of an instance is the bounding box of its mesh vertices: amodal only as far as the mesh shows
       (ScanNet has no complete geometry of the objects without Scan2CAD CAD alignments, so unseen
       backs or undersides are not in it). The *complete* mask equals the *visible* mask: the
       instance's labelled voxels that touch its box (the mask windows that :class:`Scan` allows), so
       it can hold fewer voxels than ``instance == id``. Completeness is 1 by definition here
       (recorded as ``meta["completeness"]``); real ScanNet data cannot supply RevealNet's complete
       targets on its own.
    5. **Frames and point clouds.** The scan stores the kept frames' depth, colour and pose (aligned
       as in step 2) and the intrinsics; every ``point_frame_stride``-th kept frame gets a world point
       cloud voxel-downsampled at ``point_voxel_size`` (:func:`~priors3d.geometry.frame_point_clouds`).

    **Scenes without annotations** (``scans_test``: a ``.sens``, a ``<scene>.txt`` and the
    ``_vh_clean_2.ply`` mesh, no segments or aggregation; see :func:`scannet_scene_files`) load too,
    for fusing them and running a trained model: the TSDF, frames and point clouds are built as
    above, but there are no labels: ``semantic`` and ``instance`` are all 0, there are no instances
    (no boxes, no masks), ``meta["annotated"]`` is False and no label map is read. Such a scan can be
    fed to a model, not used to train or evaluate one.

    Args:
        scene_dir: the scene folder ``sceneXXXX_XX`` (files named after it; see
            :func:`scannet_scene_files`).
        voxel_size: voxel edge in metres. frame_skip: keep every k-th frame (>= 1).
        max_frames: at most this many usable frames (None: all). trunc_voxels: TSDF truncation.
        image_size: None (the depth images' size) or (width, height) of the stored frames.
        name: the scan's name (default: the folder's name).
        label_map_path: the label map tsv (default: searched as :func:`scannet_scene_files` says).
        axis_align: apply ``<scene>.txt``'s ``axisAlignment`` when there is one (step 2).
        margin_voxels: voxels added around the mesh bounds (>= 1).
        label_distance_voxels: how far (voxels) the nearest vertex may lie for a voxel to take its label.
        point_frame_stride, point_voxel_size: per-frame point clouds (see step 5).
        device: torch device for the fusion.

    Memory: every kept frame is held as float32 depth and uint8 colour; for a full scene at 640 x 480
    choose ``frame_skip`` / ``max_frames`` / ``image_size`` accordingly.

    Returns:
        a validated :class:`~priors3d.data.scan.Scan`; ``meta`` holds ``generator``, ``source``
        (``"scannet"``), ``scene``, ``annotated``, ``files`` (None for a file the scene lacks),
        ``settings``, ``frame_indices`` (indices in the .sens of the stored frames),
        ``skipped_invalid_pose`` (indices read but skipped), ``source_object_ids``, ``source_labels``,
        ``dropped_object_ids``, ``axis_alignment`` (the applied (4, 4) matrix as nested lists, or
        None), ``world_frame`` and ``completeness``.
    Raises:
        ScanNetFormatError: a missing file (named) or a malformed one; ValueError: bad arguments, or
        no frame with a usable pose.
    """
    for value, label in ((voxel_size, "voxel_size"), (trunc_voxels, "trunc_voxels"),
                         (label_distance_voxels, "label_distance_voxels"), (point_voxel_size, "point_voxel_size")):
        _check_number(value, label)
    _check_number(margin_voxels, "margin_voxels", integer=True)
    _check_number(point_frame_stride, "point_frame_stride", integer=True)
    _check_skip(frame_skip, max_frames)
    image_size = _check_image_size(image_size)
    if not isinstance(axis_align, (bool, np.bool_)):
        raise ValueError(f"axis_align={axis_align!r} must be True or False")
    files = scannet_scene_files(scene_dir, label_map_path)
    name = files.name if name is None else name
    if not isinstance(name, str) or not name:
        raise ValueError(f"name={name!r} must be a non-empty string")
    voxel_size = float(voxel_size)
    settings = {
        "voxel_size": voxel_size, "frame_skip": int(frame_skip),
        "max_frames": None if max_frames is None else int(max_frames), "trunc_voxels": float(trunc_voxels),
        "axis_align": bool(axis_align), "margin_voxels": int(margin_voxels),
        "label_distance_voxels": float(label_distance_voxels), "point_frame_stride": int(point_frame_stride),
        "point_voxel_size": float(point_voxel_size),
    }

    alignment = read_axis_alignment(files.info) if axis_align and files.info is not None else None
    frames = _read_frames(files.sens, frame_skip, max_frames, image_size)
    mesh, frames = _align(alignment, _mesh_labels(files), frames)
    grid, tsdf, weight = _reconstruct(mesh.vertices, frames, voxel_size, trunc_voxels, margin_voxels, device)
    semantic, raw_instance = _surface_labels(grid, tsdf, weight, mesh, label_distance_voxels * voxel_size)
    inst = _instances(grid, mesh, raw_instance)
    points, offsets = frame_point_clouds(frames.depth, frames.K, frames.poses, point_frame_stride, point_voxel_size)
    return Scan.from_full_masks(
        name, grid, tsdf, weight, semantic, inst.instance, inst.classes, inst.boxes, inst.masks, inst.masks,
        depth=frames.depth, color=frames.color, poses=frames.poses, intrinsics=np.asarray(frames.K, np.float64),
        points=points, point_offsets=offsets, meta=_meta(files, settings, frames, inst, alignment),
    )
