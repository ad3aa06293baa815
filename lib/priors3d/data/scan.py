"""The :class:`Scan` record that every model reads, and its file format.

A scan is one reconstructed room on a :class:`~priors3d.geometry.VoxelGrid`: the fused TSDF, the
labels of its observed surface, the objects in it with their *complete* (amodal) geometry, and,
optionally, the RGB-D frames it was fused from. 3D-SIS reads the TSDF, frames and boxes; RevealNet
also reads the complete masks; Contrastive Scene Contexts reads the per-frame point clouds.

Fields (X, Y, Z = ``grid.shape``; M instances; N frames of H x W pixels; P points):

===================  ====================  =========  ==============================================
field                shape                 dtype      meaning
===================  ====================  =========  ==============================================
``name``             --                    str        scan name (e.g. ``"synth_00042"``)
``grid``             --                    VoxelGrid  where the volumes live (metres, z up)
``tsdf``             (X, Y, Z)             float32    signed distance in voxel units, finite
``weight``           (X, Y, Z)             float32    fusion weight >= 0; 0 = unobserved
``semantic``         (X, Y, Z)             uint8      semantic id of the observed surface, 0 = none
``instance``         (X, Y, Z)             int16      instance id of the observed surface, 0 = none
``instance_classes`` (M,)                  int32      semantic id (a thing class, 3..10) per instance
``boxes``            (M, 6)                float32    amodal box (xmin, ymin, zmin, xmax, ymax, zmax), m
``mask_offsets``     (M, 3)                int32      voxel index of each instance's mask window
``complete_crops``   M arrays (dx, dy, dz) bool       complete geometry inside the mask window
``visible_crops``    M arrays, same shapes bool       observed part of it, a subset of the complete
``depth``            (N, H, W)             float32    depth maps, metres; <= 0 / NaN = no measurement
``color``            (N, H, W, 3)          uint8      colour images
``poses``            (N, 4, 4)             float64    camera-to-world
``intrinsics``       (3, 3) or None        float64    pinhole K (fx, fy > 0, no skew, last row 0 0 1);
                                                      None only when N == 0
``points``           (P, 3) or None        float32    per-frame point clouds, world metres, flattened
``point_offsets``    (N + 1,) or None      int64      frame n owns ``points[off[n]:off[n + 1]]``
``meta``             --                    dict       JSON-serialisable extras (scene spec, seed, ...)
===================  ====================  =========  ==============================================

Instances are numbered 1..M in the order of the per-instance arrays (:attr:`Scan.instance_ids`);
0 means "no instance". Masks are stored compactly: instance ``i`` (0-based row) owns a voxel *window*
``[mask_offsets[i], mask_offsets[i] + crop.shape)``, which must lie inside the grid and inside the
voxels that touch its box (closed intervals, so a voxel sharing only a face with the box counts);
:meth:`Scan.complete_mask` / :meth:`Scan.visible_mask` expand a crop to the full grid. The *complete*
mask marks the voxels occupied by the object's full geometry (as the generator defines it, e.g. its
voxelised surface), the *visible* mask the part of those voxels that the scan observed.
:attr:`Scan.completeness` = visible voxels / complete voxels, per instance.

Where the ``instance`` volume names an instance, ``semantic`` must carry that instance's class; the
converse is not required (thing-class voxels with instance 0 are allowed, e.g. objects dropped by a
crop). The visible masks are not required to equal ``instance == id``.

Files (:func:`save_scan`, :func:`load_scan`): ``<stem>.npz`` holds every array (deflate-compressed,
written atomically with fixed zip timestamps, so the same scan gives the same bytes) plus a ``header``
member, the UTF-8 JSON of the name, grid, meta, schema version and key list. Masks are flattened:
``mask_shapes`` (M, 3) int32 and ``complete_bits`` / ``visible_bits`` (sum of crop sizes,) bool, the
crops raveled in C order one after the other. The sidecar ``<stem>.json``, written after the npz,
holds the schema version, grid, counts, class histograms and the SHA-256 of the npz: a scan whose two
files agree is complete (:func:`is_valid_scan`), which makes generation resumable.
"""

from __future__ import annotations

import copy
import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..classes import CLASSES, THING_IDS
from ..geometry.camera import check_intrinsics
from ..geometry.grid import VoxelGrid
from ..io import read_json, save_npz, sha256_file, write_json

__all__ = [
    "SCAN_SCHEMA_VERSION",
    "REGENERATE_HINT",
    "Scan",
    "ScanFormatError",
    "pack_mask",
    "save_scan",
    "load_scan",
    "is_valid_scan",
    "sidecar_path",
]

SCAN_SCHEMA_VERSION = 1
#: The ``format`` of a scan's header and sidecar.
SCAN_FORMAT = "priors3d.scan"
REGENERATE_HINT = "regenerate it with `python -m priors3d make-data ...`"

_PINHOLE = "a pinhole K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with finite entries and fx, fy > 0"
_BOX_TOL = 1e-3  # voxels of slack when checking that a mask window lies inside its box

_VOLUME_DTYPES = {"tsdf": np.float32, "weight": np.float32, "semantic": np.uint8, "instance": np.int16}
_NPZ_DTYPES = {
    "tsdf": np.float32, "weight": np.float32, "semantic": np.uint8, "instance": np.int16,
    "instance_classes": np.int32, "boxes": np.float32, "mask_offsets": np.int32, "mask_shapes": np.int32,
    "complete_bits": np.bool_, "visible_bits": np.bool_, "depth": np.float32, "color": np.uint8,
    "poses": np.float64, "intrinsics": np.float64, "points": np.float32, "point_offsets": np.int64,
    "header": np.uint8,
}
_REQUIRED_KEYS = frozenset(_NPZ_DTYPES) - {"intrinsics", "points", "point_offsets"}


class ScanFormatError(ValueError):
    """A scan file is missing, damaged, inconsistent or of another schema version."""


def _fail(field_name: str, problem: str):
    raise ValueError(f"{field_name}: {problem}")


def _check_array(field_name: str, value, shape: tuple, dtype) -> np.ndarray:
    """Check ``value`` is an ndarray of ``dtype`` whose shape matches ``shape`` (None = any size)."""
    if not isinstance(value, np.ndarray):
        _fail(field_name, f"expected a numpy array of shape {_fmt_shape(shape)} and dtype "
                          f"{np.dtype(dtype).name}, got {type(value).__name__}")
    if value.dtype != np.dtype(dtype):
        _fail(field_name, f"expected dtype {np.dtype(dtype).name}, got {value.dtype.name} "
                          f"(cast with .astype(np.{np.dtype(dtype).name}))")
    if value.ndim != len(shape) or any(e is not None and e != s for e, s in zip(shape, value.shape)):
        _fail(field_name, f"expected shape {_fmt_shape(shape)}, got {value.shape}")
    return value


def _fmt_shape(shape) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def pack_mask(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Full-grid (X, Y, Z) bool mask -> (offset (3,) int32, crop) over its tight bounding window.

    An empty mask gives offset (0, 0, 0) and a (0, 0, 0) crop.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3:
        raise ValueError(f"mask: expected 3 dimensions (X, Y, Z), got shape {mask.shape}")
    idx = np.argwhere(mask)
    if len(idx) == 0:
        return np.zeros(3, np.int32), np.zeros((0, 0, 0), bool)
    lo, hi = idx.min(0), idx.max(0) + 1
    return lo.astype(np.int32), mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].copy()


@dataclass(eq=False)
class Scan:
    """One scanned room; see the module docstring for every field's shape, dtype and meaning.

    Construction validates everything (:meth:`validate`) and raises ValueError naming the field,
    what was found and what was expected. Arrays are not copied; do not modify them in place
    without calling :meth:`validate` again.
    """

    name: str
    grid: VoxelGrid
    tsdf: np.ndarray
    weight: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    instance_classes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), np.float32))
    mask_offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int32))
    complete_crops: list = field(default_factory=list)
    visible_crops: list = field(default_factory=list)
    depth: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0), np.float32))
    color: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0, 3), np.uint8))
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4), np.float64))
    intrinsics: np.ndarray | None = None
    points: np.ndarray | None = None
    point_offsets: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.complete_crops = list(self.complete_crops)
        self.visible_crops = list(self.visible_crops)
        self.validate()

    # --- construction helpers -------------------------------------------------------------------
    @classmethod
    def from_full_masks(cls, name, grid, tsdf, weight, semantic, instance, instance_classes, boxes,
                        complete_masks, visible_masks, **kwargs) -> "Scan":
        """Build a scan from M full-grid (X, Y, Z) bool complete and visible masks (sequences or
        (M, X, Y, Z) arrays); each pair is stored cropped to the complete mask's tight window.
        Raises ValueError when a visible mask leaves its complete mask (nothing is dropped silently)."""
        if len(complete_masks) != len(visible_masks):
            _fail("visible_masks", f"expected {len(complete_masks)} masks (one per complete mask), "
                                   f"got {len(visible_masks)}")
        offsets, complete, visible = [], [], []
        for i, (c, v) in enumerate(zip(complete_masks, visible_masks)):
            c, v = np.asarray(c, bool), np.asarray(v, bool)
            if c.shape != tuple(grid.shape) or v.shape != tuple(grid.shape):
                _fail(f"complete_masks[{i}]/visible_masks[{i}]",
                      f"expected shape {tuple(grid.shape)}, got {c.shape} and {v.shape}")
            if (v & ~c).any():
                _fail(f"visible_masks[{i}]", f"{int((v & ~c).sum())} visible voxels lie outside the complete mask")
            off, crop = pack_mask(c)
            sl = tuple(slice(int(o), int(o) + s) for o, s in zip(off, crop.shape))
            offsets.append(off)
            complete.append(crop)
            visible.append(v[sl].copy())
        mask_offsets = np.array(offsets, np.int32).reshape(-1, 3)
        return cls(name, grid, tsdf, weight, semantic, instance, instance_classes, boxes, mask_offsets,
                   complete, visible, **kwargs)

    # --- validation -------------------------------------------------------------------------------
    def validate(self) -> "Scan":
        """Check every shape, dtype and cross-field rule; raises ValueError naming the field."""
        if not isinstance(self.name, str) or not self.name:
            _fail("name", f"expected a non-empty str, got {self.name!r}")
        if not isinstance(self.grid, VoxelGrid):
            _fail("grid", f"expected a VoxelGrid, got {type(self.grid).__name__}")
        gshape = tuple(self.grid.shape)
        for key, dtype in _VOLUME_DTYPES.items():
            _check_array(key, getattr(self, key), gshape, dtype)
        if not np.isfinite(self.tsdf).all():
            _fail("tsdf", "contains NaN or inf; mark unobserved voxels with weight 0 instead")
        if not (np.isfinite(self.weight).all() and (self.weight >= 0).all()):
            _fail("weight", "must be finite and >= 0")
        if int(self.semantic.max(initial=0)) >= len(CLASSES):
            _fail("semantic", f"holds id {int(self.semantic.max())}; expected ids 0..{len(CLASSES) - 1}")

        # instances
        classes = _check_array("instance_classes", self.instance_classes, (None,), np.int32)
        M = len(classes)
        if not np.isin(classes, THING_IDS).all():
            _fail("instance_classes", f"holds {sorted(set(classes.tolist()) - set(THING_IDS))}; "
                                      f"expected thing ids {list(THING_IDS)}")
        boxes = _check_array("boxes", self.boxes, (M, 6), np.float32)
        if not np.isfinite(boxes).all() or not (boxes[:, 3:] > boxes[:, :3]).all():
            _fail("boxes", "expected finite (xmin, ymin, zmin, xmax, ymax, zmax) rows with max > min")
        offsets = _check_array("mask_offsets", self.mask_offsets, (M, 3), np.int32)
        for key in ("complete_crops", "visible_crops"):
            if len(getattr(self, key)) != M:
                _fail(key, f"expected {M} masks (one per instance), got {len(getattr(self, key))}")
        inst_lo, inst_hi = int(self.instance.min(initial=0)), int(self.instance.max(initial=0))
        if inst_lo < 0 or inst_hi > M:
            _fail("instance", f"holds ids {inst_lo}..{inst_hi}; expected 0..{M} (M = {M} instances)")
        if M:
            lut = np.concatenate([[0], classes]).astype(np.int64)
            labelled = self.instance > 0
            wrong = labelled & (self.semantic.astype(np.int64) != lut[self.instance.astype(np.int64)])
            if wrong.any():
                _fail("semantic", f"{int(wrong.sum())} voxels labelled with an instance carry another class "
                                  "than instance_classes says")
        origin, vs = self.grid.origin_array, self.grid.voxel_size
        for i in range(M):
            complete = _check_array(f"complete_crops[{i}]", self.complete_crops[i], (None, None, None), np.bool_)
            visible = _check_array(f"visible_crops[{i}]", self.visible_crops[i], complete.shape, np.bool_)
            start = offsets[i].astype(np.int64)
            stop = start + complete.shape
            if (start < 0).any() or (stop > gshape).any():
                _fail(f"complete_crops[{i}]", f"window [{start.tolist()}, {stop.tolist()}) leaves the grid "
                                              f"of shape {gshape}")
            # voxels whose closed extent touches the closed box: a surface point lying exactly on the
            # box's max face falls into the next voxel, which must still count as inside
            box_lo = np.ceil((boxes[i, :3] - origin) / vs - _BOX_TOL) - 1
            box_hi = np.floor((boxes[i, 3:] - origin) / vs + _BOX_TOL) + 1
            if (start < box_lo).any() or (stop > box_hi).any():
                _fail(f"complete_crops[{i}]", f"window [{start.tolist()}, {stop.tolist()}) leaves the voxels "
                                              f"[{box_lo.astype(int).tolist()}, {box_hi.astype(int).tolist()}) "
                                              f"of boxes[{i}]")
            if not complete.any():
                _fail(f"complete_crops[{i}]", "is empty; every instance needs at least one complete voxel")
            if (visible & ~complete).any():
                _fail(f"visible_crops[{i}]", f"{int((visible & ~complete).sum())} visible voxels lie outside "
                                             "the complete mask (visible must be a subset of complete)")

        # frames
        depth = _check_array("depth", self.depth, (None, None, None), np.float32)
        N, H, W = depth.shape
        _check_array("color", self.color, (N, H, W, 3), np.uint8)
        poses = _check_array("poses", self.poses, (N, 4, 4), np.float64)
        if not np.isfinite(poses).all():
            _fail("poses", "contains NaN or inf")
        if self.intrinsics is None:
            if N:
                _fail("intrinsics", f"is None but the scan has {N} frames; expected a (3, 3) float64 K")
        else:
            K = _check_array("intrinsics", self.intrinsics, (3, 3), np.float64)
            if not np.isfinite(K).all():
                _fail("intrinsics", f"contains NaN or inf, got {K.tolist()}; expected {_PINHOLE}")
            try:
                check_intrinsics(K, "K")
            except ValueError as exc:
                _fail("intrinsics", f"{exc}; expected {_PINHOLE}")
        if (self.points is None) != (self.point_offsets is None):
            _fail("points" if self.points is None else "point_offsets",
                  "is None while the other of points / point_offsets is given; give both or neither")
        if self.points is not None:
            pts = _check_array("points", self.points, (None, 3), np.float32)
            off = _check_array("point_offsets", self.point_offsets, (N + 1,), np.int64)
            if off[0] != 0 or off[-1] != len(pts) or (np.diff(off) < 0).any():
                _fail("point_offsets", f"expected non-decreasing offsets from 0 to {len(pts)} (P), "
                                       f"got {off[0]} .. {off[-1]}")
        if not isinstance(self.meta, dict):
            _fail("meta", f"expected a dict, got {type(self.meta).__name__}")
        try:
            json.dumps(self.meta, allow_nan=False)
        except (TypeError, ValueError) as exc:
            _fail("meta", f"must be JSON-serialisable ({exc})")
        return self

    # --- convenience ------------------------------------------------------------------------------
    @property
    def num_instances(self) -> int:
        """M, the number of instances."""
        return len(self.instance_classes)

    @property
    def num_frames(self) -> int:
        """N, the number of RGB-D frames (0 for a scan without frames)."""
        return int(self.depth.shape[0])

    @property
    def instance_ids(self) -> np.ndarray:
        """(M,) int32 instance ids, always 1..M in row order."""
        return np.arange(1, self.num_instances + 1, dtype=np.int32)

    @property
    def observed(self) -> np.ndarray:
        """(X, Y, Z) bool, True where the scan observed the voxel (weight > 0)."""
        return self.weight > 0

    @property
    def completeness(self) -> np.ndarray:
        """(M,) float32: visible voxels / complete voxels per instance (in [0, 1])."""
        return np.array([v.sum() / c.sum() for v, c in zip(self.visible_crops, self.complete_crops)],
                        dtype=np.float32).reshape(-1)

    def mask_window(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Voxel window [start, stop) of instance row ``i`` (0-based), two (3,) int64 arrays."""
        start = self.mask_offsets[i].astype(np.int64)
        return start, start + np.asarray(self.complete_crops[i].shape, np.int64)

    def _expand(self, i: int, crop: np.ndarray) -> np.ndarray:
        full = np.zeros(self.grid.shape, dtype=bool)
        start, stop = self.mask_window(i)
        full[start[0]:stop[0], start[1]:stop[1], start[2]:stop[2]] = crop
        return full

    def complete_mask(self, i: int) -> np.ndarray:
        """(X, Y, Z) bool complete mask of instance row ``i`` (instance id ``i + 1``) on the full grid."""
        return self._expand(i, self.complete_crops[i])

    def visible_mask(self, i: int) -> np.ndarray:
        """(X, Y, Z) bool visible mask of instance row ``i`` (instance id ``i + 1``) on the full grid."""
        return self._expand(i, self.visible_crops[i])

    def frame_points(self, n: int) -> np.ndarray:
        """(P_n, 3) float32 point cloud of frame ``n``; ValueError when the scan has none."""
        if self.points is None:
            raise ValueError(f"scan {self.name!r} carries no per-frame point clouds")
        return self.points[self.point_offsets[n]:self.point_offsets[n + 1]]

    def crop(self, start, stop, min_fraction: float = 0.5) -> "Scan":
        """The scan restricted to voxel window [start, stop) (per axis, as :meth:`VoxelGrid.crop`).

        Volumes are sliced (copies); an instance is kept when at least ``min_fraction`` of its
        complete voxels lie inside the window (the 50% rule of Section 4.5.1), and kept instances
        are renumbered 1..M' in their original order. Dropped instances vanish from ``instance``
        (set to 0) but their voxels keep their ``semantic`` class. Masks are cut to the window;
        boxes stay amodal (unchanged, world metres, possibly reaching beyond the cropped grid), so
        ``completeness`` is recomputed over the voxels inside the crop. Frames, point clouds and
        intrinsics are kept as they are; ``meta`` is copied with ``meta["crop"]`` describing the window.
        """
        if not 0.0 < float(min_fraction) <= 1.0:
            raise ValueError(f"min_fraction={min_fraction!r} must lie in (0, 1]")
        grid = self.grid.crop(start, stop)  # validates the window
        start = np.asarray(start, dtype=np.int64)
        stop = np.asarray(stop, dtype=np.int64)
        sl = tuple(slice(int(a), int(b)) for a, b in zip(start, stop))
        kept, offsets, complete, visible = [], [], [], []
        for i in range(self.num_instances):
            w_start, w_stop = self.mask_window(i)
            lo, hi = np.maximum(w_start, start), np.minimum(w_stop, stop)
            if (hi <= lo).any():
                continue
            inner = tuple(slice(int(a), int(b)) for a, b in zip(lo - w_start, hi - w_start))
            c = self.complete_crops[i][inner]
            if c.sum() < min_fraction * self.complete_crops[i].sum():
                continue
            kept.append(i)
            offsets.append(lo - start)
            complete.append(c.copy())
            visible.append(self.visible_crops[i][inner].copy())
        lut = np.zeros(self.num_instances + 1, dtype=np.int16)
        lut[np.asarray(kept, dtype=np.int64) + 1] = np.arange(1, len(kept) + 1, dtype=np.int16)
        meta = copy.deepcopy(self.meta)
        meta["crop"] = {"start": start.tolist(), "stop": stop.tolist(), "min_fraction": float(min_fraction)}
        return Scan(
            name=self.name, grid=grid,
            tsdf=self.tsdf[sl].copy(), weight=self.weight[sl].copy(), semantic=self.semantic[sl].copy(),
            instance=lut[self.instance[sl].astype(np.int64)],
            instance_classes=self.instance_classes[kept].copy(), boxes=self.boxes[kept].copy(),
            mask_offsets=np.array(offsets, dtype=np.int32).reshape(-1, 3),
            complete_crops=complete, visible_crops=visible,
            depth=self.depth, color=self.color, poses=self.poses, intrinsics=self.intrinsics,
            points=self.points, point_offsets=self.point_offsets, meta=meta,
        )

    def equals(self, other: "Scan") -> bool:
        """True when both scans hold exactly the same values, shapes and dtypes in every field."""
        if not isinstance(other, Scan):
            return False
        if (self.name, self.grid, self.meta) != (other.name, other.grid, other.meta):
            return False
        a, b = _to_arrays(self), _to_arrays(other)
        return a.keys() == b.keys() and all(
            a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and np.array_equal(a[k], b[k]) for k in a)


# --- files ------------------------------------------------------------------------------------------
def sidecar_path(path) -> Path:
    """``<stem>.json`` next to the scan file ``<stem>.npz``."""
    return Path(path).with_suffix(".json")


def _grid_dict(grid: VoxelGrid) -> dict:
    return {"origin": list(grid.origin), "voxel_size": grid.voxel_size, "shape": list(grid.shape)}


def _to_arrays(scan: Scan) -> dict:
    """Every array member of the npz except ``header``."""
    shapes = np.array([c.shape for c in scan.complete_crops], dtype=np.int32).reshape(-1, 3)
    arrays = {
        "tsdf": scan.tsdf, "weight": scan.weight, "semantic": scan.semantic, "instance": scan.instance,
        "instance_classes": scan.instance_classes, "boxes": scan.boxes, "mask_offsets": scan.mask_offsets,
        "mask_shapes": shapes,
        "complete_bits": np.concatenate([c.ravel() for c in scan.complete_crops] + [np.zeros(0, bool)]),
        "visible_bits": np.concatenate([v.ravel() for v in scan.visible_crops] + [np.zeros(0, bool)]),
        "depth": scan.depth, "color": scan.color, "poses": scan.poses,
    }
    if scan.intrinsics is not None:
        arrays["intrinsics"] = scan.intrinsics
    if scan.points is not None:
        arrays["points"], arrays["point_offsets"] = scan.points, scan.point_offsets
    return arrays


def save_scan(scan: Scan, path) -> Path:
    """Write ``scan`` to ``path`` (must end in ``.npz``) and its sidecar ``<stem>.json``; returns ``path``.

    Both writes are atomic and deterministic (same scan, same bytes). The npz is written first, the
    sidecar (holding the npz's SHA-256) second, so an interruption at any point leaves either the
    previous, intact pair or a pair that :func:`is_valid_scan` rejects -- never a half-written file.
    """
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path={str(path)!r} must end in .npz")
    scan.validate()
    arrays = _to_arrays(scan)
    header = {
        "format": SCAN_FORMAT, "schema_version": SCAN_SCHEMA_VERSION, "name": scan.name,
        "grid": _grid_dict(scan.grid), "meta": scan.meta, "keys": sorted(list(arrays) + ["header"]),
    }
    arrays["header"] = np.frombuffer(json.dumps(header, sort_keys=True, allow_nan=False).encode("utf-8"), np.uint8)
    save_npz(path, arrays)
    semantic_counts = np.bincount(scan.semantic.ravel(), minlength=len(CLASSES))
    write_json(sidecar_path(path), {
        "format": SCAN_FORMAT, "schema_version": SCAN_SCHEMA_VERSION, "name": scan.name,
        "npz": path.name, "npz_sha256": sha256_file(path), "npz_bytes": path.stat().st_size,
        "grid": _grid_dict(scan.grid),
        "counts": {"instances": scan.num_instances, "frames": scan.num_frames,
                   "points": 0 if scan.points is None else int(len(scan.points)),
                   "observed_voxels": int(scan.observed.sum())},
        "instances_per_class": {c.name: int((scan.instance_classes == c.id).sum()) for c in CLASSES if c.is_thing},
        "voxels_per_class": {c.name: int(semantic_counts[c.id]) for c in CLASSES},
        "meta": scan.meta,
    })
    return path


def _check_version(path: Path, version) -> None:
    if version == SCAN_SCHEMA_VERSION:
        return
    if isinstance(version, int) and version < SCAN_SCHEMA_VERSION:
        raise ScanFormatError(f"{path}: written with scan schema version {version}, older than the version "
                              f"{SCAN_SCHEMA_VERSION} this priors3d reads; {REGENERATE_HINT}")
    if isinstance(version, int):
        raise ScanFormatError(f"{path}: written with scan schema version {version}, newer than the version "
                              f"{SCAN_SCHEMA_VERSION} this priors3d reads; update priors3d or {REGENERATE_HINT}")
    raise ScanFormatError(f"{path}: schema_version {version!r} is missing or not an integer; {REGENERATE_HINT}")


def _read_sidecar(path: Path) -> dict:
    side = sidecar_path(path)
    try:
        meta = read_json(side)
    except ValueError as exc:
        raise ScanFormatError(f"{side}: {exc}") from None
    if meta is None:
        raise ScanFormatError(f"{side} is missing (the save of {path} did not finish?); {REGENERATE_HINT}")
    if not isinstance(meta, dict):
        raise ScanFormatError(f"{side}: expected a JSON object; {REGENERATE_HINT}")
    _check_version(side, meta.get("schema_version"))
    return meta


def load_scan(path, verify: bool = True) -> Scan:
    """Read a scan written by :func:`save_scan`.

    With ``verify`` (default) the sidecar must exist, carry this schema version, and hold the npz's
    SHA-256; ``verify=False`` skips the sidecar (the npz's own header and zip CRCs are still checked).
    Raises :class:`ScanFormatError` naming the file and the problem for a missing file, a damaged or
    truncated npz, a missing or unexpected key, a wrong dtype or shape, a checksum mismatch, or
    another schema version.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanFormatError(f"{path}: scan file not found; {REGENERATE_HINT}")
    if verify:
        side = _read_sidecar(path)
        if sha256_file(path) != side.get("npz_sha256"):
            raise ScanFormatError(f"{path}: SHA-256 does not match the one in {sidecar_path(path).name} "
                                  f"(damaged or partly written file); {REGENERATE_HINT}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError) as exc:
        raise ScanFormatError(f"{path}: cannot be read as an npz ({type(exc).__name__}: {exc}); "
                              f"{REGENERATE_HINT}") from None
    missing = sorted(_REQUIRED_KEYS - arrays.keys())
    if missing:
        raise ScanFormatError(f"{path}: missing key(s) {missing}; {REGENERATE_HINT}")
    for key, arr in arrays.items():
        if key not in _NPZ_DTYPES:
            raise ScanFormatError(f"{path}: unexpected key {key!r}; expected only {sorted(_NPZ_DTYPES)}")
        if arr.dtype != np.dtype(_NPZ_DTYPES[key]):
            raise ScanFormatError(f"{path}: {key}: expected dtype {np.dtype(_NPZ_DTYPES[key]).name}, "
                                  f"got {arr.dtype.name}; {REGENERATE_HINT}")
    try:
        header = json.loads(arrays.pop("header").tobytes().decode("utf-8"))
        if not isinstance(header, dict):
            raise ValueError("not a JSON object")
    except ValueError as exc:
        raise ScanFormatError(f"{path}: header is not valid JSON ({exc}); {REGENERATE_HINT}") from None
    _check_version(path, header.get("schema_version"))
    if sorted(header.get("keys", [])) != sorted(list(arrays) + ["header"]):
        raise ScanFormatError(f"{path}: holds keys {sorted(arrays)}, the header lists {header.get('keys')}; "
                              f"{REGENERATE_HINT}")
    try:
        grid = VoxelGrid(tuple(header["grid"]["origin"]), header["grid"]["voxel_size"],
                         tuple(header["grid"]["shape"]))
        shapes = _check_array("mask_shapes", arrays.pop("mask_shapes"), (None, 3), np.int32)
        if (shapes < 0).any():
            _fail("mask_shapes", "holds negative sizes")
        sizes = np.prod(shapes.astype(np.int64), axis=1)
        ends = np.cumsum(sizes)
        crops = {}
        for key in ("complete_bits", "visible_bits"):
            bits = _check_array(key, arrays.pop(key), (int(sizes.sum()),), np.bool_)
            crops[key] = [bits[e - s:e].reshape(tuple(int(x) for x in shp)) for e, s, shp in zip(ends, sizes, shapes)]
        return Scan(name=header["name"], grid=grid, complete_crops=crops["complete_bits"],
                    visible_crops=crops["visible_bits"], meta=header.get("meta", {}), **arrays)
    except (ValueError, KeyError, TypeError) as exc:
        raise ScanFormatError(f"{path}: {exc}; {REGENERATE_HINT}") from None


def is_valid_scan(path) -> bool:
    """True when ``path`` and its sidecar exist, the sidecar has this schema version, and the npz's
    size and SHA-256 match it: the scan was written completely and need not be generated again.
    (Cheap: it hashes the file but does not parse it.)"""
    path = Path(path)
    if not path.is_file():
        return False
    try:
        side = _read_sidecar(path)
    except ScanFormatError:
        return False
    return (side.get("npz_bytes") == path.stat().st_size and side.get("npz") == path.name
            and side.get("npz_sha256") == sha256_file(path))
