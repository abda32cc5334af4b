"""The dry run: errors with line numbers, warnings, extents, time and lengths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fabkit.gcode.machine import load_machine
from fabkit.gcode.simulate import simulate

ROUTER = load_machine("generic-router-800")
LASER = load_machine("diode-laser-400")
HEAD = "G21 G90 G17 G94\nG0 Z5\nM3 S12000\n"


def run(body, machine=ROUTER, **kw):
    head = HEAD if not machine.is_laser else "G21 G90 G17 G94\n"
    return simulate(head + body, machine, **kw)


def kinds(sim):
    return [w.message.split(" ")[0] for w in sim.warnings]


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
    # the first move starts at home; the job reaches Z 5 at most (its first G0 Z5)
    assert np.allclose(lo, [10, 10, -3])
    assert np.allclose(hi, [795, 795, 5])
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
        ("G1 X100 F20000\n", ROUTER, {}, "F20000"),  # above the 5000 mm/min rate
        ("M4 S500\nG0 X10\n", LASER, {"laser_mode": False}, "the"),  # laser on in G0
        ("M3 S30000\nG1 X10 F100\n", ROUTER, {}, "S30000"),  # above S max 24000
    ],
)
def test_each_warning(body, machine, kw, first_word):
    sim = run(body, machine, **kw)
    assert sim.ok
    assert first_word in kinds(sim), [str(w) for w in sim.warnings]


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
