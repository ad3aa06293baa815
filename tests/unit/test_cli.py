"""The command line: benchmark, student copies, and argument errors."""

import json
import subprocess
import sys
from pathlib import Path

import nbformat

from priors3d.cli import main

REPO = Path(__file__).resolve().parents[2]


def test_bench_fusion_prints_fps_and_ratios(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "fusion", "--frames", "3", "--width", "64", "--height", "48", "--voxel-size", "0.2",
                 "--rounds", "1", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "ratio ours / Open3D UniformTSDFVolume" in printed and "ratio ours / Open3D VoxelBlockGrid" in printed
    result = json.loads(out.read_text())
    assert set(result["fps"]) == {"priors3d", "open3d_uniform", "open3d_block"}
    assert all(v > 0 for v in result["fps"].values())
    assert result["ratio_vs_open3d_block"] == result["fps"]["priors3d"] / result["fps"]["open3d_block"]


def test_student_command_writes_a_stubbed_copy_of_every_lesson(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "priors3d", "student", "--notebooks", str(REPO / "notebooks"), "--out", str(tmp_path)],
                          capture_output=True, text=True, check=True)
    lessons = sorted(p.name for p in (REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    assert sorted(p.name for p in tmp_path.glob("*.ipynb")) == lessons
    for name in lessons:
        text = "\n".join(c.source for c in nbformat.read(tmp_path / name, as_version=4).cells if c.cell_type == "code")
        assert "# BEGIN SOLUTION" not in text and 'raise NotImplementedError("Exercise 1")' in text
        assert name in proc.stdout


def test_bad_arguments_name_the_option(capsys):
    assert main(["bench", "fusion", "--frames", "0"]) == 2
    assert "--frames=0" in capsys.readouterr().err
    assert main(["bench", "fusion", "--voxel-size", "-1"]) == 2
    assert "--voxel-size" in capsys.readouterr().err


def test_student_command_keeps_answers_and_names_a_bad_folder(tmp_path, capsys):
    assert main(["student", "--notebooks", str(REPO / "notebooks"), "--out", str(tmp_path)]) == 0
    first = sorted(tmp_path.glob("*.ipynb"))[0]
    first.write_text(first.read_text() + " ")
    edited = first.read_text()
    capsys.readouterr()
    assert main(["student", "--notebooks", str(REPO / "notebooks"), "--out", str(tmp_path)]) == 0
    assert first.read_text() == edited and "--refresh" in capsys.readouterr().out
    assert main(["student", "--notebooks", str(REPO / "notebooks"), "--out", str(tmp_path), "--refresh", first.name]) == 0
    assert first.read_text() != edited and len(list((tmp_path / "backups").glob("*.ipynb"))) == 1
    assert main(["student", "--notebooks", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
    assert "nowhere" in capsys.readouterr().err
