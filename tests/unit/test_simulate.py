"""The dry run: errors with line numbers, warnings, extents, time and lengths."""

from __future__ import annotations

import contextlib
import itertools
import math
import re
from unittest import mock

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fabkit.control.protocol import clean_block
from fabkit.gcode import planner
from fabkit.gcode import simulate as simulate_module
from fabkit.gcode.machine import load_machine
from fabkit.gcode.program import ARC, DWELL, LINEAR, RAPID
from fabkit.gcode.simulate import MAX_LISTED, simulate

ROUTER = load_machine("generic-router-800")
LASER = load_machine("diode-laser-400")
HEAD = "G21 G90 G17 G94\nG0 Z5\nM3 S12000\n"


def run(body, machine=ROUTER, **kw):
    head = HEAD if not machine.is_laser else "G21 G90 G17 G94\n"
    # ends as a program does: a fragment left with the spindle on is warned of
    tail = "" if any(end in body for end in ("M2\n", "M30\n")) else "M5\n"
    return simulate(head + body + tail, machine, **kw)


def _but_cut_from_start(sim):
    """The warnings but the one of a plunge at home, which many fixtures here make."""
    return [w for w in sim.warnings if "before any move in X or Y" not in w.message]


def kinds(sim):
    return [w.message.split(" ")[0] for w in sim.warnings]


@given(
    moves=st.lists(
        st.tuples(
            st.sampled_from("XYZ"),
            st.floats(-20, 200, allow_nan=False).map(lambda v: round(v, 3)),
        ),
        min_size=1,
        max_size=12,
    )
)
@settings(max_examples=60, deadline=None)
def test_extents_count_each_axis_from_its_first_move(moves):
    # the reference: walk the moves by hand; along each axis the extents take the
    # positions from the first move that changes it (home is not part of the job)
    sim = simulate(
        "G21 G90 G94\n" + "".join(f"G1 {a}{v} F1000\n" for a, v in moves), ROUTER
    )
    home = np.array([795.0, 795.0, 80.0])  # work coordinates of machine zero
    position, seen = home.copy(), [[], [], []]
    moved = [False, False, False]
    for a, v in moves:
        k = "XYZ".index(a)
        moved[k] = moved[k] or v != position[k]
        position[k] = v
        for j in range(3):
            if moved[j]:
                seen[j].append(position[j])
    lo, hi = sim.work_extents
    for j in range(3):
        values = seen[j] or [home[j]]
        assert lo[j] == pytest.approx(min(values), abs=1e-6)
        assert hi[j] == pytest.approx(max(values), abs=1e-6)


def test_a_clean_program_has_no_findings_and_adds_up():
    sim = run("G0 X10 Y10\nG1 Z-3 F300\nG1 X110 F1200\nG1 Y60\nG0 Z5\nM5\nM30\n")
    assert sim.ok
    assert not sim.warnings
    # lengths by hand: rapids from home (work 795, 795, 80) down to Z5, over to
    # (10, 10), back up 8 mm; cuts: 8 mm plunge, 100 + 50 mm along
    up = 80 - 5
    over = math.hypot(785, 785)
    assert sim.rapid_mm == pytest.approx(up + over + 8, abs=1e-6)
    assert sim.feed_mm == pytest.approx(8 + 150, abs=1e-6)
    assert sim.cut_mm == pytest.approx(3 + 150, abs=1e-6)  # the part below Z 0
    lo, hi = sim.work_extents
    # the job reaches Z 5 at most (its first G0 Z5); that move, at home X and Y,
    # does not make home part of the job's X and Y extents
    assert np.allclose(lo, [10, 10, -3])
    assert np.allclose(hi, [110, 60, 5])
    assert sim.time_s > (8 / 300 + 150 / 1200) * 60  # feeds alone, no acceleration


def test_a_rejected_line_is_an_error_with_its_number_and_grbl_code():
    sim = run("G0 X10\nG1 X20\nG41 X5\n")  # no feed rate yet; G41 unsupported
    assert not sim.ok
    found = {(e.line, e.code) for e in sim.errors}
    assert (5, 22) in found
    assert (6, 20) in found


def test_leaving_the_travel_is_an_error_naming_the_line_and_axis():
    sim = run("G0 X10 Y10\nG0 X900\nG0 X950\nG0 X10\n")
    assert not sim.ok
    (err,) = sim.errors
    assert err.line == 5
    assert err.more == 1
    assert "X = 105.000 mm (machine) is outside the travel -800.000 .. 0.000" in (
        err.message
    )


def test_each_axis_out_of_the_travel_is_named_on_the_line_that_takes_it_out():
    # line 5 takes X out; line 6 takes Z out while X is still out
    sim = run("G0 X10 Y10\nG0 X900\nG0 Z90\nG0 X10\n")
    assert [(e.line, e.message[:1]) for e in sim.errors] == [(5, "X"), (6, "Z")]
    assert [e.more for e in sim.errors] == [1, 1]


def test_an_arc_out_of_the_travel_is_named_by_how_far_it_goes():
    # a circle from work X5 with I-10 reaches work X-15, machine -810 (origin -795):
    # its first point past -800 says 0.3 mm, the origin must move by 10
    for arc in ("G2 X5 Y400 I-10 J0", "G3 X5 Y400 I-10 J0", "G2 X-15 Y400 R10"):
        sim = run(f"G0 X5 Y400\nG1 Z-1 F300\n{arc} F500\nG0 Z5\n")
        (err,) = sim.errors
        value = float(_TRAVEL.match(err.message)[2])
        assert value == pytest.approx(-810.0, abs=0.01), err.message


def test_a_coordinate_system_never_given_is_named_with_wcs_when_out_of_travel():
    # G55 not given: at machine zero, as on a controller where it was never set
    (x, y) = run("G55\nG0 X10 Y10\n").errors
    assert "--wcs G55=X,Y,Z" in x.message
    assert "--wcs G55=X,Y,Z" in y.message
    # in G55 the moves stay inside; the one out is in G54, whose zero was given
    (g54,) = run("G55\nG0 X-10 Y-10\nG54\nG0 X900\n").errors
    assert "--wcs" not in g54.message
    assert run("G55\nG0 X10 Y10\n", work_offsets={550: (-400, -400, -50)}).ok
    # a program that sets G55 itself (G10 L2 P2) needs no --wcs
    sim = run("G10 L2 P2 X0 Y0 Z0\nG55\nG0 X10 Y10\n")
    assert "--wcs" not in sim.errors[0].message


def test_the_work_origin_moves_the_travel_check():
    body = "G0 X700 Y10\n"
    assert run(body).ok
    assert not run(body, work_offset=(-300.0, -795.0, -80.0)).ok


@pytest.mark.parametrize(
    ("body", "machine", "kw", "first_word"),
    [
        ("G0 X10\nG1 Z-2 F200\nG0 X50\n", ROUTER, {}, "rapid"),  # sideways at depth
        ("G0 X10 Z-1\n", ROUTER, {}, "rapid"),  # rapid plunge into the stock
        ("M5\nG1 Z-2 F200\n", ROUTER, {}, "feed"),  # cutting with the spindle off
        ("M3 S0\nG1 Z-2 F200\n", ROUTER, {}, "feed"),  # ... or at S0, GRBL's off
        ("G1 X100 F20000\n", ROUTER, {}, "F20000"),  # above the 5000 mm/min rate
        ("M4 S500\nG0 X10\n", LASER, {"laser_mode": False}, "the"),  # laser on in G0
        ("M3 S30000\nG1 X10 F100\n", ROUTER, {}, "S30000"),  # above S max 24000
    ],
)
def test_each_warning(body, machine, kw, first_word):
    sim = run(body, machine, **kw)
    assert sim.ok
    assert first_word in kinds(sim), [str(w) for w in sim.warnings]


def test_a_laser_left_below_its_work_zero_is_no_rapid_in_the_stock():
    # a laser's Z is its focus, not a tool in the stock: with G54 zeroed 3 mm up
    # (virtual-grbl --stock 3) every G0 of a laser program had been "a rapid below
    # the stock surface"; a router's still is
    body = "M4 S0\nG0 X10 Y10\nG1 X50 S500 F3000\nG0 X60\n"
    laser = run(body, LASER, work_offset=(0.0, 0.0, 3.0))
    assert "rapid" not in kinds(laser), [str(w) for w in laser.warnings]
    router = run("G1 Z-2 F200\nG0 X10\nG0 X50\n", ROUTER)  # sideways at depth
    assert "rapid" in kinds(router), [str(w) for w in router.warnings]
    assert "(and 1 more line)" in str(router.warnings[kinds(router).index("rapid")])


def test_a_spindle_at_s0_is_named_as_maybe_standing_still():
    # M3 S0 (or M3 before any S) is off in GRBL on a PWM spindle: the bit would
    # stand in the stock (a relay-switched spindle runs, so the cut still counts)
    for body in ("M3 S0\nG1 Z-2 F200\nG1 X50\nG0 Z5\n", "S0\nG1 Z-2 F200\nG0 Z5\n"):
        sim = run(body)
        (w,) = _but_cut_from_start(sim)
        assert w.message.startswith("feed move below the stock surface")
        assert "at S0, which GRBL turns off on a PWM spindle" in w.message
        assert sim.cut_mm > 0
    sim = run("S1\nG1 Z-2 F200\nG0 Z5\n")  # below $31's minimum GRBL runs at it
    assert not _but_cut_from_start(sim)
    assert sim.cut_mm == pytest.approx(2.0)


def test_a_power_above_s_max_is_named_where_the_s_word_is():
    # S is modal: the line to fix is the one that set it, not the move that runs it
    # (HEAD's M3 has the spindle on already, so the G0 after the S runs at it)
    body = "G0 X10\nS30000\nG0 Z5\nM3\nG1 X20 F100\nG1 X30\nS2000\nG1 X40\n"
    sim = run(body)
    head = HEAD.count("\n")
    (w,) = [w for w in sim.warnings if w.message.startswith("S30000")]
    assert w.line == head + 2
    assert w.more == 0  # one S line, however many moves run at it
    assert f"first move at it is on line {head + 3}" in w.message
    # two S lines above S max: the first named, the second counted
    sim = run("M3 S25000\nG1 X10 F100\nS26000\nG1 X20\n")
    (w,) = [w for w in sim.warnings if "above S max" in w.message]
    assert (w.line, w.more) == (head + 1, 1)
    assert f"first move at it is on line {head + 2}" in w.message
    # S on the move's own line: no other line to name
    (w,) = run("G1 X10 F100 S30000\n").warnings
    assert w.line == head + 1
    assert "first move" not in w.message


CO2 = load_machine("co2-laser-600")  # air assist on M8


def test_a_co2_cut_without_air_assist_is_named_once_the_air_is_on_it_is_not():
    body = "M4 S500\nG1 X10 F1000\nG1 Y10\nM5\n"
    sim = run(body, CO2)
    assert sim.ok
    (w,) = sim.warnings
    assert (w.line, w.more) == (3, 1)
    assert "without air assist" in w.message
    assert "M8" in w.message
    assert not run("M8\n" + body + "M9\n", CO2).warnings
    assert not run(body, LASER).warnings  # the diode's pump has its own switch


def test_the_stock_surface_follows_the_programs_own_zero():
    # the program sets its own zero 30 mm above G54's, then cuts 2 mm deep with
    # the spindle off (M5): from G54's zero that looks 28 mm above the stock
    for zero in ("G10 L20 P1 Z0", "G92 Z0"):
        body = f"G0 Z30\n{zero}\nG0 Z5\nM5\nG1 Z-2 F100\nG1 X10\nG0 Z5\n"
        sim = run(body)
        assert sim.ok
        (w,) = _but_cut_from_start(sim)
        assert w.line == 8
        assert "spindle off" in w.message
        assert "work Z -2.000 mm" in w.message
        assert sim.cut_mm == 0.0  # nothing is cut with the spindle off
        sim = run(body.replace("M5\n", ""))
        assert not _but_cut_from_start(sim)
        assert sim.cut_mm == pytest.approx(2.0 + 785.0)  # down 2, then X 795 -> 10


def test_a_probe_move_is_named_as_assumed():
    (w,) = run("G38.2 Z-30 F100\nG0 Z5\n").warnings
    assert w.line == 4
    assert "without a touch" in w.message


def test_a_fabkit_program_made_for_another_machine_is_named():
    from fabkit.gcode.simulate import made_for

    head = "(fabkit sheet 1 of 3: 70 parts, plywood-6mm)\n(router big-router-2000, tool 3 mm)\n"
    assert made_for(head + "G0 X1\n") == (2, "big-router-2000")
    assert made_for("(laser co2-laser-600: kerf 0.2 mm, 2 passes)\nG0 X1\n") == (
        1,
        "co2-laser-600",
    )
    assert made_for("(router bits are sharp)\nG0 X1\n") is None  # no name, comma
    assert made_for("G0 X1\n(router big-router-2000, tool 3 mm)\n") == (
        2,
        "big-router-2000",
    )
    sim = simulate(head + "G21 G90\nG0 Z5\n", ROUTER)
    (w,) = sim.warnings
    assert w.line == 2
    assert "made for big-router-2000, not generic-router-800" in w.message
    own = head.replace("big-router-2000", ROUTER.name)
    assert not simulate(own + "G21 G90\nG0 Z5\n", ROUTER).warnings


def test_a_dwell_of_more_than_a_minute_names_the_seconds_rule():
    (w,) = run("G4 P5000\n").warnings
    assert w.line == 4
    assert "83.3 min" in w.message
    assert "P5" in w.message
    assert not run("G4 P5\nG4 P60\n").warnings


def test_a_straight_retract_and_a_laser_g0_in_laser_mode_are_fine():
    assert not run("G0 X10\nG1 Z-2 F200\nG0 Z5\n").warnings
    sim = run("M4 S500\nG0 X10\nG1 X20 F1000\nM5\n", LASER)
    assert sim.laser_mode
    assert not sim.warnings
    assert sim.cut_mm == pytest.approx(10.0)  # only the G1 fires


def test_repeated_problems_are_counted_not_listed():
    body = "".join(
        f"G0 X{10 + k} Y10\nG1 Z-1 F100\nG0 X{11 + k}\nG0 Z5\n" for k in range(30)
    )
    sim = run(body)
    (w,) = sim.warnings
    assert w.more == 29


def test_json_summary_has_the_figures():
    doc = run("G0 X10\nG1 Z-1 F100\nG0 Z5\n").to_json()
    assert doc["ok"] is True
    assert doc["motions"] == 4
    assert doc["work_extents_mm"]["min"][2] == pytest.approx(-1.0)
    assert doc["time_s"] > 0


# ----------------------------------------- vectorised checks against a plain loop

_TRAVEL = re.compile(
    r"([XYZ]) = (-?[\d.]+) mm \(machine\)(?:, work Z -?[\d.]+ mm,)? is outside the "
    r"travel"
)
_WARNING_KINDS = {
    "rapid (G0) below": "rapid-below",
    "feed move below": "cut-spindle-off",
    "feed move before any move in X or Y": "cut-from-start",
    "the laser is on during G0": "laser-g0",
    "no feed move fires the laser": "laser-never-fires",
    "mm/min is above what the moving axes allow": "feed-above-max",
    "is above S max": "power-above-max",
}


def _value(low, high):
    return st.floats(low, high, allow_nan=False).map(lambda v: f"{v:.3f}")


def _word(letter, low, high):
    return st.one_of(st.just(""), _value(low, high).map(letter.__add__))


def _axes(z_low, z_high):
    words = (_word("X", -30, 830), _word("Y", -30, 830), _word("Z", z_low, z_high))
    return st.tuples(*words).map(" ".join)


_LINES = st.one_of(
    st.builds("G0 {}".format, _axes(-4, 30)),
    st.builds("G1 {} F{}".format, _axes(-4, 30), _value(50, 20000)),
    st.builds("G1 {}".format, _axes(-4, 30)),
    # arcs relative to where the tool is, so that they are valid: full circles
    # (flat or helical) and arcs of radius 20 mm to a point at most 12 mm away
    st.builds(
        "G91 G{} X0 I{} J{} {}\nG90".format,
        st.sampled_from("23"),
        _value(-8, 8),
        _value(-8, 8),
        _word("Z", -4, 4),
    ),
    st.builds(
        "G91 G{} X{} Y{} R20\nG90".format,
        st.sampled_from("23"),
        _value(-8, 8),
        _value(-8, 8),
    ),
    st.builds("M{} S{}".format, st.sampled_from("345"), _value(0, 30000)),
    st.builds("S{}".format, _value(0, 30000)),
    st.just("G4 P0.2"),
    st.builds("G38.3 Z{} F100".format, _value(-10, 5)),
)
_PROGRAMS = st.builds(
    "G21 G90 G17 G94\n{}{}\n".format,
    st.sampled_from(
        ["", "G0 X10 Y10 Z5\nM3 S1000\nG1 F600\n", "M4 S500\n", "M5 S800\n"]
    ),
    st.lists(_LINES, max_size=16).map("\n".join),
)


def _reference(sim, machine, text):
    """Lengths and findings of ``sim`` recomputed motion by motion, in plain Python.

    Returns (cut, feed, rapid) in mm and {kind: (first line, further lines)}.
    """
    s_words = [n for n, row in enumerate(text.split("\n"), 1) if "S" in row]
    over_power = set()
    seg = sim.plan.segments
    low, high = machine.machine_bounds
    z0 = sim.work_offset[2]
    cut = feed = rapid = 0.0
    found = {}

    def note(kind, line):
        first, more = found.get(kind, (line, -1))
        found[kind] = (first, more + 1)

    feeds = [m for m in sim.motion_list if m.kind in (LINEAR, ARC)]
    never_fires = machine.is_laser and not any(
        m.spindle in (3, 4) and m.power > 0 for m in feeds
    )
    for k, m in enumerate(sim.motion_list):
        mine = [i for i in range(len(seg)) if seg.motion_indices[i] == k]
        if m.kind == DWELL:
            points = [tuple(m.start)]
        elif mine:
            points = [tuple(seg.starts_mm[mine[0]])] + [
                tuple(seg.ends_mm[i]) for i in mine
            ]
        else:
            points = [tuple(m.start), tuple(m.end)]
        pieces = list(itertools.pairwise(points))
        length = sum(math.dist(a, b) for a, b in pieces)
        below_length = 0.0
        for a, b in pieces:
            za, zb = a[2] - z0, b[2] - z0
            if za < 0 and zb < 0:
                below_length += math.dist(a, b)
            elif (za < 0) != (zb < 0):
                below_length += math.dist(a, b) * -min(za, zb) / abs(za - zb)
        lowest = min(p[2] for p in points) - z0
        is_below = lowest < -1e-6
        spinning = m.spindle in (3, 4)
        if m.kind == RAPID:
            rapid += length
        else:
            feed += length
        # a laser out of laser mode burns like a spindle runs: on G0 moves too
        beam = m.laser or machine.is_laser
        burns = m.kind in (LINEAR, ARC) or (m.kind == RAPID and beam and not m.laser)
        if burns and spinning:
            if beam and m.power > 0:
                cut += length
            elif not beam and is_below:
                cut += below_length
        # every axis and side the motion leaves the travel on, once per motion
        out = {
            (axis, "low" if p[axis] < low[axis] else "high")
            for p in points[1:] or points
            for axis in range(3)
            if not low[axis] - 1e-6 <= p[axis] <= high[axis] + 1e-6
        }
        for axis, side in sorted(out, key=lambda o: (o[0], o[1] == "high")):
            note(f"travel-{axis}-{side}", m.line)
        if m.kind == RAPID and not machine.is_laser:  # a laser's Z is its focus
            sideways = math.hypot(m.end[0] - m.start[0], m.end[1] - m.start[1]) > 1e-9
            if points[-1][2] - z0 < -1e-6 or (sideways and is_below):
                note("rapid-below", m.line)
        still = m.spindle == 0 or m.power <= 0  # GRBL: S0 is off, even with M3
        if m.kind in (LINEAR, ARC) and not m.laser and still and is_below:
            note("cut-spindle-off", m.line)
        home_xy = sim.motion_list[0].start[:2]
        if (
            m.kind in (LINEAR, ARC)
            and not machine.is_laser
            and is_below
            and all(tuple(p.end[:2]) == tuple(home_xy) for p in sim.motion_list[:k])
        ):
            note("cut-from-start", m.line)
        if (
            m.kind == RAPID
            and machine.is_laser
            and not m.laser
            and spinning
            and m.power > 0
        ):
            note("laser-g0", m.line)
        if never_fires and m.kind in (LINEAR, ARC):
            note("laser-never-fires", m.line)
        if m.kind != RAPID and m.kind != DWELL:
            # each planned piece in its own direction (an arc's chords turn with it)
            rates = machine.kinematics.max_rate_mm_min
            limit = min(
                (
                    rates[axis] * math.dist(a, b) / abs(b[axis] - a[axis])
                    for a, b in pieces
                    for axis in range(3)
                    if abs(b[axis] - a[axis]) > 1e-12 * math.dist(a, b)
                ),
                default=math.inf,
            )
            if m.feed_mm_min > limit * (1 + 1e-9):
                note("feed-above-max", m.line)
        if m.spindle and machine.s_max and m.power > machine.s_max * (1 + 1e-9):
            # named on the line of the S word in effect, once per such line
            setter = max(n for n in s_words if n <= m.line)
            if setter not in over_power:
                over_power.add(setter)
                note("power-above-max", setter)
    return (cut, feed, rapid), found


def _kind_of(finding, machine):
    if match := _TRAVEL.match(finding.message):
        axis = "XYZ".index(match[1])
        side = "low" if float(match[2]) < machine.machine_bounds[0][axis] else "high"
        return f"travel-{axis}-{side}"
    return next(
        (kind for text, kind in _WARNING_KINDS.items() if text in finding.message),
        None,
    )


@given(
    text=_PROGRAMS,
    machine=st.sampled_from([ROUTER, LASER]),
    laser_mode=st.sampled_from([None, False, True]),
    chunk=st.sampled_from([None, 1, 2, 5]),
)
def test_lengths_and_findings_match_a_motion_by_motion_reference(
    text, machine, laser_mode, chunk
):
    # chunk: the planner and the dry run's checks take their blocks and pieces a
    # chunk at a time (for programs of millions of arc chords); small chunks here
    with contextlib.ExitStack() as chunks:
        for module in (planner, simulate_module) if chunk else ():
            chunks.enter_context(mock.patch.object(module, "CHUNK_BLOCKS", chunk))
        sim = simulate(text, machine, laser_mode=laser_mode)
    assume(sim.motions and len(sim.errors) < MAX_LISTED)
    lengths, expected = _reference(sim, machine, text)
    assert (sim.cut_mm, sim.feed_mm, sim.rapid_mm) == pytest.approx(
        lengths, rel=1e-9, abs=1e-9
    )
    got = {}
    for finding in (*sim.errors, *sim.warnings):
        if (kind := _kind_of(finding, machine)) is not None:
            got[kind] = (finding.line, finding.more)
    assert got == expected
    # in line order; on one line, in the order a motion-by-motion pass meets them
    in_order = sorted(expected, key=lambda kind: expected[kind][0])
    assert list(got) == [k for k in in_order if k.startswith("travel")] + [
        k for k in in_order if not k.startswith("travel")
    ]


def test_a_full_circle_helix_is_limited_by_its_chords_not_its_ends():
    # desktop-router-300: X, Y 1000 mm/min, Z 600. A full turn's ends differ in Z
    # only, but its chords run mostly in X and Y: F700 is within what they allow
    desktop = load_machine("desktop-router-300")
    helix = "G0 X50 Y50\nG1 Z0 F200\nG2 X50 Y50 Z-0.3 I-1 J0 F700\n"
    assert not any(
        "above what the moving axes" in w.message for w in run(helix, desktop).warnings
    )
    plunge = "G0 X50 Y50\nG1 Z-0.3 F700\n"  # straight down: Z's 600 holds
    found = [w.message for w in run(plunge, desktop).warnings]
    assert any(
        "F700 mm/min is above what the moving axes allow (600" in m for m in found
    )


def test_a_laser_out_of_laser_mode_burns_on_every_move_while_on():
    # $32=0 on a laser: GRBL runs it like a spindle, on G1 and on G0 alike
    body = "G0 X10 Y10\nM3 S500\nG1 X60 F1000\nG0 X60 Y30\nG1 X10\nM5\nG0 X0 Y0\n"
    on = run(body, LASER)
    off = run(body, LASER, laser_mode=False)
    assert on.cut_mm == pytest.approx(100.0, abs=1e-6)  # the two G1 moves
    assert off.cut_mm == pytest.approx(120.0, abs=1e-6)  # and the G0 between them
    assert any("G0" in w.message for w in off.warnings)  # and it says so


@given(
    x=st.floats(1, 500).map(lambda v: round(v, 3)),
    y=st.floats(60, 500).map(lambda v: round(v, 3)),
    r=st.floats(0.5, 50).map(lambda v: round(v, 4)),
    clockwise=st.booleans(),
)
@settings(max_examples=80, deadline=None)
def test_an_r_half_circle_is_a_warning_not_an_error(x, y, r, clockwise):
    # GRBL decides 4 r^2 - d^2 < 0 in 32-bit floats: for d = 2 r exactly (a slot's
    # end written with R) it goes either way, so the dry run cannot say and warns
    end = round(x + 2 * r, 4)
    origin = ROUTER.work_origin_mm
    f32 = np.float32
    # numbers exact in 32 bits are the next test's: GRBL's arithmetic is known there
    assume(
        not all(
            float(f32(v)) == v
            for v in (x + origin[0], end + origin[0], y + origin[1], r)
        )
    )
    g = "G2" if clockwise else "G3"
    sim = run(f"G0 X{x} Y{y}\nG1 Z-1 F300\n{g} X{end} Y{y} R{r} F800\nG0 Z5\n")
    assert [e.code for e in sim.errors] == []
    assert any("half circle" in w.message and w.line == 6 for w in sim.warnings)
    (arc,) = [m for m in sim.motion_list if m.kind == ARC]
    assert arc.centre[0] - arc.start[0] == pytest.approx(end / 2 - x / 2, abs=1e-3)


@given(
    x=st.integers(80, 4000).map(lambda v: v / 8),
    k=st.integers(1, 100),
    triple=st.sampled_from([(1, 0, 1), (0, 1, 1), (3, 4, 5), (4, 3, 5), (5, 12, 13)]),
    clockwise=st.booleans(),
)
@settings(max_examples=100, deadline=None)
def test_an_r_half_circle_of_numbers_exact_in_32_bits_is_no_warning(
    x, k, triple, clockwise
):
    # eighths of a mm and a Pythagorean chord: exact in GRBL's 32-bit floats, where
    # 4 r^2 - x^2 - y^2 is exactly 0 and GRBL runs the arc; a textbook "G2 X20 R10"
    a, b, c = triple
    dx, dy, r = a * k / 8, b * k / 8, c * k / 16
    g = "G2" if clockwise else "G3"
    sim = run(f"G0 X{x} Y100\nG1 Z-1 F300\n{g} X{x + dx} Y{100 + dy} R{r} F800\n")
    assert [e.code for e in sim.errors if e.code is not None] == []  # no error 34
    assert not any("half circle" in w.message for w in sim.warnings)
    (arc,) = [m for m in sim.motion_list if m.kind == ARC]
    assert math.dist(arc.centre[:2], arc.start[:2]) == pytest.approx(r, abs=1e-6)


def test_an_r_clearly_too_small_is_error_34_saying_by_how_much():
    sim = run("G0 X0 Y10\nG1 Z-1 F300\nG2 X20 Y10 R9.999 F800\n")
    assert [e.code for e in sim.errors] == [34]
    assert "0.001 mm less than half the distance to the end (10.00000 mm)" in (
        sim.errors[0].message
    )
    assert not any("half circle" in w.message for w in sim.warnings)
    fine = run("G0 X0 Y10\nG1 Z-1 F300\nG2 X20 Y10 R10.01 F800\n")
    assert fine.errors == ()
    assert not any("half circle" in w.message for w in fine.warnings)


def test_a_long_g91_raster_warns_of_grbl_s_32_bit_drift():
    # 20,000 steps of 0.01 mm from X100 (an engraving raster written in G91): GRBL
    # adds each step to a 32-bit float; the reference does so with numpy's float32
    steps = ["G1 X0.01 F3000", *["G1 X0.01"] * 19_999]
    body = "G0 X100 Y100\nG91\nM3 S500\n" + "\n".join(steps) + "\nM5\nG90\n"
    sim = run(body, LASER)
    x32 = np.float32(100.0)
    exact = 100.0
    worst = 0.0
    for _ in steps:
        x32 = np.float32(x32 + np.float32(0.01))
        exact += 0.01
        worst = max(worst, abs(float(x32) - exact))
    (drift,) = [w for w in sim.warnings if "32-bit position" in w.message]
    assert f"{worst:.3f} mm from the exact one" in drift.message
    assert worst > 0.01
    short = run("G0 X300 Y100\nG91\nM3 S500\nG1 X0.1 F3000\nG1 X0.1\nM5\nG90\n", LASER)
    assert not any("32-bit" in w.message for w in short.warnings)


def test_a_block_delete_slash_and_lines_after_m30_are_warnings():
    text = (
        "G21 G90\nG0 Z5\n/G0 X10 Y10 (skip me)\nG0 X1 (a/b) ; c/d\nM30\n"
        "(a comment is no line)\n\nG0 X20\nG0 Y20\n"
    )
    sim = simulate(text, ROUTER)
    found = {(w.line, w.message.split(":")[0], w.more) for w in sim.warnings}
    assert (3, "'/' (block delete)", 0) in found  # a slash in a comment is none
    after = [w for w in sim.warnings if "after the program's end" in w.message]
    assert [(w.line, w.more) for w in after] == [(8, 1)]
    assert "M30 on line 5" in after[0].message
    assert sim.errors == ()  # GRBL runs both: warnings only
    assert sim.motion_list[-1].end[:2] == pytest.approx(
        (20 + ROUTER.work_origin_mm[0], 20 + ROUTER.work_origin_mm[1])
    )


def test_a_cut_below_the_z_travel_is_told_in_the_programs_own_z():
    # desktop-router-300: G54 Z at the bed top, 40 mm below machine zero, with 45 mm
    # of Z travel: the machine reaches work Z -5 (a 6.5 mm cut was told only in
    # machine figures, "Z = -46.5 mm (machine)")
    from fabkit.gcode.machine import load_machine
    from fabkit.gcode.simulate import simulate

    text = "G21 G90\nG0 X10 Y10 Z5\nM3 S1000\nG1 Z-6.5 F100\nG0 Z5\nM5\nM30\n"
    sim = simulate(text, load_machine("desktop-router-300"))
    (error,) = [e for e in sim.errors if "outside the travel" in e.message]
    assert error.line == 4
    assert "work Z -6.500" in error.message
    assert "reaches work Z -5.000 mm here" in error.message
    assert "cut less deep" in error.message


def test_a_program_that_ends_with_the_spindle_or_laser_on_is_named():
    (w,) = simulate(HEAD + "G0 X10\nG1 Z-1 F300\n", ROUTER).warnings
    assert "ends with the spindle on (M3 S12000 from line 3)" in w.message
    (w,) = simulate("G21 G90\nM3 S1000\nG1 X10 F600\n", LASER).warnings
    assert "keeps firing" in w.message
    assert not simulate(HEAD + "G0 X10\nM5\n", ROUTER).warnings
    assert not simulate(HEAD + "G0 X10\nM30\n", ROUTER).warnings


TOUCH_PLATE = """G21 G90 G17
G0 X10 Y10
G38.2 Z-20 F100
G92 Z20
G0 Z25
M3 S12000
G1 Z-3 F300
G1 X60 F800
M5
M30
"""


def test_moves_after_a_probe_set_zero_that_fit_some_touch_are_a_warning():
    # the dry run takes the probe to its end, machine Z -100, so G92 Z20 puts the
    # zero at -120 and the cut at Z-3 out of the travel; on the machine the probe
    # stops on the plate. The cut fits for a touch at -77 or higher (-77 - 20 - 3 is
    # the travel's end, -100), G0 Z25 for one at -5 or lower (-5 - 20 + 25 is its
    # top, 0)
    sim = simulate(TOUCH_PLATE, ROUTER)
    assert not sim.errors
    (warning,) = [w for w in sim.warnings if "outside the travel" in w.message]
    assert warning.line == 7  # the cut, with the zero at -120
    assert "probe move on line 3" in warning.message
    assert "touches between machine Z -77.000 .. -5.000" in warning.message


def test_moves_after_a_probe_set_zero_that_fit_no_touch_are_refused():
    # 0.1 above the travel's height apart: no touch puts both inside it
    text = TOUCH_PLATE.replace("G1 X60 F800", "G1 X60 F800\nG1 Z-77.1")
    sim = simulate(text, ROUTER)
    (error, *_) = sim.errors
    assert "set after the probe move on line 3" in error.message
    assert "machine Z -100.000" in error.message
    assert not [w for w in sim.warnings if "outside the travel" in w.message]


def test_a_probe_whose_end_is_outside_the_travel_says_it_is_the_probe():
    small = load_machine("desktop-router-300")
    error = simulate(TOUCH_PLATE, small).errors[0]
    assert error.line == 3
    assert "the probe move's end" in error.message
    assert "cut less deep" not in error.message


def test_without_a_probe_the_travel_message_is_unchanged():
    sim = simulate("G21 G90\nG0 Z-30\nM3 S1000\nG1 Z-60 F100\nM5\n", ROUTER)
    assert "probe" not in sim.errors[0].message


def test_short_fast_blocks_wait_for_the_serial_link():
    # a raster of 0.05 mm steps at 300 mm/s: the planner alone ran it at ~3,000
    # blocks a second; 13-byte lines at 11,520 bytes/s arrive at ~890 a second
    rows = ["G1 F18000"]
    rows += [f"G1 X{10 + 0.05 * k:.2f} S{k % 1000}" for k in range(4000)]
    text = "G21 G90\nM4 S0\nG0 X10 Y10\n" + "\n".join(rows) + "\nM5\nM2\n"
    sim = simulate(text, LASER)
    sent = sum(len(clean_block(x)) + 1 for x in text.splitlines() if clean_block(x))
    link = sent / (LASER.baud_rate / 10)
    assert sim.plan.total_s < link  # the planner alone outruns the link here
    assert sim.time_s >= link  # never faster than its bytes can come
    assert sim.link_wait_s > 0
    assert sim.time_s == pytest.approx(sim.plan.total_s + sim.link_wait_s)
    assert sim.motion_times_s.sum() == pytest.approx(sim.time_s)  # send's estimates
    # comments and spaces are not sent: they cost no link time
    spaced = "\n".join(f"{x.replace('X', ' X ')} (pixel)" for x in text.splitlines())
    assert simulate(spaced, LASER).time_s == pytest.approx(sim.time_s, rel=1e-12)
    # a slow cut never waits
    slow = simulate(HEAD + "G1 Z-1 F300\nG1 X100\nG1 Y100\nG0 Z5\nM5\nM30\n", ROUTER)
    assert slow.link_wait_s == 0.0
    assert slow.time_s == slow.plan.total_s


def test_a_rapid_into_the_spoilboard_is_refused_and_a_probed_zero_only_warned():
    stock_top = (-795.0, -795.0, -74.0)
    rapid = "G21 G90\nG0 X10 Y10 Z5\nM3 S10000\nG0 Z-15\nG0 X50\nG0 Z5\nM5\nM30\n"
    sim = simulate(rapid, ROUTER, work_offset=stock_top, spoilboard_is_error=True)
    (error,) = [e for e in sim.errors if "spoilboard" in e.message]
    assert error.line == 4  # the plunge, not the move after it
    touch = "G21 G90\nG0 X10 Y10 Z5\nG38.2 Z-10 F100\nG92 Z0\nG0 Z5\nM3 S12000\n"
    touch += "G1 Z-6.3 F300\nG1 X60 F800\nG0 Z5\nM5\nM30\n"
    sim = simulate(touch, ROUTER, work_offset=stock_top, spoilboard_is_error=True)
    assert not sim.errors
    assert any("spoilboard" in w.message for w in sim.warnings)


@pytest.mark.parametrize(
    ("text", "kinds"),
    [
        # spindle never on, then a rapid sideways out of the cut
        (
            "G21 G90\nG0 X10 Y10 Z5\nG1 Z-1 F300\nG1 X50\nG0 X60 Z5\nM30\n",
            {"cut-spindle-off", "rapid-below"},
        ),
        # M3 without S: the spindle at S0
        (
            "G21 G90\nM3\nG0 X10 Y10 Z5\nG1 Z-1 F300\nG1 X50\nG0 Z5\nM5\nM30\n",
            {"cut-spindle-off"},
        ),
    ],
    ids=["spindle-off-and-rapid", "s0"],
)
def test_send_s_spoilboard_check_keeps_the_spindle_off_and_rapid_warnings(text, kinds):
    # send dry-runs with spoilboard_is_error: the cut with the spindle off, the cut
    # at S0 and the rapid out of the stock sideways must still be warned of there
    # (the spoilboard check once took over the mask those warnings use)
    stock_top = (-795.0, -795.0, -74.0)
    plain = simulate(text, ROUTER, work_offset=stock_top)
    sent = simulate(text, ROUTER, work_offset=stock_top, spoilboard_is_error=True)
    assert kinds <= {w.kind for w in plain.warnings}
    assert [w.kind for w in sent.warnings] == [w.kind for w in plain.warnings]
    assert sent.errors == plain.errors == ()


def test_the_probe_note_is_only_where_a_zero_was_set_from_the_probe():
    # a G55 selected, or a G92.1, after a probe; an X error after a Z probe
    g55 = "G21 G90\nG0 X10 Y10 Z5\nG38.3 Z-2 F100\nG0 Z5\nG55\nG0 X-2000\nM30\n"
    sim = simulate(g55, ROUTER, work_offsets={550: (-100.0, -100.0, -20.0)})
    assert "probe move on line" not in sim.errors[0].message
    x_out = TOUCH_PLATE.replace("G1 X60 F800", "G1 X60 F800\nG0 X-2000")
    messages = {e.line: e.message for e in simulate(x_out, ROUTER).errors}
    assert "probe move on line 3" in messages[7]  # Z, set from the probe
    assert "probe move on line" not in messages[9]  # X: the probe moved Z only


def _travel(sim, kind):
    return [p for p in getattr(sim, kind) if "outside the travel" in p.message]


@settings(max_examples=60, deadline=None)
@given(
    start=st.floats(-15.0, 75.0),
    depth=st.floats(1.0, 60.0),
    plate=st.floats(0.0, 40.0),
    moves=st.lists(st.floats(-120.0, 120.0), min_size=1, max_size=4),
)
def test_the_touch_range_is_where_the_program_after_the_probe_fits(
    start, depth, plate, moves
):
    # G54 on the spoilboard (machine Z -80): work Z = machine Z + 80, travel -100 .. 0
    end = max(start - depth, -20.0)
    assume(start - end > 0.5)
    body = [f"G0 X10 Y10 Z{start:.3f}", "PROBE", f"G92 Z{plate:.3f}"]
    body += [f"G1 Z{z:.3f} F500" for z in moves]
    text = "G21 G90\n" + "\n".join(body) + "\nM30\n"

    def touching(work_z: float):  # the program as the machine runs it: a touch there
        return simulate(text.replace("PROBE", f"G1 Z{work_z:.4f} F100"), ROUTER)

    sim = simulate(text.replace("PROBE", f"G38.2 Z{end:.3f} F100"), ROUTER)
    warned = _travel(sim, "warnings")
    # a touch is on the stock, so no lower than the spoilboard's top: work Z 0
    if _travel(sim, "errors"):
        assert not warned
        for c in np.linspace(max(end, 0.0), max(start, 0.0), 41):  # none fits
            if end <= c <= start:
                assert _travel(touching(c), "errors")
    elif warned:
        low, high = map(
            float,
            re.search(
                r"between machine Z (\S+) \.\. (\S+):", warned[0].message
            ).groups(),
        )
        assert -80.0 - 1e-3 <= low <= high <= 0.0 + 1e-3  # on the stock, in travel
        for c in (low, 0.5 * (low + high), high):
            assert not _travel(touching(c + 80.0), "errors"), c
        for c in (low - 0.01, high + 0.01):  # just outside, where the probe reaches
            if end - 1e-9 <= c + 80.0 <= start + 1e-9 and c > -80.0:
                assert _travel(touching(c + 80.0), "errors"), c


def test_a_mode_switch_after_a_probe_set_zero_keeps_it_resting_on_the_probe():
    # G91 probing macro, then G90: the zero the interpreter records again at the mode
    # switch is the same one, still set where the probe stopped
    text = "G21 G90\nG0 Z15\nG0 X10 Y10\nG91\nG38.2 Z-35 F100\nG92 Z5\nG0 Z5\nG90\n"
    text += "M3 S10000\nG1 Z-3 F300\nG1 X50\nG0 Z10\nM5\nM30\n"
    sim = simulate(text, ROUTER)
    assert not sim.errors, sim.errors[0].message
    assert _travel(sim, "warnings")
    assert set(sim.touch_ranges) == {5}


def test_a_second_slower_probe_from_the_first_ones_zero_shifts_with_both():
    # fast probe, zero, retract 2 mm, slow probe, zero again: the second probe starts
    # from the first one's zero, so the two touches move the last zero together
    text = "G21 G90\nG0 Z40\nG0 X10 Y10\nG38.2 Z-10 F100\nG92 Z5\nG91 G0 Z2\n"
    text += "G38.2 Z-5 F25\nG92 Z5\nG90 G0 Z10\nM3 S10000\nG1 Z-10 F300\nG1 X50\n"
    text += "G0 Z10\nM5\nM30\n"
    sim = simulate(text, ROUTER)
    assert not sim.errors, sim.errors[0].message
    # as the machine runs it with both touches at machine Z -70 (G1 to the touch)
    touched = text.replace("G38.2 Z-10 F100", "G1 Z10 F100").replace(
        "G38.2 Z-5 F25", "G1 Z-2 F25"
    )
    assert not _travel(simulate(touched, ROUTER), "errors")


def test_a_cut_before_any_xy_move_is_warned_of_as_cutting_from_the_start():
    # no G0 to the start first: the plunge and the cut run from wherever the tool
    # stood (home here), which the extents leave out
    sim = run("G1 Z-1 F300\nG1 X10 Y10 F1000\nG1 X20\nG0 Z5\nM5\nM30\n")
    (warning,) = [w for w in sim.warnings if "before any move in X or Y" in w.message]
    assert warning.line == 4  # the plunge, after the 3 lines of HEAD
    assert "machine X 0.000 Y 0.000" in warning.message
    # going to the start above the stock first is the normal case: no warning
    sim = run("G0 X10 Y10\nG1 Z-1 F300\nG1 X20 F1000\nG0 Z5\nM5\nM30\n")
    assert not [w for w in sim.warnings if "before any move" in w.message]


def test_a_circle_whose_end_was_rounded_off_its_start_is_warned_of():
    # GRBL turns a G2 that ends 0.001 mm past its start (clockwise) the short way:
    # a 0.001 mm arc where a hole of 31 mm round was meant; the other way round,
    # and ending exactly on the start, it runs the whole circle
    body = "G0 X100 Y100\nG1 Z-1 F300\nG2 X100 Y100.001 I5 J0 F1000\n"
    sim = run(body + "G0 Z5\nM5\nM30\n")
    (w,) = [w for w in sim.warnings if "from where it starts" in w.message]
    assert w.line == 6
    assert "arc of 0.0010 mm, not the full circle of 31.416 mm" in w.message
    assert sim.cut_mm == pytest.approx(1.001, abs=1e-3)
    for arc in ("G2 X100 Y99.999 I5 J0 F1000", "G2 X100 Y100 I5 J0 F1000"):
        sim = run(body.replace("G2 X100 Y100.001 I5 J0 F1000", arc) + "G0 Z5\nM5\n")
        assert not [w for w in sim.warnings if "from where it starts" in w.message]
        assert sim.cut_mm > 30
