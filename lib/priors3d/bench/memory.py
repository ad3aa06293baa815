"""What keeping freed memory (:func:`priors3d.memory.keep_freed_memory`) does to 3D-SIS training steps, behind
``python -m priors3d bench memory``.

The setting lasts for a process's life, so the two modes cannot share a process. Each round runs two child
processes (``python -m priors3d.bench.memory --child MODE``, one torch thread each, one after the other, the
order alternating between rounds): one with glibc's default ``malloc``, one that keeps freed memory. Each
builds the same colour variant from the same seed on the same training chunks, takes one warm-up step and
then ``steps`` timed steps of the mask stage (every loss of Section 3.6), and counts the page faults of the
timed steps (``getrusage`` minor faults). The ratio is kept over default of the mean step times; the model
computes the same values in both modes (the allocator changes where tensors live, not what is summed).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile

import torch

from ..data.datasets import default_data_dir
from ..memory import keep_freed_memory
from ..nn.enet import ENetEncoder
from ..nn.frame_features import FrameFeatureCache
from ..train.sis import VARIANTS
from ..validation import check_int
from .sis_step import colour_model, mask_stage_step, training_chunks

__all__ = ["run_memory_benchmark", "MODES"]

MODES = ("default", "kept")


def _child(mode: str, data_dir, variant: str, steps: int, batch: int, scans: int) -> dict:
    """One mode's steps in this process: mean seconds per timed step, page faults over them, the last loss."""
    kept = keep_freed_memory() if mode == "kept" else False
    torch.set_num_threads(1)
    _, chunks, config = training_chunks(data_dir, variant, scans, batch * (steps + 1))
    config.pop("read_s")
    torch.manual_seed(0)
    model = colour_model(config, ENetEncoder())
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    seconds, faults = 0.0, 0
    with tempfile.TemporaryDirectory() as folder:
        model.use_feature_cache(FrameFeatureCache(folder))
        for t in range(steps + 1):  # step 0 warms up
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            forward_s, backward_s, loss = mask_stage_step(model, optimizer, chunks[t * batch:(t + 1) * batch], t)
            if t:
                seconds += forward_s + backward_s
                faults += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    return {"mode": mode, "kept": kept, "step_s": seconds / steps, "faults_per_step": faults / steps,
            "last_loss": float(loss)}


def run_memory_benchmark(data_dir=None, variant: str = "geo+5views", steps: int = 6, rounds: int = 3,
                         batch: int = 2, scans: int = 6) -> dict:
    """Time both modes (see the module docstring) in ``rounds`` alternating pairs of child processes."""
    if not VARIANTS.get(variant, (False,))[0]:
        colour = sorted(v for v, (c, _) in VARIANTS.items() if c)
        raise ValueError(f"variant={variant!r}; expected a colour variant, one of {colour}")
    steps, rounds, batch = (check_int(n, v, 1) for n, v in (("steps", steps), ("rounds", rounds), ("batch", batch)))
    data_dir = str(default_data_dir() if data_dir is None else data_dir)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    runs = {mode: [] for mode in MODES}
    for r in range(rounds):
        for mode in (MODES if r % 2 == 0 else MODES[::-1]):
            command = [sys.executable, "-m", "priors3d.bench.memory", "--child", mode, "--data-dir", data_dir,
                       "--variant", variant, "--steps", str(steps), "--batch", str(batch), "--scans", str(scans)]
            proc = subprocess.run(command, env=env, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"bench memory: the {mode!r} child failed (rc {proc.returncode}):\n{proc.stderr[-2000:]}")
            runs[mode].append(json.loads(proc.stdout.strip().splitlines()[-1]))
    means = {mode: {key: sum(run[key] for run in rs) / len(rs) for key in ("step_s", "faults_per_step")}
             for mode, rs in runs.items()}
    return {"settings": {"variant": variant, "steps": steps, "rounds": rounds, "batch": batch, "scans": scans,
                         "stage": "mask", "threads": 1},
            "runs": runs, "means": means, "kept_over_default": means["kept"]["step_s"] / means["default"]["step_s"],
            "same_losses": all(a["last_loss"] == b["last_loss"] for a, b in zip(runs["default"], runs["kept"]))}


if __name__ == "__main__":  # one child process of run_memory_benchmark
    parser = argparse.ArgumentParser(prog="python -m priors3d.bench.memory")
    parser.add_argument("--child", choices=MODES, required=True)
    parser.add_argument("--data-dir", required=True)
    parser.add_argument("--variant", required=True)
    for name in ("steps", "batch", "scans"):
        parser.add_argument(f"--{name}", type=int, required=True)
    a = parser.parse_args()
    print(json.dumps(_child(a.child, a.data_dir, a.variant, a.steps, a.batch, a.scans)))
