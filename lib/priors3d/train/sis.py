"""Training and evaluation recipe of 3D-SIS (Sections 3.6, 3.9, 3.7), for datasets made by ``make-data``.

Training is staged as in Section 3.6: the 3D-RPN first, then with the RoI classifier, then with the mask
branch, always keeping the earlier losses at a 1:1 ratio. Each step reads one random training chunk
(4.5 m x 4.5 m x full height, Section 4.5.1) with its ``num_views`` best frames. Testing runs the model on
every whole test scan with all its frames in one forward pass (Section 3.9).

Variants (Tables 3.1/3.3): ``geo`` (no colour stream), ``geo+1view``, ``geo+3views``, ``geo+5views`` (the
number of frames back-projected per training chunk; at test time every variant with colour uses all of a
scan's frames, as the dissertation does).

Resuming: a checkpoint (``<out>/sis_<variant>.pt``) is written every ``checkpoint_every`` steps and at the
end of each stage; ``resume=True`` continues from it. The chunk and the sampling randomness of step ``t``
depend only on ``(seed, t)``, so an interrupted and resumed run gives the same model as an uninterrupted one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..data.datasets import ChunkDataset, load_split, observed_boxes
from ..data.scan import Scan
from ..eval.benchmark_files import ground_truth_ids, write_ground_truth, write_predictions
from ..eval.detection import (choose_mask_threshold, evaluate_detector, forward_time_table, run_name, seed_summary,
                              seed_summary_table, variant_table)
from ..io import atomic_write_text, write_json
from ..models.sis import STAGES, SIS3D, SISConfig, anchors_from_boxes
from ..validation import check_seeds
from .checkpoint import add_to_checkpoint, load_checkpoint, seeded_path
from .detector import Recipe, build_detector, new_detector, train_on_chunks
from .distributed import ranks
from .loop import check_checkpoint_free, write_training_summary

__all__ = ["VARIANTS", "RECIPES", "SISRecipe", "CHECKPOINT_KIND", "build_model", "training_box_sizes", "train_sis",
           "load_sis", "checkpoint_path", "evaluate_variants"]

#: The kind recorded in 3D-SIS checkpoints (:mod:`priors3d.train.checkpoint`).
CHECKPOINT_KIND = "sis"

#: variant name -> (uses colour, frames per training chunk)
VARIANTS = {"geo": (False, 0), "geo+1view": (True, 1), "geo+3views": (True, 3), "geo+5views": (True, 5)}


@dataclass(frozen=True)
class SISRecipe(Recipe):
    """Steps per stage (rpn, classifier, mask), optimiser and learning rate of a 3D-SIS run
    (:class:`~priors3d.train.detector.Recipe`). The compact schedule and its measurements are in
    ``docs/3d-sis.md``."""

    STAGES: ClassVar[tuple] = STAGES

    steps: tuple = (500, 600, 500)


RECIPES = {"compact": SISRecipe(), "quick": SISRecipe(steps=(4, 4, 4), lr_decay_steps=4, checkpoint_every=2)}


def checkpoint_path(out_dir, variant: str, seed: int = 0) -> Path:
    """``<out>/sis_<variant>.pt``; a run with a seed other than 0 is ``sis_<variant>_seed<seed>.pt`` beside it."""
    return seeded_path(out_dir, f"sis_{variant}", seed)


def _check_variant(variant: str) -> tuple[bool, int]:
    if variant not in VARIANTS:
        raise ValueError(f"variant={variant!r} is not a 3D-SIS variant; expected one of {sorted(VARIANTS)}")
    return VARIANTS[variant]


def build_model(config: SISConfig, enet_path=None, device="cpu") -> SIS3D:
    """A :class:`SIS3D` for ``config``, with the trained 2D encoder from ``enet_path`` when it uses colour."""
    return build_detector(SIS3D, config, enet_path, device)


def training_box_sizes(scans: list[Scan]) -> np.ndarray:
    """(N, 3) sizes in voxels of the observed boxes (what 3D-SIS detects) of the scans' objects, for k-means."""
    boxes = [observed_boxes(s.instance, s.num_instances) for s in scans]
    sizes = np.concatenate([b[:, 3:] - b[:, :3] for b in boxes]) if boxes else np.zeros((0, 3))
    return sizes[~np.isnan(sizes[:, 0])]


def train_sis(data_dir, out_dir, *, variant: str = "geo+5views", recipe: SISRecipe | str = "compact",
              enet_path=None, seed: int = 0, resume: bool = False, overwrite: bool = False, progress: bool = True,
              device="cpu", limit_scans: int | None = None) -> dict:
    """Train one 3D-SIS variant on the train split of ``data_dir``; returns a summary dict.

    Args:
        data_dir: a dataset folder (``python -m priors3d make-data``).
        out_dir: where the checkpoint (:func:`checkpoint_path` of ``variant`` and ``seed``) and its training log go.
        variant: one of :data:`VARIANTS`.
        recipe: a :class:`SISRecipe` or the name of one in :data:`RECIPES`.
        enet_path: the trained 2D encoder (``train enet``); required for colour variants.
        seed: fixes anchors' k-means, chunks, sampling and initialisation.
        resume: continue from the checkpoint if it exists (its configuration must match).
        overwrite: without ``resume``, replace an existing checkpoint (otherwise refused).
        limit_scans: train on the first N training scans only (tests).

    The loop is :func:`priors3d.train.loop.run_training` with the stages of :data:`STAGES`. The summary (also
    in that path's ``..._train.json`` with the per-step ``log``) gives ``train_seconds`` of this call
    and ``stage_seconds``, the seconds of each stage's forward and backward passes and updates over the
    whole run, resumed parts included (each log row holds its step's ``seconds``; reading the chunks and
    writing checkpoints are left out).

    After the last step the mask threshold with the best validation mask mAP@0.5 among
    :data:`~priors3d.eval.detection.MASK_THRESHOLDS` is chosen (:func:`~priors3d.eval.detection.choose_mask_threshold`
    on the val split, limited like the train split) and kept in the checkpoint's ``extra``, which
    :func:`load_sis` applies; the summary gives ``mask_threshold``, ``mask_threshold_val_map50`` (None
    without val scans, keeping the configuration's 0.5) and ``mask_threshold_seconds`` (the choice's time,
    outside ``train_seconds``).
    """
    use_color, num_views = _check_variant(variant)
    recipe = RECIPES[recipe] if isinstance(recipe, str) else recipe
    out = Path(out_dir)
    path = checkpoint_path(out, variant, seed)
    check_checkpoint_free(path, resume, overwrite)  # before minutes of loading
    out.mkdir(parents=True, exist_ok=True)
    scans = load_split(data_dir, "train", limit=limit_scans)
    voxel_size = float(scans[0].grid.voxel_size)
    small, large = anchors_from_boxes(training_box_sizes(scans), voxel_size, seed=seed)
    config = SISConfig(anchors_small=small, anchors_large=large, voxel_size=voxel_size, use_color=use_color)
    model, config = new_detector(SIS3D, config, enet_path, seed=seed, device=device, what=f"variant {variant!r}")
    run_config = {"model": config.to_dict(), "recipe": recipe.to_dict(), "variant": variant, "seed": seed,
                  "train_scans": [s.name for s in scans]}
    dataset = ChunkDataset(scans, num_views=num_views, seed=seed, pad=True)

    run = train_on_chunks(model, dataset, recipe, stages=recipe.stages(), seed=seed,
                          device=device, kind=CHECKPOINT_KIND, config=run_config, checkpoint=path, resume=resume,
                          overwrite=overwrite, progress=progress, desc=f"train 3D-SIS {variant}")
    calibration = {"mask_threshold": config.mask_threshold, "mask_threshold_val_map50": None,
                   "mask_threshold_seconds": 0.0}
    val = load_split(data_dir, "val", limit=limit_scans) if ranks().is_main else []
    if val:  # the mask threshold is chosen on the validation scans (by rank 0), kept with the model
        start = time.perf_counter()
        threshold, scores = choose_mask_threshold(model, val)
        calibration = {"mask_threshold": threshold, "mask_threshold_val_map50": scores,
                       "mask_threshold_seconds": round(time.perf_counter() - start, 1)}
        add_to_checkpoint(path, kind=CHECKPOINT_KIND, mask_threshold=threshold, mask_threshold_val_map50=scores)
    return write_training_summary(run, path.with_name(f"{path.stem}_train.json"), variant=variant, seed=seed,
                                  steps=int(sum(recipe.steps)), checkpoint=str(path), **calibration)


def load_sis(path, enet_path=None, device="cpu") -> SIS3D:
    """Load a trained :class:`SIS3D` from ``train_sis``'s checkpoint (eval mode), with the mask threshold chosen
    on the validation scans after training (the configuration's 0.5 for a checkpoint without one)."""
    state = load_checkpoint(path, map_location=device, kind=CHECKPOINT_KIND)
    config = SISConfig.from_dict(state["config"]["model"])
    config.mask_threshold = float(state["extra"].get("mask_threshold", config.mask_threshold))
    model = build_model(config, enet_path, device)
    model.load_state_dict(state["model"])
    return model.eval()


# --- evaluation ---------------------------------------------------------------------------------------------
def evaluate_variants(data_dir, models_dir, out_dir, variants=tuple(VARIANTS), split: str = "test",
                      progress: bool = True, write_benchmark_files: bool = True, device="cpu",
                      seeds=(0,)) -> dict:
    """Evaluate trained variants on a split's whole scans; write the tables, metrics and benchmark files.

    Writes ``<out_dir>/sis_metrics.json`` (per run: APTables and forward timings; with several ``seeds`` also
    ``seeds``: each variant's mean and spread, :func:`~priors3d.eval.detection.seed_summary`),
    ``<out_dir>/sis_tables.md`` (the analogues of Tables 3.3 and 3.5 at IoU 0.25 and 0.5, one row per run,
    the mean and spread over seeds, and the forward time by scan size) and, for the last variant's first
    seed, the predictions and ground truth in the ScanNet benchmark format under
    ``<out_dir>/benchmark/{pred,gt}`` (one line per voxel of the evaluation domain), which ``python -m priors3d
    eval-instances`` reads. ``seeds``: the training seeds of each variant to score (``train sis --seed``), rows
    named by :func:`~priors3d.eval.detection.run_name`. ``device``: where the models run (the scores are
    computed on the CPU).
    """
    models_dir, out = Path(models_dir), Path(out_dir)
    seeds = check_seeds("seeds", seeds)
    for variant in variants:
        _check_variant(variant)
    out.mkdir(parents=True, exist_ok=True)
    scans = load_split(data_dir, split)
    enet = models_dir / "enet.pt"
    results = {}
    for variant in variants:
        for seed in seeds:
            name = run_name(variant, seed)
            model = load_sis(checkpoint_path(models_dir, variant, seed), enet_path=enet, device=device)
            results[name] = evaluate_detector(model, scans, progress=progress, desc=f"evaluate 3D-SIS {name}")
    if write_benchmark_files and variants:
        for name, pred, gt in results[run_name(variants[-1], seeds[0])]["instances"]:
            write_predictions(out / "benchmark" / "pred", name, pred)
            write_ground_truth(out / "benchmark" / "gt", name, ground_truth_ids(gt))
    metrics = {v: {"box": r["box"].to_dict(), "mask": r["mask"].to_dict() if r["mask"] else None,
                   "seconds_per_scan": r["seconds_per_scan"], "scans": r["scans"]} for v, r in results.items()}
    summary = seed_summary(results, ("box", "mask"))
    if len(seeds) > 1:
        metrics["seeds"] = summary
    write_json(out / "sis_metrics.json", metrics)
    parts = []
    for kind, name in (("mask", "Instance segmentation AP (mask IoU), cf. Table 3.3"),
                       ("box", "Detection AP (box IoU), cf. Table 3.5")):
        for th in (0.25, 0.5):
            parts.append(f"### {name}, IoU {th}, {split} scans\n\n{variant_table(results, kind, th)}\n")
    parts.append(seed_summary_table(summary, {"box": "detection", "mask": "masks"}, split))
    parts.append(forward_time_table(results, split))
    atomic_write_text(out / "sis_tables.md", "\n".join(p for p in parts if p))
    return results
