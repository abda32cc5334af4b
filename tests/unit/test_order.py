"""Travel order: known small tours, and properties of every tour visit_order returns."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabkit.errors import InvalidInputError
from fabkit.fab.order import Tour, travel_of, visit_order


def recomputed_travel(start, entries, exits, closed, tour):
    """Travel of ``tour`` rebuilt from the inputs (not from the tour's own points)."""
    here = np.asarray(start, float)
    total = 0.0
    for f, rev, v in zip(tour.order, tour.reversed, tour.entry_vertex, strict=True):
        if closed is not None and closed[f] is not None:
            assert not rev
            p = q = np.asarray(closed[f], float)[v]
        else:
            assert v == -1
            p, q = (exits[f], entries[f]) if rev else (entries[f], exits[f])
        total += math.dist(here, p)
        here = q
    return total


def is_permutation(order, n):
    return sorted(order.tolist()) == list(range(n))


# --- known cases -----------------------------------------------------------------


def test_points_on_a_line_are_visited_in_line_order():
    x = np.array([7.0, 2.0, 9.0, 0.5, 4.0, 3.0, 8.0, 1.0])
    tour = visit_order(np.c_[x, np.zeros_like(x)], start=(0.0, 0.0))
    assert tour.order.tolist() == np.argsort(x).tolist()
    assert tour.travel_mm == pytest.approx(9.0)


@pytest.mark.parametrize(("nx", "ny", "seed"), [(6, 5, 0), (10, 10, 1), (20, 15, 2)])
def test_grid_reaches_the_serpentine_length(nx, ny, seed):
    # rows 15 mm apart, 10 mm pitch along a row, start at a corner, shuffled input:
    # every leg is >= 10 mm and the path changes row at least ny - 1 times (>= 15 mm
    # each), so the serpentine's 10 (n - 1) + 5 (ny - 1) is optimal
    xs, ys = np.meshgrid(np.arange(nx) * 10.0, np.arange(ny) * 15.0)
    points = np.c_[xs.ravel(), ys.ravel()]
    points = points[np.random.default_rng(seed).permutation(len(points))]
    tour = visit_order(points, start=(0.0, 0.0), effort=4.0)
    assert tour.travel_mm == pytest.approx(10.0 * (nx * ny - 1) + 5.0 * (ny - 1))


def test_square_grid_is_close_to_the_serpentine():
    # with equal pitches ties abound and 2-opt + Or-opt can stop a few diagonals short
    xs, ys = np.meshgrid(np.arange(10) * 10.0, np.arange(10) * 10.0)
    points = np.c_[xs.ravel(), ys.ravel()]
    points = points[np.random.default_rng(3).permutation(100)]
    tour = visit_order(points, effort=4.0)
    assert 990.0 - 1e-9 <= tour.travel_mm <= 990.0 * 1.03
    assert tour.travel_mm < tour.nn_travel_mm


def test_reversible_strokes_are_flipped_and_others_are_not():
    # three vertical strokes that all run upwards; cutting the middle one downwards
    # gives a serpentine: 10 + 10 mm of travel instead of 2 x sqrt(10^2 + 20^2)
    entries = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    exits = entries + np.array([0.0, 20.0])
    tour = visit_order(entries, exits, reversible=True)
    assert tour.order.tolist() == [0, 1, 2]
    assert tour.reversed.tolist() == [False, True, False]
    assert tour.travel_mm == pytest.approx(20.0)
    fixed = visit_order(entries, exits, reversible=False)
    assert not fixed.reversed.any()
    assert fixed.travel_mm == pytest.approx(2 * math.hypot(10.0, 20.0))


def test_reversible_mask_is_per_feature():
    entries = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    exits = entries + np.array([0.0, 20.0])
    tour = visit_order(entries, exits, reversible=[True, False, True])
    assert not tour.reversed[tour.order == 1].any()
    assert tour.travel_mm == pytest.approx(
        recomputed_travel((0, 0), entries, exits, None, tour)
    )


def square(cx, cy, half=5.0):
    return np.array(
        [
            [cx - half, cy - half],
            [cx + half, cy - half],
            [cx + half, cy + half],
            [cx - half, cy + half],
        ]
    )


def test_loops_are_entered_at_the_nearest_vertex():
    loops = [square(100.0, 0.0), square(0.0, 100.0)]
    tour = visit_order(None, closed=loops, start=(0.0, 0.0))
    # from the origin: square at (0, 100) via its lower-left corner (-5, 95) is
    # 95.1 mm, the one at (100, 0) via (95, -5) is 95.1 mm too; either way each loop
    # is entered at its vertex nearest to where the tool is
    here = np.zeros(2)
    for f, v in zip(tour.order, tour.entry_vertex, strict=True):
        d = np.hypot(*(loops[f] - here).T)
        assert d[v] == pytest.approx(d.min())
        here = loops[f][v]
    assert not tour.reversed.any()
    np.testing.assert_allclose(tour.entry_points, tour.exit_points)


def test_loops_and_strokes_mixed():
    loops = [None, square(50.0, 0.0), None]
    entries = np.array([[0.0, 10.0], [0.0, 0.0], [100.0, 0.0]])
    exits = np.array([[0.0, 20.0], [0.0, 0.0], [100.0, 10.0]])
    tour = visit_order(entries, exits, closed=loops, start=(0.0, 0.0))
    assert is_permutation(tour.order, 3)
    loop_at = int(np.flatnonzero(tour.order == 1)[0])
    assert tour.entry_vertex[loop_at] >= 0
    assert (tour.entry_vertex[tour.order != 1] == -1).all()
    assert tour.travel_mm == pytest.approx(
        recomputed_travel((0, 0), entries, exits, loops, tour)
    )


def test_precedence_holes_before_outline():
    # the outline's nearest vertex is right at the start, but its holes come first
    outline = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0], [0.0, 50.0]])
    holes = [square(30.0, 25.0, 3.0), square(70.0, 25.0, 3.0)]
    closed = [outline, *holes]
    tour = visit_order(None, closed=closed, before=[(1, 0), (2, 0)])
    assert tour.order[-1] == 0
    free = visit_order(None, closed=closed)
    assert free.order[0] == 0


def test_given_order_is_kept_when_it_is_best():
    entries = np.array([[0.0, 0.0], [0.0, 10.0]])
    tour = visit_order(entries, effort=0.0)
    assert tour.order.tolist() == [0, 1]
    assert tour.travel_mm == tour.plain_travel_mm == pytest.approx(10.0)


def test_empty_and_single():
    empty = visit_order(np.zeros((0, 2)))
    assert empty.order.size == 0
    assert empty.travel_mm == 0.0
    one = visit_order([[3.0, 4.0]], [[0.0, 0.0]], reversible=True)
    assert one.order.tolist() == [0]
    assert one.reversed.tolist() == [True]  # entered at its exit, right at the start
    assert one.travel_mm == pytest.approx(0.0)
    fixed = visit_order([[3.0, 4.0]], [[0.0, 0.0]])
    assert fixed.travel_mm == pytest.approx(5.0)


def test_tour_is_read_only():
    tour = visit_order([[1.0, 0.0], [2.0, 0.0]])
    assert isinstance(tour, Tour)
    with pytest.raises(ValueError, match="read-only"):
        tour.order[0] = 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"entries": [[0.0, 0.0, 0.0]]}, "entries must be"),
        ({"entries": [[0.0, 0.0]], "exits": [[0.0, 0.0], [1.0, 1.0]]}, "exits must be"),
        ({"entries": [[np.nan, 0.0]]}, "non-finite"),
        ({"entries": [[0.0, 0.0]], "closed": [np.zeros((0, 2))]}, "closed\\[0\\]"),
        ({"entries": [[0.0, 0.0]], "closed": [None, None]}, "closed has 2 items"),
        ({"entries": [[0.0, 0.0], [1.0, 0.0]], "before": [(0, 2)]}, "outside"),
        ({"entries": [[0.0, 0.0], [1.0, 0.0]], "before": [(0, 1), (1, 0)]}, "cycle"),
        ({"entries": None}, "no loops"),
        ({"entries": [[0.0, 0.0]], "effort": -1.0}, "effort = -1.0"),
        ({"entries": [[0.0, 0.0]], "effort": math.nan}, "effort = nan"),
    ],
)
def test_invalid_input(kwargs, match):
    entries = kwargs.pop("entries")
    with pytest.raises(InvalidInputError, match=match):
        visit_order(entries, **kwargs)


def strokes_instance(n, seed):
    rng = np.random.default_rng(seed)
    entries = rng.uniform(0, 1000, (n, 2))
    return entries, entries + rng.normal(0, 10, (n, 2))


def same_tour(a, b):
    return (
        np.array_equal(a.order, b.order)
        and np.array_equal(a.reversed, b.reversed)
        and np.array_equal(a.entry_vertex, b.entry_vertex)
        and a.travel_mm == b.travel_mm
    )


def test_tour_does_not_depend_on_the_clock(monkeypatch):
    # 600 strokes take several rounds of local search; a wall-clock deadline would
    # stop the search at once if every reading of the clock jumped by an hour
    entries, exits = strokes_instance(600, 5)
    reference = visit_order(entries, exits, reversible=True)
    assert reference.travel_mm < 0.9 * reference.nn_travel_mm
    clock = itertools.count()
    monkeypatch.setattr(time, "perf_counter", lambda: 3600.0 * next(clock))
    jumping = visit_order(entries, exits, reversible=True)
    assert same_tour(jumping, reference)


def test_effort_is_counted_work():
    entries, exits = strokes_instance(600, 6)
    nn_only = visit_order(entries, exits, reversible=True, effort=0.0)
    little = visit_order(entries, exits, reversible=True, effort=0.05)
    full = visit_order(entries, exits, reversible=True, effort=math.inf)
    # the same effort gives the same tour; more effort never a longer one here
    assert same_tour(little, visit_order(entries, exits, reversible=True, effort=0.05))
    assert full.travel_mm <= little.travel_mm < nn_only.travel_mm
    assert nn_only.travel_mm == pytest.approx(nn_only.nn_travel_mm)
    # effort=1 (the default) runs 600 strokes to the local optimum
    assert same_tour(visit_order(entries, exits, reversible=True), full)


def test_small_instances_reach_the_optimum_often():
    # brute force over all orders and directions of 5 reversible strokes
    rng = np.random.default_rng(11)
    worse = 0
    for _ in range(20):
        entries = rng.uniform(0, 100, (5, 2))
        exits = entries + rng.normal(0, 15, (5, 2))
        best = math.inf
        for order in itertools.permutations(range(5)):
            for flips in itertools.product((False, True), repeat=5):
                here, total = np.zeros(2), 0.0
                for f, r in zip(order, flips, strict=True):
                    p, q = (exits[f], entries[f]) if r else (entries[f], exits[f])
                    total += math.dist(here, p)
                    here = q
                best = min(best, total)
        tour = visit_order(entries, exits, reversible=True)
        assert tour.travel_mm >= best - 1e-9
        worse += tour.travel_mm > best + 1e-6
    assert worse <= 8  # a local optimum, not an exact solver


# --- properties ------------------------------------------------------------------

coords = st.floats(-500.0, 500.0, allow_nan=False, allow_infinity=False)


@st.composite
def instances(draw):
    n = draw(st.integers(1, 40))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    entries = rng.uniform(-200, 200, (n, 2)).round(draw(st.sampled_from([0, 3])))
    exits = entries + rng.normal(0, draw(st.sampled_from([0.0, 5.0, 50.0])), (n, 2))
    closed = None
    if draw(st.booleans()):
        closed = [
            None
            if rng.random() < 0.5
            else entries[f] + rng.uniform(-20, 20, (int(rng.integers(1, 7)), 2))
            for f in range(n)
        ]
    reversible = rng.random(n) < draw(st.sampled_from([0.0, 0.5, 1.0]))
    before = []
    if n > 1 and draw(st.booleans()):
        rank = rng.permutation(n)  # pairs follow a hidden order, so no cycles
        for _ in range(int(rng.integers(1, 2 * n))):
            a, b = rng.choice(n, 2, replace=False)
            before.append((int(a), int(b)) if rank[a] < rank[b] else (int(b), int(a)))
    start = (draw(coords), draw(coords))
    return entries, exits, closed, reversible, before, start


@settings(max_examples=60, deadline=None)
@given(instances())
def test_tour_properties(instance):
    entries, exits, closed, reversible, before, start = instance
    n = len(entries)
    tour = visit_order(
        entries, exits, start=start, closed=closed, reversible=reversible, before=before
    )
    assert is_permutation(tour.order, n)
    pos = np.argsort(tour.order)
    for a, b in before:
        assert pos[a] < pos[b]
    for f, rev in zip(tour.order, tour.reversed, strict=True):
        if rev:
            assert reversible[f]
            assert closed is None or closed[f] is None
            assert not np.array_equal(entries[f], exits[f])
    expected = recomputed_travel(start, entries, exits, closed, tour)
    assert tour.travel_mm == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert travel_of(tour, start) == pytest.approx(expected, rel=1e-9, abs=1e-9)
    slack = 1e-9 * max(1.0, tour.nn_travel_mm)
    assert tour.travel_mm <= tour.nn_travel_mm + slack
    plain_is_valid = all(a < b for a, b in before)
    if plain_is_valid:
        assert tour.travel_mm <= tour.plain_travel_mm + slack
    nn_only = visit_order(
        entries,
        exits,
        start=start,
        closed=closed,
        reversible=reversible,
        before=before,
        effort=0.0,
    )
    assert nn_only.nn_travel_mm == pytest.approx(tour.nn_travel_mm)
    assert tour.travel_mm <= nn_only.travel_mm + slack


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 30))
def test_plain_travel_is_the_given_order(seed, n):
    rng = np.random.default_rng(seed)
    entries = rng.uniform(0, 100, (n, 2))
    exits = rng.uniform(0, 100, (n, 2))
    tour = visit_order(entries, exits)
    legs = np.hypot(*(entries[1:] - exits[:-1]).T).sum() + np.hypot(*entries[0])
    assert tour.plain_travel_mm == pytest.approx(legs)


def test_two_thousand_features_improve_on_nearest_neighbour():
    # (the time it takes is measured by benchmarks/order.py, not asserted here)
    rng = np.random.default_rng(0)
    entries = rng.uniform(0, 1000, (2000, 2))
    exits = entries + rng.normal(0, 10, (2000, 2))
    tour = visit_order(entries, exits, reversible=True, effort=10.0)
    assert tour.travel_mm < 0.9 * tour.nn_travel_mm
