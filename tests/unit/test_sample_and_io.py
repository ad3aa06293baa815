"""The committed sample's provenance, atomic writes, and the resumable pipeline runner."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from priors3d import reproduce as rep
from priors3d.data import datasets as datasets_mod
from priors3d.data.sample import SAMPLE_SCANS, default_sample_dir, load_demo_frames, sample_scan_paths, verify_sample
from priors3d.synth.sample import make_demo_frames
from priors3d.data.scan import load_scan
from priors3d.eval import point_to_mesh_distance
from priors3d.fusion import TSDFVolume
from priors3d.io import atomic_write_bytes, read_json, save_npz
from priors3d.synth.dataset import generate_dataset
from priors3d.synth.demo import demo_grid, demo_room


# The renderer and the trajectory use SIMD maths (open3d's ray caster, numpy's trigonometry), whose
# last bit can differ between CPU generations: a regenerated file equals the committed one up to that.
FLOAT_TOLERANCE = {"float64": 1e-12, "float32": 1e-5}
COLOUR_LEVELS = 1  # uint8 colour may round to the neighbouring level where shading differs by one ulp


def regeneration_problems(new_npz, committed_npz) -> list[str]:
    """Arrays of ``new_npz`` that differ from ``committed_npz`` beyond CPU rounding: integer labels and
    masks must be identical, floats agree within FLOAT_TOLERANCE, colour within COLOUR_LEVELS."""
    new, old = np.load(new_npz), np.load(committed_npz)
    problems = [f"keys {sorted(new.files)} != {sorted(old.files)}"] if sorted(new.files) != sorted(old.files) else []
    for key in sorted(set(new.files) & set(old.files)):
        a, b = new[key], old[key]
        if a.shape != b.shape or a.dtype != b.dtype:
            problems.append(f"{key}: {a.dtype}{a.shape} != {b.dtype}{b.shape}")
        elif a.dtype.name in FLOAT_TOLERANCE:
            if not np.allclose(a, b, rtol=0, atol=FLOAT_TOLERANCE[a.dtype.name], equal_nan=True):
                problems.append(f"{key}: differs by {np.nanmax(np.abs(a - b))}")
        elif key == "color":
            if np.abs(a.astype(int) - b.astype(int)).max() > COLOUR_LEVELS:
                problems.append(f"{key}: differs by more than {COLOUR_LEVELS} level")
        elif not np.array_equal(a, b):
            problems.append(f"{key}: {(a != b).sum()} entries differ")
    return problems


def test_committed_sample_is_intact_and_regenerates(tmp_path):
    """Regenerate the demo frames and ONE scan (the first train scan) and compare with the committed
    files: same arrays up to CPU rounding, same metadata apart from the archive's own hash and size."""
    committed = default_sample_dir()
    assert verify_sample(committed) == []
    manifest = json.loads((committed / "MANIFEST.json").read_text())
    scans = sample_scan_paths(committed)
    assert len(scans) == 3 and all(p.is_file() for p in scans)
    assert {"demo_frames.npz", "scans/train/train_0000.npz", "scans/train/train_0000.json",
            "scans/val/val_0000.npz", "scans/dataset.json"} <= set(manifest["files"])
    assert sum(e["bytes"] for e in manifest["files"].values()) < 10_000_000
    for scan in scans:
        assert load_scan(scan).validate().num_instances > 0

    make_demo_frames(tmp_path)
    generate_dataset(tmp_path / "scans", progress=False, workers=1, **{**SAMPLE_SCANS, "counts": (1, 0, 0)})
    for name in ("demo_frames.npz", "scans/train/train_0000.npz"):
        assert regeneration_problems(tmp_path / name, committed / name) == [], f"{name} differs from what the generator makes"
    archive_fields = {"npz_sha256", "npz_bytes"}
    new_meta, old_meta = (read_json(d / "scans/train/train_0000.json") for d in (tmp_path, committed))
    assert {k: v for k, v in new_meta.items() if k not in archive_fields} == \
        {k: v for k, v in old_meta.items() if k not in archive_fields}


def test_corrupt_sample_is_reported(tmp_path):
    shutil.copytree(default_sample_dir(), tmp_path / "s")
    path = tmp_path / "s" / "demo_frames.npz"
    data = bytearray(path.read_bytes())
    data[1000] ^= 0xFF
    path.write_bytes(bytes(data))
    assert "SHA-256" in verify_sample(tmp_path / "s")[0]
    path.write_bytes(bytes(data[:500]))
    assert "bytes" in verify_sample(tmp_path / "s")[0]
    with pytest.raises(ValueError, match="cannot be read"):
        load_demo_frames(tmp_path / "s")
    path.unlink()
    assert "missing" in verify_sample(tmp_path / "s")[0]


def test_sample_frames_fuse_onto_the_true_surface():
    frames = load_demo_frames()
    n, h, w = frames["depth"].shape
    assert frames["color"].shape == (n, h, w, 3) and frames["poses"].shape == (n, 4, 4)
    grid = demo_grid(0.08)
    vol = TSDFVolume(grid, color=True)
    for depth, color, pose in zip(frames["depth"], frames["color"], frames["poses"]):
        vol.integrate(depth, frames["K"], pose, color)
    mesh = vol.extract_mesh()
    truth = trimesh.util.concatenate([o.mesh for o in demo_room()])
    assert point_to_mesh_distance(mesh.sample(5000, seed=0), truth).mean() < 0.5 * grid.voxel_size


def test_save_npz_is_deterministic_and_atomic(tmp_path, monkeypatch):
    arrays = {"a": np.arange(10, dtype=np.int16), "b": np.eye(3)}
    save_npz(tmp_path / "x.npz", arrays)
    first = (tmp_path / "x.npz").read_bytes()
    save_npz(tmp_path / "x.npz", arrays)
    assert (tmp_path / "x.npz").read_bytes() == first
    with np.load(tmp_path / "x.npz") as data:
        np.testing.assert_array_equal(data["a"], arrays["a"])

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr("priors3d.io.os.replace", broken_replace)
    with pytest.raises(OSError):
        atomic_write_bytes(tmp_path / "x.npz", b"half")
    assert (tmp_path / "x.npz").read_bytes() == first  # the old file survives
    assert [p.name for p in tmp_path.iterdir()] == ["x.npz"]  # no temporary file left behind


def test_read_json_names_a_corrupt_file(tmp_path):
    (tmp_path / "m.json").write_text("{oops")
    with pytest.raises(ValueError, match="m.json"):
        read_json(tmp_path / "m.json")


def test_reproduce_skips_finished_steps_and_redoes_changed_ones(tmp_path, monkeypatch):
    calls, resumed = [], []
    knob = {"value": 1}

    def fake_steps(out, quick, data_dir=None, seeds=1, experiment="main"):
        def make(name, value):
            target = out / f"{name}.txt"

            def run(resume):
                calls.append(name)
                resumed.append(resume)
                target.write_text(str(value))

            return rep.Step(name, [{"value": value}], [target], run)

        def failing(resume):
            calls.append("boom")
            resumed.append(resume)
            raise RuntimeError("step failed")

        return [make("a", 1), make("b", knob["value"]), rep.Step("boom", [], [out / "never"], failing)]

    monkeypatch.setattr(rep, "_steps", fake_steps)
    monkeypatch.setattr(rep, "_environment", lambda: {"platform": "test", "cpu_count": 2, "python": "3", "torch": "x", "torch_threads": 2, "device": "cpu"})
    assert rep.reproduce(tmp_path) == 1  # one step failed: reported, the others still ran
    assert calls == ["a", "b", "boom"]
    assert rep.reproduce(tmp_path) == 1
    assert calls == ["a", "b", "boom", "boom"]  # a and b skipped, the failed step retried
    assert resumed == [False, False, False, True]  # the retry continues the same step's partial work
    knob["value"] = 2
    (tmp_path / "a.txt").unlink()
    rep.reproduce(tmp_path)
    assert calls[4:] == ["a", "b", "boom"]  # a's output vanished, b's inputs changed
    assert resumed[4:] == [False, False, True]  # a and b start afresh (their trainers would --force)
    report = (tmp_path / "REPORT.md").read_text()
    assert "| a |" in report and "| boom |" not in report
    steps = read_json(tmp_path / "metrics.json")["steps"]
    assert {name for name, s in steps.items() if "finished" in s} == {"a", "b"} and set(steps["boom"]) == {"started"}


def test_reproduce_runs_neighbouring_concurrent_steps_together(tmp_path, monkeypatch):
    import threading

    events, threads_given = [], {}
    barrier = threading.Barrier(2, timeout=5)  # broken (the step fails) unless two steps run at once

    def fake_steps(out, quick, data_dir=None, seeds=1, experiment="main"):
        def make(name, concurrent, meet=False, fail=False):
            def run(resume, threads=None):
                threads_given[name] = threads
                events.append(f"start {name}")
                if meet:
                    barrier.wait()
                if fail:
                    raise RuntimeError("cell error")
                (out / f"{name}.txt").write_text(name)
                events.append(f"end {name}")

            return rep.Step(name, [], [out / f"{name}.txt"], run, concurrent=concurrent)

        return [make("train", False), make("nb1", True, meet=True), make("nb2", True, meet=True),
                make("nb3", True, fail=True), make("bench", False)]

    monkeypatch.setattr(rep, "_steps", fake_steps)
    monkeypatch.setattr(rep.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(rep, "_environment", lambda: {"platform": "test", "cpu_count": 2, "python": "3", "torch": "x", "torch_threads": 2, "device": "cpu"})
    assert rep.reproduce(tmp_path) == 1  # nb3 failed; the rest finished
    assert events[0] == "start train" and events[-2:] == ["start bench", "end bench"]
    assert events.index("end train") < events.index("start nb1") and events.index("start nb2") < events.index("end nb1")
    assert threads_given == {"train": None, "nb1": 1, "nb2": 1, "nb3": 1, "bench": None}  # two cores, two at a time
    steps = read_json(tmp_path / "steps.json")
    assert {n for n, s in steps.items() if "finished" in s} == {"train", "nb1", "nb2", "bench"} and "nb3" in steps
    events.clear()
    barrier.reset()
    assert rep.reproduce(tmp_path, force=True, jobs=1) == 1  # one at a time: nb1 and nb2 cannot meet
    assert events[:3] == ["start train", "end train", "start nb1"] and "end nb1" not in events
    assert threads_given["nb2"] == 2
    with pytest.raises(ValueError, match="jobs=0"):
        rep.reproduce(tmp_path, jobs=0)


def test_a_notebook_step_runs_papermill_in_its_own_process_with_its_threads(tmp_path):
    import nbformat

    def notebook(name, body):
        cells = [nbformat.v4.new_code_cell("QUICK = True\nMETRICS_PATH = None"), nbformat.v4.new_code_cell(body)]
        cells[0].metadata["tags"] = ["parameters"]
        path = tmp_path / name
        nbformat.write(nbformat.v4.new_notebook(cells=cells, metadata={"language_info": {"name": "python"}}), path)
        return path

    good = notebook("01_good.ipynb", "import json, os\njson.dump({'good': {'threads': os.environ['OMP_NUM_THREADS'], "
                                     "'quick': QUICK}}, open(METRICS_PATH, 'w'))")
    step = rep._notebook_step(good, tmp_path / "out", quick=False, data_dir=tmp_path)
    assert step.concurrent and step.name == "notebook 01_good"
    step.run(False, threads=1)
    assert read_json(tmp_path / "out" / "metrics" / "01_good.json") == {"good": {"threads": "1", "quick": False}}
    assert (tmp_path / "out" / "notebooks" / "01_good.ipynb").exists()
    bad = rep._notebook_step(notebook("02_bad.ipynb", "raise ValueError('a broken cell')"), tmp_path / "out", False, tmp_path)
    with pytest.raises(RuntimeError, match="02_bad.ipynb failed") as failure:
        bad.run(False, threads=1)
    assert "a broken cell" in str(failure.value) and not (tmp_path / "out" / "notebooks" / "02_bad.ipynb").exists()


def test_reproduce_data_step_location_and_report(tmp_path, monkeypatch):
    monkeypatch.delenv("PRIORS3D_DATA_DIR", raising=False)
    assert datasets_mod.default_data_dir().parts[-3:] == ("priors3d", "datasets", "compact-seed0")
    assert datasets_mod.default_data_dir(quick=True).name == "tiny-seed0"
    monkeypatch.setenv("PRIORS3D_DATA_DIR", str(tmp_path / "env"))
    assert datasets_mod.default_data_dir() == tmp_path / "env"
    step = rep._steps(tmp_path, True, tmp_path / "option")[0]
    assert step.name == "make-data tiny" and step.outputs == [tmp_path / "option" / "dataset.json"]
    assert step.inputs[0]["seed"] == 0 and step.inputs[0]["config"]["voxel_size"] == 0.12
    record = {"preset": "tiny", "seed": 0, "summary": {
        "scans": {"train": 1, "val": 0, "test": 0}, "total_scans": 1, "objects": 2,
        "objects_per_class": {"chair": 2}, "objects_per_split": {"train": {"chair": 2}, "val": {"chair": 0}, "test": {"chair": 0}},
        "mean_completeness": 0.5, "disk_bytes": 2_000_000,
        "run": {"built": 1, "skipped": 0, "workers": 2, "wall_time_s": 3.0, "seconds_per_scan": 3.0}}}
    (tmp_path / "option").mkdir()
    (tmp_path / "option" / "dataset.json").write_text(json.dumps(record))
    metrics = {"mode": "quick", "environment": {"platform": "p", "cpu_count": 2, "python": "3", "torch": "x",
                                                 "torch_threads": 2, "device": "cpu"},
               "steps": {}, "notebooks": {}, "dataset": rep._dataset_metrics([step])}
    report = rep.render_report(metrics)
    assert "## Synthetic dataset" in report and "| chair | 2 | 0 | 0 | 2 |" in report and "50.0 %" in report
    assert "## Trainings" not in report
    models = tmp_path / "models"
    models.mkdir()
    (models / "sis_geo_train.json").write_text(json.dumps({"train_seconds": 680.3, "mask_threshold_seconds": 20.1,
                                                          "log": []}))
    (models / "revealnet_revealnet_train.json").write_text(json.dumps({"train_seconds": 1580.0}))
    (models / "enet_metrics.json").write_text(json.dumps({"seconds": {"train": 5}}))
    metrics["trainings"] = rep._training_seconds(models)
    assert metrics["trainings"] == {"sis_geo": 700.4, "revealnet_revealnet": 1580.0}
    report = rep.render_report(metrics)
    assert "| revealnet_revealnet | 1580 |\n| sis_geo | 700 |" in report


def test_tables_list_forward_times_by_scan_size():
    from priors3d.eval.detection import forward_time_table

    scans = [{"name": "big", "shape": [80, 80, 40], "frames": 40, "seconds": 3.0},
             {"name": "small", "shape": [40, 40, 40], "frames": 30, "seconds": 1.0}]
    sis = {"geo": {"seconds_per_scan": 1.5, "scans": [dict(s, seconds=s["seconds"] / 2) for s in scans]},
           "geo+5views": {"seconds_per_scan": 2.0, "scans": scans}}
    lines = forward_time_table(sis).splitlines()
    assert "| scan | grid (voxels) | voxels | frames | geo | geo+5views |" in lines and forward_time_table({}) == ""
    rows = [line for line in lines if line.startswith("| small") or line.startswith("| big")]
    assert rows == ["| small | 40 x 40 x 40 | 64,000 | 30 | 0.50 | 1.00 |", "| big | 80 x 80 x 40 | 256,000 | 40 | 1.50 | 3.00 |"]


def test_lesson_data_dir_falls_back_to_the_sample_with_a_note(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PRIORS3D_DATA_DIR", str(tmp_path / "missing"))
    sample = tmp_path / "sample"
    assert datasets_mod.lesson_data_dir(quick=True, sample_dir=sample) == sample
    assert capsys.readouterr().out == ""
    assert datasets_mod.lesson_data_dir(sample_dir=sample) == sample
    assert "holds no dataset yet" in capsys.readouterr().out
    (tmp_path / "missing").mkdir()
    (tmp_path / "missing" / datasets_mod.DATASET_FILE).write_text("{}")
    assert datasets_mod.lesson_data_dir(sample_dir=sample) == tmp_path / "missing"
    assert datasets_mod.lesson_data_dir("~/elsewhere", quick=True).name == "elsewhere"


def test_the_lookalike_experiment_trains_geo_and_five_views_on_its_own_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("PRIORS3D_DATA_DIR", str(tmp_path / "main-data"))  # the main job's dataset, not this one
    steps = rep._steps(tmp_path, False, seeds=2, experiment="lookalike")
    assert [s.name for s in steps] == ["make-data lookalike", "train enet", "train models", "train models seed 1",
                                       "eval sis", "chunk coverage"]
    data = steps[0]
    assert data.outputs == [datasets_mod.cache_data_dir("lookalike") / "dataset.json"]
    assert data.outputs[0].parts[-2] == "lookalike-seed0" and data.inputs[0]["config"]["lookalike"] is True
    assert data.inputs[0]["counts"] == datasets_mod.DATA_SETTINGS["full"][1]
    assert steps[3].inputs[0]["jobs"] == [["sis", "geo+5views", 1], ["sis", "geo", 1]]
    assert {p.name for p in steps[3].outputs} == {"sis_geo+5views_seed1.pt", "sis_geo_seed1.pt"}
    assert steps[4].inputs[0]["variants"] == ["geo", "geo+5views"] and steps[4].inputs[0]["seeds"] == 2
    assert rep._steps(tmp_path, False, tmp_path / "look", experiment="lookalike")[0].outputs == [
        tmp_path / "look" / "dataset.json"]
    with pytest.raises(ValueError, match="experiment='lookalikes'"):
        rep.reproduce(tmp_path / "out", experiment="lookalikes")
    assert not (tmp_path / "out").exists()
    coverage = {"all": {"1": {"mean": 0.17, "none": 0.66, "objects": 50}, "5": {"mean": 0.65, "none": 0.06, "objects": 50}},
                "chair": {"1": {"mean": 0.1, "none": 0.7, "objects": 20}, "5": {"mean": 0.53, "none": 0.06, "objects": 20}}}
    # (sorted keys, as read back from JSON: the report puts the total last)
    report = rep.render_report({"experiment": "lookalike", "mode": "full", "steps": {}, "notebooks": {},
                                "chunk_coverage": coverage, "environment": {
                                    "platform": "p", "cpu_count": 2, "python": "3", "torch": "x",
                                    "torch_threads": 2, "device": "cpu"}})
    assert report.startswith("# priors3d: reproduced results, experiment `lookalike`")
    assert "| chair | 20 | 10 % | 70 % | 53 % | 6 % |\n| all | 50 | 17 % | 66 % | 65 % | 6 % |" in report


def test_the_main_job_trains_every_model_of_a_seed_in_one_pool_longest_first(tmp_path, monkeypatch):
    from priors3d.train.completion import NETWORKS
    from priors3d.train.revealnet import VARIANTS

    steps = rep._model_steps(tmp_path, True, tmp_path / "data")
    assert [s.name for s in steps] == ["train enet", "train models", "eval sis", "eval revealnet", "eval csc"]
    outputs = {s.name: {p.name for p in s.outputs} for s in steps}
    assert outputs["train models"] == ({"csc_csc.pt", "csc_pointcontrast.pt"}
                                       | {f"revealnet_{v}.pt" for v in VARIANTS}
                                       | {"scene_completion.pt", "shape_completion.pt"}
                                       | {f"sis_{v}.pt" for v in ("geo", "geo+1view", "geo+3views", "geo+5views")})
    started = []  # the trainings the step starts, in order, with their arguments
    monkeypatch.setattr(rep, "_train_in_parallel", lambda jobs, models, what: started.extend(jobs))
    steps[1].run(False)
    names = [name for name, _, _ in started]
    minutes = [rep.TRAINING_MINUTES[tuple(name.split()[:2])] for name in names]
    assert minutes == sorted(minutes, reverse=True) and len(set(names)) == len(names)
    first = dict((name, args) for name, args, _ in started)["revealnet revealnet"]
    assert first[:5] == ["revealnet", "--variant", "revealnet", "--seed", "0"] and "--force" in first
    assert [args[:3] for _, args, _ in started][-2:] == [["completion", "--network", n] for n in NETWORKS]
    assert len(started) == len(rep.TRAINING_MINUTES) == len(VARIANTS) + len(NETWORKS) + 4 + 2
    assert outputs["eval revealnet"] == {"revealnet_metrics.json", "revealnet_claims.json", "revealnet_tables.md"}
    assert rep._result_parameters(tmp_path, tmp_path / "data")["REVEALNET_RESULTS_DIR"].endswith("revealnet")


def test_the_main_job_with_two_seeds_adds_one_training_step_and_keeps_the_first(tmp_path, monkeypatch):
    from priors3d.train.revealnet import VARIANTS

    one = {s.name: s for s in rep._model_steps(tmp_path, True, tmp_path / "data")}
    two = {s.name: s for s in rep._model_steps(tmp_path, True, tmp_path / "data", seeds=2)}
    assert set(two) - set(one) == {"train models seed 1"}
    library = "same source"  # asking for a second seed redoes no first-seed run
    assert rep._fingerprint(one["train models"], library) == rep._fingerprint(two["train models"], library)
    for name in ("eval sis", "eval revealnet", "eval csc"):  # while the tables are made again over both
        assert rep._fingerprint(one[name], library) != rep._fingerprint(two[name], library)
    assert {p.name for p in two["train models seed 1"].outputs} == (
        {f"sis_{v}_seed1.pt" for v in ("geo", "geo+1view", "geo+3views", "geo+5views")}
        | {f"revealnet_{v}_seed1.pt" for v in VARIANTS} | {"csc_csc_seed1.pt", "csc_pointcontrast_seed1.pt"})
    started = []
    monkeypatch.setattr(rep, "_train_in_parallel", lambda jobs, models, what: started.extend(jobs))
    two["train models seed 1"].run(True)
    assert all(name.endswith(" seed 1") for name, _, _ in started) and len(started) == len(rep.TRAINING_MINUTES) - 2
    assert all(args[3:5] == ["--seed", "1"] and "--resume" in args for _, args, _ in started)
    assert {log.name for _, _, log in started if "revealnet" in log.name} == {
        f"revealnet_{v}_seed1_train.log" for v in VARIANTS}
    with pytest.raises(ValueError, match="seeds=0"):
        rep._model_steps(tmp_path, True, tmp_path / "data", seeds=0)


def test_the_main_job_pre_trains_through_the_command_line_and_scores_the_features(tmp_path):
    from priors3d.io import read_json

    sample = Path(__file__).resolve().parents[2] / "data_small" / "scans"
    steps = {s.name: s for s in rep._model_steps(tmp_path, True, sample)}
    # two `python -m priors3d train csc` processes, as the training step starts them
    rep._train_jobs([("csc", v, 0) for v in rep.CSC_VARIANTS], sample, tmp_path / "models", "quick", False, "csc")
    score = steps["eval csc"]
    assert all((tmp_path / "models" / f"csc_{v}.pt").exists() for v in rep.CSC_VARIANTS)
    for variant in ("csc", "pointcontrast"):
        log = (tmp_path / "models" / f"csc_{variant}_train.log").read_text()
        assert f"pre-training {variant}: 6 steps" in log
    score.run(False)
    metrics = read_json(tmp_path / "csc" / "csc_metrics.json")
    assert set(metrics) == {"random init seed 0", "random init seed 1", "csc seed 0", "pointcontrast seed 0"}


def test_the_partitions_experiment_crosses_four_variants_with_three_match_counts(tmp_path, monkeypatch):
    monkeypatch.setenv("PRIORS3D_DATA_DIR", str(tmp_path / "main-data"))  # the main job's dataset
    steps = rep._steps(tmp_path, False, seeds=2, experiment="partitions")
    assert [s.name for s in steps] == ["make-data compact", "train csc", "train csc seed 1", "eval csc"]
    assert steps[0].outputs == [tmp_path / "main-data" / "dataset.json"]
    jobs = steps[2].inputs[0]["jobs"]
    assert len(jobs) == 12 and {tuple(j) for j in jobs} == {(v, n) for v in rep.PARTITION_VARIANTS
                                                              for n in rep.PARTITION_MATCHES}
    assert jobs[0] == ["csc", 2048] and jobs[-3:] == [["pointcontrast", n] for n in rep.PARTITION_MATCHES]
    assert steps[2].inputs[0]["steps"] == ["--steps", str(rep.PARTITION_STEPS)]
    names = {p.name for p in steps[2].outputs}
    assert "csc_csc_n2048_seed1.pt" in names and "csc_pointcontrast_seed1.pt" in names  # 1024 is the default
    assert {p.name for p in steps[1].outputs} == {n.replace("_seed1", "") for n in names}
    assert rep._steps(tmp_path, True, tmp_path / "d", experiment="partitions")[1].inputs[0]["steps"] == []

    started = []
    monkeypatch.setattr(rep, "_train_in_parallel", lambda jobs, models, what: started.extend(jobs))
    steps[2].run(resume=False)
    name, arguments, log = started[0]
    assert name == "csc csc n=2048 seed 1" and log.name == "csc_csc_n2048_seed1_train.log"
    assert arguments[:9] == ["csc", "--variant", "csc", "--num-matches", "2048", "--seed", "1", "--steps", "250"]
    assert "--force" in arguments and str(tmp_path / "main-data") in arguments


def test_the_dense_clouds_experiment_pre_trains_csc_and_pointcontrast_on_its_own_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("PRIORS3D_DATA_DIR", str(tmp_path / "main-data"))  # the main job's dataset, not this one
    steps = rep._steps(tmp_path, False, seeds=2, experiment="dense-clouds")
    assert [s.name for s in steps] == ["make-data dense-clouds", "train csc", "train csc seed 1", "eval csc"]
    assert steps[0].outputs == [datasets_mod.cache_data_dir("dense-clouds") / "dataset.json"]
    assert steps[0].inputs[0]["config"]["point_voxel_size"] == 0.02
    assert steps[2].inputs[0]["jobs"] == [["csc", 2048], ["csc-released", 2048], ["pointcontrast", 2048]]
    assert steps[2].inputs[0]["steps"] == []  # the main recipe's steps
    assert {p.name for p in steps[2].outputs} == {"csc_csc_n2048_seed1.pt", "csc_csc-released_n2048_seed1.pt",
                                                  "csc_pointcontrast_n2048_seed1.pt"}
    evaluated = {}
    monkeypatch.setattr("priors3d.train.csc.evaluate_pretraining", lambda *a, **k: evaluated.update(k))
    steps[3].run(resume=False)
    assert evaluated["variants"] == ("pointcontrast", "csc-released", "csc") and evaluated["num_matches"] == (2048,)
    assert evaluated["seeds"] == (0, 1)


def test_the_finetune_experiment_pre_trains_then_fine_tunes_each_seed_per_label_budget_and_for_instances(tmp_path,
                                                                                                         monkeypatch):
    monkeypatch.setenv("PRIORS3D_DATA_DIR", str(tmp_path / "main-data"))  # the main job's dataset
    steps = rep._steps(tmp_path, False, seeds=2, experiment="finetune")
    assert [s.name for s in steps] == ["make-data compact", "train csc", "train csc seed 1", "eval csc",
                                       "eval finetune", "eval finetune seed 1"]
    assert {p.name for p in steps[2].outputs} == {"csc_csc_seed1.pt", "csc_pointcontrast_seed1.pt"}
    assert {p.parent.name for p in steps[-1].outputs} == {f"finetune-{k}-seed1" for k in (*rep.FINETUNE_POINTS,
                                                                                           "instances")}
    # a third seed adds its own steps and leaves the fingerprints of the first two seeds' steps as they were
    more = {s.name: s for s in rep._steps(tmp_path, False, seeds=3, experiment="finetune")}
    assert "eval finetune seed 2" in more
    assert all(more[s.name].inputs == s.inputs for s in steps if s.name != "eval csc")

    started = []
    monkeypatch.setattr(rep, "_train_in_parallel", lambda jobs, models, what, command: started.append((command, jobs)))
    steps[-1].run(resume=False)
    (command, jobs), = started
    assert command == "eval"
    assert [name for name, _, _ in jobs] == ["fine-tune instances, seed 1"] + [
        f"fine-tune {k} points, seed 1" for k in rep.FINETUNE_POINTS]
    arguments = jobs[1][1]
    assert arguments[0] == "finetune" and "--force" in arguments
    seeds = arguments.index("--seeds")
    assert arguments[seeds + 1:seeds + 4] == ["1", "--random-seeds", "1"]
    assert arguments[arguments.index("--points") + 1] == "20" and arguments[arguments.index("--steps") + 1] == "1000"
    assert str(tmp_path / "main-data") in arguments and jobs[1][2] == tmp_path / "finetune-20-seed1" / "finetune.log"
    instances = jobs[0][1]
    assert instances[instances.index("--task") + 1] == "instance" and instances[instances.index("--points") + 1] == "0"
    assert instances[instances.index("--train-scans") + 1] == str(rep.FINETUNE_INSTANCE_SCANS)
    started.clear()
    steps[-1].run(resume=True)
    assert all("--force" not in arguments for _, arguments, _ in started[0][1])


def test_the_report_merges_the_fine_tuning_read_outs_of_every_budget(tmp_path):
    from priors3d.io import write_json

    row = {"method": "random init", "seed": 0, "labelled_points": 40, "miou": 0.25, "accuracy": 0.5}
    for points in (200, 20):
        write_json(tmp_path / f"finetune-{points}-seed0" / "finetune_metrics.json",
                   {"setting": {"split": "val"}, "rows": {f"random init seed 0, {points} points": {**row, "points": points}}})
    tables = rep._finetune_tables(tmp_path)
    assert tables.index("random init seed 0, 20 points") < tables.index("random init seed 0, 200 points")
    assert "| random init | 25.0 [1] | 25.0 [1] |" in tables
    assert rep._finetune_tables(tmp_path / "none") is None
