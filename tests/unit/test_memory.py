"""priors3d.memory: freed memory is kept for reuse, so repeated large allocations stop faulting in pages."""

import json
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from priors3d.cli import main

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"

# Allocate, touch and free a 40 MB buffer (above glibc's largest mmap threshold) 30 times after 10 to settle;
# count the page faults of the 30.
PROBE = """
import json, resource, sys, torch
from priors3d.memory import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):  # the heap settles over the first few buffers
    torch.ones(10 * 2**20)
before = faults()
for _ in range(30):
    torch.ones(10 * 2**20)
print(json.dumps({"kept": kept, "faults": faults() - before}))
"""


GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_kept_memory_serves_repeated_large_buffers_without_new_page_faults():
    runs = {mode: json.loads(subprocess.run([sys.executable, "-c", PROBE, mode], check=True, capture_output=True,
                                            text=True).stdout) for mode in ("default", "keep")}
    assert runs["keep"]["kept"] and not runs["default"]["kept"]
    pages = 30 * 40 * 2**20 // 4096  # every fresh buffer faults in each of its 4 KB pages
    assert runs["default"]["faults"] > pages // 2
    assert runs["keep"]["faults"] < pages // 20


def test_the_command_line_keeps_freed_memory(monkeypatch, tmp_path):
    from priors3d import cli

    calls = []
    monkeypatch.setattr(cli, "keep_freed_memory", lambda: calls.append(True))
    assert cli.main(["student", "--notebooks", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
    assert calls == [True]


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_bench_memory_times_both_modes_in_child_processes_with_the_same_losses(tmp_path, capsys):
    out = tmp_path / "memory.json"
    assert main(["bench", "memory", "--data-dir", str(SAMPLE), "--steps", "2", "--rounds", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert "ratio kept / default" in capsys.readouterr().out
    default, kept = result["runs"]["default"][0], result["runs"]["kept"][0]
    assert kept["kept"] and not default["kept"] and result["same_losses"]
    # both modes counted their timed steps' faults; which mode faults less over two steps of the sample's
    # small chunks is noise (kept 7.7k-11.3k against default 10.0k-11.1k a step in three runs), so the
    # mechanism is asserted on large buffers above, not here
    assert kept["faults_per_step"] > 0 and default["faults_per_step"] > 0
    assert result["kept_over_default"] == kept["step_s"] / default["step_s"]
    assert main(["bench", "memory", "--data-dir", str(SAMPLE), "--variant", "geo"]) == 2
    assert "variant='geo'; expected a colour variant" in capsys.readouterr().err
