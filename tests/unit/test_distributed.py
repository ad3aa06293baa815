"""Training on several processes (torch.distributed, gloo on the CPU): the loop under torchrun.

The end-to-end runs start ``python -m torch.distributed.run`` (torchrun) with two ranks on this CPU.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from priors3d.train.distributed import Ranks, item_positions, sampling_seed

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "data_small" / "scans"
WORKER = Path(__file__).resolve().parent / "distributed_worker.py"


def torchrun(nproc: int, *args, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``torchrun --standalone --nproc_per_node nproc ARGS`` (one thread per rank); its output."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "lib")}
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
                           *map(str, args)], capture_output=True, text=True, env=env, timeout=600, cwd=ROOT)
    if check and done.returncode != 0:
        raise AssertionError(f"torchrun failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done


def test_ranks_read_the_single_process_stream_split_in_rank_order():
    one = [item_positions(t, 4, Ranks(0, 1)) for t in range(3)]
    two = [[p for r in range(2) for p in item_positions(t, 2, Ranks(r, 2))] for t in range(3)]
    assert two == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]] == one
    seen = [p for t in range(5) for r in range(3) for p in item_positions(t, 2, Ranks(r, 3))]
    assert sorted(seen) == list(range(30))  # distinct items, none skipped
    assert sampling_seed(3, 7, Ranks(0, 2)) == 3 * 1_000_003 + 7  # rank 0 samples as one process does
    assert len({sampling_seed(0, t, Ranks(r, 4)) for t in range(100) for r in range(4)}) == 400


def test_two_ranks_of_batch_b_compute_the_gradients_of_one_process_of_batch_2b(tmp_path):
    torchrun(2, WORKER, tmp_path / "two", 2, 3)
    torchrun(1, WORKER, tmp_path / "one", 4, 3)
    rank0, rank1 = (torch.load(tmp_path / "two" / f"rank{r}.pt") for r in range(2))
    single = torch.load(tmp_path / "one" / "rank0.pt")
    assert rank0["world_size"] == 2 and single["world_size"] == 1
    for name, grad in single["grads"].items():
        assert torch.allclose(rank0["grads"][name], grad, atol=1e-6, rtol=1e-5), name
        assert torch.equal(rank0["grads"][name], rank1["grads"][name]), name
        assert grad.abs().max() > 1e-4, name  # a real gradient, not a zero that trivially agrees
    for name, p in single["params"].items():
        assert torch.equal(rank0["params"][name], rank1["params"][name]), name  # ranks stay identical
        assert torch.allclose(rank0["params"][name], p, atol=1e-6, rtol=1e-5), name
    # the logged loss is the mean over ranks, i.e. the single process's loss over the whole batch
    assert [r["loss"] for r in rank0["log"]] == pytest.approx([r["loss"] for r in single["log"]], rel=1e-5)
    assert [r["loss"] for r in rank0["log"]] == [r["loss"] for r in rank1["log"]]


def test_quick_sis_and_csc_train_on_two_gloo_ranks_and_refuse_another_world_size(tmp_path):
    out = tmp_path / "models"
    torchrun(2, "-m", "priors3d", "train", "enet", "--data-dir", SAMPLE, "--out", out, "--steps", 2,
             "--batch-size", 2, "--no-progress", "--device", "cpu")
    sis = torchrun(2, "-m", "priors3d", "train", "sis", "--data-dir", SAMPLE, "--out", out, "--variant", "geo+1view",
                   "--preset", "quick", "--no-progress", "--device", "cpu")
    assert sis.stdout.count("3D-SIS geo+1view: 12 steps") == 1  # reported once, by rank 0
    csc = torchrun(2, "-m", "priors3d", "train", "csc", "--data-dir", SAMPLE, "--out", out, "--variant", "csc",
                   "--preset", "quick", "--no-progress", "--device", "cpu")
    assert csc.stdout.count("pre-training csc: 6 steps") == 1
    for name, steps in (("sis_geo+1view", 12), ("csc_csc", 6)):
        summary = json.loads((out / f"{name}_train.json").read_text())
        assert summary["world_size"] == 2 and len(summary["log"]) == steps
        state = torch.load(out / f"{name}.pt", weights_only=True)
        assert state["extra"]["world_size"] == 2 and len(state["extra"]["rank_rng"]) == 2
    assert json.loads((out / "enet_metrics.json").read_text())["steps"] == 2
    # a two-rank checkpoint is not resumed by one process: the items each rank reads depend on the world size
    again = subprocess.run([sys.executable, "-m", "priors3d", "train", "csc", "--data-dir", str(SAMPLE), "--out", str(out),
                            "--variant", "csc", "--preset", "quick", "--resume", "--no-progress", "--device", "cpu"],
                           capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "lib")}, cwd=ROOT)
    assert again.returncode == 2 and "written by a run on 2 process(es), this one has 1" in again.stderr
