"""checked_array: the row check every job-file reader relies on."""

from __future__ import annotations

import pytest

from fabkit.errors import InvalidInputError
from fabkit.export.design import checked_array


@pytest.mark.parametrize("value", [[], ()])
def test_an_empty_list_is_no_rows(value):
    assert checked_array(value, 3, "f: holes_mm", fix="fix").shape == (0, 3)


@pytest.mark.parametrize("value", [[[]], [[], []], [[1, 2]], [1, 2, 3]])
def test_rows_of_the_wrong_length_are_refused_in_one_line(value):
    # [[]] once passed as no rows, and the stages then unpacked its empty row
    with pytest.raises(InvalidInputError, match=r"^f: holes_mm: expected rows of 3"):
        checked_array(value, 3, "f: holes_mm", fix="fix")
