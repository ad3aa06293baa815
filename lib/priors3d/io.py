"""Small file helpers shared by every writer: atomic writes, so an interrupted run never leaves a
half-written file (write to a temporary file in the same folder, then rename over the target)."""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_write_text", "write_json", "read_json", "save_npz", "sha256_file", "check_keys",
           "JsonConfig"]


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (creating parent folders); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path, obj) -> Path:
    """Write ``obj`` as indented, key-sorted JSON atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_json(path, default=None):
    """Read JSON from ``path``; ``default`` when the file does not exist. A corrupt file raises
    ValueError naming the file."""
    path = Path(path)
    if not path.exists():
        return default
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); delete it to start again") from None


def save_npz(path, arrays: dict) -> Path:
    """Write arrays to an uncompressed-header, deflate-compressed ``.npz`` atomically, with fixed
    zip timestamps so that the same arrays always give the same bytes (checksums stay valid)."""
    import io as _io
    import zipfile

    import numpy as np

    buffer = _io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            member = _io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, member.getvalue())
    return atomic_write_bytes(path, buffer.getvalue())


def sha256_file(path) -> str:
    """Hex SHA-256 of a file's bytes."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_keys(data, keys, name: str = "data") -> dict:
    """Check that a dict read from JSON has exactly ``keys``; raises ValueError naming what is missing
    or unknown (the shared check of every ``from_dict``)."""
    if not isinstance(data, dict):
        raise ValueError(f"{name} must be a dict, got {type(data).__name__}")
    missing, unknown = set(keys) - set(data), set(data) - set(keys)
    if missing or unknown:
        raise ValueError(f"{name}: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}")
    return data


class JsonConfig:
    """Mixin for a model's configuration dataclass, saved in its checkpoints as JSON.

    ``to_dict()`` gives JSON types only (tuples as lists); ``cls.from_dict(d)`` reverses it (lists back to
    tuples for the fields whose default is a tuple) and raises a ValueError naming any unknown key.
    """

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(fields)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys {sorted(unknown)}; expected a subset of {sorted(fields)}")
        return cls(**{k: tuple(v) if isinstance(fields[k].default, tuple) else v for k, v in d.items()})
