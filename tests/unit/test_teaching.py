"""Student copies: solutions replaced by stubs; malformed markers rejected. The lesson map: titles,
summaries and the lessons that need the main job, read from the notebooks."""

from pathlib import Path

import nbformat
import pytest

from priors3d.teaching import Lesson, lesson_map, strip_solutions, student_notebook, write_student_copies

CELL = """def area(r):
    # BEGIN SOLUTION
    import math
    return math.pi * r ** 2
    # END SOLUTION

x = area(2.0)"""


def test_strip_keeps_code_outside_and_numbers_stubs():
    source, n = strip_solutions(CELL, first_number=3)
    assert n == 1
    assert source.splitlines() == ["def area(r):", '    raise NotImplementedError("Exercise 3")', "", "x = area(2.0)"]
    namespace = {}
    with pytest.raises(NotImplementedError, match="Exercise 3"):
        exec(source, namespace)


@pytest.mark.parametrize(
    "source, message",
    [
        ("# END SOLUTION", "without"),
        ("# BEGIN SOLUTION\n# BEGIN SOLUTION\n# END SOLUTION", "nested"),
        ("# BEGIN SOLUTION\nx = 1", "never closed"),
    ],
)
def test_malformed_markers_raise(source, message):
    with pytest.raises(ValueError, match=message):
        strip_solutions(source, 1)


def test_notebook_copy_clears_outputs_and_counts(tmp_path):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell("# 99 x"), nbformat.v4.new_code_cell(CELL), nbformat.v4.new_code_cell("# BEGIN SOLUTION\ny = 2\n# END SOLUTION\nassert y == 2")]
    nb.cells[1].outputs = [nbformat.v4.new_output("stream", text="hi")]
    nb.cells[1].execution_count = 4
    student, n = student_notebook(nb)
    assert n == 2 and student.cells[1].outputs == [] and student.cells[1].execution_count is None
    assert 'Exercise 2' in student.cells[2].source and "y = 2" not in student.cells[2].source
    assert nb.cells[1].execution_count == 4  # the original is untouched
    (tmp_path / "nb").mkdir()
    nbformat.write(nb, tmp_path / "nb" / "99_x.ipynb")
    assert write_student_copies(tmp_path / "nb", tmp_path / "out") == {"99_x.ipynb": "written"}
    assert (tmp_path / "out" / "99_x.ipynb").exists()
    nbformat.write(nbformat.v4.new_notebook(), tmp_path / "nb" / "98_empty.ipynb")
    with pytest.raises(ValueError, match="no '# BEGIN SOLUTION'"):
        write_student_copies(tmp_path / "nb", tmp_path / "out")


def write_lesson(folder, name, title_cell, *code):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell(title_cell)] + [nbformat.v4.new_code_cell(c) for c in code]
    nbformat.write(nb, folder / name)


def test_lesson_map_reads_title_summary_and_main_job(tmp_path):
    write_lesson(tmp_path, "01_first.ipynb", "# 01 · First steps\n\nA paragraph that\nspans two lines.\n\nMore text.",
                 "x = 1")
    write_lesson(tmp_path, "00_tour.ipynb", "# 00 · A tour\nRight below the title.",
                 "print('the main job writes the results/ folder')")          # not a path: no main job
    write_lesson(tmp_path, "02_data.ipynb", "# 02 · Data\n\nReads a dataset.",
                 "data_dir = lesson_data_dir(DATA_DIR, quick=QUICK)")
    write_lesson(tmp_path, "03_models.ipynb", "# 03 · Models\n\nLoads models.",
                 'MODELS_DIR = "../results/models"', "data_dir = lesson_data_dir(None)")
    (tmp_path / "notes.ipynb").write_text("not a lesson")                       # no NN_ prefix: ignored
    lessons = lesson_map(tmp_path)
    assert [x.file for x in lessons] == ["00_tour.ipynb", "01_first.ipynb", "02_data.ipynb", "03_models.ipynb"]
    assert lessons[1] == Lesson("01_first.ipynb", "01", "First steps", "A paragraph that spans two lines.", ())
    assert lessons[0].summary == "Right below the title." and lessons[0].title == "A tour"
    assert [x.main_job for x in lessons] == [(), (), ("dataset",), ("dataset", "trained models")]
    assert [x.needs_main_job for x in lessons] == [False, False, False, True]   # the sample stands in for data


def test_lesson_map_only_counts_code_cells(tmp_path):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell("# 04 · Prose\n\nMentions `lesson_data_dir(...)` and 'results/'."),
                nbformat.v4.new_markdown_cell("Run `make reproduce` to fill '../results/models'.")]
    nbformat.write(nb, tmp_path / "04_prose.ipynb")
    assert lesson_map(tmp_path)[0].main_job == ()


@pytest.mark.parametrize(
    "name, title_cell, message",
    [
        ("05_x.ipynb", "# 06 · Wrong number\n\nText.", "first cell must be"),
        ("05_x.ipynb", "Just text, no heading", "first cell must be"),
        ("05_x.ipynb", "# 05 · Title only\n\n", "no paragraph"),
    ],
)
def test_lesson_map_rejects_a_malformed_first_cell(tmp_path, name, title_cell, message):
    write_lesson(tmp_path, name, title_cell)
    with pytest.raises(ValueError, match=message):
        lesson_map(tmp_path)


def test_lesson_map_of_the_repository():
    notebooks = Path(__file__).resolve().parents[2] / "notebooks"
    lessons = lesson_map(notebooks)
    assert [x.file for x in lessons] == sorted(p.name for p in notebooks.glob("[0-9][0-9]_*.ipynb"))
    assert all(x.number == x.file[:2] and x.title and x.summary for x in lessons)
    assert not lessons[0].needs_main_job, "the tour makes everything it shows itself"


def test_student_copies_are_never_replaced_without_refresh(tmp_path):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell("# 99 x"), nbformat.v4.new_code_cell("# BEGIN SOLUTION\ny = 2\n# END SOLUTION")]
    (tmp_path / "nb").mkdir()
    nbformat.write(nb, tmp_path / "nb" / "99_x.ipynb")
    write_student_copies(tmp_path / "nb", tmp_path / "out")
    mine = tmp_path / "out" / "99_x.ipynb"
    mine.write_text(mine.read_text().replace("Exercise 1", "my answer"))
    answered = mine.read_text()
    assert write_student_copies(tmp_path / "nb", tmp_path / "out") == {"99_x.ipynb": "kept"}
    assert mine.read_text() == answered
    status = write_student_copies(tmp_path / "nb", tmp_path / "out", refresh=["99_x.ipynb"])
    assert status["99_x.ipynb"].startswith("refreshed (backup: ")
    backups = list((tmp_path / "out" / "backups").glob("99_x-*.ipynb"))
    assert len(backups) == 1 and backups[0].read_text() == answered and "my answer" not in mine.read_text()
    with pytest.raises(ValueError, match=r"refresh=\['nope.ipynb'\] names no lesson"):
        write_student_copies(tmp_path / "nb", tmp_path / "out", refresh=["nope.ipynb"])
    with pytest.raises(ValueError, match="is not a folder"):
        write_student_copies(tmp_path / "missing", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no lesson"):
        write_student_copies(tmp_path / "empty", tmp_path / "out")
