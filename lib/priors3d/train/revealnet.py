"""Training and evaluation recipe of RevealNet (Sections 4.5, 4.6), for datasets made by ``make-data``.

RevealNet trains jointly, end to end, in one stage (Section 4.5.2): every step reads ``batch_size`` random
training chunks (4.5 m x 4.5 m x full height) with their amodal boxes and complete masks, each with its
best ``num_views`` frames (<= 5, chosen greedily to cover the most object geometry, Section 4.5.1), and
minimises the sum of the five losses. Testing runs the model on every whole test scan with all its frames
in one forward pass.

Variants (the rows of Tables 4.1-4.4): ``revealnet``; ``no-color`` (geometry only); ``no-proxy`` (no global
completion proxy); ``no-compl`` (detection only: no completion head, no proxy).

Resuming: a checkpoint (``<out>/revealnet_<variant>.pt``) is written every ``checkpoint_every`` steps;
``resume=True`` continues it, and the chunks and sampling of step ``t`` depend only on ``(seed, t)``, so a
resumed run equals an uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..data.datasets import ChunkDataset, load_split
from ..data.prepare import MAX_CHUNK_FRAMES
from ..data.scan import Scan
from ..eval.detection import (ap_by_completeness, evaluate_completion, forward_time_table, run_name, seed_summary,
                              seed_summary_table, variant_table)
from ..geometry.boxes import boxes_metres_to_voxels
from ..io import atomic_write_text, write_json
from ..models.revealnet import STAGES, RevealNet, RevealNetConfig, anchors_from_amodal_boxes
from ..validation import check_int, check_seeds
from .checkpoint import load_checkpoint, seeded_path
from .completion import decoupled_baselines
from .detector import Recipe, build_detector, new_detector, train_on_chunks
from .loop import check_checkpoint_free, write_training_summary
from .sis import checkpoint_path as sis_checkpoint_path
from .sis import load_sis

__all__ = ["VARIANTS", "RECIPES", "RevealNetRecipe", "CHECKPOINT_KIND", "amodal_box_sizes", "build_model",
           "train_revealnet", "load_revealnet", "checkpoint_path", "evaluate_revealnet_variants", "CLAIMS", "claims", "claims_table"]

#: The kind recorded in RevealNet checkpoints (:mod:`priors3d.train.checkpoint`).
CHECKPOINT_KIND = "revealnet"

#: The 3D-SIS variant that the evaluation scores beside RevealNet (Tables 4.3 / 4.4's "3D-SIS" row).
SIS_REFERENCE = "geo+5views"

#: variant name -> the :class:`RevealNetConfig` fields it changes (Tables 4.1-4.4's rows).
VARIANTS = {
    "revealnet": {},
    "no-color": {"use_color": False},
    "no-proxy": {"use_proxy": False},
    "no-compl": {"use_completion": False, "use_proxy": False},
}


@dataclass(frozen=True)
class RevealNetRecipe(Recipe):
    """Steps, optimiser and learning rate of a RevealNet run, one joint stage
    (:class:`~priors3d.train.detector.Recipe`; Section 4.5.2 trains 200k steps). ``num_views``: frames per
    training chunk (Section 4.5.1: <= 5)."""

    STAGES: ClassVar[tuple] = STAGES

    steps: tuple = (1200,)
    num_views: int = MAX_CHUNK_FRAMES

    def __post_init__(self):
        super().__post_init__()
        check_int("num_views", self.num_views, 0)


#: The three tables of every evaluated row (:func:`~priors3d.eval.detection.evaluate_completion`).
TABLES = ("completion", "box", "segmentation")

RECIPES = {"compact": RevealNetRecipe(), "quick": RevealNetRecipe(steps=(6,), lr_decay_steps=2, checkpoint_every=3)}


def checkpoint_path(out_dir, variant: str, seed: int = 0) -> Path:
    """``<out>/revealnet_<variant>.pt``; a run with a seed other than 0 (a repeat, to measure the spread
    between runs) is ``revealnet_<variant>_seed<seed>.pt`` beside it."""
    return seeded_path(out_dir, f"revealnet_{variant}", seed)


def _check_variant(variant: str) -> dict:
    if variant not in VARIANTS:
        raise ValueError(f"variant={variant!r} is not a RevealNet variant; expected one of {list(VARIANTS)}")
    return VARIANTS[variant]


def amodal_box_sizes(scans: list[Scan]) -> np.ndarray:
    """(N, 3) sizes in voxels of the scans' amodal (complete-object) boxes, for the anchors' k-means."""
    boxes = [boxes_metres_to_voxels(s.boxes.astype(np.float64), s.grid).reshape(-1, 6) for s in scans]
    boxes = np.concatenate(boxes) if boxes else np.zeros((0, 6))
    return boxes[:, 3:] - boxes[:, :3]


def build_model(config: RevealNetConfig, enet_path=None, device="cpu") -> RevealNet:
    """A :class:`RevealNet` for ``config``, with the trained 2D encoder from ``enet_path`` when it uses colour."""
    return build_detector(RevealNet, config, enet_path, device)


def train_revealnet(data_dir, out_dir, *, variant: str = "revealnet", recipe: RevealNetRecipe | str = "compact",
                    enet_path=None, seed: int = 0, resume: bool = False, overwrite: bool = False,
                    progress: bool = True, device="cpu", limit_scans: int | None = None) -> dict:
    """Train one RevealNet variant on the train split of ``data_dir``; returns a summary dict.

    Args:
        data_dir: a dataset folder (``python -m priors3d make-data``).
        out_dir: where ``revealnet_<variant>.pt`` and its training log go.
        variant: one of :data:`VARIANTS`. recipe: a :class:`RevealNetRecipe` or a name in :data:`RECIPES`.
        enet_path: the trained 2D encoder (``train enet``); required unless the variant has no colour.
        seed: fixes the anchors' k-means, chunks, sampling and initialisation.
        resume: continue from the checkpoint if it exists (its configuration must match).
        overwrite: without ``resume``, replace an existing checkpoint (otherwise refused).
        limit_scans: train on the first N training scans only (tests).

    The checkpoint is :func:`checkpoint_path` of ``variant`` and ``seed``. The summary (also that path's
    ``..._train.json`` with the per-step ``log``) gives
    ``train_seconds`` of this call and ``stage_seconds`` (forward, backward and updates of the whole run).
    """
    changes = _check_variant(variant)
    recipe = RECIPES[recipe] if isinstance(recipe, str) else recipe
    out = Path(out_dir)
    path = checkpoint_path(out, variant, seed)
    check_checkpoint_free(path, resume, overwrite)  # before minutes of loading
    out.mkdir(parents=True, exist_ok=True)
    scans = load_split(data_dir, "train", limit=limit_scans)
    voxel_size = float(scans[0].grid.voxel_size)
    small, large = anchors_from_amodal_boxes(amodal_box_sizes(scans), voxel_size, seed=seed)
    config = RevealNetConfig(anchors_small=small, anchors_large=large, voxel_size=voxel_size, **changes)
    model, config = new_detector(RevealNet, config, enet_path, seed=seed, device=device, what=f"variant {variant!r}")
    run_config = {"model": config.to_dict(), "recipe": recipe.to_dict(), "variant": variant, "seed": seed,
                  "train_scans": [s.name for s in scans]}
    views = recipe.num_views if config.use_color else 0
    dataset = ChunkDataset(scans, num_views=views, seed=seed, pad=True, boxes="amodal", complete_masks=True)

    run = train_on_chunks(model, dataset, recipe, stages=recipe.stages(), seed=seed,
                          device=device, kind=CHECKPOINT_KIND, config=run_config, checkpoint=path, resume=resume,
                          overwrite=overwrite, progress=progress, desc=f"train RevealNet {variant}")
    return write_training_summary(run, path.with_name(f"{path.stem}_train.json"), variant=variant, seed=seed,
                                  steps=int(sum(recipe.steps)), checkpoint=str(path))


def load_revealnet(path, enet_path=None, device="cpu") -> RevealNet:
    """Load a trained :class:`RevealNet` from ``train_revealnet``'s checkpoint (eval mode)."""
    state = load_checkpoint(path, map_location=device, kind=CHECKPOINT_KIND)
    config = RevealNetConfig.from_dict(state["config"]["model"])
    model = build_model(config, enet_path, device)
    model.load_state_dict(state["model"])
    return model.eval()


def evaluate_revealnet_variants(data_dir, models_dir, out_dir, variants=tuple(VARIANTS), split: str = "test",
                                progress: bool = True, sis_variant: str | None = SIS_REFERENCE,
                                seeds=(0,), device="cpu", limit_scans: int | None = None) -> dict:
    """Evaluate trained variants on a split's whole scans (:func:`~priors3d.eval.detection.evaluate_completion`)
    and write ``<out_dir>/revealnet_metrics.json`` (per row), ``<out_dir>/revealnet_claims.json`` (the goals,
    :func:`claims`) and ``<out_dir>/revealnet_tables.md`` (Tables 4.1-4.4, the completion AP by completeness of
    Figure 4.5, the forward time by scan size of Tables 4.7 / 4.8, the goals).

    ``sis_variant``: the trained 3D-SIS variant (``models_dir/sis_<variant>.pt``) scored on the same scans as the
    row "3D-SIS" when its checkpoint exists (its masks are the observed surface only), with the decoupled
    baselines "SC + IS" and "IS + SC" built on it whose networks ``models_dir`` holds
    (:func:`~priors3d.train.completion.decoupled_baselines`); None: no such rows. These rows take each of
    ``seeds`` whose 3D-SIS checkpoint exists ("3D-SIS seed 1", "IS + SC seed 1", ...): the baselines' completion
    networks train once, so their spread is that of the 3D-SIS they are built on.
    ``seeds``: the training seeds of each variant to score (``train revealnet --seed k``), rows named by
    :func:`~priors3d.eval.detection.run_name` ("revealnet", "revealnet seed 1", ...); with several, the metrics
    hold each variant's mean and spread (``seeds``), the tables a row per variant's mean (spread), and the
    goals of Chapter 4 (:func:`claims`) are checked on the means against the spread of the seeds.
    ``device``: where the models run (the scores are computed on the CPU). ``limit_scans``: the first N scans of
    the split only (tests).
    """
    models_dir, out = Path(models_dir), Path(out_dir)
    seeds = check_seeds("seeds", seeds)
    for variant in variants:
        _check_variant(variant)
    scans = load_split(data_dir, split, limit=limit_scans)
    enet = models_dir / "enet.pt"
    results = {}
    sis_seeds = [] if sis_variant is None else [k for k in seeds
                                                if sis_checkpoint_path(models_dir, sis_variant, k).exists()]
    for seed in sis_seeds:
        sis = load_sis(sis_checkpoint_path(models_dir, sis_variant, seed), enet_path=enet, device=device)
        name = run_name("3D-SIS", seed)
        results[name] = evaluate_completion(sis, scans, progress=progress, desc=f"evaluate {name} {sis_variant}")
        for baseline_name, baseline in decoupled_baselines(models_dir, sis, device).items():
            name = run_name(baseline_name, seed)
            results[name] = evaluate_completion(baseline, scans, progress=progress, desc=f"evaluate {name}")
    for variant, seed in ((v, k) for v in variants for k in seeds):
        name = run_name(variant, seed)
        model = load_revealnet(checkpoint_path(models_dir, variant, seed), enet_path=enet, device=device)
        results[name] = evaluate_completion(model, scans, progress=progress, desc=f"evaluate RevealNet {name}")
    for r in results.values():
        r["by_completeness"] = (ap_by_completeness(r["instances"], r["completeness"])
                                if r["completion"] is not None else None)
    out.mkdir(parents=True, exist_ok=True)
    metrics = {v: {k: (r[k].to_dict() if r[k] is not None else None) for k in TABLES}
               | {"by_completeness": r["by_completeness"], "seconds_per_scan": r["seconds_per_scan"],
                  "scans": r["scans"]} for v, r in results.items()}
    for seed in sis_seeds:
        metrics[run_name("3D-SIS", seed)]["variant"] = sis_variant
    summary = seed_summary(results, TABLES)
    if len(seeds) > 1:
        metrics["seeds"] = summary
    checked = claims(summary)
    write_json(out / "revealnet_metrics.json", metrics)
    write_json(out / "revealnet_claims.json", checked)
    parts = []
    for kind, name in (("completion", "Semantic instance completion AP (complete masks over the grid), cf. Table 4.1"),
                       ("box", "Detection AP (amodal boxes), cf. Table 4.3"),
                       ("segmentation", "Instance segmentation AP (masks cut to the observed surface), "
                                        "cf. Table 4.3")):
        for th in (0.25, 0.5):
            table = variant_table(results, kind, th)
            if table:
                parts.append(f"### {name}, IoU {th}, {split} scans\n\n{table}\n")
    parts.append(seed_summary_table(summary, {"completion": "completion", "box": "amodal detection",
                                              "segmentation": "segmentation"}, split))
    parts.append(_completeness_table(results, split))
    parts.append(forward_time_table(results, split))
    parts.append(claims_table(checked, split))
    atomic_write_text(out / "revealnet_tables.md", "\n".join(p for p in parts if p))
    return results


def _completeness_table(results: dict, split: str) -> str:
    """Markdown: completion mAP@0.5 per completeness bin (rows: variants with masks), cf. Figure 4.5."""
    rows = {v: r["by_completeness"] for v, r in results.items() if r.get("by_completeness")}
    if not rows:
        return ""
    bins = next(iter(rows.values()))
    header = ["variant"] + [f"({b['bin'][0]:.2f}, {b['bin'][1]:.2f}], {b['objects']} objects" for b in bins]
    lines = [f"### Completion mAP@0.5 by completeness of the input (visible / complete voxels), cf. Figure 4.5, "
             f"{split} scans\n", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for variant, bins in rows.items():
        lines.append("| " + " | ".join([variant] + ["n/a" if np.isnan(b["map"]) else f"{100 * b['map']:.1f}"
                                                    for b in bins]) + " |")
    return "\n".join(lines) + "\n"


#: The goals of Chapter 4 as (what, table, row, compared row, floor): row's mAP@0.5 in that table above the
#: compared row's (or, with no compared row, at least ``floor``). The dissertation's ScanNet values: completion
#: 21.8 against 5.2 (SC + IS) and 5.5 (IS + SC), 17.0 (no proxy), 14.5 (no colour); detection 36.4 against 31.9
#: (no compl) and 25.7 (3D-SIS).
CLAIMS = (
    ("completion mAP@0.5 >= 0.35", "completion", "revealnet", None, 0.35),
    ("completion above SC + IS", "completion", "revealnet", "SC + IS", None),
    ("completion above IS + SC", "completion", "revealnet", "IS + SC", None),
    ("detection above no compl", "box", "revealnet", "no-compl", None),
    ("detection above 3D-SIS", "box", "revealnet", "3D-SIS", None),
    ("proxy loss helps completion", "completion", "revealnet", "no-proxy", None),
    ("colour helps completion", "completion", "revealnet", "no-color", None),
)


def claims(summary: dict) -> list[dict]:
    """Each of :data:`CLAIMS` whose rows ``summary`` (:func:`~priors3d.eval.detection.seed_summary`) holds:
    the mAP@0.5 ``value`` (the row's mean over its seeds), the compared row's mean and the ``gap``, the
    ``spread`` (the largest max - min over the seeds of the rows involved; None when every row has one seed),
    and ``verdict``: "holds" / "does not hold", and for a comparison whether the gap "exceeds the seed spread"
    (``|gap| > spread``) or is "within the seed spread"."""
    def map50(row: str, table: str) -> tuple[float, float | None]:
        entry = summary[row]
        return entry[table][0.5]["mean"], entry[table][0.5]["spread"] if entry["runs"] > 1 else None

    checked = []
    for what, table, row, other, floor in CLAIMS:
        needed = [row] + ([other] if other else [])
        if any(table not in summary.get(r, {}) for r in needed):
            continue
        value, spread = map50(row, table)
        entry = {"claim": what, "table": table, "row": row, "value": value, "runs": summary[row]["runs"]}
        if other is None:
            entry |= {"spread": spread, "floor": floor, "verdict": "holds" if value >= floor else "does not hold"}
        else:
            base, base_spread = map50(other, table)
            spreads = [x for x in (spread, base_spread) if x is not None]
            spread = max(spreads) if spreads else None
            gap = value - base
            verdict = "holds" if gap > 0 else "does not hold"
            if spread is not None:
                verdict += ", beyond the seed spread" if abs(gap) > spread else ", within the seed spread"
            entry |= {"spread": spread, "compared": other, "compared_value": base,
                      "compared_runs": summary[other]["runs"], "gap": gap, "verdict": verdict}
        checked.append(entry)
    return checked


def claims_table(checked: list[dict], split: str) -> str:
    """Markdown: the checked goals (:func:`claims`), values in mAP@0.5 (%)."""
    if not checked:
        return ""
    def pct(v) -> str:
        return "n/a" if v is None or np.isnan(v) else f"{100 * v:.1f}"

    lines = [f"### Goals of Chapter 4, mAP@0.5 (%), means over seeds, {split} scans (spread: the largest max - min "
             f"of the rows' seeds)\n",
             "| goal | RevealNet | compared | gap | seed spread | verdict |", "|---|---|---|---|---|---|"]
    for c in checked:
        compared = f"{c['compared']} {pct(c['compared_value'])}" if "compared" in c else f"floor {pct(c['floor'])}"
        lines.append(f"| {c['claim']} | {pct(c['value'])} | {compared} | {pct(c.get('gap'))} | {pct(c['spread'])} "
                     f"| {c['verdict']} |")
    return "\n".join(lines) + "\n"
