"""What the trainers of 3D networks fed by a stream of dataset items share (3D-SIS, RevealNet and the
completion baselines on random chunks; the CSC pre-training on frame pairs): their recipe, a freshly seeded
detector with its colour encoder, the recipe's optimiser, and training on the stream with
:func:`priors3d.train.loop.run_training`.

Step ``t`` reads items ``t * B .. t * B + B - 1`` of the chunk stream (:func:`~priors3d.train.loop.dataset_item`)
and samples anchors, RoIs and masks with a generator seeded by ``(seed, t)``, so a resumed run equals an
uninterrupted one. Under torchrun rank ``r`` of ``W`` reads items ``(t W + r) B ..`` and seeds its generator
with the rank too (:mod:`priors3d.train.distributed`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import torch

from ..validation import check_int, check_positive
from ..nn.frame_features import FrameFeatureCache
from .distributed import item_positions, sampling_seed
from .enet import encoder_for, load_enet
from .loop import ConstantThenDecay, Stage, TrainingResult, dataset_item, run_training, stages_from_steps

__all__ = ["OPTIMIZERS", "Recipe", "new_detector", "build_detector", "make_optimizer", "train_on_chunks"]

#: Optimisers a recipe may name.
OPTIMIZERS = ("sgd", "adam")


@dataclass(frozen=True)
class Recipe:
    """Steps per stage, optimiser, learning rate and batch of a training run; saved with its checkpoints.

    A subclass names its stages (``STAGES``) and sets its defaults, and says whether its model may train in
    bfloat16 autocast on a GPU (``MIXED_PRECISION``; dense convolutions may, see
    :func:`~priors3d.train.loop.run_training`). The last ``lr_decay_steps`` steps train
    at ``lr / 10`` (the dissertation divides its rate by 10 every 100k steps; rescaled here).
    ``checkpoint_every`` is how often the run is saved, not part of what it computes.
    """

    STAGES: ClassVar[tuple] = ("train",)
    MIXED_PRECISION: ClassVar[bool] = True

    steps: tuple = (300,)
    optimizer: str = "adam"
    lr: float = 1e-3
    lr_decay_steps: int = 100
    momentum: float = 0.9
    weight_decay: float = 0.0
    batch_size: int = 2
    checkpoint_every: int = 50

    def __post_init__(self):
        stages_from_steps(self.STAGES, self.steps)  # one positive length per stage
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer={self.optimizer!r}; expected one of {OPTIMIZERS}")
        check_positive("lr", self.lr)
        check_int("lr_decay_steps", self.lr_decay_steps, 0)
        check_int("batch_size", self.batch_size, 1)
        check_int("checkpoint_every", self.checkpoint_every, 1)

    def stages(self, names=None) -> list[Stage]:
        """The run's stages: ``names`` (default ``STAGES``) with the recipe's step counts."""
        return stages_from_steps(self.STAGES if names is None else names, self.steps)

    def schedule(self) -> ConstantThenDecay:
        """Learning rate per step (0-based): ``lr``, and ``lr / 10`` for the last ``lr_decay_steps``."""
        return ConstantThenDecay(self.lr, int(sum(self.steps)), self.lr_decay_steps)

    def to_dict(self) -> dict:
        """Every field but ``checkpoint_every``, JSON types only (as the run's configuration)."""
        d = dataclasses.asdict(self)
        d.pop("checkpoint_every")
        d["steps"] = list(self.steps)
        return d


def new_detector(model_class, config, enet_path, *, seed: int, device, what: str):
    """A freshly initialised ``model_class(config, encoder)`` on ``device`` and its config.

    torch is seeded with ``seed`` first, so the weights depend on it alone. When ``config.use_color`` the
    trained 2D encoder at ``enet_path`` is loaded once: it is the model's frozen encoder and sets
    ``config.color_channels``, and its per-frame features are kept in the default
    :class:`~priors3d.nn.frame_features.FrameFeatureCache`. ``what`` names the model in the error for a
    missing ``enet_path``.
    """
    torch.manual_seed(seed)  # before the encoder is built: its initialisation draws from the seeded generator
    encoder = None
    if config.use_color:
        if enet_path is None:
            raise ValueError(f"{what} uses colour: pass enet_path (train it with `python -m priors3d train enet`)")
        encoder = load_enet(enet_path, device=device)
        config = dataclasses.replace(config, color_channels=encoder.feature_channels)
    return _with_feature_cache(model_class(config, encoder).to(device)), config


def build_detector(model_class, config, enet_path=None, device="cpu"):
    """``model_class(config, encoder)`` on ``device`` for a saved ``config``, with the trained 2D encoder from
    ``enet_path`` when it uses colour (its features kept in the default feature cache), for loading weights."""
    return _with_feature_cache(model_class(config, encoder_for(config, enet_path, device)).to(device))


def _with_feature_cache(model):
    return model.use_feature_cache(FrameFeatureCache()) if model.config.use_color else model


def make_optimizer(model: torch.nn.Module, recipe) -> torch.optim.Optimizer:
    """The recipe's optimiser (``optimizer``: "sgd" with ``momentum``, or "adam"; ``lr``, ``weight_decay``)
    over the parameters that train (a frozen colour encoder's do not)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if recipe.optimizer == "sgd":
        return torch.optim.SGD(params, lr=recipe.lr, momentum=recipe.momentum, weight_decay=recipe.weight_decay)
    if recipe.optimizer == "adam":
        return torch.optim.Adam(params, lr=recipe.lr, weight_decay=recipe.weight_decay)
    raise ValueError(f"optimizer={recipe.optimizer!r}; expected one of {OPTIMIZERS}")


def train_on_chunks(model, dataset, recipe: Recipe, *, stages, seed: int, device, kind: str, config: dict, checkpoint,
                    resume: bool, overwrite: bool, progress: bool, desc: str) -> TrainingResult:
    """Train a model (``model.losses(samples, stage, generator=...)``) on ``recipe.batch_size`` items (chunks,
    frame pairs) of ``dataset`` per step and rank, each item's ``.to(device)`` first, with the recipe's optimiser, schedule (``recipe.schedule()``) and
    ``checkpoint_every``; the other arguments go to :func:`~priors3d.train.loop.run_training`."""

    def batch(step: int):
        return [dataset_item(dataset, position, seed).to(device) for position in item_positions(step, recipe.batch_size)]

    def losses(samples, stage: str, step: int) -> dict:
        return model.losses(samples, stage, generator=torch.Generator().manual_seed(sampling_seed(seed, step)))

    return run_training(model, make_optimizer(model, recipe), stages=stages, loss_fn=losses, batch_fn=batch,
                        lr_at=recipe.schedule(), kind=kind, config=config, checkpoint=checkpoint,
                        checkpoint_every=recipe.checkpoint_every, resume=resume, overwrite=overwrite,
                        progress=progress, desc=desc, mixed_precision=recipe.MIXED_PRECISION)
