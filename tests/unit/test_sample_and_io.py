"""The committed sample's provenance, atomic writes, and the resumable pipeline runner."""

import json
import shutil

import numpy as np
import pytest
import trimesh

from priors3d import reproduce as rep
from priors3d.data.sample import default_sample_dir, load_demo_frames, make_sample, verify_sample
from priors3d.eval import point_to_mesh_distance
from priors3d.fusion import TSDFVolume
from priors3d.io import atomic_write_bytes, read_json, save_npz, sha256_file
from priors3d.synth.demo import demo_grid, demo_room


def test_committed_sample_is_intact_and_regenerates_byte_for_byte(tmp_path):
    committed = default_sample_dir()
    assert verify_sample(committed) == []
    make_sample(tmp_path)
    manifest = json.loads((committed / "MANIFEST.json").read_text())
    for name, entry in manifest["files"].items():
        assert sha256_file(tmp_path / name) == entry["sha256"], f"{name} differs from what the generator makes"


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
    calls = []
    knob = {"value": 1}

    def fake_steps(out, quick):
        def make(name, value):
            target = out / f"{name}.txt"

            def run():
                calls.append(name)
                target.write_text(str(value))

            return rep.Step(name, [{"value": value}], [target], run)

        def failing():
            calls.append("boom")
            raise RuntimeError("step failed")

        return [make("a", 1), make("b", knob["value"]), rep.Step("boom", [], [out / "never"], failing)]

    monkeypatch.setattr(rep, "_steps", fake_steps)
    monkeypatch.setattr(rep, "_environment", lambda: {"platform": "test", "cpu_count": 2, "python": "3", "torch": "x", "torch_threads": 2, "device": "cpu"})
    assert rep.reproduce(tmp_path) == 1  # one step failed: reported, the others still ran
    assert calls == ["a", "b", "boom"]
    assert rep.reproduce(tmp_path) == 1
    assert calls == ["a", "b", "boom", "boom"]  # a and b skipped, the failed step retried
    knob["value"] = 2
    (tmp_path / "a.txt").unlink()
    rep.reproduce(tmp_path)
    assert calls[4:] == ["a", "b", "boom"]  # a's output vanished, b's inputs changed
    report = (tmp_path / "REPORT.md").read_text()
    assert "| a |" in report and "| boom |" not in report
    assert set(read_json(tmp_path / "metrics.json")["steps"]) == {"a", "b"}
