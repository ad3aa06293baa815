"""Torch-side training samples: a dataset folder's splits, and 3D-SIS / RevealNet detection samples.

A dataset folder (``python -m priors3d make-data``) lists its scans per split in ``dataset.json``;
:func:`split_paths` and :func:`load_split` read it. :func:`detection_sample` turns a :class:`Scan` (a whole
scan, or a training chunk from :func:`priors3d.data.prepare.random_chunk`) into the tensors a detector
reads, and :class:`ChunkDataset` draws a fresh random chunk of a training scan every time it is indexed
(Section 4.5.1: 4.5 m x 4.5 m crops with their 5 best frames; Section 3.9: train on chunks, test on whole
scans).

The geometry input has two channels, like the 3D-SIS code (which feeds ``|tsdf|`` and a known-voxel flag):

- channel 0: the TSDF divided by its truncation, in [-1, 1], signed (+ in front of the surface); voxels the
  scan never observed get -1, the value of "unknown, possibly inside" (we keep the sign: it tells the
  network on which side of a surface a voxel lies);
- channel 1: 1 where the voxel was observed (fusion weight > 0), else 0.

Which box is an object's ground truth depends on the task. 3D-SIS detects what the scan shows: on ScanNet
an instance is the annotated part of the reconstructed mesh, so its box is the box of its *observed*
surface, and that is the default here (``boxes="observed"``: the box of the object's labelled surface
voxels; an object of which a chunk or scan shows no voxel is left out). RevealNet predicts complete
objects and reads the *amodal* box of the complete geometry (``boxes="amodal"``), which reaches into
space the scan never saw.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from ..classes import thing_index
from ..geometry.boxes import boxes_metres_to_voxels
from ..geometry.grid import VoxelGrid
from ..io import read_json
from .prepare import CHUNK_SIZE_M, MAX_CHUNK_FRAMES, random_chunk
from .scan import Scan, load_scan

__all__ = [
    "DATASET_FILE",
    "SPLITS",
    "DATA_SEED",
    "DATA_SETTINGS",
    "scan_name",
    "default_data_dir",
    "cache_data_dir",
    "lesson_data_dir",
    "GEOMETRY_CHANNELS",
    "DetectionSample",
    "padded_shape",
    "pad_geometry",
    "split_paths",
    "load_split",
    "geometry_input",
    "detection_sample",
    "observed_boxes",
    "BOX_KINDS",
    "ChunkDataset",
]

#: Channels of :func:`geometry_input`.
GEOMETRY_CHANNELS = 2
#: The file of a dataset folder that lists its scans per split (written by ``make-data``).
DATASET_FILE = "dataset.json"
#: The splits of a dataset folder, in the order their seeds are derived.
SPLITS = ("train", "val", "test")
#: Seed of the dataset the main job makes and the lessons read.
DATA_SEED = 0
#: The main job's dataset: mode -> (synthetic preset, scans per split). The compact test split has 60 scans
#: (sofas the fewest class with 18, displays 28), so that one object moves a class's AP by a few points
#: at most; with 20 test scans there were 6 sofas and 12 displays (docs/data.md). Scan ``i`` of a split is
#: the same scan whatever the split's size, so a larger test split leaves training untouched.
DATA_SETTINGS = {
    "full": ("compact", {"train": 160, "val": 20, "test": 60}),
    "quick": ("tiny", {"train": 4, "val": 2, "test": 2}),
}
#: Ground-truth box kinds of :func:`detection_sample` (see the module docstring).
BOX_KINDS = ("observed", "amodal")


def scan_name(split: str, index: int) -> str:
    """The file stem of scan ``index`` of ``split``, e.g. ``train_0007``."""
    return f"{split}_{index:04d}"


def default_data_dir(quick: bool = False) -> Path:
    """``$PRIORS3D_DATA_DIR`` if set, else ``~/.cache/priors3d/datasets/<preset>-seed<seed>`` of
    :data:`DATA_SETTINGS` (``compact-seed0``; ``tiny-seed0`` when ``quick``)."""
    env = os.environ.get("PRIORS3D_DATA_DIR")
    if env:
        return Path(env).expanduser()
    return cache_data_dir(DATA_SETTINGS["quick" if quick else "full"][0])


def cache_data_dir(preset: str, seed: int = DATA_SEED) -> Path:
    """``~/.cache/priors3d/datasets/<preset>-seed<seed>``: where a dataset of that preset and seed is kept."""
    return Path.home() / ".cache" / "priors3d" / "datasets" / f"{preset}-seed{seed}"


def lesson_data_dir(data_dir=None, quick: bool = False, sample_dir="../data_small/scans") -> Path:
    """The dataset folder a lesson reads: ``data_dir`` if given, the committed sample in QUICK mode,
    else the main job's dataset (:func:`default_data_dir`), falling back to the sample with a printed
    note when that has not been made yet. ``sample_dir`` is relative to ``notebooks/``, where lessons run."""
    if data_dir is not None:
        return Path(data_dir).expanduser()
    sample = Path(sample_dir)
    if quick:
        return sample
    folder = default_data_dir()
    if not (folder / DATASET_FILE).exists():
        print(f"note: {folder} holds no dataset yet (`make reproduce` makes it); using the committed sample "
              f"{sample}")
        return sample
    return folder


def split_paths(data_dir, split: str) -> list[Path]:
    """The scan files (``.npz``) of one split of a dataset folder, in the order ``dataset.json`` lists them.

    Raises a ValueError naming the folder when it holds no ``dataset.json``, the split is unknown, or a
    listed scan is missing (regenerate with ``python -m priors3d make-data``).
    """
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is not a split; expected one of {SPLITS}")
    root = Path(data_dir)
    info = read_json(root / DATASET_FILE)
    if info is None:
        raise ValueError(f"data_dir={str(root)!r} holds no {DATASET_FILE}; make one with "
                         f"`python -m priors3d make-data --out {root}`")
    names = info.get("scans", {}).get(split)
    if names is None:
        raise ValueError(f"{root / DATASET_FILE} lists no split {split!r}")
    paths = [root / split / f"{name}.npz" for name in names]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise ValueError(f"{len(missing)} scans listed in {root / DATASET_FILE} are missing, e.g. {missing[0]}; "
                         f"finish the dataset with `python -m priors3d make-data --out {root}` (it resumes)")
    return paths


def load_split(data_dir, split: str, limit: int | None = None) -> list[Scan]:
    """Load the scans of one split (at most ``limit``), checking each file's integrity."""
    paths = split_paths(data_dir, split)
    if limit is not None:
        paths = paths[:limit]
    return [load_scan(p) for p in paths]


def geometry_input(scan: Scan) -> torch.Tensor:
    """(2, X, Y, Z) float32 network input of a scan's TSDF; see the module docstring for the channels."""
    trunc = float(scan.meta.get("config", {}).get("trunc_voxels", 3.0))
    observed = scan.weight > 0
    tsdf = np.where(observed, np.clip(scan.tsdf / trunc, -1.0, 1.0), -1.0).astype(np.float32)
    return torch.from_numpy(np.stack([tsdf, observed.astype(np.float32)]))


def pad_geometry(geometry: torch.Tensor, shape) -> torch.Tensor:
    """(C, X', Y', Z') :func:`geometry_input`-style channels grown to ``shape`` at the high end of each axis with
    unobserved voxels: -1 in channel 0 (the TSDF), 0 in the others (the observed flag and any extra channel)."""
    own = tuple(geometry.shape[1:])
    pad = [0, shape[2] - own[2], 0, shape[1] - own[1], 0, shape[0] - own[0]]
    return torch.cat([F.pad(geometry[:1], pad, value=-1.0), F.pad(geometry[1:], pad, value=0.0)])


def padded_shape(shape, multiple: int) -> tuple:
    """``shape`` with each size rounded up to a multiple of ``multiple`` (what a network of that stride reads)."""
    return tuple(int(-(-int(d) // int(multiple)) * int(multiple)) for d in shape)


@dataclass
class DetectionSample:
    """What a 3D detector reads from one scan or chunk. X, Y, Z voxels; G objects; V frames of H x W.

    Attributes:
        name: the scan's name.
        grid: the sample's :class:`VoxelGrid` (boxes below are in its voxel units).
        geometry: (2, X, Y, Z) float32, :func:`geometry_input`.
        boxes: (G, 6) float32 boxes in voxel units of ``grid`` (voxel i spans [i, i + 1)), observed or
            amodal (:func:`detection_sample`'s ``boxes``).
        labels: (G,) int64 thing index 0..7 (:func:`priors3d.classes.thing_index`).
        instance: (X, Y, Z) int64 observed-surface instance ids; object g is id g + 1, 0 = none.
        semantic: (X, Y, Z) int64 semantic id of the observed surface (0 = no labelled surface).
        depth: (V, H, W) float32 metres; color: (V, H, W, 3) uint8; poses: (V, 4, 4) float64
            camera-to-world; intrinsics: (3, 3) float64 (identity when V = 0).
        complete: (G, X, Y, Z) bool complete geometry of each object, row g for box g (RevealNet's
            completion targets; one mask per object, since complete objects overlap where one id volume
            cannot), or None when not asked for (:func:`detection_sample`'s ``complete_masks``).
    """

    name: str
    grid: VoxelGrid
    geometry: torch.Tensor
    boxes: torch.Tensor
    labels: torch.Tensor
    instance: torch.Tensor
    semantic: torch.Tensor
    depth: torch.Tensor
    color: torch.Tensor
    poses: torch.Tensor
    intrinsics: torch.Tensor
    complete: torch.Tensor | None = None

    @property
    def num_views(self) -> int:
        return int(self.depth.shape[0])

    def with_views(self, num_views: int) -> "DetectionSample":
        """The same sample keeping only its first ``num_views`` frames (the best ones for a chunk)."""
        if num_views < 0:
            raise ValueError(f"num_views={num_views} must be >= 0")
        n = min(num_views, self.num_views)
        return dataclasses.replace(self, depth=self.depth[:n], color=self.color[:n], poses=self.poses[:n])

    def padded(self, shape) -> "DetectionSample":
        """The sample grown to ``shape`` (X', Y', Z') >= its own by adding voxels at the high end of each axis.

        Added voxels are unobserved (geometry -1 and 0, no labels); boxes keep their coordinates and the
        grid keeps its origin, so the frames still project where they did. Equal shapes let chunks be
        batched (and batched 3D convolutions run much faster on the CPU: see :mod:`priors3d.models.sis`).
        """
        shape = tuple(int(v) for v in shape)
        own = tuple(self.geometry.shape[1:])
        if len(shape) != 3 or any(a < b for a, b in zip(shape, own)):
            raise ValueError(f"shape={shape} must be 3 sizes no smaller than the sample's {own}")
        if shape == own:
            return self
        pad = [0, shape[2] - own[2], 0, shape[1] - own[1], 0, shape[0] - own[0]]
        geometry = pad_geometry(self.geometry, shape)
        grid = VoxelGrid(self.grid.origin, self.grid.voxel_size, shape)
        complete = None if self.complete is None else F.pad(self.complete, pad)
        return dataclasses.replace(self, grid=grid, geometry=geometry, instance=F.pad(self.instance, pad),
                                   semantic=F.pad(self.semantic, pad), complete=complete)

    def to(self, device) -> "DetectionSample":
        """The sample with every tensor on ``device``."""
        return dataclasses.replace(self, **{k: v.to(device) for k, v in vars(self).items() if torch.is_tensor(v)})


def observed_boxes(instance: np.ndarray, count: int) -> np.ndarray:
    """Boxes of the labelled voxels of instance ids 1..count in ``instance`` (X, Y, Z) int.

    Returns (count, 6) float64 boxes in voxel units (voxel i spans [i, i + 1), so a single voxel at i gives
    [i, i + 1)); NaN rows for ids with no voxel.
    """
    instance = np.asarray(instance)
    boxes = np.full((count, 6), np.nan)
    where = np.nonzero((instance > 0) & (instance <= count))
    if count == 0 or len(where[0]) == 0:
        return boxes
    ids = instance[where] - 1
    coords = np.stack(where, axis=1)
    lo = np.full((count, 3), np.iinfo(np.int64).max)
    hi = np.full((count, 3), -1)
    np.minimum.at(lo, ids, coords)
    np.maximum.at(hi, ids, coords)
    present = hi[:, 0] >= 0
    boxes[present] = np.concatenate([lo[present], hi[present] + 1], axis=1)
    return boxes


def detection_sample(scan: Scan, num_views: int | None = None, boxes: str = "observed",
                     complete_masks: bool = False) -> DetectionSample:
    """The :class:`DetectionSample` of a scan or chunk, with its first ``num_views`` frames (None: all).

    ``boxes``: "observed" (3D-SIS; objects with no labelled voxel are dropped and the rest renumbered
    1..G in their order) or "amodal" (every object, its complete geometry's box); see the module docstring.
    ``complete_masks``: also fill ``complete`` with each kept object's complete mask (G, X, Y, Z) bool.
    """
    if not isinstance(scan, Scan):
        raise ValueError(f"scan must be a Scan, got {type(scan).__name__}")
    if boxes not in BOX_KINDS:
        raise ValueError(f"boxes={boxes!r} is not a box kind; expected one of {BOX_KINDS}")
    n = scan.num_frames if num_views is None else min(int(num_views), scan.num_frames)
    labels = np.array([thing_index(int(c)) for c in scan.instance_classes], dtype=np.int64)
    instance = scan.instance.astype(np.int64)
    keep = np.ones(len(labels), dtype=bool)
    if boxes == "amodal":
        box_voxels = boxes_metres_to_voxels(scan.boxes.astype(np.float64), scan.grid).reshape(-1, 6)
    else:
        box_voxels = observed_boxes(instance, len(labels))
        keep = ~np.isnan(box_voxels[:, 0])
        renumber = np.zeros(len(labels) + 1, dtype=np.int64)
        renumber[1:][keep] = np.arange(1, keep.sum() + 1)
        instance = renumber[np.clip(instance, 0, len(labels))]
        box_voxels, labels = box_voxels[keep], labels[keep]
    K = scan.intrinsics if scan.intrinsics is not None else np.eye(3)
    complete = None
    if complete_masks:
        rows = [scan.complete_mask(i) for i in np.nonzero(keep)[0]]
        complete = torch.from_numpy(np.stack(rows) if rows else np.zeros((0, *scan.grid.shape), dtype=bool))
    return DetectionSample(
        name=scan.name,
        grid=scan.grid,
        geometry=geometry_input(scan),
        boxes=torch.as_tensor(box_voxels, dtype=torch.float32).reshape(-1, 6),
        labels=torch.from_numpy(labels),
        instance=torch.from_numpy(instance),
        semantic=torch.from_numpy(scan.semantic.astype(np.int64)),
        depth=torch.from_numpy(np.ascontiguousarray(scan.depth[:n], dtype=np.float32)),
        color=torch.from_numpy(np.ascontiguousarray(scan.color[:n])),
        poses=torch.from_numpy(np.ascontiguousarray(scan.poses[:n], dtype=np.float64)),
        intrinsics=torch.as_tensor(K, dtype=torch.float64),
        complete=complete,
    )


class ChunkDataset(torch.utils.data.Dataset):
    """Random training chunks of a list of scans (Section 4.5.1), a fresh one each time it is indexed.

    Item ``i`` of epoch ``e`` is a random chunk of scan ``i % len(scans)`` drawn with the seed
    ``(seed, e, i)``, so a run is reproducible and an interrupted run resumes with the same chunks
    (call :meth:`set_epoch` before each epoch). With ``pad=True`` every item is padded
    (:meth:`DetectionSample.padded`) to one shape: the chunk size in voxels, and the tallest scan's height,
    rounded up to even sizes, so items can be batched.

    Args:
        scans: the :class:`Scan` records (kept in memory).
        size_m: chunk size (x, y, z) in metres, None = the scan's extent (default 4.5 x 4.5 x full height).
        num_views: frames per chunk, picked greedily by :func:`~priors3d.data.prepare.random_chunk` (<= 5).
        samples_per_scan: items per scan and epoch.
        seed: base seed.
        boxes: the ground-truth box kind, as :func:`detection_sample`.
        complete_masks: also give each item its objects' complete masks (``DetectionSample.complete``).
    """

    def __init__(self, scans: Sequence[Scan], size_m=CHUNK_SIZE_M, num_views: int = MAX_CHUNK_FRAMES,
                 samples_per_scan: int = 1, seed: int = 0, pad: bool = False, boxes: str = "observed",
                 complete_masks: bool = False):
        if len(scans) == 0:
            raise ValueError("scans is empty; expected at least one Scan")
        if samples_per_scan < 1:
            raise ValueError(f"samples_per_scan={samples_per_scan} must be >= 1")
        if boxes not in BOX_KINDS:
            raise ValueError(f"boxes={boxes!r} is not a box kind; expected one of {BOX_KINDS}")
        self.scans = list(scans)
        self.boxes = boxes
        self.complete_masks = bool(complete_masks)
        self.size_m = size_m
        self.num_views = int(num_views)
        self.samples_per_scan = int(samples_per_scan)
        self.seed = int(seed)
        self.epoch = 0
        self.shape = None
        if pad:
            full = np.max([s.grid.shape for s in self.scans], axis=0)
            size = np.array([full[a] if m is None else round(m / self.scans[0].grid.voxel_size)
                             for a, m in enumerate(size_m)])
            self.shape = tuple(int(v + v % 2) for v in np.minimum(size, full))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.scans) * self.samples_per_scan

    def __getitem__(self, index: int) -> DetectionSample:
        if not 0 <= index < len(self):
            raise IndexError(f"index={index} out of range for {len(self)} items")
        rng = np.random.default_rng([self.seed, self.epoch, index])
        scan = self.scans[index % len(self.scans)]
        chunk = random_chunk(scan, self.size_m, rng=rng, max_frames=self.num_views)
        sample = detection_sample(chunk, boxes=self.boxes, complete_masks=self.complete_masks)
        return sample if self.shape is None else sample.padded(self.shape)
