"""Every lesson notebook is a test: its structure follows the conventions, it executes top to
bottom in QUICK mode through papermill (its own asserts check what it teaches), its outputs are
free of warnings, and its student copy stubs each exercise solution."""

import json
import os
import re
import subprocess
import tempfile
from pathlib import Path

import nbformat
import papermill
import pytest

from priors3d.teaching import BEGIN, END, student_notebook

NOTEBOOK_DIR = Path(__file__).resolve().parents[2] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))
IDS = [p.stem for p in NOTEBOOKS]
# A QUICK cell takes seconds; one that runs for minutes is stalled (e.g. on a widget message no front
# end answers), and failing it names the cell instead of letting CI run into its own time limit.
CELL_TIMEOUT_S = 300


def test_the_lessons_exist():
    assert [p.stem[:2] for p in NOTEBOOKS][:3] == ["00", "01", "02"]


def staged_notebook(path):
    """The notebook as git's index holds it (what gets committed); the working copy when the file is
    not tracked. A learner's JupyterLab autosaves outputs into the working copy, which is fine."""
    repo = path.parents[1]
    proc = subprocess.run(["git", "show", f":{path.relative_to(repo).as_posix()}"], cwd=repo, capture_output=True, text=True)
    return nbformat.reads(proc.stdout, as_version=4) if proc.returncode == 0 else nbformat.read(path, as_version=4)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_committed_without_outputs(path):
    code = [c for c in staged_notebook(path).cells if c.cell_type == "code"]
    assert all(not c.outputs and c.execution_count is None for c in code), "commit notebooks without outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_structure(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    raw = json.loads(path.read_text())  # nbformat.read fills in missing ids, so look at the file itself
    assert all("id" in c for c in raw["cells"]), "every cell has an id (nbformat 4.5)"
    assert nb.metadata["kernelspec"]["name"] == "priors3d"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert nb.cells[0].cell_type == "markdown" and nb.cells[0].source.startswith(f"# {path.stem[:2]}")
    params = [c for c in code if "parameters" in c.metadata.get("tags", [])]
    assert len(params) == 1, "exactly one cell tagged 'parameters'"
    assert 'os.environ.get("PRIORS3D_QUICK"' in params[0].source and "METRICS_PATH" in params[0].source
    text = "\n".join(c.source for c in nb.cells)
    assert "## Summary" in text and "## Exercises" in text
    assert sum(c.source.count(BEGIN) for c in code) >= 2, "at least two exercises"
    assert sum(len(re.findall(r"^\s*assert\b|assert_allclose|assert_array", c.source, re.M)) for c in code) >= 3
    assert "tqdm.notebook" not in text, "use tqdm.auto"


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_executes_in_quick_mode(path, tmp_path):
    out = tmp_path / path.name
    metrics = tmp_path / "metrics.json"
    temp_before = set(os.listdir(tempfile.gettempdir()))
    papermill.execute_notebook(
        str(path), str(out), kernel_name="priors3d", cwd=str(NOTEBOOK_DIR), progress_bar=False,
        parameters={"QUICK": True, "METRICS_PATH": str(metrics)}, execution_timeout=CELL_TIMEOUT_S,
    )
    executed = nbformat.read(out, as_version=4)
    for i, cell in enumerate(executed.cells):
        for output in cell.get("outputs", []):
            text = output.get("text", "") if output.get("output_type") == "stream" else ""
            assert "Warning" not in text, f"cell {i} printed a warning:\n{text[:500]}"
            assert output.get("output_type") != "error"
    assert metrics.exists(), "the notebook records its measured figures when METRICS_PATH is set"
    left = sorted(n for n in set(os.listdir(tempfile.gettempdir())) - temp_before if n.startswith("priors3d"))
    assert not left, f"the notebook left {left} in the temporary directory"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_student_copy_stubs_each_solution(path):
    nb = nbformat.read(path, as_version=4)
    student, count = student_notebook(nb, name=path.name)
    assert count == sum(c.source.count(BEGIN) for c in nb.cells if c.cell_type == "code") >= 2
    assert len(student.cells) == len(nb.cells)
    number = 0
    for original, copy in zip(nb.cells, student.cells):
        if original.cell_type != "code" or BEGIN not in original.source:
            assert copy.source == original.source
            continue
        # Outside the markers nothing changes; each block becomes one stub at the marker's indentation.
        expected, inside = [], False
        for line in original.source.splitlines():
            if line.strip() == BEGIN:
                number += 1
                indent = line[: len(line) - len(line.lstrip())]
                expected.append(f'{indent}raise NotImplementedError("Exercise {number}")')
                inside = True
            elif line.strip() == END:
                inside = False
            elif not inside:
                expected.append(line)
        assert copy.source.splitlines() == expected
        compile(copy.source.replace("%", "#"), "<student cell>", "exec")  # still valid Python
