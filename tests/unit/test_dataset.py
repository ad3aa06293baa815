"""The dataset generator (priors3d.synth.dataset) and its command, ``python -m priors3d make-data``."""

from __future__ import annotations

import pytest

from priors3d import cli
from priors3d.classes import CLASSES
from priors3d.data.scan import is_valid_scan, load_scan, sidecar_path
from priors3d.io import read_json, sha256_file
from priors3d.data.datasets import SPLITS
from priors3d.synth.dataset import format_summary, generate_dataset, parse_counts, scan_seeds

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
