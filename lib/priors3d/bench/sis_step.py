"""Where a 3D-SIS training step spends its time, behind ``python -m priors3d bench sis-step``.

One step of the mask stage (every loss of Section 3.6) on ``batch`` training chunks, timed for the geometry
variant and for a colour variant whose 2D features are computed at every step against read from a warm
:class:`~priors3d.nn.frame_features.FrameFeatureCache`. The chunks are drawn once before timing (reading
them is timed apart). The colour parts of the forward pass, the 2D features and their back-projection, are
timed by running the same calls on the step's chunks once more, right after the step. It also times the
colour volume of one whole scan with all its frames (the first training scan), what every evaluation
computes per test scan and variant. The encoder has random weights: the cost does not depend on them.
"""

from __future__ import annotations

import tempfile
import time

import torch

from ..data.datasets import ChunkDataset, default_data_dir, detection_sample, load_split
from ..models.sis import SIS3D, SISConfig, anchors_from_boxes
from ..nn.enet import ENetEncoder
from ..nn.backprojection import backproject_features
from ..nn.frame_features import FrameFeatureCache, encoder_features
from ..train.sis import VARIANTS, training_box_sizes
from ..validation import check_int

__all__ = ["run_sis_step_benchmark"]


def _colour_parts(model, chunk) -> tuple[float, float]:
    """Seconds of the 2D features and of their back-projection for the chunks, as the model computes them."""
    if model.color_encoder is None:
        return 0.0, 0.0
    features_s = projection_s = 0.0
    with torch.no_grad():
        for sample in chunk:
            start = time.perf_counter()
            feats = encoder_features(model.color_encoder, sample.color, model.feature_cache)
            middle = time.perf_counter()
            backproject_features(feats, sample.depth, sample.poses, sample.intrinsics, sample.grid,
                                 depth_tolerance=model.config.depth_tolerance)
            features_s, projection_s = features_s + middle - start, projection_s + time.perf_counter() - middle
    return features_s, projection_s


def _time_steps(model, samples, batch: int, steps: int) -> dict:
    """Mean seconds per step: forward pass (and its colour parts), backward + update, the whole step."""
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    model.train()
    totals = dict.fromkeys(("forward", "2D features", "back-projection", "backward_update"), 0.0)
    for t in range(steps + 1):  # step 0 warms up (allocations, the cache's first pass)
        chunk = samples[(t * batch) % len(samples):][:batch]
        start = time.perf_counter()
        losses = model.losses(chunk, "mask", generator=torch.Generator().manual_seed(t))
        middle = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        optimizer.step()
        end = time.perf_counter()
        if t:
            features_s, projection_s = _colour_parts(model, chunk)
            for key, value in (("forward", middle - start), ("backward_update", end - middle),
                               ("2D features", features_s), ("back-projection", projection_s)):
                totals[key] += value
    mean = {k: v / steps for k, v in totals.items()}
    return {**mean, "step": mean["forward"] + mean["backward_update"]}


def run_sis_step_benchmark(data_dir=None, variant: str = "geo+5views", steps: int = 5, batch: int = 2,
                           threads: int = 1, scans: int = 6) -> dict:
    """Time 3D-SIS training steps (see the module docstring); returns the figures as a dict.

    Args:
        data_dir: dataset folder (default :func:`~priors3d.data.datasets.default_data_dir`).
        variant: the colour variant (``geo+1view`` .. ``geo+5views``). steps: timed steps per mode (>= 1).
        batch: chunks per step (the recipe's 2). threads: torch threads, pinned for the run.
        scans: training scans the chunks come from.
    """
    if variant not in VARIANTS or not VARIANTS[variant][0]:
        colour = sorted(v for v, (c, _) in VARIANTS.items() if c)
        raise ValueError(f"variant={variant!r}; expected a colour variant, one of {colour}")
    steps, batch, threads = (check_int(n, v, 1) for n, v in (("steps", steps), ("batch", batch), ("threads", threads)))
    data_dir = default_data_dir() if data_dir is None else data_dir
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        train = load_split(data_dir, "train", limit=check_int("scans", scans, 1))
        whole_scan = train[0]
        voxel_size = float(train[0].grid.voxel_size)
        small, large = anchors_from_boxes(training_box_sizes(train), voxel_size, seed=0)
        views = VARIANTS[variant][1]
        clock = time.perf_counter()
        dataset = ChunkDataset(train, num_views=views, seed=0, pad=True)
        chunks = [dataset[i % len(dataset)] for i in range(batch * (steps + 1))]
        read = (time.perf_counter() - clock) / (steps + 1)
        torch.manual_seed(0)
        encoder = ENetEncoder()
        config = dict(anchors_small=small, anchors_large=large, voxel_size=voxel_size)
        geo = SIS3D(SISConfig(**config, use_color=False))
        colour = SIS3D(SISConfig(**config, use_color=True, color_channels=encoder.feature_channels), encoder)
        with tempfile.TemporaryDirectory() as folder:
            modes = {"geo": _time_steps(geo, chunks, batch, steps),
                     f"{variant}, features computed": _time_steps(colour, chunks, batch, steps)}
            colour.use_feature_cache(FrameFeatureCache(folder))
            modes[f"{variant}, features cached"] = _time_steps(colour, chunks, batch, steps)
            whole = detection_sample(whole_scan)
            scan_seconds = {}
            for name, cache in (("computed", None), ("cached", colour.feature_cache)):
                colour.use_feature_cache(cache)
                colour.color_volume(whole)  # the cached row reads what this pass kept
                clock = time.perf_counter()
                colour.color_volume(whole)
                scan_seconds[name] = time.perf_counter() - clock
    finally:
        torch.set_num_threads(previous)
    computed, cached = modes[f"{variant}, features computed"], modes[f"{variant}, features cached"]
    return {"settings": {"variant": variant, "views": views, "steps": steps, "batch": batch, "threads": threads,
                         "chunk_shape": list(chunks[0].geometry.shape[1:]), "scans": scans,
                         "whole_scan": whole_scan.name, "whole_scan_frames": int(whole_scan.num_frames)},
            "chunk_reading_s": read, "modes": modes,
            "ratios": {"colour_computed_over_geo": computed["step"] / modes["geo"]["step"],
                       "colour_cached_over_geo": cached["step"] / modes["geo"]["step"],
                       "computed_over_cached": computed["step"] / cached["step"]},
            "whole_scan_colour_volume_s": scan_seconds,
            "whole_scan_computed_over_cached": scan_seconds["computed"] / scan_seconds["cached"]}
