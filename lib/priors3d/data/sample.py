"""The committed data sample in ``data_small/``, made by the project's own generator.

``python -m priors3d make-sample --out data_small`` renders the demo room (:mod:`priors3d.synth.demo`)
along its camera loop and writes ``demo_frames.npz`` plus ``MANIFEST.json`` (SHA-256 and size of every
file, and the command that made them). Writing is deterministic: the same command gives the same
bytes on the same machine, which a test checks against the committed files.

``demo_frames.npz`` holds ``depth`` (N, H, W) float32 metres, ``color`` (N, H, W, 3) uint8,
``mesh_id`` (N, H, W) int8 (index into the demo room's objects, -1 = nothing), ``poses`` (N, 4, 4)
float64 camera-to-world, ``K`` (3, 3) float64.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import intrinsics_from_fov
from ..io import read_json, save_npz, sha256_file, write_json

__all__ = ["SAMPLE_FRAMES", "SAMPLE_SIZE", "make_sample", "load_demo_frames", "verify_sample", "default_sample_dir"]

SAMPLE_FRAMES = 12
SAMPLE_SIZE = (160, 120)
FRAMES_FILE = "demo_frames.npz"
MANIFEST_FILE = "MANIFEST.json"
COMMAND = "python -m priors3d make-sample --out data_small"


def default_sample_dir() -> Path:
    """``data_small/`` of the repository this package is installed from (editable install)."""
    return Path(__file__).resolve().parents[3] / "data_small"


def make_sample(out_dir) -> Path:
    """Render the demo sample into ``out_dir`` and write its manifest; returns the manifest path."""
    from ..synth.demo import demo_room, demo_trajectory
    from ..synth.scanner import MeshScene

    out_dir = Path(out_dir)
    width, height = SAMPLE_SIZE
    K = intrinsics_from_fov(width, height, 60.0)
    poses = demo_trajectory(SAMPLE_FRAMES)
    scene = MeshScene([o.mesh for o in demo_room()])
    views = [scene.render(K, pose, width, height) for pose in poses]
    save_npz(out_dir / FRAMES_FILE, {
        "depth": np.stack([v["depth"] for v in views]).astype(np.float32),
        "color": np.stack([v["color"] for v in views]).astype(np.uint8),
        "mesh_id": np.stack([v["mesh_id"] for v in views]).astype(np.int8),
        "poses": poses.astype(np.float64),
        "K": K,
    })
    files = {FRAMES_FILE: {"sha256": sha256_file(out_dir / FRAMES_FILE), "bytes": (out_dir / FRAMES_FILE).stat().st_size}}
    return write_json(out_dir / MANIFEST_FILE, {"generated_by": COMMAND, "files": files})


def verify_sample(sample_dir=None) -> list[str]:
    """Problems with the sample (empty list = intact): missing manifest or files, sizes, checksums."""
    sample_dir = Path(sample_dir or default_sample_dir())
    try:
        manifest = read_json(sample_dir / MANIFEST_FILE)
    except ValueError as exc:
        return [str(exc)]
    if manifest is None:
        return [f"{sample_dir / MANIFEST_FILE} is missing"]
    problems = []
    for name, entry in manifest.get("files", {}).items():
        path = sample_dir / name
        if not path.exists():
            problems.append(f"{path} is missing")
        elif path.stat().st_size != entry["bytes"]:
            problems.append(f"{path} has {path.stat().st_size} bytes, the manifest says {entry['bytes']}")
        elif sha256_file(path) != entry["sha256"]:
            problems.append(f"{path} does not match its SHA-256 in the manifest")
    return problems


def load_demo_frames(sample_dir=None) -> dict:
    """Load ``demo_frames.npz`` as a dict of arrays (see the module docstring); raises ValueError
    naming the file when it is missing, corrupt or lacks a key."""
    path = Path(sample_dir or default_sample_dir()) / FRAMES_FILE
    if not path.exists():
        raise ValueError(f"{path} is missing; run `{COMMAND}`")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError, EOFError
        raise ValueError(f"{path} cannot be read ({exc}); run `{COMMAND}` or `git checkout data_small`") from None
    missing = {"depth", "color", "mesh_id", "poses", "K"} - set(arrays)
    if missing:
        raise ValueError(f"{path} lacks {sorted(missing)}; run `{COMMAND}`")
    return arrays
