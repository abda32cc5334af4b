"""Round parts packed staggered: inside, apart, every disk once, denser than a grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabkit.fab.circles import pack_circles
from fabkit.fab.layout import SheetSpec
from fabkit.fab.nest import check_layout, nest


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(3.0, 45.0), min_size=1, max_size=40),
    st.floats(100.0, 600.0),
    st.floats(100.0, 400.0),
    st.floats(0.0, 10.0),
)
def test_every_disk_once_inside_and_apart(radii, width, height, spacing):
    blocks = pack_circles(radii, width, height, spacing)
    seen = sorted(i for block in blocks for i, _, _ in block)
    assert seen == list(range(len(radii)))
    assert all(blocks)  # no empty rectangle
    r = np.asarray(radii)
    for block in blocks:
        i = np.array([b[0] for b in block])
        xy = np.array([b[1:] for b in block])
        assert np.all(xy[:, 0] - r[i] >= -1e-9)
        assert np.all(xy[:, 0] + r[i] <= width + 1e-9)
        assert np.all(xy[:, 1] - r[i] >= -1e-9)
        assert np.all(xy[:, 1] + r[i] <= height + 1e-9)
        gap = np.linalg.norm(xy[:, None] - xy[None], axis=2) - r[i][:, None] - r[i]
        np.fill_diagonal(gap, np.inf)
        assert gap.min(initial=np.inf) >= spacing


def test_equal_disks_come_out_staggered():
    """50 mm disks 8 mm apart in 580 x 380: a square grid holds 10 x 6 = 60; rows
    staggered by half the 58 mm pitch, 58 * sqrt(3) / 2 apart, hold 7 rows of 10 and 9
    alternately, 67."""
    pitch = 58.0
    rows = 1 + math.floor((380.0 - 50.0) / (pitch * math.sqrt(3) / 2))
    staggered = sum(10 if k % 2 == 0 else 9 for k in range(rows))
    assert staggered == 67
    blocks = pack_circles([25.0] * 100, 580.0, 380.0, 8.0)
    assert len(blocks[0]) == staggered


def test_too_big_a_disk_is_refused():
    with pytest.raises(ValueError, match="does not fit"):
        pack_circles([60.0], 100.0, 300.0, 0.0)


def test_nest_packs_support_disks_staggered():
    """96 disks of 60 mm, 6 mm apart: boxes of 66 mm give 8 x 5 = 40 a sheet (3 sheets,
    whatever the box packer); staggered, a sheet holds 48, so 2 sheets."""
    t = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    disks = {f"D{i}": 30.0 * np.c_[np.cos(t), np.sin(t)] + i for i in range(96)}
    sheet = SheetSpec(600.0, 400.0, 10.0)
    assert nest(disks, sheet, 6.0, method="maxrects").n_sheets == 3
    layout = nest(disks, sheet, 6.0)
    assert layout.n_sheets == 2
    assert check_layout(layout, disks) == []
    assert sorted(p.part for p in layout.placements) == sorted(disks)


def test_only_disks_count_as_round():
    from fabkit.fab.nest import _is_round, _single

    t = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    square = np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0], [0.0, 50.0]])
    octagon = 25.0 * np.c_[np.cos(t[::6]), np.sin(t[::6])]
    ellipse = np.c_[25.0 * np.cos(t), 22.0 * np.sin(t)]
    assert _is_round(_single("D1", 25.0 * np.c_[np.cos(t), np.sin(t)]))
    for shape in (square, octagon, ellipse):
        assert not _is_round(_single("X", shape))


def test_disk_sheets_of_a_box_layout_are_packed_again():
    """The 96 disks that MaxRects puts on 3 sheets in a grid go onto 2, staggered;
    sheets keep their parts' turns and every placement passes the layout check."""
    from fabkit.fab.nest import _restaggered

    t = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    disks = {f"D{i}": 30.0 * np.c_[np.cos(t), np.sin(t)] + i for i in range(96)}
    grid = nest(disks, SheetSpec(600.0, 400.0, 10.0), 6.0, method="maxrects")
    assert grid.n_sheets == 3
    again = _restaggered(grid, disks)
    assert again.n_sheets == 2
    assert check_layout(again, disks) == []
    turns = {p.part: p.angle_deg for p in grid.placements}
    assert {p.part: p.angle_deg for p in again.placements} == turns


def test_sheets_with_other_parts_are_left_alone():
    from fabkit.fab.nest import _restaggered

    t = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    parts = {f"D{i}": 30.0 * np.c_[np.cos(t), np.sin(t)] for i in range(10)}
    parts["B1"] = np.array([[0.0, 0.0], [300.0, 0.0], [280.0, 40.0], [20.0, 40.0]])
    layout = nest(parts, SheetSpec(600.0, 400.0, 10.0), 6.0, method="maxrects")
    assert layout.n_sheets == 1
    assert _restaggered(layout, parts) is layout


def test_a_disk_as_large_as_the_sheet_stays_as_the_boxes_put_it():
    t = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    big = {"D1": 190.0 * np.c_[np.cos(t), np.sin(t)]}  # 380 mm: the usable height
    layout = nest(big, SheetSpec(600.0, 400.0, 10.0), 0.0)
    assert layout.n_sheets == 1
    assert check_layout(layout, big) == []
