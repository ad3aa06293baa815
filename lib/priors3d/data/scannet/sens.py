"""ScanNet's RGB-D streams (``<scene>.sens``): a streaming reader, a stacked reader and a writer.

:func:`read_sens_header` reads the header only, :func:`iter_sens_frames` streams the frames one at a
time, :func:`read_sens` stacks the kept frames, :func:`write_sens` writes the same layout (for tests
and tiny fixtures). Every problem with a file raises
:class:`~priors3d.data.scannet.errors.ScanNetFormatError` (a ``ValueError``) whose message names the
file, the field and the offending value; every size read from a file is bounded before anything is
allocated.

Layout (little-endian, packed; see ScanNet's SensReader): a header (``uint32 version`` = 4,
``uint64`` name length + name bytes, four ``float32[16]`` row-major matrices: colour intrinsics, colour
extrinsics, depth intrinsics, depth extrinsics, ``int32`` colour and depth compression types, ``uint32``
colour width, height, depth width, height, ``float32 depth_shift``, ``uint64 num_frames``), then per
frame ``float32[16]`` camera-to-world, ``uint64`` colour and depth timestamps, ``uint64`` colour and
depth byte counts, and the two compressed payloads. Writers may append an IMU block after the frames;
the readers here ignore it.
"""

from __future__ import annotations

import io
import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ...geometry import check_intrinsics
from .errors import ScanNetFormatError, field_error

__all__ = [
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
]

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
        return check_intrinsics(self.intrinsic_color[:3, :3].copy(), f"{self.path}: intrinsic_color")

    @property
    def K_depth(self) -> np.ndarray:
        """(3, 3) float64 depth intrinsics (validated by :func:`priors3d.geometry.check_intrinsics`)."""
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
        raise field_error(path, field_name, f"{len(data)} of {n} bytes", "is truncated (file ends early)")
    return data


def _check_size(path, name: str, value: int) -> None:
    if not 1 <= value <= MAX_IMAGE_SIDE:
        raise field_error(path, name, value, f"must lie in [1, {MAX_IMAGE_SIDE}] pixels")


def _parse_header(f, path, file_size: int) -> SensHeader:
    (version,) = _U32.unpack(_read_exact(f, 4, path, "version"))
    if version != SENS_VERSION:
        raise field_error(path, "version", version, f"is not supported (expected {SENS_VERSION})")
    (name_len,) = _U64.unpack(_read_exact(f, 8, path, "sensor_name length"))
    if name_len > MAX_SENSOR_NAME_BYTES or name_len > file_size - f.tell():
        raise field_error(path, "sensor_name length", name_len,
                          f"exceeds the limit {MAX_SENSOR_NAME_BYTES} or the bytes left in the file")
    sensor_name = _read_exact(f, name_len, path, "sensor_name").decode("utf-8", errors="replace")
    vals = _HEADER_FIXED.unpack(_read_exact(f, _HEADER_FIXED.size, path, "header"))
    mats = [np.array(vals[16 * i:16 * (i + 1)], dtype=np.float64).reshape(4, 4) for i in range(4)]
    color_comp, depth_comp, cw, ch, dw, dh, depth_shift, num_frames = vals[64:]
    for field, code, names, supported in (("color_compression_type", color_comp, COLOR_COMPRESSION, _COLOR_SUPPORTED),
                                          ("depth_compression_type", depth_comp, DEPTH_COMPRESSION, _DEPTH_SUPPORTED)):
        if code not in names:
            raise field_error(path, field, code, f"is not a known code {sorted(names)}")
        if code not in supported:
            raise field_error(path, field, code,
                              f"({names[code]}) is not supported; supported: {[names[c] for c in supported]}")
    for name, value in (("color_width", cw), ("color_height", ch), ("depth_width", dw), ("depth_height", dh)):
        _check_size(path, name, value)
    if cw * ch > MAX_IMAGE_PIXELS:
        raise field_error(path, "color_width*color_height", cw * ch, f"exceeds {MAX_IMAGE_PIXELS} pixels")
    if dw * dh > MAX_IMAGE_PIXELS:
        raise field_error(path, "depth_width*depth_height", dw * dh, f"exceeds {MAX_IMAGE_PIXELS} pixels")
    if not (math.isfinite(depth_shift) and depth_shift > 0):
        raise field_error(path, "depth_shift", depth_shift, "must be a positive finite number")
    frames_offset = f.tell()
    max_frames = (file_size - frames_offset) // _FRAME_HEAD.size
    if num_frames > max_frames:
        raise field_error(path, "num_frames", num_frames,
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
            raise field_error(h.path, field_name, f"{len(data)} bytes", f"must hold {math.prod(shape)} raw RGB bytes")
        return np.frombuffer(data, np.uint8).reshape(shape).copy()
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.size != (h.color_width, h.color_height):  # checked before decoding the pixels
                raise field_error(h.path, field_name, f"size {im.size}",
                                  f"differs from the header's {(h.color_width, h.color_height)}")
            arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except ScanNetFormatError:
        raise
    except Exception as e:  # PIL raises many types for corrupt streams
        raise field_error(h.path, field_name, f"{len(data)} bytes",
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
            raise field_error(h.path, field_name, f"{len(data)} bytes", f"is not a valid zlib stream ({e})") from None
        if len(raw) != n or d.unconsumed_tail:
            raise field_error(h.path, field_name, f"{len(raw)}+ bytes", f"must inflate to exactly {n} bytes")
    else:
        raw = data
        if len(raw) != n:
            raise field_error(h.path, field_name, f"{len(raw)} bytes", f"must hold {n} raw uint16 bytes")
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
                raise field_error(h.path, name, n, f"exceeds the limit {limit} for this image size")
        if n_color + n_depth > left:
            raise field_error(h.path, f"frame[{idx}].color_size_bytes+depth_size_bytes", n_color + n_depth,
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

