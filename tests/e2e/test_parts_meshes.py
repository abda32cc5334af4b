"""Joints and parts on every closed shared mesh at k = 100 (issue #4, checks of 5).

Every check is recomputed here with shapely from the parts themselves: footprints at
each joint do not overlap, the two beams of the smallest angle touch, every beam end
is on its cylinder, every outline is simple, every label is inside its part and clear
of the holes, every part goes back onto its trimmed beam in 3D.
"""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon

from fabkit.fab.material import load_material
from fabkit.fab.parts import disk_clashes_of, make_parts, part_checks
from fabkit.geometry.assembly import assembly_order
from fabkit.geometry.joints import JointOptions, joint_checks, structure
from tests.e2e.test_beams_meshes import beams_of
from tests.e2e.test_tessellate_meshes import MESHES
from tests.shapes import segment_meets_slab


def _cases():
    for name, (up, _, large) in MESHES.items():
        marks = [pytest.mark.slow] if large else []
        yield pytest.param(name, up, id=name, marks=marks)


@pytest.mark.parametrize(("name", "up"), list(_cases()))
def test_joint_and_part_checks_hold(meshes_dir, name, up):
    beams = beams_of(str(meshes_dir / f"{name}.obj"), up)
    material = load_material("plywood-6mm")
    order = assembly_order(0.5 * (beams.v_minus + beams.v_plus), beams.edges)
    s = structure(
        beams.v_minus,
        beams.v_plus,
        beams.edges,
        JointOptions(thickness_mm=material.thickness),
        order.joint_id,
        order.beam_id,
    )
    checks = joint_checks(s)
    assert checks["overlaps"] == []
    assert checks["not_touching"] == []
    assert checks["off_cylinder"] == []
    parts, info, left_out = make_parts(s, order, material)
    # beams and disks, but for those with no room clear of the parts round them
    assert len(parts) + len(left_out) == len(beams.edges) + len(beams.v_minus)
    assert [p.id for p in parts[: len(beams.edges)]] == [
        f"B{n + 1}" for n in range(len(beams.edges))
    ]
    disk_joints = {f"D{n + 1}": int(v) for n, v in enumerate(order.joint_order)}
    assert part_checks(parts, s, info, material.label_clearance, disk_joints) == {
        "not_simple": [],
        "holes_outside": [],
        "labels_outside": [],
        "off_design": [],
        "unlabelled": [],
        "disk_holes_blocked": [],
        "disks_through_beams": [],
    }
    _disk_holes_clear_of_the_beams(parts, info, disk_joints, s, material)
    assert disk_clashes_of(parts, info, disk_joints, material.thickness) == []
    # and independently of part_checks: simple outlines, labels inside and clear
    clear = material.label_clearance - 1e-6
    for p in parts:
        poly = Polygon(p.outline)
        assert poly.is_valid, p.id
        assert poly.area > 0, p.id
        holes = [Point(h.x, h.y).buffer(h.diameter / 2) for h in p.holes]
        for stroke in p.engraving:
            line = LineString(stroke)
            assert poly.exterior.distance(line) >= clear, p.id
            assert poly.contains(line), p.id
            assert all(line.distance(h) >= clear for h in holes), p.id
    n_twisted = sum(b.twisted for b in info.values())
    print(
        f"{name}: {len(parts)} parts, r {s.radius.min():.1f}-{s.radius.max():.1f} mm, "
        f"{n_twisted} twisted beams, {len(left_out)} joints without a disk, "
        "labels in full on "
        f"{sum(p.label.count(' ') == 2 for p in parts)} of {len(beams.edges)}"
    )
    # measured (2026-12-25, hull disks): 0-22 of 196-212 joints have no room for a
    # disk, clear of every part and with its ties' paths clear, within 30 mm of their
    # ends (hand 22, kiss and fertility 9, armadillo 4, the rest 0-2; round disks:
    # hand 32, fertility 13, kiss 11, armadillo 6, rocker-arm and teddy 5)
    assert len(left_out) <= 0.15 * len(beams.v_minus)
    assert np.all(s.radius <= 10.0)  # the joint angles keep the cylinders small
    # measured: the joint ids are engraved on 97-100 % of the beams (the rest, slanted
    # stubs, carry their own id only)
    full = sum(p.label.count(" ") == 2 for p in parts[: len(beams.edges)])
    assert full >= 0.95 * len(beams.edges)


def _disk_holes_clear_of_the_beams(parts, info, disk_joints, s, material):
    """Seen along its joint's axis, every disk hole misses every beam slab there
    (a tie through it must pass the beams); in 3D no beam reaches into the disk, which
    lies beyond the v^- or the v^+ ends, against them or as near as it can be."""
    beams = [p for p in parts if p.kind == "beam"]
    t, r = material.thickness, material.tie_hole_diameter / 2
    middle = {p.id: p.in_model(p.outline).mean(axis=0) for p in parts}
    size = {
        p.id: np.linalg.norm(p.in_model(p.outline) - middle[p.id], axis=1).max()
        for p in parts
    }
    for disk in (p for p in parts if p.kind == "disk"):
        v = disk_joints[disk.id]
        n = disk.to_3d[:3, 2]
        at = [b for b in beams if v in (info[b.id].left, info[b.id].right)]
        near = [
            p
            for p in parts
            if p is not disk
            and p not in at
            and np.linalg.norm(middle[p.id] - middle[disk.id])
            < size[p.id] + size[disk.id] + t
        ]
        # beyond one end: its mid-plane at least half a thickness off the end's plane
        off = (disk.to_3d[:3, 3] - s.centre[v]) @ n
        gap = abs(off) - 0.5 * s.height[v] - 0.5 * t
        assert -1e-6 <= gap <= 30.0 + 1e-6, disk.id
        assert _reach_into(disk, at + near, t, 0.0) <= 0.01, disk.id
        if gap > 0.5:  # kept off its end only as far as the parts round it make it
            nearer = _reach_into(disk, at + near, t, -np.sign(off) * 0.5)
            assert nearer > 0.01, disk.id
        for beam in at:
            corners = beam.in_model(beam.outline)
            half = 0.5 * t * beam.to_3d[:3, 2]
            seen = [
                (q - disk.to_3d[:3, 3]) @ disk.to_3d[:3, :2]
                for q in np.vstack([corners + half, corners - half])
            ]
            slab = Polygon(np.array(seen)).convex_hull
            for h in disk.holes:
                gap = slab.distance(Point(h.x, h.y))
                assert gap >= r + 0.99, (disk.id, beam.id, round(gap - r, 2))
            _ties_pass(disk, beam, near, t, s.centre[v])


def _ties_pass(disk, beam, others, t, centre):
    """A tie from each of the two disk holes nearest the beam's tie hole (seen along
    the disk's axis) to that hole goes straight through no other part's slab:
    sampled every 0.1 mm, each point tested against each slab, in its own frame."""
    holes = beam.in_model(np.array([[h.x, h.y] for h in beam.holes]))
    hole = holes[np.argmin(np.linalg.norm(holes - centre, axis=1))]  # this joint's
    origin, frame = disk.to_3d[:3, 3], disk.to_3d[:3, :3]
    seen = ((hole - origin) @ frame)[:2]
    mine = np.array([[h.x, h.y] for h in disk.holes])
    nearest = mine[np.argsort(np.linalg.norm(mine - seen, axis=1))[:2]]
    for start in nearest @ frame[:, :2].T + origin:
        for other in others:
            assert not segment_meets_slab(start, hole, other, t), (
                disk.id,
                beam.id,
                other.id,
            )


def _reach_into(disk, beams, t, shift):
    """How far (mm) the beams' slabs reach into the disk's slab, moved ``shift`` mm
    along its axis: points of each slab face (on its edges 0.1 mm apart and inside
    it on a 0.5 mm grid: a face can cross the disk with its edges outside it; on its
    sides 0.1 mm apart along and 0.25 mm across) inside
    the disk's outline seen along its axis, between its faces."""
    from shapely import contains_xy

    n, origin = disk.to_3d[:3, 2], disk.to_3d[:3, 3] + shift * disk.to_3d[:3, 2]
    rim = Polygon(disk.outline)
    deepest = 0.0
    for beam in beams:
        outline = Polygon(beam.outline)
        x0, y0, x1, y1 = outline.bounds
        gx, gy = np.meshgrid(np.arange(x0, x1, 0.5), np.arange(y0, y1, 0.5))
        grid = np.c_[gx.ravel(), gy.ravel()]
        grid = grid[contains_xy(outline, grid[:, 0], grid[:, 1])]
        ends = np.roll(beam.outline, -1, axis=0)
        steps = np.ceil(np.linalg.norm(ends - beam.outline, axis=1) / 0.1).astype(int)
        rims = [
            a + np.outer(np.linspace(0, 1, k + 1), b - a)
            for a, b, k in zip(beam.outline, ends, steps, strict=True)
        ]
        flat = beam.in_model(np.vstack([grid, *rims]))
        side = beam.in_model(np.vstack(rims))
        normal = beam.to_3d[:3, 2]
        for face in (
            flat + 0.5 * t * normal,
            flat - 0.5 * t * normal,
            # its sides, across the thickness: where a slab crosses the disk's rim,
            # what reaches in deepest may be on one
            *(side + w * normal for w in np.linspace(-0.5 * t, 0.5 * t, 25)[1:-1]),
        ):
            z = (face - origin) @ n
            within = np.abs(z) < 0.5 * t
            if not within.any():
                continue
            seen = (face[within] - origin) @ disk.to_3d[:3, :2]
            inside = contains_xy(rim, seen[:, 0], seen[:, 1])
            if inside.any():
                deepest = max(
                    deepest, float((0.5 * t - np.abs(z[within][inside])).max())
                )
    return deepest
