"""The main job behind ``make reproduce``: run every pipeline step into a results folder.

Steps (so far): generate the compact synthetic dataset (``make-data compact``), execute each lesson
notebook in full mode into ``results/notebooks/`` (recording the figures it measured), then the fusion
benchmark. ``results/metrics.json`` gathers every measured figure and ``results/REPORT.md`` is
rendered from it.

The dataset lives outside the repository, in a cache folder shared by runs: by default
``~/.cache/priors3d/datasets/compact-seed0`` (``tiny-seed0`` with ``--quick``, which uses the tiny
preset and 4 / 2 / 2 scans). Set the environment variable ``PRIORS3D_DATA_DIR`` or pass
``python -m priors3d reproduce --data-dir DIR`` to put it elsewhere (the option wins). The step's
fingerprint is the preset's configuration, the seed, the counts and the library source; its output
is the folder's ``dataset.json``, and its summary (scans, objects per class, mean completeness, disk
size, time) goes into ``metrics.json`` under ``dataset`` and into the report. Within the step, the
generator resumes scan by scan; when the library source changed since the folder was made (recorded
in its ``.source_digest``), the old scans are deleted first, because the generator may now make
different ones.

Resumable: ``results/steps.json`` records, per finished step, a fingerprint of its inputs (the
notebook or settings, the library's source, the mode), and the fingerprint of a step that started but
did not finish, whose trainers then continue their checkpoints. A later run skips a step whose fingerprint is
unchanged and whose outputs are still there, and redoes the rest. Every file is written atomically,
so an interrupted run leaves either a finished output or none.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import platform
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .data.datasets import DATA_SEED, DATA_SETTINGS, DATASET_FILE, SPLITS, cache_data_dir, default_data_dir
from .io import atomic_write_text, read_json, write_json
from .validation import check_int

__all__ = ["reproduce", "render_report"]

KERNEL = "priors3d"
CELL_TIMEOUT_S = 900  # a stalled cell ends its notebook's step instead of the whole run
LIB_DIR = Path(__file__).resolve().parent
REPO_DIR = LIB_DIR.parents[1]


@dataclass
class Step:
    """One unit of the pipeline: ``run(resume)`` writes ``outputs``; ``inputs`` fingerprint it.

    ``resume`` is True when the step's previous attempt had the same fingerprint and did not finish (it was
    interrupted or failed): the trainers then continue their checkpoints. Otherwise they start afresh,
    replacing models that earlier code or data made.
    """

    name: str
    inputs: list
    outputs: list[Path]
    run: Callable[..., None]
    #: True for a step that may run beside its concurrent neighbours in the list (it reads only the
    #: outputs of earlier, non-concurrent steps); its ``run(resume, threads)`` then gets the torch threads
    #: it may use.
    concurrent: bool = False


def _library_digest() -> str:
    digest = hashlib.sha256()
    for path in sorted(LIB_DIR.rglob("*.py")):
        digest.update(str(path.relative_to(LIB_DIR)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _fingerprint(step: Step, library: str) -> str:
    digest = hashlib.sha256(library.encode())
    for item in step.inputs:
        digest.update(item.read_bytes() if isinstance(item, Path) else json.dumps(item, sort_keys=True).encode())
    return digest.hexdigest()


#: Notebook parameters that point at results of earlier steps; passed only to notebooks that declare them.
def _result_parameters(out: Path, data_dir: Path) -> dict:
    return {"MODELS_DIR": str((out / "models").resolve()), "RESULTS_DIR": str((out / "sis").resolve()),
            "REVEALNET_RESULTS_DIR": str((out / "revealnet").resolve()), "CSC_RESULTS_DIR": str((out / "csc").resolve()),
            "DATA_DIR": str(data_dir.resolve())}


def _notebook_step(notebook: Path, out: Path, quick: bool, data_dir: Path | None = None) -> Step:
    """Execute ``notebook`` with papermill in a process of its own (``results/notebooks/<name>.log`` holds
    its output), with ``threads`` torch threads in its kernel: a concurrent step, run beside the others."""
    executed = out / "notebooks" / notebook.name
    metrics = out / "metrics" / f"{notebook.stem}.json"
    data_dir = Path(data_dir) if data_dir is not None else default_data_dir(quick)
    source = notebook.read_text()
    extra = {k: v for k, v in _result_parameters(out, data_dir).items() if k in source}

    def run(resume: bool, threads: int = 1):
        import subprocess
        import sys

        executed.parent.mkdir(parents=True, exist_ok=True)
        metrics.parent.mkdir(parents=True, exist_ok=True)
        metrics.unlink(missing_ok=True)
        partial = executed.with_name(f".partial.{executed.name}")
        log = executed.with_suffix(".log")
        parameters = {"QUICK": quick, "METRICS_PATH": str(metrics.resolve()), **extra}
        command = [sys.executable, "-m", "papermill", str(notebook), str(partial), "-k", KERNEL,
                   "--cwd", str(notebook.parent), "--no-progress-bar", "--execution-timeout", str(CELL_TIMEOUT_S),
                   "-y", json.dumps(parameters)]
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        with open(log, "w") as handle:
            code = subprocess.run(command, env=env, stdout=handle, stderr=subprocess.STDOUT).returncode
        if code != 0:
            raise RuntimeError(f"notebook {notebook.name} failed (exit {code}); its output: {log}\n"
                               + "".join(log.read_text().splitlines(keepends=True)[-20:]))
        os.replace(partial, executed)
        if not metrics.exists():
            write_json(metrics, {})

    return Step(f"notebook {notebook.stem}", [notebook, {"quick": quick}], [executed, metrics], run, concurrent=True)


def _bench_step(out: Path, quick: bool) -> Step:
    result = out / "bench_fusion.json"
    settings = dict(num_frames=20, rounds=1) if quick else dict(num_frames=100, rounds=3)

    def run(resume: bool):
        from .bench.fusion import run_fusion_benchmark

        write_json(result, run_fusion_benchmark(profile=True, progress=False, **settings))

    return Step("bench fusion", [settings], [result], run)


SOURCE_DIGEST_FILE = ".source_digest"


def _data_step(out: Path, quick: bool, data_dir: Path | None = None, preset: str | None = None) -> Step:
    """``make-data`` of the main job's dataset (:data:`DATA_SETTINGS`), or of another ``preset`` with the
    main job's counts (QUICK: its QUICK counts) into ``data_dir`` or :func:`cache_data_dir`."""
    from .synth.build import PRESETS

    main_preset, counts = DATA_SETTINGS["quick" if quick else "full"]
    if preset is None:
        preset = main_preset
        data_dir = Path(data_dir).expanduser() if data_dir is not None else default_data_dir(quick)
    else:
        data_dir = Path(data_dir).expanduser() if data_dir is not None else cache_data_dir(preset)
    record = data_dir / DATASET_FILE
    settings = {"preset": preset, "config": PRESETS[preset].to_dict(), "seed": DATA_SEED, "counts": counts}

    def run(resume: bool):
        from .synth.dataset import generate_dataset

        digest = _library_digest()
        stamp = data_dir / SOURCE_DIGEST_FILE
        if stamp.exists() and stamp.read_text().strip() != digest:
            for split in SPLITS:  # the generator's code changed: its old scans may differ from new ones
                for path in sorted((data_dir / split).glob(f"{split}_[0-9][0-9][0-9][0-9].*")):
                    if path.suffix in (".npz", ".json"):
                        path.unlink()
            record.unlink(missing_ok=True)
        atomic_write_text(stamp, digest + "\n")
        generate_dataset(data_dir, preset=preset, seed=DATA_SEED, counts=counts, workers=max(1, min(2, os.cpu_count() or 1)))

    return Step(f"make-data {preset}", [settings], [record], run)


#: 3D-SIS variants the main job trains at once, each a process with one torch thread. On the 2-core machine
#: the convolutions of one run use the second thread poorly: geo and geo+5views took 455 s and 988 s one
#: after the other with two threads each (350/175/175 steps), and 800 s and 1286 s side by side with one
#: thread each (250/250/200 steps), about 1.3 times the work per second.
PARALLEL_TRAININGS = 2


def _train_in_parallel(jobs: list, models: Path, what: str, command: str = "train") -> None:
    """Run ``python -m priors3d <command> ...`` jobs (``train``; ``eval`` for the fine-tuning read-outs),
    ``PARALLEL_TRAININGS`` at a time, each a process with one torch thread. ``jobs``: (name, arguments after
    ``command``, log file) in start order; a failed job raises with the path of its log once the others have
    finished."""
    import subprocess
    import sys
    from concurrent.futures import ThreadPoolExecutor

    models.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def run_job(job) -> str | None:
        name, arguments, log = job
        with open(log, "w") as handle:
            code = subprocess.run([sys.executable, "-m", "priors3d", command, *arguments], env=env, stdout=handle,
                                  stderr=subprocess.STDOUT).returncode
        return None if code == 0 else f"{name} (exit {code}, see {log})"

    with ThreadPoolExecutor(max_workers=PARALLEL_TRAININGS) as pool:
        failed = [f for f in pool.map(run_job, jobs) if f]
    if failed:
        raise RuntimeError(f"{what} training failed: {'; '.join(failed)}")


def _train_arguments(data_dir: Path, models: Path, recipe: str, resume: bool) -> list[str]:
    """The arguments every main-job training shares: recipe, data, output folder, resume or start afresh."""
    return ["--preset", recipe, "--data-dir", str(data_dir), "--out", str(models),
            "--resume" if resume else "--force", "--no-progress"]


def _seed_label(seed: int) -> str:
    """The suffix of a step that trains a repeated seed: "" for seed 0, " seed <k>" otherwise."""
    return "" if seed == 0 else f" seed {seed}"


def _train_jobs(jobs: list, data_dir: Path, models: Path, recipe: str, resume: bool, what: str) -> None:
    """``python -m priors3d train <model> --variant V --seed K`` (or ``train completion --network N``) for each
    job ``(model, variant or network, seed)`` two at a time (:func:`_train_in_parallel`), in the given order;
    each run resumes its checkpoint when ``resume`` (else starts afresh, ``--force``) and logs to
    ``models/<checkpoint name>_train.log``."""
    from .train.completion import checkpoint_path as completion_checkpoint

    common = _train_arguments(data_dir, models, recipe, resume)
    started = []
    for model, name, seed in jobs:
        if model == "completion":
            arguments = ["completion", "--network", name]
            log = models / f"{completion_checkpoint(models, name).stem}_train.log"
        else:
            arguments = [model, "--variant", name, "--seed", str(seed)]
            log = models / f"{_checkpoint(model, models, name, seed).stem}_train.log"
        started.append((f"{model} {name}{_seed_label(seed or 0)}", [*arguments, *common], log))
    _train_in_parallel(started, models, what)


def _checkpoint(model: str, models: Path, variant: str, seed: int) -> Path:
    """The checkpoint ``python -m priors3d train <model> --variant variant --seed seed`` writes."""
    from .train import csc, revealnet, sis

    return {"sis": sis, "revealnet": revealnet, "csc": csc}[model].checkpoint_path(models, variant, seed)


#: The main job's pre-training runs (Chapter 5) per seed: CSC and PointContrast.
CSC_VARIANTS = ("csc", "pointcontrast")

#: Minutes of each main-job training of one seed (model, variant or network), one torch thread, two
#: trainings side by side on the 2-core machine, 3D-SIS with its mask-threshold choice. 3D-SIS: the whole
#: run of a fresh clone of e1a81ff, whose 3D-SIS already trained (500, 600, 500) steps; RevealNet: that run's
#: 600-step times doubled for its 1200 steps; the rest as measured there (docs/main-job.md "Measured times";
#: only the order matters here). The trainings of a seed run in one pool, longest first, so that the two
#: workers end together: a model's short run fills the time another model's long run leaves, where one pool
#: per model left a core idle at the end of each (3D-SIS's four variants cannot be split into two equal
#: halves). The decoupled baselines' networks train for seed 0.
TRAINING_MINUTES = {("revealnet", "revealnet"): 19.8, ("revealnet", "no-proxy"): 18.5,
                    ("sis", "geo+3views"): 16.3, ("sis", "geo+5views"): 13.1, ("sis", "geo"): 12.9,
                    ("sis", "geo+1view"): 12.4, ("revealnet", "no-color"): 12.1, ("revealnet", "no-compl"): 7.3,
                    ("csc", "csc"): 4.0, ("csc", "pointcontrast"): 3.4, ("completion", "scene"): 1.4,
                    ("completion", "shape"): 0.4}


def _training_jobs(seed: int) -> list[tuple]:
    """The main job's trainings of ``seed``, longest first: (model, variant or network, seed or None)."""
    longest_first = sorted(TRAINING_MINUTES, key=lambda job: -TRAINING_MINUTES[job])
    return [(model, name, None if model == "completion" else seed) for model, name in longest_first
            if model != "completion" or seed == 0]


def _enet_step(models: Path, data_dir: Path, quick: bool) -> Step:
    """``train enet`` (QUICK: 3 steps of 4 frames) into ``models/enet.pt``."""
    recipe, steps = ("quick", 3) if quick else ("compact", None)

    def run(resume: bool):
        from .train.enet import train_enet

        kwargs = {} if steps is None else {"steps": steps, "batch_size": 4}
        train_enet(data_dir, models, resume=resume, overwrite=not resume, progress=False, **kwargs)

    return Step("train enet", [{"recipe": recipe, "steps": steps}], [models / "enet.pt"], run)


def _training_step(jobs: list, seed: int, data_dir: Path, models: Path, recipe: str) -> Step:
    """The step ``train models[ seed K]`` that runs ``jobs`` (:func:`_train_jobs`) in one pool."""
    from .train.completion import checkpoint_path as completion_checkpoint

    label = _seed_label(seed)
    outputs = [completion_checkpoint(models, n) if m == "completion" else _checkpoint(m, models, n, k)
               for m, n, k in jobs]
    return Step(f"train models{label}", [{"recipe": recipe, "jobs": [list(j) for j in jobs],
                                          "parallel": PARALLEL_TRAININGS}], outputs,
                lambda resume: _train_jobs(jobs, data_dir, models, recipe, resume, f"models{label}"))


def _eval_sis_step(data_dir: Path, models: Path, sis_out: Path, variants: tuple, seeds: list, recipe: str) -> Step:
    """``eval sis`` of ``variants`` over ``seeds`` into ``sis_out`` (its metrics JSON and tables)."""

    def run(resume: bool):
        from .train.sis import evaluate_variants

        evaluate_variants(data_dir, models, sis_out, variants, progress=False, seeds=seeds)

    return Step("eval sis", [{"recipe": recipe, "seeds": len(seeds), "variants": list(variants)}],
                [sis_out / "sis_metrics.json", sis_out / "sis_tables.md"], run)


def _model_steps(out: Path, quick: bool, data_dir: Path | None = None, seeds: int = 1) -> list[Step]:
    """Train the 2D encoder; train every 3D-SIS variant (Chapter 3's tables), every RevealNet variant with the
    baselines' networks (Chapter 4's) and PointContrast and CSC (Chapter 5's) with seeds 0 .. ``seeds`` - 1,
    one training step per seed that runs all its trainings in one pool (so that asking for more seeds later
    keeps the runs already done), and evaluate each model over all its seeds (mean and spread per row when
    ``seeds`` > 1)."""
    from .train.completion import NETWORKS
    from .train.csc import RECIPES as CSC_RECIPES
    from .train.revealnet import VARIANTS as REVEALNET_VARIANTS
    from .train.sis import VARIANTS

    check_int("seeds", seeds, 1)
    data_dir = Path(data_dir) if data_dir is not None else default_data_dir(quick)
    models, sis_out, revealnet_out, csc_out = out / "models", out / "sis", out / "revealnet", out / "csc"
    recipe = "quick" if quick else "compact"
    seed_list = list(range(seeds))

    def eval_revealnet_step(resume: bool):
        from .train.revealnet import evaluate_revealnet_variants

        evaluate_revealnet_variants(data_dir, models, revealnet_out, tuple(REVEALNET_VARIANTS), progress=False,
                                    seeds=seed_list)

    def eval_csc_step(resume: bool):
        from .train.csc import evaluate_pretraining

        evaluate_pretraining(data_dir, models, csc_out, variants=CSC_VARIANTS, seeds=tuple(seed_list),
                             min_overlap=CSC_RECIPES[recipe].min_overlap, progress=False)

    trained = {(m, n) for m, n in TRAINING_MINUTES}
    assert trained == ({("sis", v) for v in VARIANTS} | {("revealnet", v) for v in REVEALNET_VARIANTS}
                       | {("csc", v) for v in CSC_VARIANTS} | {("completion", n) for n in NETWORKS})
    steps = [_enet_step(models, data_dir, quick)]
    steps += [_training_step(_training_jobs(k), k, data_dir, models, recipe) for k in seed_list]
    steps.append(_eval_sis_step(data_dir, models, sis_out, tuple(VARIANTS), seed_list, recipe))
    steps.append(Step("eval revealnet", [{"recipe": recipe, "seeds": seeds}],
                      [revealnet_out / name for name in ("revealnet_metrics.json", "revealnet_claims.json",
                                                         "revealnet_tables.md")], eval_revealnet_step))
    steps.append(Step("eval csc", [{"recipe": recipe, "seeds": seeds}],
                      [csc_out / "csc_metrics.json", csc_out / "csc_tables.md"], eval_csc_step))
    return steps


def _benchmark_step(name: str, out: Path, settings: dict, data_dir: Path | None) -> Step:
    """The step ``bench <name>``: ``priors3d.bench.<name with _>.run_<name with _>_benchmark(data_dir=...,
    **settings)`` (imported when the step runs) written to ``out/bench_<name with _>.json``."""
    module = name.replace("-", "_")
    result = out / f"bench_{module}.json"

    def run(resume: bool):
        benchmark = getattr(importlib.import_module(f"{__package__}.bench.{module}"), f"run_{module}_benchmark")
        write_json(result, benchmark(data_dir=data_dir, **settings))

    return Step(f"bench {name}", [settings], [result], run)


#: The 3D-SIS variants of ``reproduce --experiment lookalike``, longest training first: Chapter 3's comparison
#: of geometry alone with geometry and five views.
LOOKALIKE_VARIANTS = ("geo+5views", "geo")
#: Chunks drawn for the lookalike experiment's measure of how much of its objects a chunk's frames see.
COVERAGE_CHUNKS = 120


def _lookalike_steps(out: Path, quick: bool, data_dir: Path | None = None, seeds: int = 1) -> list[Step]:
    """``reproduce --experiment lookalike`` (docs/3d-sis.md §7): the lookalike dataset (bookshelves built as
    cabinets), its 2D encoder, geo and geo+5views with seeds 0 .. ``seeds`` - 1 (main recipe), their
    evaluation, and how much of its objects a training chunk's 1, 3 and 5 frames see."""
    check_int("seeds", seeds, 1)
    data = _data_step(out, quick, data_dir, preset="lookalike")
    data_dir = data.outputs[0].parent
    models, recipe, coverage = out / "models", "quick" if quick else "compact", out / "chunk_coverage.json"
    seed_list = list(range(seeds))

    def coverage_step(resume: bool):
        from .data.datasets import load_split
        from .data.prepare import chunk_view_coverage

        write_json(coverage, chunk_view_coverage(load_split(data_dir, "train"), chunks=COVERAGE_CHUNKS))

    steps = [data, _enet_step(models, data_dir, quick)]
    steps += [_training_step([("sis", v, k) for v in LOOKALIKE_VARIANTS], k, data_dir, models, recipe)
              for k in seed_list]
    steps.append(_eval_sis_step(data_dir, models, out / "sis", tuple(reversed(LOOKALIKE_VARIANTS)), seed_list,
                                recipe))
    steps.append(Step("chunk coverage", [{"chunks": COVERAGE_CHUNKS}], [coverage], coverage_step))
    return steps


#: ``reproduce --experiment partitions`` (Fig. 5.3 in miniature, docs/csc.md §9): the pre-training variants
#: (P = 8, 4, 2 and 1 partitions) crossed with the matches sampled per scene, each run half the main recipe's
#: steps.
PARTITION_VARIANTS = ("csc", "csc-p4", "csc-p2", "pointcontrast")
PARTITION_MATCHES = (2048, 1024, 256)
PARTITION_STEPS = 250


def _partition_jobs() -> list[tuple[str, int]]:
    """The (variant, matches) runs of one seed, longest first: the partitioned losses' time grows with the
    matches (their N x N relative positions: 279-299 s at N = 2048 against 178-224 s at 256, one thread, in
    the three-seed run of docs/csc.md §9), PointContrast's hardly (188-243 s at every N), so the two workers
    end together."""
    partitioned = [(v, n) for n in PARTITION_MATCHES for v in PARTITION_VARIANTS if v != "pointcontrast"]
    return partitioned + [("pointcontrast", n) for n in PARTITION_MATCHES]


def _pretraining_steps(out: Path, quick: bool, data_dir: Path | None, seeds: int, preset: str | None,
                       jobs: list[tuple[str, int]], steps: int | None) -> list[Step]:
    """An experiment of pre-trainings alone: ``preset``'s dataset (None: the main job's), for each seed
    0 .. ``seeds`` - 1 the (variant, matches) runs of ``jobs`` (``steps`` each, None: the recipe's; QUICK: the
    quick recipe), two at a time with one thread, and their read-outs on the val scans
    (:func:`~priors3d.train.csc.evaluate_pretraining`, with Fig. 5.3's grids where the runs span two or more
    match counts), random init scored with seed 0."""
    from .train.csc import RECIPES as CSC_RECIPES
    from .train.csc import checkpoint_path

    check_int("seeds", seeds, 1)
    data = _data_step(out, quick, data_dir, preset=preset)
    data_dir = data.outputs[0].parent
    models, csc_out, recipe = out / "models", out / "csc", "quick" if quick else "compact"
    steps_argument = [] if quick or steps is None else ["--steps", str(steps)]
    seed_list = list(range(seeds))
    variants = tuple(dict.fromkeys(v for v, _ in reversed(jobs)))
    matches = tuple(sorted({n for _, n in jobs}))

    def training_step(seed: int) -> Step:
        outputs = [checkpoint_path(models, v, seed, n) for v, n in jobs]

        def run(resume: bool):
            common = _train_arguments(data_dir, models, recipe, resume)
            _train_in_parallel([(f"csc {v} n={n}{_seed_label(seed)}",
                                 ["csc", "--variant", v, "--num-matches", str(n), "--seed", str(seed),
                                  *steps_argument, *common], path.with_name(f"{path.stem}_train.log"))
                                for (v, n), path in zip(jobs, outputs)], models, f"pre-training{_seed_label(seed)}")

        return Step(f"train csc{_seed_label(seed)}", [{"recipe": recipe, "steps": steps_argument,
                                                       "jobs": [list(j) for j in jobs]}], outputs, run)

    def eval_step(resume: bool):
        from .train.csc import evaluate_pretraining

        evaluate_pretraining(data_dir, models, csc_out, variants=variants, seeds=tuple(seed_list), random_seeds=(0,),
                             num_matches=matches, min_overlap=CSC_RECIPES[recipe].min_overlap, progress=False)

    return ([data] + [training_step(k) for k in seed_list]
            + [Step("eval csc", [{"recipe": recipe, "seeds": seeds}],
                    [csc_out / "csc_metrics.json", csc_out / "csc_tables.md"], eval_step)])


def _partition_steps(out: Path, quick: bool, data_dir: Path | None = None, seeds: int = 1) -> list[Step]:
    """``reproduce --experiment partitions`` (docs/csc.md §9): the main job's dataset, then for each seed the
    12 pre-trainings of :data:`PARTITION_VARIANTS` x :data:`PARTITION_MATCHES` (:data:`PARTITION_STEPS` steps
    each) and their read-outs with the grids of Fig. 5.3 (:func:`_pretraining_steps`)."""
    return _pretraining_steps(out, quick, data_dir, seeds, None, _partition_jobs(), PARTITION_STEPS)


#: ``reproduce --experiment dense-clouds`` (docs/csc.md §10): CSC, the released scripts' partitions and
#: PointContrast on the ``dense-clouds`` scans (frame clouds at 2 cm, about 4,600 voxel matches per pair), 2,048
#: matches per scene, the main recipe's 500 steps. The partitioned losses first: their N x N partitions make
#: them the longer runs.
DENSE_CLOUD_JOBS = [("csc", 2048), ("csc-released", 2048), ("pointcontrast", 2048)]


def _dense_cloud_steps(out: Path, quick: bool, data_dir: Path | None = None, seeds: int = 1) -> list[Step]:
    """``reproduce --experiment dense-clouds`` (docs/csc.md §10): the ``dense-clouds`` dataset, then for each
    seed the three runs of :data:`DENSE_CLOUD_JOBS` and their read-outs (:func:`_pretraining_steps`)."""
    return _pretraining_steps(out, quick, data_dir, seeds, "dense-clouds", DENSE_CLOUD_JOBS, None)


#: ``reproduce --experiment finetune`` (docs/csc.md §11): labelled points per train scan, one read-out each,
#: and the fine-tuning steps of every row.
FINETUNE_POINTS = (20, 200)
FINETUNE_STEPS = 1000
#: The instance read-out's train scans, every point labelled: 12 of the 60 (20 %), the miniature of the
#: dissertation's "limited reconstructions" instance setting (240 of ScanNet's 1,201 scenes).
FINETUNE_INSTANCE_SCANS = 12


def _finetune_steps(out: Path, quick: bool, data_dir: Path | None = None, seeds: int = 1) -> list[Step]:
    """``reproduce --experiment finetune`` (docs/csc.md §11): the main job's dataset, CSC and PointContrast
    pre-trained with the main recipe for each seed (:func:`_pretraining_steps`, with their frozen read-outs),
    then, one step per seed ("eval finetune", "eval finetune seed k"), ``eval finetune`` of random init,
    PointContrast and CSC of that seed: one process per label budget of :data:`FINETUNE_POINTS`, each into
    ``finetune-<points>-seed<k>/``, and one for instance segmentation on the first
    :data:`FINETUNE_INSTANCE_SCANS` train scans with every point labelled, into ``finetune-instances-seed<k>/``
    (that one first, the longest; two processes side by side, one thread each; :data:`FINETUNE_STEPS` steps
    a row, QUICK: the quick recipe), each resumed row by row. A rerun with more seeds runs only the new seeds' steps, as it
    pre-trains only the new seeds."""
    from .models.csc import CSCConfig

    steps = _pretraining_steps(out, quick, data_dir, seeds, None,
                               [("csc", CSCConfig.num_matches), ("pointcontrast", CSCConfig.num_matches)], None)
    data_dir, models, recipe = steps[0].outputs[0].parent, out / "models", "quick" if quick else "compact"
    steps_argument = [] if quick else ["--steps", str(FINETUNE_STEPS)]

    def finetune_step(seed: int) -> Step:
        # the instance rows first: they are the longest, so the other worker runs both label budgets meanwhile
        instance_arguments = ["--task", "instance", "--points", "0", "--train-scans", str(FINETUNE_INSTANCE_SCANS)]
        readouts = {"instances": (out / f"finetune-instances-seed{seed}", instance_arguments)}
        readouts.update({f"{points} points": (out / f"finetune-{points}-seed{seed}", ["--points", str(points)])
                         for points in FINETUNE_POINTS})

        def run(resume: bool):
            jobs = []
            for what, (folder, arguments) in readouts.items():
                folder.mkdir(parents=True, exist_ok=True)
                jobs.append((f"fine-tune {what}, seed {seed}", [
                    "finetune", "--preset", recipe, "--data-dir", str(data_dir), "--models", str(models), "--out",
                    str(folder), "--variant", "pointcontrast,csc", "--seeds", str(seed), "--random-seeds", str(seed),
                    *arguments, *steps_argument, *([] if resume else ["--force"]), "--no-progress"],
                    folder / "finetune.log"))
            _train_in_parallel(jobs, models, "fine-tuning", command="eval")

        return Step("eval finetune" + (f" seed {seed}" if seed else ""),
                    [{"recipe": recipe, "seed": seed, "steps": steps_argument,
                      "readouts": {what: arguments for what, (_, arguments) in readouts.items()}}],
                    [folder / name for folder, _ in readouts.values()
                     for name in ("finetune_metrics.json", "finetune_tables.md")], run)

    return steps + [finetune_step(k) for k in range(seeds)]


#: What ``reproduce --experiment NAME`` runs: the main job, or an experiment outside it.
EXPERIMENTS = ("main", "lookalike", "partitions", "dense-clouds", "finetune")


def _steps(out: Path, quick: bool, data_dir: Path | None = None, seeds: int = 1, experiment: str = "main"
           ) -> list[Step]:
    if experiment == "lookalike":
        return _lookalike_steps(out, quick, data_dir, seeds)
    if experiment == "partitions":
        return _partition_steps(out, quick, data_dir, seeds)
    if experiment == "dense-clouds":
        return _dense_cloud_steps(out, quick, data_dir, seeds)
    if experiment == "finetune":
        return _finetune_steps(out, quick, data_dir, seeds)
    notebooks = sorted((REPO_DIR / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    return ([_data_step(out, quick, data_dir)] + _model_steps(out, quick, data_dir, seeds)
            + [_notebook_step(nb, out, quick, data_dir) for nb in notebooks]
            + [_bench_step(out, quick),
               _benchmark_step("backprojection", out, {"rounds": 1 if quick else 3}, data_dir),
               _benchmark_step("sparse", out, {"rounds": 1 if quick else 5, "threads": 1}, data_dir),
               _benchmark_step("sis-step", out, {"steps": 1 if quick else 5, "threads": 1}, data_dir)])


def _environment() -> dict:
    import torch

    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "device": "cuda" if torch.cuda.is_available() else "cpu",
    }


def _groups(steps: list[Step]) -> list[list[Step]]:
    """The steps in order, each run of neighbouring concurrent steps as one group, every other step alone."""
    groups = []
    for step in steps:
        if step.concurrent and groups and groups[-1][0].concurrent:
            groups[-1].append(step)
        else:
            groups.append([step])
    return groups


def reproduce(out: Path, quick: bool = False, force: bool = False, data_dir=None, seeds: int = 1,
              jobs: int | None = None, experiment: str = "main") -> int:
    """Run the pipeline into ``out``; returns 0 when every step succeeded, 1 otherwise.

    ``data_dir``: where the make-data step writes the dataset (None: :func:`default_data_dir`). ``seeds``: train
    every model with seeds 0 .. seeds - 1 (the tables then give each row's mean and spread). ``jobs``: how many
    concurrent steps (the notebooks) run at once, each with ``cores // jobs`` torch threads (None: the
    machine's cores, at most :data:`PARALLEL_TRAININGS`; 1 runs every step after the other). ``experiment``:
    one of :data:`EXPERIMENTS`, "main" (the main job), "lookalike" (:func:`_lookalike_steps`), "partitions"
    (:func:`_partition_steps`), "dense-clouds" (:func:`_dense_cloud_steps`) or "finetune"
    (:func:`_finetune_steps`)."""
    from concurrent.futures import ThreadPoolExecutor
    from threading import Lock

    from tqdm.auto import tqdm

    cores = os.cpu_count() or 1
    jobs = min(cores, PARALLEL_TRAININGS) if jobs is None else check_int("jobs", jobs, 1)
    if experiment not in EXPERIMENTS:
        raise ValueError(f"experiment={experiment!r} is not an experiment; expected one of {EXPERIMENTS}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "steps.json"
    state = read_json(state_path, default={})
    library = _library_digest()
    failures = []
    steps = _steps(out, quick, data_dir, seeds, experiment)
    bar = tqdm(total=len(steps), desc="reproduce", unit="step")
    lock = Lock()  # guards state, failures and the bar across the steps of a concurrent group

    def record(step: Step, entry: dict, message: str):
        with lock:
            state[step.name] = entry
            write_json(state_path, state)
            if message:
                bar.write(message)

    def attempt(step: Step, threads: int | None):
        fingerprint = _fingerprint(step, library)
        done = state.get(step.name, {})
        if not force and done.get("fingerprint") == fingerprint and all(p.exists() for p in step.outputs):
            with lock:
                bar.write(f"skip  {step.name} (done, inputs unchanged)")
                bar.update()
            return
        resume = not force and done.get("started") == fingerprint and "fingerprint" not in done
        record(step, {"started": fingerprint}, f"start {step.name}" if threads else "")
        start = time.perf_counter()
        try:
            step.run(resume) if threads is None else step.run(resume, threads=threads)
        except Exception:
            with lock:
                failures.append(step.name)
            record(step, {"started": fingerprint}, f"FAIL  {step.name}\n{traceback.format_exc(limit=3)}")
        else:
            seconds = time.perf_counter() - start
            record(step, {"fingerprint": fingerprint, "seconds": round(seconds, 1),
                          "finished": time.strftime("%Y-%m-%d %H:%M:%S")}, f"done  {step.name} in {seconds:.0f} s")
        with lock:
            bar.update()

    for group in _groups(steps):
        bar.set_postfix_str(group[0].name if len(group) == 1 else f"{len(group)} steps, {jobs} at a time")
        if not group[0].concurrent:
            attempt(group[0], None)
            continue
        workers = min(jobs, len(group))
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(lambda step: attempt(step, max(1, cores // workers)), group))
    bar.close()
    metrics = {"experiment": experiment, **_collect_metrics(out, state, quick, steps)}
    write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "REPORT.md", render_report(metrics))
    print(f"wrote {out / 'metrics.json'} and {out / 'REPORT.md'}")
    if failures:
        print(f"failed steps: {', '.join(sorted(failures, key=[s.name for s in steps].index))}")
        return 1
    return 0


def _dataset_metrics(steps: list) -> dict | None:
    """The make-data step's dataset.json, reduced to the figures the report shows."""
    for step in steps:
        if step.name.startswith("make-data") and step.outputs:
            try:
                record = read_json(step.outputs[0], default=None)
            except ValueError:
                return None
            if not record:
                return None
            summary = record.get("summary", {})
            return {"folder": str(step.outputs[0].parent), "preset": record.get("preset"),
                    "seed": record.get("seed"), **summary}
    return None


def _collect_metrics(out: Path, state: dict, quick: bool, steps: list | None = None) -> dict:
    notebooks = {}
    for path in sorted((out / "metrics").glob("*.json")):  # each notebook saves {its stem: figures}
        notebooks.update(read_json(path, default={}) or {path.stem: {}})
    return {
        "dataset": _dataset_metrics(steps or []),
        "mode": "quick" if quick else "full",
        "environment": _environment(),
        "steps": state,
        "notebooks": notebooks,
        "bench_fusion": read_json(out / "bench_fusion.json", default=None),
        "bench_backprojection": read_json(out / "bench_backprojection.json", default=None),
        "enet": read_json(out / "models" / "enet_metrics.json", default=None),
        "sis": read_json(out / "sis" / "sis_metrics.json", default=None),
        "sis_tables": (out / "sis" / "sis_tables.md").read_text() if (out / "sis" / "sis_tables.md").exists() else None,
        "revealnet": read_json(out / "revealnet" / "revealnet_metrics.json", default=None),
        "revealnet_claims": read_json(out / "revealnet" / "revealnet_claims.json", default=None),
        "revealnet_tables": _read_text(out / "revealnet" / "revealnet_tables.md"),
        "csc": read_json(out / "csc" / "csc_metrics.json", default=None),
        "csc_tables": _read_text(out / "csc" / "csc_tables.md"),
        "finetune_tables": _finetune_tables(out),
        "bench_sparse": read_json(out / "bench_sparse.json", default=None),
        "bench_sis_step": read_json(out / "bench_sis_step.json", default=None),
        "trainings": _training_seconds(out / "models"),
        "chunk_coverage": read_json(out / "chunk_coverage.json", default=None),
    }


def _finetune_tables(out: Path) -> str | None:
    """The fine-tuning read-outs of ``out/finetune-*/`` (one per label budget and seed) merged into one set of
    tables; None without any."""
    from .train.finetune import finetune_tables, load_finetune_readouts

    rows, split = load_finetune_readouts(out)
    return finetune_tables(rows, split) if rows else None


def _training_seconds(models: Path) -> dict:
    """Seconds of each finished training in ``models`` (its ``<checkpoint>_train.json``), by checkpoint
    name: the share of each model in a training step, whose time in ``steps.json`` is the whole pool's.
    A 3D-SIS run's seconds include its mask-threshold choice on the validation scans."""
    seconds = {}
    for path in sorted(models.glob("*_train.json")):
        summary = read_json(path, default=None) or {}
        if "train_seconds" in summary:
            total = summary["train_seconds"] + summary.get("mask_threshold_seconds", 0.0)
            seconds[path.name.removesuffix("_train.json")] = round(total, 1)
    return seconds


def _read_text(path: Path) -> str | None:
    return path.read_text() if path.exists() else None


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, dict)):
        return f"`{json.dumps(value)}`"
    return str(value)


def _is_table(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(row, dict) for row in value)


def _flatten(values: dict, prefix: str = "") -> list[tuple[str, object]]:
    rows = []
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            rows += _flatten(value, f"{name}.")
        else:
            rows.append((name, value))
    return rows


def _markdown_table(rows: list[dict]) -> list[str]:
    columns = list(dict.fromkeys(k for row in rows for k in row))
    lines = ["| " + " | ".join(columns) + " |", "| " + " | ".join("---:" for _ in columns) + " |"]
    return lines + ["| " + " | ".join(_fmt(row.get(c, "")) for c in columns) + " |" for row in rows]


def render_report(metrics: dict) -> str:
    """``REPORT.md`` text from the metrics dict written by :func:`reproduce`."""
    env = metrics["environment"]
    lines = [
        "# priors3d: reproduced results"
        + ("" if metrics.get("experiment", "main") == "main" else f", experiment `{metrics['experiment']}`"),
        "",
        f"Mode: **{metrics['mode']}**. Machine: {env['platform']}, {env['cpu_count']} CPU cores, "
        f"Python {env['python']}, torch {env['torch']} ({env['torch_threads']} threads, {env['device']}).",
        "",
        "## Steps",
        "",
        "| step | seconds | finished |",
        "| --- | ---: | --- |",
    ]
    steps = sorted(((name, s) for name, s in metrics["steps"].items() if "finished" in s),
                   key=lambda item: item[1]["finished"])
    lines += [f"| {name} | {s['seconds']} | {s['finished']} |" for name, s in steps]
    trainings = metrics.get("trainings")
    if trainings:
        lines += ["", "## Trainings", "",
                  "Each run of the training steps (two at a time, one torch thread each), seconds of training "
                  "(3D-SIS: with the choice of its mask threshold on the validation scans):", "",
                  "| checkpoint | seconds |", "| --- | ---: |"]
        lines += [f"| {name} | {seconds:.0f} |" for name, seconds in sorted(trainings.items(), key=lambda t: -t[1])]
    data = metrics.get("dataset")
    if data and data.get("scans"):
        run = data.get("run") or {}
        splits = list(data["scans"])
        lines += [
            "",
            f"## Synthetic dataset (`python -m priors3d make-data --preset {data['preset']}`)",
            "",
            f"Folder `{data['folder']}`, seed {data['seed']}: {data['total_scans']} scans, {data['objects']} objects, "
            f"mean completeness {(data['mean_completeness'] or 0) * 100:.1f} % (visible / complete voxels per object), "
            f"{data['disk_bytes'] / 1e6:.1f} MB on disk."
            + (f" Last run: built {run['built']}, skipped {run['skipped']}, {run['wall_time_s']:.1f} s wall time"
               + (f", {run['seconds_per_scan']:.2f} s per built scan with {run['workers']} workers." if run.get("seconds_per_scan") else ".")
               if run else ""),
            "",
            "| class | " + " | ".join(splits) + " | total |",
            "| --- | " + " | ".join("---:" for _ in splits) + " | ---: |",
            "| scans | " + " | ".join(str(data["scans"][s]) for s in splits) + f" | {data['total_scans']} |",
        ]
        lines += [f"| {c} | " + " | ".join(str(data["objects_per_split"][s][c]) for s in splits) + f" | {n} |"
                  for c, n in data["objects_per_class"].items()]
    bench = metrics.get("bench_fusion")
    if bench:
        s = bench["settings"]
        lines += [
            "",
            "## TSDF fusion benchmark (`python -m priors3d bench fusion`)",
            "",
            f"Demo room, {s['frames']} frames of {s['image'][0]}x{s['image'][1]}, {s['voxel_size'] * 100:g} cm voxels, "
            f"grid {s['grid_shape']} ({s['grid_voxels']:,} voxels), best of {s['rounds']} alternating rounds.",
            "",
            "| integrator | frames/s |",
            "| --- | ---: |",
        ]
        lines += [f"| {name} | {fps:.1f} |" for name, fps in bench["fps"].items()]
        lines += [
            "",
            f"Ratio ours / Open3D UniformTSDFVolume (dense, {s['uniform_voxels']:,} voxels): **{bench['ratio_vs_open3d_uniform']:.2f}**; "
            f"ours / Open3D VoxelBlockGrid (sparse blocks near the surface): **{bench['ratio_vs_open3d_block']:.2f}**.",
        ]
        if bench.get("profile"):
            lines += ["", "Where priors3d's time goes (top operators, self CPU time):", "", "| operator | share | ms/frame |", "| --- | ---: | ---: |"]
            lines += [f"| {r['op']} | {r['share'] * 100:.1f} % | {r['ms_per_frame']:.2f} |" for r in bench["profile"]]
    enet = metrics.get("enet")
    if enet:
        lines += ["", "## 2D colour encoder (`python -m priors3d train enet`, Section 3.5.1)", "",
                  f"{enet.get('steps')} steps; validation mIoU **{100 * (enet.get('miou') or 0):.1f} %**, pixel accuracy "
                  f"{100 * (enet.get('pixel_accuracy') or 0):.1f} % over {enet.get('frames')} frames.", "",
                  "| class | IoU (%) |", "| --- | ---: |"]
        lines += [f"| {c} | {'-' if v is None else f'{100 * v:.1f}'} |" for c, v in (enet.get("iou") or {}).items()]
    if metrics.get("sis_tables"):
        lines += ["", "## 3D-SIS on the test scans (`python -m priors3d train sis`, `python -m priors3d eval sis`)", "",
                  metrics["sis_tables"]]
        timing = [(v, m["seconds_per_scan"]) for v, m in (metrics.get("sis") or {}).items() if v != "seeds"]
        if timing:
            lines += ["Forward pass on whole test scans (all frames), mean seconds per scan: "
                      + ", ".join(f"{v} {t:.2f} s" for v, t in timing) + "."]
    coverage = metrics.get("chunk_coverage")
    if coverage:
        views = list(coverage["all"])
        lines += ["", "## What a training chunk's frames see (`priors3d.data.prepare.chunk_view_coverage`)", "",
                  "Per object of a random training chunk, the share of its surface voxels seen by the chunk's "
                  "first k frames (mean), and the share of objects no frame sees:", "",
                  "| class | objects | " + " | ".join(f"seen, {k} | none, {k}" for k in views) + " |",
                  "| --- | ---: | " + " | ".join("---: | ---:" for _ in views) + " |"]
        lines += [f"| {name} | {by_k[views[0]]['objects']} | "
                  + " | ".join(f"{100 * by_k[k]['mean']:.0f} % | {100 * by_k[k]['none']:.0f} %" for k in views) + " |"
                  for name, by_k in sorted(coverage.items(), key=lambda item: item[0] == "all")]
    if metrics.get("revealnet_tables"):
        lines += ["", "## RevealNet on the test scans (`python -m priors3d train revealnet`, "
                      "`python -m priors3d eval revealnet`)", "", metrics["revealnet_tables"]]
        timing = [(v, m["seconds_per_scan"]) for v, m in (metrics.get("revealnet") or {}).items() if v != "seeds"]
        if timing:
            lines += ["Forward pass on whole test scans (all frames), mean seconds per scan: "
                      + ", ".join(f"{v} {t:.2f} s" for v, t in timing) + "."]
    if metrics.get("csc_tables"):
        lines += ["", "## Pre-training: PointContrast and Contrastive Scene Contexts (`python -m priors3d train csc`, "
                      "`python -m priors3d eval csc`)", "", metrics["csc_tables"]]
    if metrics.get("finetune_tables"):
        lines += ["", "## Fine-tuning with few labelled points (`python -m priors3d eval finetune`)", "",
                  metrics["finetune_tables"]]
    sp = metrics.get("bench_sparse")
    if sp:
        s, t = sp["settings"], sp["seconds"]
        line = (f"Submanifold 3^3 convolution, {s['voxels']:,} voxels x {s['channels']} channels, "
                f"{s['torch_threads']} thread(s): priors3d {1000 * t['priors3d_cached_map']:.1f} ms forward "
                f"({1000 * t['priors3d_with_map']:.1f} ms with its kernel map), "
                f"{1000 * t['priors3d_forward_backward']:.1f} ms forward and backward")
        if sp["ratios"]:
            line += (f"; spconv {s['spconv']} {1000 * t['spconv_cached_map']:.1f} ms "
                     f"({1000 * t['spconv_with_map']:.1f} ms with its map): priors3d runs at "
                     f"{sp['ratios']['cached_map']:.2f}x spconv's speed ({sp['ratios']['with_map']:.2f}x with maps); "
                     f"spconv backward: {sp['spconv_backward']}")
        lines += ["", "## Sparse convolution benchmark (`python -m priors3d bench sparse`)", "", line + "."]
    st = metrics.get("bench_sis_step")
    if st:
        s = st["settings"]
        lines += ["", "## Where a 3D-SIS training step's time goes (`python -m priors3d bench sis-step`)", "",
                  f"Mask stage, {s['batch']} chunks of {s['chunk_shape']} voxels, {s['views']} views, mean of "
                  f"{s['steps']} steps, {s['threads']} thread(s), seconds:", "",
                  "| mode | forward | 2D features | back-projection | backward + update | step |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]
        lines += [f"| {mode} | {m['forward']:.3f} | {m['2D features']:.3f} | {m['back-projection']:.3f} | "
                  f"{m['backward_update']:.3f} | {m['step']:.3f} |" for mode, m in sorted(st["modes"].items())]
        lines += ["", f"Colour / geo per step: {st['ratios']['colour_computed_over_geo']:.2f} with the 2D features "
                      f"computed, {st['ratios']['colour_cached_over_geo']:.2f} cached; a whole scan's colour volume "
                      f"{st['whole_scan_computed_over_cached']:.2f}x faster cached. Default layout / channels-last "
                      f"per step: geo {st['ratios']['geo_default_over_channels_last']:.2f}, colour "
                      f"{st['ratios']['colour_default_over_channels_last']:.2f}."]
    bp = metrics.get("bench_backprojection")
    if bp:
        s = bp["settings"]
        lines += ["", "## Back-projection benchmark (`python -m priors3d bench backprojection`)", "",
                  f"Scan {s['scan']}, grid {s['grid_shape']}, {s['views']} views: all views at once "
                  f"{bp['seconds']['all_views']:.3f} s, one view at a time {bp['seconds']['per_view']:.3f} s "
                  f"(ratio {bp['ratio_per_view_over_all_views']:.2f}); dissertation Table 4.8: "
                  f"{bp['dissertation_table_4_8']['color_projection_s']} s for {bp['dissertation_table_4_8']['images']} images."]
    for notebook, values in metrics["notebooks"].items():
        lines += ["", f"## Notebook {notebook}", ""]
        rows = _flatten(values)
        scalars = [(k, v) for k, v in rows if not _is_table(v)]
        if scalars:
            lines += ["| figure | value |", "| --- | ---: |"] + [f"| {k} | {_fmt(v)} |" for k, v in scalars]
        for key, value in rows:
            if _is_table(value):
                lines += ["", f"`{key}`:", ""] + _markdown_table(value)
        if not rows:
            lines.append("(no figures recorded)")
    return "\n".join(lines) + "\n"
