"""The strip bound: never above a strip layout that exists, close to it where known."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fabkit.fab.bounds import strip_bound
from fabkit.fab.layout import SheetSpec
from fabkit.fab.nest import _flattest_turn, _turned, lower_bound

SHEET = SheetSpec(600.0, 400.0, 10.0)
GROWN = (580.0 + 6.0) * (380.0 + 6.0)  # usable area grown by half the 6 mm spacing


def lying_flat(outline):
    """The outline as strip_bound lays it: flattest side down, box at the origin."""
    flat = _turned(np.asarray(outline, float), _flattest_turn(outline))
    return flat - flat.min(axis=0)


def least_shift(left, right, spacing):
    """Smallest x shift of ``right`` that keeps it ``spacing`` clear of ``left``
    (both with their boxes at the origin), by bisection on shapely distances and
    overlaps (independent of nest)."""
    fixed = shapely.Polygon(left)

    def clear(t):
        moved = shapely.Polygon(right + np.array([t, 0.0]))
        return (
            moved.distance(fixed) >= spacing - 1e-9
            and moved.intersection(fixed).area < 1e-9
        )

    lo, hi = 0.0, float(np.ptp(left[:, 0])) + spacing
    assert clear(hi)
    if clear(lo):
        return lo
    while hi - lo > 1e-4:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if clear(mid) else (mid, hi)
    return hi


def strip_of(outlines, turns, spacing):
    """A real strip: the parts in the given order, bottom-aligned, each as close to
    its left neighbour as its shape allows. Returns (length, area) as strip_bound
    counts them: box start of the first to the last's box end plus the spacing, and
    that length times the highest part plus the spacing."""
    x, length, height, last = 0.0, 0.0, 0.0, None
    for outline, turn in zip(outlines, turns, strict=True):
        p = lying_flat(outline)
        if turn:
            p = p.max(axis=0) - p
        if last is not None:
            x += least_shift(last, p, spacing)
        last = p
        length = max(length, x + np.ptp(p[:, 0]) + spacing)
        height = max(height, np.ptp(p[:, 1]))
    return length, length * (height + spacing)


def trapezoid(length, height, left_deg, right_deg):
    dl = height * math.tan(math.radians(left_deg))
    dr = height * math.tan(math.radians(right_deg))
    return np.array([[0.0, 0.0], [length, 0.0], [length + dr, height], [-dl, height]])


def test_rectangles_save_nothing():
    rect = np.array([[0.0, 0.0], [120.0, 0.0], [120.0, 40.0], [0.0, 40.0]])
    bound = strip_bound({f"B{i}": rect for i in range(10)}, SHEET, 6.0)
    # sampled profiles may shave a little off each joint, never add to it
    assert 10 * 126.0 - 10 * 0.5 <= bound.length_mm <= 10 * 126.0
    assert 10 * 126.0 * 46.0 - 10 * 0.5 * 46.0 <= bound.area_mm2 <= 10 * 126.0 * 46.0
    assert bound.area_sheets == pytest.approx(bound.area_mm2 / GROWN)
    assert bound.sheets == 1


def test_parallelograms_interlock_by_the_known_amount():
    """n parallelograms (base 100, height 40, lean 30) in a row: each next one starts
    100 + 6 * 50 / 40 mm after the last; the bound lies between n such joints (the
    matching may close the row into a ring) and n - 1 (the row itself)."""
    base, height, lean, spacing, n = 100.0, 40.0, 30.0, 6.0, 8
    shape = np.array([[0, 0], [base, 0], [base + lean, height], [lean, height]], float)
    box = base + lean + spacing
    save = box - (base + spacing * math.hypot(lean, height) / height)
    bound = strip_bound({f"B{i}": shape for i in range(n)}, SHEET, spacing)
    assert n * box - n * save - n * 0.5 <= bound.length_mm
    assert bound.length_mm <= n * box - (n - 1) * save + 1e-6
    real, _ = strip_of([shape] * n, [False] * n, spacing)
    assert real == pytest.approx(n * box - (n - 1) * save, abs=1e-3)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(50.0, 200.0),
            st.floats(20.0, 45.0),
            st.floats(-40.0, 40.0),
            st.floats(-40.0, 40.0),
            st.booleans(),
        ),
        min_size=2,
        max_size=7,
    ),
    st.floats(0.0, 8.0),
)
def test_never_above_a_real_strip(beams, spacing):
    outlines = [trapezoid(*b[:4]) for b in beams]
    # both ends leaning in so far that the top edge turns back: a bow tie, no beam
    # (50 x 44 mm at -17 and -40 degrees; GEOS refused the intersection)
    assume(all(o[2, 0] > o[3, 0] for o in outlines))
    turns = [b[4] for b in beams]
    length, area = strip_of(outlines, turns, spacing)
    bound = strip_bound({f"B{i}": o for i, o in enumerate(outlines)}, SHEET, spacing)
    assert bound.length_mm <= length + 1e-3
    assert bound.area_mm2 <= area + 1e-2
    assert bound.length_mm > 0.0


def test_tighter_than_area_on_interlocking_beams():
    rng = np.random.default_rng(4)
    parts = {
        f"B{i}": trapezoid(
            rng.uniform(60, 200), 40.0, rng.uniform(-35, 35), rng.uniform(-35, 35)
        )
        for i in range(120)
    }
    bound = strip_bound(parts, SHEET, 6.0)
    grown = lower_bound(parts, SHEET, 6.0)
    area = sum(
        shapely.Polygon(p).buffer(3.0, quad_segs=16).area for p in parts.values()
    )
    # strips of 46 mm for 40 mm beams leave 6 mm of every pitch empty: more than the
    # grown area, less than the boxes
    boxes = sum((np.ptp(p[:, 0]) + 6.0) * 46.0 for p in parts.values())
    assert area < bound.area_mm2 < boxes
    assert bound.sheets >= grown


def test_no_parts():
    bound = strip_bound({}, SHEET, 6.0)
    assert (bound.parts, bound.sheets, bound.length_mm) == (0, 0, 0.0)
