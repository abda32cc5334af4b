"""Joints (paper §6.1, Eq. 22-26) on hand-built joints whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fabkit.errors import DesignError, InvalidInputError
from fabkit.geometry.joints import (
    JointOptions,
    joint_checks,
    pair_radius,
    structure,
    trimmed_quads,
)


def _star(angles_deg, length=100.0, half_height=20.0):
    """One joint at the origin with a vertical normal edge and beams in the xy-plane.

    Every far end has a vertical normal edge too, so every beam quad is planar.
    """
    points = [np.zeros(3)]
    for a in np.radians(angles_deg):
        points.append(length * np.array([math.cos(a), math.sin(a), 0.0]))
    points = np.array(points)
    up = np.array([0.0, 0.0, half_height])
    edges = np.array([[0, k] for k in range(1, len(points))])
    return points - up, points + up, edges


@pytest.mark.parametrize(
    ("angles", "smallest_gap"),
    [((0, 120, 240), 120.0), ((0, 90, 180), 90.0), ((0, 60, 180), 60.0)],
)
def test_radius_is_set_by_the_smallest_angle(angles, smallest_gap):
    vm, vp, edges = _star(angles)
    s = structure(vm, vp, edges, JointOptions(thickness_mm=6.0))
    expected = 3.0 / math.tan(math.radians(smallest_gap) / 2)  # (t/2) / tan(theta/2)
    assert s.radius[0] == pytest.approx(expected, rel=1e-12)
    # every beam starts on the cylinder, moved along its own direction (Eq. 25)
    for e, a in enumerate(np.radians(angles)):
        u = np.array([math.cos(a), math.sin(a), 0.0])
        assert np.allclose(s.trimmed[e, 0], vm[0] + expected * u)
        assert np.allclose(s.trimmed[e, 1], vp[0] + expected * u)
    assert s.height[0] == pytest.approx(40.0)  # Eq. 26
    checks = joint_checks(s)
    assert checks["overlaps"] == []
    assert checks["not_touching"] == []  # the two beams of the smallest angle touch
    assert checks["off_cylinder"] == []


def test_a_smaller_radius_would_overlap_and_a_larger_one_opens_a_gap():
    vm, vp, edges = _star((0, 60, 180))
    s = structure(vm, vp, edges, JointOptions(thickness_mm=6.0))
    # pull the beams in by 0.5 mm: the two at 60 degrees must now overlap
    moved = s.trimmed.copy()
    for e in range(3):
        moved[e, :2] -= 0.5 * s.direction[e, 0]
    from dataclasses import replace

    tight = replace(s, trimmed=moved, radius=s.radius - 0.5)
    assert joint_checks(tight)["overlaps"]
    wide = structure(
        vm,
        vp,
        edges,
        JointOptions(thickness_mm=6.0, radius_policy="stock", stock_radii_mm=(4, 8)),
    )
    assert wide.radius[0] == 8.0  # 5.196 rounded up to the next stock radius
    checks = joint_checks(wide)
    assert checks["overlaps"] == []
    assert [v for v, _ in checks["not_touching"]] == [0]
    assert checks["smallest_gap_mm"][0] > 0.01


def test_global_policy_gives_every_joint_the_largest_radius():
    vm, vp, edges = _star((0, 60, 180))
    s = structure(vm, vp, edges, JointOptions(thickness_mm=6.0, radius_policy="global"))
    assert np.all(s.radius == s.radius_needed.max())


def test_stock_too_small_and_beams_eaten_are_clear_errors():
    vm, vp, edges = _star((0, 60, 180))
    with pytest.raises(InvalidInputError, match=r"J1 needs a cylinder of radius 5\.2"):
        structure(
            vm,
            vp,
            edges,
            JointOptions(thickness_mm=6, radius_policy="stock", stock_radii_mm=(2, 4)),
            joint_names={0: "J1", 1: "J2", 2: "J3", 3: "J4"},
        )
    vm, vp, edges = _star((0, 5, 180), length=30.0)  # 5 degrees: r = 68.7 mm > 30 mm
    with pytest.raises(InvalidInputError, match="leave nothing of it"):
        structure(vm, vp, edges, JointOptions(thickness_mm=6))
    # two beams in line need an endless cylinder: said so, whatever the policy (the
    # stock policy asked for a stock radius of 2.6e12 mm), and as a design error,
    # which fabkit run meets with another seed
    vm, vp, edges = _star((0, 0, 90))
    stock = JointOptions(thickness_mm=6, radius_policy="stock", stock_radii_mm=(4, 8))
    for options in (JointOptions(thickness_mm=6), stock):
        with pytest.raises(DesignError, match="lie in line") as info:
            structure(vm, vp, edges, options)
        assert "r = unbounded and " in str(info.value)
    with pytest.raises(InvalidInputError, match="radius-policy"):
        JointOptions(radius_policy="biggest")


def test_trimmed_quads_are_the_beams_the_parts_stage_cuts():
    # the beams and parts stages count clashes on these: per joint, as structure()
    vm, vp, edges = _star((0, 60, 180))
    s = structure(vm, vp, edges, JointOptions(thickness_mm=6.0))
    i, j = edges.T
    quads = np.stack([vm[i], vp[i], vp[j], vm[j]], axis=1)
    np.testing.assert_allclose(trimmed_quads(quads, vm, vp, edges, 6.0), s.trimmed)
    # a twisted beam's corners at j come swapped: each keeps its own trim
    quads[1] = quads[1][[0, 1, 3, 2]]
    np.testing.assert_allclose(
        trimmed_quads(quads, vm, vp, edges, 6.0)[1], s.trimmed[1][[0, 1, 3, 2]]
    )
    # cylinders of 68.7 mm at 5 degrees swallow the 30 mm beams: structure() refuses
    # them, trimmed_quads leaves them whole; a cap of 10 mm trims them by 10 mm
    vm, vp, edges = _star((0, 5, 180), length=30.0)
    i, j = edges.T
    quads = np.stack([vm[i], vp[i], vp[j], vm[j]], axis=1)
    np.testing.assert_array_equal(trimmed_quads(quads, vm, vp, edges, 6.0), quads)
    capped = trimmed_quads(quads, vm, vp, edges, 6.0, cap_mm=10.0)
    along = np.linalg.norm(capped[:, 2] - capped[:, 1], axis=1)
    np.testing.assert_allclose(along, 20.0)  # single-beam far ends need no cylinder
    # two beams in line (seen along n_i) need an endless cylinder: still whole, finite
    vm, vp, edges = _star((0, 0, 90))
    i, j = edges.T
    quads = np.stack([vm[i], vp[i], vp[j], vm[j]], axis=1)
    np.testing.assert_array_equal(trimmed_quads(quads, vm, vp, edges, 6.0), quads)


@given(st.floats(0.05, math.pi - 0.05), st.floats(0.5, 20))
def test_pair_radius_solves_eq_23(theta, t):
    r, d = pair_radius(np.array([theta]), t)
    e = np.array([1.0, 0.0])
    e_perp = np.array([0.0, 1.0])  # towards the other strip
    b = np.array([math.cos(theta / 2), math.sin(theta / 2)])
    assert np.allclose(r[0] * e + 0.5 * t * e_perp, d[0] * b, atol=1e-9 * (1 + d[0]))
    # at r the facing side of the first strip meets the facing side of the second
    other = np.array([math.cos(theta), math.sin(theta)])
    corner = r[0] * e + 0.5 * t * e_perp
    cross = other[0] * corner[1] - other[1] * corner[0]
    assert abs(cross) == pytest.approx(0.5 * t, rel=1e-9)


def _gaps(angles):
    """The angles between neighbours around a joint, the last one round to the first."""
    ring = sorted(angles)
    if len(ring) == 1:
        return [360.0]
    return [(b - a) % 360 for a, b in zip(ring, ring[1:] + ring[:1], strict=True)]


@given(
    st.lists(
        st.floats(0.0, 359.0, allow_nan=False), min_size=1, max_size=6, unique=True
    ).filter(lambda a: min(_gaps(a)) >= 10.0),  # else the cylinder eats the beams
    st.floats(1.0, 12.0),
)
def test_joint_radius_comes_from_the_smallest_gap_for_any_valence(angles, t):
    vm, vp, edges = _star(angles)
    s = structure(vm, vp, edges, JointOptions(thickness_mm=t))
    smallest = min(_gaps(angles))
    expected = 0.5 * t / math.tan(math.radians(smallest) / 2) if smallest < 180 else 0
    assert s.radius_needed[0] == pytest.approx(expected, rel=1e-9, abs=1e-9)
