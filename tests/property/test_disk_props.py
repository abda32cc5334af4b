"""Where a support disk may go: the slab-in-cylinder reach against a linear program,
and the placement against slabs sampled point by point."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog
from scipy.spatial.transform import Rotation

from fabkit.fab.disks import DISK_CLEAR, TIE_CLEAR, Slab, axial_reach, place_disks
from fabkit.fab.part import Hole, Part, signed_area
from tests.shapes import segment_meets_slab

finite = st.floats(-40.0, 40.0, allow_nan=False)


def _polygon(n: int, radius: float, wobble: list[float]) -> np.ndarray:
    """A convex polygon, counter-clockwise: corners on a circle at uneven angles."""
    steps = 1.0 + np.asarray(wobble[:n])
    a = 2 * np.pi * np.cumsum(steps) / steps.sum()
    return radius * np.column_stack([np.cos(a), np.sin(a)])


def _part(outline: np.ndarray, rotation: np.ndarray, shift) -> Part:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, shift
    return Part("P", "beam", outline, to_3d=m)


def _lp_reach(slab: Slab, frame, rim):
    """min and max of z over the slab's halfspaces and the rim's, as linear programs."""
    a = slab.planes[:, :3] @ frame
    b = slab.planes[:, 3]
    nxt = np.roll(rim, -1, axis=0)
    wall = np.column_stack([nxt[:, 1] - rim[:, 1], rim[:, 0] - nxt[:, 0]])
    a_ub = np.vstack([a, np.column_stack([wall, np.zeros(len(wall))])])
    b_ub = np.concatenate([b, np.einsum("ij,ij->i", wall, rim)])
    out = []
    for sign in (1.0, -1.0):
        r = linprog([0, 0, sign], A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * 3)
        if r.status == 2:
            return None
        assert r.status == 0, r.message
        out.append(sign * r.fun)
    return tuple(out)


@settings(max_examples=150, deadline=None)
@given(
    corners=st.integers(3, 8),
    rim_corners=st.integers(3, 40),
    size=st.floats(2.0, 60.0),
    rim_size=st.floats(2.0, 60.0),
    wobble=st.lists(st.floats(0.0, 2.0), min_size=40, max_size=40),
    rim_wobble=st.lists(st.floats(0.0, 2.0), min_size=40, max_size=40),
    thickness=st.floats(0.5, 12.0),
    turn=st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3),
    shift=st.tuples(finite, finite, finite),
)
def test_reach_is_the_least_and_greatest_height_a_linear_program_finds(
    corners, rim_corners, size, rim_size, wobble, rim_wobble, thickness, turn, shift
):
    outline = _polygon(corners, size, wobble)
    slab = Slab.of(
        _part(outline, Rotation.from_rotvec(turn).as_matrix(), shift), thickness
    )
    rim = _polygon(rim_corners, rim_size, rim_wobble)
    got = axial_reach(slab, np.zeros(3), np.eye(3), rim)
    want = _lp_reach(slab, np.eye(3), rim)
    event("apart" if want is None else "inside")
    if want is None or want[1] - want[0] < -1e-9:
        assert got is None
        return
    if got is None:  # only where the two bodies barely touch
        assert want[1] - want[0] < 1e-6
        return
    assert got == pytest.approx(want, abs=1e-6)


@settings(max_examples=80, deadline=None)
@given(
    turn=st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3),
    shift=st.tuples(finite, finite, finite),
    size=st.floats(2.0, 50.0),
    wobble=st.lists(st.floats(0.0, 2.0), min_size=8, max_size=8),
)
def test_slab_planes_hold_its_corners_and_its_centre(turn, shift, size, wobble):
    outline = _polygon(5, size, wobble)
    part = _part(outline, Rotation.from_rotvec(turn).as_matrix(), shift)
    slab = Slab.of(part, 6.0)
    a, b = slab.planes[:, :3], slab.planes[:, 3]
    assert (slab.corners @ a.T <= b + 1e-9).all()
    centre = part.in_model(outline.mean(axis=0)[None])[0]
    assert (a @ centre < b).all()
    # each plane holds at least three corners: none lies off the slab's faces
    assert ((np.abs(slab.corners @ a.T - b) < 1e-9).sum(axis=0) >= 3).all()


def _disk(rim_radius, origin, axis_z) -> tuple[Part, np.ndarray]:
    z = np.asarray(axis_z, float) / np.linalg.norm(axis_z)
    x = np.cross(z, [1.0, 0, 0]) if abs(z[0]) < 0.9 else np.cross(z, [0, 1.0, 0])
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, origin
    a = 2 * np.pi * np.arange(64) / 64
    rim = rim_radius * np.column_stack([np.cos(a), np.sin(a)])
    return Part("D1", "disk", rim, to_3d=m), z


def _sampled_overlap(
    disk: Part, other: Part, t: float, step: float = 0.4, disk_t=None, grow=0.0
) -> bool:
    """Points of ``other``'s slab (a grid through its volume) inside ``disk``'s
    (``disk_t`` thick, its rim ``grow`` mm wider)."""
    from shapely import contains_xy
    from shapely.geometry import Polygon

    outline = Polygon(other.outline)
    x0, y0, x1, y1 = outline.bounds
    gx, gy, gz = np.meshgrid(
        np.arange(x0, x1 + step, step),
        np.arange(y0, y1 + step, step),
        np.linspace(-0.5 * t, 0.5 * t, 7),
    )
    keep = contains_xy(outline, gx.ravel(), gy.ravel())
    local = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])[keep]
    pts = local @ other.to_3d[:3, :3].T + other.to_3d[:3, 3]
    q = (pts - disk.to_3d[:3, 3]) @ disk.to_3d[:3, :3]
    inside = np.abs(q[:, 2]) < 0.5 * (t if disk_t is None else disk_t) - 1e-6
    rim = Polygon(disk.outline).buffer(grow)
    return bool(contains_xy(rim, q[inside, 0], q[inside, 1]).any())


@settings(max_examples=40, deadline=None)
@given(
    bars=st.lists(
        st.tuples(
            st.floats(-30.0, 30.0),  # across
            st.floats(-30.0, 30.0),  # height along the axis
            st.floats(-np.pi, np.pi),  # turn about the axis
            st.floats(-0.6, 0.6),  # tilt
        ),
        min_size=0,
        max_size=5,
    ),
    radius=st.floats(8.0, 25.0),
    tied=st.booleans(),
)
def test_a_placed_disk_meets_no_slab_and_one_left_out_has_no_room(bars, radius, tied):
    # one joint (axis +z, 40 mm high, no beams of its own) amid bars of other joints;
    # tied: a tie from a hole half-way out to the joint's mid-plane, which no bar may
    # cross either
    t = 6.0
    blank, z = _disk(radius, np.zeros(3), [0, 0, 1])
    hole = Hole(0.5 * radius, 0.0, 4.0)
    end = blank.to_3d[:3, :2] @ [hole.x, hole.y]  # at the joint's mid-plane
    ties = [(end, hole)] if tied else []
    others = []
    for k, (across, up, turn, tilt) in enumerate(bars):
        rot = Rotation.from_euler("zx", [turn, tilt]).as_matrix()
        bar = np.array([[-60.0, -4], [60, -4], [60, 4], [-60, 4]])
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = rot @ [0, across, 0] + [0, 0, up]
        others.append((Part(f"B{k + 1}", "beam", bar, to_3d=m), (1, 2)))
    placed, left_out = place_disks(
        [(blank, 0, ties)],
        others,
        np.zeros((3, 3)),
        np.tile(z, (3, 1)),
        np.full(3, 40.0),
        t,
    )
    event(("placed" if placed else "left out") + (", tied" if tied else ""))

    def tie_from(disk):
        return disk.to_3d[:3, :2] @ [hole.x, hole.y] + disk.to_3d[:3, 3]

    if placed:
        (disk,) = placed
        off = disk.to_3d[:3, 3] @ z
        assert abs(off) >= 20.0 + 0.5 * t - 1e-9  # beyond the ends' planes
        assert abs(off) <= 20.0 + 0.5 * t + 30.0 + 1e-9
        for part, _ in others:
            assert not _sampled_overlap(disk, part, t), part.id
            if tied:
                assert not segment_meets_slab(tie_from(disk), end, part, t), part.id
        return
    (out,) = left_out
    assert out.blocked_by
    # every place within reach, on either side, a bar reaches into (or nearly: the
    # sampled disk is a little thicker and wider, so that the grid cannot miss)
    reach = np.arange(23.0, 53.01, 0.5)
    for at in np.concatenate([reach, -reach]):
        m = blank.to_3d.copy()
        m[:3, 3] = at * z
        moved = Part("D1", "disk", blank.outline, to_3d=m)
        thick = t + 2 * DISK_CLEAR + 0.6
        assert any(
            _sampled_overlap(moved, p, t, 0.4, disk_t=thick, grow=0.5)
            or (
                tied and segment_meets_slab(tie_from(moved), end, p, t, TIE_CLEAR + 0.3)
            )
            for p, _ in others
        ), at


@settings(max_examples=80, deadline=None)
@given(
    holes=st.lists(st.tuples(finite, finite), min_size=1, max_size=8),
    core=st.floats(0.5, 30.0),
    around=st.floats(2.0, 12.0),
)
def test_a_hull_disk_keeps_its_margin_round_every_hole_and_is_no_larger(
    holes, core, around
):
    from shapely.geometry import Point, Polygon

    from fabkit.fab.material import load_material
    from fabkit.fab.parts import DISK_SEGMENTS, _disk_outline

    m = load_material("plywood-6mm")
    centres = [np.array(h) for h in holes]
    hull = _disk_outline(centres, core, around, m)
    rounded = _disk_outline(centres, core, around, replace(m, disk_shape="round"))
    shape = Polygon(hull)
    assert shape.is_valid
    assert shape.convex_hull.area == pytest.approx(shape.area)  # convex
    assert signed_area(hull) > 0  # counter-clockwise, as outlines are
    # the sampled circles lie inside, so the true ones are short of the outline by
    # at most their sagitta between two samples
    reach = max(np.hypot(*c) for c in centres)
    middle = min(max(core, around), reach + around)  # the cylinder, within the round
    sag = max(middle, around) * (1 - np.cos(np.pi / DISK_SEGMENTS)) + 1e-6
    inward = shape.buffer(sag)
    for c in centres:
        assert inward.contains(Point(c).buffer(around, 64).buffer(-1e-6))
    assert inward.contains(Point(0, 0).buffer(middle, 64).buffer(-1e-6))
    # everything it covers the round disk covers too (to the round one's sagitta)
    round_sag = (reach + around) * (1 - np.cos(np.pi / DISK_SEGMENTS)) + 1e-6
    assert Polygon(rounded).buffer(round_sag).contains(shape)
    # by area too: a hole's circle touching the round one from inside pokes past the
    # round one's chords by up to that sagitta (one hole at (1, 2), margin 2 mm,
    # cylinder 5 mm: 0.0007 mm^2 more)
    assert shape.area <= Polygon(rounded).buffer(round_sag).area
