"""Hand-checked cases of the tool-radius compensation: fabkit.fab.offset."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import LinearRing, Polygon

from fabkit.errors import InvalidInputError
from fabkit.fab.offset import circle_path_radius, oriented, tool_path
from fabkit.fab.part import signed_area

SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


def closed(path: np.ndarray) -> np.ndarray:
    return np.vstack([path, path[:1]])


def segment_lengths(path: np.ndarray) -> np.ndarray:
    return np.hypot(*np.diff(closed(path), axis=0).T)


def distances(path: np.ndarray, ring: np.ndarray, per_mm: int = 2000) -> np.ndarray:
    """Distances to the ring of points spaced 1/per_mm along every segment."""
    c = closed(path)
    points = [
        a
        + np.linspace(0, 1, max(2, int(np.hypot(*(b - a)) * per_mm)))[:, None] * (b - a)
        for a, b in itertools.pairwise(c)
    ]
    return shapely.distance(shapely.points(np.concatenate(points)), LinearRing(ring))


def segment_minimum(path: np.ndarray, ring: np.ndarray) -> float:
    c = closed(path)
    lines = shapely.linestrings(np.stack([c[:-1], c[1:]], axis=1))
    return float(shapely.distance(lines, LinearRing(ring)).min())


# -- a square ----------------------------------------------------------------------------


def test_square_outside_straight_edges_at_r_and_arcs_at_the_corners():
    r, tol = 1.0, 0.01
    [path] = tool_path(SQUARE, r, outside=True, tolerance_mm=tol)
    step = (math.pi / 2) / math.ceil(
        (math.pi / 2) / (2 * math.acos(r / (r + 0.8 * tol)))
    )
    lengths = segment_lengths(path)
    # four straight runs along the sides, exactly r out; each runs on past the corner
    # to the first arc vertex, r tan(step / 2) further (the arc's first side is tangent)
    long_runs = np.flatnonzero(lengths > 9.0)
    assert len(long_runs) == 4
    np.testing.assert_allclose(
        lengths[long_runs], 10.0 + 2 * r * math.tan(step / 2), atol=1e-12
    )
    c = closed(path)
    for k in long_runs:
        a, b = c[k], c[k + 1]
        fixed = int(np.argmin(np.abs(b - a)))  # the coordinate that stays put
        assert a[fixed] == pytest.approx(b[fixed], abs=1e-12)
        assert min(abs(a[fixed] + r), abs(a[fixed] - 10.0 - r)) < 1e-12
    # the rest are arcs round the corners: 90 degrees in equal steps of at most
    # 2 acos(r / (r + 0.8 tol)), corners at most r + tol out, chords no closer than r
    per_corner = round((math.pi / 2) / step)
    assert len(path) == 4 * per_corner
    corner_dist = np.min(np.hypot(*(path[:, None, :] - SQUARE[None]).T), axis=0)
    on_arcs = corner_dist > r + 1e-9
    assert on_arcs.all()  # the tangent points, collinear with the runs, are gone
    assert corner_dist.max() <= r + tol
    d = distances(path, SQUARE)
    assert d.min() >= r - 1e-12
    assert d.max() <= r + tol
    assert segment_minimum(path, SQUARE) >= r - 1e-12
    assert signed_area(path) > 0  # tool_path returns counter-clockwise paths


def test_square_inside_is_the_smaller_square():
    [path] = tool_path(SQUARE, 1.5, outside=False)
    assert len(path) == 4
    np.testing.assert_allclose(np.sort(path[:, 0]), [1.5, 1.5, 8.5, 8.5], atol=1e-12)
    np.testing.assert_allclose(np.sort(path[:, 1]), [1.5, 1.5, 8.5, 8.5], atol=1e-12)


def test_either_orientation_and_a_repeated_first_point_give_the_same_path():
    [a] = tool_path(SQUARE, 1.0, outside=True)
    [b] = tool_path(SQUARE[::-1], 1.0, outside=True)
    [c] = tool_path(closed(SQUARE), 1.0, outside=True)
    for other in (b, c):
        assert Polygon(a).symmetric_difference(Polygon(other)).area < 1e-9


# -- a triangle with an acute corner -----------------------------------------------------

TRIANGLE = np.array([[0.0, 0.0], [20.0, 0.0], [10.0, 3.0]])  # 16.7 deg at the origin


def test_triangle_inside_is_the_triangle_shrunk_about_its_incentre():
    r = 0.5
    a, b, c = TRIANGLE
    la, lb, lc = np.hypot(*(b - c)), np.hypot(*(c - a)), np.hypot(*(a - b))
    incentre = (la * a + lb * b + lc * c) / (la + lb + lc)
    inradius = Polygon(TRIANGLE).area / (0.5 * (la + lb + lc))
    expected = incentre + (TRIANGLE - incentre) * (inradius - r) / inradius
    [path] = tool_path(TRIANGLE, r, outside=False)
    assert len(path) == 3
    for corner in expected:
        assert np.min(np.hypot(*(path - corner).T)) < 1e-9
    # the tool centre in the acute corner sits r / sin(half angle) from it
    half = 0.5 * math.atan2(3.0, 10.0)
    assert np.min(np.hypot(*path.T)) == pytest.approx(r / math.sin(half), rel=1e-9)


def test_triangle_outside_rounds_the_acute_corner_without_a_spike():
    r, tol = 2.0, 0.01
    [path] = tool_path(TRIANGLE, r, outside=True, tolerance_mm=tol)
    d = distances(path, TRIANGLE)
    assert d.min() >= r - 1e-9
    assert d.max() <= r + tol
    # the arc round the origin turns through 180 - 16.7 degrees
    near_origin = path[np.hypot(*path.T) <= r + tol]
    turn = math.pi - math.atan2(3.0, 10.0)
    step = 2 * math.acos(r / (r + 0.8 * tol))
    assert len(near_origin) >= math.ceil(turn / step)
    assert np.hypot(*path.T).max() < 25.0  # no mitre spike far out


# -- sizes the tool cannot cut -----------------------------------------------------------


def test_a_hole_smaller_than_the_tool_raises_a_clear_error():
    hole = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    with pytest.raises(
        InvalidInputError, match=r"smaller than the tool \(diameter 3 mm\)"
    ) as info:
        tool_path(hole, 1.5, outside=False)
    assert "widest circle in it has diameter 2 mm" in str(info.value)
    # ValueError still catches it
    with pytest.raises(ValueError, match="smaller than the tool"):
        tool_path(hole, 1.5, outside=False)


def test_an_inside_path_splits_at_a_waist_narrower_than_the_tool():
    dumbbell = np.array(
        [[0, 0], [10, 0], [10, 4.5], [14, 4.5], [14, 0], [24, 0],
         [24, 10], [14, 10], [14, 5.5], [10, 5.5], [10, 10], [0, 10]],
        dtype=float,
    )  # fmt: skip
    paths = tool_path(dumbbell, 1.0, outside=False)
    assert len(paths) == 2
    for path in paths:
        assert Polygon(dumbbell).contains(Polygon(path))
        assert distances(path, dumbbell).min() >= 1.0 - 1e-9


def test_circle_path_radius():
    assert circle_path_radius(8.0, 3.175) == pytest.approx(2.4125, abs=1e-15)
    assert circle_path_radius(6.0, 6.0) == 0.0
    with pytest.raises(
        InvalidInputError, match=r"hole \(diameter 3 mm\) is smaller than the tool"
    ):
        circle_path_radius(3.0, 6.0)
    with pytest.raises(InvalidInputError, match="must be a number > 0"):
        circle_path_radius(-1.0, 3.0)


@pytest.mark.parametrize(
    ("ring", "radius", "match"),
    [
        (np.zeros((3, 3)), 1.0, r"must be \(n, 2\)"),
        (SQUARE[:2], 1.0, "expected >= 3"),
        (np.array([[0, 0], [1, 1], [1, 0], [0, 1]]), 1.0, "not a simple polygon"),
        (SQUARE, 0.0, "radius_mm = 0.0: must be a number > 0"),
        (SQUARE, math.nan, "radius_mm"),
    ],
)
def test_bad_input_is_refused(ring, radius, match):
    with pytest.raises(InvalidInputError, match=match):
        tool_path(ring, radius, outside=True)


# -- min_segment_mm ----------------------------------------------------------------------


def test_min_segment_merges_the_short_segments_of_a_finely_sampled_curve():
    angle = np.linspace(0, 2 * np.pi, 600, endpoint=False)
    circle = 5.0 * np.column_stack([np.cos(angle), np.sin(angle)])  # 0.052 mm sides
    r, tol = 1.0, 0.01
    for outside in (True, False):
        [fine] = tool_path(circle, r, outside=outside, tolerance_mm=tol)
        [merged] = tool_path(
            circle, r, outside=outside, tolerance_mm=tol, min_segment_mm=0.125
        )
        assert segment_lengths(fine).max() < 0.125  # every one too short
        assert segment_lengths(merged).min() >= 0.125
        assert len(merged) <= len(fine) / 3
        for path in (fine, merged):
            d = distances(path, circle)
            assert d.min() >= r - 1e-9
            assert d.max() <= r + tol
            assert segment_minimum(path, circle) >= r - 1e-9


def test_min_segment_keeps_the_short_arc_segments_the_geometry_needs():
    # a 0.1 mm tool round a square corner with 0.01 mm tolerance: chords of a circle
    # of radius 0.05 must be short to stay within the tolerance, so they stay
    r, tol = 0.05, 0.01
    [path] = tool_path(SQUARE, r, outside=True, tolerance_mm=tol, min_segment_mm=0.125)
    lengths = segment_lengths(path)
    assert lengths.min() < 0.125
    assert distances(path, SQUARE).min() >= r - 1e-9
    assert distances(path, SQUARE).max() <= r + tol
    # a looser tolerance allows longer arc segments
    [loose] = tool_path(
        SQUARE, r, outside=True, tolerance_mm=0.05, min_segment_mm=0.125
    )
    assert segment_lengths(loose).min() > lengths.min()


# -- direction ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("climb", "outside", "clockwise"),
    [
        (True, True, True),
        (False, True, False),
        (True, False, False),
        (False, False, True),
    ],
)
def test_oriented_follows_the_climb_table(climb, outside, clockwise):
    for start in (SQUARE, SQUARE[::-1]):
        run = oriented(start, climb=climb, outside=outside)
        assert (signed_area(run) < 0) == clockwise
        np.testing.assert_array_equal(run[0], start[0])
        assert run is not start


def test_climb_on_an_outline_moves_the_cutting_edge_against_the_travel():
    # tool below the bottom edge of the square, travelling -x (clockwise round it):
    # the wall is at +y; a clockwise bit's edge there moves +x, against the travel
    [path] = tool_path(SQUARE, 1.0, outside=True)
    run = oriented(path, climb=True, outside=True)
    c = closed(run)
    bottom = [
        k for k in range(len(run)) if np.allclose(c[k : k + 2, 1], -1.0) and
        abs(c[k + 1, 0] - c[k, 0]) > 9
    ]  # fmt: skip
    [k] = bottom
    travel = c[k + 1] - c[k]
    to_wall = np.array([0.0, 1.0])
    edge_velocity = np.array([to_wall[1], -to_wall[0]])  # (-z) x to_wall
    assert travel[0] < 0
    assert edge_velocity @ travel < 0


@pytest.mark.parametrize("slot_mm", [1.0, 2.0 - 1e-12, 2.0, 2.0 + 1e-12, 3.0])
@pytest.mark.parametrize("min_segment_mm", [0.0, 0.125])
def test_a_slot_about_as_wide_as_the_tool_keeps_the_distances(slot_mm, min_segment_mm):
    # a U: two prongs 10 mm long with a slot between them, tool diameter 2 mm
    u = np.array(
        [[0, 0], [6 + slot_mm, 0], [6 + slot_mm, 13], [3 + slot_mm, 13],
         [3 + slot_mm, 3], [3, 3], [3, 13], [0, 13]],
        dtype=float,
    )  # fmt: skip
    r, tol = 1.0, 0.01
    [path] = tool_path(
        u, r, outside=True, tolerance_mm=tol, min_segment_mm=min_segment_mm
    )
    d = distances(path, u)
    assert d.min() >= r - 1e-9
    assert d.max() <= r + tol
    assert segment_minimum(path, u) >= r - 1e-9
    x, y = path.T
    in_slot = (x > 3) & (x < 3 + slot_mm) & (y > 3.5) & (y < 12)
    if abs(slot_mm - 2.0) > 1e-6:  # at exactly 2r it may or may not go in and back
        assert in_slot.any() == (slot_mm > 2.0)
