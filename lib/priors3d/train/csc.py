"""Pre-training recipe of Contrastive Scene Contexts and PointContrast (Section 5.3), and the read-outs that
show what it learned before any fine-tuning, for datasets made by ``make-data``.

Pre-training reads the frame pairs of the train split (:class:`~priors3d.data.pairs.FramePairDataset`),
``batch_size`` pairs per step, and minimises PointInfoNCE with scene-context partitions
(:class:`~priors3d.models.csc.ContrastiveSceneContexts`) with the public code's optimiser: SGD, lr 0.1,
momentum 0.8, weight decay 1e-4, and the rate times 0.99 every 1 % of the run (the public code: every 1000
of 100k steps). It runs through the shared loop (:func:`~priors3d.train.detector.train_on_chunks`): step
``t`` reads stream items ``t B .. t B + B - 1`` and samples matches with a generator seeded by ``(seed, t)``,
so a resumed run equals an uninterrupted one and nothing in a step depends on a single process.

Variants (the partitions of Fig. 5.3): ``pointcontrast`` (P = 1), ``csc-p2``, ``csc-p4`` (by angle),
``csc`` (P = 8: by angle and two distance rings, the dissertation's), ``csc-released`` (the released
scripts' fast four: above / below x two rings).

The read-outs (:func:`evaluate_pretraining`) score the frozen features of every trained variant and of
randomly initialised networks on held-out (val) scans: correspondence retrieval on frame pairs and a
linear probe of the semantic classes (:mod:`priors3d.eval.features`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from tqdm.auto import tqdm

from ..classes import CLASSES
from ..data.datasets import load_split
from ..data.pairs import FramePairDataset, frame_colors, frame_instances, frame_labels, random_view_transform
from ..data.prepare import MIN_OVERLAP, frame_point_spacing
from ..data.scan import Scan
from ..eval.features import batch_statistics_embedding, correspondence_retrieval, instance_grouping, linear_probe
from ..geometry.camera import transform_points
from ..io import atomic_write_text, write_json
from ..models.csc import STAGES, ContrastiveSceneContexts, CSCConfig, pair_views
from ..nn.sparse import SparseTensor, voxel_mode, voxelize
from ..validation import check_int
from .checkpoint import load_checkpoint, seeded_path
from .detector import Recipe, train_on_chunks
from .loop import StepDecay, check_checkpoint_free, write_training_summary

__all__ = ["CHECKPOINT_KIND", "VARIANTS", "CSCRecipe", "RECIPES", "checkpoint_path", "new_model", "train_csc",
           "load_csc", "probe_views", "retrieval_views", "evaluate_pretraining", "readout_tables"]

#: The kind recorded in pre-training checkpoints (:mod:`priors3d.train.checkpoint`).
CHECKPOINT_KIND = "csc"

#: Distance bands (metres) of the instance read-out (:func:`~priors3d.eval.features.instance_grouping`):
#: object voxel pairs up to 1 m apart, in bands of 12.5 cm.
INSTANCE_BANDS_M = tuple(np.linspace(0.0, 1.0, 9))

#: variant name -> the :class:`CSCConfig` fields it sets.
VARIANTS = {
    "pointcontrast": {"scheme": "angular", "partitions": 1},
    "csc-p2": {"scheme": "angular", "partitions": 2},
    "csc-p4": {"scheme": "angular", "partitions": 4},
    "csc": {"scheme": "angular", "partitions": 8},
    "csc-released": {"scheme": "released", "partitions": 4},
}


@dataclass(frozen=True)
class CSCRecipe(Recipe):
    """Steps, optimiser and batch of a pre-training run (:class:`~priors3d.train.detector.Recipe`): SGD with the
    public code's lr, momentum and weight decay; ``batch_size`` frame pairs per step (the public code: 4 per
    GPU); the rate is multiplied by ``gamma`` every ``decay_every`` steps (0: every 1 % of the run).
    ``min_overlap``: the least overlap of a training pair (Section 5.6: 30 %; the committed sample's sparse
    16-frame scans have no such pair, so its quick recipe takes 10 %). ``lr_decay_steps`` is unused (0).
    No mixed precision: the sparse layers accumulate float32 outputs with ``index_add_``, which refuses
    bfloat16 products, and PointInfoNCE's logits at temperature 0.07 want float32's precision."""

    STAGES: ClassVar[tuple] = STAGES
    MIXED_PRECISION: ClassVar[bool] = False

    steps: tuple = (500,)
    optimizer: str = "sgd"
    lr: float = 0.1
    lr_decay_steps: int = 0
    momentum: float = 0.8
    weight_decay: float = 1e-4
    batch_size: int = 4
    gamma: float = 0.99
    decay_every: int = 0
    min_overlap: float = MIN_OVERLAP

    def __post_init__(self):
        super().__post_init__()
        check_int("decay_every", self.decay_every, 0)
        if not 0.0 <= self.min_overlap <= 1.0:
            raise ValueError(f"min_overlap={self.min_overlap!r}; expected a fraction in [0, 1]")

    def schedule(self) -> StepDecay:
        every = self.decay_every or max(1, int(sum(self.steps)) // 100)
        return StepDecay(self.lr, self.gamma, every)


RECIPES = {"compact": CSCRecipe(),
           "quick": CSCRecipe(steps=(6,), batch_size=2, checkpoint_every=3, min_overlap=0.1)}


def _check_variant(variant: str) -> dict:
    if variant not in VARIANTS:
        raise ValueError(f"variant={variant!r} is not a pre-training variant; expected one of {list(VARIANTS)}")
    return VARIANTS[variant]


def checkpoint_path(out_dir, variant: str, seed: int = 0, num_matches: int | None = None,
                    temperature: float | None = None) -> Path:
    """``<out>/csc_<variant>.pt``; ``_n<num_matches>`` / ``_t<temperature>`` when they differ from
    :class:`CSCConfig`'s defaults, ``_seed<seed>`` for a seed other than 0."""
    tag = "" if num_matches is None or num_matches == CSCConfig.num_matches else f"_n{num_matches}"
    tag += "" if temperature is None or temperature == CSCConfig.temperature else f"_t{temperature:g}"
    return seeded_path(out_dir, f"csc_{variant}{tag}", seed)


def new_model(variant: str, voxel_size: float, seed: int, num_matches: int | None = None,
              temperature: float | None = None, device="cpu") -> ContrastiveSceneContexts:
    """A freshly initialised model of ``variant`` (torch seeded with ``seed`` first: the weights depend on it
    alone); also the random-initialisation baseline of the read-outs."""
    changes = dict(_check_variant(variant))
    if num_matches is not None:
        changes["num_matches"] = num_matches
    if temperature is not None:
        changes["temperature"] = temperature
    torch.manual_seed(seed)
    return ContrastiveSceneContexts(CSCConfig(voxel_size=voxel_size, **changes)).to(device)


def train_csc(data_dir, out_dir, *, variant: str = "csc", recipe: CSCRecipe | str = "compact", seed: int = 0,
              num_matches: int | None = None, temperature: float | None = None, resume: bool = False,
              overwrite: bool = False, progress: bool = True, device="cpu", limit_scans: int | None = None) -> dict:
    """Pre-train one variant on the frame pairs of ``data_dir``'s train split; returns a summary dict.

    Args:
        data_dir: a dataset folder (``python -m priors3d make-data``) whose scans carry frame point clouds.
        out_dir: where the checkpoint (:func:`checkpoint_path`) and its ``_train.json`` log go.
        variant: one of :data:`VARIANTS`. recipe: a :class:`CSCRecipe` or a name in :data:`RECIPES`.
        seed: fixes the initialisation, the pair order, augmentations and sampled matches.
        num_matches: matched voxels sampled per scene (default :class:`CSCConfig`'s 1024).
        temperature: PointInfoNCE's temperature (default :class:`CSCConfig`'s 0.4, the released scripts').
        resume / overwrite: continue the checkpoint / replace it (otherwise an existing one is refused).
        limit_scans: the first N training scans only (tests).
    """
    _check_variant(variant)
    recipe = RECIPES[recipe] if isinstance(recipe, str) else recipe
    out = Path(out_dir)
    path = checkpoint_path(out, variant, seed, num_matches, temperature)
    check_checkpoint_free(path, resume, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    scans = load_split(data_dir, "train", limit=limit_scans)
    dataset = FramePairDataset(scans, min_overlap=recipe.min_overlap, seed=seed)
    model = new_model(variant, frame_point_spacing(scans[0]), seed, num_matches, temperature, device)
    run_config = {"model": model.config.to_dict(), "recipe": recipe.to_dict(), "variant": variant, "seed": seed,
                  "train_scans": [s.name for s in scans], "pairs": len(dataset)}
    run = train_on_chunks(model, dataset, recipe, stages=recipe.stages(), seed=seed, device=device,
                          kind=CHECKPOINT_KIND, config=run_config, checkpoint=path, resume=resume,
                          overwrite=overwrite, progress=progress, desc=f"pre-train {variant}")
    return write_training_summary(run, path.with_name(f"{path.stem}_train.json"), variant=variant, seed=seed,
                                  num_matches=model.config.num_matches, temperature=model.config.temperature,
                                  pairs=len(dataset),
                                  steps=int(sum(recipe.steps)), checkpoint=str(path))


def load_csc(path, device="cpu") -> ContrastiveSceneContexts:
    """A pre-trained model from :func:`train_csc`'s checkpoint (eval mode)."""
    state = load_checkpoint(path, map_location=device, kind=CHECKPOINT_KIND)
    model = ContrastiveSceneContexts(CSCConfig.from_dict(state["config"]["model"])).to(device)
    model.load_state_dict(state["model"])
    return model.eval()


def probe_views(scans: list[Scan], frames_per_scan: int, voxel_size: float, seed: int = 0) -> list[tuple]:
    """Single frames for the linear probe and the instance read-out: ``frames_per_scan`` of the frames that
    carry a point cloud (every ``point_frame_stride``-th frame), spread over each scan, each moved by a random
    rigid transform (as in pre-training), voxelised with its colours (RGB / 255 - 0.5). Returns a list of
    (SparseTensor, (N,) int64 voxel labels, (N,) int64 voxel instance ids): the most frequent
    :func:`~priors3d.data.pairs.frame_labels` and :func:`~priors3d.data.pairs.frame_instances` id of the
    voxel's points."""
    check_int("frames_per_scan", frames_per_scan, 1)
    rng = np.random.default_rng(seed)
    views = []
    for scan in scans:
        if scan.point_offsets is None:
            raise ValueError(f"scan {scan.name!r} carries no per-frame point clouds; the probe views need them")
        with_cloud = np.flatnonzero(np.diff(scan.point_offsets) > 0)
        chosen = np.linspace(0, len(with_cloud) - 1, min(frames_per_scan, len(with_cloud))).round().astype(int)
        for n in with_cloud[chosen]:
            xyz = scan.frame_points(int(n)).astype(np.float64)
            points = torch.from_numpy(transform_points(xyz, random_view_transform(xyz, rng))).float()
            colors = torch.from_numpy(frame_colors(scan, int(n)) / 255.0 - 0.5).float()
            view, inverse = voxelize(points, voxel_size, colors)
            views.append((view, voxel_mode(inverse, frame_labels(scan, int(n)), len(view.coords)),
                          voxel_mode(inverse, frame_instances(scan, int(n)), len(view.coords))))
    return views


def retrieval_views(scans: list[Scan], pairs: int, voxel_size: float, seed: int = 0,
                    min_overlap: float = MIN_OVERLAP) -> list[tuple]:
    """Up to ``pairs`` frame pairs spread over the scans' pairs, augmented as in pre-training and voxelised:
    a list of (view 0, view 1, (K, 2) voxel matches) for :func:`~priors3d.eval.features.correspondence_retrieval`."""
    check_int("pairs", pairs, 1)
    dataset = FramePairDataset(scans, min_overlap=min_overlap, seed=seed)
    chosen = np.linspace(0, len(dataset) - 1, min(pairs, len(dataset))).round().astype(int)
    generator = torch.Generator().manual_seed(seed)
    out = []
    for i in chosen:
        batch = pair_views([dataset[int(i)]], voxel_size, generator)
        out.append((batch.views[0], batch.views[1], batch.matches))
    return out


def _probe(embed, train_views, test_views, seed: int) -> dict:
    def stack(views):
        return torch.cat([embed(v) for v, _, _ in views]), torch.cat([labels for _, labels, _ in views])

    (xtr, ytr), (xte, yte) = stack(train_views), stack(test_views)
    return linear_probe(xtr, ytr, xte, yte, len(CLASSES), seed=seed)


def _once_per_view(embed):
    """``embed`` computed once per view object (the probe and the instance read-out share the held-out views)."""
    cache = {}

    def cached(view: SparseTensor) -> torch.Tensor:
        if id(view) not in cache:
            cache[id(view)] = (view, embed(view))  # the view is kept so that its id stays unique
        return cache[id(view)][1]

    return cached


def evaluate_pretraining(data_dir, models_dir, out_dir, variants=("pointcontrast", "csc"), seeds=(0,),
                         random_seeds=(0, 1), num_matches=(None,), temperatures=(None,), split: str = "val",
                         probe_scans: int = 16, probe_frames: int = 8,
                         retrieval_pairs: int = 64, min_overlap: float = MIN_OVERLAP, progress: bool = True,
                         limit_scans: int | None = None, device="cpu") -> dict:
    """Score frozen features of pre-trained variants and of random initialisations on held-out scans.

    Rows: "random init seed k" for ``random_seeds``; "<variant> seed k" for each variant and seed whose
    checkpoint ``models_dir`` holds, and for each of ``num_matches`` and ``temperatures`` (None: the default;
    other values add " n=<N>" / " t=<T>" to the row and its method). Retrieval on ``retrieval_pairs`` frame pairs of ``split`` (overlap at least
    ``min_overlap``); the probe
    trained on ``probe_frames`` frames of each of the first ``probe_scans`` train scans and scored on as many
    frames of every ``split`` scan; the instance read-out on the same held-out frames (pairs up to 1 m apart,
    :data:`INSTANCE_BANDS_M`). A pre-trained row also records its ``variant`` (with " t=<T>") and
    ``num_matches``. Writes ``<out_dir>/csc_metrics.json`` (per row) and ``csc_tables.md``
    (:func:`readout_tables`); returns the per-row dict. ``device``:
    where the networks embed the views (the probe and the scores run on the CPU).
    """
    for variant in variants:  # before minutes of loading
        _check_variant(variant)
    models_dir, out = Path(models_dir), Path(out_dir)
    held_out = load_split(data_dir, split, limit=limit_scans)
    train_scans = load_split(data_dir, "train", limit=min(probe_scans, limit_scans or probe_scans))
    voxel_size = frame_point_spacing(held_out[0])
    pair_data = retrieval_views(held_out, retrieval_pairs, voxel_size, min_overlap=min_overlap)
    train_views = probe_views(train_scans, probe_frames, voxel_size, seed=1)
    test_views = probe_views(held_out, probe_frames, voxel_size, seed=2)
    rows = [(f"random init seed {k}", "random init", lambda k=k: new_model("csc", voxel_size, k, device=device), {})
            for k in random_seeds]
    for variant in variants:
        for n in num_matches:
            for t in temperatures:
                t_label = "" if t is None else f" t={t:g}"
                method = variant + ("" if n is None else f" n={n}") + t_label
                setting = {"variant": variant + t_label, "num_matches": CSCConfig.num_matches if n is None else int(n)}
                for k in seeds:
                    path = checkpoint_path(models_dir, variant, k, n, t)
                    if path.exists():
                        rows.append((f"{method} seed {k}", method, lambda p=path: load_csc(p, device), setting))
    instance_views = [(view, instances) for view, _, instances in test_views]
    band_edges = np.asarray(INSTANCE_BANDS_M) / voxel_size
    results = {}
    for name, method, make, setting in tqdm(rows, desc="read-outs", disable=not progress):
        embed = _once_per_view(batch_statistics_embedding(make().backbone))
        results[name] = {"method": method, **setting,
                         "retrieval": correspondence_retrieval(embed, pair_data),
                         "probe": _probe(embed, train_views, test_views, seed=0),
                         "instances": instance_grouping(embed, instance_views, band_edges)}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "csc_metrics.json", results)
    atomic_write_text(out / "csc_tables.md", readout_tables(results, split))
    return results


def _summary(values: list[float]) -> str:
    mean = 100 * float(np.mean(values))
    return f"{mean:.1f}" if len(values) == 1 else f"{mean:.1f} (spread {100 * (max(values) - min(values)):.1f})"


def _matches_grids(results: dict) -> list[str]:
    """Fig. 5.3's layout: variant x matches per scene, probe mIoU, retrieval within one voxel and instance
    grouping AUC, mean (spread) over seeds; [] unless the pre-trained rows span two or more ``num_matches``."""
    trained = [r for r in results.values() if "num_matches" in r]
    counts = sorted({r["num_matches"] for r in trained})
    if len(counts) < 2:
        return []
    lines = []
    for title, score in (("probe mIoU", lambda r: r["probe"]["miou"]),
                         ("retrieval within 1 voxel", lambda r: r["retrieval"]["within_voxel"]),
                         ("instance grouping AUC", lambda r: r["instances"]["auc"])):
        lines += ["", f"### {title} by matches per scene (mean over seeds, spread: max - min)\n",
                  "| variant | " + " | ".join(f"N = {n}" for n in counts) + " |", "|---|" + "---:|" * len(counts)]
        for variant in dict.fromkeys(r["variant"] for r in trained):
            cells = [[score(r) for r in trained if r["variant"] == variant and r["num_matches"] == n] for n in counts]
            lines.append(f"| {variant} | " + " | ".join(_summary(c) if c else "-" for c in cells) + " |")
    return lines


def readout_tables(results: dict, split: str) -> str:
    """Markdown: every row's retrieval, probe and instance grouping, then each method's mean and spread (max -
    min) over seeds, and with rows of several ``num_matches`` the variant x matches grids of Fig. 5.3.
    ``results``: the dict :func:`evaluate_pretraining` returns (or several of its ``csc_metrics.json`` merged,
    e.g. one per seed)."""
    lines = [f"### Frozen features on {split} scans: correspondence retrieval, linear probe and instance grouping (%)\n",
             "| row | retrieval top-1 | retrieval within 1 voxel | probe mIoU | probe accuracy | instance AUC |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, r in results.items():
        lines.append(f"| {name} | {100 * r['retrieval']['top1']:.1f} | {100 * r['retrieval']['within_voxel']:.1f} | "
                     f"{100 * r['probe']['miou']:.1f} | {100 * r['probe']['accuracy']:.1f} | "
                     f"{100 * r['instances']['auc']:.1f} |")
    lines += ["", f"### Mean over seeds (spread: max - min), {split} scans\n",
              "| method | seeds | retrieval top-1 | retrieval within 1 voxel | probe mIoU | instance AUC |",
              "|---|---:|---:|---:|---:|---:|"]
    methods = dict.fromkeys(r["method"] for r in results.values())
    for method in methods:
        rs = [r for r in results.values() if r["method"] == method]
        lines.append(f"| {method} | {len(rs)} | {_summary([r['retrieval']['top1'] for r in rs])} | "
                     f"{_summary([r['retrieval']['within_voxel'] for r in rs])} | "
                     f"{_summary([r['probe']['miou'] for r in rs])} | {_summary([r['instances']['auc'] for r in rs])} |")
    lines.append("\nInstance AUC: how well the dot product of two object voxels' features tells one object from two "
                 "(pairs up to 1 m apart, scored within 12.5 cm distance bands; 50 = chance).")
    return "\n".join(lines + _matches_grids(results)) + "\n"
