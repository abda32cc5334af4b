"""Support disks placed along their axes: each clear of other joints' beams and disks."""

from __future__ import annotations

import numpy as np

from fabkit.fab.disks import DISK_CLEAR, DISK_GAP_MAX, place_disks
from fabkit.fab.part import Part

T = 6.0  # material thickness, mm
H = 40.0  # joint height, mm


def _disk(name: str, radius: float, origin) -> Part:
    """A disk blank with its mid-plane through ``origin``, axis +z."""
    m = np.eye(4)
    m[:3, 3] = origin
    a = 2 * np.pi * np.arange(64) / 64
    return Part(name, "disk", radius * np.column_stack([np.cos(a), np.sin(a)]), to_3d=m)


def _bar(name: str, height: float, across: float = 0.0) -> Part:
    """A flat bar of another joint lying across the axis (its faces normal to z): as
    a slab, ``height`` +- 3 mm."""
    m = np.eye(4)
    m[:3, 3] = (0.0, across, height)
    outline = np.array([[-80.0, -10], [80, -10], [80, 10], [-80, 10]])
    return Part(name, "beam", outline, to_3d=m)


def _place(blanks, beams, n_joints=7):
    centre = np.zeros((n_joints, 3))
    for blank, k, *_ in blanks:
        centre[k] = blank.to_3d[:3, 3]
    axis = np.tile([0.0, 0, 1], (n_joints, 1))
    return place_disks(blanks, beams, centre, axis, np.full(n_joints, H), T)


def _height(disk: Part) -> float:
    return float(disk.to_3d[2, 3])


def test_a_disk_with_room_rests_against_the_v_minus_ends():
    (disk,), left = _place([(_disk("D1", 20, (0, 0, 0)), 0)], [])
    assert left == []
    assert _height(disk) == -(0.5 * H + 0.5 * T)  # under the v^- ends, touching


def test_a_bar_under_the_ends_sends_the_disk_over_them():
    bar = _bar("B9", -0.5 * H - 5.0)  # from -28 to -22 mm
    (disk,), _ = _place([(_disk("D1", 20, (0, 0, 0)), 0)], [(bar, (2, 3))])
    assert _height(disk) == 0.5 * H + 0.5 * T


def test_bars_on_both_sides_leave_the_nearest_room_between_them():
    # under: a bar from -28 to -22; over: bars at 22-28 and 31-37 mm; the room
    # under starts below -28 - CLEAR, over after 37 + CLEAR: under is nearer
    beams = [
        (_bar("B1", -25.0), (2, 3)),
        (_bar("B2", 25.0), (2, 3)),
        (_bar("B3", 34.0), (2, 3)),
    ]
    (disk,), _ = _place([(_disk("D1", 20, (0, 0, 0)), 0)], beams)
    assert np.isclose(_height(disk), -28.0 - DISK_CLEAR - 0.5 * T)


def test_a_bar_beside_the_disk_is_no_obstacle():
    far = _bar("B1", -25.0, across=20 + 10 + 0.5)  # its edge 0.5 mm past the rim
    (disk,), _ = _place([(_disk("D1", 20, (0, 0, 0)), 0)], [(far, (2, 3))])
    assert _height(disk) == -(0.5 * H + 0.5 * T)


def test_no_room_within_reach_leaves_the_disk_out_and_names_what_is_in_the_way():
    # bars every 6 mm on both sides, one against the next: a wall
    heights = np.arange(0.5 * H + 1.5, 0.5 * H + DISK_GAP_MAX + 10, 6.0)
    levels = [s * z for s in (-1, 1) for z in heights]
    beams = [(_bar(f"B{k}", z), (2, 3)) for k, z in enumerate(levels)]
    placed, left = _place([(_disk("D1", 20, (0, 0, 0)), 0)], beams)
    assert placed == []
    (out,) = left
    assert (out.disk, out.joint) == ("D1", 0)
    reach = 0.5 * H + T + DISK_GAP_MAX + DISK_CLEAR  # the farthest a disk's face goes
    near = {b.id for b, _ in beams if abs(b.to_3d[2, 3]) - 1.5 < reach}
    assert set(out.blocked_by) == near


def test_a_disk_placed_later_keeps_clear_of_one_placed_before():
    # two joints 30 mm apart on parallel axes, disks of 20 mm: side by side they
    # would overlap, so the second goes over its v^+ ends
    blanks = [(_disk("D1", 20, (0, 0, 0)), 0), (_disk("D2", 20, (30, 0, 0)), 1)]
    (d1, d2), left = _place(blanks, [])
    assert left == []
    assert _height(d1) == -(0.5 * H + 0.5 * T)
    assert _height(d2) == 0.5 * H + 0.5 * T


def test_a_short_bar_sends_one_disk_over_and_leaves_its_neighbour_under():
    # a 16 mm bar under D1 only: D1 goes over its v^+ ends; D2, 30 mm off, is clear
    # of the bar and of D1 (over) under its v^- ends; D3 far away too
    bar = _bar("B1", -0.5 * H - 2.0)
    bar = Part(bar.id, "beam", bar.outline * [0.1, 1], to_3d=bar.to_3d)  # 16 mm long
    blanks = [
        (_disk("D1", 20, (0, 0, 0)), 0),
        (_disk("D2", 20, (30, 0, 0)), 1),
        (_disk("D3", 20, (300, 0, 0)), 2),
    ]
    placed, left = _place(blanks, [(bar, (5, 6))])
    assert left == []
    by = {d.id: _height(d) for d in placed}
    assert by["D1"] == 0.5 * H + 0.5 * T
    assert by["D2"] == -(0.5 * H + 0.5 * T)
    assert by["D3"] == -(0.5 * H + 0.5 * T)


def test_own_beams_that_reach_past_the_limit_are_named_in_the_way():
    # a joint whose own beams reach 40 mm past both ends (a deep saddle): no room
    # within 30 mm, and nothing else to blame
    tall = np.array([[0.0, -0.5 * H - 40], [60, -0.5 * H - 40], [60, 0.5 * H + 40]])
    tall = np.vstack([tall, [[0.0, 0.5 * H + 40]]])
    m = np.eye(4)
    m[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # its plane holds the axis
    beam = Part("B1", "beam", tall, to_3d=m)
    placed, left = _place([(_disk("D1", 20, (0, 0, 0)), 0)], [(beam, (0, 1))])
    assert placed == []
    (out,) = left
    assert out.blocked_by == ("B1",)


def test_a_disk_does_not_go_past_a_part_that_would_cross_its_ties():
    # under the ends a bar leaves room 7.1 mm off them, but past it: the tie from
    # the disk's hole up to the beam's hole would go through the bar; over them a
    # bar beside the tie's path leaves room 8.1 mm off: the disk goes there
    from fabkit.fab.part import Hole

    ties = [(np.array([10.0, 0.0, -10.0]), Hole(10.0, 0.0, 4.0))]
    beams = [(_bar("B1", -24.0), (2, 3)), (_bar("B2", 25.0, across=-16.0), (2, 3))]
    blank = _disk("D1", 20, (0, 0, 0))
    (disk,), _ = _place([(blank, 0, ties)], beams)
    assert np.isclose(_height(disk), 28.0 + DISK_CLEAR + 0.5 * T)
    (untied,), _ = _place([(blank, 0)], beams)  # without ties: the nearer room
    assert np.isclose(_height(untied), -(27.0 + DISK_CLEAR + 0.5 * T))


def test_a_disk_keeps_off_the_ties_of_a_disk_placed_before_it():
    # D1 (placed first) ties to a hole 8 mm inside its v^- ends; D2 beside it, 8 mm
    # higher, whose slab under its own ends would lie across that tie (clear of D1
    # itself), goes over its ends
    from fabkit.fab.part import Hole

    ties = [(np.array([14.0, 0.0, -15.0]), Hole(14.0, 0.0, 4.0))]
    blanks = [
        (_disk("D1", 20, (0, 0, 0)), 0, ties),
        (_disk("D2", 20, (30, 0, 8)), 1),
    ]
    (d1, d2), left = _place(blanks, [])
    assert left == []
    assert _height(d1) == -(0.5 * H + 0.5 * T)
    assert _height(d2) == 8 + 0.5 * H + 0.5 * T
    (_, under), _ = _place([blanks[0][:2], blanks[1]], [])  # D1 without its tie
    assert _height(under) == 8 - 0.5 * H - 0.5 * T
