"""Tests of fabkit.fab.labels: Hershey text strokes sized by cap height, and placement."""

import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, Polygon

from fabkit.errors import InvalidInputError
from fabkit.fab import labels
from fabkit.fab.labels import (
    _CHORD,
    _EPSILON_MM,
    place_label,
    text_size,
    text_strokes,
)

LABEL_TEXT = st.text(alphabet="ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 -", max_size=12)
CAP_MM = st.floats(min_value=0.5, max_value=50.0, allow_nan=False)

BEAM = np.array([[0.0, 0.0], [160.0, 0.0], [150.0, 24.0], [10.0, 24.0]])
BEAM_HOLES = [(15.0, 12.0, 3.0), (145.0, 12.0, 3.0)]


def ink(strokes):
    return np.vstack(strokes)


def test_cap_height_is_the_height_of_h_not_the_font_body():
    strokes = text_strokes("H", 10.0)
    points = ink(strokes)
    assert points[:, 1].min() == 0.0
    assert points[:, 1].max() == pytest.approx(10.0, abs=1e-12)
    # the package's own normalisation, from cap line to descender line, gives 75 %
    from HersheyFonts import HersheyFonts

    font = HersheyFonts()
    font.load_default_font(labels.FONT_NAME)
    font.normalize_rendering(10.0)
    y = [p[1] for s in font.strokes_for_text("H") for p in s]
    assert max(y) - min(y) == pytest.approx(7.5)


def test_strokes_are_joined_polylines_in_float64():
    strokes = text_strokes("O", 5.0)
    assert len(strokes) == 1  # the O is one closed stroke, not 20 segments
    assert strokes[0].dtype == np.float64
    assert strokes[0].shape[1] == 2
    assert len(strokes[0]) > 10
    assert np.allclose(strokes[0][0], strokes[0][-1])
    assert len(text_strokes("H", 5.0)) == 3


def test_text_starts_at_x_zero_and_descenders_go_below_the_baseline():
    for text in ("B-017", " J1", "gjpqy"):
        assert ink(text_strokes(text, 4.0))[:, 0].min() == pytest.approx(0.0)
    width, _, descender = text_size("gy", 7.0)
    assert width > 0
    assert descender == pytest.approx(7.0 / 3.0)  # 7 font units below, cap is 21
    assert text_size("HH", 7.0)[2] == 0.0
    assert text_size("   ", 7.0) == (0.0, 0.0, 0.0)
    assert text_strokes("", 7.0) == []


@given(text=LABEL_TEXT, cap=CAP_MM)
def test_capitals_are_exactly_cap_height_tall(text, cap):
    strokes = text_strokes("H" + text, cap)
    y = ink(strokes)[:, 1]
    assert abs(y.max() - cap) < 1e-9
    width, height, descender = text_size("H" + text, cap)
    assert abs(height - cap) < 1e-9
    # capitals, digits and '-' stand on the baseline; only the tail of Q dips below
    assert descender == pytest.approx(2.0 / 21.0 * cap if "Q" in text else 0.0)
    assert abs(y.min() + descender) < 1e-9
    assert width == pytest.approx(ink(strokes)[:, 0].max())


@given(text=LABEL_TEXT.filter(lambda t: t.strip()), extra=LABEL_TEXT, cap=CAP_MM)
def test_width_grows_with_the_text(text, extra, cap):
    width = text_size(text, cap)[0]
    assert text_size(text + "H" + extra, cap)[0] > width
    assert text_size(text, 2 * cap)[0] == pytest.approx(2 * width)


def test_a_character_the_font_lacks_is_named():
    with pytest.raises(ValueError, match=r"'é' \(U\+00E9\)"):
        text_strokes("Bé1", 5.0)
    with pytest.raises(InvalidInputError, match="cap_height"):
        text_strokes("B1", 0.0)


def assert_placed_clear(strokes, outline, holes, clearance):
    polygon = Polygon(outline)
    for stroke in strokes:
        line = LineString(stroke)
        assert line.within(polygon)
        assert line.distance(polygon.exterior) >= clearance - 1e-9
        for x, y, r in holes:
            assert line.distance(Point(x, y)) >= r + clearance - 1e-9


def test_label_is_centred_on_a_beam_between_its_holes():
    placed = place_label("B17", BEAM, BEAM_HOLES, 10.0, 3.0, 2.0)
    assert placed is not None
    strokes, cap = placed
    assert cap == 10.0
    assert len(strokes) == len(text_strokes("B17", 10.0))
    points = ink(strokes)
    assert (points[:, 0].min() + points[:, 0].max()) / 2 == pytest.approx(80.0)
    assert (points[:, 1].min() + points[:, 1].max()) / 2 == pytest.approx(12.0)
    assert_placed_clear(strokes, BEAM, BEAM_HOLES, 2.0)


def test_label_shrinks_in_ten_percent_steps_to_fit():
    # 20 mm of the beam's 24 are free across; "B17" has no descender
    strokes, cap = place_label("B17", BEAM, BEAM_HOLES, 30.0, 3.0, 2.0)
    assert cap == pytest.approx(30.0 * 0.9**4)  # 19.683 mm; 21.87 mm does not fit
    assert place_label("B17", BEAM, BEAM_HOLES, cap / 0.9, cap / 0.9, 2.0) is None
    assert_placed_clear(strokes, BEAM, BEAM_HOLES, 2.0)
    # the smallest size is tried even when it is not a 10 % step
    assert place_label("B17", BEAM, BEAM_HOLES, 30.0, 20.0, 2.0) is None
    assert place_label("B17", BEAM, BEAM_HOLES, 30.0, 19.9, 2.0)[1] == 19.9


def test_label_moves_away_from_a_hole_in_the_middle():
    holes = [(80.0, 12.0, 4.0)]
    strokes, cap = place_label("B17", BEAM, holes, 8.0, 3.0, 1.5)
    assert cap == 8.0
    assert_placed_clear(strokes, BEAM, holes, 1.5)
    x = ink(strokes)[:, 0]
    assert x.min() > 80.0 + 4.0 + 1.5 or x.max() < 80.0 - 4.0 - 1.5


def test_shapely_keepouts_and_line_width_count():
    keepout = Polygon([(60, 0), (100, 0), (100, 24), (60, 24)])
    strokes, _ = place_label("D3", BEAM, [keepout], 8.0, 3.0, 1.0, line_width=0.4)
    for stroke in strokes:
        assert LineString(stroke).distance(keepout) >= 1.2 - 1e-9


def test_none_when_the_part_is_too_small():
    tiny = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 3.0], [0.0, 3.0]])
    assert place_label("B123", tiny, [], 5.0, 2.0, 1.0) is None
    assert place_label("B1", BEAM, [], 5.0, 2.0, 20.0) is None  # clearance eats it


def test_place_label_checks_its_arguments():
    with pytest.raises(InvalidInputError, match="min_cap_height"):
        place_label("B1", BEAM, [], 3.0, 5.0, 1.0)
    with pytest.raises(InvalidInputError, match="outline"):
        place_label("B1", BEAM[:2], [], 5.0, 2.0, 1.0)
    with pytest.raises(InvalidInputError, match="keepouts"):
        place_label("B1", BEAM, ["hole"], 5.0, 2.0, 1.0)


@st.composite
def trapezoid_with_holes(draw):
    length = draw(st.floats(40.0, 300.0))
    width = draw(st.floats(4.0, 40.0))
    slant = draw(st.floats(0.0, min(0.3 * length, 30.0)))
    outline = np.array(
        [[0.0, 0.0], [length, 0.0], [length - slant, width], [slant, width]]
    )
    radius = draw(st.floats(1.0, min(width / 4, (length - 2 * slant) / 5)))
    xs = draw(
        st.lists(st.floats(slant + 2 * radius, length - slant - 2 * radius), max_size=4)
    )
    holes = [(x, width / 2, radius) for x in xs]
    return outline, holes


def box_fits_somewhere(outline, holes, clearance, size):
    """Brute force: does a box of ``size`` fit in the allowed region on a fine grid?

    The region is the one place_label works in: its buffers are enlarged by _CHORD so
    that their chords keep the whole clearance, and the box keeps _EPSILON_MM off the
    edge; with the exact clearance a box may fit that place_label rightly refuses.
    """
    width, height, descender = size
    grow = _CHORD * (1.0 + 1e-9)
    allowed = Polygon(outline).buffer(-clearance * grow - _EPSILON_MM, quad_segs=64)
    for x, y, r in holes:
        allowed = allowed.difference(
            Point(x, y).buffer((r + clearance) * grow + _EPSILON_MM, quad_segs=64)
        )
    if allowed.is_empty:
        return False
    x0, y0, x1, y1 = allowed.bounds
    xs, ys = np.meshgrid(
        np.arange(x0, x1 - width, 0.5), np.arange(y0, y1 - height - descender, 0.25)
    )
    boxes = shapely.box(xs, ys, xs + width, ys + height + descender).ravel()
    return bool(shapely.within(boxes, allowed).any())


@given(part=trapezoid_with_holes(), text=LABEL_TEXT, clearance=st.floats(0.0, 3.0))
def test_placed_label_lies_inside_and_clear(part, text, clearance):
    outline, holes = part
    placed = place_label("B" + text, outline, holes, 12.0, 2.0, clearance)
    if placed is None:  # then the text's box fits nowhere at the smallest size
        assert not box_fits_somewhere(
            outline, holes, clearance, text_size("B" + text, 2.0)
        )
        return
    strokes, cap = placed
    assert 2.0 <= cap <= 12.0
    assert_placed_clear(strokes, outline, holes, clearance)


def shapely_free_intervals(allowed, y_low, y_high):
    """Reference for labels._free_intervals: the band minus the region, by shapely."""
    x_min, _, x_max, _ = allowed.bounds
    band = shapely.box(x_min - 1.0, y_low, x_max + 1.0, y_high)
    blocked = sorted(
        (g.bounds[0], g.bounds[2]) for g in shapely.get_parts(band.difference(allowed))
    )
    free, start = [], x_min - 1.0
    for low, high in blocked:
        if low > start:
            free.append((start, low))
        start = max(start, high)
    return free  # the band's right end is outside the region, so blocked too


@given(
    part=trapezoid_with_holes(),
    clearance=st.floats(0.0, 3.0),
    bands=st.lists(st.tuples(st.floats(0.0, 1.0), st.floats(1e-3, 1.0)), max_size=12),
)
def test_free_intervals_match_the_shapely_difference(part, clearance, bands):
    # bands as place_label makes them: of some height, strictly inside the region's
    # bounds (on a band of no height, shapely's difference has nothing to say)
    outline, holes = part
    allowed = Polygon(outline).buffer(-clearance)
    for x, y, r in holes:
        allowed = allowed.difference(Point(x, y).buffer(r + clearance))
    if allowed.is_empty:
        return
    _, y_min, _, y_max = allowed.bounds
    inside = (y_max - y_min) * (1.0 - 2e-6)
    low = np.array([y_min + 1e-6 * (y_max - y_min) + a * inside for a, _ in bands])
    high = np.minimum(low + np.array([h for _, h in bands]) * inside, y_max - 1e-9)
    free = labels._free_intervals(labels._boundary_edges(allowed), low, high)
    for got, y0, y1 in zip(free, low, high, strict=True):
        want = shapely_free_intervals(allowed, y0, y1)
        assert got.shape == (len(want), 2)
        assert np.allclose(got, np.reshape(want, (-1, 2)), rtol=0, atol=1e-9)


@given(
    part=trapezoid_with_holes(),
    text=st.text(alphabet="BJ0123456789 ", min_size=1, max_size=10),
    above=st.floats(0.0, 30.0),
)
def test_above_leaves_out_the_smaller_sizes_only(part, text, above):
    """With ``above``, the size found is the one found without it, if it is larger."""
    outline, holes = part
    plain = place_label(text, outline, holes, 30.0, 1.0, 1.0)
    floored = place_label(text, outline, holes, 30.0, 1.0, 1.0, above=above)
    if plain is None or plain[1] <= above:
        assert floored is None
    else:
        assert floored is not None
        assert floored[1] == plain[1]
        assert [s.tolist() for s in floored[0]] == [s.tolist() for s in plain[0]]


@given(
    part=trapezoid_with_holes(),
    text=st.text(alphabet="BJ0123456789 ", min_size=1, max_size=10),
    clearance=st.floats(0.0, 3.0),
    cap=st.floats(3.0, 40.0),
)
def test_the_size_found_is_the_largest_on_the_ladder_that_fits(
    part, text, clearance, cap
):
    """place_label bisects the sizes; trying each from the largest down finds the same
    size and the same strokes (fitting at a size means fitting at every smaller one)."""
    outline, holes = part
    found = place_label(text, outline, holes, cap, 1.0, clearance)
    for size in labels._cap_heights(cap, 1.0):  # largest first
        alone = place_label(text, outline, holes, size, size, clearance)
        if alone is not None:
            assert found is not None
            assert found[1] == size
            assert [s.tolist() for s in found[0]] == [s.tolist() for s in alone[0]]
            return
    assert found is None


@given(
    part=trapezoid_with_holes(),
    clearance=st.floats(0.0, 3.0),
    degrees=st.floats(-90.0, 90.0),
)
def test_a_turned_room_is_the_room_of_the_turned_part(part, clearance, degrees):
    """LabelRoom.turned turns the region once made; building it on the turned part
    gives the same region, but for where the chords of the hole circles fall."""
    outline, holes = part
    room = labels.label_room(outline, holes, clearance)
    if room is None:  # the clearance leaves no room at all
        return
    turn = labels.turn_matrix(degrees)
    rebuilt = labels.label_room(
        outline @ turn,
        [(*(np.array([x, y]) @ turn), r) for x, y, r in holes],
        clearance,
    )
    turned = room.turned(degrees)
    assert np.allclose(turned.outline, outline @ turn)
    assert turned.distance == rebuilt.distance
    # a chord of a 16-segment quarter circle lies within 0.12 % of the radius of the
    # arc: that is all two builds of one circle may differ by
    slack = max((r + clearance) for _, _, r in holes) * 2.5e-3 if holes else 1e-9
    assert turned.allowed.symmetric_difference(rebuilt.allowed).area <= (
        slack * rebuilt.allowed.length
    )
    assert turned.allowed.buffer(-slack).within(rebuilt.allowed.buffer(1e-9))
