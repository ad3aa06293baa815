"""The one training loop of priors3d: stages, learning-rate schedules, step log, checkpoints, exact resumption.

Every trainer (the 2D encoder, 3D-SIS, the implicit SDF of lesson 01, and the models still to come) hands
:func:`run_training` its model, optimiser and two functions, and the loop does the rest:

* **Stages.** A run is a sequence of :class:`Stage` (name, steps): 3D-SIS has three (RPN, classifier,
  mask, Section 3.6), a jointly trained model has one, a pre-train-then-fine-tune recipe has two. Step
  ``t`` (0-based, counted over the whole run) belongs to the stage whose cumulative steps first exceed it.
* **One step.** ``batch_fn(step)`` reads the step's data (not timed), the learning rate of every
  parameter group is set to ``lr_at(step)``, ``loss_fn(batch, stage, step)`` returns a dict of scalar
  losses, their sum is back-propagated and the optimiser steps. The data and any sampling randomness of
  step ``t`` must depend only on ``(seed, t)``: that is what makes a resumed run equal an uninterrupted one.
* **Step log.** One row per step: ``{"step": t + 1, "stage": name, <loss>: float, ..., "seconds": s}``
  where ``seconds`` counts the forward and backward passes and the update (not the data or checkpoints).
* **Checkpoints** (:mod:`priors3d.train.checkpoint`) every ``checkpoint_every`` steps, at the end of each
  stage and at the end, recording the run's ``kind`` and configuration and the log so far. ``resume=True``
  continues from the checkpoint (model, optimiser, torch random state, log); a checkpoint of another kind
  or configuration is refused. Without ``resume`` an existing checkpoint is never replaced unless
  ``overwrite=True``: it may hold hours of training.
* **Many processes.** Under ``torchrun`` (:mod:`priors3d.train.distributed`) the loss function runs
  through DistributedDataParallel, which averages the gradients over ranks; rank 0 alone writes
  checkpoints and shows the bar, the logged losses are averaged over ranks, each rank's random state is
  saved for resumption, a checkpoint of another world size is refused, and at the end the ranks' parameters
  are checked to be identical. ``batch_fn`` must read the rank's own items
  (:func:`~priors3d.train.distributed.item_positions`).
* **Mixed precision.** With ``mixed_precision=True`` and the model on a GPU that supports bfloat16, the
  loss function runs under ``torch.autocast("cuda", torch.bfloat16)`` (bfloat16 has float32's range, so
  no loss scaling is needed); the parameters, optimiser and gradients stay float32. On the CPU it is off,
  so CPU results do not depend on the flag.

The learning-rate schedules are small callables ``step -> lr`` with a ``to_dict()`` for the run's
configuration: :class:`ConstantThenDecay`, :class:`WarmupCosine`, :class:`Cosine`, :class:`StepDecay`.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..validation import check_int, check_positive
from ..io import write_json
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .distributed import LossModule, average_losses, parameters_agree, ranks

__all__ = ["Stage", "stages_from_steps", "stage_of", "ConstantThenDecay", "WarmupCosine", "Cosine", "StepDecay",
           "PolyDecay", "TrainingResult",
           "CheckpointExistsError", "check_checkpoint_free", "dataset_item", "run_training", "autocast_context",
           "write_training_summary"]


@dataclass(frozen=True)
class Stage:
    """One stage of a training run: its name and its number of optimisation steps (>= 1)."""

    name: str
    steps: int

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Stage name={self.name!r} must be a non-empty string")
        check_int(f"Stage {self.name!r} steps", self.steps, 1)


def stages_from_steps(names: Sequence[str], steps: Sequence[int]) -> list[Stage]:
    """Pair stage names with their step counts; ValueError unless there is one count (>= 1) per name."""
    names, steps = list(names), list(steps)
    if len(names) != len(steps):
        raise ValueError(f"steps={steps!r} gives {len(steps)} stage lengths; this model trains in {len(names)} "
                         f"stage(s) {names}: give one positive integer each")
    return [Stage(n, s) for n, s in zip(names, steps)]


def stage_of(step: int, stages: Sequence[Stage]) -> Stage:
    """The stage that 0-based ``step`` belongs to (the last stage for steps past the end)."""
    bound = 0
    for stage in stages:
        bound += stage.steps
        if step < bound:
            return stage
    return stages[-1]


@dataclass(frozen=True)
class ConstantThenDecay:
    """``lr`` for every step but the last ``decay_steps`` of ``total`` steps, which run at ``lr / divisor``."""

    lr: float
    total: int
    decay_steps: int = 0
    divisor: float = 10.0

    def __post_init__(self):
        check_int("decay_steps", self.decay_steps, 0)

    def __call__(self, step: int) -> float:
        return self.lr / self.divisor if step >= self.total - self.decay_steps else self.lr

    def to_dict(self) -> dict:
        return {"schedule": "constant_then_decay", "lr": self.lr, "total": self.total,
                "decay_steps": self.decay_steps, "divisor": self.divisor}


@dataclass(frozen=True)
class WarmupCosine:
    """Linear warm-up over the first ``warmup_fraction`` of ``total`` steps to ``lr``, then a cosine decay
    to zero: step ``t < w`` runs at ``lr (t + 1) / w``, later ones at ``lr (1 + cos(pi (t - w) / (total - w))) / 2``."""

    lr: float
    total: int
    warmup_fraction: float = 0.05

    def __call__(self, step: int) -> float:
        warmup = max(1, int(round(self.warmup_fraction * self.total)))
        if step < warmup:
            return self.lr * ((step + 1) / warmup)
        span = max(self.total - warmup, 1)
        return self.lr * (0.5 * (1.0 + math.cos(math.pi * min(step - warmup, self.total - warmup) / span)))

    def to_dict(self) -> dict:
        return {"schedule": "warmup_cosine", "lr": self.lr, "total": self.total,
                "warmup_fraction": self.warmup_fraction}


@dataclass(frozen=True)
class Cosine:
    """Cosine annealing from ``lr`` at step 0 to ``lr_min`` at step ``total``."""

    lr: float
    total: int
    lr_min: float = 0.0

    def __call__(self, step: int) -> float:
        return self.lr_min + (self.lr - self.lr_min) * 0.5 * (1.0 + math.cos(math.pi * min(step, self.total) / self.total))

    def to_dict(self) -> dict:
        return {"schedule": "cosine", "lr": self.lr, "total": self.total, "lr_min": self.lr_min}


@dataclass(frozen=True)
class PolyDecay:
    """``lr * (1 - step / total) ** power``: the polynomial decay to zero of the public CSC fine-tuning
    (``PolyLR``, power 0.9)."""

    lr: float
    total: int
    power: float = 0.9

    def __post_init__(self):
        check_int("total", self.total, 1)
        check_positive("power", self.power)

    def __call__(self, step: int) -> float:
        return self.lr * (1.0 - min(step, self.total) / self.total) ** self.power

    def to_dict(self) -> dict:
        return {"schedule": "poly", "lr": self.lr, "total": self.total, "power": self.power}


@dataclass(frozen=True)
class StepDecay:
    """``lr * gamma ** (step // every)``: an exponential decay applied every ``every`` steps (the CSC
    pre-training's ``ExponentialLR(0.99)`` stepped every 1000 iterations)."""

    lr: float
    gamma: float
    every: int

    def __post_init__(self):
        check_int("every", self.every, 1)
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma={self.gamma!r}; expected a factor in (0, 1]")

    def __call__(self, step: int) -> float:
        return self.lr * self.gamma ** (step // self.every)

    def to_dict(self) -> dict:
        return {"schedule": "step_decay", "lr": self.lr, "gamma": self.gamma, "every": self.every}


def dataset_item(dataset, position: int, seed: int):
    """Item number ``position`` of an endless stream of epochs over a map-style ``dataset``, each epoch a
    permutation seeded by ``(seed, epoch)``; calls ``dataset.set_epoch(epoch)`` first when it has one (as
    :class:`~priors3d.data.datasets.ChunkDataset`, whose items are random chunks). Depends only on its
    arguments, which is what lets a resumed run read the data an uninterrupted one would."""
    epoch, index = divmod(int(position), len(dataset))
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    return dataset[int(np.random.default_rng([seed, epoch]).permutation(len(dataset))[index])]


class CheckpointExistsError(FileExistsError, ValueError):
    """A run without ``resume`` would replace an existing checkpoint."""


@dataclass
class TrainingResult:
    """What :func:`run_training` did: ``log`` (one row per step of the whole run, resumed part included),
    ``resumed_from`` (steps found in the checkpoint), ``seconds`` (wall time of this call) and
    ``stage_seconds`` (per stage, the summed ``seconds`` of its rows) and ``world_size`` (processes)."""

    log: list
    resumed_from: int
    seconds: float
    stage_seconds: dict
    world_size: int = 1

    @property
    def final(self) -> dict:
        """The last row of the log ({} when no step ran)."""
        return self.log[-1] if self.log else {}


def check_checkpoint_free(path, resume: bool, overwrite: bool) -> None:
    """Refuse (:class:`CheckpointExistsError`) to start a fresh run over an existing checkpoint ``path``
    unless ``resume`` or ``overwrite``; trainers call it before loading their data."""
    path = Path(path)
    if path.exists() and not resume and not overwrite:
        raise CheckpointExistsError(
            f"{path} already holds a trained checkpoint; continue it with --resume (resume=True), or replace it "
            f"with --force (overwrite=True), or write to another --out folder")


def run_training(model: torch.nn.Module, optimizer: torch.optim.Optimizer, *, stages: Sequence[Stage],
                 loss_fn: Callable[[Any, str, int], dict], batch_fn: Callable[[int], Any] = lambda step: None,
                 lr_at: Callable[[int], float] | None = None, kind: str, config: dict,
                 checkpoint: Path | str | None = None, checkpoint_every: int = 50, resume: bool = False,
                 overwrite: bool = False, progress: bool = True, desc: str = "train",
                 leave: bool = True, mixed_precision: bool = False) -> TrainingResult:
    """Train ``model`` through ``stages`` (see the module docstring).

    Args:
        model: the module; put into train mode here.
        optimizer: its optimiser; ``lr_at(step)`` (if given) sets every group's ``lr`` before each step.
        stages: the :class:`Stage` sequence (at least one).
        loss_fn: ``(batch, stage name, step) -> {name: scalar tensor}``; the sum is minimised.
        batch_fn: ``step -> batch``, read before the step's timer starts (default: None).
        kind: what is trained (e.g. ``"sis"``), recorded in the checkpoint and checked on resume.
        config: the run's configuration, JSON types only; a checkpoint of another configuration is refused.
        checkpoint: file to write (None: no checkpoints, no resume).
        checkpoint_every: steps between checkpoints (>= 1); one is also written at each stage's end.
        resume: continue from ``checkpoint`` when it exists.
        overwrite: allow replacing an existing checkpoint when not resuming.
        progress, desc, leave: the tqdm bar (postfix: stage and running loss).
        mixed_precision: bfloat16 autocast of the loss function on CUDA (ignored on the CPU).
    Returns:
        a :class:`TrainingResult`.
    Raises:
        :class:`CheckpointExistsError` when ``checkpoint`` exists and neither ``resume`` nor ``overwrite``;
        :class:`~priors3d.train.checkpoint.CheckpointError` for a checkpoint of another kind or configuration.
    """
    stages = list(stages)
    if not stages or not all(isinstance(s, Stage) for s in stages):
        raise ValueError(f"stages={stages!r} must be a non-empty sequence of Stage")
    check_int("checkpoint_every", checkpoint_every, 1)
    total = sum(s.steps for s in stages)
    ends = set(np.cumsum([s.steps for s in stages]).tolist())
    path = None if checkpoint is None else Path(checkpoint)
    where = ranks()
    start, log = 0, []
    if path is not None:
        check_checkpoint_free(path, resume, overwrite)
        if resume and path.exists():
            start, log = _resume(path, model, optimizer, config, kind, where)
    forward = loss_fn
    if where.world_size > 1:  # unused parameters: a stage of 3D-SIS trains only some heads
        forward = torch.nn.parallel.DistributedDataParallel(LossModule(model, loss_fn), find_unused_parameters=True)
    precision = autocast_context(model, mixed_precision)
    bar = tqdm(total=total, initial=start, desc=desc, disable=not progress or not where.is_main, leave=leave)
    model.train()
    clock = time.perf_counter()
    for step in range(start, total):
        stage = stage_of(step, stages).name
        batch = batch_fn(step)
        step_start = time.perf_counter()
        if lr_at is not None:
            for group in optimizer.param_groups:
                group["lr"] = lr_at(step)
        with precision():
            losses = forward(batch, stage, step)
        loss = sum(losses.values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        seconds = round(time.perf_counter() - step_start, 3)
        values = average_losses(losses, where)
        log.append({"step": step + 1, "stage": stage, **values, "seconds": seconds})
        bar.set_postfix(stage=stage, loss=f"{sum(values.values()):.3f}")
        bar.update(1)
        if path is not None and ((step + 1) % checkpoint_every == 0 or step + 1 in ends):
            _save(path, model, optimizer, step + 1, config, kind, log, where)
    bar.close()
    if not parameters_agree(model, where):
        raise RuntimeError(f"{desc}: the {where.world_size} ranks ended with different parameters; every rank must "
                           "run the same steps on a model built from the same seed")
    stage_seconds = {s.name: round(sum(r.get("seconds", 0.0) for r in log if r["stage"] == s.name), 1)
                     for s in stages}
    return TrainingResult(log=log, resumed_from=start, seconds=time.perf_counter() - clock,
                          stage_seconds=stage_seconds, world_size=where.world_size)


def autocast_context(model: torch.nn.Module, mixed_precision: bool):
    """A factory of the context the loss function runs in: bfloat16 autocast when ``mixed_precision`` and the
    model's parameters are on a CUDA device that supports bfloat16, else a no-op."""
    param = next(model.parameters(), None)
    on_gpu = param is not None and param.device.type == "cuda"
    if mixed_precision and on_gpu and torch.cuda.is_bf16_supported():
        return lambda: torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext


def _resume(path: Path, model, optimizer, config: dict, kind: str, where) -> tuple[int, list]:
    """Restore model, optimiser and random state from ``path``; (steps done, log so far)."""
    state = load_checkpoint(path, model=model, optimizer=optimizer, config=config, kind=kind, restore_rng=True)
    written_by = int(state["extra"].get("world_size", 1))
    if written_by != where.world_size:
        raise CheckpointError(f"{path.name}: was written by a run on {written_by} process(es), this one has "
                              f"{where.world_size}; resume it with the same number (torchrun --nproc_per_node "
                              f"{written_by}, or one process for 1): the items each rank reads depend on it")
    if where.world_size > 1:
        torch.set_rng_state(state["extra"]["rank_rng"][where.rank].cpu())
    return int(state["step"]), list(state["extra"].get("log", []))


def _save(path: Path, model, optimizer, step: int, config: dict, kind: str, log: list, where) -> None:
    """Rank 0 writes the checkpoint, with every rank's torch random state when there are several."""
    extra = {"log": log, "world_size": where.world_size}
    if where.world_size > 1:
        states = [None] * where.world_size
        torch.distributed.all_gather_object(states, torch.get_rng_state())
        extra["rank_rng"] = states
    if where.is_main:
        save_checkpoint(path, model=model, optimizer=optimizer, step=step, config=config, kind=kind, extra=extra)


def write_training_summary(run: TrainingResult, path, **fields) -> dict:
    """A trainer's summary of ``run``: ``fields`` (e.g. variant, steps, checkpoint) plus ``resumed_from``,
    ``train_seconds`` (this call), ``stage_seconds`` and ``final_losses`` (the last log row); written with the
    whole step ``log`` (losses rounded to 5 decimals) to the JSON file ``path`` (by rank 0), and returned
    without it."""
    log = [{k: round(v, 5) if isinstance(v, float) and k != "seconds" else v for k, v in row.items()}
           for row in run.log]
    summary = {**fields, "resumed_from": run.resumed_from, "train_seconds": round(run.seconds, 1),
               "stage_seconds": run.stage_seconds, "world_size": run.world_size,
               "final_losses": log[-1] if log else {}}
    if ranks().is_main:
        write_json(path, {**summary, "log": log})
    return summary
