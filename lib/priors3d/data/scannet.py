"""Readers for real ScanNet files: RGB-D streams (``.sens``), meshes, segments, aggregations, labels.

These are low-level readers; each returns plain numpy arrays (or a small dataclass) and validates the
file it reads. Every problem with a file raises :class:`ScanNetFormatError` (a ``ValueError``) whose
message names the file, the field and the offending value.

What is in a ScanNet scene folder, and which function reads it:

- ``<scene>.sens``: :func:`read_sens` / :func:`iter_sens_frames` (RGB-D frames and poses);
- ``<scene>_vh_clean_2.ply``: :func:`read_mesh` (vertices in the order the label files use);
- ``<scene>_vh_clean_2.0.010000.segs.json``: :func:`read_segments` (one segment id per mesh vertex);
- ``<scene>.aggregation.json`` / ``<scene>_vh_clean.aggregation.json``: :func:`read_aggregation`
  (objects: a raw label and a list of segments);
- ``scannetv2-labels.combined.tsv``: :func:`read_label_map` (raw category -> nyu40id, ...).

:func:`instance_labels` combines the last three into per-vertex semantic ids in the project's class set
(:mod:`priors3d.classes`) and per-vertex instance ids; :func:`scannet_class_id` is the one rule that
turns a ScanNet label into one of our classes (see its docstring for the mapping and the reasons).

:func:`scan_from_scannet` puts all of it together: one scene folder in, one validated
:class:`~priors3d.data.scan.Scan` out (fused TSDF, surface labels, instances, frames, point clouds),
built the way the synthetic scans are (:mod:`priors3d.synth.build`). Because ScanNet has no complete
object geometry (that needs Scan2CAD's CAD alignments), its complete masks equal its visible masks.

``.sens`` layout (little-endian, packed; see ScanNet's SensReader): a header (``uint32 version`` = 4,
``uint64`` name length + name bytes, four ``float32[16]`` row-major matrices: colour intrinsics, colour
extrinsics, depth intrinsics, depth extrinsics, ``int32`` colour and depth compression types, ``uint32``
colour width, height, depth width, height, ``float32 depth_shift``, ``uint64 num_frames``), then per
frame ``float32[16]`` camera-to-world, ``uint64`` colour and depth timestamps, ``uint64`` colour and
depth byte counts, and the two compressed payloads. Writers may append an IMU block after the frames;
the readers here ignore it. :func:`write_sens` writes the same layout (for tests and tiny fixtures).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Mapping, NamedTuple, Sequence

import numpy as np

from ..classes import VOID_ID, class_by_name

__all__ = [
    "ScanNetFormatError",
    "SENS_VERSION",
    "COLOR_COMPRESSION",
    "DEPTH_COMPRESSION",
    "SensHeader",
    "SensFrame",
    "SensData",
    "read_sens_header",
    "iter_sens_frames",
    "read_sens",
    "write_sens",
    "read_mesh",
    "read_segments",
    "AggregatedObject",
    "read_aggregation",
    "read_label_map",
    "NYU40_TO_CLASS",
    "RAW_CATEGORY_TO_CLASS",
    "scannet_class_id",
    "instance_labels",
    "LABEL_MAP_NAME",
    "ScanNetScene",
    "scannet_scene_files",
    "scan_from_scannet",
]


class ScanNetFormatError(ValueError):
    """A ScanNet file is malformed, truncated or uses an unsupported feature (message names file + field)."""


# ----------------------------------------------------------------------------------------------------
# .sens
# ----------------------------------------------------------------------------------------------------

SENS_VERSION = 4
#: compression type codes of the .sens header -> names (the codes are fixed by the format).
COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
_COLOR_SUPPORTED = (0, 1, 2)
_DEPTH_SUPPORTED = (0, 1)

#: sanity limits on sizes read from a file, checked before anything is allocated.
MAX_SENSOR_NAME_BYTES = 4096
MAX_IMAGE_SIDE = 16384
MAX_IMAGE_PIXELS = 64 * 1024 * 1024

_HEADER_FIXED = struct.Struct("<64f2i4If Q".replace(" ", ""))  # after version + name
_FRAME_HEAD = struct.Struct("<16f4Q")  # pose, ts_color, ts_depth, color bytes, depth bytes
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


def _err(path, field_name: str, value, why: str) -> ScanNetFormatError:
    return ScanNetFormatError(f"{path}: field {field_name}={value!r} {why}")


@dataclass
class SensHeader:
    """The header of a ``.sens`` file.

    Attributes:
        path: the file.
        version: format version (always 4 here).
        sensor_name: the recording device's name.
        intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth: (4, 4) float64, the stored
            float32 matrices (row-major). ScanNet's intrinsics are ``[[fx,0,cx,0],[0,fy,cy,0],[0,0,1,0],
            [0,0,0,1]]``; use :attr:`K_color` / :attr:`K_depth` for the (3, 3) pinhole matrix.
        color_compression, depth_compression: the integer codes (names in :data:`COLOR_COMPRESSION`,
            :data:`DEPTH_COMPRESSION`).
        color_width, color_height, depth_width, depth_height: image sizes in pixels.
        depth_shift: raw depth units per metre (ScanNet: 1000, i.e. raw depth is millimetres).
        num_frames: number of frames in the file.
        frames_offset: byte offset of the first frame.
    """

    path: Path
    version: int
    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: int
    depth_compression: int
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float
    num_frames: int
    frames_offset: int

    @property
    def color_compression_name(self) -> str:
        return COLOR_COMPRESSION[self.color_compression]

    @property
    def depth_compression_name(self) -> str:
        return DEPTH_COMPRESSION[self.depth_compression]

    @property
    def K_color(self) -> np.ndarray:
        """(3, 3) float64 colour intrinsics (validated by :func:`priors3d.geometry.check_intrinsics`)."""
        from ..geometry.camera import check_intrinsics

        return check_intrinsics(self.intrinsic_color[:3, :3].copy(), f"{self.path}: intrinsic_color")

    @property
    def K_depth(self) -> np.ndarray:
        """(3, 3) float64 depth intrinsics (validated by :func:`priors3d.geometry.check_intrinsics`)."""
        from ..geometry.camera import check_intrinsics

        return check_intrinsics(self.intrinsic_depth[:3, :3].copy(), f"{self.path}: intrinsic_depth")


@dataclass
class SensFrame:
    """One decoded RGB-D frame of a ``.sens`` file.

    Attributes:
        index: the frame's index in the file (0-based).
        cam_to_world: (4, 4) float64 camera-to-world pose as stored (may hold -inf / NaN).
        valid: True when every entry of ``cam_to_world`` is finite (ScanNet stores -inf where tracking
            was lost). Rigidity is not checked here; use :func:`priors3d.geometry.check_pose`.
        timestamp_color, timestamp_depth: the stored uint64 timestamps (microseconds in ScanNet).
        color: (color_height, color_width, 3) uint8 RGB.
        depth: (depth_height, depth_width) float32 metres = raw uint16 / depth_shift; 0 = no measurement.
    """

    index: int
    cam_to_world: np.ndarray
    valid: bool
    timestamp_color: int
    timestamp_depth: int
    color: np.ndarray
    depth: np.ndarray


@dataclass
class SensData(SensHeader):
    """A header plus the kept frames, stacked (N = number of kept frames).

    Attributes (besides :class:`SensHeader`'s):
        frame_indices: (N,) int64 index of each kept frame in the file.
        cam_to_world: (N, 4, 4) float64 camera-to-world poses as stored.
        valid: (N,) bool, True where the pose is finite (see :class:`SensFrame`).
        timestamps_color, timestamps_depth: (N,) uint64.
        color: (N, color_height, color_width, 3) uint8 RGB.
        depth: (N, depth_height, depth_width) float32 metres (0 = no measurement).
    """

    frame_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    cam_to_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    valid: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    timestamps_color: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint64))
    timestamps_depth: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint64))
    color: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0, 3), np.uint8))
    depth: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0), np.float32))


def _read_exact(f, n: int, path, field_name: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise _err(path, field_name, f"{len(data)} of {n} bytes", "is truncated (file ends early)")
    return data


def _check_size(path, name: str, value: int) -> None:
    if not 1 <= value <= MAX_IMAGE_SIDE:
        raise _err(path, name, value, f"must lie in [1, {MAX_IMAGE_SIDE}] pixels")


def _parse_header(f, path, file_size: int) -> SensHeader:
    (version,) = _U32.unpack(_read_exact(f, 4, path, "version"))
    if version != SENS_VERSION:
        raise _err(path, "version", version, f"is not supported (expected {SENS_VERSION})")
    (name_len,) = _U64.unpack(_read_exact(f, 8, path, "sensor_name length"))
    if name_len > MAX_SENSOR_NAME_BYTES or name_len > file_size - f.tell():
        raise _err(path, "sensor_name length", name_len,
                   f"exceeds the limit {MAX_SENSOR_NAME_BYTES} or the bytes left in the file")
    sensor_name = _read_exact(f, name_len, path, "sensor_name").decode("utf-8", errors="replace")
    vals = _HEADER_FIXED.unpack(_read_exact(f, _HEADER_FIXED.size, path, "header"))
    mats = [np.array(vals[16 * i:16 * (i + 1)], dtype=np.float64).reshape(4, 4) for i in range(4)]
    color_comp, depth_comp, cw, ch, dw, dh, depth_shift, num_frames = vals[64:]
    for field, code, names, supported in (("color_compression_type", color_comp, COLOR_COMPRESSION, _COLOR_SUPPORTED),
                                          ("depth_compression_type", depth_comp, DEPTH_COMPRESSION, _DEPTH_SUPPORTED)):
        if code not in names:
            raise _err(path, field, code, f"is not a known code {sorted(names)}")
        if code not in supported:
            raise _err(path, field, code, f"({names[code]}) is not supported; supported: {[names[c] for c in supported]}")
    for name, value in (("color_width", cw), ("color_height", ch), ("depth_width", dw), ("depth_height", dh)):
        _check_size(path, name, value)
    if cw * ch > MAX_IMAGE_PIXELS:
        raise _err(path, "color_width*color_height", cw * ch, f"exceeds {MAX_IMAGE_PIXELS} pixels")
    if dw * dh > MAX_IMAGE_PIXELS:
        raise _err(path, "depth_width*depth_height", dw * dh, f"exceeds {MAX_IMAGE_PIXELS} pixels")
    if not (math.isfinite(depth_shift) and depth_shift > 0):
        raise _err(path, "depth_shift", depth_shift, "must be a positive finite number")
    frames_offset = f.tell()
    max_frames = (file_size - frames_offset) // _FRAME_HEAD.size
    if num_frames > max_frames:
        raise _err(path, "num_frames", num_frames,
                   f"is more than the {file_size - frames_offset} bytes left can hold (at most {max_frames})")
    return SensHeader(Path(path), version, sensor_name, *mats, color_comp, depth_comp, cw, ch, dw, dh,
                      float(depth_shift), int(num_frames), frames_offset)


def read_sens_header(path) -> SensHeader:
    """Read and validate only the header of a ``.sens`` file (cheap: no frame is read)."""
    path = Path(path)
    with open(path, "rb") as f:
        return _parse_header(f, path, os.fstat(f.fileno()).st_size)


def _max_color_bytes(h: SensHeader) -> int:
    # raw is exactly 3*W*H; compressed images of natural content are smaller, so allow generous slack.
    return 3 * h.color_width * h.color_height * 2 + 65536


def _max_depth_bytes(h: SensHeader) -> int:
    # zlib's worst case grows its input by ~0.1% plus a few bytes; allow far more than that.
    return 2 * h.depth_width * h.depth_height * 2 + 65536


def _decode_color(data: bytes, h: SensHeader, idx: int) -> np.ndarray:
    field_name = f"frame[{idx}].color"
    shape = (h.color_height, h.color_width, 3)
    if h.color_compression == 0:
        if len(data) != math.prod(shape):
            raise _err(h.path, field_name, f"{len(data)} bytes", f"must hold {math.prod(shape)} raw RGB bytes")
        return np.frombuffer(data, np.uint8).reshape(shape).copy()
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.size != (h.color_width, h.color_height):  # checked before decoding the pixels
                raise _err(h.path, field_name, f"size {im.size}",
                           f"differs from the header's {(h.color_width, h.color_height)}")
            arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except ScanNetFormatError:
        raise
    except Exception as e:  # PIL raises many types for corrupt streams
        raise _err(h.path, field_name, f"{len(data)} bytes",
                   f"is not a decodable {h.color_compression_name} image ({e})") from None
    return arr


def _decode_depth(data: bytes, h: SensHeader, idx: int) -> np.ndarray:
    field_name = f"frame[{idx}].depth"
    n = 2 * h.depth_width * h.depth_height
    if h.depth_compression == 1:
        d = zlib.decompressobj()
        try:
            raw = d.decompress(data, n + 1)  # never inflates more than one byte past the expected size
        except zlib.error as e:
            raise _err(h.path, field_name, f"{len(data)} bytes", f"is not a valid zlib stream ({e})") from None
        if len(raw) != n or d.unconsumed_tail:
            raise _err(h.path, field_name, f"{len(raw)}+ bytes", f"must inflate to exactly {n} bytes")
    else:
        raw = data
        if len(raw) != n:
            raise _err(h.path, field_name, f"{len(raw)} bytes", f"must hold {n} raw uint16 bytes")
    depth_u16 = np.frombuffer(raw, dtype="<u2").reshape(h.depth_height, h.depth_width)
    return depth_u16.astype(np.float32) / np.float32(h.depth_shift)


def _check_skip(frame_skip, max_frames) -> None:
    if isinstance(frame_skip, bool) or not isinstance(frame_skip, (int, np.integer)) or frame_skip < 1:
        raise ValueError(f"frame_skip={frame_skip!r} must be a positive integer")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer))
                                   or max_frames < 0):
        raise ValueError(f"max_frames={max_frames!r} must be None or a non-negative integer")


def _iter_frames(f, h: SensHeader, file_size: int, frame_skip: int, max_frames) -> Iterator[SensFrame]:
    kept = 0
    f.seek(h.frames_offset)
    max_c, max_d = _max_color_bytes(h), _max_depth_bytes(h)
    for idx in range(h.num_frames):
        if max_frames is not None and kept >= max_frames:
            return
        vals = _FRAME_HEAD.unpack(_read_exact(f, _FRAME_HEAD.size, h.path, f"frame[{idx}] header"))
        n_color, n_depth = vals[18], vals[19]
        left = file_size - f.tell()
        for name, n, limit in ((f"frame[{idx}].color_size_bytes", n_color, max_c),
                               (f"frame[{idx}].depth_size_bytes", n_depth, max_d)):
            if n > limit:
                raise _err(h.path, name, n, f"exceeds the limit {limit} for this image size")
        if n_color + n_depth > left:
            raise _err(h.path, f"frame[{idx}].color_size_bytes+depth_size_bytes", n_color + n_depth,
                       f"exceeds the {left} bytes left in the file (truncated)")
        if idx % frame_skip:
            f.seek(n_color + n_depth, os.SEEK_CUR)
            continue
        color = _decode_color(_read_exact(f, n_color, h.path, f"frame[{idx}].color"), h, idx)
        depth = _decode_depth(_read_exact(f, n_depth, h.path, f"frame[{idx}].depth"), h, idx)
        pose = np.array(vals[:16], dtype=np.float64).reshape(4, 4)
        kept += 1
        yield SensFrame(idx, pose, bool(np.isfinite(pose).all()), int(vals[16]), int(vals[17]), color, depth)


def iter_sens_frames(path, frame_skip: int = 1, max_frames: int | None = None) -> Iterator[SensFrame]:
    """Stream the frames of a ``.sens`` file one at a time (memory: one frame).

    Keeps frames ``0, frame_skip, 2*frame_skip, ...`` (skipped frames are seeked over, not decoded), at
    most ``max_frames`` of them (None: all). Yields :class:`SensFrame`. Raises ScanNetFormatError for a
    malformed, truncated or unsupported file (possibly after some frames were yielded).
    """
    _check_skip(frame_skip, max_frames)
    path = Path(path)
    with open(path, "rb") as f:
        file_size = os.fstat(f.fileno()).st_size
        h = _parse_header(f, path, file_size)
        yield from _iter_frames(f, h, file_size, int(frame_skip), max_frames)


def read_sens(path, frame_skip: int = 1, max_frames: int | None = None) -> SensData:
    """Read a ScanNet ``.sens`` RGB-D stream: header, poses and decoded images of the kept frames.

    The file is streamed frame by frame (see :func:`iter_sens_frames` for ``frame_skip`` and
    ``max_frames``); only the kept, decoded frames are held in memory, so for a full scan
    (thousands of 1296x968 frames) choose ``frame_skip`` / ``max_frames`` or use the iterator.
    Every size read from the file is bounded (name length, image sizes, frame count against the file
    size, per-frame byte counts against the image size and the bytes left) before anything is allocated.

    Returns :class:`SensData` with ``color`` (N, Hc, Wc, 3) uint8 RGB (JPEG/PNG decoded by PIL, or raw),
    ``depth`` (N, Hd, Wd) float32 metres (``uint16 / depth_shift``, computed in float32; 0 = no
    measurement), ``cam_to_world`` (N, 4, 4) float64 and ``valid`` (N,) bool (False for the -inf poses
    ScanNet stores where tracking was lost; such frames are kept, not dropped).

    Raises:
        ScanNetFormatError: malformed, truncated or unsupported file (names file, field and value).
        ValueError: bad ``frame_skip`` / ``max_frames``.
    """
    _check_skip(frame_skip, max_frames)
    path = Path(path)
    with open(path, "rb") as f:
        file_size = os.fstat(f.fileno()).st_size
        h = _parse_header(f, path, file_size)
        frames = list(_iter_frames(f, h, file_size, int(frame_skip), max_frames))
    n = len(frames)
    return SensData(
        **{k: getattr(h, k) for k in SensHeader.__dataclass_fields__},
        frame_indices=np.array([fr.index for fr in frames], dtype=np.int64),
        cam_to_world=np.stack([fr.cam_to_world for fr in frames]) if n else np.zeros((0, 4, 4)),
        valid=np.array([fr.valid for fr in frames], dtype=bool),
        timestamps_color=np.array([fr.timestamp_color for fr in frames], dtype=np.uint64),
        timestamps_depth=np.array([fr.timestamp_depth for fr in frames], dtype=np.uint64),
        color=np.stack([fr.color for fr in frames]) if n
        else np.zeros((0, h.color_height, h.color_width, 3), np.uint8),
        depth=np.stack([fr.depth for fr in frames]) if n
        else np.zeros((0, h.depth_height, h.depth_width), np.float32),
    )


def _as_4x4(m, name: str) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape == (3, 3):
        out = np.eye(4)
        out[:3, :3] = m
        return out
    if m.shape != (4, 4):
        raise ValueError(f"{name} must have shape (3, 3) or (4, 4), got {m.shape}")
    return m


def write_sens(
    path,
    color,
    depth,
    cam_to_world,
    intrinsic_color,
    intrinsic_depth,
    *,
    depth_shift: float = 1000.0,
    sensor_name: str = "priors3d",
    extrinsic_color=None,
    extrinsic_depth=None,
    timestamps_color=None,
    timestamps_depth=None,
    color_compression: str = "jpeg",
    jpeg_quality: int = 95,
) -> Path:
    """Write a ``.sens`` file in ScanNet's layout (version 4); for tests and tiny fixtures.

    Args:
        color: (N, Hc, Wc, 3) uint8 RGB.
        depth: (N, Hd, Wd) uint16 raw depth (written as is), or float metres (written as
            ``round(depth * depth_shift)``; 0, negative, NaN and inf become 0 = no measurement; a value
            beyond the uint16 range raises ValueError). Compressed with zlib (``zlib_ushort``).
        cam_to_world: (N, 4, 4) poses (stored as float32; -inf is allowed, to mark lost tracking).
        intrinsic_color, intrinsic_depth: (3, 3) or (4, 4); a 3x3 is embedded in a 4x4 identity.
        depth_shift: raw units per metre. sensor_name: stored name.
        extrinsic_color, extrinsic_depth: (4, 4), identity by default.
        timestamps_color, timestamps_depth: (N,) non-negative ints; default ``0, 1, 2, ...``.
        color_compression: ``"jpeg"`` (as ScanNet), ``"png"`` or ``"raw"``.
        jpeg_quality: JPEG quality 1..95.

    An empty IMU block (``uint64 0``) follows the frames, as ScanNet's C++ writer appends one.
    Returns the path.
    """
    from PIL import Image

    color = np.asarray(color)
    depth = np.asarray(depth)
    poses = np.asarray(cam_to_world, dtype=np.float64)
    if color.ndim != 4 or color.shape[-1] != 3 or color.dtype != np.uint8:
        raise ValueError(f"color must be (N, H, W, 3) uint8, got {color.shape} {color.dtype}")
    n = color.shape[0]
    if depth.ndim != 3 or depth.shape[0] != n:
        raise ValueError(f"depth must be (N={n}, H, W), got {depth.shape}")
    if poses.shape != (n, 4, 4):
        raise ValueError(f"cam_to_world must be (N={n}, 4, 4), got {poses.shape}")
    if not (math.isfinite(depth_shift) and depth_shift > 0):
        raise ValueError(f"depth_shift={depth_shift!r} must be a positive finite number")
    codes = {v: k for k, v in COLOR_COMPRESSION.items() if k in _COLOR_SUPPORTED}
    if color_compression not in codes:
        raise ValueError(f"color_compression={color_compression!r}; expected one of {sorted(codes)}")
    if depth.dtype == np.uint16:
        raw_depth = depth
    else:
        d = np.asarray(depth, dtype=np.float64) * depth_shift
        d[~np.isfinite(d) | (d < 0)] = 0.0
        d = np.rint(d)
        if d.max(initial=0) > np.iinfo(np.uint16).max:
            raise ValueError(f"depth * depth_shift reaches {d.max()}, beyond the uint16 range")
        raw_depth = d.astype(np.uint16)
    ts_c = np.arange(n, dtype=np.uint64) if timestamps_color is None else np.asarray(timestamps_color, np.uint64)
    ts_d = np.arange(n, dtype=np.uint64) if timestamps_depth is None else np.asarray(timestamps_depth, np.uint64)
    if ts_c.shape != (n,) or ts_d.shape != (n,):
        raise ValueError(f"timestamps must have shape ({n},), got {ts_c.shape} and {ts_d.shape}")
    mats = [_as_4x4(intrinsic_color, "intrinsic_color"),
            _as_4x4(np.eye(4) if extrinsic_color is None else extrinsic_color, "extrinsic_color"),
            _as_4x4(intrinsic_depth, "intrinsic_depth"),
            _as_4x4(np.eye(4) if extrinsic_depth is None else extrinsic_depth, "extrinsic_depth")]
    name = sensor_name.encode("utf-8")
    ch, cw = color.shape[1:3]
    dh, dw = depth.shape[1:3]
    path = Path(path)
    with open(path, "wb") as f:
        f.write(_U32.pack(SENS_VERSION) + _U64.pack(len(name)) + name)
        f.write(_HEADER_FIXED.pack(*np.concatenate([m.ravel() for m in mats]).tolist(),
                                   codes[color_compression], 1, cw, ch, dw, dh, depth_shift, n))
        for i in range(n):
            if color_compression == "raw":
                c_bytes = np.ascontiguousarray(color[i]).tobytes()
            else:
                buf = io.BytesIO()
                kw = {"quality": int(jpeg_quality)} if color_compression == "jpeg" else {}
                Image.fromarray(color[i]).save(buf, format=color_compression.upper(), **kw)
                c_bytes = buf.getvalue()
            d_bytes = zlib.compress(np.ascontiguousarray(raw_depth[i], dtype="<u2").tobytes())
            f.write(_FRAME_HEAD.pack(*poses[i].ravel().tolist(), int(ts_c[i]), int(ts_d[i]),
                                     len(c_bytes), len(d_bytes)))
            f.write(c_bytes)
            f.write(d_bytes)
        f.write(_U64.pack(0))  # empty IMU block
    return path


# ----------------------------------------------------------------------------------------------------
# Mesh, segments, aggregation, labels
# ----------------------------------------------------------------------------------------------------


def read_mesh(ply_path, require_colors: bool = True):
    """Read a ScanNet mesh (``*_vh_clean_2.ply``) as a ``trimesh.Trimesh``, vertex order preserved.

    The mesh is loaded without any processing (no vertex merging or reordering), so vertex ``i`` is
    the ``i``-th vertex of the file, the one the segment / label files refer to.
    ``mesh.vertices`` is (V, 3) float64 metres, ``mesh.faces`` (F, 3) int64, and
    ``mesh.visual.vertex_colors`` (V, 4) uint8 RGBA.

    Raises ScanNetFormatError naming the file if it cannot be read as a triangle mesh, or (with
    ``require_colors``) if it has no per-vertex colours.
    """
    import trimesh

    ply_path = Path(ply_path)
    if not ply_path.is_file():
        raise FileNotFoundError(f"{ply_path}: no such mesh file")
    try:
        mesh = trimesh.load(ply_path, file_type="ply", process=False, force="mesh")
    except Exception as e:
        raise ScanNetFormatError(f"{ply_path}: cannot be read as a PLY mesh ({e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0:
        raise ScanNetFormatError(f"{ply_path}: field vertex holds no vertices (not a triangle mesh)")
    if require_colors and getattr(mesh.visual, "kind", None) != "vertex":
        raise ScanNetFormatError(f"{ply_path}: field vertex has no red/green/blue colour properties")
    return mesh


def _load_json(path, what: str):
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such {what} file") from None
    try:
        return path, json.loads(text)
    except json.JSONDecodeError as e:
        raise ScanNetFormatError(f"{path}: is not valid JSON ({e})") from None


def _int_list(path, field_name: str, value) -> np.ndarray:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise _err(path, field_name, type(value).__name__ if not isinstance(value, list) else "a list with non-integers",
                   "must be a list of integers")
    arr = np.array(value, dtype=np.int64)
    if arr.size and arr.min() < 0:
        raise _err(path, field_name, int(arr.min()), "must hold non-negative ids")
    return arr


def read_segments(segs_json, num_vertices: int | None = None) -> np.ndarray:
    """Read an over-segmentation file (``*_vh_clean_2.0.010000.segs.json``, key ``segIndices``).

    Returns (V,) int64: the segment id of each mesh vertex (ids are arbitrary non-negative integers,
    not contiguous). With ``num_vertices``, checks that V matches the mesh.

    Raises ScanNetFormatError naming the file and key (invalid JSON, missing ``segIndices``, non-integer
    or negative entries, wrong length).
    """
    path, obj = _load_json(segs_json, "segments")
    if not isinstance(obj, dict) or "segIndices" not in obj:
        raise ScanNetFormatError(f"{path}: missing key 'segIndices' (not a ScanNet segments file)")
    seg = _int_list(path, "segIndices", obj["segIndices"])
    if num_vertices is not None and len(seg) != num_vertices:
        raise _err(path, "segIndices length", len(seg), f"differs from the mesh's {num_vertices} vertices")
    return seg


class AggregatedObject(NamedTuple):
    """One annotated object: ``object_id`` (0-based int), raw ``label`` string, ``segments`` (S,) int64."""

    object_id: int
    label: str
    segments: np.ndarray


def read_aggregation(agg_json) -> list[AggregatedObject]:
    """Read an object aggregation file (``*.aggregation.json`` / ``*_vh_clean.aggregation.json``).

    Each entry of ``segGroups`` needs ``objectId`` (int), ``label`` (str, a raw ScanNet category) and
    ``segments`` (list of segment ids). Returns one :class:`AggregatedObject` per group, in file order.

    Raises ScanNetFormatError naming the file and field for invalid JSON, a missing key, a wrong type,
    or a repeated ``objectId``.
    """
    path, obj = _load_json(agg_json, "aggregation")
    if not isinstance(obj, dict) or "segGroups" not in obj:
        raise ScanNetFormatError(f"{path}: missing key 'segGroups' (not a ScanNet aggregation file)")
    groups = obj["segGroups"]
    if not isinstance(groups, list):
        raise _err(path, "segGroups", type(groups).__name__, "must be a list")
    out, seen = [], set()
    for i, g in enumerate(groups):
        if not isinstance(g, dict):
            raise _err(path, f"segGroups[{i}]", type(g).__name__, "must be an object")
        for key in ("objectId", "label", "segments"):
            if key not in g:
                raise ScanNetFormatError(f"{path}: segGroups[{i}] is missing key {key!r}")
        oid, label = g["objectId"], g["label"]
        if isinstance(oid, bool) or not isinstance(oid, int) or oid < 0:
            raise _err(path, f"segGroups[{i}].objectId", oid, "must be a non-negative integer")
        if oid in seen:
            raise _err(path, f"segGroups[{i}].objectId", oid, "is repeated")
        if not isinstance(label, str):
            raise _err(path, f"segGroups[{i}].label", label, "must be a string")
        seen.add(oid)
        out.append(AggregatedObject(oid, label, _int_list(path, f"segGroups[{i}].segments", g["segments"])))
    return out


def read_label_map(tsv, key: str = "raw_category", value: str = "nyu40id") -> dict:
    """Read ``scannetv2-labels.combined.tsv`` as a dict from column ``key`` to column ``value``.

    The file is tab-separated with a header row (columns include ``raw_category``, ``category``,
    ``nyu40id``, ``nyu40class``, ``eigen13id``, ``ShapeNetCore55``, ``mpcat40``...). Rows with an empty
    ``value`` are skipped. Values are ``int`` when every non-empty value of the column is an integer
    (e.g. ``nyu40id``), else ``str``.

    Raises ScanNetFormatError naming the file for a missing column or a key mapped to two values.
    """
    path = Path(tsv)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f, delimiter="\t")
            rows = list(reader)
            columns = list(reader.fieldnames or [])
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such label map file") from None
    for col in (key, value):
        if col not in columns:
            raise ScanNetFormatError(f"{path}: missing column {col!r}; columns are {columns}")
    pairs = [(r[key], (r[value] or "").strip()) for r in rows if (r[value] or "").strip() != ""]
    try:
        converted = [(k, int(v)) for k, v in pairs]
    except ValueError:
        converted = pairs
    out: dict = {}
    for k, v in converted:
        if k in out and out[k] != v:
            raise _err(path, f"{value} of {key}={k!r}", v, f"conflicts with an earlier row ({out[k]!r})")
        out[k] = v
    return out


#: NYU40 id -> our class name (every other NYU40 id is void). See :func:`scannet_class_id`.
NYU40_TO_CLASS: dict[int, str] = {
    1: "wall",
    2: "floor",
    3: "cabinet",
    5: "chair",
    6: "sofa",
    7: "table",
    10: "bookshelf",
    14: "table",  # desk
    25: "display",  # television
    36: "bathtub",
}

#: raw ScanNet category (lower case) -> our class name, for objects that NYU40 lumps into
#: ``otherfurniture`` (39) / ``otherprop`` (40). Checked before :data:`NYU40_TO_CLASS`.
RAW_CATEGORY_TO_CLASS: dict[str, str] = {
    "trash can": "trashbin",
    "trash bin": "trashbin",
    "trashcan": "trashbin",
    "garbage bin": "trashbin",
    "garbage can": "trashbin",
    "wastebasket": "trashbin",
    "waste basket": "trashbin",
    "waste bin": "trashbin",
    "recycling bin": "trashbin",
    "recycle bin": "trashbin",
    "monitor": "display",
    "computer monitor": "display",
    "tv": "display",
    "television": "display",
    "display": "display",
}


def scannet_class_id(raw_category: str | None, nyu40id: int | None) -> int:
    """The project's semantic id (:mod:`priors3d.classes`) for a ScanNet object label.

    The rule, in order:

    1. the raw category (lower-cased, stripped) is looked up in :data:`RAW_CATEGORY_TO_CLASS`. This is
       needed because NYU40 has no trash-bin class (ScanNet's "trash can" maps to NYU40 39
       ``otherfurniture``) and files computer monitors under ``otherprop``, while RevealNet / Scan2CAD's
       trashbin and display classes (ShapeNet "trash bin" and "display"/monitor) contain them;
    2. otherwise the NYU40 id is looked up in :data:`NYU40_TO_CLASS`: wall 1, floor 2, cabinet 3,
       chair 5, sofa 6, table 7 and desk 14 (ShapeNet's table category includes desks), bookshelf 10,
       television 25 (a display), bathtub 36;
    3. everything else (including unknown labels, ``nyu40id`` None/0, beds, doors, ...) is void (0).
    """
    if raw_category is not None:
        name = RAW_CATEGORY_TO_CLASS.get(raw_category.strip().lower())
        if name is not None:
            return class_by_name(name).id
    if nyu40id is not None:
        name = NYU40_TO_CLASS.get(int(nyu40id))
        if name is not None:
            return class_by_name(name).id
    return VOID_ID


def instance_labels(
    seg_ids: np.ndarray,
    aggregation: Sequence[AggregatedObject],
    label_map: Mapping[str, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex semantic and instance ids from segments, an aggregation and a label map.

    Args:
        seg_ids: (V,) integer segment id per vertex (:func:`read_segments`).
        aggregation: objects from :func:`read_aggregation`.
        label_map: raw category -> NYU40 id (:func:`read_label_map` with its defaults).

    Returns:
        semantic: (V,) int64 ids in our class set (:func:`scannet_class_id`); 0 = void, which covers
            vertices in no object and objects whose label maps to none of our classes.
        instance: (V,) int64, ``object_id + 1`` for vertices of *thing* objects (as ScanNet's
            benchmark numbers instances from 1), 0 elsewhere: void, wall and floor have no instances.

    Segment ids of the aggregation that no vertex has are ignored. Should two objects claim the same
    segment, the later one in the aggregation wins.
    """
    seg_ids = np.asarray(seg_ids)
    if seg_ids.ndim != 1 or not np.issubdtype(seg_ids.dtype, np.integer):
        raise ValueError(f"seg_ids must be a (V,) integer array, got shape {seg_ids.shape} {seg_ids.dtype}")
    from ..classes import CLASSES

    is_thing = {c.id: c.is_thing for c in CLASSES}
    semantic = np.zeros(len(seg_ids), dtype=np.int64)
    instance = np.zeros(len(seg_ids), dtype=np.int64)
    for obj in aggregation:
        sem = scannet_class_id(obj.label, label_map.get(obj.label))
        mask = np.isin(seg_ids, np.asarray(obj.segments, dtype=np.int64))
        semantic[mask] = sem
        instance[mask] = obj.object_id + 1 if is_thing[sem] else 0
    return semantic, instance


# ----------------------------------------------------------------------------------------------------
# A whole scene -> Scan
# ----------------------------------------------------------------------------------------------------

LABEL_MAP_NAME = "scannetv2-labels.combined.tsv"


class ScanNetScene(NamedTuple):
    """The files of one ScanNet scene folder (see :func:`scannet_scene_files`)."""

    name: str
    sens: Path
    mesh: Path
    segments: Path
    aggregation: Path
    label_map: Path


def _need(path: Path, what: str) -> Path:
    if not path.is_file():
        raise ScanNetFormatError(f"{path}: missing {what} file (expected {path.name} in {path.parent})")
    return path


def scannet_scene_files(scene_dir, label_map_path=None) -> ScanNetScene:
    """Locate the files of a ScanNet scene folder ``sceneXXXX_XX/`` (named after the folder).

    Expected: ``<scene>.sens``, ``<scene>_vh_clean_2.ply``, ``<scene>_vh_clean_2.0.010000.segs.json``,
    ``<scene>.aggregation.json`` (or, as in the ScanNet v2 release, ``<scene>_vh_clean.aggregation.json``)
    and the label map ``label_map_path`` (default: ``scannetv2-labels.combined.tsv`` in the scene
    folder, else in its parent). Raises ScanNetFormatError naming the first file that is missing.
    """
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise ScanNetFormatError(f"{scene_dir}: missing scene folder (expected a directory sceneXXXX_XX)")
    name = scene_dir.name
    sens = _need(scene_dir / f"{name}.sens", "RGB-D stream")
    mesh = _need(scene_dir / f"{name}_vh_clean_2.ply", "mesh")
    segs = _need(scene_dir / f"{name}_vh_clean_2.0.010000.segs.json", "segments")
    agg_candidates = [scene_dir / f"{name}.aggregation.json", scene_dir / f"{name}_vh_clean.aggregation.json"]
    agg = next((p for p in agg_candidates if p.is_file()), None)
    if agg is None:
        raise ScanNetFormatError(f"{agg_candidates[0]}: missing aggregation file (expected "
                                 f"{agg_candidates[0].name} or {agg_candidates[1].name} in {scene_dir})")
    if label_map_path is not None:
        label_map = _need(Path(label_map_path), "label map")
    else:
        candidates = [scene_dir / LABEL_MAP_NAME, scene_dir.parent / LABEL_MAP_NAME]
        label_map = next((p for p in candidates if p.is_file()), None)
        if label_map is None:
            raise ScanNetFormatError(f"{candidates[0]}: missing label map file (expected {LABEL_MAP_NAME} in "
                                     f"{scene_dir} or {scene_dir.parent}, or pass label_map_path)")
    return ScanNetScene(name, sens, mesh, segs, agg, label_map)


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
    if not frame.valid:
        return False
    from ..geometry.camera import check_pose

    try:
        check_pose(frame.cam_to_world)
    except ValueError:
        return False
    return True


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
    2. **Reconstruction.** The kept frames are fused into a TSDF (:class:`~priors3d.fusion.TSDFVolume`,
       truncation ``trunc_voxels``) on a grid covering the mesh's bounds plus ``margin_voxels`` voxels
       on every side, its origin snapped to a multiple of ``voxel_size``. ScanNet's world frame is
       already the project's (metres, z up, floor near z = 0 after ScanNet's alignment), so no axis
       change is applied.
    3. **Surface labels.** An observed surface voxel (``weight > 0`` and ``|tsdf| < 1``, as in the
       synthetic scans) takes the labels of its nearest mesh vertex (any vertex, annotated or not, so
       unannotated surface stays void instead of borrowing a neighbour's label) when that vertex lies
       within ``label_distance_voxels`` voxels of its centre; else it stays (0, 0). The per-vertex
       labels come from :func:`instance_labels` (classes by :func:`scannet_class_id`). This relies on
       the mesh being dense relative to the voxels (``vh_clean_2`` meshes have vertices a few cm apart).
    4. **Instances.** Thing objects of the aggregation that own at least one vertex and at least one
       labelled surface voxel are renumbered 1..M in ``objectId`` order (``meta["source_object_ids"]``
       maps rows back; objects without a labelled voxel are listed in ``meta["dropped_object_ids"]``).
       The *box* of an instance is the bounding box of its mesh vertices: amodal only as far as the
       mesh shows (ScanNet has no complete geometry of the objects without Scan2CAD CAD alignments,
       so unseen backs or undersides are not in it). An instance's voxels are also limited to the
       voxels that touch its box (a voxel whose nearest vertex is an instance's vertex but that lies
       beyond the box keeps its semantic class with instance 0), as :class:`Scan` requires.
       The *complete* mask equals the *visible* mask: the instance's observed surface voxels. Hence
       completeness is 1 by definition here (recorded as ``meta["completeness"]``); real ScanNet data
       cannot supply RevealNet's complete targets on its own.
    5. **Frames and point clouds.** The scan stores the kept frames' depth, colour and pose and the
       intrinsics; every ``point_frame_stride``-th kept frame gets a world point cloud voxel-downsampled
       at ``point_voxel_size`` (:func:`~priors3d.synth.build.frame_point_clouds`).

    Args:
        scene_dir: the scene folder ``sceneXXXX_XX`` (files named after it; see
            :func:`scannet_scene_files`).
        voxel_size: voxel edge in metres. frame_skip: keep every k-th frame (>= 1).
        max_frames: at most this many usable frames (None: all). trunc_voxels: TSDF truncation.
        image_size: None (the depth images' size) or (width, height) of the stored frames.
        name: the scan's name (default: the folder's name).
        label_map_path: the label map tsv (default: see :func:`scannet_scene_files`).
        margin_voxels: voxels added around the mesh bounds (>= 1).
        label_distance_voxels: how far (voxels) the nearest vertex may lie for a voxel to take its label.
        point_frame_stride, point_voxel_size: per-frame point clouds (see step 5).
        device: torch device for the fusion.

    Memory: every kept frame is held as float32 depth and uint8 colour; for a full scene at 640 x 480
    choose ``frame_skip`` / ``max_frames`` / ``image_size`` accordingly.

    Returns:
        a validated :class:`~priors3d.data.scan.Scan`; ``meta`` holds ``generator``, ``source``
        (``"scannet"``), ``scene``, ``files``, ``settings``, ``frame_indices`` (indices in the .sens of
        the stored frames), ``skipped_invalid_pose`` (indices read but skipped), ``source_object_ids``,
        ``source_labels``, ``dropped_object_ids``, ``world_frame`` and ``completeness``.
    Raises:
        ScanNetFormatError: a missing file (named) or a malformed one; ValueError: bad arguments, or
        no frame with a usable pose.
    """
    from ..classes import CLASSES
    from ..data.scan import Scan
    from ..fusion import TSDFVolume
    from ..geometry import VoxelGrid
    from ..synth.build import frame_point_clouds

    def positive(value, label, integer=False, low_ok=False):
        kind_ok = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
        if isinstance(value, bool) or not kind_ok or not math.isfinite(value) or value < (1 if integer else 0) \
                or (not integer and value == 0):
            raise ValueError(f"{label}={value!r} must be a positive {'integer' if integer else 'finite number'}")

    positive(voxel_size, "voxel_size")
    positive(trunc_voxels, "trunc_voxels")
    positive(label_distance_voxels, "label_distance_voxels")
    positive(point_voxel_size, "point_voxel_size")
    positive(margin_voxels, "margin_voxels", integer=True)
    positive(point_frame_stride, "point_frame_stride", integer=True)
    _check_skip(frame_skip, max_frames)
    if image_size is not None:
        size = tuple(image_size) if isinstance(image_size, (tuple, list)) else ()
        if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 1
                                     for s in size):
            raise ValueError(f"image_size={image_size!r} must be None or (width, height), positive integers")
        image_size = (int(size[0]), int(size[1]))
    files = scannet_scene_files(scene_dir, label_map_path)
    if name is None:
        name = files.name
    if not isinstance(name, str) or not name:
        raise ValueError(f"name={name!r} must be a non-empty string")
    voxel_size = float(voxel_size)

    # annotations on the mesh ---------------------------------------------------------------------
    mesh = read_mesh(files.mesh, require_colors=False)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    seg_ids = read_segments(files.segments, num_vertices=len(vertices))
    aggregation = read_aggregation(files.aggregation)
    label_map = read_label_map(files.label_map)
    v_semantic, v_instance = instance_labels(seg_ids, aggregation, label_map)

    # frames ---------------------------------------------------------------------------------------
    header = read_sens_header(files.sens)
    K_depth = header.K_depth
    K_color = header.K_color
    depth_size = (header.depth_width, header.depth_height)
    out_size = image_size or depth_size
    K = _scaled_intrinsics(K_depth, depth_size, out_size) if out_size != depth_size else K_depth.copy()
    rows, cols, inside = _color_lookup(K_color, K, (header.color_width, header.color_height), out_size)
    depths, colors, poses, kept, skipped = [], [], [], [], []
    for frame in iter_sens_frames(files.sens, frame_skip=frame_skip):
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
        raise ValueError(f"{files.sens}: no frame with a valid pose among those read "
                         f"(frame_skip={frame_skip}, {len(skipped)} skipped for invalid poses)")
    depth = np.stack(depths)
    color = np.stack(colors)
    poses = np.stack(poses).astype(np.float64)

    # reconstruction -------------------------------------------------------------------------------
    margin = margin_voxels * voxel_size
    lower = np.floor(vertices.min(0) / voxel_size) * voxel_size - margin
    upper = vertices.max(0) + margin
    grid = VoxelGrid.from_bounds(lower, upper, voxel_size)
    volume = TSDFVolume(grid, trunc_voxels=trunc_voxels, device=device)
    for n in range(len(depth)):
        volume.integrate(depth[n], K, poses[n])
    tsdf = volume.tsdf.cpu().numpy().astype(np.float32)
    weight = volume.weight.cpu().numpy().astype(np.float32)

    # surface labels from the nearest vertex ------------------------------------------------------
    from scipy.spatial import cKDTree

    semantic = np.zeros(grid.shape, np.uint8)
    raw_instance = np.zeros(grid.shape, np.int64)  # object_id + 1, before renumbering
    idx = np.argwhere((weight > 0) & (np.abs(tsdf) < 1.0))
    if len(idx):
        dist, nearest = cKDTree(vertices).query(grid.index_centers(idx), k=1)
        keep = dist <= label_distance_voxels * voxel_size
        idx, nearest = idx[keep], nearest[keep]
        semantic[tuple(idx.T)] = v_semantic[nearest].astype(np.uint8)
        raw_instance[tuple(idx.T)] = v_instance[nearest]

    # instances ------------------------------------------------------------------------------------
    origin = grid.origin_array
    instance = np.zeros(grid.shape, np.int16)
    classes, boxes, masks, source_ids, source_labels, dropped = [], [], [], [], [], []
    label_of = {o.object_id: o.label for o in aggregation}
    for raw_id in np.unique(v_instance[v_instance > 0]):
        verts = vertices[v_instance == raw_id]
        box = np.concatenate([verts.min(0), verts.max(0)]).astype(np.float32)
        for a in range(3):  # a flat object (one vertex plane) still needs max > min
            if box[3 + a] <= box[a]:
                box[3 + a] = np.nextafter(box[a], np.float32(np.inf))
        # voxels whose closed extent touches the closed box (as Scan checks it); the small tolerance
        # absorbs float32 rounding of a face that lies exactly on a voxel boundary (Scan allows 1e-3)
        lo = np.ceil((box[:3].astype(np.float64) - origin) / voxel_size - 1e-4) - 1
        hi = np.floor((box[3:].astype(np.float64) - origin) / voxel_size + 1e-4)
        lo = np.clip(lo, 0, np.asarray(grid.shape)).astype(np.int64)
        hi = np.clip(hi + 1, 0, np.asarray(grid.shape)).astype(np.int64)
        mask = np.zeros(grid.shape, bool)
        if (hi > lo).all():
            sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
            mask[sl] = raw_instance[sl] == raw_id
        if not mask.any():
            dropped.append(int(raw_id) - 1)
            continue
        masks.append(mask)
        classes.append(int(v_semantic[v_instance == raw_id][0]))
        boxes.append(box)
        source_ids.append(int(raw_id) - 1)
        source_labels.append(label_of[int(raw_id) - 1])
        instance[mask] = len(masks)
    thing_ids = {c.id for c in CLASSES if c.is_thing}
    assert all(c in thing_ids for c in classes)  # instance_labels gives instances to things only

    # point clouds ---------------------------------------------------------------------------------
    points, offsets = frame_point_clouds(depth, K, poses, point_frame_stride, point_voxel_size)

    meta = {
        "generator": "priors3d.data.scannet.scan_from_scannet",
        "source": "scannet",
        "scene": files.name,
        "files": {k: str(getattr(files, k).name) for k in ("sens", "mesh", "segments", "aggregation", "label_map")},
        "settings": {
            "voxel_size": voxel_size, "frame_skip": int(frame_skip),
            "max_frames": None if max_frames is None else int(max_frames), "trunc_voxels": float(trunc_voxels),
            "image_size": list(out_size), "margin_voxels": int(margin_voxels),
            "label_distance_voxels": float(label_distance_voxels), "point_frame_stride": int(point_frame_stride),
            "point_voxel_size": float(point_voxel_size),
        },
        "frame_indices": [int(i) for i in kept],
        "skipped_invalid_pose": [int(i) for i in skipped],
        "source_object_ids": source_ids,
        "source_labels": source_labels,
        "dropped_object_ids": dropped,
        "world_frame": "ScanNet world frame as stored: metres, z up; no axis change applied",
        "completeness": "1 by definition: complete mask = visible mask = the instance's observed surface "
                        "voxels (ScanNet has no complete object geometry without Scan2CAD); boxes are the "
                        "bounds of the instance's mesh vertices",
    }
    return Scan.from_full_masks(
        name, grid, tsdf, weight, semantic, instance,
        np.array(classes, np.int32).reshape(-1), np.array(boxes, np.float32).reshape(-1, 6),
        masks, masks,
        depth=depth, color=color, poses=np.ascontiguousarray(poses), intrinsics=np.asarray(K, np.float64),
        points=points, point_offsets=offsets, meta=meta,
    )
