"""The polish's clash rows: the separating-axis measure of two beam slabs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabkit.geometry.beams import CLASH_AIM, clash_rows
from fabkit.geometry.clearance import beam_clashes

EDGES = np.array([[0, 1], [2, 3]])
NOT_TWISTED = np.zeros(2, bool)


def _offset_points(quad_a, quad_b):
    """x (row 2v = v^-, 2v + 1 = v^+) for two beams (0, 1) and (2, 3) whose quads
    are the given corners v_i^-, v_i^+, v_j^+, v_j^-."""
    x = np.zeros((8, 3))
    for k, q in enumerate((quad_a, quad_b)):
        i, j = 2 * k, 2 * k + 1
        x[2 * i], x[2 * i + 1], x[2 * j + 1], x[2 * j] = q
    return x


def _rectangle(centre, along, up, length=60.0, height=40.0):
    c, u, w = (np.asarray(v, float) for v in (centre, along, up))
    u, w = u / np.linalg.norm(u), w / np.linalg.norm(w)
    a, h = 0.5 * length * u, 0.5 * height * w
    return np.array([c - a - h, c - a + h, c + a + h, c + a - h])


def _separation(x, thickness=6.0):
    """The measure the rows use: aim - residual / weight for the one pair."""
    block = clash_rows(x, EDGES, NOT_TWISTED, thickness, 1.0)
    if block is None:
        return None
    (res,), _ = block
    return CLASH_AIM * thickness - res


@pytest.mark.parametrize("gap", [0.0, 2.0, 5.9, 6.5])
def test_parallel_slabs_are_as_far_apart_as_their_planes(gap):
    a = _rectangle([0, 0, 0], [1, 0, 0], [0, 0, 1])
    b = _rectangle([5, gap, 3], [1, 0, 0], [0, 0, 1])
    assert _separation(_offset_points(a, b)) == pytest.approx(gap, abs=1e-9)


def test_slabs_farther_than_the_aim_get_no_row():
    a = _rectangle([0, 0, 0], [1, 0, 0], [0, 0, 1])
    b = _rectangle([0, 7.0, 0], [1, 0, 0], [0, 0, 1])
    assert clash_rows(_offset_points(a, b), EDGES, NOT_TWISTED, 6.0, 1.0) is None


def test_crossing_slabs_get_a_negative_separation_and_a_gradient_that_parts_them():
    # two beams through each other, crossed like an X seen from above
    a = _rectangle([0, 0, 0], [1, 0, 0], [0, 0, 1])
    b = _rectangle([0, 0, 5], [0, 1, 0], [0, 0, 1])
    x = _offset_points(a, b)
    res, terms = clash_rows(x, EDGES, NOT_TWISTED, 6.0, 1.0)
    assert len(res) == 1
    assert CLASH_AIM * 6.0 - res[0] < 0
    # a small step against the gradient lowers the residual (Gauss-Newton's premise)
    step = np.zeros_like(x)
    for var, g in terms:
        step[var] -= 0.1 * g
    after, _ = clash_rows(x + step, EDGES, NOT_TWISTED, 6.0, 1.0)
    assert after[0] < res[0]


unit = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(*[st.floats(-60, 60)] * 3),
    unit,
    unit,
    unit,
    unit,
)
def test_separation_never_exceeds_the_true_distance(
    offset, along_a, up_a, along_b, up_b
):
    if np.linalg.norm(np.cross(along_a, up_a)) < 0.2 * np.linalg.norm(along_a):
        return  # nearly flat rectangle
    if np.linalg.norm(np.cross(along_b, up_b)) < 0.2 * np.linalg.norm(along_b):
        return

    # a rectangle needs perpendicular sides: keep the part of up across along
    def frame(along, up):
        along = np.asarray(along) / np.linalg.norm(along)
        up = np.asarray(up) - np.dot(up, along) * along
        return along, up

    a = _rectangle([0, 0, 0], *frame(along_a, up_a))
    b = _rectangle(offset, *frame(along_b, up_b))
    x = _offset_points(a, b)
    (true,) = beam_clashes(np.stack([a, b]), EDGES, 1e6)
    sep = _separation(x)
    if sep is None:  # no row: the pair is at least the aim apart
        assert true.distance_mm >= CLASH_AIM * 6.0 - 1e-9
        return
    assert sep <= true.distance_mm + 1e-9
    if true.distance_mm > 1e-6:  # apart: some axis shows a gap
        assert sep > 0


def test_the_given_up_note_counts_what_the_report_says_and_nothing_else():
    from fabkit.pipeline import given_up_note

    report = {"hold_apart": {"on": True, "height_ends_given_up": 3}}
    assert given_up_note(report, "height").startswith(" (3 beam ends given up")
    assert given_up_note(report, "end_angle") == ""  # heights only
    # an old or hand-edited report: no note rather than a wrong one or a traceback
    for odd in (0, -2, 2.5, "3", True, None, [1]):
        assert (
            given_up_note({"hold_apart": {"height_ends_given_up": odd}}, "height") == ""
        )
    assert given_up_note({"hold_apart": "yes"}, "height") == ""
    assert given_up_note({}, "height") == ""
