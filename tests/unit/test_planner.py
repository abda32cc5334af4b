"""GRBL's motion model (fabkit.gcode.planner) against closed forms and a per-block reference.

Every expected time here comes from kinematics on paper (accelerate at ``a`` to ``v``,
cruise, decelerate), or from :func:`reference_plan`, a deliberately plain per-block
simulation of GRBL's buffer written independently of the vectorised planner.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from unittest import mock

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fabkit.errors import InvalidInputError
from fabkit.gcode import planner
from fabkit.gcode.planner import Plan, plan
from fabkit.gcode.program import ARC, DWELL, LINEAR, PROBE, RAPID, Kinematics, Motion
from fabkit.tolerances import TOL

ORIGIN = (0.0, 0.0, 0.0)


def _machine(rate=6000.0, accel=100.0, **kwargs) -> Kinematics:
    """Equal axes unless given per axis: rate in mm/min, acceleration in mm/s^2."""
    rates = rate if isinstance(rate, tuple) else (rate,) * 3
    accels = accel if isinstance(accel, tuple) else (accel,) * 3
    return Kinematics(max_rate_mm_min=rates, acceleration_mm_s2=accels, **kwargs)


def _move(start, end, feed_mm_min=600.0, kind=LINEAR, line=1, **kwargs) -> Motion:
    start = tuple(float(c) for c in start)
    end = tuple(float(c) for c in end)
    return Motion(
        line=line, kind=kind, start=start, end=end, feed_mm_min=feed_mm_min, **kwargs
    )


def _polyline(points, feed_mm_min=600.0, kind=LINEAR) -> list[Motion]:
    return [
        _move(a, b, feed_mm_min, kind, line=i + 1)
        for i, (a, b) in enumerate(itertools.pairwise(points))
    ]


def _dwell(at, seconds, line=1) -> Motion:
    return Motion(
        line=line, kind=DWELL, start=at, end=at, feed_mm_min=0.0, dwell_s=seconds
    )


def _arc(start, end, centre, feed_mm_min=600.0, clockwise=False, **kwargs) -> Motion:
    return Motion(
        line=1,
        kind=ARC,
        start=tuple(map(float, start)),
        end=tuple(map(float, end)),
        feed_mm_min=feed_mm_min,
        centre=tuple(map(float, centre)),
        clockwise=clockwise,
        **kwargs,
    )


def profile_time(length, v_in, v_nom, v_out, accel):
    """Accelerate from ``v_in`` towards ``v_nom``, cruise, decelerate to ``v_out``."""
    d_up = (v_nom**2 - v_in**2) / (2 * accel)
    d_down = (v_nom**2 - v_out**2) / (2 * accel)
    if d_up + d_down <= length:  # trapezoid
        return (
            (v_nom - v_in) / accel
            + (length - d_up - d_down) / v_nom
            + (v_nom - v_out) / accel
        )
    v_peak = math.sqrt((2 * accel * length + v_in**2 + v_out**2) / 2)  # triangle
    return (v_peak - v_in) / accel + (v_peak - v_out) / accel


def grbl_arc_segments(sweep_rad, radius, tolerance):
    """GRBL's $12 rule: arc length over the chord whose sagitta is the tolerance.

    Below r = tol the rule breaks down; there, the fewest chords within tolerance.
    """
    if radius < tolerance:
        if 2 * radius <= tolerance:
            widest = 2 * math.pi  # any chord is within 2 r <= tol
        else:
            widest = 2 * math.acos(1 - tolerance / radius)
        return max(1, math.ceil(abs(sweep_rad) / widest - 1e-9))
    half_chord = math.sqrt(tolerance * (2 * radius - tolerance))
    return max(1, math.floor(0.5 * abs(sweep_rad) * radius / half_chord))


# --- the reference: one block at a time, a literal buffer of planner_blocks blocks ---


def _reference_blocks(motions, kin):
    """Blocks as dicts: length, unit vector, acceleration, nominal speed, stop flag."""
    rate = [r / 60.0 for r in kin.max_rate_mm_min]
    acc = list(kin.acceleration_mm_s2)
    blocks = []
    position = motions[0].start if motions else ORIGIN
    must_stop = True
    after_halt = False
    for index, m in enumerate(motions):
        if m.sync_before or after_halt or m.kind in (DWELL, PROBE):
            must_stop = True
        after_halt = m.kind in (DWELL, PROBE)
        if m.kind == DWELL:
            continue
        if m.kind == ARC:
            targets = _reference_arc_points(position, m, kin.arc_tolerance_mm)
        else:
            targets = [m.end]
        for target in targets:
            delta = [t - p for t, p in zip(target, position, strict=True)]
            length = math.sqrt(sum(d * d for d in delta))
            position = target
            if length <= 1e-9:
                continue  # no steps: GRBL drops the block
            unit = [d / length for d in delta]
            moving = [i for i in range(3) if unit[i] != 0.0]
            block_accel = min(acc[i] / abs(unit[i]) for i in moving)
            block_rate = min(rate[i] / abs(unit[i]) for i in moving)
            feed = math.inf if m.kind == RAPID else m.feed_mm_min / 60.0
            nominal = min(feed, block_rate)
            nominal = max(nominal, kin.minimum_feed_mm_min / 60.0)
            blocks.append(
                {
                    "motion": index,
                    "length": length,
                    "unit": unit,
                    "accel": block_accel,
                    "nominal": nominal,
                    "stop": must_stop,
                }
            )
            must_stop = False
    return blocks


def _reference_arc_points(position, m, tolerance):
    a0, a1, axis = m.plane
    cx, cy = m.centre[a0], m.centre[a1]
    rx, ry = position[a0] - cx, position[a1] - cy
    ex, ey = m.end[a0] - cx, m.end[a1] - cy
    start_angle = math.atan2(ry, rx)
    sweep = math.atan2(ey, ex) - start_angle
    if m.clockwise:
        while sweep >= -5e-7:
            sweep -= 2 * math.pi
        while sweep < -2 * math.pi - 5e-7:
            sweep += 2 * math.pi
        sweep -= 2 * math.pi * m.turns
    else:
        while sweep <= 5e-7:
            sweep += 2 * math.pi
        while sweep > 2 * math.pi + 5e-7:
            sweep -= 2 * math.pi
        sweep += 2 * math.pi * m.turns
    radius = math.hypot(rx, ry)
    count = grbl_arc_segments(sweep, radius, tolerance)
    points = []
    for i in range(1, count):
        angle = start_angle + sweep * i / count
        point = [0.0, 0.0, 0.0]
        point[a0] = cx + radius * math.cos(angle)
        point[a1] = cy + radius * math.sin(angle)
        point[axis] = position[axis] + (m.end[axis] - position[axis]) * i / count
        points.append(tuple(point))
    return [*points, m.end]


def _reference_junction_sq(prev, block, kin):
    """Highest entry speed squared of ``block`` after ``prev`` (junction deviation)."""
    if block["stop"]:
        return 0.0
    u0, u1 = prev["unit"], block["unit"]
    cos_theta = -sum(a * b for a, b in zip(u0, u1, strict=True))
    if cos_theta > 0.999999:
        junction = 0.0
    elif cos_theta < -0.999999:
        junction = math.inf
    else:
        diff = [b - a for a, b in zip(u0, u1, strict=True)]
        norm = math.sqrt(sum(d * d for d in diff))
        diff = [d / norm for d in diff]
        along = min(
            kin.acceleration_mm_s2[i] / abs(diff[i]) for i in range(3) if diff[i] != 0
        )
        sin_half = math.sqrt(0.5 * (1 - cos_theta))
        junction = along * kin.junction_deviation_mm * sin_half / (1 - sin_half)
    return min(junction, prev["nominal"] ** 2, block["nominal"] ** 2)


def reference_plan(motions, kin):
    """Per-motion durations, boundary speeds (mm/s) and blocks, one block at a time.

    While block ``i`` runs, the buffer holds blocks ``i .. i + B - 1`` (fewer at a
    sync or at the end), and the machine must be able to stop at the end of the last
    one: a backward pass over that buffer gives block ``i``'s exit speed, limited by
    what it can reach from its entry.
    """
    blocks = _reference_blocks(motions, kin)
    for i, block in enumerate(blocks):
        block["max_entry_sq"] = (
            0.0 if i == 0 else _reference_junction_sq(blocks[i - 1], block, kin)
        )
    speeds_sq = [0.0] * (len(blocks) + 1)
    for i, block in enumerate(blocks):
        last = min(i + kin.planner_blocks - 1, len(blocks) - 1)
        for j in range(i + 1, last + 1):
            if blocks[j]["stop"]:  # nothing after a sync is in the buffer yet
                last = j - 1
                break
        limit = 0.0
        for j in range(last, i, -1):
            reach = limit + 2 * blocks[j]["accel"] * blocks[j]["length"]
            limit = min(blocks[j]["max_entry_sq"], reach)
        reachable = speeds_sq[i] + 2 * block["accel"] * block["length"]
        speeds_sq[i + 1] = min(limit, reachable)
    durations = [0.0] * len(motions)
    for i, m in enumerate(motions):
        if m.kind == DWELL:
            durations[i] += m.dwell_s
    for i, block in enumerate(blocks):
        durations[block["motion"]] += profile_time(
            block["length"],
            math.sqrt(speeds_sq[i]),
            block["nominal"],
            math.sqrt(speeds_sq[i + 1]),
            block["accel"],
        )
    return durations, [math.sqrt(s) for s in speeds_sq], blocks


# --- closed forms: single moves ---


def test_single_move_is_a_trapezoid():
    # 10 mm/s at 100 mm/s^2: 0.1 s and 0.5 mm to get there, as long to stop
    result = plan([_move(ORIGIN, (100, 0, 0), 600.0)], _machine(accel=100.0))
    assert result.total_s == pytest.approx(0.1 + 99.0 / 10.0 + 0.1, rel=1e-12)
    assert result.total_s == pytest.approx(profile_time(100, 0, 10, 0, 100), rel=1e-12)
    seg = result.segments
    assert len(seg) == 1
    assert seg.peak_mm_s[0] == pytest.approx(10.0)
    assert seg.entry_mm_s[0] == 0.0
    assert seg.exit_mm_s[0] == 0.0
    assert result.durations_s.tolist() == [result.total_s]
    assert result.lengths_mm[0] == pytest.approx(100.0)
    assert result.cut_length_mm == pytest.approx(100.0)
    assert result.travel_length_mm == 0.0


def test_short_move_is_a_triangle():
    # reaching 10 mm/s and stopping needs 1 mm; in 0.4 mm the peak is sqrt(a L)
    result = plan([_move(ORIGIN, (0, 0.4, 0), 600.0)], _machine(accel=100.0))
    peak = math.sqrt(100.0 * 0.4)
    assert result.segments.peak_mm_s[0] == pytest.approx(peak)
    assert result.total_s == pytest.approx(2 * peak / 100.0, rel=1e-12)


def test_multi_axis_move_is_limited_by_its_slowest_axis():
    # u = (0.6, 0.8, 0): X allows 20/0.6 = 33 mm/s, Y 10/0.8 = 12.5 mm/s;
    # X allows 200/0.6 mm/s^2, Y 50/0.8 = 62.5 mm/s^2
    kin = _machine(rate=(1200.0, 600.0, 300.0), accel=(200.0, 50.0, 10.0))
    result = plan([_move(ORIGIN, (30, 40, 0), 1e6)], kin)
    seg = result.segments
    assert seg.nominal_mm_s[0] == pytest.approx(12.5)
    assert seg.acceleration_mm_s2[0] == pytest.approx(62.5)
    assert result.total_s == pytest.approx(50 / 12.5 + 12.5 / 62.5, rel=1e-12)
    # a programmed feed below the axis limit is kept
    slow = plan([_move(ORIGIN, (30, 40, 0), 300.0)], kin)
    assert slow.segments.nominal_mm_s[0] == pytest.approx(5.0)
    assert slow.total_s == pytest.approx(profile_time(50, 0, 5, 0, 62.5), rel=1e-12)


def test_z_only_move_uses_z_limits():
    kin = _machine(rate=(6000.0, 6000.0, 300.0), accel=(500.0, 500.0, 20.0))
    result = plan([_move(ORIGIN, (0, 0, -10), 1000.0)], kin)
    assert result.segments.nominal_mm_s[0] == pytest.approx(5.0)
    assert result.segments.acceleration_mm_s2[0] == pytest.approx(20.0)
    assert result.total_s == pytest.approx(10 / 5 + 5 / 20, rel=1e-12)


def test_rapids_use_the_axis_rates():
    kin = _machine(rate=(6000.0, 3000.0, 600.0), accel=1000.0)
    # along X: 100 mm/s
    rapid = plan([_move(ORIGIN, (200, 0, 0), math.inf, RAPID)], kin)
    assert rapid.segments.nominal_mm_s[0] == pytest.approx(100.0)
    assert rapid.total_s == pytest.approx(200 / 100 + 100 / 1000, rel=1e-12)
    assert rapid.is_rapid.tolist() == [True]
    assert rapid.travel_length_mm == pytest.approx(200.0)
    assert rapid.cut_length_mm == 0.0
    # diagonal XY: Y's 50 mm/s at |u_y| = 1/sqrt(2) allows 70.7 mm/s along the move
    diagonal = plan([_move(ORIGIN, (100, 100, 0), math.inf, RAPID)], kin)
    assert diagonal.segments.nominal_mm_s[0] == pytest.approx(50 * math.sqrt(2))
    # a feed above the axis rates is clipped to the same speed
    fast = plan([_move(ORIGIN, (100, 100, 0), 1e9)], kin)
    assert fast.total_s == pytest.approx(diagonal.total_s, rel=1e-12)
    # a rapid ignores whatever feed it carries
    carried = plan([_move(ORIGIN, (200, 0, 0), 10.0, RAPID)], kin)
    assert carried.total_s == pytest.approx(rapid.total_s, rel=1e-12)


def test_feeds_below_the_minimum_are_raised():
    kin = _machine(accel=100.0, minimum_feed_mm_min=60.0)  # 1 mm/s
    result = plan([_move(ORIGIN, (10, 0, 0), 0.5)], kin)
    assert result.segments.nominal_mm_s[0] == pytest.approx(1.0)
    assert result.total_s == pytest.approx(profile_time(10, 0, 1, 0, 100), rel=1e-12)


# --- junctions ---


def test_right_angle_corner_uses_junction_deviation():
    a, delta, v = 500.0, 0.02, 50.0
    kin = _machine(accel=a, junction_deviation_mm=delta)
    moves = _polyline([ORIGIN, (100, 0, 0), (100, 100, 0)], feed_mm_min=v * 60)
    result = plan(moves, kin)
    # the junction direction (-1, 1, 0)/sqrt(2) allows a / (1/sqrt(2)) = a sqrt(2)
    sin_half = math.sin(math.radians(90) / 2)
    v_corner = math.sqrt(a * math.sqrt(2) * delta * sin_half / (1 - sin_half))
    assert v_corner < v
    assert result.segments.exit_mm_s[0] == pytest.approx(v_corner, rel=1e-12)
    assert result.segments.entry_mm_s[1] == pytest.approx(v_corner, rel=1e-12)
    first = profile_time(100, 0, v, v_corner, a)
    second = profile_time(100, v_corner, v, 0, a)
    assert result.durations_s == pytest.approx([first, second], rel=1e-12)
    assert result.total_s == pytest.approx(first + second, rel=1e-12)


@pytest.mark.parametrize("angle_deg", [10.0, 45.0, 120.0, 170.0])
def test_junction_speed_follows_the_formula_at_any_angle(angle_deg):
    a, delta = 200.0, 0.05
    kin = _machine(rate=1e6, accel=a, junction_deviation_mm=delta)
    turn = math.radians(angle_deg)  # how far the direction turns at the corner
    corner = (50.0, 0.0, 0.0)
    end = (50 + 50 * math.cos(turn), 50 * math.sin(turn), 0.0)
    result = plan(_polyline([ORIGIN, corner, end], feed_mm_min=1e6), kin)
    theta = (
        math.pi - turn
    )  # the angle between the reversed first direction and the second
    diff = np.array([math.cos(turn) - 1, math.sin(turn), 0.0])
    diff /= np.linalg.norm(diff)
    along = min(a / abs(c) for c in diff if c != 0)
    s = math.sin(theta / 2)
    expected = math.sqrt(along * delta * s / (1 - s))
    assert result.segments.exit_mm_s[0] == pytest.approx(expected, rel=1e-9)


def test_reversal_stops_and_nominal_speeds_cap_the_junction():
    kin = _machine(accel=100.0)
    back = plan(_polyline([ORIGIN, (10, 0, 0), (0, 0, 0)]), kin)
    assert back.segments.exit_mm_s[0] == 0.0
    single = profile_time(10, 0, 10, 0, 100)
    assert back.total_s == pytest.approx(2 * single, rel=1e-12)
    # straight on from 10 mm/s into a 5 mm/s move: the junction is 5 mm/s
    fast, slow = _move(ORIGIN, (10, 0, 0), 600.0), _move((10, 0, 0), (20, 0, 0), 300.0)
    result = plan([fast, slow], kin)
    assert result.segments.exit_mm_s[0] == pytest.approx(5.0)
    expected = profile_time(10, 0, 10, 5, 100) + profile_time(10, 5, 5, 0, 100)
    assert result.total_s == pytest.approx(expected, rel=1e-12)


# --- look-ahead over the planner buffer ---


def test_collinear_pieces_take_as_long_as_one_move():
    kin = _machine(accel=100.0)
    whole = plan([_move(ORIGIN, (100, 0, 0), 600.0)], kin)
    points = [(10.0 * i, 0.0, 0.0) for i in range(11)]
    pieces = plan(_polyline(points, 600.0), kin)
    assert len(pieces.segments) == 10
    assert pieces.total_s == pytest.approx(whole.total_s, rel=1e-12)
    assert pieces.lengths_mm.sum() == pytest.approx(100.0)
    # pieces shorter than the 0.5 mm it takes to stop: still one move if the buffer
    # holds enough of them (14 x 0.1 mm > 0.5 mm)
    fine = plan(_polyline([(0.1 * i, 0.0, 0.0) for i in range(1001)], 600.0), kin)
    assert fine.total_s == pytest.approx(whole.total_s, rel=1e-9)


def test_a_buffer_of_one_stops_after_every_block():
    kin = _machine(accel=100.0, planner_blocks=1)
    points = [(10.0 * i, 0.0, 0.0) for i in range(11)]
    result = plan(_polyline(points, 600.0), kin)
    assert result.total_s == pytest.approx(10 * profile_time(10, 0, 10, 0, 100))


@pytest.mark.parametrize("planner_blocks", [15, 5, 2])
def test_tiny_collinear_pieces_are_limited_by_the_buffer(planner_blocks):
    # While a block runs, the buffer holds it and the B - 1 blocks after it, and the
    # machine must be able to stop at the end of them: its exit speed is at most
    # sqrt(2 a (B - 1) L). From rest it gains 2 a L in v^2 per block, and near the end
    # it must be able to stop, so the v^2 at junction k is 2 a L min(k, N - k, B - 1).
    a, piece, n = 100.0, 0.01, 200
    kin = _machine(accel=a, planner_blocks=planner_blocks)
    feed = 100.0  # mm/s, far above what the buffer allows
    result = plan(_polyline([(piece * i, 0, 0) for i in range(n + 1)], feed * 60), kin)
    k = np.arange(n + 1)
    v_sq = 2 * a * piece * np.minimum(np.minimum(k, n - k), planner_blocks - 1)
    speeds = np.r_[result.segments.entry_mm_s, result.segments.exit_mm_s[-1]]
    np.testing.assert_allclose(speeds, np.sqrt(v_sq), rtol=1e-9, atol=1e-12)
    steady = math.sqrt(2 * a * (planner_blocks - 1) * piece)
    assert speeds.max() == pytest.approx(steady)
    # inside each block the machine speeds up and slows down again (a triangle)
    expected = sum(
        profile_time(piece, math.sqrt(v_sq[i]), feed, math.sqrt(v_sq[i + 1]), a)
        for i in range(n)
    )
    assert result.total_s == pytest.approx(expected, rel=1e-9)
    assert result.segments.peak_mm_s.max() == pytest.approx(
        math.sqrt(steady**2 + a * piece)
    )
    # and this is much slower than the same line in one block
    single = plan([_move(ORIGIN, (piece * n, 0, 0), feed * 60)], kin)
    assert result.total_s > single.total_s


# --- arcs ---


def test_full_circle_takes_its_length_at_the_feed():
    r, v, a, tol = 10.0, 10.0, 1000.0, 0.002
    kin = _machine(accel=a, arc_tolerance_mm=tol)
    start = (r, 0.0, 0.0)
    result = plan([_arc(start, start, ORIGIN, feed_mm_min=v * 60)], kin)
    seg = result.segments
    n = grbl_arc_segments(2 * math.pi, r, tol)
    assert n == math.floor(math.pi * r / math.sqrt(tol * (2 * r - tol)))
    assert len(seg) == n
    radii = np.linalg.norm(seg.ends_mm[:, :2], axis=1)
    np.testing.assert_allclose(radii, r, rtol=1e-12)
    np.testing.assert_allclose(seg.ends_mm[-1], start, atol=1e-12)
    np.testing.assert_allclose(seg.lengths_mm, 2 * r * math.sin(math.pi / n), rtol=1e-9)
    # every junction is faster than the feed, and the 0.05 mm ramps fit in one chord
    assert np.all(seg.entry_mm_s[1:] == pytest.approx(v))
    chords = n * 2 * r * math.sin(math.pi / n)
    expected = (
        chords / v
        + v / (2 * seg.acceleration_mm_s2[0])
        + v / (2 * seg.acceleration_mm_s2[-1])
    )
    assert result.total_s == pytest.approx(expected, rel=1e-9)
    assert result.total_s == pytest.approx(2 * math.pi * r / v + v / a, rel=1e-4)
    assert result.lengths_mm[0] == pytest.approx(chords)


@pytest.mark.parametrize(
    ("radius", "sweep_deg", "tol"),
    [(10.0, 360.0, 0.002), (5.0, 90.0, 0.002), (50.0, 180.0, 0.01), (0.3, 270.0, 0.1)],
)
def test_arc_segment_count_follows_the_tolerance_rule(radius, sweep_deg, tol):
    sweep = math.radians(sweep_deg)
    end = (radius * math.cos(sweep), radius * math.sin(sweep), 0.0)
    arc = _arc((radius, 0, 0), end, ORIGIN)
    result = plan([arc], _machine(arc_tolerance_mm=tol))
    n = len(result.segments)
    assert n == grbl_arc_segments(sweep, radius, tol)
    # the chord of the tolerance's sagitta, 2 sqrt(tol (2 r - tol)), fits n times into
    # the arc but not n + 1 times: each chord's sagitta is about the tolerance (GRBL
    # rounds the count down, so up to ((n + 1) / n)^2 times it)
    sagitta = radius * (1 - math.cos(sweep / n / 2))
    assert sagitta <= tol * ((n + 1) / n) ** 2 * (1 + 1e-9)
    assert radius * (1 - math.cos(sweep / (n + 1) / 2)) < tol * (1 + 1e-9)


@pytest.mark.parametrize(
    ("radius", "sweep_deg", "chords"),
    [(0.0005, 180.0, 1), (0.0009, 270.0, 1), (0.00101, 360.0, 2), (0.0019, 360.0, 2)],
)
def test_arcs_smaller_than_the_tolerance_take_few_chords(radius, sweep_deg, chords):
    # GRBL's rule asks for ever more chords as r nears tol / 2; take the fewest chords
    # whose sagitta is within the tolerance instead
    sweep = math.radians(sweep_deg)
    end = (radius * math.cos(sweep), radius * math.sin(sweep), 0.0)
    result = plan([_arc((radius, 0, 0), end, ORIGIN)], _machine(arc_tolerance_mm=0.002))
    assert len(result.segments) == chords
    assert radius * (1 - math.cos(sweep / chords / 2)) <= 0.002


@pytest.mark.parametrize("clockwise", [True, False])
def test_arc_direction(clockwise):
    # from (10, 0) to (0, -10) around the origin: a quarter clockwise, 3/4 otherwise
    arc = _arc((10, 0, 0), (0, -10, 0), ORIGIN, clockwise=clockwise)
    seg = plan([arc], _machine()).segments
    mid = (seg.starts_mm + seg.ends_mm) / 2
    angles = np.arctan2(mid[:, 1], mid[:, 0])
    if clockwise:
        assert np.all((angles < 0) & (angles > -math.pi / 2))
        assert len(seg) == grbl_arc_segments(math.pi / 2, 10.0, 0.002)
    else:
        assert np.all(np.diff(np.unwrap(angles)) > 0)
        assert len(seg) == grbl_arc_segments(3 * math.pi / 2, 10.0, 0.002)


def test_helix_moves_its_linear_axis_evenly():
    arc = _arc((5, 0, 0), (5, 0, -3), ORIGIN, clockwise=True)
    seg = plan([arc], _machine()).segments
    n = grbl_arc_segments(2 * math.pi, 5.0, 0.002)
    assert len(seg) == n
    np.testing.assert_allclose(np.diff(seg.ends_mm[:, 2]), -3 / n, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(seg.ends_mm[:, :2], axis=1), 5.0)


def test_arcs_in_other_planes_and_extra_turns():
    # G18 (Z, X plane, Y linear): a half circle in XZ from (0,0,5) to (0,0,-5)
    arc = _arc((0, 2, 5), (0, 2, -5), (0, 2, 0), plane=(2, 0, 1), clockwise=False)
    seg = plan([arc], _machine()).segments
    np.testing.assert_allclose(seg.ends_mm[:, 1], 2.0)
    np.testing.assert_allclose(np.hypot(seg.ends_mm[:, 0], seg.ends_mm[:, 2]), 5.0)
    # counter-clockwise in (Z, X) from +Z goes through +X
    assert seg.ends_mm[:, 0].max() == pytest.approx(5.0, abs=0.01)
    # P2: one extra turn, twice the chords of a full circle
    once = plan([_arc((5, 0, 0), (5, 0, 0), ORIGIN)], _machine()).segments
    twice = plan([_arc((5, 0, 0), (5, 0, 0), ORIGIN, turns=1)], _machine()).segments
    assert len(twice) == grbl_arc_segments(4 * math.pi, 5.0, 0.002)
    assert len(twice) in (2 * len(once), 2 * len(once) + 1)


# --- stops: dwell, sync, probe ---


def test_dwell_adds_its_seconds_and_stops():
    kin = _machine(accel=100.0)
    one = profile_time(10, 0, 10, 0, 100)
    moves = [
        _move(ORIGIN, (10, 0, 0)),
        _dwell((10.0, 0.0, 0.0), 2.5),
        _move((10, 0, 0), (20, 0, 0)),
    ]
    result = plan(moves, kin)
    assert result.durations_s == pytest.approx([one, 2.5, one], rel=1e-12)
    assert result.total_s == pytest.approx(2 * one + 2.5, rel=1e-12)
    assert plan([_dwell(ORIGIN, 1.25)], kin).total_s == 1.25
    assert plan([], kin).total_s == 0.0


def test_sync_before_forces_a_stop():
    kin = _machine(accel=100.0)
    whole = profile_time(20, 0, 10, 0, 100)
    one = profile_time(10, 0, 10, 0, 100)
    first = _move(ORIGIN, (10, 0, 0))
    assert plan([first, _move((10, 0, 0), (20, 0, 0))], kin).total_s == pytest.approx(
        whole
    )
    synced = _move((10, 0, 0), (20, 0, 0), sync_before=True)
    result = plan([first, synced], kin)
    assert result.segments.exit_mm_s[0] == 0.0
    assert result.total_s == pytest.approx(2 * one, rel=1e-12)
    # a zero-length motion (say an M-code's) passes its sync on to the next move
    empty = _move((10, 0, 0), (10, 0, 0), sync_before=True)
    result = plan([first, empty, _move((10, 0, 0), (20, 0, 0))], kin)
    assert result.total_s == pytest.approx(2 * one, rel=1e-12)
    assert result.durations_s[1] == 0.0


def test_probe_is_a_linear_move_between_stops():
    kin = _machine(accel=100.0)
    one = profile_time(10, 0, 10, 0, 100)
    moves = [
        _move(ORIGIN, (10, 0, 0)),
        _move((10, 0, 0), (20, 0, 0), kind=PROBE),
        _move((20, 0, 0), (30, 0, 0)),
    ]
    assert plan(moves, kin).durations_s == pytest.approx([one] * 3, rel=1e-12)


def test_zero_length_moves_do_not_break_a_line():
    kin = _machine(accel=100.0)
    moves = [
        _move(ORIGIN, (10, 0, 0)),
        _move((10, 0, 0), (10, 0, 0)),
        _move((10, 0, 0), (20, 0, 0)),
    ]
    result = plan(moves, kin)
    assert len(result.segments) == 2
    assert result.total_s == pytest.approx(profile_time(20, 0, 10, 0, 100))


# --- the result object and input checks ---


def test_plan_arrays_are_read_only_and_aligned():
    moves = _polyline([ORIGIN, (10, 0, 0), (10, 10, 0)])
    moves.insert(1, _dwell((10.0, 0.0, 0.0), 1.0))
    result = plan(moves, _machine())
    assert isinstance(result, Plan)
    assert result.durations_s.shape == (3,)
    for array in (
        result.durations_s,
        result.segments.ends_mm,
        result.segments.exit_mm_s,
    ):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1.0
    assert result.segments.motion_indices.tolist() == [0, 2]
    times = result.segment_start_times_s
    assert times[0] == 0.0
    assert times[1] == pytest.approx(result.durations_s[0] + 1.0)
    assert result.motion_start_times_s[2] == pytest.approx(times[1])


@pytest.mark.parametrize(
    ("kin", "match"),
    [
        (_machine(rate=(6000.0, 0.0, 100.0)), "max_rate_mm_min"),
        (_machine(accel=(1.0, 1.0, math.nan)), "acceleration_mm_s2"),
        (_machine(junction_deviation_mm=-0.1), "junction_deviation_mm"),
        (_machine(arc_tolerance_mm=0.0), "arc_tolerance_mm"),
        (_machine(planner_blocks=0), "planner_blocks"),
    ],
)
def test_bad_kinematics_are_refused(kin, match):
    with pytest.raises(InvalidInputError, match=match):
        plan([_move(ORIGIN, (1, 0, 0))], kin)


def test_bad_motions_are_refused():
    kin = _machine()
    with pytest.raises(InvalidInputError, match="kind 'jog'"):
        plan([_move(ORIGIN, (1, 0, 0), kind="jog")], kin)
    with pytest.raises(InvalidInputError, match="without a centre"):
        plan([_move(ORIGIN, (1, 0, 0), kind=ARC)], kin)
    with pytest.raises(InvalidInputError, match="finite"):
        plan([_move(ORIGIN, (math.inf, 0, 0))], kin)
    with pytest.raises(InvalidInputError, match="dwell_s"):
        plan([_dwell(ORIGIN, -1.0)], kin)


def test_strict_mode_checks_that_motions_join():
    gap = [_move(ORIGIN, (1, 0, 0)), _move((2, 0, 0), (3, 0, 0), line=7)]
    assert TOL.strict  # switched on by tests/conftest.py
    with pytest.raises(InvalidInputError, match="line 7: motion starts at"):
        plan(gap, _machine())


# --- the vectorised planner against the per-block reference ---


_directions = st.one_of(
    st.just("straight"),
    st.just("reverse"),
    st.tuples(*[st.integers(-20, 20)] * 3),
    st.tuples(*[st.floats(-5, 5, allow_nan=False)] * 3),
)
_steps = st.tuples(
    _directions,
    st.floats(0.01, 30.0),
    st.sampled_from([LINEAR, LINEAR, LINEAR, RAPID, PROBE, DWELL]),
    st.sampled_from([0.001, 60.0, 300.0, 1200.0, 6000.0, 1e5]),
    st.booleans(),
)
_kinematics = st.builds(
    Kinematics,
    max_rate_mm_min=st.tuples(*[st.sampled_from([300.0, 1000.0, 5000.0, 20000.0])] * 3),
    acceleration_mm_s2=st.tuples(*[st.sampled_from([10.0, 100.0, 500.0, 3000.0])] * 3),
    junction_deviation_mm=st.sampled_from([0.0, 0.002, 0.01, 0.1]),
    arc_tolerance_mm=st.sampled_from([0.002, 0.01, 0.1]),
    planner_blocks=st.integers(1, 20),
    minimum_feed_mm_min=st.sampled_from([1.0, 30.0]),
)


def _random_polyline(steps, sync_rate):
    motions, position, direction = [], (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)
    for i, (dir_spec, length, kind, feed, sync) in enumerate(steps):
        if dir_spec == "straight":
            delta = tuple(length * d for d in direction)
        elif dir_spec == "reverse":
            delta = tuple(-length * d for d in direction)
        else:
            delta = tuple(float(d) for d in dir_spec)
        norm = math.sqrt(sum(d * d for d in delta))
        if norm > 0:
            direction = tuple(d / norm for d in delta)
        if kind == DWELL:
            motions.append(_dwell(position, length / 10, line=i + 1))
            continue
        end = tuple(p + d for p, d in zip(position, delta, strict=True))
        motions.append(
            _move(
                position,
                end,
                math.inf if kind == RAPID else feed,
                kind,
                line=i + 1,
                sync_before=sync and i % sync_rate == 0,
            )
        )
        position = end
    return motions


def _check_against_reference(motions, kin):
    result = plan(motions, kin)
    durations, speeds, blocks = reference_plan(motions, kin)
    seg = result.segments
    assert len(seg) == len(blocks)
    np.testing.assert_allclose(result.durations_s, durations, rtol=1e-9, atol=1e-12)
    assert result.total_s == pytest.approx(sum(durations), rel=1e-9, abs=1e-12)
    if blocks:
        np.testing.assert_allclose(seg.entry_mm_s, speeds[:-1], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(seg.exit_mm_s, speeds[1:], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(
            seg.nominal_mm_s, [b["nominal"] for b in blocks], rtol=1e-9
        )
        np.testing.assert_allclose(
            seg.acceleration_mm_s2, [b["accel"] for b in blocks], rtol=1e-9
        )
        assert seg.motion_indices.tolist() == [b["motion"] for b in blocks]
    return result


def _check_physics(result):
    seg = result.segments
    eps = 1e-9
    nominal = seg.nominal_mm_s
    # never faster than the block allows, entry and exit within both blocks' limits
    assert np.all(seg.peak_mm_s <= nominal * (1 + eps))
    assert np.all(seg.entry_mm_s <= nominal * (1 + eps))
    assert np.all(seg.exit_mm_s <= nominal * (1 + eps))
    assert np.all(
        seg.peak_mm_s >= np.maximum(seg.entry_mm_s, seg.exit_mm_s) * (1 - eps)
    )
    # rest to rest, and the speed is continuous from block to block
    if len(seg):
        assert seg.entry_mm_s[0] == 0.0
        assert seg.exit_mm_s[-1] == 0.0
        np.testing.assert_array_equal(seg.exit_mm_s[:-1], seg.entry_mm_s[1:])
    # every profile is possible with its acceleration: v^2 changes by at most 2 a L,
    # the ramps fit in the block, and the time is at least the time at the peak
    reach = 2 * seg.acceleration_mm_s2 * seg.lengths_mm
    change = np.abs(seg.exit_mm_s**2 - seg.entry_mm_s**2)
    assert np.all(change <= reach * (1 + 1e-7) + 1e-9)
    ramps = (2 * seg.peak_mm_s**2 - seg.entry_mm_s**2 - seg.exit_mm_s**2) / (
        2 * seg.acceleration_mm_s2
    )
    assert np.all(ramps <= seg.lengths_mm * (1 + 1e-7) + 1e-9)
    assert np.all(seg.durations_s >= seg.lengths_mm / seg.peak_mm_s * (1 - eps))
    assert np.all(np.diff(result.segment_start_times_s) >= -1e-12)


@given(
    steps=st.lists(_steps, min_size=1, max_size=40),
    kin=_kinematics,
    sync_rate=st.integers(1, 7),
)
def test_random_polylines_match_the_reference(steps, kin, sync_rate):
    motions = _random_polyline(steps, sync_rate)
    result = _check_against_reference(motions, kin)
    _check_physics(result)


_arc_steps = st.lists(
    st.tuples(
        st.floats(0.05, 20.0),  # radius
        # end angle from the start; 0 is a full circle; angles within GRBL's
        # 5e-7 rad of a full turn are left out (rounding decides those)
        st.one_of(
            st.just(0.0),
            st.floats(-2 * math.pi, 2 * math.pi).filter(
                lambda t: min(abs(t), abs(abs(t) - 2 * math.pi)) > 1e-6
            ),
        ),
        st.floats(0, 2 * math.pi),  # where on the circle the arc starts
        st.booleans(),  # clockwise
        st.sampled_from([0.0, 0.0, -1.0, 2.5]),  # helix travel
        st.sampled_from([(0, 1, 2), (2, 0, 1), (1, 2, 0)]),  # G17, G18, G19
        st.booleans(),  # a straight move after the arc
    ),
    min_size=1,
    max_size=8,
)


def _random_arcs(steps):
    motions, position = [], (0.0, 0.0, 0.0)
    for radius, turn, phase, clockwise, helix, plane, line_after in steps:
        a0, a1, axis = plane
        centre = list(position)
        centre[a0] -= radius * math.cos(phase)
        centre[a1] -= radius * math.sin(phase)
        end = list(position)
        end[a0] = centre[a0] + radius * math.cos(phase + turn)
        end[a1] = centre[a1] + radius * math.sin(phase + turn)
        end[axis] += helix
        arc = _arc(position, end, centre, 1200.0, clockwise, plane=plane)
        motions.append(arc)
        position = arc.end
        if line_after:
            nxt = (position[0] + 3.0, position[1] + 1.0, position[2])
            motions.append(_move(position, nxt, 2000.0))
            position = nxt
    return motions


@given(steps=_arc_steps, kin=_kinematics)
def test_random_arcs_match_the_reference(steps, kin):
    result = _check_against_reference(_random_arcs(steps), kin)
    _check_physics(result)


@given(
    polyline=st.lists(_steps, min_size=1, max_size=25),
    arcs=_arc_steps,
    kin=_kinematics,
    chunk=st.integers(1, 12),
)
def test_a_program_planned_in_chunks_matches_the_reference(polyline, arcs, kin, chunk):
    # millions of arc chords are planned a chunk of blocks at a time: a chunk's
    # first junction, its look-ahead and its profiles must not see the cut
    motions = _random_polyline(polyline, 3)
    shift = np.asarray(motions[-1].end if motions else (0.0, 0.0, 0.0))
    for move in _random_arcs(arcs):  # on from where the polyline ended
        centre = None if move.centre is None else tuple(np.add(move.centre, shift))
        motions.append(
            dataclasses.replace(
                move,
                start=tuple(np.add(move.start, shift)),
                end=tuple(np.add(move.end, shift)),
                centre=centre,
            )
        )
    with mock.patch.object(planner, "CHUNK_BLOCKS", chunk):
        result = _check_against_reference(motions, kin)
    _check_physics(result)
    whole = plan(motions, kin)
    np.testing.assert_allclose(result.durations_s, whole.durations_s, rtol=1e-12)
    np.testing.assert_array_equal(result.segments.ends_mm, whole.segments.ends_mm)


@pytest.mark.parametrize("growth", [1.02, 1.1, 0.95])
def test_long_acceleration_runs_match_the_reference(growth):
    # collinear pieces that grow: the machine keeps accelerating over hundreds of
    # blocks, the longest run the forward pass has to carry
    lengths = 0.01 * growth ** np.arange(300)
    points = np.zeros((301, 3))
    points[1:, 0] = np.cumsum(lengths)
    points[1:, 1] = 0.5 * points[1:, 0]
    motions = _polyline([tuple(p) for p in points], feed_mm_min=1e5)
    kin = _machine(rate=1e6, accel=50.0)
    _check_physics(_check_against_reference(motions, kin))


def test_a_long_random_program_matches_the_reference():
    rng = np.random.default_rng(7)
    steps = rng.normal(size=(3000, 3)) * rng.choice([0.01, 0.3, 5.0], size=(3000, 1))
    steps[rng.random(3000) < 0.3] = steps[0]  # runs of collinear pieces
    points = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
    motions = _polyline([tuple(p) for p in points], feed_mm_min=3000.0)
    kin = _machine(rate=(5000.0, 5000.0, 1000.0), accel=(300.0, 200.0, 50.0))
    _check_physics(_check_against_reference(motions, kin))
