"""Training on many processes with torch.distributed: which rank this is, what data it reads, and the
DistributedDataParallel wrapper the one training loop uses.

A run starts as many processes as ``torchrun --nproc_per_node N`` (or ``--nnodes`` with a rendezvous
endpoint, or SLURM) launches; each calls :func:`init_from_env`, which joins the process group that
torchrun's environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``)
describes: gloo on the CPU, NCCL on GPUs (each rank on ``cuda:LOCAL_RANK``). Without that environment
nothing is initialised and everything below describes a world of one process, so single-process runs are
untouched.

Decisions, one place each:

* **Batches.** ``batch_size`` of a recipe is per rank: a step of ``W`` ranks trains on ``W * batch_size``
  items, and rank ``r`` reads items ``(t W + r) B .. (t W + r) B + B - 1`` of the run's seeded item stream
  (:func:`item_positions`), i.e. the stream one process with batch ``W B`` would read, split in rank order.
  Ranks therefore see distinct data, and a run is reproducible for a given world size.
* **Gradients.** DistributedDataParallel averages them over ranks, so with a loss that is a mean over
  the batch's items and a normalisation that does not depend on the batch, ``W`` ranks of batch ``B``
  compute the gradient of one process with batch ``W B`` (tested).
* **Sampling.** The in-model sampling generator of step ``t`` (anchors, RoIs, matches) is seeded by
  :func:`sampling_seed` ``(seed, t, rank)``; rank 0's seed is the single-process one.
* **Normalisation.** SyncBatchNorm does not run on the CPU, so BatchNorm layers (3D-SIS's 3D nets, ENet,
  the sparse Res-UNet) normalise with each rank's own batch statistics, and DDP broadcasts rank 0's
  running statistics to all ranks at every forward pass; InstanceNorm (RevealNet) is per item and the
  same on any number of ranks.
* **Checkpoints, logs, bars.** Rank 0 alone writes checkpoints and summaries and shows progress bars; the
  logged losses are averaged over ranks. A checkpoint records the world size, and resuming it on another
  number of ranks is refused (the items each rank reads depend on it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["Ranks", "ranks", "init_from_env", "shutdown", "item_positions", "sampling_seed", "LossModule",
           "average_losses", "parameters_agree"]

#: Offset between the sampling seeds of consecutive ranks (above any ``seed * 1_000_003 + step`` in use).
RANK_SEED_STRIDE = 2 ** 40


@dataclass(frozen=True)
class Ranks:
    """Where this process stands: ``rank`` in ``0 .. world_size - 1`` (rank 0 writes the files)."""

    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def ranks() -> Ranks:
    """The current process group's rank and size (rank 0 of 1 when torch.distributed is not initialised)."""
    if dist.is_available() and dist.is_initialized():
        return Ranks(dist.get_rank(), dist.get_world_size())
    return Ranks()


def init_from_env(device: str) -> str:
    """Join the process group described by torchrun's environment; return the device this rank uses.

    Args:
        device: "cpu" or "cuda" (as resolved from ``--device``).
    Returns:
        ``device`` unchanged in a single process (no ``WORLD_SIZE`` > 1 in the environment); else "cpu"
        (backend gloo) or ``"cuda:<LOCAL_RANK>"`` (backend NCCL) after ``init_process_group``.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1 or (dist.is_available() and dist.is_initialized()):
        return device if world <= 1 else _rank_device(device)
    if not dist.is_available():
        raise RuntimeError(f"WORLD_SIZE={world} but this torch build has no torch.distributed")
    device = _rank_device(device)
    dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return device


def _rank_device(device: str) -> str:
    if str(device).startswith("cuda"):
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return f"cuda:{local}"
    return str(device)


def shutdown(wait_for_others: bool = True) -> None:
    """Leave the process group (a no-op in a single process).

    ``wait_for_others``: first meet every rank at a barrier, so that no rank tears its connections down
    while another still holds them (rank 0 alone chooses 3D-SIS's mask threshold after training, and a
    gloo rank that leaves before it aborts the process: "terminate called without an active exception").
    A rank that failed passes False and leaves at once; torchrun then stops the others."""
    if dist.is_available() and dist.is_initialized():
        if wait_for_others:
            dist.barrier()
        dist.destroy_process_group()


def item_positions(step: int, batch_size: int, where: Ranks | None = None) -> list[int]:
    """Positions in the run's item stream that rank ``where.rank`` reads at 0-based ``step``:
    ``(step * W + rank) * batch_size + b`` for ``b < batch_size`` (``W`` the world size)."""
    where = ranks() if where is None else where
    first = (step * where.world_size + where.rank) * batch_size
    return list(range(first, first + batch_size))


def sampling_seed(seed: int, step: int, where: Ranks | None = None) -> int:
    """Seed of the sampling generator of ``step`` on a rank: ``seed * 1_000_003 + step`` on rank 0 (the
    single-process value), plus ``rank * 2**40`` on the others."""
    where = ranks() if where is None else where
    return seed * 1_000_003 + step + where.rank * RANK_SEED_STRIDE


class LossModule(nn.Module):
    """``model`` with ``loss_fn(batch, stage, step) -> {name: loss}`` as its forward, so that
    DistributedDataParallel, which hooks ``forward``, sees the trainers' loss functions (which call
    ``model.losses`` or ``model(...)`` inside)."""

    def __init__(self, model: nn.Module, loss_fn):
        super().__init__()
        self.model = model
        self.loss_fn = loss_fn

    def forward(self, batch, stage: str, step: int) -> dict:
        return self.loss_fn(batch, stage, step)


def average_losses(losses: dict, where: Ranks) -> dict:
    """``{name: float}``: the step's losses averaged over ranks (one all-reduce; plain values on one rank)."""
    if where.world_size == 1:
        return {k: float(v.item()) for k, v in losses.items()}
    values = torch.stack([v.detach().float().reshape(()) for v in losses.values()])
    dist.all_reduce(values)
    return dict(zip(losses, (values / where.world_size).cpu().tolist()))


def parameters_agree(model: nn.Module, where: Ranks) -> bool:
    """True when every rank holds the same parameters as rank 0 (compared exactly, after a broadcast)."""
    if where.world_size == 1:
        return True
    flat = torch.cat([p.detach().reshape(-1).double() for p in model.parameters()])
    reference = flat.clone()
    dist.broadcast(reference, 0)
    agree = torch.tensor([float(torch.equal(flat, reference))], device=flat.device)
    dist.all_reduce(agree, op=dist.ReduceOp.MIN)
    return bool(agree.item() == 1.0)
