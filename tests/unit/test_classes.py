"""The class table."""

import pytest

from priors3d import classes


def test_ids_are_contiguous_and_unique():
    ids = [c.id for c in classes.CLASSES]
    assert ids == list(range(len(ids)))
    assert len({c.name for c in classes.CLASSES}) == len(ids)
    assert len({c.color for c in classes.CLASSES}) == len(ids)


def test_things_are_the_eight_revealnet_classes():
    assert classes.THING_NAMES == ("display", "table", "bathtub", "trashbin", "sofa", "chair", "cabinet", "bookshelf")
    assert classes.STUFF_NAMES == ("wall", "floor")
    for i in range(classes.NUM_THINGS):
        assert classes.thing_index(classes.semantic_id(i)) == i


def test_colour_table_rows_follow_ids():
    table = classes.color_table()
    assert table.shape == (len(classes.CLASSES), 3)
    assert tuple(table[classes.class_by_name("chair").id]) == classes.class_by_name("chair").color


def test_bad_lookups_raise():
    with pytest.raises(ValueError, match="not a thing class"):
        classes.thing_index(classes.class_by_name("wall").id)
    with pytest.raises(ValueError, match="not a class"):
        classes.class_by_name("piano")
    with pytest.raises(ValueError, match="out of range"):
        classes.semantic_id(8)
