"""The nester: every part once, inside the margin, spacing kept; default beats paper."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabkit.errors import InvalidInputError, NestingError
from fabkit.fab.layout import Layout, Placement, SheetSpec
from fabkit.fab.nest import check_layout, lower_bound, nest, utilisation

SHEET = SheetSpec(600.0, 400.0, 10.0)


def trapezoid(length, height, left_deg=0.0, right_deg=0.0, at=(0.0, 0.0)):
    """Bottom edge [0, length]; each end leans out at the top by its angle."""
    dl = height * np.tan(np.radians(left_deg))
    dr = height * np.tan(np.radians(right_deg))
    points = [[0.0, 0.0], [length, 0.0], [length + dr, height], [-dl, height]]
    return np.array(points) + np.asarray(at, float)


def disk(diameter, n=32):
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return 0.5 * diameter * np.c_[np.cos(t), np.sin(t)]


def beams_and_disks(n_beams, n_disks, seed=0):
    rng = np.random.default_rng(seed)
    parts = {
        f"B{i}": trapezoid(
            rng.uniform(60, 200),
            40.0,
            rng.uniform(-35, 35),
            rng.uniform(-35, 35),
            rng.uniform(-100, 100, 2),
        )
        for i in range(n_beams)
    }
    parts.update(
        {f"D{i}": disk(60.0) + rng.uniform(-50, 50, 2) for i in range(n_disks)}
    )
    return parts


@pytest.fixture(scope="module")
def parts():
    return beams_and_disks(60, 20)


@pytest.fixture(scope="module")
def layouts(parts):
    return {
        m: nest(parts, SHEET, 6.0, method=m) for m in ("paper", "maxrects", "default")
    }


@pytest.mark.parametrize("method", ["paper", "maxrects", "default"])
def test_every_part_placed_once_inside_and_apart(parts, layouts, method):
    layout = layouts[method]
    assert check_layout(layout, parts) == []
    assert len(layout.placements) == len(parts)
    assert sorted(p.part for p in layout.placements) == sorted(parts)
    assert layout.n_sheets >= lower_bound(parts, SHEET)
    assert {p.sheet for p in layout.placements} == set(range(layout.n_sheets))
    assert layout.method == method


def test_default_beats_the_box_methods(parts, layouts):
    assert layouts["default"].n_sheets <= layouts["paper"].n_sheets
    assert layouts["default"].n_sheets <= layouts["maxrects"].n_sheets


def test_default_saves_sheets_on_beams():
    parts = beams_and_disks(150, 50, seed=1)
    paper = nest(parts, SHEET, 6.0, method="paper")
    default = nest(parts, SHEET, 6.0, effort=0.5)
    assert check_layout(default, parts) == []
    assert default.n_sheets < paper.n_sheets
    assert utilisation(default, parts) > utilisation(paper, parts)


def lowest_box_height(points):
    """Least bounding-box height over every turn, sampled every 0.05 degrees."""
    t = np.radians(np.arange(0.0, 180.0, 0.05))
    y = points[:, 0, None] * np.sin(t) + points[:, 1, None] * np.cos(t)
    return float((y.max(axis=0) - y.min(axis=0)).min())


def test_rotation_angles(parts, layouts):
    for method in ("paper", "maxrects"):
        assert {p.angle_deg for p in layouts[method].placements} <= {0.0, 90.0}
    # default lays each part on its flattest side first, then turns by 90° steps:
    # its box is then the lowest one (or the lowest turned by 90°)
    for p in layouts["default"].placements:
        placed = p.apply(parts[p.part])
        w, h = np.ptp(placed, axis=0)
        assert min(w, h) <= lowest_box_height(parts[p.part]) + 0.01


def test_skewed_bar_is_laid_flat_to_fit():
    # a 300 x 30 mm bar drawn at 25 degrees has a 285 x 154 mm box: it fits a sheet
    # with a usable height of 40 mm only when it lies flat
    a = np.radians(25.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    bar = np.array([[0.0, 0.0], [300.0, 0.0], [300.0, 30.0], [0.0, 30.0]]) @ rot.T
    sheet = SheetSpec(340.0, 60.0, 10.0)
    with pytest.raises(NestingError):
        nest({"B1": bar}, sheet, 6.0, method="paper")
    layout = nest({"B1": bar, "B2": bar + 50.0}, sheet, 6.0)
    assert check_layout(layout, {"B1": bar, "B2": bar + 50.0}) == []
    assert layout.n_sheets == 2
    for p in layout.placements:
        assert abs(np.ptp(p.apply(bar)[:, 1]) - 30.0) < 1e-9


def test_interlocked_pair_shares_a_sheet_that_two_boxes_do_not():
    # Each box is 123.1 x 40 mm; two boxes side by side need 252.2 mm, but the two
    # slanted ends interlock, so the pair needs only about 230 mm.
    parts = {
        "B1": trapezoid(100.0, 40.0, 0.0, 30.0),
        "B2": trapezoid(100.0, 40.0, 0.0, 30.0, at=(500.0, -20.0)),
    }
    sheet = SheetSpec(250.0, 60.0, 5.0)  # usable 240 x 50
    paper = nest(parts, sheet, 6.0, method="paper")
    default = nest(parts, sheet, 6.0)
    assert paper.n_sheets == 2
    assert default.n_sheets == 1
    assert check_layout(default, parts) == []
    assert {p.angle_deg for p in default.placements} == {0.0, 180.0}


def test_part_bigger_than_the_sheet_is_named():
    parts = {"B1": trapezoid(100.0, 40.0), "B7": trapezoid(700.0, 40.0)}
    with pytest.raises(NestingError) as err:
        nest(parts, SHEET, 6.0)
    assert err.value.part_ids == ("B7",)
    message = str(err.value)
    assert message.startswith("1 part fits no sheet")  # it said "1 part(s) fit"
    assert "B7" in message
    assert "700.0 x 40.0 mm" in message
    assert "580 x 380 mm" in message
    assert "B1" not in message
    two = {"B1": trapezoid(100.0, 40.0), "B7": trapezoid(700.0, 40.0)}
    two["B9"] = two["B7"]
    with pytest.raises(NestingError) as err:
        nest(two, SHEET, 6.0)
    assert str(err.value).startswith("2 parts fit no sheet")


def test_a_bar_that_fits_only_across_the_diagonal_is_placed():
    # a 145 x 36 mm beam on a sheet with 130 x 130 mm usable was refused as "too
    # large": only its flattest side and 90 degrees were tried, while turned about
    # 45 degrees its box is 128 mm a side
    bar = np.array([[0.0, 0.0], [145.0, 0.0], [145.0, 36.0], [0.0, 36.0]])
    sheet = SheetSpec(150.0, 150.0, 10.0)
    parts = {"B1": bar, "B2": bar + 300.0}
    layout = nest(parts, sheet, 6.0)
    assert check_layout(layout, parts) == []
    assert layout.n_sheets == 2
    for p in layout.placements:
        x, y = np.ptp(p.apply(bar), axis=0)
        assert max(x, y) <= 130.0 + 1e-9
    with pytest.raises(NestingError):  # the grain keeps it level: it fits no sheet
        nest(parts, sheet, 6.0, grain=True)


def test_an_enormous_effort_is_taken_as_the_most_there_is():
    # --nesting-effort 1e300 overflowed the count of candidates: a traceback
    parts = {f"B{k}": trapezoid(80.0 + k, 40.0, at=(0.0, 60.0 * k)) for k in range(6)}
    layout = nest(parts, SHEET, 6.0, effort=1e300)
    assert check_layout(layout, parts) == []


@pytest.mark.parametrize("method", ["paper", "maxrects", "default"])
def test_part_that_fits_only_turned_is_placed(method):
    sheet = SheetSpec(320.0, 600.0, 10.0)  # usable 300 x 580
    parts = {
        "B1": trapezoid(500.0, 100.0, at=(-40.0, 7.0)),
        "B2": trapezoid(80.0, 40.0),
    }
    layout = nest(parts, sheet, 6.0, method=method)
    assert check_layout(layout, parts) == []
    assert layout.n_sheets == 1
    angle = {p.part: p.angle_deg for p in layout.placements}["B1"]
    assert angle in (90.0, 270.0)


def test_exact_count_with_many_equal_parts():
    parts = {f"R{i}": trapezoid(50.0, 20.0) for i in range(137)}
    layout = nest(parts, SheetSpec(200.0, 100.0, 5.0), 2.0)
    assert len(layout.placements) == 137
    assert len({p.part for p in layout.placements}) == 137
    assert check_layout(layout, parts) == []


def test_deterministic_for_a_seed(parts):
    first = nest(parts, SHEET, 6.0, seed=3, effort=2.0)
    again = nest(parts, SHEET, 6.0, seed=3, effort=2.0)
    assert first.placements == again.placements


def test_the_number_of_processes_decides_nothing(parts):
    # the candidates are packed in a pool but scored in their own order
    alone = nest(parts, SHEET, 6.0, seed=3, effort=1.5)
    pooled = nest(parts, SHEET, 6.0, seed=3, effort=1.5, workers=2)
    assert pooled.placements == alone.placements
    assert pooled.n_sheets == alone.n_sheets


def test_the_clock_decides_nothing(monkeypatch):
    # the packers leave a third sheet under 30 % full: the gap filler empties it
    parts = beams_and_disks(36, 6, seed=1)
    sheet = SheetSpec(500.0, 300.0, 10.0)
    calm = nest(parts, sheet, 6.0)
    assert calm.n_sheets == 2
    hour = iter(range(0, 10**9, 3600))
    monkeypatch.setattr("time.perf_counter", lambda: float(next(hour)))
    rushed = nest(parts, sheet, 6.0)
    assert next(hour) > 3600  # the clock was read, and jumped
    assert rushed.placements == calm.placements
    assert rushed.n_sheets == calm.n_sheets


def test_more_effort_never_gives_more_sheets():
    parts = beams_and_disks(24, 6, seed=4)
    sheet = SheetSpec(420.0, 297.0, 8.0)
    base = nest(parts, sheet, 6.0, effort=1.0).n_sheets
    for effort in (1.5, 3.0, 8.0):
        layout = nest(parts, sheet, 6.0, effort=effort)
        assert check_layout(layout, parts) == []
        assert layout.n_sheets <= base


def test_empty_input_uses_no_sheet():
    layout = nest({}, SHEET, 6.0)
    assert layout.n_sheets == 0
    assert layout.placements == ()
    assert lower_bound({}, SHEET) == 0


def test_bad_arguments():
    parts = {"B1": trapezoid(100.0, 40.0)}
    with pytest.raises(InvalidInputError, match="method"):
        nest(parts, SHEET, 6.0, method="best")
    with pytest.raises(InvalidInputError, match="spacing"):
        nest(parts, SHEET, -1.0)
    with pytest.raises(InvalidInputError, match="B2"):
        nest({"B2": np.zeros((2, 2))}, SHEET, 6.0)
    for effort in (0, -1.0, float("nan"), float("inf"), "2", True, None):
        with pytest.raises(InvalidInputError, match="effort"):
            nest(parts, SHEET, 6.0, effort=effort)
    with pytest.raises(TypeError):
        nest(parts, SHEET, 6.0, "default", 2.0)  # effort is keyword-only


def test_lower_bound_and_utilisation():
    square = trapezoid(100.0, 100.0)
    parts = {f"S{i}": square for i in range(5)}
    sheet = SheetSpec(220.0, 220.0, 10.0)  # usable 200 x 200: 4 squares of area
    assert lower_bound(parts, sheet) == 2
    layout = nest(parts, sheet, 0.0)
    assert layout.n_sheets == 2
    assert utilisation(layout, parts) == pytest.approx(5 / 8)


def test_check_layout_finds_each_kind_of_problem():
    a, b = trapezoid(100.0, 40.0), trapezoid(100.0, 40.0)
    parts = {"A": a, "B": b, "C": b}
    sheet = SheetSpec(300.0, 200.0, 10.0)
    placements = (
        Placement("A", 0, 0.0, 20.0, 20.0),
        Placement("B", 0, 0.0, 123.0, 20.0),  # 3 mm from A, spacing is 6
        Placement("B", 0, 0.0, 20.0, 100.0),  # twice
        Placement("X", 0, 0.0, 20.0, 100.0),  # unknown
        Placement("A", 1, 90.0, 5.0, 5.0),  # outside the margin (and A twice)
    )
    problems = check_layout(Layout(sheet, 6.0, placements, 1, "test"), parts)
    text = "\n".join(problems)
    assert "part C is not placed" in text
    assert "part B is placed 2 times" in text
    assert "unknown part X" in text
    assert "sheet 1, outside" in text
    assert "parts A and B on sheet 0 are 3.0000 mm apart" in text
    overlap = (Placement("A", 0, 0.0, 20.0, 20.0), Placement("B", 0, 0.0, 50.0, 30.0))
    problems = check_layout(Layout(sheet, 0.0, overlap, 1, "test"), {"A": a, "B": b})
    assert len(problems) == 1
    assert "overlap" in problems[0]


def _shape(draw):
    length = draw(st.floats(5.0, 250.0))
    height = draw(st.floats(5.0, 80.0))
    rectangle = draw(st.booleans())
    left = 0.0 if rectangle else draw(st.floats(-35.0, 35.0))
    right = 0.0 if rectangle else draw(st.floats(-35.0, 35.0))
    # keep the outline simple: the top edge must stay longer than zero
    top = length + height * (np.tan(np.radians(left)) + np.tan(np.radians(right)))
    if top < 1.0:
        left = right = 0.0
    at = (draw(st.floats(-500.0, 500.0)), draw(st.floats(-500.0, 500.0)))
    return trapezoid(length, height, left, right, at)


@st.composite
def part_sets(draw):
    n = draw(st.integers(1, 25))
    return {f"P{i}": _shape(draw) for i in range(n)}


@settings(max_examples=25, deadline=None)
@given(parts=part_sets(), spacing=st.floats(0.0, 8.0), seed=st.integers(0, 3))
def test_random_sets_nest_validly(parts, spacing, seed):
    sheet = SheetSpec(420.0, 297.0, 8.0)
    paper = nest(parts, sheet, spacing, method="paper")
    default = nest(parts, sheet, spacing, effort=0.25, seed=seed)
    for layout in (paper, default):
        assert check_layout(layout, parts) == []
        assert len(layout.placements) == len(parts)
        assert layout.n_sheets >= lower_bound(parts, sheet)
    assert default.n_sheets <= paper.n_sheets


def test_lower_bound_counts_the_spacing():
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    parts = {f"p{k}": square for k in range(4)}
    sheet = SheetSpec(20.0, 20.0, 0.0)
    assert lower_bound(parts, sheet) == 1  # the area alone would allow one sheet
    # 10 mm apart, four 10 mm squares need 30 x 30: the bound with spacing sees it
    assert lower_bound(parts, sheet, spacing=10.0) == 2
    layout = nest(parts, sheet, 10.0)
    assert layout.n_sheets >= 2
    assert lower_bound(parts, sheet, spacing=1e-9) == 1


def test_the_last_sheets_parts_move_into_gaps_of_earlier_sheets():
    from fabkit.fab.layout import Layout, Placement
    from fabkit.fab.nest import _empty_last_sheets

    sheet = SheetSpec(100.0, 100.0, 0.0)
    big = np.array([[0.0, 0.0], [60.0, 0.0], [60.0, 100.0], [0.0, 100.0]])
    small = np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 30.0]])  # fits in the 36 mm strip
    parts = {"big": big, "small": small, "small2": small}
    layout = Layout(
        sheet,
        4.0,
        (
            Placement("big", 0, 0.0, 0.0, 0.0),
            Placement("small", 1, 0.0, 0.0, 0.0),
            Placement("small2", 1, 180.0, 60.0, 60.0),
        ),
        2,
        "default",
    )
    assert check_layout(layout, parts) == []
    packed = _empty_last_sheets(layout, parts, work_units=float("inf"))
    assert packed.n_sheets == 1
    assert check_layout(packed, parts) == []
    # a part that fits no gap keeps the last sheet as it was
    huge = {"big": big, "small": np.array([[0.0, 0.0], [50.0, 0.0], [0.0, 50.0]])}
    two = Layout(
        sheet,
        4.0,
        (Placement("big", 0, 0.0, 0.0, 0.0), Placement("small", 1, 0.0, 0.0, 0.0)),
        2,
        "default",
    )
    assert _empty_last_sheets(two, huge, work_units=float("inf")).n_sheets == 2


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_compaction_keeps_the_layout_valid_and_moves_parts_down_left(seed):
    from fabkit.fab.layout import Layout
    from fabkit.fab.nest import _compacted

    parts = beams_and_disks(14, 3, seed=seed % 1000)
    sheet = SheetSpec(600.0, 400.0, 10.0)
    layout = nest(parts, sheet, 6.0, method="paper")
    moved = _compacted(list(layout.placements), parts, sheet, 6.0, layout.n_sheets)
    packed = Layout(sheet, 6.0, tuple(moved), layout.n_sheets, "default")
    assert check_layout(packed, parts) == []
    before = sum(p.x + p.y for p in layout.placements)
    after = sum(p.x + p.y for p in moved)
    assert after <= before + 1e-9


def test_a_smaller_part_makes_room_for_a_larger_one():
    import shapely

    from fabkit.fab.layout import Layout, Placement
    from fabkit.fab.nest import _find_spot, _place_or_eject, _Work

    def rect(w, h):
        return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])

    parts = {"big": rect(58, 100), "small": rect(28, 28), "tall": rect(35, 60)}
    usable = shapely.box(0, 0, 100, 100)
    fixed = [Placement("big", 0, 0.0, 0.0, 0.0), Placement("small", 0, 0.0, 65.0, 36.0)]
    members = {0: [(pl, shapely.Polygon(pl.apply(parts[pl.part]))) for pl in fixed]}
    # as it is, "tall" fits nowhere: "small" sits in the middle of the free strip
    shapes = {0: [g for _, g in members[0]]}
    assert _find_spot(parts["tall"], shapes, usable, 1.0, 1, _Work(1e9)) is None
    tall = Placement("tall", 1, 0.0, 0.0, 0.0)
    assert _place_or_eject(tall, members, parts, usable, 1.0, _Work(1e9))
    placed = [pl for pl, _ in members[0]]
    assert sorted(pl.part for pl in placed) == ["big", "small", "tall"]
    sheet = SheetSpec(100.0, 100.0, 0.0)
    assert check_layout(Layout(sheet, 1.0, tuple(placed), 1, "default"), parts) == []


@settings(max_examples=15, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(1, 35), st.integers(1, 35)), min_size=2, max_size=40
    ),
)
def test_default_never_needs_more_bins_than_any_maxrects_configuration(boxes):
    # Berkey-Wang style: integer rectangles in 40 x 40 bins, no spacing or margin
    import itertools

    import rectpack

    parts = {
        f"R{i}": np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
        for i, (w, h) in enumerate(boxes)
    }
    best = len(boxes)
    algos = (
        rectpack.MaxRectsBssf,
        rectpack.MaxRectsBaf,
        rectpack.MaxRectsBlsf,
        rectpack.MaxRectsBl,
    )
    selections = (
        rectpack.PackingBin.BNF,
        rectpack.PackingBin.BFF,
        rectpack.PackingBin.BBF,
    )
    for algo, select, sort in itertools.product(
        algos, selections, (rectpack.SORT_AREA, rectpack.SORT_PERI, rectpack.SORT_LSIDE)
    ):
        packer = rectpack.newPacker(
            pack_algo=algo, bin_algo=select, sort_algo=sort, rotation=True
        )
        for i, (w, h) in enumerate(boxes):
            packer.add_rect(w, h, rid=i)
        packer.add_bin(40, 40, count=float("inf"))
        packer.pack()
        best = min(best, len(packer))
    layout = nest(parts, SheetSpec(40.0, 40.0, 0.0), 0.0, effort=7.0)
    assert check_layout(layout, parts) == []
    assert layout.n_sheets <= best


# --- keep_grain: parts turned by 0° or 180° only -------------------------------------


def _across(layout):
    """Placements whose x axis does not run along the sheet's x axis."""
    return [p for p in layout.placements if abs((p.angle_deg + 90) % 180 - 90) > 1e-9]


@pytest.mark.parametrize("method", ["paper", "maxrects", "default"])
def test_grain_keeps_every_part_along_the_sheet(parts, method):
    layout = nest(parts, SHEET, 6.0, method=method, grain=True)
    assert layout.grain
    assert check_layout(layout, parts) == []
    assert _across(layout) == []
    # without the grain the same parts are turned freely (the default lays beams flat)
    free = nest(parts, SHEET, 6.0, method=method)
    assert not free.grain
    if method != "paper":
        assert _across(free)


def test_a_part_that_fits_only_across_the_grain_is_named():
    sheet = SheetSpec(320.0, 600.0, 10.0)  # usable 300 x 580: B1 fits turned only
    parts = {"B1": trapezoid(500.0, 100.0), "B2": trapezoid(80.0, 40.0)}
    assert nest(parts, sheet, 6.0).n_sheets == 1
    for method in ("paper", "maxrects", "default"):
        with pytest.raises(NestingError) as err:
            nest(parts, sheet, 6.0, method=method, grain=True)
        assert err.value.part_ids == ("B1",)
        assert "along the grain" in str(err.value)
        assert "\n" not in str(err.value)


def test_check_layout_finds_a_part_across_the_grain():
    parts = {"B1": trapezoid(100.0, 40.0)}
    turned = Placement("B1", 0, 90.0, 100.0, 20.0)
    free = Layout(SHEET, 6.0, (turned,), 1, "default")
    assert check_layout(free, parts) == []
    grain = Layout(SHEET, 6.0, (turned,), 1, "default", grain=True)
    assert check_layout(grain, parts) == [
        "part B1 on sheet 0 is turned by 90 degrees, across the grain "
        "(only 0 or 180 keep it)"
    ]
    flipped = Placement("B1", 0, 180.0, 200.0, 60.0)
    assert check_layout(Layout(SHEET, 6.0, (flipped,), 1, "x", grain=True), parts) == []


def test_a_gap_that_takes_a_part_only_turned_is_left_with_the_grain():
    # four 150 x 20 bars leave a 48 x 100 strip beside them and a 12 mm strip above:
    # the 90 x 30 plate fits there turned by 90°, but along the grain only on a
    # second sheet
    sheet = SheetSpec(220.0, 120.0, 10.0)  # usable 200 x 100
    parts = {f"L{k}": trapezoid(150.0, 20.0) for k in range(4)}
    parts["S"] = trapezoid(90.0, 30.0)
    free = nest(parts, sheet, 2.0)
    assert free.n_sheets == 1
    assert {p.part: p.angle_deg for p in free.placements}["S"] in (90.0, 270.0)
    kept = nest(parts, sheet, 2.0, grain=True)
    assert check_layout(kept, parts) == []
    assert _across(kept) == []
    assert kept.n_sheets == 2


@settings(max_examples=20, deadline=None)
@given(parts=part_sets(), spacing=st.floats(0.0, 8.0), seed=st.integers(0, 3))
def test_random_sets_nest_validly_along_the_grain(parts, spacing, seed):
    sheet = SheetSpec(1200.0, 900.0, 8.0)  # every random part fits unturned
    paper = nest(parts, sheet, spacing, method="paper", grain=True)
    default = nest(parts, sheet, spacing, effort=0.25, seed=seed, grain=True)
    for layout in (paper, default):
        assert check_layout(layout, parts) == []
        assert _across(layout) == []
        assert len(layout.placements) == len(parts)
    assert default.n_sheets <= paper.n_sheets


# --- the gap filler's no-fit search ----------------------------------------------------


def _convex(draw, n_max=9):
    points = np.array(
        draw(
            st.lists(
                st.tuples(st.floats(0, 50), st.floats(0, 50)),
                min_size=3,
                max_size=n_max,
            )
        )
    )
    import shapely

    hull = shapely.MultiPoint(points).convex_hull
    if hull.geom_type != "Polygon" or hull.area < 1.0:
        return None
    return np.asarray(hull.exterior.coords)[:-1]


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_minkowski_sum_is_the_hull_of_the_pairwise_sums(data):
    import shapely

    from fabkit.fab.nest import _ccw, _minkowski_sum

    a, b = _convex(data.draw), _convex(data.draw)
    if a is None or b is None:
        return
    # either orientation and any start vertex
    if data.draw(st.booleans()):
        a = a[::-1]
    a = np.roll(a, data.draw(st.integers(0, len(a) - 1)), axis=0)
    got = shapely.Polygon(_minkowski_sum(_ccw(a), _ccw(b)))
    want = shapely.MultiPoint((a[:, None] + b[None]).reshape(-1, 2)).convex_hull
    assert got.is_valid
    assert got.symmetric_difference(want).area <= 1e-6 * want.area


def test_minkowski_sum_with_an_edge_that_falls_by_a_denormal():
    """Found by hypothesis: (0, 5e-324) -> (2, 0) falls, so (2, 0) is the lowest
    vertex, yet the edge's angle rounds to 0 and sorted it first."""
    import shapely

    from fabkit.fab.nest import _ccw, _minkowski_sum

    a = np.array([[0.0, 0.0], [0.0, 1.0], [2.0, 0.0]])
    b = np.array([[0.0, 1.0], [0.0, 5e-324], [2.0, 0.0]])
    got = shapely.Polygon(_minkowski_sum(_ccw(a), _ccw(b)))
    want = shapely.Polygon([(0.0, 0.0), (4.0, 0.0), (0.0, 2.0)])  # hull of the sums
    assert got.is_valid
    assert got.symmetric_difference(want).area <= 1e-9


def test_minkowski_sum_whose_running_sum_would_overshoot_its_start():
    """Found by hypothesis: adding up the sorted edges ended the turn 3.6e-15 right
    of where it began, and the last edge folded back over the first (invalid)."""
    import shapely

    from fabkit.fab.nest import _ccw, _minkowski_sum

    a = np.array([[0.0, 0.0], [0.0, 1.0], [25.721733868485057, 0.0]])
    b = np.array([[0.0, 0.0], [0.0, 1.175494351e-38], [1.0, 1.0], [7.0, 0.0]])
    got = shapely.Polygon(_minkowski_sum(_ccw(a), _ccw(b)))
    want = shapely.MultiPoint((a[:, None] + b[None]).reshape(-1, 2)).convex_hull
    assert got.is_valid, shapely.is_valid_reason(got)
    assert got.symmetric_difference(want).area <= 1e-9 * want.area


def test_a_disk_finds_the_pocket_that_no_corner_fits():
    import shapely

    from fabkit.fab.nest import _find_spot, _Work

    def rect(x0, y0, x1, y1):
        return shapely.box(x0, y0, x1, y1)

    usable = rect(0, 0, 100, 100)
    # four plates leave a 40 x 40 pocket in the middle (36 x 36 with the spacing)
    placed = [rect(0, 0, 100, 30), rect(0, 70, 100, 100), rect(0, 30, 30, 70)]
    placed.append(rect(70, 30, 100, 70))
    round_part = disk(34.0, n=64) + 17.0
    spot = _find_spot(round_part, {0: placed}, usable, 2.0, 1, _Work(1e9))
    assert spot is not None
    _, angle, x, y = spot
    moved = shapely.Polygon(Placement("D", 0, angle, x, y).apply(round_part))
    assert usable.contains(moved)
    assert min(moved.distance(p) for p in placed) >= 2.0
    # a disk 2 mm too wide for the pocket finds nothing
    assert _find_spot(disk(38.0, n=64), {0: placed}, usable, 2.0, 1, _Work(1e9)) is None


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_any_spot_the_no_fit_search_finds_is_inside_and_clear(data):
    import shapely

    from fabkit.fab.nest import _no_fit_spot

    usable = shapely.box(5, 5, 205, 155)
    placed = []
    for _ in range(data.draw(st.integers(0, 6))):
        shape = _convex(data.draw)
        if shape is None:
            continue
        at = np.array([data.draw(st.floats(0, 160)), data.draw(st.floats(0, 110))])
        poly = shapely.Polygon(shape + at)
        if all(poly.distance(p) >= 3.0 for p in placed):
            placed.append(poly)
    part = _convex(data.draw)
    if part is None:
        return
    spot = _no_fit_spot(part, placed, usable, 3.0)
    if spot is None:
        return
    moved = shapely.Polygon(part + np.array(spot))
    assert usable.buffer(1e-6).contains(moved)
    assert all(moved.distance(p) >= 3.0 for p in placed)


@pytest.mark.parametrize("method", ["paper", "maxrects"])
def test_a_part_only_the_default_fits_points_to_the_default(method):
    # the paper's heuristic refused 14 parts the default nests and advised larger
    # sheets
    a = np.radians(25.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    bar = np.array([[0.0, 0.0], [300.0, 0.0], [300.0, 30.0], [0.0, 30.0]]) @ rot.T
    sheet = SheetSpec(340.0, 60.0, 10.0)
    with pytest.raises(NestingError) as err:
        nest({"B1": bar}, sheet, 6.0, method=method)
    assert "--nesting default turns each part to its flattest side" in str(err.value)
    assert nest({"B1": bar}, sheet, 6.0).n_sheets == 1


@settings(max_examples=25, deadline=None)
@given(st.floats(60.0, 300.0), st.sampled_from(["paper", "maxrects", "default"]))
def test_a_part_exactly_as_long_as_the_usable_side_fits(width, method):
    # boxes rounded up and the sheet rounded down on the packers' 0.01 mm grid
    # refused a 100.004 mm part on a 100.004 mm usable width ("R (100.0 x 30.0 mm);
    # the usable sheet area is 100.004 x 50 mm")
    bar = np.array([[0.0, 0.0], [width, 0.0], [width, 30.0], [0.0, 30.0]])
    parts = {"B1": bar, "B2": bar + 500.0}
    layout = nest(parts, SheetSpec(width + 20.0, 70.0, 10.0), 8.0, method=method)
    assert check_layout(layout, parts) == []
    assert layout.n_sheets == 2


def test_chained_strips_hold_every_beam_once_within_the_strip_and_apart():
    import itertools

    import shapely

    from fabkit.fab import nest as nest_module

    rng = np.random.default_rng(7)
    parts = {}
    for i in range(120):
        length, height = rng.uniform(50.0, 190.0), rng.uniform(36.0, 42.0)
        left, right = height * np.tan(np.radians(rng.uniform(-40.0, 40.0, 2)))
        parts[f"B{i}"] = np.array(
            [[0.0, 0.0], [length, 0.0], [length + right, height], [-left, height]]
        )
    singles = [nest_module._single(pid, p) for pid, p in parts.items()]
    strips = nest_module._chains(singles, 6.0, 580.0, dissolve=100.0)
    members = [m.part for s in strips for m in s.members]
    assert sorted(members) == sorted(parts)
    assert all(s.width <= 580.0 + 1e-9 for s in strips)
    for s in strips:
        polys = [shapely.Polygon(p) for p in s.polygons]
        for a, b in itertools.combinations(polys, 2):
            assert a.distance(b) >= 6.0 - 1e-6
    # chained by their best interlocks first: no longer in all than first fit
    greedy = nest_module._strips(singles, 6.0, 580.0)
    assert sum(s.width + 6.0 for s in strips) <= sum(s.width + 6.0 for s in greedy)


def test_chained_strips_of_rectangles_are_the_first_fit_strips():
    from fabkit.fab import nest as nest_module

    rng = np.random.default_rng(3)
    singles = [
        nest_module._single(f"R{i}", np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]))
        for i, (w, h) in enumerate(rng.uniform([30.0, 20.0], [200.0, 60.0], (60, 2)))
    ]
    chained = nest_module._chains(singles, 0.0, 300.0, dissolve=100.0)
    greedy = nest_module._strips(singles, 0.0, 300.0)
    assert [s.members for s in chained] == [s.members for s in greedy]
