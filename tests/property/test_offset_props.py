"""Properties of the tool-radius compensation: fabkit.fab.offset.

For random simple polygons (star-shaped, convex, combs with reflex corners, polygons
with holes) and tool radii 0.05-5 mm, every tool path keeps the tool centre between r
and r + tolerance from the ring along every segment: the lower bound exactly per
segment (``shapely.distance`` of a segment), both bounds on points sampled densely
along every segment. A control test shows that plain ``buffer(r)`` breaks the lower
bound, so the checks can see a gouge.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import LinearRing, Polygon

from fabkit.errors import InvalidInputError
from fabkit.fab.offset import oriented, tool_path
from fabkit.fab.part import signed_area

LOWER_SLACK_MM = 1e-6

radii = st.floats(0.05, 5.0)
tolerances = st.sampled_from([0.01, 0.01, 0.002, 0.05])
min_segments = st.sampled_from([0.0, 0.0, 0.125])


def at_most(n: int) -> settings:
    """The profile's example count, but no more than ``n`` (for the slower tests)."""
    return settings(max_examples=min(settings().max_examples, n), deadline=None)


# -- random polygons ---------------------------------------------------------------------


@st.composite
def star_polygons(draw, max_size_mm: float = 20.0) -> np.ndarray:
    """Star-shaped about the origin: increasing angles (gaps < pi), random radii."""
    n = draw(st.integers(3, 24))
    gaps = np.array(draw(st.lists(st.floats(0.05, 1.0), min_size=n, max_size=n)))
    angles = np.cumsum(gaps) / gaps.sum() * 2 * np.pi
    assume(np.max(np.diff(np.append(0.0, angles))) < 0.9 * np.pi)
    lo = draw(st.floats(0.05 * max_size_mm, 0.5 * max_size_mm))
    radii_mm = np.array(
        draw(st.lists(st.floats(lo, max_size_mm), min_size=n, max_size=n))
    )
    ring = radii_mm[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    assume(Polygon(ring).is_valid)
    return ring


@st.composite
def convex_polygons(draw) -> np.ndarray:
    pts = np.array(
        draw(
            st.lists(
                st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
                min_size=3,
                max_size=30,
            )
        )
    )
    hull = shapely.MultiPoint(pts).convex_hull
    assume(hull.geom_type == "Polygon" and hull.area > 1.0)
    return np.asarray(hull.exterior.coords)[:-1]


@st.composite
def comb_polygons(draw) -> np.ndarray:
    """A base bar with teeth on top: many reflex corners and slots of any width."""
    n_teeth = draw(st.integers(1, 6))
    widths = draw(st.lists(st.floats(0.2, 6), min_size=n_teeth, max_size=n_teeth))
    gaps = draw(st.lists(st.floats(0.1, 6), min_size=n_teeth, max_size=n_teeth))
    heights = draw(st.lists(st.floats(0.2, 12), min_size=n_teeth, max_size=n_teeth))
    base = draw(st.floats(0.3, 6))
    x = 0.0
    top = []
    for width, gap, height in zip(widths, gaps, heights, strict=True):
        top += [(x, base + height), (x + width, base + height), (x + width, base)]
        x += width + gap
        top.append((x, base))
    top[-1] = (x - gaps[-1], base)  # the last tooth ends the bar
    end = x - gaps[-1]
    ring = [(0.0, 0.0), (end, 0.0), *reversed(top), (0.0, base)]
    ring = np.array(ring)
    keep = np.hypot(*(np.roll(ring, -1, axis=0) - ring).T) > 0
    ring = ring[keep]
    angle = draw(st.floats(0, 2 * np.pi))
    c, s = math.cos(angle), math.sin(angle)
    ring = ring @ np.array([[c, s], [-s, c]])
    assume(Polygon(ring).is_valid)
    return ring


@st.composite
def polygons_with_holes(draw) -> tuple[np.ndarray, list[np.ndarray]]:
    shell = draw(star_polygons(max_size_mm=30.0))
    outer = Polygon(shell)
    holes = []
    for _ in range(draw(st.integers(1, 3))):
        hole = draw(star_polygons(max_size_mm=draw(st.floats(1.0, 6))))
        centre = (draw(st.floats(-15, 15)), draw(st.floats(-15, 15)))
        holes.append(hole + centre)
    polygon = Polygon(shell, holes)
    assume(polygon.is_valid and all(outer.contains(Polygon(h)) for h in holes))
    return shell, holes


any_rings = st.one_of(star_polygons(), convex_polygons(), comb_polygons())


# -- the checks --------------------------------------------------------------------------


def segments(path: np.ndarray) -> list[shapely.LineString]:
    closed = np.vstack([path, path[:1]])
    return list(shapely.linestrings(np.stack([closed[:-1], closed[1:]], axis=1)))


def dense_samples(path: np.ndarray, spacing_mm: float) -> np.ndarray:
    """Points along every segment of the closed path, both ends included."""
    closed = np.vstack([path, path[:1]])
    out = []
    for a, b in itertools.pairwise(closed):
        n = max(2, math.ceil(np.hypot(*(b - a)) / spacing_mm) + 1)
        out.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    return np.concatenate(out)


def distance_range(
    path: np.ndarray, boundary, spacing_mm: float
) -> tuple[float, float]:
    """(exact minimum over the segments, maximum over dense samples) to ``boundary``."""
    exact_min = float(shapely.distance(segments(path), boundary).min())
    samples = shapely.points(dense_samples(path, spacing_mm))
    dist = shapely.distance(samples, boundary)
    return min(exact_min, float(dist.min())), float(dist.max())


def enclosed(path: np.ndarray) -> shapely.Geometry:
    """The region the path encloses; the path must not cross itself.

    It is a simple ring, except where a slot is exactly as wide as the tool (to
    rounding): there it may run in and back, touching itself but adding no area.
    """
    if LinearRing(path).is_simple:
        return Polygon(path)
    region = shapely.make_valid(Polygon(path))
    assert abs(abs(signed_area(path)) - region.area) <= 1e-9 * max(1.0, region.area)
    return region


def check_paths(paths, ring, r, tol, outside, boundary=None) -> None:
    boundary = LinearRing(ring) if boundary is None else boundary
    region = Polygon(ring)
    spacing = min(tol, r) / 4
    for path in paths:
        assert path.shape == (len(path), 2)
        assert len(path) >= 3
        assert not np.array_equal(path[0], path[-1])
        inner = enclosed(path)
        lo, hi = distance_range(path, boundary, spacing)
        assert lo >= r - LOWER_SLACK_MM, f"gouge: {r - lo:.3g} mm"
        assert hi <= r + tol, f"too far: {hi - r:.4g} mm > tolerance {tol}"
        if outside:
            assert inner.contains(region)
        else:
            assert region.contains(inner)
    if outside:
        assert len(paths) == 1
    else:
        for i, p in enumerate(paths):
            for q in paths[i + 1 :]:
                assert not enclosed(p).intersects(enclosed(q))


def widest_circle_radius(polygon: Polygon, tolerance: float) -> float:
    """Radius of the largest circle inside ``polygon`` (GEOS, within ``tolerance``)."""
    with np.errstate(all="ignore"):  # GEOS's search sets spurious flags on slivers
        return shapely.maximum_inscribed_circle(polygon, tolerance).length


def is_collapsed(path: np.ndarray) -> bool:
    """Whether the path encloses (almost) nothing, so both walls are equally near."""
    inner = Polygon(path)
    return inner.area < 1e-6 or widest_circle_radius(inner, 1e-3) < 0.01


def inside_or_too_small(ring, r, tol, min_seg=0.0):
    try:
        return tool_path(
            ring, r, outside=False, tolerance_mm=tol, min_segment_mm=min_seg
        )
    except InvalidInputError as err:
        message = str(err)
    assert "smaller than the tool" in message
    widest = widest_circle_radius(Polygon(ring), 1e-4)
    assert widest <= r + tol  # a real inscribed circle, so no path could fit
    return None


# -- properties --------------------------------------------------------------------------


@at_most(120)
@given(
    ring=any_rings, r=radii, tol=tolerances, min_seg=min_segments, flip=st.booleans()
)
def test_outside_path_keeps_distance(ring, r, tol, min_seg, flip):
    ring = ring[::-1] if flip else ring
    paths = tool_path(ring, r, outside=True, tolerance_mm=tol, min_segment_mm=min_seg)
    check_paths(paths, ring, r, tol, outside=True)


@at_most(120)
@given(
    ring=any_rings, r=radii, tol=tolerances, min_seg=min_segments, flip=st.booleans()
)
def test_inside_path_keeps_distance(ring, r, tol, min_seg, flip):
    ring = ring[::-1] if flip else ring
    paths = inside_or_too_small(ring, r, tol, min_seg)
    if paths is not None:
        check_paths(paths, ring, r, tol, outside=False)


@at_most(60)
@given(shape=polygons_with_holes(), r=st.floats(0.05, 2.0), tol=tolerances)
def test_part_with_holes_keeps_distance_to_every_edge(shape, r, tol):
    shell, holes = shape
    part = Polygon(shell, holes)
    paths = tool_path(shell, r, outside=True, tolerance_mm=tol)
    check_paths(paths, shell, r, tol, outside=True)
    assert distance_range(paths[0], part.boundary, r)[0] >= r - LOWER_SLACK_MM
    for hole in holes:
        hole_paths = inside_or_too_small(hole, r, tol)
        if hole_paths is None:
            continue
        check_paths(hole_paths, hole, r, tol, outside=False)
        for path in hole_paths:
            lo, _ = distance_range(path, part.boundary, r)
            assert lo >= r - LOWER_SLACK_MM
            assert not enclosed(path).intersects(part)  # cuts only the hole


@at_most(100)
@given(
    ring=any_rings,
    r=radii,
    climb=st.booleans(),
    outside=st.booleans(),
)
def test_orientation_rules(ring, r, climb, outside):
    paths = (
        tool_path(ring, r, outside=True)
        if outside
        else inside_or_too_small(ring, r, 0.01)
    )
    assume(paths)
    boundary = LinearRing(ring)
    for path in paths:
        run = oriented(path, climb=climb, outside=outside)
        # the table: outside climb is clockwise, inside climb counter-clockwise
        assert (signed_area(run) < 0) == (climb == outside)
        assert np.array_equal(run[0], path[0])
        assert {tuple(p) for p in run} == {tuple(p) for p in path}
        if is_collapsed(run):
            continue  # an inside path round a slot as wide as the tool: no side
        # the physics: clockwise spindle, cutting edge at the wall moves against the
        # travel in climb milling, with it in conventional milling
        travel = np.roll(run, -1, axis=0) - run
        middle = run + 0.5 * travel
        wall = shapely.get_coordinates(
            shapely.line_interpolate_point(
                boundary, shapely.line_locate_point(boundary, shapely.points(middle))
            )
        )
        to_wall = wall - middle
        to_wall /= np.hypot(*to_wall.T)[:, None]
        edge_velocity = np.column_stack([to_wall[:, 1], -to_wall[:, 0]])  # (-z) x u
        cosine = np.sum(edge_velocity * travel, axis=1) / np.hypot(*travel.T)
        length = np.hypot(*travel.T)
        # weigh by length: a few short merged segments may meet the wall obliquely
        climbing = np.sum(length[cosine < 0]) / np.sum(length)
        assert climbing > 0.99 if climb else climbing < 0.01


@at_most(60)
@given(ring=any_rings, r=radii)
def test_plain_shapely_buffer_gouges(ring, r):
    """The checks above would fail for GEOS's buffer: its join chords cut the part.

    Every polygon has convex corners, and GEOS puts the corners of its round joins on
    the circle of radius r, so the chords between them come closer than r.
    """
    region = Polygon(ring)
    path = np.asarray(region.buffer(r).exterior.coords)[:-1]
    lo, _ = distance_range(path, region.boundary, r)
    assert lo < r - LOWER_SLACK_MM, "buffer(r) did not gouge"


@pytest.mark.parametrize("quad_segs", [4, 8, 16, 64])
def test_plain_buffer_gouges_a_square_by_the_chord_sagitta(quad_segs):
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    r = 2.0
    buffered = Polygon(square).buffer(r, quad_segs=quad_segs)
    path = np.asarray(buffered.exterior.coords)[:-1]
    lo, _ = distance_range(path, LinearRing(square), 0.01)
    expected = r * (1 - math.cos(math.pi / (4 * quad_segs)))  # 90 deg in quad_segs
    assert r - lo == pytest.approx(expected, rel=1e-6)
    assert r - lo > LOWER_SLACK_MM
    corrected = tool_path(square, r, outside=True)
    assert distance_range(corrected[0], LinearRing(square), 0.01)[0] >= r - 1e-9
