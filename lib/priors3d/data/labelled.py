"""Fine-tuning samples with limited point annotations (Section 5.4's "limited annotations", in miniature).

The ScanNet data-efficient benchmark gives each training scene a fixed list of 20, 50, 100 or 200 labelled
points; every other point is unlabelled (ignored by the loss). Here a scene's points are the points of its
frame clouds (every frame that carries one), and its list is ``points_per_scene`` of them drawn at random
once per scan (the benchmark's lists are random too), the same whatever the fine-tuning seed, so that
every initialisation is fine-tuned on the same labels. ``points_per_scene = 0`` labels every point.

The training items are single frames, as in pre-training: a frame's labelled points are those of its
scan's list that lie in it, so a scan's list is spread over its frames. Each item is the frame moved by a
random rigid transform with a small colour jitter (:func:`~priors3d.data.pairs.augmented_frame`),
drawn with the seed ``(seed, epoch, index)``: resumable through :func:`~priors3d.train.loop.dataset_item`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..validation import check_int
from .pairs import augmented_frame, frame_labels
from .scan import Scan

__all__ = ["LabelledFrame", "LabelledFrameDataset"]


@dataclass
class LabelledFrame:
    """One fine-tuning item: a frame's augmented points and colours, and its labelled points.

    Attributes:
        points: (P, 3) float32, the frame's points after its random transform (metres).
        colors: (P, 3) float32, RGB / 255 - 0.5 after jitter.
        labelled: (L,) int64 indices of the points that carry a label.
        labels: (L,) int64 their semantic ids (0, void, counts as no label).
        scan: the scan's name; frame: the frame index.
    """

    points: np.ndarray
    colors: np.ndarray
    labelled: np.ndarray
    labels: np.ndarray
    scan: str
    frame: int

    def to(self, device) -> "LabelledFrame":
        """The item itself: the model moves what it builds from the arrays to its device."""
        return self


class LabelledFrameDataset(torch.utils.data.Dataset):
    """The cloud-carrying frames of a list of scans, with ``points_per_scene`` labelled points per scan.

    Args:
        scans: the :class:`Scan` records, each with per-frame point clouds.
        points_per_scene: labelled points drawn per scan among all its frames' points (0: every point).
        label_seed: seeds the draw of each scan's list (with the scan's position): fixed across fine-tunings.
        color_jitter: standard deviation of the per-frame colour shift added to RGB / 255.
        seed: seeds the augmentation of item ``(epoch, index)``.
    """

    def __init__(self, scans: Sequence[Scan], points_per_scene: int, label_seed: int = 0,
                 color_jitter: float = 0.05, seed: int = 0):
        if len(scans) == 0:
            raise ValueError("scans is empty; expected at least one Scan")
        self.points_per_scene = check_int("points_per_scene", points_per_scene, 0)
        if color_jitter < 0:
            raise ValueError(f"color_jitter={color_jitter!r} must be >= 0")
        self.scans, self.color_jitter, self.seed, self.epoch = list(scans), float(color_jitter), int(seed), 0
        self.frames: list[tuple[int, int]] = []
        self._labelled: dict[tuple[int, int], np.ndarray] = {}
        for s, scan in enumerate(self.scans):
            if scan.point_offsets is None:
                raise ValueError(f"scan {scan.name!r} carries no per-frame point clouds; fine-tuning needs them")
            sizes = np.diff(scan.point_offsets)
            with_cloud = np.flatnonzero(sizes > 0)
            total = int(sizes.sum())
            if self.points_per_scene == 0 or self.points_per_scene >= total:
                chosen = np.arange(total)
            else:
                chosen = np.sort(np.random.default_rng([label_seed, s]).choice(total, self.points_per_scene,
                                                                               replace=False))
            for n in with_cloud:
                start, stop = int(scan.point_offsets[n]), int(scan.point_offsets[n + 1])
                self.frames.append((s, int(n)))
                self._labelled[(s, int(n))] = chosen[(chosen >= start) & (chosen < stop)] - start

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.frames)

    def labelled_points(self) -> int:
        """Labelled points over all frames (void ones included)."""
        return int(sum(len(v) for v in self._labelled.values()))

    def __getitem__(self, index: int) -> LabelledFrame:
        if not 0 <= index < len(self):
            raise IndexError(f"index={index} out of range for {len(self)} frames")
        rng = np.random.default_rng([self.seed, self.epoch, index])
        s, n = self.frames[index]
        scan = self.scans[s]
        points, colors, _ = augmented_frame(scan, n, rng, self.color_jitter)
        labelled = self._labelled[(s, n)]
        return LabelledFrame(points, colors, labelled, frame_labels(scan, n)[labelled], scan.name, n)
