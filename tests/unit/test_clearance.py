"""Distances between triangles and beams that pass through each other."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from fabkit.geometry.clearance import beam_clashes, triangle_distances

_GRID = 30
_U, _V = np.meshgrid(np.linspace(0, 1, _GRID), np.linspace(0, 1, _GRID))
_KEEP = (_U + _V) <= 1
_BARY = np.stack([1 - _U[_KEEP] - _V[_KEEP], _U[_KEEP], _V[_KEEP]], axis=1)
_STEP = 1.0 / (_GRID - 1)

coords = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
triangles = st.lists(coords, min_size=9, max_size=9).map(
    lambda v: np.array(v, float).reshape(3, 3)
)


def _sampled_distance(t1, t2):
    """An upper bound of the distance: the closest of two dense point samples."""
    return float(cKDTree(_BARY @ t2).query(_BARY @ t1)[0].min())


def _diameter(t):
    return float(max(np.linalg.norm(t[i] - t[j]) for i in range(3) for j in range(3)))


@given(t1=triangles, t2=triangles, shift=st.tuples(coords, coords, coords))
@settings(max_examples=150, deadline=None)
def test_triangle_distance_is_exact_against_a_dense_sample(t1, t2, shift):
    t2 = t2 + np.array(shift)
    (d,), (p1,), (p2,) = triangle_distances(t1[None], t2[None])
    sampled = _sampled_distance(t1, t2)
    # never more than any sampled pair; no less than the sample's resolution allows
    assert d <= sampled + 1e-9
    assert d >= sampled - _STEP * (_diameter(t1) + _diameter(t2)) - 1e-9
    assert np.linalg.norm(p1 - p2) == pytest.approx(d, abs=1e-9)


def test_crossing_triangles_are_zero_apart_at_the_crossing():
    t1 = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    t2 = np.array([[2, 2, -5], [2, 2, 5], [8, -4, 0.5]], float)  # through t1
    (d,), (p1,), (p2,) = triangle_distances(t1[None], t2[None])
    assert d == 0.0
    # the two meet along the segment (2, 2, 0)-(4, 0, 0); the point is on it
    assert p1 == pytest.approx(p2)
    assert p1[2] == pytest.approx(0.0, abs=1e-12)
    assert p1[0] + p1[1] == pytest.approx(4.0)
    assert 2.0 - 1e-12 <= p1[0] <= 4.0 + 1e-12


def _beam(x0, x1, y, z0=0.0, height=40.0):
    return np.array(
        [[x0, y, z0], [x1, y, z0], [x1, y, z0 + height], [x0, y, z0 + height]]
    )


def test_beams_closer_than_the_clearance_are_found_and_joint_neighbours_are_not():
    quads = np.stack(
        [
            _beam(0, 100, 0),  # 0: joints 0-1
            _beam(0, 60, 5),  # 1: 5 mm from beam 0, 40 mm from beam 2, joints 2-3
            _beam(100, 200, 0),  # 2: shares joint 1 with beam 0, touching it
            _beam(0, 60, 30),  # 3: 25 mm from beam 1
        ]
    )
    edges = np.array([[0, 1], [2, 3], [1, 4], [5, 6]])
    clashes = beam_clashes(quads, edges, 6.0)
    assert [(c.beams, round(c.distance_mm, 9)) for c in clashes] == [((0, 1), 5.0)]
    assert clashes[0].at_mm[1] == pytest.approx(2.5)
    assert beam_clashes(quads, edges, 4.0) == []


def test_clash_causes_tell_a_small_cell_a_thin_model_and_beams_moved_together():
    from fabkit.geometry.clearance import clash_causes

    # a square cell 30 mm across (vertices 0-3), and two edges off it: one 25 mm
    # below the cell's first edge (through the model), one 80 mm away
    v = np.array(
        [
            [0, 0, 0], [30, 0, 0], [30, 30, 0], [0, 30, 0],
            [0, 0, -25], [30, 0, -25], [0, 0, 80], [30, 0, 80],
        ],
        float,
    )  # fmt: skip
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [6, 7]])
    faces = [[0, 1, 2, 3]]
    gaps, causes = clash_causes([[0, 2], [0, 4], [0, 5]], edges, v, faces, 40.0)
    assert gaps == pytest.approx([30.0, 25.0, 80.0])
    assert causes == ["cell", "thin", "moved"]
    # a lower beam: the same 30 mm cell is no longer too narrow for its own edges,
    # but the cause is the cell's still (they share it), and 25 mm is a thin model
    # only under beams higher than that
    _, causes = clash_causes([[0, 2], [0, 4]], edges, v, faces, 20.0)
    assert causes == ["cell", "moved"]
