"""Fine-tuning with few labelled points: the measure Chapter 5 judges pre-training by (Section 5.4, "limited
annotations"), in miniature, for datasets made by ``make-data``.

A pre-trained backbone (``train csc``) becomes a semantic segmenter
(:meth:`~priors3d.models.segmenter.SparseSegmenter.from_pretrained`) and is fine-tuned, every weight
training, on the train split's frames with ``points_per_scene`` labelled points per scan
(:class:`~priors3d.data.labelled.LabelledFrameDataset`); the same network from a random initialisation is
the baseline. The recipe is the public fine-tuning's (SGD, lr 0.1, momentum 0.9, weight decay 1e-4,
polynomial decay with power 0.9) on a shorter run. Each network is scored by the mIoU of its predictions on
the held-out frames the linear probe reads (:func:`~priors3d.train.csc.probe_views`), BatchNorm with its
running statistics; void is never predicted and not scored.

:func:`finetune_readout` runs every (initialisation, label budget) row and writes each row's scores as soon
as it is done: an interrupted read-out resumes at the first row it has not written.

``task="instance"`` fine-tunes for instance segmentation instead, the task where the dissertation measures
CSC's largest gain over PointContrast (Table 5.5, 200 points: 48.9 against 44.5 mAP@0.5): the segmenter
gains the offset head and the voting-centre losses (:mod:`priors3d.models.segmenter`), and each network is
scored by the mask AP of :func:`~priors3d.models.segmenter.cluster_instances`' instances on the same frames
(:func:`instance_scores`), beside its mIoU.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from tqdm.auto import tqdm

from ..classes import CLASSES, THING_IDS
from ..data.datasets import load_split
from ..data.labelled import LabelledFrameDataset
from ..data.prepare import frame_point_spacing
from ..eval.instances import Instances, evaluate_instances
from ..eval.semantic import confusion_matrix, pixel_accuracy, semantic_iou
from ..io import atomic_write_text, read_json, write_json
from ..models.segmenter import STAGES, SparseSegmenter, cluster_instances, predicted_classes
from ..validation import check_int, check_positive
from .csc import _check_variant, _summary, checkpoint_path, load_csc, new_model, probe_views
from .detector import Recipe, train_on_chunks
from .loop import PolyDecay, TrainingResult

__all__ = ["CHECKPOINT_KIND", "FinetuneRecipe", "RECIPES", "TASKS", "INSTANCE_MIN_REGION", "finetune_segmenter",
           "segmentation_scores", "instance_scores", "finetune_readout", "finetune_tables", "load_finetune_readouts"]

#: The kind recorded in fine-tuning checkpoints.
CHECKPOINT_KIND = "finetune"
#: What a read-out fine-tunes for: semantic segmentation, or instance segmentation (semantics and offsets).
TASKS = ("semantic", "instance")
#: Instances and predictions of fewer voxels are not scored: the public code's internal evaluator's region
#: size for its voxel-level validation (ScanNet's benchmark uses 100 mesh vertices).
INSTANCE_MIN_REGION = 10


@dataclass(frozen=True)
class FinetuneRecipe(Recipe):
    """Steps, optimiser and batch of one fine-tuning (:class:`~priors3d.train.detector.Recipe`): the public
    code's SGD (lr 0.1, momentum 0.9, weight decay 1e-4) with ``PolyLR`` (``lr (1 - t / T) ** power``);
    ``batch_size`` frames per step (the public code: 48 scenes over 8 GPUs). ``lr_decay_steps`` is unused."""

    STAGES: ClassVar[tuple] = STAGES
    MIXED_PRECISION: ClassVar[bool] = False

    steps: tuple = (300,)
    optimizer: str = "sgd"
    lr: float = 0.1
    lr_decay_steps: int = 0
    momentum: float = 0.9
    weight_decay: float = 1e-4
    batch_size: int = 4
    power: float = 0.9

    def __post_init__(self):
        super().__post_init__()
        check_positive("power", self.power)

    def schedule(self) -> PolyDecay:
        return PolyDecay(self.lr, int(sum(self.steps)), self.power)


RECIPES = {"compact": FinetuneRecipe(), "quick": FinetuneRecipe(steps=(4,), batch_size=2, checkpoint_every=2)}


def finetune_segmenter(model: SparseSegmenter, dataset: LabelledFrameDataset, recipe: FinetuneRecipe, *,
                       seed: int, checkpoint=None, config: dict | None = None, resume: bool = False,
                       overwrite: bool = False, progress: bool = True, desc: str = "fine-tune",
                       device="cpu") -> TrainingResult:
    """Fine-tune ``model`` on ``dataset`` with ``recipe`` through the shared loop (``recipe.batch_size`` frames
    per step, item order seeded by ``seed``); ``checkpoint`` (None: none) is written and resumed as every
    trainer's."""
    config = {"model": model.config.to_dict(), "recipe": recipe.to_dict(), "seed": seed, **(config or {})}
    return train_on_chunks(model, dataset, recipe, stages=recipe.stages(), seed=seed, device=device,
                           kind=CHECKPOINT_KIND, config=config, checkpoint=checkpoint, resume=resume,
                           overwrite=overwrite, progress=progress, desc=desc)


@torch.no_grad()
def segmentation_scores(model: SparseSegmenter, views: list[tuple]) -> dict:
    """mIoU, accuracy and per-class IoU (ids 1.., NaN where absent) of ``model``'s predictions on ``views``
    (:func:`~priors3d.train.csc.probe_views`: (SparseTensor, (N,) voxel labels, ...)), counted over all
    voxels at once; void (0) is never predicted and its voxels are not scored. The model is left in eval mode."""
    model.eval()
    device = next(model.parameters()).device
    num_classes = model.config.num_classes
    conf = np.zeros((num_classes, num_classes), np.int64)
    for view, labels, *_ in views:
        conf += confusion_matrix(predicted_classes(model(view.to(device)).cpu()), labels, num_classes)
    iou = semantic_iou(conf)[1:]
    return {"miou": float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan"),
            "accuracy": pixel_accuracy(conf), "iou": [float(v) for v in iou],
            "test_voxels": int(conf.sum())}


@torch.no_grad()
def instance_scores(model: SparseSegmenter, views: list[tuple]) -> dict:
    """Mask AP at IoU 0.25 and 0.5 of ``model``'s instances (:func:`~priors3d.models.segmenter.cluster_instances`)
    on ``views`` (:func:`~priors3d.train.csc.probe_views`), voxels as elements, with the ScanNet benchmark's
    matching (:func:`~priors3d.eval.instances.evaluate_instances`; regions under :data:`INSTANCE_MIN_REGION`
    voxels skipped). A view's ground-truth instances are its voxel instance ids, each of the most frequent
    class of its voxels; voxels of no thing class are void. Returns ``{"map25", "map50", "ap50": per class of
    THING_IDS (NaN without ground truth), "instances": ground-truth count, "predictions": count}``. The model
    is left in eval mode."""
    if model.offset_head is None:
        raise ValueError("instance scores need the offset head; build the segmenter with offsets=True")
    model.eval()
    device = next(model.parameters()).device
    preds, gts, voids = [], [], []
    for view, labels, instance in views:
        logits, offsets = model.outputs(view.to(device))
        groups, classes, scores = cluster_instances(view.coords[:, 1:], logits, offsets, model.config.voxel_size)
        masks = np.zeros((len(groups), len(labels)), bool)
        for k, rows in enumerate(groups):
            masks[k, rows] = True
        preds.append(Instances(classes, masks, scores=scores))
        ids = [int(i) for i in torch.unique(instance) if i > 0]
        gt_masks = np.stack([(instance == i).numpy() for i in ids]) if ids else np.zeros((0, len(labels)), bool)
        gt_classes = [int(torch.mode(labels[instance == i]).values) for i in ids]
        gts.append(Instances(np.array(gt_classes, np.int64), gt_masks))
        voids.append(~np.isin(labels.numpy(), THING_IDS))
    table = evaluate_instances(preds, gts, THING_IDS, kind="mask", void=voids, min_region_size=INSTANCE_MIN_REGION)
    return {"map25": float(table.mean[0]), "map50": float(table.mean[1]), "ap50": [float(v) for v in table.ap[:, 1]],
            "instances": int(sum(len(g) for g in gts)), "predictions": int(sum(len(p) for p in preds))}


def _row_name(method: str, seed: int, points: int, task: str = "semantic") -> str:
    name = f"{method} seed {seed}, {'all' if points == 0 else points} points"
    return name if task == "semantic" else f"{name}, instances"


def _task(row: dict) -> str:
    """A row's task (rows written before instance read-outs existed are semantic)."""
    return row.get("task", "semantic")


def _in_order(results: dict) -> dict:
    """Rows by task (semantic first), label budget (all points last), random init first, then by method and seed."""
    def key(item):
        r = item[1]
        return TASKS.index(_task(r)), r["points"] or np.inf, r["method"] != "random init", r["method"], r["seed"]

    return dict(sorted(results.items(), key=key))


def finetune_readout(data_dir, models_dir, out_dir, variants=("pointcontrast", "csc"), seeds=(0,),
                     random_seeds=(0,), points_per_scene=(20, 200), recipe: FinetuneRecipe | str = "compact",
                     split: str = "val", train_scans: int | None = None, eval_frames: int = 8,
                     label_seed: int = 0, task: str = "semantic", overwrite: bool = False, progress: bool = True,
                     limit_scans: int | None = None, device="cpu") -> dict:
    """Fine-tune random initialisations and pre-trained backbones with few labels; score them on ``split``.

    Rows, for each of ``points_per_scene`` (labelled points per train scan, 0: all): "random init seed k"
    for ``random_seeds`` (the network :func:`~priors3d.train.csc.new_model` draws with seed k, as in
    ``eval csc``), "<variant> seed k" for each variant and seed whose checkpoint
    (:func:`~priors3d.train.csc.checkpoint_path`) ``models_dir`` holds. A row's seed also seeds its new
    classifier layer and its frame order; the labelled points depend on ``label_seed`` alone, the same for
    every row. Each row fine-tunes on the first ``train_scans`` scans of the train split (None: all) and is
    scored on ``eval_frames`` frames of every ``split`` scan (``limit_scans``: the first N scans of each
    split, for tests). ``task``: one of :data:`TASKS` (module docstring); instance rows are named
    "..., instances" and add :func:`instance_scores` to the mIoU. Writes ``<out_dir>/finetune_metrics.json``
    after each row (a rerun skips the rows it holds, unless ``overwrite``, which starts afresh; a file of
    another setting is refused) and ``finetune_tables.md`` (:func:`finetune_tables`); returns the per-row dict.
    """
    for variant in variants:  # before minutes of loading
        _check_variant(variant)
    for p in points_per_scene:
        check_int("points_per_scene", p, 0)
    if task not in TASKS:
        raise ValueError(f"task={task!r} is not a fine-tuning task; expected one of {TASKS}")
    recipe = RECIPES[recipe] if isinstance(recipe, str) else recipe
    models_dir, out = Path(models_dir), Path(out_dir)
    metrics_path = out / "finetune_metrics.json"
    setting = {"recipe": recipe.to_dict(), "split": split, "train_scans": train_scans, "eval_frames": eval_frames,
               "label_seed": label_seed, "limit_scans": limit_scans, "task": task}
    saved = {"setting": setting, "rows": {}} if overwrite else read_json(metrics_path, default={"setting": setting,
                                                                                                  "rows": {}})
    if {"task": "semantic", **saved["setting"]} != setting:
        raise ValueError(f"{metrics_path} holds a read-out of another setting ({saved['setting']}); "
                         f"write to another --out folder")
    results = saved["rows"]
    if train_scans is not None:
        check_int("train_scans", train_scans, 1)
    limits = [v for v in (train_scans, limit_scans) if v is not None]
    train = load_split(data_dir, "train", limit=min(limits) if limits else None)
    held_out = load_split(data_dir, split, limit=limit_scans)
    voxel_size = frame_point_spacing(held_out[0])
    views = probe_views(held_out, eval_frames, voxel_size, seed=2)
    inits = [("random init", k, None) for k in random_seeds]
    inits += [(variant, k, checkpoint_path(models_dir, variant, k)) for variant in variants for k in seeds
              if checkpoint_path(models_dir, variant, k).exists()]
    rows = [(points, method, k, path) for points in points_per_scene for method, k, path in inits]
    for points, method, k, path in tqdm(rows, desc="fine-tune read-outs", disable=not progress):
        name = _row_name(method, k, points, task)
        if name in results:
            continue
        base = new_model("csc", voxel_size, k, device=device) if path is None else load_csc(path, device)
        torch.manual_seed(k)  # the new layers: the same for every initialisation of seed k
        model = SparseSegmenter.from_pretrained(base, offsets=task == "instance")
        dataset = LabelledFrameDataset(train, points, label_seed=label_seed, seed=k, instances=task == "instance")
        run = finetune_segmenter(model, dataset, recipe, seed=k, progress=progress, device=device,
                                 desc=f"fine-tune {name}")
        results[name] = {"method": method, "seed": k, "points": points, "task": task, "train_scans": len(train),
                         "labelled_points": dataset.labelled_points(), "train_seconds": round(run.seconds, 1),
                         "final_loss": run.final.get("loss_ce"), **segmentation_scores(model, views),
                         **(instance_scores(model, views) if task == "instance" else {})}
        out.mkdir(parents=True, exist_ok=True)
        write_json(metrics_path, {"setting": setting, "rows": results})
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics_path, {"setting": setting, "rows": results})
    atomic_write_text(out / "finetune_tables.md", finetune_tables(results, split))
    return _in_order(results)


def finetune_tables(results: dict, split: str) -> str:
    """Markdown: every row's mIoU and accuracy (and mask mAP@0.5 of instance rows), then mIoU (semantic rows)
    and mask mAP@0.5 (instance rows) per method x label budget, mean (spread: max - min) over seeds; rows in
    :func:`_in_order`'s order. ``results``: :func:`finetune_readout`'s rows (or several read-outs' merged, in
    any order)."""
    results = _in_order(results)
    lines = [f"### Fine-tuned with few labels, {split} scans (%)\n",
             "| row | labelled points | mIoU | accuracy | mask mAP@0.5 |", "|---|---:|---:|---:|---:|"]
    for name, r in results.items():
        ap = f"{100 * r['map50']:.1f}" if "map50" in r else "-"
        lines.append(f"| {name} | {r['labelled_points']} | {100 * r['miou']:.1f} | {100 * r['accuracy']:.1f} | {ap} |")
    for task, metric, title in (("semantic", "miou", "mIoU"), ("instance", "map50", "Instance mask mAP@0.5")):
        rows = [r for r in results.values() if _task(r) == task]
        if not rows:
            continue
        budgets = sorted({r["points"] for r in rows}, key=lambda p: p or np.inf)
        scans = {r.get("train_scans") for r in rows}
        trained_on = f", fine-tuned on {scans.pop()} train scans" if len(scans) == 1 and None not in scans else ""
        lines += ["", f"### {title} by labelled points per scene, mean over seeds (spread: max - min), {split} "
                      f"scans{trained_on}\n",
                  "| method | " + " | ".join("all" if p == 0 else str(p) for p in budgets) + " |",
                  "|---|" + "---:|" * len(budgets)]
        for method in dict.fromkeys(r["method"] for r in rows):
            cells = [[r[metric] for r in rows if r["method"] == method and r["points"] == p] for p in budgets]
            lines.append(f"| {method} | " + " | ".join(f"{_summary(c)} [{len(c)}]" if c else "-" for c in cells) + " |")
    lines.append("\n[n]: seeds. Per class, CLASSES 1..: "
                 + ", ".join(c.name for c in CLASSES[1:]) + " (the rows' `iou` in finetune_metrics.json; instance "
                 "rows' `ap50` per thing class).")
    return "\n".join(lines) + "\n"


def load_finetune_readouts(folder) -> tuple[dict, str | None]:
    """The rows of every fine-tuning read-out in ``folder``: its own ``finetune_metrics.json`` and those of
    its ``finetune-*/`` folders (``reproduce --experiment finetune`` writes one per label budget and seed),
    merged, and their split; ({}, None) when there is none."""
    folder = Path(folder)
    rows, split = {}, None
    for path in [folder / "finetune_metrics.json", *sorted(folder.glob("finetune-*/finetune_metrics.json"))]:
        saved = read_json(path)
        if saved is not None:
            rows.update(saved["rows"])
            split = saved["setting"]["split"]
    return _in_order(rows), split
