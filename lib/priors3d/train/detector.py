"""What the detectors' trainers share (3D-SIS and RevealNet): the optimiser of a recipe, and training on a
stream of random chunks with :func:`priors3d.train.loop.run_training`.

Step ``t`` reads items ``t * B .. t * B + B - 1`` of the chunk stream (:func:`~priors3d.train.loop.dataset_item`)
and samples anchors, RoIs and masks with a generator seeded by ``(seed, t)``, so a resumed run equals an
uninterrupted one.
"""

from __future__ import annotations

import torch

from .loop import TrainingResult, dataset_item, run_training

__all__ = ["OPTIMIZERS", "make_optimizer", "train_on_chunks"]

#: Optimisers a recipe may name.
OPTIMIZERS = ("sgd", "adam")


def make_optimizer(model: torch.nn.Module, recipe) -> torch.optim.Optimizer:
    """The recipe's optimiser (``optimizer``: "sgd" with ``momentum``, or "adam"; ``lr``, ``weight_decay``)
    over the parameters that train (a frozen colour encoder's do not)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if recipe.optimizer == "sgd":
        return torch.optim.SGD(params, lr=recipe.lr, momentum=recipe.momentum, weight_decay=recipe.weight_decay)
    if recipe.optimizer == "adam":
        return torch.optim.Adam(params, lr=recipe.lr, weight_decay=recipe.weight_decay)
    raise ValueError(f"optimizer={recipe.optimizer!r}; expected one of {OPTIMIZERS}")


def train_on_chunks(model, dataset, recipe, *, stages, seed: int, device, kind: str, config: dict, checkpoint,
                    resume: bool, overwrite: bool, progress: bool, desc: str) -> TrainingResult:
    """Train a detector (``model.losses(samples, stage, generator=...)``) on ``recipe.batch_size`` chunks of
    ``dataset`` per step, with the recipe's optimiser, schedule (``recipe.schedule()``) and
    ``checkpoint_every``; the other arguments go to :func:`~priors3d.train.loop.run_training`."""

    def batch(step: int):
        return [dataset_item(dataset, step * recipe.batch_size + b, seed).to(device) for b in range(recipe.batch_size)]

    def losses(samples, stage: str, step: int) -> dict:
        return model.losses(samples, stage, generator=torch.Generator().manual_seed(seed * 1_000_003 + step))

    return run_training(model, make_optimizer(model, recipe), stages=stages, loss_fn=losses, batch_fn=batch,
                        lr_at=recipe.schedule(), kind=kind, config=config, checkpoint=checkpoint,
                        checkpoint_every=recipe.checkpoint_every, resume=resume, overwrite=overwrite,
                        progress=progress, desc=desc)
