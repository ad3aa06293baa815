"""The sparse-convolution benchmark behind ``python -m priors3d bench sparse``: priors3d's submanifold
convolution (:class:`~priors3d.nn.sparse.SubmanifoldConv3d`, plain torch gather / matmul / scatter) against
spconv's CPU forward on the same input and weights.

The input: every frame point of the first test scan of the compact dataset, voxelised at ``voxel_size``
(4 cm: about 26k occupied voxels), with random features. Both layers get the same 3^3 weights (spconv keeps
them as (C_out, k, k, k, C_in)) and their outputs are compared. Timed, in alternating rounds (best of
``rounds``), with torch pinned to ``threads`` threads:

* ``priors3d_with_map`` / ``spconv_with_map``: a new tensor each call, so the kernel map (which input site
  feeds which output site, per offset) is built inside the call;
* ``priors3d_cached_map`` / ``spconv_cached_map``: the map of an earlier call reused (priors3d caches it on
  the tensor; spconv keeps it under the layer's ``indice_key``), as every layer after the first in a network;
* ``priors3d_forward_backward``: forward with the cached map and the backward pass to the features and the
  weight. spconv's CPU backward is attempted once; spconv 2.3.8 asks for a CUDA stream there, and the error
  is recorded.

spconv is a benchmark-only dependency (``pip install spconv==2.3.8``); without it only priors3d is timed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import warnings

import torch

from ..nn.sparse import SparseTensor, SubmanifoldConv3d, voxelize
from .backprojection import benchmark_scan

__all__ = ["run_sparse_benchmark"]


def _spconv():
    """spconv.pytorch, or None when it is not installed (its import's torch.fx notice and deprecation warning
    are silenced)."""
    logging.getLogger("torch.fx._symbolic_trace").setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():  # its build helper calls a locale function deprecated in Python 3.11
            warnings.simplefilter("ignore", DeprecationWarning)
            import spconv.pytorch as spconv
    except ImportError:
        return None
    return spconv


@contextlib.contextmanager
def _quiet():
    """Discard what is written to the process's standard output and error (file descriptors 1 and 2, which
    compiled code writes to as well) inside the block."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(fd) for fd in (1, 2)]
    with open(os.devnull, "w") as devnull:
        for fd in (1, 2):
            os.dup2(devnull.fileno(), fd)
        try:
            yield
        finally:
            for stream in (sys.stdout, sys.stderr):
                stream.flush()
            for fd, copy in zip((1, 2), saved):
                os.dup2(copy, fd)
                os.close(copy)


def _time_into(fn, rounds: list) -> None:
    """Run ``fn`` once and append its wall time (seconds) to ``rounds``."""
    start = time.perf_counter()
    fn()
    rounds.append(time.perf_counter() - start)


def run_sparse_benchmark(data_dir=None, channels: int = 32, voxel_size: float = 0.04, rounds: int = 5,
                         threads: int = 1, seed: int = 0) -> dict:
    """Time a 3^3 submanifold convolution, priors3d against spconv (see the module docstring).

    Returns a JSON-serialisable dict: ``settings`` (scan, voxels, channels, threads, spconv version),
    ``seconds`` (best of rounds per method), ``ratios`` (spconv time / priors3d time: above 1, priors3d is
    faster), ``max_abs_difference`` between the two outputs and ``spconv_backward`` (what happened).
    Raises ValueError naming the argument for a non-positive count.
    """
    for name, value in (("channels", channels), ("rounds", rounds), ("threads", threads)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}={value!r} must be a positive integer")
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _run(data_dir, channels, voxel_size, rounds, threads, seed)
    finally:
        torch.set_num_threads(previous_threads)


def _run(data_dir, channels, voxel_size, rounds, threads, seed) -> dict:
    scan, source = benchmark_scan(data_dir)
    generator = torch.Generator().manual_seed(seed)
    points = torch.from_numpy(scan.points).float()
    x, _ = voxelize(points, voxel_size, torch.rand(len(points), channels, generator=generator))
    coords = x.coords.clone()
    coords[:, 1:] -= coords[:, 1:].min(0).values  # spconv wants non-negative indices inside spatial_shape
    feats = x.feats
    torch.manual_seed(seed)
    conv = SubmanifoldConv3d(channels, channels)
    seconds = {"priors3d_with_map": [], "priors3d_cached_map": [], "priors3d_forward_backward": []}
    cached = SparseTensor(coords, feats)
    spconv = _spconv()
    result = {"max_abs_difference": None, "spconv_backward": "spconv not installed"}
    if spconv is not None:
        shape = (coords[:, 1:].max(0).values + 1).tolist()
        sconv = spconv.SubMConv3d(channels, channels, 3, bias=False, indice_key="bench")
        with torch.no_grad():
            sconv.weight.copy_(conv.dense_weight().permute(0, 2, 3, 4, 1))
            reference = sconv(spconv.SparseConvTensor(feats, coords.int(), shape, 1))
            result["max_abs_difference"] = float((reference.features - conv(cached).feats).abs().max())
        seconds |= {"spconv_with_map": [], "spconv_cached_map": []}
    for _ in range(rounds):
        with torch.no_grad():
            _time_into(lambda: conv(SparseTensor(coords, feats)), seconds["priors3d_with_map"])
            _time_into(lambda: conv(cached), seconds["priors3d_cached_map"])
            if spconv is not None:
                _time_into(lambda: sconv(spconv.SparseConvTensor(feats, coords.int(), shape, 1)), seconds["spconv_with_map"])
                _time_into(lambda: sconv(reference.replace_feature(feats)), seconds["spconv_cached_map"])
        grad_in = feats.clone().requires_grad_(True)
        _time_into(lambda: conv(cached.with_feats(grad_in)).feats.square().sum().backward(),
              seconds["priors3d_forward_backward"])
    if spconv is not None:
        try:
            grad_in = feats.clone().requires_grad_(True)
            with _quiet():  # spconv prints its failing call's tensors
                sconv(spconv.SparseConvTensor(grad_in, coords.int(), shape, 1)).features.square().sum().backward()
            result["spconv_backward"] = "ran"
        except Exception as exc:  # spconv 2.3.8's CPU backward raises; record what it says
            result["spconv_backward"] = f"fails: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
    best = {name: min(times) for name, times in seconds.items()}
    ratios = {}
    if spconv is not None:
        ratios = {"with_map": best["spconv_with_map"] / best["priors3d_with_map"],
                  "cached_map": best["spconv_cached_map"] / best["priors3d_cached_map"]}
    import importlib.metadata as metadata

    return {
        "settings": {"scan": scan.name, "source": source, "voxels": len(coords), "voxel_size": voxel_size,
                     "channels": channels, "kernel": 3, "rounds": rounds, "torch_threads": threads,
                     "spconv": metadata.version("spconv") if spconv is not None else None},
        "seconds": best, "seconds_per_round": seconds, "ratios": ratios, **result,
    }
