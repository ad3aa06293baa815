"""Generate a whole synthetic dataset: many scans in train / val / test splits, in parallel, resumable.

``generate_dataset(out_dir, preset="compact", seed=0)`` (also ``python -m priors3d make-data``) builds
every scan of every split with :func:`~priors3d.synth.build.sample_scan_room` and
:func:`~priors3d.synth.build.build_scan` and saves it with :func:`~priors3d.data.scan.save_scan`:

    out_dir/
      train/train_0000.npz  train/train_0000.json   (scan + sidecar)
      ...
      val/val_0000.npz ...
      test/test_0000.npz ...
      dataset.json                                  (written last, atomically)

Seeds. Scan ``i`` of split ``s`` (``s`` = 0, 1, 2 for train, val, test) draws two seeds from
``numpy.random.SeedSequence([seed, s, i])``: one for the room layout, one for the capture (trajectory
and depth noise). A scan therefore depends only on ``(seed, split, i)`` and the preset -- not on the
counts of other splits, the number of workers or the order in which scans finish -- and the same
arguments give the same bytes on the same machine.

Parallelism. Scans are built by ``workers`` processes (:class:`concurrent.futures.ProcessPoolExecutor`
with the ``spawn`` start method, so no worker inherits a half-initialised torch / Open3D thread pool
from the parent). Each worker limits torch to one thread, so ``workers`` processes use ``workers``
cores without oversubscription. With ``workers=1``, or a single scan left to build, everything runs in
this process.

Resuming. A scan whose ``.npz`` and sidecar agree (:func:`~priors3d.data.scan.is_valid_scan`) is
skipped, so an interrupted run continues where it stopped, with the same bytes as an uninterrupted
one. A ``dataset.json`` or a valid scan made with another preset or seed raises
:class:`DatasetMismatchError` (a ValueError: choose another ``out_dir``, delete the folder, or pass
``overwrite=True``, ``--force`` on the command line) rather than being silently mixed in.
``overwrite=True`` rebuilds every scan regardless.

Other people's files. ``out_dir`` must be new, empty, or a folder of this generator: one that holds
our ``dataset.json`` (``"format": "priors3d.dataset"``), or, after an interrupted first run, nothing
but ``train/`` / ``val/`` / ``test/`` folders of our scan files (hidden entries, such as the temporary
files of atomic writes, are ignored). Anything else raises :class:`ForeignFolderError` (a ValueError
naming the folder and a few of its files), even with ``overwrite=True``: the generator would write
``dataset.json`` and ``train/train_0000.npz`` ... over files of the same names.

Interruption. Ctrl-C (KeyboardInterrupt) stops the run promptly: queued scans are cancelled, the
worker processes are terminated without finishing the scans they are building (the workers ignore
SIGINT themselves; the parent stops them), their temporary files are removed, and
:class:`GenerationInterrupted` (a KeyboardInterrupt) is raised with the number of scans that are done.
Every finished scan stays on disk, so running the same call again resumes. ``python -m priors3d
make-data`` turns it into one line with the command that resumes, and exit status 130. A scan that
fails in a worker stops the run in the same way and raises RuntimeError naming its file.

Summary (returned, and stored in ``dataset.json``): scans per split, objects per thing class (per
split and in total), mean completeness (the mean over objects of visible / complete voxels,
:attr:`~priors3d.data.scan.Scan.completeness`), bytes on disk, and -- in the ``run`` block -- how many
scans were built or skipped, the wall time and the seconds per built scan. The ``run`` block changes
from run to run; ``record_run=False`` leaves it out of ``dataset.json`` so that the file is
deterministic (as ``data_small/`` needs).
"""

from __future__ import annotations

import json
import multiprocessing
import re
import signal
import threading
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from numbers import Integral
from pathlib import Path

import numpy as np

from ..classes import CLASSES
from ..data.datasets import DATA_SETTINGS, DATASET_FILE, SPLITS, scan_name
from ..data.scan import SCAN_FORMAT, is_valid_scan, load_scan, save_scan, sidecar_path
from ..io import read_json, write_json
from .build import PRESETS

__all__ = ["DEFAULT_COUNTS", "scan_seeds", "parse_counts", "generate_dataset", "format_summary",
           "DatasetMismatchError", "ForeignFolderError", "GenerationInterrupted"]

#: Scans per split for each preset. Compact, lookalike and dense-clouds: the main job's
#: (:data:`~priors3d.data.datasets.DATA_SETTINGS`), about 1.1-1.5 s per scan and core, so its 240 scans take
#: roughly 3 minutes on two cores. Tiny: a few seconds, for tests and quick runs.
DEFAULT_COUNTS = {
    "compact": dict(DATA_SETTINGS["full"][1]),
    "lookalike": dict(DATA_SETTINGS["full"][1]),
    "dense-clouds": dict(DATA_SETTINGS["full"][1]),
    "tiny": {"train": 6, "val": 2, "test": 2},
}
THING_NAMES = [c.name for c in CLASSES if c.is_thing]


#: Room layouts tried per scan before giving up (see :func:`room_seed`).
MAX_ROOM_ATTEMPTS = 16

#: The ``format`` of the ``dataset.json`` this generator writes.
DATASET_FORMAT = "priors3d.dataset"
#: How the generator names a scan's two files inside its split folder.
_SCAN_FILE = re.compile(rf"(?P<split>{'|'.join(SPLITS)})_\d{{4,}}\.(?:npz|json)")
#: Files of an out_dir that are not ours, named in a ForeignFolderError.
_FOREIGN_SHOWN = 5


class DatasetMismatchError(ValueError):
    """``out_dir`` holds a dataset (or scans) made with another preset or seed than asked for."""


class ForeignFolderError(ValueError):
    """``out_dir`` is not empty and holds files that this generator did not write."""


class GenerationInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped :func:`generate_dataset`; every finished scan is kept and a second call resumes.

    Attributes:
        out_dir: the dataset folder (a Path).
        done: scans of the requested dataset that are complete on disk, or None when the run was
            interrupted while it was still checking the scans already there.
        total: scans requested.
    """

    def __init__(self, out_dir, done, total: int):
        self.out_dir, self.done, self.total = Path(out_dir), done, int(total)
        count = "some" if done is None else f"{done} of {total}"
        super().__init__(f"interrupted: {count} scans are done in {self.out_dir}; the same call resumes")


def scan_seeds(seed: int, split: str, index: int) -> tuple[int, int]:
    """(room seed, capture seed) of scan ``index`` of ``split``, from ``SeedSequence([seed, s, index])``."""
    state = np.random.SeedSequence([int(seed), SPLITS.index(split), int(index)]).generate_state(2)
    return int(state[0]), int(state[1])


def room_seed(first: int, attempt: int) -> int:
    """The room seed of try ``attempt``: ``first`` itself for try 0, then ``SeedSequence([first, attempt])``.

    :func:`~priors3d.synth.rooms.sample_room` gives up (``RoomSamplingError``) on the rare seed whose
    objects do not fit its room; the generator then draws the next seed of this fixed sequence, so
    the scan stays a deterministic function of ``(seed, split, index)``."""
    if attempt == 0:
        return int(first)
    return int(np.random.SeedSequence([int(first), int(attempt)]).generate_state(1)[0])


def parse_counts(counts, preset: str = "compact") -> dict:
    """Normalise ``counts`` to ``{"train": n, "val": n, "test": n}``.

    Accepts None (the preset's :data:`DEFAULT_COUNTS`), a dict with some of the split names, a
    sequence of three integers (train, val, test) or a string ``"train,val,test"`` (the CLI's form).
    Raises ValueError naming ``counts`` for anything else or a negative / non-integer count.
    """
    if counts is None:
        return dict(DEFAULT_COUNTS[preset])
    if isinstance(counts, str):
        parts = [p.strip() for p in counts.split(",")]
        try:
            counts = [int(p) for p in parts]
        except ValueError:
            raise ValueError(f"counts={counts!r} must be three integers 'train,val,test', e.g. '160,20,20'") from None
    if isinstance(counts, dict):
        unknown = set(counts) - set(SPLITS)
        if unknown:
            raise ValueError(f"counts has unknown split(s) {sorted(unknown)}; the splits are {list(SPLITS)}")
        result = {s: counts.get(s, 0) for s in SPLITS}
    elif isinstance(counts, (list, tuple)) and len(counts) == 3:
        result = dict(zip(SPLITS, counts))
    else:
        raise ValueError(f"counts={counts!r} must be None, a dict of {list(SPLITS)} or three integers (train, val, test)")
    for split, n in result.items():
        if isinstance(n, bool) or not isinstance(n, Integral) or n < 0:
            raise ValueError(f"counts[{split!r}]={n!r} must be a non-negative integer")
        result[split] = int(n)
    if sum(result.values()) == 0:
        raise ValueError(f"counts={counts!r} asks for no scans at all")
    return result


# ------------------------------------------------------------------------------------- workers


def _init_worker():
    # Ctrl-C in a terminal reaches every process of the group: the parent alone handles it (and
    # terminates the workers), so that no worker prints a KeyboardInterrupt traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import torch

    torch.set_num_threads(1)


def _scan_stats(scan) -> dict:
    return {
        "classes": [int(c) for c in scan.instance_classes],
        "completeness": [float(c) for c in scan.completeness],
    }


def _build_one(job: dict) -> dict:
    """Build and save one scan (runs in a worker); returns its statistics and build time."""
    from .build import build_scan, sample_scan_room
    from .rooms import RoomSamplingError

    start = time.perf_counter()
    config = PRESETS[job["preset"]]
    for attempt in range(MAX_ROOM_ATTEMPTS):
        try:
            spec = sample_scan_room(room_seed(job["room_seed"], attempt), config)
            break
        except RoomSamplingError:
            if attempt == MAX_ROOM_ATTEMPTS - 1:
                raise
    scan = build_scan(spec, config, job["scan_seed"], job["name"])
    save_scan(scan, job["path"])
    return {"name": job["name"], **_scan_stats(scan), "seconds": time.perf_counter() - start}


_REBUILD_HINT = ("use another out_dir (--out), delete the folder, or rebuild it with these settings: add --force "
                 "to the make-data command line (overwrite=True in Python)")


def _check_existing(path: Path, job: dict, config_dict: dict) -> None:
    """Raise DatasetMismatchError when a valid scan at ``path`` was made with another preset or seed."""
    meta = (read_json(sidecar_path(path)) or {}).get("meta", {})
    if meta.get("config") != config_dict or meta.get("seed") != job["scan_seed"]:
        raise DatasetMismatchError(f"{path} exists but was made with another preset or seed than "
                                   f"preset={job['preset']!r}, seed={job['dataset_seed']}; {_REBUILD_HINT}")


def _our_dataset_record(path: Path):
    """The parsed ``dataset.json`` at ``path`` when this generator wrote it, else None."""
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("format") == DATASET_FORMAT else None


def _is_our_scan_file(path: Path) -> bool:
    """True for a scan file of ours: a sidecar or an npz whose header says ``"format": "priors3d.scan"``."""
    try:
        if path.suffix == ".json":
            info = json.loads(path.read_text(encoding="utf-8"))
        else:
            with np.load(path, allow_pickle=False) as npz:  # reads the small header member only
                info = json.loads(npz["header"].tobytes().decode("utf-8"))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, UnicodeDecodeError):
        return False
    return isinstance(info, dict) and info.get("format") == SCAN_FORMAT


def _foreign_entries(out_dir: Path) -> list:
    """Entries of ``out_dir`` (relative paths) that this generator did not write; [] when the folder
    is missing, empty, holds our ``dataset.json``, or holds nothing but our split folders of scans."""
    if not out_dir.is_dir():
        return []
    record = out_dir / DATASET_FILE
    if record.exists() and _our_dataset_record(record) is not None:
        return []
    foreign = []
    for entry in sorted(out_dir.iterdir()):
        if entry.name.startswith("."):
            continue  # hidden: temporary files of atomic writes, a resume stamp, .DS_Store
        if entry.name not in SPLITS or not entry.is_dir():
            foreign.append(entry.name + ("/" if entry.is_dir() else ""))
            continue
        for inner in sorted(entry.iterdir()):
            if inner.name.startswith("."):
                continue
            match = _SCAN_FILE.fullmatch(inner.name)
            if not (match and match["split"] == entry.name and inner.is_file() and _is_our_scan_file(inner)):
                foreign.append(f"{entry.name}/{inner.name}" + ("/" if inner.is_dir() else ""))
    return foreign


def _check_folder(out_dir: Path, preset: str, config_dict: dict, seed: int, overwrite: bool) -> None:
    """Refuse a folder of someone else's files, and (unless ``overwrite``) a dataset of other settings."""
    foreign = _foreign_entries(out_dir)
    if foreign:
        shown = ", ".join(foreign[:_FOREIGN_SHOWN]) + (f" and {len(foreign) - _FOREIGN_SHOWN} more"
                                                       if len(foreign) > _FOREIGN_SHOWN else "")
        raise ForeignFolderError(
            f"out_dir={str(out_dir)!r} is not empty and holds no priors3d dataset (found {shown}); make-data "
            f"writes {DATASET_FILE} and {'/, '.join(SPLITS)}/ there and would overwrite files of the same names. "
            "Choose a new or empty folder for --out (out_dir), or move these files away "
            "(--force / overwrite=True does not apply: it rebuilds only a dataset that make-data made)")
    record = _our_dataset_record(out_dir / DATASET_FILE) if (out_dir / DATASET_FILE).exists() else None
    if record is not None and not overwrite and (record.get("config") != config_dict or record.get("seed") != seed):
        raise DatasetMismatchError(
            f"{out_dir / DATASET_FILE} describes a dataset made with another preset or seed "
            f"(preset={record.get('preset')!r}, seed={record.get('seed')!r}, or another version of that "
            f"preset) than preset={preset!r}, seed={seed}; {_REBUILD_HINT}")


def _temporary_files(job: dict) -> list:
    """Temporary files that an interrupted save of ``job``'s scan may have left (see priors3d.io)."""
    path = Path(job["path"])
    return [p for name in (path.name, sidecar_path(path).name) for p in path.parent.glob(f".{name}.*.tmp")]


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued scans and terminate the workers now, without waiting for their scans.

    The pool itself cancels what is queued (``shutdown(cancel_futures=True)``; cancelling futures by
    hand races with the pool's own clean-up in Python 3.11, which then prints an InvalidStateError);
    the workers are then terminated, which marks the scans they were building as failed.
    """
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=5)


def _spawn_without_sigint(submit):
    """Run ``submit()`` (which starts worker processes) with SIGINT ignored, so that the workers are
    born ignoring it (Python keeps an ignored SIGINT ignored), then restore the handler."""
    if threading.current_thread() is not threading.main_thread():
        return submit()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return submit()
    finally:  # None: a handler not set from Python; give back Python's usual one
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)


# ------------------------------------------------------------------------------------- generate


def generate_dataset(out_dir, preset: str = "compact", seed: int = 0, counts=None, workers: int = 2,
                     progress: bool = True, overwrite: bool = False, record_run: bool = True) -> dict:
    """Generate the train / val / test scans of ``preset`` into ``out_dir`` (see the module docstring).

    Args:
        out_dir: folder to write into (created if needed).
        preset: a key of :data:`~priors3d.synth.build.PRESETS` (``"compact"``, ``"tiny"`` or ``"lookalike"``).
        seed: non-negative integer; every scan's seeds derive from it (:func:`scan_seeds`).
        counts: scans per split, see :func:`parse_counts`; None = :data:`DEFAULT_COUNTS` of the preset.
        workers: processes that build scans in parallel (>= 1).
        progress: show a tqdm progress bar.
        overwrite: rebuild scans that already exist and are valid (default: skip them).
        record_run: store the ``run`` block (timings, built / skipped) in ``dataset.json``.
    Returns:
        the summary dict: ``{"scans": {split: n}, "total_scans", "objects_per_class": {class: n},
        "objects_per_split": {split: {class: n}}, "objects", "mean_completeness",
        "mean_completeness_per_split", "disk_bytes", "run": {"built", "skipped", "workers",
        "wall_time_s", "seconds_per_scan", "build_seconds_per_scan"}}``.
    Raises:
        ValueError naming the argument for an unknown preset, a bad seed, counts or workers;
        :class:`ForeignFolderError` (a ValueError) for a non-empty folder of someone else's files;
        :class:`DatasetMismatchError` (a ValueError) for a folder holding a dataset or scans made
        with other settings (unless ``overwrite``); :class:`GenerationInterrupted` (a
        KeyboardInterrupt) when Ctrl-C stops the run, after the workers were terminated.
    """
    from tqdm.auto import tqdm

    if not isinstance(preset, str) or preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not one of {sorted(PRESETS)}")
    if isinstance(seed, bool) or not isinstance(seed, Integral) or seed < 0:
        raise ValueError(f"seed={seed!r} must be a non-negative integer")
    if isinstance(workers, bool) or not isinstance(workers, Integral) or workers < 1:
        raise ValueError(f"workers={workers!r} must be a positive integer")
    counts = parse_counts(counts, preset)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"out_dir={str(out_dir)!r} exists and is not a folder")
    config_dict = PRESETS[preset].to_dict()
    _check_folder(out_dir, preset, config_dict, int(seed), overwrite)
    start = time.perf_counter()

    jobs = []
    for split in SPLITS:
        for i in range(counts[split]):
            room_seed, scan_seed = scan_seeds(seed, split, i)
            name = scan_name(split, i)
            jobs.append({"split": split, "name": name, "path": str(out_dir / split / f"{name}.npz"),
                         "preset": preset, "room_seed": room_seed, "scan_seed": scan_seed,
                         "dataset_seed": int(seed)})
    stats, todo = {}, []
    try:
        for job in jobs:
            path = Path(job["path"])
            if not overwrite and is_valid_scan(path):
                _check_existing(path, job, config_dict)
                stats[job["name"]] = _scan_stats(load_scan(path, verify=False))
            else:
                todo.append(job)
    except KeyboardInterrupt:
        raise GenerationInterrupted(out_dir, None, len(jobs)) from None
    for split in SPLITS:
        if counts[split]:
            (out_dir / split).mkdir(parents=True, exist_ok=True)

    build_seconds = []
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=f"make-data {preset}", unit="scan",
               disable=not progress)
    try:
        if len(todo) <= 1 or workers == 1:
            import torch

            threads = torch.get_num_threads()
            torch.set_num_threads(1)  # the same setting as in the workers
            try:
                for job in todo:
                    result = _build_one(job)
                    stats[result["name"]] = result
                    build_seconds.append(result["seconds"])
                    bar.update(1)
            finally:
                torch.set_num_threads(threads)
        else:
            context = multiprocessing.get_context("spawn")
            pool = ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=context,
                                       initializer=_init_worker)
            try:
                futures = _spawn_without_sigint(lambda: {pool.submit(_build_one, job): job for job in todo})
                for future in as_completed(futures):
                    try:
                        result = future.result()
                    except Exception as exc:
                        raise RuntimeError(f"building {futures[future]['path']} failed: {exc}") from exc
                    stats[result["name"]] = result
                    build_seconds.append(result["seconds"])
                    bar.update(1)
            except BaseException:  # Ctrl-C or a failed scan: stop now, keep what is finished
                _stop_pool(pool)
                for job in todo:  # a terminated worker may have been writing its scan
                    if job["name"] not in stats:
                        for tmp in _temporary_files(job):
                            tmp.unlink(missing_ok=True)
                raise
            pool.shutdown(wait=True)
    except KeyboardInterrupt:  # count the scans on disk: a worker may have finished one whose result never came back
        done = len(set(stats) | {job["name"] for job in jobs if is_valid_scan(Path(job["path"]))})
        raise GenerationInterrupted(out_dir, done, len(jobs)) from None
    finally:
        bar.close()
    wall = time.perf_counter() - start

    summary = _summarise(out_dir, jobs, stats)
    summary["run"] = {
        "built": len(todo), "skipped": len(jobs) - len(todo), "workers": int(workers),
        "wall_time_s": round(wall, 2),
        "seconds_per_scan": round(wall / len(todo), 3) if todo else None,
        "build_seconds_per_scan": round(float(np.mean(build_seconds)), 3) if build_seconds else None,
    }
    record = {
        "format": DATASET_FORMAT, "generator": "priors3d.synth.dataset", "preset": preset,
        "config": config_dict, "seed": int(seed), "counts": counts,
        "scans": {s: [j["name"] for j in jobs if j["split"] == s] for s in SPLITS},
        "summary": summary if record_run else {k: v for k, v in summary.items() if k != "run"},
    }
    write_json(out_dir / DATASET_FILE, record)
    return summary


def _summarise(out_dir: Path, jobs: list, stats: dict) -> dict:
    per_split = {s: {c: 0 for c in THING_NAMES} for s in SPLITS}
    completeness = {s: [] for s in SPLITS}
    names = {c.id: c.name for c in CLASSES}
    disk = 0
    for job in jobs:
        entry = stats[job["name"]]
        for cls in entry["classes"]:
            per_split[job["split"]][names[cls]] += 1
        completeness[job["split"]] += entry["completeness"]
        path = Path(job["path"])
        disk += path.stat().st_size + sidecar_path(path).stat().st_size
    total = {c: sum(per_split[s][c] for s in SPLITS) for c in THING_NAMES}
    every = [v for s in SPLITS for v in completeness[s]]
    return {
        "scans": {s: sum(j["split"] == s for j in jobs) for s in SPLITS},
        "total_scans": len(jobs),
        "objects_per_class": total,
        "objects_per_split": per_split,
        "objects": sum(total.values()),
        "mean_completeness": round(float(np.mean(every)), 4) if every else None,
        "mean_completeness_per_split": {s: round(float(np.mean(v)), 4) if v else None for s, v in completeness.items()},
        "disk_bytes": int(disk),
    }


def format_summary(summary: dict, out_dir=None) -> str:
    """The summary as a small plain-text table (what ``make-data`` prints)."""
    splits = [s for s in SPLITS]
    width = 12
    lines = []
    if out_dir is not None:
        lines.append(f"dataset in {out_dir}")
    lines.append(f"{'':<12}" + "".join(f"{s:>{width}}" for s in splits) + f"{'total':>{width}}")
    lines.append(f"{'scans':<12}" + "".join(f"{summary['scans'][s]:>{width}}" for s in splits)
                 + f"{summary['total_scans']:>{width}}")
    for cls in THING_NAMES:
        lines.append(f"{cls:<12}" + "".join(f"{summary['objects_per_split'][s][cls]:>{width}}" for s in splits)
                     + f"{summary['objects_per_class'][cls]:>{width}}")
    lines.append(f"{'objects':<12}" + "".join(f"{sum(summary['objects_per_split'][s].values()):>{width}}" for s in splits)
                 + f"{summary['objects']:>{width}}")

    def pct(v):
        return "-" if v is None else f"{v * 100:.1f} %"

    lines.append(f"{'complete.':<12}" + "".join(f"{pct(summary['mean_completeness_per_split'][s]):>{width}}" for s in splits)
                 + f"{pct(summary['mean_completeness']):>{width}}")
    lines.append(f"disk: {summary['disk_bytes'] / 1e6:.1f} MB")
    run = summary.get("run")
    if run:
        per = "-" if run["seconds_per_scan"] is None else f"{run['seconds_per_scan']:.2f} s"
        core = "-" if run["build_seconds_per_scan"] is None else f"{run['build_seconds_per_scan']:.2f} s"
        lines.append(f"built {run['built']}, skipped {run['skipped']} (already valid); wall time "
                     f"{run['wall_time_s']:.1f} s with {run['workers']} worker(s); {per} per built scan "
                     f"(wall), {core} per scan per worker")
    return "\n".join(lines)
