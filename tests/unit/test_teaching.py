"""Student copies: solutions replaced by stubs; malformed markers rejected."""

import nbformat
import pytest

from priors3d.teaching import strip_solutions, student_notebook, write_student_copies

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
    assert write_student_copies(tmp_path / "nb", tmp_path / "out") == {"99_x.ipynb": 2}
    assert (tmp_path / "out" / "99_x.ipynb").exists()
    nbformat.write(nbformat.v4.new_notebook(), tmp_path / "nb" / "98_empty.ipynb")
    with pytest.raises(ValueError, match="no '# BEGIN SOLUTION'"):
        write_student_copies(tmp_path / "nb", tmp_path / "out")
