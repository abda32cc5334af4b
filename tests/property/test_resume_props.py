"""Resuming a program part-way ends in the same place, with the same moves."""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fabkit.errors import GCodeError, InvalidInputError
from fabkit.gcode.interpreter import Interpreter
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import parse_line
from fabkit.gcode.resume import resume_plan

MACHINE = load_machine("generic-router-800")

coord = st.integers(min_value=5, max_value=300).map(float)
feed = st.sampled_from([300.0, 600.0, 1500.0])


@st.composite
def programs(draw) -> list[str]:
    """Router programs mixing modes: units, distance, spindle, modal motions, arcs."""
    lines = ["G21 G90 G17 G94", "G0 Z5", f"M3 S{draw(st.sampled_from([8000, 12000]))}"]
    absolute, arc = True, False
    for _ in range(draw(st.integers(min_value=3, max_value=25))):
        kind = draw(
            st.sampled_from(["g0", "g1", "modal", "arc", "plunge", "mode", "s"])
        )
        x, y = draw(coord), draw(coord)
        if kind == "g0":
            lines += ["G90 G0 Z5", f"G0 X{x:g} Y{y:g}"]
            absolute = True
        elif kind == "g1":
            lines.append(f"G90 G1 X{x:g} Y{y:g} F{draw(feed):g}")
            absolute = True
        elif kind == "modal" and absolute:
            lines.append(f"X{x:g} Y{y:g}" + (" R400" if arc else ""))
            continue
        elif kind == "modal":
            step = f"X{draw(st.integers(-5, 5))} Y{draw(st.integers(-5, 5))}"
            lines.append(step + (" R400" if arc else ""))
            continue
        elif kind == "arc":
            lines.append(f"G90 G2 X{x:g} Y{y:g} R400 F{draw(feed):g}")
            absolute, arc = True, True
            continue
        elif kind == "plunge":
            lines.append(f"G90 G1 Z{-draw(st.integers(1, 6)):d} F{draw(feed) / 3:g}")
            absolute = True
        elif kind == "mode":
            lines.append("G91")
            absolute = False
            continue
        else:
            lines.append(f"S{draw(st.sampled_from([6000, 10000, 14000]))}")
            continue
        arc = False
    lines += ["G90 G0 Z5", "M5", "M30"]
    return lines


def run(lines: list[str], at=None) -> tuple[Interpreter, list]:
    it = Interpreter(
        work_offsets={540: MACHINE.work_origin_mm},
        **({"machine_position": at} if at is not None else {}),
    )
    executed = []
    for number, line in enumerate(lines, start=1):
        executed.append((number, it.execute(parse_line(line, number))))
    return it, executed


def moves(motions) -> list[tuple]:
    return [
        (m.kind, tuple(round(v, 6) for v in m.end), m.feed_mm_min, m.spindle, m.power)
        for m in motions
    ]


@settings(max_examples=60, deadline=None)
@given(lines=programs(), data=st.data())
def test_resumed_program_moves_as_the_whole_one(lines, data):
    start = data.draw(st.integers(min_value=2, max_value=len(lines)))
    text = "\n".join(lines) + "\n"
    try:
        whole, whole_moves = run(lines)
    except GCodeError:  # an arc that ends where it starts, say
        assume(False)
    try:
        resume = resume_plan(text, start, MACHINE)
    except InvalidInputError as err:  # relative moves from an unknown start
        if "depends on where the job started" not in str(err):
            raise
        assume(False)
    here = (0.0, -10.0, 0.0)  # where the machine stands when the resume starts
    before = [m for n, ms in whole_moves if n < resume.line for m in ms]
    still = [all(abs(m.end[k] - m.start[k]) <= 1e-6 for m in before) for k in range(3)]
    if any(s and h != 0.0 for s, h in zip(still, here, strict=True)):
        # an axis nothing moved before the line: the job goes on from where the
        # tool is on it, as the whole program would from there
        whole, whole_moves = run(
            lines, tuple(h if s else 0.0 for h, s in zip(here, still, strict=True))
        )
    # the resumed job: the preamble from wherever the machine is, then the rest
    it = Interpreter(work_offsets={540: MACHINE.work_origin_mm}, machine_position=here)
    for line in resume.preamble:
        it.execute(parse_line(line))
    resumed = []
    for number in range(resume.line, len(lines) + 1):
        sent = resume.text_of(number, lines[number - 1])
        resumed += it.execute(parse_line(sent, number))
    expected = [m for n, ms in whole_moves if n >= resume.line for m in ms]
    assert moves(resumed) == moves(expected)
    assert it.work_position == pytest.approx(whole.work_position)
    assert it.modal == whole.modal


def test_a_g92_offset_before_the_line_is_refused():
    text = "G21 G90\nG0 X10\nG92 X0\nG1 X5 F100\nX10\n"
    with pytest.raises(InvalidInputError, match="G92"):
        resume_plan(text, 5, MACHINE)


def test_a_g10_l20_zero_set_where_a_probe_stopped_is_refused_for_a_later_line():
    # the zero rests on where the probe touched; set again from the program's own
    # words it would be where the probe ends without a touch (7 mm deeper, say)
    text = "G21 G90\nG0 X10 Y10 Z5\nG38.2 Z-10 F100\nG10 L20 P1 Z5\nG0 Z5\n"
    text += "M3 S10000\nG1 Z-2 F300\nG1 X40\nG0 Z5\nM5\nM30\n"
    with pytest.raises(InvalidInputError, match="probe on line 3"):
        resume_plan(text, 8, MACHINE)
    assert resume_plan(text, 3, MACHINE).line == 3  # from the probe on: it probes


def test_a_line_whose_start_follows_the_job_s_start_is_refused():
    # a laser tool's "current position" job is all G91: where line 8 starts depends
    # on where the job began, and the preamble went there from machine zero
    laser = load_machine("diode-laser-400")
    text = "G21 G17 G54\nG91\nM4\nG0 X5 Y5\nG1 X20 S600 F1500\nG1 Y20\n"
    text += "G1 X-20\nG1 Y-20 S0\nM5\nG90\nM2\n"
    with pytest.raises(InvalidInputError, match="depends on where the job started"):
        resume_plan(text, 7, laser)
    # absolute moves first, relative after: the start no longer matters
    anchored = text.replace("G0 X5 Y5", "G90 G0 X5 Y5\nG91")
    assert resume_plan(anchored, 8, laser).line == 8


def test_comment_lines_move_the_start_to_the_next_block():
    text = "G21 G90\nG0 X10\n(next part)\n\nG1 X20 F300\n"
    assert resume_plan(text, 3, MACHINE).line == 5


def test_inch_and_incremental_modes_are_restored_last():
    text = "G20 G90\nG0 X0 Y0 Z0\nG91 G1 X1 F10\nX1\n"
    r = resume_plan(text, 4, MACHINE)
    assert r.preamble[0].startswith("G21 G90")  # the preamble moves in mm, absolute
    assert r.preamble[-1] == "G20 G91 F10"
    assert r.position_mm == pytest.approx((25.4, 0.0, 0.0))


def test_line_at_measures_an_arc_along_its_curve():
    from fabkit.gcode.interpreter import interpret
    from fabkit.gcode.parser import parse_program
    from fabkit.gcode.resume import line_at

    text = "G21 G90 G17\nG0 X0 Y0\nG2 X20 Y0 I10 J0 F600\nG1 X14 Y6\n"
    motions = interpret(parse_program(text)[0]).motions
    # stopped on top of the half circle: 10 mm from its chord, 5.7 mm from line 4
    assert line_at(motions, (10.0, 10.0, 0.0)) == 3
    assert line_at(motions, (14.5, 5.0, 0.0)) == 4


def test_line_at_names_the_earliest_of_moves_through_the_same_point():
    """A plunge and the retract above the same point: the tool at Z 2 may be on
    either; the plunge is named, so that resuming there cannot skip the cut."""
    from fabkit.gcode.interpreter import interpret
    from fabkit.gcode.parser import parse_program
    from fabkit.gcode.resume import line_at

    text = (
        "G21 G90\nG0 X10 Y10 Z5\nG1 Z-1 F100\nG1 X30\nG1 Y30\nG1 X10\nG1 Y10\nG0 Z5\n"
    )
    motions = interpret(parse_program(text)[0]).motions
    assert line_at(motions, (10.0, 10.0, 2.0)) == 3
    assert line_at(motions, (20.0, 10.0, -1.0)) == 4  # on the lap: one move only


def test_line_at_names_no_line_when_the_tool_is_off_every_move():
    from fabkit.gcode.interpreter import interpret
    from fabkit.gcode.parser import parse_program
    from fabkit.gcode.resume import LINE_AT_WITHIN_MM, line_at

    text = "G21 G90\nG0 X10 Y10\nG1 X30 F100\n"
    motions = interpret(parse_program(text)[0]).motions
    # the tool 2 mm beside the cut: the dry run did not start where the job did
    assert line_at(motions, (20.0, 12.0, 0.0)) is None
    off = 0.9 * LINE_AT_WITHIN_MM
    assert line_at(motions, (20.0, 10.0 + off, 0.0)) == 3
    # only the window's moves count: the first line's move lies outside a window of 1
    assert line_at(motions, (5.0, 5.0, 0.0)) == 2
    assert line_at(motions, (5.0, 5.0, 0.0), window=1) is None


@pytest.mark.parametrize(("dwell", "waited"), [(8, 8), (2, 5), (None, 5)])
def test_the_spindle_waits_the_longer_of_the_machines_and_the_programs_dwell(
    dwell, waited
):
    # generic-router-800 spins up in 5 s; a material may have asked the program for
    # a longer wait after its M3 (8 s), which a resumed job must wait too
    assert MACHINE.spindle.spin_up_s == 5
    wait = f"G4 P{dwell}\n" if dwell is not None else ""
    text = f"G21 G90\nG0 Z5\nM3 S12000\n{wait}G0 X10 Y10\nG1 Z-2 F300\nG1 X50 F1200\n"
    r = resume_plan(text, len(text.splitlines()), MACHINE)
    assert [b for b in r.preamble if b.startswith("G4")] == [f"G4 P{waited}"]


@pytest.mark.parametrize(
    ("entry", "feed"),
    [
        ("G1 Z-2 F300", 300.0),  # a straight plunge: its feed
        # a 10 mm ramp down 2 mm at F1500: Z went down at 1500 * 2 / hypot(10, 2)
        ("G1 X10 Z-2 F1500", 1500 * 2 / math.hypot(10, 2)),
    ],
)
def test_the_tool_goes_down_no_faster_than_the_program_went_down(entry, feed):
    # a ramp's cutting feed was taken for a plunge feed: G1 Z-3.15 F1500 straight
    # into the wood, where the profile plunges at 400
    m = load_machine("generic-router-800")
    text = f"G21 G90\nG0 Z5\nM3 S12000\nG0 X0 Y0 Z0\n{entry}\nG1 X50 F1500\nX90\n"
    r = resume_plan(text, 7, m)
    down = [b for b in r.preamble if b.startswith("G1 Z")]
    assert len(down) == 1
    assert float(down[0].split("F")[1]) == pytest.approx(feed, rel=1e-3)


def test_a_resume_before_the_first_move_moves_nothing_itself():
    # the preamble went to the dry run's start, machine zero: with G54 zeroed on the
    # stock that was Z above the travel, and the controller stopped in ALARM:2
    text = "(router x)\nG21 G90 G17 G94 G54\nG0 Z10\nM3 S18000\nG4 P5\nG0 X20 Y20\n"
    for line in (1, 2, 3):
        r = resume_plan(text, line, MACHINE)
        assert not any(p.startswith(("G0", "G1")) for p in r.preamble), r.preamble
    # after the G0 Z10 only Z has gone anywhere: up there, X and Y left as they are
    after = resume_plan(text, 4, MACHINE)
    assert after.preamble[1] == "G0 Z10.000"
    assert not any(p.startswith("G0 X") for p in after.preamble), after.preamble
    moved = resume_plan(text + "G1 Z-1 F300\nX40\n", 8, MACHINE)
    assert "G0 X20.000 Y20.000" in moved.preamble
