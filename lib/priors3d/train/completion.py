"""Training the networks of RevealNet's decoupled baselines (:mod:`priors3d.models.completion`), and building
the baselines from them and the trained 3D-SIS.

- ``scene``: :class:`~priors3d.models.completion.SceneCompletionNet` on random training chunks (as RevealNet
  reads them, without frames), against the union of the complete objects; ``<out>/scene_completion.pt``.
- ``shape``: :class:`~priors3d.models.completion.ShapeCompletionNet` on object crops of the training scans:
  each item is one object, its box jittered as a detection would be (each face moved by up to
  ``jitter`` of the box's size), the crop's geometry and the object's observed voxels as input, its complete
  mask as target; ``<out>/shape_completion.pt``.

Both run on the one training loop (:func:`priors3d.train.loop.run_training`), resumable and checked like the
other trainers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..data.datasets import ChunkDataset, DetectionSample, detection_sample, load_split
from ..models.completion import (InstancesThenShapes, ObjectCrop, SceneCompletionNet, SceneThenInstances,
                                 ShapeCompletionConfig, ShapeCompletionNet, object_crop)
from ..models.revealnet import RevealNetConfig
from ..validation import check_fraction
from .checkpoint import load_checkpoint
from .detector import Recipe, train_on_chunks
from .loop import check_checkpoint_free, write_training_summary

__all__ = ["NETWORKS", "CompletionRecipe", "RECIPES", "ObjectCropDataset", "checkpoint_path", "train_completion",
           "load_scene_completion", "load_shape_completion", "decoupled_baselines"]

#: network name -> (checkpoint kind, file name).
NETWORKS = {"scene": ("scene_completion", "scene_completion.pt"), "shape": ("shape_completion", "shape_completion.pt")}


@dataclass(frozen=True)
class CompletionRecipe(Recipe):
    """Steps (one stage), Adam learning rate and batch of a baseline network
    (:class:`~priors3d.train.detector.Recipe`); ``jitter``: the shape network's random shift of its object
    crops, as a fraction of the box size."""

    steps: tuple = (300,)
    lr_decay_steps: int = 50
    jitter: float = 0.15

    def __post_init__(self):
        super().__post_init__()
        check_fraction("jitter", self.jitter)


#: network -> preset -> recipe (the shape network reads 8 objects per step).
RECIPES = {
    "scene": {"compact": CompletionRecipe(), "quick": CompletionRecipe(steps=(4,), lr_decay_steps=1, checkpoint_every=2)},
    "shape": {"compact": CompletionRecipe(batch_size=8),
              "quick": CompletionRecipe(steps=(4,), batch_size=2, lr_decay_steps=1, checkpoint_every=2)},
}


class ObjectCropDataset(torch.utils.data.Dataset):
    """Every object of the scans, as an :class:`~priors3d.models.completion.ObjectCrop` around a jittered box.

    Item ``i`` of epoch ``e`` is object ``i`` (scans in order, objects in row order) with its amodal box's faces
    moved by uniform fractions in [-jitter, jitter] of its size, drawn from the seed ``(seed, e, i)``.
    """

    def __init__(self, scans, margin: int, jitter: float = 0.15, seed: int = 0):
        self.samples = [detection_sample(s, num_views=0, boxes="amodal", complete_masks=True) for s in scans]
        self.objects = [(n, g) for n, s in enumerate(self.samples) for g in range(len(s.boxes))]
        if not self.objects:
            raise ValueError("the scans hold no object to train the shape completion on")
        self.margin, self.jitter, self.seed, self.epoch = int(margin), float(jitter), int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.objects)

    def __getitem__(self, index: int) -> ObjectCrop:
        n, g = self.objects[index]
        sample: DetectionSample = self.samples[n]
        rng = np.random.default_rng([self.seed, self.epoch, index])
        box = sample.boxes[g].double()
        size = (box[3:] - box[:3]).repeat(2)
        box = box + torch.from_numpy(rng.uniform(-self.jitter, self.jitter, 6)) * size
        box = torch.cat([torch.minimum(box[:3], box[3:]), torch.maximum(box[:3], box[3:])]).float()
        crop, (lo, hi) = object_crop(sample.geometry, sample.instance == g + 1, box, self.margin)
        target = torch.zeros(crop.shape[1:])
        window = tuple(slice(a, b) for a, b in zip(lo, hi))
        target[tuple(slice(0, b - a) for a, b in zip(lo, hi))] = sample.complete[g][window].float()
        return ObjectCrop(crop, target)


def checkpoint_path(out_dir, network: str) -> Path:
    return Path(out_dir) / NETWORKS[_check_network(network)][1]


def _check_network(network: str) -> str:
    if network not in NETWORKS:
        raise ValueError(f"network={network!r}; expected one of {list(NETWORKS)}")
    return network


def _scene_config(voxel_size: float) -> RevealNetConfig:
    # anchors are unused by the scene completion network; the config only sets its backbone
    return RevealNetConfig(anchors_small=[[1, 1, 1]], anchors_large=[[2, 2, 2]], voxel_size=voxel_size,
                           use_color=False)


def train_completion(data_dir, out_dir, *, network: str, recipe: CompletionRecipe | str = "compact", seed: int = 0,
                     resume: bool = False, overwrite: bool = False, progress: bool = True, device="cpu",
                     limit_scans: int | None = None) -> dict:
    """Train the ``scene`` or ``shape`` network of the baselines on the train split; returns a summary dict
    (also ``<out>/<network>_completion_train.json`` with the step log)."""
    kind, _ = NETWORKS[_check_network(network)]
    recipe = RECIPES[network][recipe] if isinstance(recipe, str) else recipe
    out = Path(out_dir)
    path = checkpoint_path(out, network)
    check_checkpoint_free(path, resume, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    scans = load_split(data_dir, "train", limit=limit_scans)
    torch.manual_seed(seed)
    if network == "scene":
        config = _scene_config(float(scans[0].grid.voxel_size))
        model = SceneCompletionNet(config).to(device)
        dataset = ChunkDataset(scans, num_views=0, seed=seed, pad=True, boxes="amodal", complete_masks=True)
    else:
        config = ShapeCompletionConfig()
        model = ShapeCompletionNet(config).to(device)
        dataset = ObjectCropDataset(scans, config.margin, recipe.jitter, seed)
    run_config = {"model": config.to_dict(), "recipe": recipe.to_dict(), "network": network, "seed": seed,
                  "train_scans": [s.name for s in scans]}
    run = train_on_chunks(model, dataset, recipe, stages=recipe.stages((network,)), seed=seed, device=device,
                          kind=kind, config=run_config, checkpoint=path, resume=resume, overwrite=overwrite,
                          progress=progress, desc=f"train {network} completion")
    return write_training_summary(run, out / f"{kind}_train.json", network=network, steps=int(recipe.steps[0]),
                                  checkpoint=str(path))


def load_scene_completion(path, device="cpu") -> SceneCompletionNet:
    state = load_checkpoint(path, map_location=device, kind=NETWORKS["scene"][0])
    model = SceneCompletionNet(RevealNetConfig.from_dict(state["config"]["model"])).to(device)
    model.load_state_dict(state["model"])
    return model.eval()


def load_shape_completion(path, device="cpu") -> ShapeCompletionNet:
    state = load_checkpoint(path, map_location=device, kind=NETWORKS["shape"][0])
    model = ShapeCompletionNet(ShapeCompletionConfig.from_dict(state["config"]["model"])).to(device)
    model.load_state_dict(state["model"])
    return model.eval()


def decoupled_baselines(models_dir, sis, device="cpu") -> dict:
    """The baselines whose networks ``models_dir`` holds, around a trained 3D-SIS model ``sis``:
    ``{"SC + IS": SceneThenInstances, "IS + SC": InstancesThenShapes}`` (either may be missing)."""
    models_dir = Path(models_dir)
    baselines = {}
    if checkpoint_path(models_dir, "scene").exists():
        baselines["SC + IS"] = SceneThenInstances(load_scene_completion(checkpoint_path(models_dir, "scene"), device), sis)
    if checkpoint_path(models_dir, "shape").exists():
        baselines["IS + SC"] = InstancesThenShapes(sis, load_shape_completion(checkpoint_path(models_dir, "shape"), device))
    return baselines
