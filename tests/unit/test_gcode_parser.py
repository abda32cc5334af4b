"""GRBL 1.1's parser and interpreter: error numbers, end positions, modal state.

The expected values are worked out by hand from GRBL's rules (comments give the
arithmetic), never by running the code under test.
"""

from __future__ import annotations

import math

import pytest

from fabkit.errors import GCodeError, InvalidInputError
from fabkit.gcode import codes
from fabkit.gcode.interpreter import Interpreter, interpret
from fabkit.gcode.parser import parse_line, parse_program
from fabkit.gcode.program import ARC, DWELL, LINEAR, PROBE, RAPID
from fabkit.gcode.writer import format_block, format_number


def _run(text: str, **kwargs):
    blocks, _ = parse_program(text)
    return interpret(blocks, **kwargs)


def _first_error(text: str, **kwargs) -> GCodeError | None:
    try:
        _run(text, **kwargs)
    except GCodeError as err:
        return err
    return None


def _close(a, b, tol=1e-9) -> bool:
    return all(math.isclose(p, q, abs_tol=tol) for p, q in zip(a, b, strict=True))


LONG = "G1X" + "0" * 77  # 80 characters once spaces are gone: one too many

# (program, GRBL error, line GRBL reports it on)
BAD = [
    # ---- line level: what GRBL's protocol layer and parser pass 1 reject
    ("G1 X1e3 F100", 20, 1),  # "e3" is an E word, which GRBL does not have
    ("X1.2.3", 1, 1),  # second point: "." where a letter should be
    ("G1 X", 2, 1),  # letter without a number
    ("G1 X-", 2, 1),
    ("G1 X.", 2, 1),
    ("G1 XY1", 2, 1),
    ("%", 1, 1),  # GRBL has no program-start marker
    ("G0 X1 )", 1, 1),
    (LONG, 11, 1),
    ("G21\n" + LONG + " (a comment does not help)", 11, 2),
    ("G17 G18", 21, 1),
    ("G90 G91 X1", 21, 1),
    ("M3 M5", 21, 1),
    ("M8 M9", 21, 1),
    ("G4 G53 P1", 21, 1),  # both non-modal (group 0)
    ("G0 G1 X1", 24, 1),  # two motion commands: GRBL reports the axis clash first
    ("G1 G92 X1", 24, 1),
    ("G28 G30", 24, 1),
    ("G43.1 Z1 G0 X1", 24, 1),
    ("X1 X2", 25, 1),
    ("G1 F100 F200", 25, 1),
    ("N1 N2 G0", 25, 1),
    ("G1 X1 F-100", 4, 1),
    ("M3 S-1", 4, 1),
    ("G4 P-1", 4, 1),
    ("T-1", 4, 1),
    ("N-5 G0", 4, 1),
    ("T256", 38, 1),
    ("N10000001 G0 X1", 27, 1),
    ("G1.5 X1", 23, 1),
    ("G59.1", 23, 1),  # GRBL reads G59 with a fraction: "needs an integer"
    ("M3.5", 23, 1),
    ("G41 D1", 20, 1),
    ("G42", 20, 1),
    ("G81 X1 Y1 Z-1 R1", 20, 1),
    ("G64", 20, 1),
    ("M6 T1", 20, 1),
    ("M7", 20, 1),  # mist coolant is off in GRBL's default build
    ("G43 H1", 20, 1),
    ("G5 X1", 20, 1),
    ("G7", 20, 1),
    ("G38.1 Z-1", 20, 1),
    ("G28.2", 20, 1),
    ("G90.1", 20, 1),
    ("G61.1", 20, 1),
    ("M56 P1", 20, 1),
    ("A10", 20, 1),
    ("G0 X1 H2", 20, 1),
    ("M100", 20, 1),
    # ---- block level: the modal state decides
    ("G1 X10", 22, 1),  # no F since power-up
    ("G1", 22, 1),  # G1 alone still needs a feed rate
    ("G1 X1 F0", 22, 1),
    ("G1 X1 F100\nG93 G1 X2", 22, 2),  # G93 wants F in every block
    ("G93\nG0 X1\nG2 X2 I0.5", 22, 3),  # ... but not G0 (GRBL 1.1f and later)
    ("G1 X1 F100\nG93 G1 X2 F1\nG94 G1 X3", 22, 3),  # F is gone after G93
    ("G21\n\n(setup)\n; more\nG1 X1", 22, 5),  # line numbers are the file's
    ("G10 L2 P1", 26, 1),
    ("G92", 26, 1),
    ("G38.2 F100", 26, 1),
    ("G2 F100", 26, 1),
    ("G80\nX10", 31, 2),
    ("G80\nG92 X0", 31, 2),  # under G80 even G92's axis words are refused
    ("G1 X1 F100 R5", 36, 1),
    ("G0 X1 P1", 36, 1),
    ("G1 X1 F100 I5", 36, 1),
    ("L2", 36, 1),
    ("G2 X10 I5 F100 P2", 36, 1),  # GRBL 1.1 has no P (turns) on arcs
    ("G53 G2 X1 Y1 I.5 J.5 F100", 30, 1),
    ("G1 F100\nG53 X5\nG2 X1 K1", 35, 3),  # K is not in the XY plane
    ("G2 X2 I1 F100\nG53 X5", 30, 2),  # the modal G2 is not G0/G1
    ("G43.1 X1", 37, 1),
    ("G43.1", 37, 1),
    ("G43.1 Z1 X1", 37, 1),
    ("G17 G2 Z5 I1 F100", 32, 1),
    ("G19 G3 X5 J1 F100", 32, 1),
    ("G2 X0 Y0 R5 F100", 33, 1),  # R form ending where it starts
    ("G2 X10 Y0 I4 F100", 33, 1),  # radii 4 and 6: 2 mm apart
    ("G2 X10 Y0 I5.3 F100", 33, 1),  # 5.3 and 4.7: 0.6 mm > 0.5 mm
    ("G2 X10 Y0 I5.004 F100", 33, 1),  # 0.008 mm > 0.005 mm and > 0.1 % of 5.004
    ("G2 X10 R4 F100", 34, 1),  # 2 * 4 < 10
    ("G2 X10 F100", 35, 1),
    ("G18 G2 X10 J5 F100", 35, 1),  # J is not in the ZX plane
    ("G4", 28, 1),
    ("G10 X1", 28, 1),  # neither L nor P
    ("G10 P1 X1", 20, 1),  # P without L: GRBL reads L as 0, which it does not have
    ("G10 L2 P7 X0", 29, 1),
    ("G10 L3 P1 X0", 20, 1),
    ("G10 L2 P1 R5 X0", 20, 1),
    ("G38.2 Z0 F100", 33, 1),  # already there
    ("G0 X1\nG1 X2 F100 S100 T1 P1", 36, 2),
]


def test_g0_needs_no_f_in_inverse_time():
    # GRBL 1.1f's change log: G0 in G93 no longer needs an F word
    rapid, cut = _run("G93\nG0 X5 Y5\nG1 X10 F2").motions
    assert rapid.kind == RAPID
    assert cut.feed_mm_min == pytest.approx(5.0 * 2)  # 5 mm in 1/2 min


@pytest.mark.parametrize(("program", "code", "line"), BAD)
def test_grbl_rejects(program, code, line):
    err = _first_error(program)
    assert err is not None, f"{program!r} was accepted; GRBL gives error {code}"
    assert (err.code, err.line_number) == (code, line), str(err)
    text = str(err)
    assert text.startswith(f"line {line}: ")
    assert text.endswith(f"(GRBL error {code})")
    assert "\n" not in text
    assert code in codes.ERROR_CODES


@pytest.mark.parametrize("text", ["$H", "G21\n  $X", "$J=G91 X10 F1000", "$$"])
def test_system_commands_are_refused_in_a_program_without_a_grbl_code(text):
    _blocks, errors = parse_program(text + "\n", strict=False)
    assert len(errors) == 1
    err = errors[0]
    assert err.code is None  # GRBL would run it: no GRBL error to quote
    assert err.line_number == text.count("\n") + 1
    assert "system command" in str(err)
    assert "(GRBL error" not in str(err)
    assert repr(text.split("\n")[-1].strip()) in str(err)  # the whole command shown


def test_a_nested_comment_gets_a_hint_and_a_huge_line_number_reads():
    _, errors = parse_program(
        "( Vectric (mm) post )\nN111111111111111111111111 G0 X1\n", strict=False
    )
    assert [e.code for e in errors] == [2, 27]
    assert "GRBL has no nested comments" in str(errors[0])
    assert "N1.1111111e+23 is above" in str(errors[1])  # GRBL keeps 8 digits


def test_a_comment_over_two_lines_gets_a_hint_on_the_second():
    # GRBL ends a comment at its line's end: the second line's words fail there,
    # with nothing said of the '(' left open on the line before (G-code sweep, L3)
    _, errors = parse_program("G0 X1 (a comment\nthat goes on)\nG0 X2\n", strict=False)
    assert [e.line_number for e in errors] == [2]
    assert "this ')' closes no '(' on its line" in str(errors[0])
    assert "cannot go on over two lines" in str(errors[0])
    _, errors = parse_program("G0 X1 (fine) Q\n", strict=False)  # no such hint
    assert errors
    assert "closes no '('" not in str(errors[0])


@pytest.mark.parametrize(
    ("text", "hint"),
    [("%", "remove those lines"), ("G1 X10 F100*57", "checksum, which GRBL does not")],
)
def test_marks_of_other_controllers_get_a_hint(text, hint):
    _blocks, (err,) = parse_program(text + "\n", strict=False)
    assert err.code == 1
    assert hint in str(err)


def test_bad_table_is_big_enough():
    assert len(BAD) >= 40


def test_non_strict_collects_every_error_and_keeps_going():
    text = "G21\nG1 X1e3\nG0 X5\nX1 X2\nG1 Y3\nG1 Y4 F100"
    blocks, parse_errors = parse_program(text, strict=False)
    assert [(e.line_number, e.code) for e in parse_errors] == [(2, 20), (4, 25)]
    program = interpret(blocks, strict=False)
    assert [(e.line_number, e.code) for e in program.errors] == [(5, 22)]
    # the rejected G1 Y3 changed nothing: G1 Y4 F100 runs from X5 Y0
    assert program.state.machine_position == (5.0, 4.0, 0.0)


def test_longest_line_grbl_takes():
    assert parse_line("G1 X" + "0" * 76 + "  (comments and spaces are free)").g == (10,)


# ---------------------------------------------------------------- good programs
# (program, kwargs, machine end, work end); every figure worked out by hand.
GOOD = [
    pytest.param(
        "G21 G90 G17\nG1 F300\nG2 X10 Y0 I5 J0", {}, (10, 0, 0), (10, 0, 0), id="G17-IJ"
    ),
    # R10 from (0,0) to (10,10), counter-clockwise: centre (0,10)
    pytest.param("G3 X10 Y10 R10 F200", {}, (10, 10, 0), (10, 10, 0), id="G17-R"),
    pytest.param("G18 G2 X10 Z0 I5 K0 F100", {}, (10, 0, 0), (10, 0, 0), id="G18-IK"),
    # ZX plane: (Z, X) from (0, 0) to (10, 10), R10 clockwise: centre Z10 X0
    pytest.param("G18 G2 X10 Z10 R10 F100", {}, (10, 0, 10), (10, 0, 10), id="G18-R"),
    pytest.param("G19 G2 Y10 Z0 J5 K0 F100", {}, (0, 10, 0), (0, 10, 0), id="G19-JK"),
    # YZ plane: (Y, Z) from (0, 0) to (10, 10), R10 counter-clockwise: centre Y0 Z10
    pytest.param("G19 G3 Y10 Z10 R10 F100", {}, (0, 10, 10), (0, 10, 10), id="G19-R"),
    # G91: (10, 5, 0) + (-2, 3, -1)
    pytest.param(
        "G91 G0 X10 Y5\nG1 X-2 Y3 Z-1 F100", {}, (8, 8, -1), (8, 8, -1), id="G91"
    ),
    # G91 arc: from (10, 0) by (-10, 10) around (10, 0) + (-10, 0) = (0, 0)... CCW
    pytest.param(
        "G0 X10\nG91 G3 X-10 Y10 I-10 J0 F100", {}, (0, 10, 0), (0, 10, 0), id="G91-arc"
    ),
    # G20: 1 in = 25.4 mm, 2 in = 50.8 mm, -0.5 in = -12.7 mm
    pytest.param(
        "G20 G90 G0 X1 Y2\nG1 Z-0.5 F10",
        {},
        (25.4, 50.8, -12.7),
        (25.4, 50.8, -12.7),
        id="G20",
    ),
    # G92: (10, 10) reads (0, 0), so X5 is machine 15
    pytest.param("G0 X10 Y10\nG92 X0 Y0\nG0 X5", {}, (15, 10, 0), (5, 0, 0), id="G92"),
    pytest.param(
        "G0 X10 Y10\nG92 X0 Y0\nG92.1\nG0 X5", {}, (5, 10, 0), (5, 10, 0), id="G92.1"
    ),
    # G10 L2 P1: G54 zero at (100, 50, -10)
    pytest.param(
        "G10 L2 P1 X100 Y50 Z-10\nG0 X1 Y2 Z3", {}, (101, 52, -7), (1, 2, 3), id="G10L2"
    ),
    # G10 L20 at (30, 20): G54 zero becomes (30, 20, 0)
    pytest.param(
        "G0 X30 Y20\nG10 L20 P1 X0 Y0\nG0 X5 Y5",
        {},
        (35, 25, 0),
        (5, 5, 0),
        id="G10L20",
    ),
    # L20 with G92 active: G54 = MPos - G92 - value = 30 - 4 - 0 = 26 on X
    pytest.param(
        "G0 X30\nG92 X26\nG10 L20 P1 X0\nG0 X1",
        {},
        (31, 0, 0),
        (1, 0, 0),
        id="G10L20-G92",
    ),
    pytest.param(
        "G10 L2 P2 X10\nG55 G0 X1", {}, (11, 0, 0), (1, 0, 0), id="G10L2P2-G55"
    ),
    # L without P: GRBL takes P0, the active system
    pytest.param("G10 L2 X5\nG0 X0", {}, (5, 0, 0), (0, 0, 0), id="G10-no-P"),
    # G28 with nothing stored goes to machine zero; g28_position sets what is stored
    pytest.param("G0 X3 Y4\nG28", {}, (0, 0, 0), (0, 0, 0), id="G28-zero"),
    pytest.param(
        "G28", {"g28_position": (7, 8, 9)}, (7, 8, 9), (7, 8, 9), id="G28-stored"
    ),
    # P0 is the active system (G56 here)
    pytest.param("G56\nG10 L2 P0 Y-4\nG0 Y1", {}, (0, -3, 0), (0, 1, 0), id="G10-P0"),
    # G53 is machine coordinates, even in G91
    pytest.param(
        "G10 L2 P1 X100\nG0 X5\nG91 G53 G0 X20 Y5",
        {},
        (20, 5, 0),
        (-80, 5, 0),
        id="G53",
    ),
    # work offsets given to the interpreter
    pytest.param(
        "G0 X1 Y1 Z1",
        {"work_offsets": {540: (10, 20, -30)}},
        (11, 21, -29),
        (1, 1, 1),
        id="offsets",
    ),
    # G28 Z3: Z to 3, then Z alone to the stored 5; X and Y stay
    pytest.param(
        "G0 X10 Y20 Z5\nG28.1\nG0 X0 Y0 Z0\nG28 Z3", {}, (0, 0, 5), (0, 0, 5), id="G28Z"
    ),
    pytest.param(
        "G0 X10 Y20 Z5\nG28.1\nG0 X0 Y0 Z0\nG28", {}, (10, 20, 5), (10, 20, 5), id="G28"
    ),
    # G91 G30 Z2: up 2 to (0, 0, 2), then Z to the stored 3
    pytest.param(
        "G91 G30 Z2", {"g30_position": (1, 2, 3)}, (0, 0, 3), (0, 0, 3), id="G30"
    ),
    # G43.1 Z-5: work Z10 is machine Z5
    pytest.param("G43.1 Z-5\nG0 Z10", {}, (0, 0, 5), (0, 0, 10), id="G43.1"),
    pytest.param(
        "G43.1 Z-5\nG0 Z10\nG49\nG0 Z10", {}, (0, 0, 10), (0, 0, 10), id="G49"
    ),
    # full circle: offset form ending at its start
    pytest.param("G2 X0 Y0 I5 F100", {}, (0, 0, 0), (0, 0, 0), id="full-circle"),
    # radii 500.15 and 499.85 differ by 0.3 mm: within 0.5 mm and 0.1 % (0.50015)
    pytest.param(
        "G2 X1000 Y0 I500.15 F100", {}, (1000, 0, 0), (1000, 0, 0), id="arc-tolerance"
    ),
]


@pytest.mark.parametrize(("program", "kwargs", "machine", "work"), GOOD)
def test_end_positions(program, kwargs, machine, work):
    result = _run(program, **kwargs)
    assert _close(result.state.machine_position, machine)
    assert _close(result.state.work_position, work)
    assert _close(result.motions[-1].end, machine)


def test_good_table_is_big_enough():
    assert len(GOOD) >= 12


def test_arc_centres_and_planes():
    # G17 R10 from (0,0) to (10,10) counter-clockwise: centre (0, 10)
    (arc,) = _run("G3 X10 Y10 R10 F200").motions
    assert arc.kind == ARC
    assert not arc.clockwise
    assert arc.plane == (0, 1, 2)
    assert _close(arc.centre, (0, 10, 0))
    # negative R takes the long way round: centre on the other side, (10, 0)
    (arc,) = _run("G3 X10 Y10 R-10 F200").motions
    assert _close(arc.centre, (10, 0, 0))
    (arc,) = _run("G18 G2 X10 Z10 R10 F100").motions
    assert arc.clockwise
    assert arc.plane == (2, 0, 1)
    assert _close(arc.centre, (0, 0, 10))  # Z10 X0
    (arc,) = _run("G19 G3 Y10 Z10 R10 F100").motions
    assert arc.plane == (1, 2, 0)
    assert _close(arc.centre, (0, 0, 10))
    (arc,) = _run("G19 G2 Y10 Z0 J5 K0 F100").motions
    assert _close(arc.centre, (0, 5, 0))
    # offsets are relative to the start and follow G20: (1 in, 0) + (0.5 in, 0)
    (_, arc) = _run("G20 G0 X1\nG2 X2 I0.5 F10").motions
    assert _close(arc.centre, (38.1, 0, 0))
    assert _close(arc.end, (50.8, 0, 0))
    assert arc.feed_mm_min == pytest.approx(254.0)
    # a helix: Z moves while the arc turns; the centre is at the start's Z
    (arc,) = _run("G2 X0 Y0 Z-3 I5 F100").motions
    assert _close(arc.centre, (5, 0, 0))
    assert _close(arc.end, (0, 0, -3))


def test_arc_turns_are_an_option():
    assert _first_error("G2 X0 Y0 I5 P3 F100").code == 36
    (arc,) = _run("G2 X0 Y0 I5 P3 F100", arc_turns=True).motions
    assert arc.turns == 2  # P3 = three turns = two extra


def test_motion_kinds_feeds_and_spindle():
    motions = _run(
        "G0 X1\nM3 S1000\nG1 X2 F500\nG4 P1.5\nG38.2 Z-5 F50\nM8\nG1 X3\nM5 M9"
    ).motions
    assert [m.kind for m in motions] == [RAPID, LINEAR, DWELL, PROBE, LINEAR]
    rapid, line, dwell, probe, last = motions
    assert rapid.feed_mm_min == math.inf
    assert rapid.spindle == 0
    assert (line.spindle, line.power, line.feed_mm_min) == (3, 1000.0, 500.0)
    assert dwell.dwell_s == 1.5
    assert dwell.start == dwell.end == (2.0, 0.0, 0.0)
    assert probe.end == (2.0, 0.0, -5.0)
    assert probe.feed_mm_min == 50.0
    assert last.flood
    assert last.feed_mm_min == 50.0


def test_sync_before():
    motions = _run(
        "G1 X1 F100\nX2\nG4 P1\nX3\nG92 X0\nX1\nM8\nX2\nX3\nM0\nX4\nM1\nX5"
    ).motions
    sync = [(m.kind, m.sync_before) for m in motions]
    assert sync == [
        (LINEAR, False),
        (LINEAR, False),
        (DWELL, True),
        (LINEAR, True),  # after G4
        (LINEAR, True),  # after G92
        (LINEAR, True),  # after a coolant change
        (LINEAR, False),
        (LINEAR, True),  # after M0
        (LINEAR, False),  # GRBL ignores M1
    ]


def test_spindle_speed_sync_depends_on_laser_mode():
    text = "M3 S100\nG1 X1 F100\nX2 S200\nX3 S300"
    milling = [m.sync_before for m in _run(text).motions]
    laser = [m.sync_before for m in _run(text, laser_mode=True).motions]
    assert milling == [True, True, True]  # M3 before, then each S change stops
    assert laser == [True, False, False]  # S changes ride along with the moves
    assert all(m.laser for m in _run(text, laser_mode=True).motions)


def test_inverse_time_feed():
    # G93 F2: the move takes 1/2 min; 10 mm in 0.5 min is 20 mm/min
    (_, move) = _run("G1 X0 F100\nG93 G1 X10 F2").motions
    assert move.feed_mm_min == pytest.approx(20.0)
    # half circle of radius 5: 5 pi mm in 1 min
    (arc,) = _run("G93 G2 X10 I5 F1").motions
    assert arc.feed_mm_min == pytest.approx(5 * math.pi)


def test_modal_state_after_m2():
    it = Interpreter()
    blocks, _ = parse_program(
        "G20 G91 G18 G55 G93 M4 S1000 M8 T3\nG43.1 Z0.1\nG92 X1\nG1 X1 F2\nM2"
    )
    for block in blocks:
        it.execute(block)
    modal = it.modal
    # reset by M2: G1, G17, G90, G94, G54, M5, M9
    assert (modal.motion, modal.plane, modal.distance, modal.feed_mode) == (
        10,
        170,
        900,
        940,
    )
    assert (modal.coord_system, modal.spindle, modal.coolant) == (540, 5, 9)
    # kept: G20, G43.1, T, S and the G92 offset; F is kept too, but in G93 each
    # block's F is its own, so the M2 line (read in G93, no F) left F at 0
    assert modal.units == 200
    assert modal.tool_length == 431
    assert (modal.tool, modal.spindle_speed, modal.feed_rate) == (3, 1000.0, 0.0)
    state = it.state
    assert state.tool_length_offset == pytest.approx(2.54)
    assert state.g92_offset == pytest.approx((-25.4, 0.0, 0.0))
    # G1 is modal again, so X1 needs a feed rate
    with pytest.raises(GCodeError) as err:
        it.execute(parse_line("X1", 6))
    assert (err.value.code, err.value.line_number) == (22, 6)
    # with F: G90 G54 again, X1 in = work 25.4 mm = machine 25.4 + 0 (G54) - 25.4 (G92)
    (move,) = it.execute(parse_line("X1 F10", 7))
    assert move.kind == LINEAR
    assert move.feed_mm_min == pytest.approx(254.0)
    assert _close(move.end, (0.0, 0.0, 0.0))  # no Z word: Z stays, TLO or not


def test_power_up_state():
    modal = Interpreter().modal
    assert (modal.motion, modal.coord_system, modal.plane, modal.units) == (
        0,
        540,
        170,
        210,
    )
    assert (modal.distance, modal.feed_mode, modal.spindle, modal.coolant) == (
        900,
        940,
        5,
        9,
    )


def test_rejected_block_changes_nothing():
    it = Interpreter()
    for text in ("G1 X1 F100", "G91 G2 X5 Y5 I1 M8 S10"):
        before = it.state
        try:
            it.execute(parse_line(text))
        except GCodeError:
            assert it.state == before
    assert it.state.machine_position == (1.0, 0.0, 0.0)


def test_parse_details():
    b = parse_line("n20 g1 x-.5 y+1. z0010 f300 (MSG, Cut the outline ) ; end", 3)
    assert (b.line, b.n, b.g, b.m, b.message) == (3, 20, (10,), (), "Cut the outline")
    assert b.words == (("X", -0.5), ("Y", 1.0), ("Z", 10.0), ("F", 300.0))
    assert b.word("Y") == 1.0
    assert b.word("R") is None
    for text, code in [
        ("G38.2 Z1", 382),
        ("G91.1", 911),
        ("G28.1", 281),
        ("G92.1", 921),
    ]:
        assert parse_line(text).g == (code,)
    assert parse_line("G43.1 Z1 G17 G21 G54 M3 M8").g == (431, 170, 210, 540)
    assert parse_line("G01.000 X1").g == (10,)  # GRBL reads the number, then rounds
    assert parse_line("G0\tX1/0").words == (("X", 10.0),)  # tab and "/" are dropped
    assert parse_line("(only a comment)").g == ()
    assert parse_line("").words == ()
    assert parse_line("X123456789").words == (("X", 123456780.0),)  # 8 digits kept


def test_program_line_numbers_and_line_endings():
    blocks, errors = parse_program("G21\r\n\r\n(c)\rG0 X1\n\nG1 X2 F1\n")
    assert [b.line for b in blocks] == [1, 4, 6]
    assert errors == []


@pytest.mark.parametrize(
    "text",
    [
        "G1 X1.5 Y-2.25 F1200",
        "N7 G2 X10 Y0 I5 J0",
        "G38.2 Z-5.5 F50",
        "G10 L20 P2 X0 Y0",
        "M3 S12000 (MSG,spindle on)",
        "G43.1 Z-0.0001",
        "X.00001234 Y-99999999",
    ],
)
def test_writer_round_trip(text):
    block = parse_line(text)
    again = parse_line(format_block(block))
    fields = ("g", "m", "words", "message", "n")
    assert [getattr(again, f) for f in fields] == [getattr(block, f) for f in fields]


def test_writer_text():
    assert format_block(parse_line("n10 g01 x+001.500 y-.25 f1200.")) == (
        "N10 G1 X1.5 Y-.25 F1200"
    )
    assert format_number(-0.0) == "0"
    assert format_number(1e-5) == ".00001"
    with pytest.raises(GCodeError):
        format_number(math.nan)


@pytest.mark.parametrize(
    "text",
    [
        "G1 X1.5 Y-2",
        "g1x1.5y-2",
        "X.5 Y+1. Z-0.25",
        "G0 Z5",
        "N10 G1 X1 F100",
        "M3 S1000",
    ],
)
def test_common_lines_take_the_fast_path(text, monkeypatch):
    # speed guard: the usual lines of a CAM program never need the slow reference path
    from fabkit.gcode import parser as parser_module

    def refuse(*args):
        raise AssertionError(f"{text!r} went the slow way")

    monkeypatch.setattr(parser_module, "_parse_exact", refuse)
    assert parse_line(text).words or parse_line(text).g or parse_line(text).m


def test_fast_constructors_make_the_same_objects():
    from fabkit.gcode import interpreter as interpreter_module
    from fabkit.gcode import parser as parser_module
    from fabkit.gcode.program import Block, Motion

    fast = interpreter_module._motion(
        3, ARC, (0.0, 0, 0), (1.0, 0, 0), 9.0, 3, 2.0, True, True, (0.5, 0, 0), True,
        (2, 0, 1), 1, 0.5, True,
    )  # fmt: skip
    slow = Motion(
        line=3, kind=ARC, start=(0.0, 0, 0), end=(1.0, 0, 0), feed_mm_min=9.0,
        spindle=3, power=2.0, laser=True, flood=True, mist=False, centre=(0.5, 0, 0),
        clockwise=True, plane=(2, 0, 1), turns=1, dwell_s=0.5, sync_before=True,
    )  # fmt: skip
    assert fast == slow
    assert repr(fast) == repr(slow)
    block = parser_module._new_block(1, "G1 X1", (10,), (), (("X", 1.0),), "m", 5)
    assert block == Block(1, "G1 X1", (10,), (), (("X", 1.0),), "m", 5)


@pytest.mark.parametrize(
    ("text", "hint"),
    [
        ("G1 X1e3 F100", "a number with an exponent"),
        ("G2 X10 Y0 R1E30 F100", "a number with an exponent"),
        ("G1 X10 E5 F100", "GRBL 1.1 has no E word"),  # a 3D printer's extruder word
    ],
)
def test_an_exponent_is_told_from_an_e_word(text, hint):
    with pytest.raises(GCodeError) as err:
        parse_line(text, 4)
    assert err.value.code == 20
    assert hint in str(err.value)
    assert str(err.value).startswith("line 4: E")


@pytest.mark.parametrize(
    ("char", "name"),
    [("!", "feed hold"), ("~", "cycle start"), ("?", "status request")],
)
def test_a_printable_real_time_command_in_a_line_is_refused_as_what_it_is(char, name):
    # GRBL picks it out of the stream and runs the rest of the line: it was called
    # GRBL error 1, which GRBL never sends for it
    with pytest.raises(GCodeError) as err:
        parse_line(f"G1 X20 {char}F100", 7)
    assert err.value.code is None
    assert str(err.value).startswith(f"line 7: {char!r} is GRBL's real-time {name}")
    assert "(GRBL error" not in str(err.value)
    assert parse_line(f"G1 X20 F100 (wait{char})", 7).words == (
        ("X", 20.0),
        ("F", 100.0),
    )


@pytest.mark.parametrize("char", ["\x85", "\x84", "é", "…"])
def test_a_byte_above_127_outside_a_comment_is_refused_as_a_real_time_byte(char):
    # GRBL takes it as a real-time command (0x84 opens the safety door), not as a
    # character of the line: it was called GRBL error 1, which GRBL never sends
    with pytest.raises(GCodeError) as err:
        parse_line(f"G1 X20 F100{char}", 3)
    assert err.value.code is None
    assert str(err.value).startswith(f"line 3: {char!r} is not an ASCII character")
    assert "real-time" in str(err.value)
    assert parse_line(f"G1 X20 F100 (d{char}but)", 3).words == (
        ("X", 20.0),
        ("F", 100.0),
    )


@pytest.mark.parametrize(
    ("text", "said"),
    [
        ("G0 X1 I5", "I5: no command in the block uses it; remove it"),
        ("G0 X1 I5 J0", "I5 J0: no command in the block uses them; remove them"),
    ],
)
def test_unused_words_are_named_with_their_number(text, said):
    with pytest.raises(GCodeError) as err:
        Interpreter().execute(parse_line(text, 2))
    assert err.value.code == codes.UNUSED_WORDS
    assert said in str(err.value)


def test_move_to_puts_the_parser_elsewhere_with_its_modes_and_offsets():
    # what a jog does to GRBL's parser: the position moves, nothing else
    it = Interpreter()
    for line in ("G21 G91", "G92 X5", "G43.1 Z2"):
        it.execute(parse_line(line))
    modal, work = it.modal, it.work_position
    it.move_to((-10.0, -20.0, -30.0))
    assert it.machine_position == (-10.0, -20.0, -30.0)
    assert it.modal == modal
    # the offsets hold: the work position moved by exactly what the machine did
    assert it.work_position == pytest.approx(
        (work[0] - 10.0, work[1] - 20.0, work[2] - 30.0)
    )
    with pytest.raises(InvalidInputError, match="position"):
        it.move_to((0.0, float("nan"), 0.0))
