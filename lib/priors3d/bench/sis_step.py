"""Where a 3D-SIS training step spends its time, behind ``python -m priors3d bench sis-step``.

One step of the mask stage (every loss of Section 3.6) on ``batch`` training chunks, timed for the geometry
variant and for a colour variant whose 2D features are computed at every step against read from a warm
:class:`~priors3d.nn.frame_features.FrameFeatureCache`, each in the network's channels-last layout and in
torch's default layout (``SIS3D.channels_last_geometry`` and ``channels_last_color``, ``docs/3d-sis.md`` section 4). The models of the modes
start from the same weights and take their steps in turn (step t of every mode, in a rotated order, before
step t + 1), so a machine whose speed drifts slows every mode alike. The chunks are drawn once before
timing (reading them is timed apart). The colour parts of the forward pass, the 2D features and their
back-projection, are timed by running the same calls on the step's chunks once more, right after the step.
It also times the colour volume of one whole scan with all its frames (the first training scan), what
every evaluation computes per test scan and variant. The encoder has random weights: the cost does not
depend on them.
"""

from __future__ import annotations

import copy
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

__all__ = ["run_sis_step_benchmark", "training_chunks", "colour_model", "mask_stage_step"]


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
                                 depth_tolerance=model.config.depth_tolerance, channels_last=model.channels_last_color)
            features_s, projection_s = features_s + middle - start, projection_s + time.perf_counter() - middle
    return features_s, projection_s


def colour_model(config: dict, encoder: ENetEncoder) -> SIS3D:
    """A colour 3D-SIS (:class:`SISConfig` with ``config``'s fields, e.g. :func:`training_chunks`') on ``encoder``."""
    return SIS3D(SISConfig(**config, use_color=True, color_channels=encoder.feature_channels), encoder)


def mask_stage_step(model: SIS3D, optimizer, chunk, t: int) -> tuple[float, float, torch.Tensor]:
    """One training step of the mask stage (every loss of Section 3.6) on ``chunk``, its sampling seeded by
    ``t``: seconds of the forward pass and of backward + update, and the summed loss."""
    start = time.perf_counter()
    losses = model.train().losses(chunk, "mask", generator=torch.Generator().manual_seed(t))
    middle = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    loss = sum(losses.values())
    loss.backward()
    optimizer.step()
    return middle - start, time.perf_counter() - middle, loss


def _time_steps(models: dict, samples, batch: int, steps: int) -> dict:
    """Mean seconds per step of each model in ``models`` (mode name -> SIS3D), their steps interleaved: the
    forward pass (and its colour parts), backward + update, the whole step."""
    optimizers = {mode: torch.optim.Adam([p for p in m.parameters() if p.requires_grad], lr=1e-4)
                  for mode, m in models.items()}
    parts = ("forward", "2D features", "back-projection", "backward_update")
    totals = {mode: dict.fromkeys(parts, 0.0) for mode in models}
    order = list(models)
    for t in range(steps + 1):  # step 0 warms up (allocations, the cache's first pass)
        chunk = samples[(t * batch) % len(samples):][:batch]
        for mode in order[t % len(order):] + order[:t % len(order)]:
            forward_s, backward_s, _ = mask_stage_step(models[mode], optimizers[mode], chunk, t)
            if t:
                features_s, projection_s = _colour_parts(models[mode], chunk)
                for key, value in zip(parts, (forward_s, features_s, projection_s, backward_s)):
                    totals[mode][key] += value
    means = {mode: {k: v / steps for k, v in total.items()} for mode, total in totals.items()}
    return {mode: {**m, "step": m["forward"] + m["backward_update"]} for mode, m in means.items()}


def _default_layout(model):
    """A copy of ``model`` (same weights, the same feature cache) that runs in torch's default memory layout."""
    twin = copy.deepcopy(model).use_feature_cache(model.feature_cache)
    twin.channels_last_geometry = twin.channels_last_color = False
    return twin


def training_chunks(data_dir, variant: str, scans: int, count: int) -> tuple[list, list, dict]:
    """The first ``scans`` training scans of ``data_dir``, ``count`` padded training chunks of them with the
    variant's views, and the :class:`SISConfig` fields they fix (k-means anchors, voxel size), with
    ``read_s``, the seconds the chunks took to read."""
    train = load_split(data_dir, "train", limit=check_int("scans", scans, 1))
    voxel_size = float(train[0].grid.voxel_size)
    small, large = anchors_from_boxes(training_box_sizes(train), voxel_size, seed=0)
    clock = time.perf_counter()
    dataset = ChunkDataset(train, num_views=VARIANTS[variant][1], seed=0, pad=True)
    chunks = [dataset[i % len(dataset)] for i in range(count)]
    read = time.perf_counter() - clock
    return train, chunks, dict(anchors_small=small, anchors_large=large, voxel_size=voxel_size, read_s=read)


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
        train, chunks, config = training_chunks(data_dir, variant, scans, batch * (steps + 1))
        whole_scan, views = train[0], VARIANTS[variant][1]
        read = config.pop("read_s") / (steps + 1)
        torch.manual_seed(0)
        encoder = ENetEncoder()
        geo = SIS3D(SISConfig(**config, use_color=False))
        colour = colour_model(config, encoder)
        with tempfile.TemporaryDirectory() as folder:
            cached = copy.deepcopy(colour).use_feature_cache(FrameFeatureCache(folder))
            models = {"geo": geo, "geo, default layout": _default_layout(geo),
                      f"{variant}, features computed": colour, f"{variant}, features cached": cached,
                      f"{variant}, features cached, default layout": _default_layout(cached)}
            modes = _time_steps(models, chunks, batch, steps)
            colour.use_feature_cache(cached.feature_cache)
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
    cached_default = modes[f"{variant}, features cached, default layout"]
    return {"settings": {"variant": variant, "views": views, "steps": steps, "batch": batch, "threads": threads,
                         "chunk_shape": list(chunks[0].geometry.shape[1:]), "scans": scans,
                         "whole_scan": whole_scan.name, "whole_scan_frames": int(whole_scan.num_frames)},
            "chunk_reading_s": read, "modes": modes,
            "ratios": {"colour_computed_over_geo": computed["step"] / modes["geo"]["step"],
                       "colour_cached_over_geo": cached["step"] / modes["geo"]["step"],
                       "computed_over_cached": computed["step"] / cached["step"],
                       "geo_default_over_channels_last": modes["geo, default layout"]["step"] / modes["geo"]["step"],
                       "colour_default_over_channels_last": cached_default["step"] / cached["step"]},
            "whole_scan_colour_volume_s": scan_seconds,
            "whole_scan_computed_over_cached": scan_seconds["computed"] / scan_seconds["cached"]}
