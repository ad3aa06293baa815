"""The dataset generator (priors3d.synth.dataset) and its command, ``python -m priors3d make-data``."""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time

import pytest

from priors3d import cli
from priors3d.classes import CLASSES
from priors3d.data.scan import is_valid_scan, load_scan, sidecar_path
from priors3d.io import read_json, sha256_file
from priors3d.data.datasets import SPLITS
from priors3d.synth import dataset as dataset_mod
from priors3d.synth.dataset import (DatasetMismatchError, ForeignFolderError, GenerationInterrupted, format_summary,
                                    generate_dataset, parse_counts, scan_seeds)

COUNTS = (2, 1, 1)
NAMES = {"train": ["train_0000", "train_0001"], "val": ["val_0000"], "test": ["test_0000"]}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny dataset made once with two workers: (folder, summary of the first call)."""
    out = tmp_path_factory.mktemp("tiny")
    return out, generate_dataset(out, preset="tiny", seed=0, counts=COUNTS, workers=2, progress=False)


def _paths(out):
    return [out / split / f"{name}.npz" for split in SPLITS for name in NAMES[split]]


def test_every_scan_is_written_valid_and_named_by_split(tiny):
    out, summary = tiny
    assert summary["scans"] == {"train": 2, "val": 1, "test": 1} and summary["total_scans"] == 4
    assert summary["run"]["built"] == 4 and summary["run"]["skipped"] == 0
    for path in _paths(out):
        assert is_valid_scan(path), path
        scan = load_scan(path).validate()
        assert scan.name == path.stem and scan.num_instances > 0
    record = read_json(out / "dataset.json")
    assert record["preset"] == "tiny" and record["seed"] == 0
    assert record["counts"] == {"train": 2, "val": 1, "test": 1}
    assert record["scans"] == NAMES and record["summary"]["objects"] == summary["objects"]


def test_summary_counts_objects_and_completeness_of_the_scans(tiny):
    out, summary = tiny
    scans = {split: [load_scan(out / split / f"{n}.npz") for n in NAMES[split]] for split in SPLITS}
    for c in CLASSES:
        if c.is_thing:
            per_split = {s: sum(int((sc.instance_classes == c.id).sum()) for sc in scans[s]) for s in SPLITS}
            assert summary["objects_per_split"] == summary["objects_per_split"]
            assert {s: summary["objects_per_split"][s][c.name] for s in SPLITS} == per_split
            assert summary["objects_per_class"][c.name] == sum(per_split.values())
    values = [float(v) for s in SPLITS for sc in scans[s] for v in sc.completeness]
    assert summary["objects"] == len(values)
    assert summary["mean_completeness"] == pytest.approx(sum(values) / len(values), abs=1e-4)
    assert 0 < summary["mean_completeness"] < 1
    disk = sum(p.stat().st_size + sidecar_path(p).stat().st_size for p in _paths(out))
    assert summary["disk_bytes"] == disk
    text = format_summary(summary)
    assert "chair" in text and "disk" in text


def test_resume_skips_valid_scans_and_rebuilds_exactly_a_broken_one(tiny):
    out, first = tiny
    before = {p: sha256_file(p) for p in _paths(out)}
    again = generate_dataset(out, preset="tiny", seed=0, counts=COUNTS, workers=2, progress=False)
    assert again["run"]["built"] == 0 and again["run"]["skipped"] == 4
    assert {k: v for k, v in again.items() if k != "run"} == {k: v for k, v in first.items() if k != "run"}

    broken = out / "val" / "val_0000.npz"
    mtimes = {p: p.stat().st_mtime_ns for p in _paths(out) if p != broken}
    sidecar_path(broken).unlink()
    assert not is_valid_scan(broken)
    third = generate_dataset(out, preset="tiny", seed=0, counts=COUNTS, workers=2, progress=False)
    assert third["run"]["built"] == 1 and third["run"]["skipped"] == 3
    assert is_valid_scan(broken)
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes  # the others were not rewritten
    assert {p: sha256_file(p) for p in _paths(out)} == before  # same seed, same bytes


def test_same_seed_same_bytes_other_seed_other_scans(tiny, tmp_path):
    out, _ = tiny
    generate_dataset(tmp_path / "a", preset="tiny", seed=0, counts=(1, 0, 1), workers=1, progress=False)
    for rel in ("train/train_0000.npz", "test/test_0000.npz"):
        assert sha256_file(tmp_path / "a" / rel) == sha256_file(out / rel), rel  # counts and workers don't matter
    assert not (tmp_path / "a" / "val").exists()
    assert scan_seeds(0, "train", 0) != scan_seeds(1, "train", 0) != scan_seeds(0, "val", 0)
    with pytest.raises(ValueError, match="another preset or seed"):
        generate_dataset(tmp_path / "a", preset="tiny", seed=1, counts=(1, 0, 0), workers=1, progress=False)


@pytest.mark.parametrize("kwargs, word", [
    ({"preset": "huge"}, "preset"),
    ({"seed": -1}, "seed"),
    ({"seed": 1.5}, "seed"),
    ({"workers": 0}, "workers"),
    ({"counts": (1, -1, 0)}, "counts"),
    ({"counts": (1, 2)}, "counts"),
    ({"counts": {"training": 3}}, "counts"),
    ({"counts": (0, 0, 0)}, "counts"),
    ({"counts": "1,x,2"}, "counts"),
])
def test_bad_arguments_raise_errors_naming_them(tmp_path, kwargs, word):
    args = {"preset": "tiny", "seed": 0, "counts": (1, 0, 0), "workers": 1, "progress": False, **kwargs}
    with pytest.raises(ValueError, match=word):
        generate_dataset(tmp_path / "d", **args)
    assert not (tmp_path / "d").exists()


def test_parse_counts_forms():
    assert parse_counts("3, 1,0") == {"train": 3, "val": 1, "test": 0}
    assert parse_counts({"val": 2}) == {"train": 0, "val": 2, "test": 0}
    assert parse_counts(None, "tiny") == {"train": 6, "val": 2, "test": 2}


def test_cli_make_data_prints_the_summary(tiny, capsys):
    out, _ = tiny
    assert cli.main(["make-data", "--preset", "tiny", "--out", str(out), "--seed", "0",
                     "--counts", "2,1,1", "--workers", "2", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "scans" in printed and "bookshelf" in printed and "skipped 4" in printed
    assert cli.main(["make-data", "--preset", "tiny", "--out", str(out), "--counts", "1,2"]) == 2
    assert "counts" in capsys.readouterr().err


# --- other people's folders, other settings -----------------------------------------------------------
def _user_folder(root):
    """A folder of someone else's files whose names collide with the generator's."""
    files = {"dataset.json": b'{"mine": true}\n', "notes.txt": b"my notes\n",
             "train/train_0000.npz": b"my own archive", "train/train_0000.json": b'{"labels": [1, 2]}'}
    for name, content in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(content)
    return files


@pytest.mark.parametrize("keep", [None, ("train/train_0000.npz", "train/train_0000.json"), ("notes.txt",)])
def test_a_foreign_non_empty_folder_is_refused_and_left_as_it_was(tmp_path, capsys, keep):
    out = tmp_path / "mine"
    files = _user_folder(out)
    if keep is not None:  # a folder with only some of these files is just as foreign
        for name in set(files) - set(keep):
            (out / name).unlink()
        files = {k: v for k, v in files.items() if k in keep}
    before = sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
    for overwrite in (False, True):  # --force does not apply to other people's files
        with pytest.raises(ForeignFolderError, match=r"mine.*not empty.*new or empty folder"):
            generate_dataset(out, preset="tiny", seed=0, counts=(1, 1, 0), workers=1, progress=False,
                             overwrite=overwrite)
    assert cli.main(["make-data", "--preset", "tiny", "--out", str(out), "--counts", "1,0,0", "--workers", "1",
                     "--no-progress", "--force"]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "new or empty folder for --out" in err and sorted(files)[0] in err
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == before  # nothing made, nothing lost
    assert {name: (out / name).read_bytes() for name in files} == files


def test_hidden_files_and_an_interrupted_first_run_are_not_foreign(tiny, tmp_path):
    src, _ = tiny
    out = tmp_path / "d"
    (out / "train").mkdir(parents=True)
    (out / ".source_digest").write_text("abc\n")  # hidden entries (stamps, temporary files) are ignored
    for name in ("train_0000.npz", "train_0000.json"):  # a scan of ours, no dataset.json yet
        (out / "train" / name).write_bytes((src / "train" / name).read_bytes())
    summary = generate_dataset(out, preset="tiny", seed=0, counts=(2, 0, 0), workers=1, progress=False)
    assert summary["run"]["skipped"] == 1 and summary["run"]["built"] == 1
    assert sha256_file(out / "train" / "train_0001.npz") == sha256_file(src / "train" / "train_0001.npz")


def test_a_dataset_of_another_seed_names_the_force_option_which_rebuilds_it(tmp_path, capsys):
    out = tmp_path / "d"
    args = ["make-data", "--preset", "tiny", "--out", str(out), "--workers", "1", "--no-progress"]
    assert cli.main(args + ["--counts", "1,0,0"]) == 0
    capsys.readouterr()
    # Another seed, and counts with no scan in common: dataset.json alone tells the settings apart.
    for counts in ("1,0,0", "0,0,1"):
        assert cli.main(args + ["--counts", counts, "--seed", "1"]) == 2
        err = capsys.readouterr().err
        assert "another preset or seed" in err and "--force" in err and "overwrite=True" in err
        assert f"-m priors3d make-data --preset tiny --out {out} --seed 1 --workers 1 --counts {counts} " \
               "--no-progress --force" in err
    assert not (out / "test").exists() and read_json(out / "dataset.json")["seed"] == 0
    with pytest.raises(DatasetMismatchError, match="overwrite=True"):
        generate_dataset(out, preset="tiny", seed=1, counts=(0, 0, 1), workers=1, progress=False)
    assert cli.main(args + ["--counts", "1,0,0", "--seed", "1", "--force"]) == 0
    assert read_json(out / "dataset.json")["seed"] == 1
    assert load_scan(out / "train" / "train_0000.npz").meta["seed"] == scan_seeds(1, "train", 0)[1]


# --- Ctrl-C ----------------------------------------------------------------------------------------
def test_ctrl_c_stops_promptly_keeps_finished_scans_and_prints_the_resume_command(tiny, tmp_path, capsys):
    src, _ = tiny
    out = tmp_path / "d"
    total = 4
    command = [sys.executable, "-m", "priors3d", "make-data", "--preset", "tiny", "--out", str(out),
               "--counts", f"{total},0,0", "--workers", "2", "--no-progress"]
    # A session of its own: Ctrl-C in a terminal signals the whole process group, workers included. The
    # child gets the default SIGINT disposition: a shell's background job (`make test &`) ignores SIGINT,
    # and a Python started with SIGINT ignored keeps ignoring it, as a terminal user never sees.
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, cwd=tmp_path,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not list((out / "train").glob("train_*.json")):  # the sidecar: one scan is complete
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no scan appeared"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        sent = time.monotonic()
        stdout, stderr = proc.communicate(timeout=30)
        stopped = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, (stdout, stderr)
    assert stopped < 10, stopped  # no queued scan was built
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    done = [p for p in sorted((out / "train").glob("train_*.npz")) if is_valid_scan(p)]
    assert 1 <= len(done) < total
    assert not list((out / "train").glob(".*.tmp"))  # no temporary files of the terminated workers
    lines = [line for line in stderr.splitlines() if line.startswith("interrupted")]
    assert len(lines) == 1 and f"{len(done)} of {total} scans are done" in lines[0], stderr
    resume = shlex.split(lines[0].split("resume with: ", 1)[1])
    assert resume[:4] == [sys.executable, "-m", "priors3d", "make-data"]
    parse = cli.build_parser().parse_args
    assert vars(parse(resume[3:])) == vars(parse(command[3:]))  # the same settings, seed included
    # The printed command resumes (run here in-process, from the folder the first one ran in).
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert cli.main(resume[3:]) == 0
    finally:
        os.chdir(cwd)
    assert f"skipped {len(done)}" in capsys.readouterr().out
    assert all(is_valid_scan(out / "train" / f"train_{i:04d}.npz") for i in range(total))
    for name in NAMES["train"]:  # as if never interrupted: the bytes of an uninterrupted run
        assert sha256_file(out / "train" / f"{name}.npz") == sha256_file(src / "train" / f"{name}.npz")


def test_ctrl_c_in_process_raises_generation_interrupted_and_the_cli_exits_130(tmp_path, monkeypatch, capsys):
    def build(job):  # the first scan "finishes", Ctrl-C arrives during the second
        if job["name"] != "train_0000":
            raise KeyboardInterrupt
        return {"name": job["name"], "classes": [], "completeness": [], "seconds": 0.0}

    monkeypatch.setattr(dataset_mod, "_build_one", build)
    with pytest.raises(GenerationInterrupted) as err:
        generate_dataset(tmp_path / "d", preset="tiny", counts=(3, 0, 0), workers=1, progress=False)
    assert isinstance(err.value, KeyboardInterrupt) and (err.value.done, err.value.total) == (1, 3)
    assert not (tmp_path / "d" / "dataset.json").exists()
    assert cli.main(["make-data", "--preset", "tiny", "--out", str(tmp_path / "d"), "--counts", "3,0,0",
                     "--workers", "1"]) == 130
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.startswith("interrupted")]
    assert len(lines) == 1 and "1 of 3 scans are done" in lines[0] and "Traceback" not in captured.err
    assert lines[0].endswith(f"-m priors3d make-data --preset tiny --out {tmp_path / 'd'} --seed 0 --workers 1 "
                             "--counts 3,0,0")
