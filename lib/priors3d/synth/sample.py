"""Make the committed data sample in ``data_small/`` (layout and readers: :mod:`priors3d.data.sample`).

Writing is deterministic: the same command gives the same bytes on the same machine, which a test
checks against the committed files. The scans are always rebuilt (never resumed), so the sample
follows the generator's current code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.datasets import DATASET_FILE
from ..data.sample import (COMMAND, FRAMES_FILE, MANIFEST_FILE, SAMPLE_FRAMES, SAMPLE_SCANS, SAMPLE_SIZE, SCANS_DIR,
                           sample_scan_paths)
from ..geometry import intrinsics_from_fov
from ..io import save_npz, sha256_file, write_json
from .dataset import generate_dataset
from .demo import demo_room, demo_trajectory
from .scanner import MeshScene

__all__ = ["make_sample", "make_demo_frames", "make_sample_scans"]


def make_demo_frames(out_dir) -> Path:
    """Render only ``demo_frames.npz`` into ``out_dir``; returns its path."""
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
    return out_dir / FRAMES_FILE


def make_sample_scans(out_dir, workers: int = 1) -> list[Path]:
    """Build only the sample's scans into ``out_dir/scans`` (always rebuilt); returns every file written."""
    scans_dir = Path(out_dir) / SCANS_DIR
    generate_dataset(scans_dir, workers=workers, progress=False, overwrite=True, record_run=False, **SAMPLE_SCANS)
    paths = sample_scan_paths(out_dir)
    return [p for npz in paths for p in (npz, npz.with_suffix(".json"))] + [scans_dir / DATASET_FILE]


def make_sample(out_dir, workers: int = 1) -> Path:
    """Write the whole sample (demo frames, scans) into ``out_dir`` and its manifest; returns the
    manifest path. ``workers`` processes build the scans (1: in this process, the default, since
    three tiny scans take about two seconds)."""
    out_dir = Path(out_dir)
    written = [make_demo_frames(out_dir)] + make_sample_scans(out_dir, workers=workers)
    files = {}
    for path in written:
        files[path.relative_to(out_dir).as_posix()] = {"sha256": sha256_file(path), "bytes": path.stat().st_size}
    return write_json(out_dir / MANIFEST_FILE, {"generated_by": COMMAND, "files": files})
