"""Where a stopped stream tells the operator to resume: fabkit.cli._stop_hint.

GRBL answers a line when it plans it, so the answered lines run ahead of the tool by
up to a planner's worth; on a dense program many more are answered between two
status reports. The hint must search the moves around the last answered line *when
the report came*, not the last one of all.
"""

from __future__ import annotations

import re

from fabkit.cli import _stop_hint
from fabkit.control.protocol import MachineState, Status
from fabkit.control.stream import StopPoint
from fabkit.gcode.machine import load_machine
from fabkit.gcode.simulate import simulate

MACHINE = load_machine("generic-router-800")


def _hint(sim, last, status, at, seen=None, planner=0, *, refused=None, unit_mm=1.0):
    stop = StopPoint(
        last_line=last,
        status=status,
        work_position=at,
        status_line=seen,
        planner_blocks=planner,
        refused=refused,
    )
    return _stop_hint(MACHINE, sim, stop, unit_mm=unit_mm)


def _dense(n: int = 400) -> str:
    """``n`` cuts of 0.2 mm along X at Y10, Z-1, one per line from line 5 on."""
    head = ["G21 G90 G17 G94", "G0 Z5 X10 Y10", "M3 S12000", "G1 Z-1 F2500"]
    return "\n".join([*head, *(f"X{10 + 0.2 * (k + 1):.1f}" for k in range(n))]) + "\n"


def _line_of_x(x: float) -> int:
    return 4 + round((x - 10) / 0.2)  # the cut ending at x (its start is 0.2 less)


def test_a_report_older_than_the_last_answer_is_searched_where_it_was_taken():
    sim = simulate(_dense(), MACHINE)
    status = Status(state=MachineState.RUN)
    at = (10 + 0.2 * 100 - 0.1, 10.0, -1.0)  # halfway along the cut to X30
    on = _line_of_x(30.0)
    seen, last = on + 10, on + 52  # 42 more lines answered after the report
    hint = _hint(sim, last, status, at, seen)
    assert f"had the tool on line {on}" in hint, hint
    assert f"when line {seen} was the last answered" in hint
    assert f"up to line {last}" in hint
    assert f"--resume-from {on}" in hint
    # taken as if the report were as new as the last answer, the tool is on none of
    # the moves near it (the old hint: "find the line to resume from")
    blind = _hint(sim, last, status, at)
    assert "on none of the last" in blind
    assert "--resume-from" not in blind


def test_a_report_as_new_as_the_last_answer_names_the_line_it_stopped_on():
    sim = simulate(_dense(), MACHINE)
    status = Status(state=MachineState.HOLD)
    on = _line_of_x(30.0)
    hint = _hint(sim, on + 10, status, (29.9, 10.0, -1.0), on + 10)
    found = re.search(r"the tool stopped on line (\d+) \(lines (\d+) to (\d+)", hint)
    assert found, hint
    assert (int(found[1]), int(found[2]), int(found[3])) == (on, on, on + 10)
    assert "may have gone on" not in hint


def test_a_position_off_every_near_move_is_said_as_last_seen_when_stale():
    sim = simulate(_dense(), MACHINE)
    status = Status(state=MachineState.RUN)
    hint = _hint(sim, 300, status, (200.0, 200.0, 5.0), 250)
    assert "the tool was last seen at work X200.000 Y200.000 Z5.000" in hint
    assert "moves up to line 250" in hint
    fresh = _hint(sim, 300, status, (200.0, 200.0, 5.0), 300)
    assert "the tool stopped at work X200.000" in fresh


def test_a_deeper_planner_than_the_profiles_is_searched_as_reported():
    # grblHAL boards hold 35 blocks: the tool may be 30 answered lines behind
    sim = simulate(_dense(), MACHINE)
    status = Status(state=MachineState.HOLD)
    on = _line_of_x(30.0)
    at, last = (29.9, 10.0, -1.0), on + 30
    hint = _hint(sim, last, status, at, last, 35)
    assert f"the tool stopped on line {on} " in hint, hint
    assert f"--resume-from {on}" in hint
    # with the profile's 15 blocks alone it is on none of the moves searched
    assert "on none of the last 16 moves" in _hint(sim, last, status, at)


def test_a_refused_line_is_not_named_when_the_tool_is_seen_far_before_it():
    # error on line `last`: the reset threw away what the planner held; the tool, 30
    # lines back, is beyond the 17 moves searched, so no line may be named, least
    # of all the refused one (resuming there would skip 30 moves never cut)
    sim = simulate(_dense(), MACHINE)
    status = Status(state=MachineState.IDLE)
    on = _line_of_x(30.0)
    at, last = (29.9, 10.0, -1.0), on + 30
    hint = _hint(sim, last, status, at, last, refused=last)
    assert "--resume-from" not in hint, hint
    assert f"(line {last}, which the controller refused, or one before it)" in hint
    # seen as deep as the controller's planner goes, the tool's own line is named
    deep = _hint(sim, last, status, at, last, 35, refused=last)
    assert f"--resume-from {on}" in deep, deep


def test_a_tool_off_every_move_after_a_refused_line_names_the_lines_that_ran():
    # error on a line in the middle: the lines after it ran from where it started,
    # which is why the tool is on none of the dry run's moves; those lines are named
    sim = simulate(_dense(), MACHINE)
    status = Status(state=MachineState.IDLE)
    refused = _line_of_x(30.0)
    last = refused + 8
    at = (55.0, 40.0, -1.0)  # nowhere on the program's path
    hint = _hint(sim, last, status, at, last, refused=refused)
    assert "--resume-from" not in hint, hint
    assert f"lines {refused + 1} to {last} were answered after it" in hint, hint


def test_a_machine_position_in_inches_is_read_as_inches():
    # no WCO before the stop: the hint takes the report's MPos less the profile's
    # origin, and with $13=1 that MPos is in inches
    sim = simulate(_dense(), MACHINE)
    on = _line_of_x(30.0)
    origin = MACHINE.work_origin_mm
    mpos_mm = (29.9 + origin[0], 10.0 + origin[1], -1.0 + origin[2])
    status = Status(state=MachineState.HOLD, mpos=tuple(v / 25.4 for v in mpos_mm))
    hint = _hint(sim, on + 5, status, None, on + 5, unit_mm=25.4)
    assert f"the tool stopped on line {on} " in hint, hint
