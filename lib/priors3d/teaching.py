"""Notebook tooling for teaching: student copies with the exercise solutions removed, and the lesson map.

In a lesson notebook, each exercise's reference solution sits between a line ``# BEGIN SOLUTION``
and a line ``# END SOLUTION`` in a code cell. The student copy replaces those lines, markers included,
by ``raise NotImplementedError("Exercise N")`` at the markers' indentation (N counts solutions
through the notebook from 1) and keeps every other cell, checks included, so a learner's check cell
passes once their answer is right. Outputs and execution counts are cleared.

:func:`lesson_map` reads the lessons themselves (title and first paragraph of each notebook's first
cell) and tells which of them need the main job's outputs (``make reproduce``) for their full results.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import nbformat

from .io import atomic_write_text

__all__ = ["BEGIN", "END", "Lesson", "MAIN_JOB_OUTPUTS", "NO_STAND_IN", "lesson_map", "strip_solutions", "student_notebook",
           "write_student_copies"]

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


def write_student_copies(notebook_dir, out_dir, refresh=()) -> dict[str, str]:
    """Write ``out_dir/NN_topic.ipynb`` for every lesson of ``notebook_dir`` that has no copy there yet.

    A student's copy holds their answers, so an existing one is never replaced, unless its file name is in
    ``refresh`` (or ``refresh`` is ``"all"``): then the old copy is first moved to
    ``out_dir/backups/NN_topic-<YYYYmmdd-HHMMSS>.ipynb``.

    Returns:
        {file name: "written" | "kept" | "refreshed (backup: PATH)"}, one entry per lesson.
    Raises:
        ValueError naming the folder when it is missing or holds no lesson, naming a ``refresh`` entry that is
        not a lesson, or naming a lesson without exercises.
    """
    folder = Path(notebook_dir)
    if not folder.is_dir():
        raise ValueError(f"notebook_dir={str(folder)!r} is not a folder; pass the lessons' folder (notebooks/)")
    paths = sorted(folder.glob("[0-9][0-9]_*.ipynb"))
    if not paths:
        raise ValueError(f"notebook_dir={str(folder)!r} holds no lesson (no NN_topic.ipynb file)")
    names = [p.name for p in paths]
    wanted = set(names) if refresh == "all" else set(refresh)
    unknown = sorted(wanted - set(names))
    if unknown:
        raise ValueError(f"refresh={unknown} names no lesson of {folder}; expected file names such as {names[0]!r} "
                         f"or 'all'")
    out = Path(out_dir)
    status = {}
    for path in paths:
        nb, n = student_notebook(nbformat.read(path, as_version=4), name=path.name)
        if n == 0:
            raise ValueError(f"{path} has no '{BEGIN}' blocks: every lesson ends with exercises")
        target = out / path.name
        if target.exists() and path.name not in wanted:
            status[path.name] = "kept"
            continue
        note = "written"
        if target.exists():
            backup = out / "backups" / f"{target.stem}-{time.strftime('%Y%m%d-%H%M%S')}.ipynb"
            backup.parent.mkdir(parents=True, exist_ok=True)
            os.replace(target, backup)
            note = f"refreshed (backup: {backup})"
        atomic_write_text(target, nbformat.writes(nb))
        status[path.name] = note
    return status


#: What a lesson's code can read of the main job's outputs: name -> a regular expression searched in its
#: code cells. The dataset has a stand-in, the committed sample in ``data_small/`` that ``lesson_data_dir``
#: falls back to; trained models have none, so a lesson that loads them needs ``make reproduce`` first.
MAIN_JOB_OUTPUTS = {
    "dataset": r"\blesson_data_dir\(",                        # the main job's dataset, else the sample
    "trained models": r"""["'](?:\.\./)?results/""",          # a path into results/: models, evaluations
}
#: The outputs in :data:`MAIN_JOB_OUTPUTS` that the repository has no stand-in for.
NO_STAND_IN = ("trained models",)
_TITLE = re.compile(r"^#\s+(\d\d)\s*(?:·|-|:)?\s*(.+?)\s*$")


@dataclass(frozen=True)
class Lesson:
    """One lesson notebook, as :func:`lesson_map` reads it.

    Attributes:
        file: the file name, ``NN_topic.ipynb``.
        number: ``NN``, the two digits of the file name and of the title.
        title: the title of the first cell without ``# NN ·``.
        summary: the first paragraph after the title, its lines joined by spaces (markdown kept).
        main_job: what its full run reads of the main job's outputs, names of :data:`MAIN_JOB_OUTPUTS`
            in that order; empty for a lesson that makes everything it needs itself.
        needs_main_job: whether its full results need ``make reproduce`` first: it reads an output
            without a stand-in (:data:`NO_STAND_IN`, the trained models). A lesson that only reads the
            dataset runs in full on the committed sample until the main job has made the dataset.
    """

    file: str
    number: str
    title: str
    summary: str
    main_job: tuple[str, ...] = ()

    @property
    def needs_main_job(self) -> bool:
        """True when ``make reproduce`` must run first for the lesson's full results."""
        return any(name in NO_STAND_IN for name in self.main_job)


def lesson_map(notebook_dir) -> list[Lesson]:
    """The lessons of ``notebook_dir`` (every ``NN_*.ipynb``, in file-name order), read from the files.

    The title is the first line of the first cell, a markdown heading ``# NN · Title`` whose NN is the
    file's; the summary is the first paragraph after it. ``main_job`` lists the entries of
    :data:`MAIN_JOB_OUTPUTS` whose pattern occurs in some code cell: the dataset (a call to
    ``lesson_data_dir``, which falls back to the committed sample until ``make reproduce`` has made the
    dataset) or the trained models (a path under ``results/``; without them a lesson can only train a
    small model itself, so its full results need the main job: :attr:`Lesson.needs_main_job`).

    Raises:
        ValueError naming the file when its first cell is not such a heading followed by a paragraph.
    """
    lessons = []
    for path in sorted(Path(notebook_dir).glob("[0-9][0-9]_*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        first = nb.cells[0] if nb.cells else None
        lines = first.source.splitlines() if first is not None and first.cell_type == "markdown" else []
        match = _TITLE.match(lines[0]) if lines else None
        if match is None or match.group(1) != path.name[:2]:
            raise ValueError(f"{path}: the first cell must be a markdown title '# {path.name[:2]} · Title'")
        paragraph = []
        for line in lines[1:]:
            if line.strip():
                paragraph.append(line.strip())
            elif paragraph:
                break
        if not paragraph:
            raise ValueError(f"{path}: the first cell has no paragraph after its title")
        code = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
        needs = tuple(name for name, pattern in MAIN_JOB_OUTPUTS.items() if re.search(pattern, code))
        lessons.append(Lesson(path.name, match.group(1), match.group(2), " ".join(paragraph), needs))
    return lessons
