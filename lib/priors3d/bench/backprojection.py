"""The back-projection benchmark behind ``python -m priors3d bench backprojection`` (Section 4.8, Table 4.8).

The dissertation's implementation projects the colour features of a scan's images into 3D one image
after the other and notes that doing it in parallel would be much faster (Section 4.8); Table 4.8 lists
1.43 s of colour projection for 49 images on a 100 x 164 voxel scan (4.69 cm voxels). This benchmark
times :func:`priors3d.nn.backprojection.backproject_features` on every frame of one compact synthetic
scan, with all views at once against one view at a time with a running max (``views_per_batch=1``,
the sequential scheme), in alternating rounds so that drifts in machine speed affect both alike. It also
times the slow per-voxel reference once on a small crop of visible surface, so notebook 04 can show what
vectorising buys.

The features are random (uniform in [0, 1), as after a ReLU) at the resolution of a stride-8 encoder.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from ..data.scan import Scan, load_scan
from ..geometry.projection import MAX_PAIRS_PER_CHUNK, voxel_pixels
from ..nn.backprojection import backproject_features, backproject_features_reference

__all__ = ["DISSERTATION_TABLE_4_8", "benchmark_scan", "run_backprojection_benchmark"]

#: Table 4.8, first column (the smallest scan): colour projection time of the dissertation's code.
DISSERTATION_TABLE_4_8 = {"physical_size_m": [4.7, 7.7], "voxel_resolution": [100, 164], "images": 49,
                          "color_projection_s": 1.43, "voxel_size_cm": 4.69}


def benchmark_scan(data_dir=None) -> tuple[Scan, str]:
    """The scan to time: the first test scan of the compact dataset, or a freshly built one.

    Args:
        data_dir: dataset folder (with ``test/*.npz``); default
            :func:`priors3d.data.datasets.default_data_dir` (``~/.cache/priors3d/datasets/compact-seed0``).
    Returns:
        (scan, source): source is the npz path, or ``"built: compact preset, seed 0"`` when the folder
        holds no test scan (then :func:`priors3d.synth.build.build_scan` makes one, a few seconds).
    """
    from ..data.datasets import default_data_dir

    folder = Path(data_dir).expanduser() if data_dir is not None else default_data_dir()
    scans = sorted((folder / "test").glob("*.npz"))
    if scans:
        return load_scan(scans[0]), str(scans[0])
    from ..synth.build import PRESETS, build_scan, sample_scan_room

    config = PRESETS["compact"]
    return build_scan(sample_scan_room(0, config), config, 0, "bench_compact_seed0"), "built: compact preset, seed 0"


def _crop_around(grid, centre, size: int):
    """Sub-grid of (at most) ``size`` voxels per axis around voxel index ``centre``, inside ``grid``."""
    shape = np.asarray(grid.shape)
    size = np.minimum(size, shape)
    start = np.clip(np.asarray(centre) - size // 2, 0, shape - size)
    return grid.crop(start, start + size)


def _time(fn) -> tuple[float, torch.Tensor]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def run_backprojection_benchmark(data_dir=None, channels: int = 32, stride: int = 8, rounds: int = 3,
                                 crop_voxels: int = 10, seed: int = 0) -> dict:
    """Time back-projecting all frames of a scan: all views at once vs one view at a time (Table 4.8).

    Args:
        data_dir: dataset folder, see :func:`benchmark_scan`.
        channels: feature channels C (default 32).
        stride: encoder stride; feature maps are ceil(H / stride) x ceil(W / stride).
        rounds: alternating timing rounds; the best of each method is reported.
        crop_voxels: edge of the cube (around the voxel seen by the most views) on which the slow
            reference is timed once.
        seed: seed of the random features.
    Returns:
        a JSON-serialisable dict: ``settings``, ``seconds`` (best of rounds) and ``seconds_per_round``
        for ``all_views`` and ``per_view``, ``ratio_per_view_over_all_views``, ``visible_pairs``,
        ``voxels_seen``, ``reference_crop`` (reference vs vectorised on the crop, their ratio and
        whether they agree) and ``dissertation_table_4_8``.
    Raises:
        ValueError naming the argument for a non-positive count.
    """
    for name, value in (("channels", channels), ("stride", stride), ("rounds", rounds), ("crop_voxels", crop_voxels)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}={value!r} must be a positive integer")
    scan, source = benchmark_scan(data_dir)
    V, H, W = scan.depth.shape
    h, w = math.ceil(H / stride), math.ceil(W / stride)
    generator = torch.Generator().manual_seed(int(seed))
    features = torch.rand((V, channels, h, w), generator=generator)
    args = (scan.depth, scan.poses, scan.intrinsics)
    methods = {"all_views": None, "per_view": 1}
    seconds = {name: [] for name in methods}
    outputs = {}
    with torch.no_grad():
        for _ in range(rounds):
            for name, views_per_batch in methods.items():
                took, outputs[name] = _time(lambda: backproject_features(features, *args, scan.grid,
                                                                         views_per_batch=views_per_batch))
                seconds[name].append(took)
        if not torch.equal(outputs["all_views"], outputs["per_view"]):
            raise RuntimeError("all-views and per-view back-projection disagree")
        visible = voxel_pixels(*args, scan.grid) >= 0
        # the reference's crop: around the voxel seen by the most views, so the crop holds visible surface
        centre = np.unravel_index(int(visible.sum(0).argmax()), scan.grid.shape)
        crop = _crop_around(scan.grid, centre, crop_voxels)
        reference_s, (reference, pixels) = _time(
            lambda: backproject_features_reference(features, *args, crop, return_pixels=True))
        fast_crop = [_time(lambda: backproject_features(features, *args, crop)) for _ in range(rounds)]
    best = {name: min(times) for name, times in seconds.items()}
    crop_s = min(t for t, _ in fast_crop)
    return {
        "settings": {
            "scan": scan.name, "source": source, "grid_shape": list(scan.grid.shape),
            "voxels": scan.grid.num_voxels, "voxel_size": scan.grid.voxel_size, "views": V, "image": [W, H],
            "feature_map": [w, h], "channels": channels, "stride": stride, "rounds": rounds,
            "torch_threads": torch.get_num_threads(), "pairs_per_chunk": MAX_PAIRS_PER_CHUNK,
        },
        "seconds": best,
        "seconds_per_round": seconds,
        "ratio_per_view_over_all_views": best["per_view"] / best["all_views"],
        "visible_pairs": int(visible.sum()),
        "voxels_seen": int(visible.any(0).sum()),
        "reference_crop": {
            "grid_shape": list(crop.shape), "voxels": crop.num_voxels, "visible_pairs": int((pixels >= 0).sum()),
            "reference_s": reference_s, "vectorised_s": crop_s, "ratio_reference_over_vectorised": reference_s / crop_s,
            "agree": bool(torch.equal(reference, fast_crop[-1][1])),
        },
        "dissertation_table_4_8": dict(DISSERTATION_TABLE_4_8),
    }
