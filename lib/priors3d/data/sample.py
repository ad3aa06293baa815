"""The committed data sample in ``data_small/``: its layout, integrity check and readers.

:mod:`priors3d.synth.sample` makes it: ``python -m priors3d make-sample --out data_small`` writes

- ``demo_frames.npz``: the demo room (:mod:`priors3d.synth.demo`) rendered along its camera loop;
- ``scans/``: a few tiny synthetic scans made by the dataset generator
  (:func:`priors3d.synth.dataset.generate_dataset` with :data:`SAMPLE_SCANS`: the ``"tiny"`` preset,
  seed 0, 2 train / 1 val / 0 test scans), i.e. ``scans/train/train_0000.npz`` (+ ``.json`` sidecar),
  ``scans/train/train_0001.*``, ``scans/val/val_0000.*`` and ``scans/dataset.json`` (without the
  run timings, so that it too is deterministic);
- ``MANIFEST.json``: SHA-256 and size of every file above (paths relative to ``data_small/``, with
  ``/`` separators) and the command that made them.

``demo_frames.npz`` holds ``depth`` (N, H, W) float32 metres, ``color`` (N, H, W, 3) uint8,
``mesh_id`` (N, H, W) int8 (index into the demo room's objects, -1 = nothing), ``poses`` (N, 4, 4)
float64 camera-to-world, ``K`` (3, 3) float64.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import read_json, sha256_file
from .datasets import SPLITS, scan_name

__all__ = ["SAMPLE_FRAMES", "SAMPLE_SCANS", "sample_scan_paths", "SAMPLE_SIZE", "load_demo_frames", "verify_sample",
           "default_sample_dir"]

SAMPLE_FRAMES = 12
#: The tiny scans in ``data_small/scans/``: arguments of :func:`priors3d.synth.dataset.generate_dataset`.
SAMPLE_SCANS = {"preset": "tiny", "seed": 0, "counts": {"train": 2, "val": 1, "test": 0}}
SCANS_DIR = "scans"
SAMPLE_SIZE = (160, 120)
FRAMES_FILE = "demo_frames.npz"
MANIFEST_FILE = "MANIFEST.json"
COMMAND = "python -m priors3d make-sample --out data_small"


def default_sample_dir() -> Path:
    """``data_small/`` of the repository this package is installed from (editable install)."""
    return Path(__file__).resolve().parents[3] / "data_small"


def sample_scan_paths(sample_dir=None) -> list[Path]:
    """The ``.npz`` files of the sample's scans (train, then val, then test), whether present or not."""
    root = Path(sample_dir or default_sample_dir()) / SCANS_DIR
    counts = SAMPLE_SCANS["counts"]
    return [root / split / f"{scan_name(split, i)}.npz" for split in SPLITS for i in range(counts[split])]


def verify_sample(sample_dir=None) -> list[str]:
    """Problems with the sample (empty list = intact): a missing manifest, an expected file (the demo
    frames, each sample scan) that the manifest does not list, and for every listed file (demo frames,
    scans, sidecars, ``scans/dataset.json``): missing, wrong size or wrong SHA-256."""
    sample_dir = Path(sample_dir or default_sample_dir())
    try:
        manifest = read_json(sample_dir / MANIFEST_FILE)
    except ValueError as exc:
        return [str(exc)]
    if manifest is None:
        return [f"{sample_dir / MANIFEST_FILE} is missing"]
    problems = []
    expected = [FRAMES_FILE] + [p.relative_to(sample_dir).as_posix() for p in sample_scan_paths(sample_dir)]
    problems += [f"{sample_dir / name} is not listed in {MANIFEST_FILE}; run `{COMMAND}`"
                 for name in expected if name not in manifest.get("files", {})]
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
