"""Notebook tooling for teaching: student copies with the exercise solutions removed.

In a lesson notebook, each exercise's reference solution sits between a line ``# BEGIN SOLUTION``
and a line ``# END SOLUTION`` in a code cell. The student copy replaces those lines, markers included,
by ``raise NotImplementedError("Exercise N")`` at the markers' indentation (N counts solutions
through the notebook from 1) and keeps every other cell, checks included, so a learner's check cell
passes once their answer is right. Outputs and execution counts are cleared.
"""

from __future__ import annotations

import re
from pathlib import Path

import nbformat

from .io import atomic_write_text

__all__ = ["BEGIN", "END", "strip_solutions", "student_notebook", "write_student_copies"]

BEGIN = "# BEGIN SOLUTION"
END = "# END SOLUTION"
_MARKER = re.compile(r"^(\s*)# (BEGIN|END) SOLUTION\s*$")


def strip_solutions(source: str, first_number: int, where: str = "cell") -> tuple[str, int]:
    """Replace each solution block of one cell's source by a stub.

    Returns the new source and the number of blocks replaced. Raises ValueError (naming ``where``)
    for an END without BEGIN, a nested BEGIN, or a BEGIN left open.
    """
    out, inside, count = [], None, 0
    for line in source.splitlines():
        match = _MARKER.match(line)
        if match and match.group(2) == "BEGIN":
            if inside is not None:
                raise ValueError(f"{where}: nested '{BEGIN}'")
            inside = match.group(1)
            out.append(f'{inside}raise NotImplementedError("Exercise {first_number + count}")')
            count += 1
        elif match:
            if inside is None:
                raise ValueError(f"{where}: '{END}' without '{BEGIN}'")
            inside = None
        elif inside is None:
            out.append(line)
    if inside is not None:
        raise ValueError(f"{where}: '{BEGIN}' is never closed")
    return "\n".join(out), count


def student_notebook(nb: nbformat.NotebookNode, name: str = "notebook") -> tuple[nbformat.NotebookNode, int]:
    """Student version of a notebook (a copy) and how many solutions it stubbed."""
    nb = nbformat.from_dict(nb)
    total = 0
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        cell.source, n = strip_solutions(cell.source, total + 1, where=f"{name} cell {i}")
        total += n
        cell.outputs, cell.execution_count = [], None
    return nb, total


def write_student_copies(notebook_dir, out_dir) -> dict[str, int]:
    """Write ``out_dir/NN_topic.ipynb`` for every notebook of ``notebook_dir``; returns
    {file name: number of exercises stubbed}. A lesson without exercises raises ValueError."""
    counts = {}
    for path in sorted(Path(notebook_dir).glob("[0-9][0-9]_*.ipynb")):
        nb, n = student_notebook(nbformat.read(path, as_version=4), name=path.name)
        if n == 0:
            raise ValueError(f"{path} has no '{BEGIN}' blocks: every lesson ends with exercises")
        atomic_write_text(Path(out_dir) / path.name, nbformat.writes(nb))
        counts[path.name] = n
    return counts
