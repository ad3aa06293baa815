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

For instance segmentation (``instances=True``) a labelled point also carries its instance id and the centre
its offset should point to, as the public fine-tuning's voting-centre loss wants. The centre of an instance
is the mean of *its labelled points* over the whole scan (world coordinates, then moved with the frame): an
annotator of 200 points has not outlined the rest of the object, so the full instance is not known. (The
public code computes the centre after setting every unlabelled point's instance id to 0.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..geometry.camera import transform_points
from ..validation import check_int
from .pairs import augmented_frame, frame_instances, frame_labels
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
        instances: (L,) int64 their instance ids (0: wall, floor or none), or None without instance targets.
        centres: (L, 3) float32 their instance's centre in the moved frame (metres; 0 where the id is 0), or None.
    """

    points: np.ndarray
    colors: np.ndarray
    labelled: np.ndarray
    labels: np.ndarray
    scan: str
    frame: int
    instances: np.ndarray | None = None
    centres: np.ndarray | None = None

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
        instances: give each labelled point its instance id and centre (module docstring).
    """

    def __init__(self, scans: Sequence[Scan], points_per_scene: int, label_seed: int = 0,
                 color_jitter: float = 0.05, seed: int = 0, instances: bool = False):
        if len(scans) == 0:
            raise ValueError("scans is empty; expected at least one Scan")
        self.points_per_scene = check_int("points_per_scene", points_per_scene, 0)
        if color_jitter < 0:
            raise ValueError(f"color_jitter={color_jitter!r} must be >= 0")
        self.scans, self.color_jitter, self.seed, self.epoch = list(scans), float(color_jitter), int(seed), 0
        self.frames: list[tuple[int, int]] = []
        self._labelled: dict[tuple[int, int], np.ndarray] = {}
        self._instances: dict[tuple[int, int], np.ndarray] | None = {} if instances else None
        self._centres: list[np.ndarray] = []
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
                labelled = chosen[(chosen >= start) & (chosen < stop)] - start
                self._labelled[(s, int(n))] = labelled
                if instances:
                    self._instances[(s, int(n))] = frame_instances(scan, int(n))[labelled]
            if instances:
                self._centres.append(self._instance_centres(s, with_cloud))

    def _instance_centres(self, s: int, frames) -> np.ndarray:
        """(I + 1, 3) float64 world centre of each instance id of scan ``s`` (row 0 and ids without a labelled
        point: 0): the mean of its labelled points over ``frames``."""
        scan = self.scans[s]
        ids = np.concatenate([self._instances[(s, int(n))] for n in frames])
        xyz = np.concatenate([scan.frame_points(int(n))[self._labelled[(s, int(n))]].astype(np.float64)
                              for n in frames])
        count = int(ids.max()) + 1 if len(ids) else 1
        sums, sizes = np.zeros((count, 3)), np.zeros(count)
        np.add.at(sums, ids, xyz)
        np.add.at(sizes, ids, 1.0)
        centres = np.divide(sums, sizes[:, None], out=np.zeros_like(sums), where=sizes[:, None] > 0)
        centres[0] = 0.0
        return centres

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
        points, colors, _, transform = augmented_frame(scan, n, rng, self.color_jitter)
        labelled = self._labelled[(s, n)]
        item = LabelledFrame(points, colors, labelled, frame_labels(scan, n)[labelled], scan.name, n)
        if self._instances is not None:
            item.instances = self._instances[(s, n)]
            centres = transform_points(self._centres[s][item.instances], transform).astype(np.float32)
            item.centres = np.where(item.instances[:, None] > 0, centres, np.float32(0.0))
        return item
