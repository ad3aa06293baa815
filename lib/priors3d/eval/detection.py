"""Evaluating a detector on whole scans: ground truth and predictions as :class:`Instances` over an
evaluation domain, box and mask AP at IoU 0.25 and 0.5 (the ScanNet benchmark's semantics), forward times.

The **domain** is the set of voxels on which masks are compared, the voxel analogue of the benchmark's mesh
vertices:

- ``"surface"`` (3D-SIS): the labelled observed surface voxels (semantic > 0). Ground-truth masks are the
  objects' observed surface voxels; wall and floor voxels belong to no evaluated class (the benchmark's
  void).
- ``"grid"`` (RevealNet's completion): every voxel of the grid. Ground-truth masks are the objects'
  complete geometry (``DetectionSample.complete``), seen and unseen; there is no void.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tqdm.auto import tqdm

from ..classes import THING_IDS, semantic_id
from ..data.datasets import DetectionSample, detection_sample
from ..data.scan import Scan
from .instances import Instances, evaluate_instances, mask_iou

__all__ = ["DOMAINS", "domain_indices", "scan_instances", "predicted_instances", "evaluate_detector",
           "MASK_THRESHOLDS", "choose_mask_threshold",
           "evaluate_completion", "COMPLETENESS_BINS", "ap_by_completeness", "variant_table", "forward_time_table",
           "run_name", "row_of", "seed_summary", "seed_summary_table"]

DOMAINS = ("surface", "grid")


def _check_domain(domain: str) -> str:
    if domain not in DOMAINS:
        raise ValueError(f"domain={domain!r}; expected one of {DOMAINS}")
    return domain


def domain_indices(sample: DetectionSample, domain: str = "surface") -> torch.Tensor:
    """(N,) int64 flat indices (into X * Y * Z) of the evaluation domain of ``sample`` (module docstring)."""
    if _check_domain(domain) == "grid":
        return torch.arange(sample.semantic.numel())
    return torch.nonzero(sample.semantic.flatten() > 0).flatten()


def scan_instances(sample: DetectionSample, domain: str = "surface") -> tuple[Instances, np.ndarray]:
    """Ground truth of a sample as :class:`Instances` over its domain (G masks of N domain voxels), and the
    domain's (N,) bool void flags. The ``"grid"`` domain needs ``sample.complete``."""
    index = domain_indices(sample, domain)
    if domain == "grid":
        if sample.complete is None:
            raise ValueError(f"sample {sample.name!r} has no complete masks; make it with "
                             f"detection_sample(scan, complete_masks=True) to evaluate on the grid")
        masks = sample.complete.reshape(len(sample.boxes), -1)[:, index].numpy()
        void = np.zeros(len(index), dtype=bool)
    else:
        inst = sample.instance.flatten()[index]
        ids = torch.arange(1, len(sample.boxes) + 1)
        masks = (inst[None, :] == ids[:, None]).numpy()
        void = ~np.isin(sample.semantic.flatten()[index].numpy(), np.array(THING_IDS))
    classes = np.array([semantic_id(int(c)) for c in sample.labels], dtype=np.int64)
    return Instances(classes=classes, masks=masks, boxes=sample.boxes.numpy().astype(np.float64)), void


def predicted_instances(sample: DetectionSample, detections, domain: str = "surface") -> Instances:
    """Detections (boxes (D, 6), labels (D,), scores (D,), masks (D, X, Y, Z) or None) of a sample as
    :class:`Instances` over the same domain as :func:`scan_instances`."""
    index = domain_indices(sample, domain)
    count = len(detections.boxes)
    if detections.masks is not None and count:
        masks = detections.masks.reshape(count, -1).cpu()[:, index].numpy()
    else:
        masks = np.zeros((count, len(index)), dtype=bool)
    classes = np.array([semantic_id(int(c)) for c in detections.labels], dtype=np.int64)
    return Instances(classes=classes, masks=masks, boxes=detections.boxes.cpu().numpy().astype(np.float64),
                     scores=detections.scores.cpu().numpy().astype(np.float64))


def _model_device(model) -> torch.device:
    """Where ``model``'s parameters live (the CPU for a model without parameters), so samples follow it."""
    parameter = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
    return torch.device("cpu") if parameter is None else parameter.device


def _predictions(model, scans, boxes="observed", domain="surface", with_masks=True, progress=False, desc=""):
    """Yield ``(sample, detections, timing)`` per scan: the scan's whole :func:`detection_sample`, ``model``'s
    detections of it and ``{"name", "shape", "frames", "seconds"}`` of its forward pass."""
    for scan in tqdm(scans, desc=desc, disable=not progress):
        sample = detection_sample(scan, boxes=boxes, complete_masks=domain == "grid")
        start = time.perf_counter()
        det = model.predict(sample.to(_model_device(model)), with_masks=with_masks)
        yield sample, det, {"name": scan.name, "shape": list(scan.grid.shape), "frames": scan.num_frames,
                            "seconds": round(time.perf_counter() - start, 3)}


def evaluate_detector(model, scans: list[Scan], *, domain: str = "surface", boxes: str = "observed",
                      with_masks: bool = True, progress: bool = True, desc: str = "evaluate") -> dict:
    """Detection AP (box IoU) and instance AP (mask IoU) at 0.25 and 0.5 of ``model`` on whole scans.

    Args:
        model: anything with ``predict(sample, with_masks=...)`` returning detections (boxes, labels,
            scores, masks), e.g. :class:`priors3d.models.sis.SIS3D`.
        scans: the scans, each evaluated whole with all its frames (Section 3.9).
        domain: the mask domain (module docstring). boxes: the ground-truth box kind of
            :func:`~priors3d.data.datasets.detection_sample` ("observed" for 3D-SIS, "amodal" for completion).
        with_masks: also predict and score masks.
    Returns:
        ``{"box": APTable, "mask": APTable | None, "seconds_per_scan": float, "scans": [...],
        "instances": [(name, predicted Instances, ground-truth Instances), ...]}``; the per-scan entries hold
        the scan's grid shape, frame count and forward seconds (Table 4.7's analogue).
    """
    _check_domain(domain)
    preds, gts, voids, timings = [], [], [], []
    for sample, det, timing in _predictions(model, scans, boxes, domain, with_masks, progress, desc):
        timings.append(timing)
        gt, void = scan_instances(sample, domain)
        gts.append(gt)
        voids.append(void)
        preds.append(predicted_instances(sample, det, domain))
    box = evaluate_instances(preds, gts, THING_IDS, kind="box")
    mask = evaluate_instances(preds, gts, THING_IDS, kind="mask", void=voids) if with_masks else None
    return {"box": box, "mask": mask, "seconds_per_scan": float(np.mean([t["seconds"] for t in timings])),
            "scans": timings, "instances": [(s.name, p, g) for s, p, g in zip(scans, preds, gts)]}


#: The mask thresholds :func:`choose_mask_threshold` tries, the model's default (0.5) first.
MASK_THRESHOLDS = (0.5, 0.4, 0.3)


def choose_mask_threshold(model, scans: list[Scan], thresholds=MASK_THRESHOLDS) -> tuple[float, dict]:
    """The mask threshold of ``thresholds`` with the best mask mAP@0.5 of ``model`` on ``scans`` (the
    validation scans; a tie keeps the earlier threshold), and each threshold's mAP@0.5 (%), ``{str(t): mAP}``.

    One forward pass per scan: its detections' mask probabilities (``Detections.mask_windows``) are cut at
    every threshold (``Detections.thresholded``), the scores :func:`evaluate_detector` gives with
    ``model.config.mask_threshold`` set to each. That setting is left at the chosen one. A model whose
    object probabilities hover around 0.5 (3D-SIS's geometry-only mask head, ``docs/3d-sis.md`` section 7)
    otherwise cuts away whole classes."""
    if not scans:
        raise ValueError("scans is empty: choosing a mask threshold needs at least one scan")
    if not thresholds or any(not 0.0 < float(t) < 1.0 for t in thresholds):
        raise ValueError(f"thresholds={thresholds!r} must be a non-empty sequence of numbers in (0, 1)")
    thresholds = [float(t) for t in thresholds]
    preds, gts, voids = {t: [] for t in thresholds}, [], []
    for sample, det, _ in _predictions(model, scans):
        gt, void = scan_instances(sample)
        gts.append(gt)
        voids.append(void)
        for threshold in thresholds:
            preds[threshold].append(predicted_instances(sample, det.thresholded(threshold)))
    scores = {}  # threshold -> mask mAP@0.5 in %, None where no class has ground truth
    for threshold in thresholds:
        mask = evaluate_instances(preds[threshold], gts, THING_IDS, kind="mask", void=voids)
        value = float(mask.mean[list(mask.thresholds).index(0.5)])
        scores[threshold] = round(100.0 * value, 2) if np.isfinite(value) else None
    best = max(scores, key=lambda t: -1.0 if scores[t] is None else scores[t])
    model.config.mask_threshold = best
    return best, {str(t): v for t, v in scores.items()}


def evaluate_completion(model, scans: list[Scan], *, progress: bool = True, desc: str = "evaluate") -> dict:
    """Semantic instance completion, amodal detection and instance segmentation AP of ``model`` on whole scans
    (Tables 4.1-4.4), from one forward pass per scan.

    - ``"completion"``: mask AP of the predicted masks against the objects' complete geometry over the
      whole grid (the ``"grid"`` domain; Tables 4.1 / 4.2);
    - ``"box"``: box AP against the amodal boxes (Tables 4.3 / 4.4, detection);
    - ``"segmentation"``: mask AP over the labelled observed surface against the observed instances, so a
      predicted complete mask counts by its intersection with the scan's surface (Section 4.6; Tables
      4.3 / 4.4, instance segmentation).

    Args:
        model: anything with ``predict(sample, with_masks=True)`` returning boxes, labels, scores and masks
            (None for a detector without masks), e.g. :class:`~priors3d.models.revealnet.RevealNet` or
            :class:`~priors3d.models.sis.SIS3D` (whose masks are the observed part only).
        scans: the scans, each whole with all its frames.
    Returns:
        ``{"completion": APTable | None, "box": APTable, "segmentation": APTable | None,
        "seconds_per_scan": float, "scans": [...], "instances": [(name, predicted, complete GT), ...],
        "completeness": [(G,) visible / complete voxels of each GT object, per scan]}``.
    """
    complete_preds, complete_gts, surface_preds, surface_gts, voids, timings = [], [], [], [], [], []
    for scan in tqdm(scans, desc=desc, disable=not progress):
        amodal = detection_sample(scan, boxes="amodal", complete_masks=True)
        start = time.perf_counter()
        det = model.predict(amodal.to(_model_device(model)), with_masks=True)
        timings.append({"name": scan.name, "shape": list(scan.grid.shape), "frames": scan.num_frames,
                        "seconds": round(time.perf_counter() - start, 3)})
        complete_gts.append(scan_instances(amodal, "grid")[0])
        complete_preds.append(predicted_instances(amodal, det, "grid"))
        observed = detection_sample(scan, num_views=0)
        gt, void = scan_instances(observed, "surface")
        surface_gts.append(gt)
        voids.append(void)
        surface_preds.append(predicted_instances(observed, det, "surface"))
    has_masks = getattr(det, "masks", None) is not None if scans else False
    box = evaluate_instances(complete_preds, complete_gts, THING_IDS, kind="box")
    completion = evaluate_instances(complete_preds, complete_gts, THING_IDS, kind="mask") if has_masks else None
    segmentation = (evaluate_instances(surface_preds, surface_gts, THING_IDS, kind="mask", void=voids)
                    if has_masks else None)
    return {"completion": completion, "box": box, "segmentation": segmentation,
            "seconds_per_scan": float(np.mean([t["seconds"] for t in timings])), "scans": timings,
            "instances": [(s.name, p, g) for s, p, g in zip(scans, complete_preds, complete_gts)],
            "completeness": [np.asarray(s.completeness, dtype=np.float64) for s in scans]}


def forward_time_table(results: dict, split: str = "test") -> str:
    """Markdown in the form of Tables 4.7 / 4.8: each row's forward seconds (with masks) per whole scan, by scan
    size, smallest first. ``results``: row -> a dict with the ``"scans"`` timings of :func:`evaluate_detector`
    or :func:`evaluate_completion` (name, shape, frames, seconds)."""
    rows = list(results)
    if not rows:
        return ""
    scans = sorted(results[rows[0]]["scans"], key=lambda e: int(np.prod(e["shape"])))
    seconds = {r: {e["name"]: e["seconds"] for e in results[r]["scans"]} for r in rows}
    lines = [f"### Forward pass by scan size, seconds per whole {split} scan (with masks; colour with all frames), "
             f"cf. Table 4.7\n", "| scan | grid (voxels) | voxels | frames | " + " | ".join(rows) + " |",
             "| --- | --- | ---: | ---: | " + " | ".join("---:" for _ in rows) + " |"]
    for e in scans:
        cells = [f"{seconds[r].get(e['name'], float('nan')):.2f}" for r in rows]
        lines.append(f"| {e['name']} | {' x '.join(str(n) for n in e['shape'])} | {int(np.prod(e['shape'])):,d} | "
                     f"{e['frames']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


#: Edges of the completeness bins of :func:`ap_by_completeness` (Figure 4.5 splits by degree of completeness).
COMPLETENESS_BINS = (0.0, 0.25, 0.5, 0.75, 1.0)


def ap_by_completeness(instances, completeness, edges=COMPLETENESS_BINS, threshold: float = 0.5) -> list[dict]:
    """Completion AP at ``threshold`` split by how complete each object's input is (Figure 4.5).

    For the bin (lo, hi] (the first also takes lo) the ground truth keeps the objects whose visible /
    complete voxel fraction lies in it. A prediction whose mask IoU exceeds ``threshold`` with a same-class
    object of another bin is left out rather than counted as a false positive, as the benchmark leaves out
    predictions on objects it does not evaluate (its rule for too-small instances).

    Args:
        instances: per scan ``(name, predicted Instances, complete GT Instances)`` (:func:`evaluate_completion`).
        completeness: per scan (G,) fractions in [0, 1], row g for GT row g.
        edges: increasing bin edges from 0 to 1.
    Returns:
        one dict per bin: ``{"bin": [lo, hi], "objects": int, "map": mean AP over classes with objects (NaN
        when none), "ap": {class: AP}}``.
    """
    edges = [float(e) for e in edges]
    if len(edges) < 2 or edges != sorted(edges) or edges[0] != 0.0 or edges[-1] != 1.0:
        raise ValueError(f"edges={edges} must increase from 0.0 to 1.0")
    if len(completeness) != len(instances):
        raise ValueError(f"completeness has {len(completeness)} entries; expected one per scan ({len(instances)})")
    scans = []  # per scan: its instances, completeness and same-class matches above the threshold (once)
    for (_, pred, gt), frac in zip(instances, completeness):
        frac = np.asarray(frac, dtype=np.float64)
        if frac.shape != (len(gt),):
            raise ValueError(f"completeness of a scan has shape {frac.shape}; expected ({len(gt)},)")
        matches = (mask_iou(pred, gt) > threshold) & (pred.classes[:, None] == gt.classes[None, :])
        scans.append((pred, gt, frac, matches))
    rows = []
    for b, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        preds, gts, count = [], [], 0
        for pred, gt, frac, matches in scans:
            inside = (frac > lo) & (frac <= hi) | ((frac == lo) & (b == 0))
            count += int(inside.sum())
            other_bin = (matches & ~inside[None, :]).any(axis=1)
            keep = ~other_bin
            preds.append(Instances(pred.classes[keep], pred.masks[keep], None if pred.boxes is None else pred.boxes[keep],
                                   pred.scores[keep]))
            gts.append(Instances(gt.classes[inside], gt.masks[inside],
                                 None if gt.boxes is None else gt.boxes[inside]))
        table = evaluate_instances(preds, gts, THING_IDS, iou_thresholds=(threshold,), kind="mask")
        ap = {name: float(v) for name, v, n in zip(table.class_names, table.ap[:, 0], table.num_gt) if n > 0}
        rows.append({"bin": [lo, hi], "objects": count, "map": float(table.mean[0]), "ap": ap})
    return rows


def variant_table(results: dict, kind: str, threshold: float) -> str:
    """Markdown table in the form of Tables 3.3 / 3.5: one row per variant, AP (%) per class and the mean.

    Args:
        results: variant -> the dict of :func:`evaluate_detector`.
        kind: a table of each result: "mask" (instance segmentation, Table 3.3) or "box" (detection, Table
            3.5) of :func:`evaluate_detector`; "completion", "box" or "segmentation" of :func:`evaluate_completion`.
        threshold: 0.25 or 0.5.
    """
    rows = []
    header = None
    for variant, result in results.items():
        table = result[kind]
        if table is None:
            continue
        t = list(table.thresholds).index(threshold)
        if header is None:
            header = ["variant"] + list(table.class_names) + ["avg"]
        cells = ["n/a" if np.isnan(v) else f"{100 * v:.1f}" for v in table.ap[:, t]]
        mean = table.mean[t]
        rows.append([variant] + cells + ["n/a" if np.isnan(mean) else f"{100 * mean:.1f}"])
    if header is None:
        return ""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def run_name(variant: str, seed: int) -> str:
    """The row name of one trained run: ``variant`` for seed 0, ``"<variant> seed <k>"`` for a repeat."""
    return variant if seed == 0 else f"{variant} seed {seed}"


def row_of(name: str) -> str:
    """The variant a row name of :func:`run_name` belongs to (``"geo seed 1"`` -> ``"geo"``)."""
    return name.split(" seed ")[0]


def seed_summary(results: dict, kinds, thresholds=(0.25, 0.5)) -> dict:
    """Mean and spread of mAP over the seeds of each variant.

    Args:
        results: row name (:func:`run_name`) -> a dict with an APTable (or None) under each of ``kinds``.
        kinds: the tables to summarise, e.g. ("box", "mask").
    Returns:
        variant -> {"runs": number of seeds, kind: {threshold: {"mean", "spread", "values"}}}, where
        ``spread`` is max - min of the seeds' mAP (0.0 for one seed) and the values are fractions.
    """
    groups: dict[str, list] = {}
    for name, result in results.items():
        groups.setdefault(row_of(name), []).append(result)
    summary = {}
    for variant, runs in groups.items():
        entry = {"runs": len(runs)}
        for kind in kinds:
            tables = [r[kind] for r in runs if r.get(kind) is not None]
            if len(tables) != len(runs):
                continue
            entry[kind] = {}
            for th in thresholds:
                values = [float(t.mean[list(t.thresholds).index(th)]) for t in tables]
                entry[kind][th] = {"mean": float(np.mean(values)), "spread": float(max(values) - min(values)),
                                   "values": values}
        summary[variant] = entry
    return summary


def seed_summary_table(summary: dict, kinds: dict, split: str = "test") -> str:
    """Markdown section: one row per variant with more than one seed, mAP (%) as "mean (spread)" per table
    and threshold; ``kinds``: kind -> column label. Empty when no variant has repeated seeds."""
    rows = {v: e for v, e in summary.items() if e["runs"] > 1}
    if not rows:
        return ""
    columns = [(kind, label, th) for kind, label in kinds.items() for th in (0.25, 0.5)]
    header = ["variant", "seeds"] + [f"{label} @{th}" for _, label, th in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for variant, entry in rows.items():
        cells = [f"{100 * entry[k][th]['mean']:.1f} ({100 * entry[k][th]['spread']:.1f})" if k in entry else "-"
                 for k, _, th in columns]
        lines.append("| " + " | ".join([variant, str(entry["runs"])] + cells) + " |")
    return (f"### Mean over the seeds of each variant (spread: max - min), mAP (%), {split} scans\n\n"
            + "\n".join(lines) + "\n")
