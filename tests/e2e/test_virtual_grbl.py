"""The virtual GRBL over a real pty with pyserial: replies, timing, faults.

No test sleeps for a fixed time: each waits for a reply, with a deadline.
"""

from __future__ import annotations

import time

import hypothesis
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from fabkit.control.protocol import MachineState, parse_response
from fabkit.control.virtual import BANNER, RX_BUFFER_BYTES, VirtualGrbl
from fabkit.gcode.interpreter import interpret
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import parse_program

DEADLINE_S = 5.0
FINAL = ("ok", "error:", "ALARM:")
BANNER_LINE = BANNER.strip()


@pytest.fixture(scope="module")
def machine():
    return load_machine("generic-router-800")


@pytest.fixture
def connect(machine):
    """Start a virtual GRBL and open its port: ``connect(**kwargs) -> (grbl, port)``."""
    opened = []

    def make(**kwargs):
        grbl = VirtualGrbl(machine, **kwargs).start()
        port = serial.Serial(grbl.port, 115200, timeout=0.05)
        opened.append((grbl, port))
        assert wait_for(port, lambda line: line == BANNER_LINE)
        return grbl, port

    yield make
    for grbl, port in opened:
        port.close()
        grbl.stop()
        assert grbl.failure is None


def read_line(port, deadline: float) -> str | None:
    """One reply line (without CR LF), or None when the deadline passes."""
    buffer = b""
    while time.monotonic() < deadline:
        buffer += port.readline()
        if buffer.endswith(b"\n"):
            return buffer.decode("ascii").strip()
    return None


def wait_for(port, accept, timeout: float = DEADLINE_S) -> list[str]:
    """Every line up to the first that ``accept`` takes; [] on time-out."""
    deadline = time.monotonic() + timeout
    lines: list[str] = []
    while (line := read_line(port, deadline)) is not None:
        if line:
            lines.append(line)
            if accept(line):
                return lines
    return []


def command(port, text: str) -> list[str]:
    """Send one line and read the replies up to its ok / error / alarm."""
    port.write(text.encode("ascii") + b"\n")
    lines = wait_for(port, lambda line: line.startswith(FINAL))
    assert lines, f"no reply to {text!r}"
    return lines


def status(port) -> str:
    port.write(b"?")
    lines = wait_for(port, lambda line: line.startswith("<"))
    assert lines, "no status report"
    return lines[-1]


def wait_state(port, prefix: str, timeout: float = DEADLINE_S) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if (report := status(port)).startswith("<" + prefix):
            return report
    pytest.fail(f"state never became {prefix}")


PROGRAM = """G21 G90 G94
G0 X10 Y10
G1 Z-1 F300
G1 X20 Y10
(a comment line)
G2 X30 Y20 I10 J0
G1 X10 Y20
G0 Z5"""


def test_banner_on_connect(connect):
    grbl, port = connect()
    assert grbl.state == "Idle"
    assert status(port).startswith("<Idle|MPos:0.000,0.000,0.000|")


def test_program_gets_one_ok_per_line_and_runs_in_order(connect):
    grbl, port = connect()
    lines = PROGRAM.splitlines()
    for line in lines:
        assert command(port, line) == ["ok"]
    wait_state(port, "Idle")
    blocks, _ = parse_program(PROGRAM)
    origin = grbl.machine.work_origin_mm
    motions = interpret(blocks, work_offsets={540: origin}).motions
    motion_lines = [lines[m.line - 1] for m in motions]
    assert [text for text, _ in grbl.executed] == list(dict.fromkeys(motion_lines))
    done = [m for _, ms in grbl.executed for m in ms]
    assert done == motions  # line numbers too: every line was sent, in order
    assert grbl.received == lines


def test_g1_without_feed_is_error_22_and_runs_nothing(connect):
    grbl, port = connect()
    assert command(port, "G1 X10") == ["error:22"]
    assert command(port, "G1 X10 F100") == ["ok"]
    wait_state(port, "Idle")
    assert [text for text, _ in grbl.executed] == ["G1 X10 F100"]


def test_empty_lines_and_crlf_are_acked(connect):
    _, port = connect()
    port.write(b"G21\r\n")
    assert wait_for(port, lambda line: line == "ok")
    assert wait_for(port, lambda line: line == "ok")


def test_status_is_run_while_moving_then_idle(connect):
    grbl, port = connect(speed=4.0)
    assert command(port, "G91 G1 X-20 F600") == ["ok"]  # 2 s of motion, 0.5 s here
    report = status(port)
    assert report.startswith("<Run|"), report
    assert "|FS:600," in report
    wait_state(port, "Idle")
    assert len(grbl.executed) == 1


def test_feed_hold_stops_and_resume_completes(connect):
    grbl, port = connect(speed=4.0)
    assert command(port, "G91 G1 X-20 F600") == ["ok"]
    port.write(b"!")
    held = wait_state(port, "Hold:0")
    again = parse_response(status(port))
    assert again.state is MachineState.HOLD  # nothing moves while held
    assert again.sub_state == 0
    assert again.mpos == parse_response(held).mpos
    assert grbl.executed == []
    port.write(b"~")
    wait_state(port, "Idle")
    assert [text for text, _ in grbl.executed] == ["G91 G1 X-20 F600"]


def test_soft_reset_sends_the_banner_again(connect):
    _, port = connect()
    assert command(port, "G91") == ["ok"]
    port.write(b"\x18")
    assert wait_for(port, lambda line: line == BANNER_LINE)
    assert command(port, "$G")[0].split()[4] == "G90"  # the parser state is reset


def test_overfilling_the_receive_buffer_drops_bytes(connect):
    grbl, port = connect(speed="realtime")
    burst = b"G91 G1 F60\n" + b"X-1\n" * 90  # 1 s per move: the planner fills
    assert len(burst) > 2 * RX_BUFFER_BYTES
    port.write(burst)
    acks = 0
    while acks < 16:  # G91 and the 15 moves that fit in the planner
        assert wait_for(port, lambda line: line == "ok")
        acks += 1
    deadline = time.monotonic() + DEADLINE_S
    while grbl.overflows == 0 and time.monotonic() < deadline:
        status(port)
    assert grbl.overflows > 0
    assert grbl.dropped_bytes > 0
    report = status(port)
    assert "|Bf:0,0|" in report, report  # planner and receive buffer both full
    port.write(b"\x18")  # reset: moving, so ALARM:3, then the banner
    assert wait_for(port, lambda line: line == BANNER_LINE)
    assert len(grbl.received) < 90


def test_soft_limit_alarm_locks_until_reset_then_unlock(connect):
    grbl, port = connect()
    assert command(port, "G53 G0 X10") == ["ALARM:2"]  # machine space is -800 .. 0
    assert wait_for(port, lambda line: line == "[MSG:Reset to continue]")
    assert status(port).startswith("<Alarm|MPos:0.000,0.000,0.000|")
    # a critical event: lines get no answer at all until a soft reset
    port.write(b"G0 X1\n")
    assert wait_for(port, lambda line: line.startswith(FINAL), timeout=0.5) == []
    port.write(b"\x18")
    assert wait_for(port, lambda line: line == "[MSG:'$H'|'$X' to unlock]")
    assert command(port, "G0 X1") == ["error:9"]  # still locked after the reset
    # locked out before it is parsed: a line with a bad word is error:9 too, an
    # empty one or a comment gets its ok
    assert command(port, "G0 Q1") == ["error:9"]
    assert command(port, "(nothing)") == ["ok"]
    assert command(port, "$X") == ["[MSG:Caution: Unlocked]", "ok"]
    assert command(port, "G0 Q1") == ["error:20"]  # unlocked, the parser answers
    assert command(port, "G0 X1") == ["ok"]
    assert [text for text, _ in grbl.executed] == ["G0 X1"]


def test_an_arc_that_bulges_out_of_the_travel_is_a_soft_limit_alarm(connect):
    grbl, port = connect(speed="instant")
    # G54 at the profile's X-795: work X790 is machine X-5, and the half circle
    # to Y120 about (790, 110) reaches machine X+5, past the travel's 0
    assert command(port, "G0 X790 Y100") == ["ok"]
    assert command(port, "G3 X790 Y120 I0 J10 F1000") == ["ALARM:2"]
    assert [text for text, _ in grbl.executed] == ["G0 X790 Y100"]
    port.write(b"\x18")
    assert wait_for(port, lambda line: line == "[MSG:'$H'|'$X' to unlock]")
    assert command(port, "$X")[-1] == "ok"
    # the other way round it stays inside: no alarm
    assert command(port, "G0 X790 Y100") == ["ok"]
    assert command(port, "G2 X790 Y120 I0 J10 F1000") == ["ok"]


def test_status_reports_spindle_speed_zero_once_m5_ran(connect):
    _grbl, port = connect(speed="instant")
    for line in ("M3 S10000", "G1 X5 F3000", "M5"):
        assert command(port, line) == ["ok"]
    report = wait_state(port, "Idle")
    assert "|FS:0,0" in report, report


def settings(port) -> dict[int, float]:
    lines = command(port, "$$")
    assert lines[-1] == "ok"
    return {
        int(key[1:]): float(value)
        for key, value in (line.split("=") for line in lines[:-1])
    }


GRBL_SETTINGS = [
    *range(7),
    *range(10, 14),
    *range(20, 28),
    *range(30, 33),
    *(base + axis for base in (100, 110, 120, 130) for axis in range(3)),
]


def test_settings_report_is_grbls_whole_set_with_the_machines_values(connect, machine):
    _, port = connect()
    reported = settings(port)
    assert sorted(reported) == GRBL_SETTINGS
    given = machine.grbl_settings()
    assert {k: reported[k] for k in given} == pytest.approx(given)
    # the rest GRBL's defaults, but MPos + Bf, soft limits and homing on
    assert reported[0] == 10
    assert reported[100] == 250
    assert (reported[10], reported[20], reported[22], reported[13]) == (3, 1, 1, 0)
    assert command(port, "$110=1000") == ["ok"]
    assert "$110=1000.000" in command(port, "$$")


def test_setting_writes_are_checked_as_grbl_checks_them(connect):
    _, port = connect()
    assert command(port, "$99=1") == ["error:3"]  # no such setting
    assert command(port, "$11=-1") == ["error:4"]
    assert command(port, "$0=2") == ["error:6"]  # step pulse under 3 us
    assert command(port, "$10=2.7") == ["ok"]
    assert command(port, "$13=5") == ["ok"]
    reported = settings(port)
    assert (reported[10], reported[13]) == (2, 1)  # a mask is whole, a switch 0/1


def test_homing_off_refuses_h_and_takes_the_soft_limits_with_it(connect):
    grbl, port = connect()
    assert command(port, "$22=0") == ["ok"]
    assert settings(port)[20] == 0  # GRBL turns soft limits off with homing
    assert command(port, "$H") == ["error:5"]
    assert command(port, "$20=1") == ["error:10"]  # soft limits need homing
    # no soft limits: a move past the travel runs (into the end stops)
    assert command(port, "G53 G0 X10") == ["ok"]
    wait_state(port, "Idle")
    assert grbl.position_mm[0] == pytest.approx(10.0)
    assert command(port, "$22=1") == ["ok"]
    assert command(port, "$20=1") == ["ok"]
    assert command(port, "$H") == ["ok"]


def test_build_info_and_check_mode(connect):
    grbl, port = connect()
    assert command(port, "$I") == ["[VER:1.1h.fabkit:]", "[OPT:V,15,128]", "ok"]
    assert command(port, "$C") == ["[MSG:Enabled]", "ok"]
    assert command(port, "G0 X5") == ["ok"]
    assert command(port, "G1 X6") == ["error:22"]
    assert status(port).startswith("<Check|")
    assert command(port, "$C") == ["[MSG:Disabled]", "ok"]
    assert wait_for(port, lambda line: line == BANNER_LINE)
    assert grbl.executed == []


def test_alarm_at_line_fault(connect):
    _, port = connect(faults={"alarm_at_line": 3})
    assert command(port, "G21") == ["ok"]
    assert command(port, "G0 X1") == ["ok"]
    assert command(port, "G0 X2") == ["ALARM:1"]
    port.write(b"\x18")  # a hard limit needs a reset before anything else
    assert wait_for(port, lambda line: line == "[MSG:'$H'|'$X' to unlock]")
    assert command(port, "G0 X3") == ["error:9"]


def test_reply_faults(connect):
    _, port = connect(faults={"drop_reply_at": 1, "garble_reply_at": 2})
    port.write(b"G21\nG0 X1\n")
    assert wait_for(port, lambda line: line.startswith((*FINAL, "#"))) == ["#k"]


def test_disconnect_after_fault(connect):
    _, port = connect(faults={"disconnect_after": 2})
    assert command(port, "G21") == ["ok"]
    assert command(port, "G0 X1") == ["ok"]
    port.write(b"G0 X2\n")  # the third line is never answered: the port is gone
    with pytest.raises(serial.SerialException):
        read_line(port, time.monotonic() + DEADLINE_S)


def test_character_counting_never_overflows(connect):
    grbl, port = connect(speed=20.0)
    program = ["G91 G1 F600"] + [f"X-{1 + i % 3} Y-{i % 2}" for i in range(40)]
    in_flight: list[int] = []
    acked = 0
    for line in program:
        data = line.encode("ascii") + b"\n"
        while sum(in_flight) + len(data) > RX_BUFFER_BYTES - 1:
            assert wait_for(port, lambda reply: reply == "ok")
            in_flight.pop(0)
            acked += 1
        port.write(data)
        in_flight.append(len(data))
    while in_flight:
        assert wait_for(port, lambda reply: reply == "ok")
        in_flight.pop(0)
        acked += 1
    wait_state(port, "Idle")
    assert acked == len(program)
    assert grbl.overflows == 0
    assert [text for text, _ in grbl.executed] == program[1:]


def test_baud_limited_port_still_answers_every_line(connect):
    grbl, port = connect(baud=9600)
    for line in PROGRAM.splitlines():
        assert command(port, line) == ["ok"]
    assert grbl.received == PROGRAM.splitlines()


def test_a_baud_limited_port_banks_no_time_while_the_line_is_idle(connect):
    # an idle serial line carries nothing, so bytes written after a pause still take
    # their time: the virtual GRBL had banked up to 128 bytes of link time meanwhile,
    # and a sender that waits for each ok (send-response) lost nothing by waiting
    _grbl, port = connect(baud=2400, speed="instant")  # 240 bytes/s
    line = "G1 X10.000 Y20.000 Z-1.000 F600 (a comment to make it long)"
    for _ in range(3):
        time.sleep(0.3)  # idle: 72 bytes' worth of link time would have been banked
        started = time.monotonic()
        assert command(port, line) == ["ok"]
        # never quicker than the link (a loaded machine only makes it slower)
        assert time.monotonic() - started >= (len(line) + 1) / 240 * 0.95


def test_status_reports_carry_the_work_offset_now_and_then(connect, machine):
    _grbl, port = connect()
    first = parse_response(status(port))
    origin = tuple(machine.work_origin_mm)
    assert first.wco == pytest.approx(origin)  # a sender learns the offset at once
    reports = [parse_response(status(port)) for _ in range(20)]
    with_wco = [k for k, r in enumerate(reports) if r.wco is not None]
    assert 1 <= len(with_wco) <= 3  # every tenth, not every report
    assert any(r.overrides == (100, 100, 100) for r in reports)
    assert command(port, "G10 L20 P1 X0 Y0 Z0") == ["ok"]  # zero here: a new offset
    assert parse_response(status(port)).wco is not None


def test_a_probe_that_must_touch_and_does_not_is_alarm_5(connect):
    # nothing is under the virtual probe: G38.2 runs to its end and fails, G38.3
    # (no error on failure) reports its end as not touched
    _grbl, port = connect(speed="instant")
    # (its end: work Z -5 is machine Z -85 here)
    assert command(port, "G38.3 Z-5 F300") == ["[PRB:0.000,0.000,-85.000:0]", "ok"]
    assert wait_state(port, "Idle")
    port.write(b"G38.2 Z-10 F300\n")  # GRBL waits for a probe cycle to end
    assert wait_for(port, lambda line: line == "ALARM:5")
    assert wait_state(port, "Alarm")
    assert command(port, "$X")[-1] == "ok"
    assert wait_state(port, "Idle")
    # G38.4 waits for the input to go off, but it was never on: it does not move
    assert command(port, "G38.4 Z-20 F300") == ["ALARM:4"]
    assert wait_state(port, "Alarm")


# a touch plate 19.05 mm thick on 18 mm stock: generic-router-800's work origin is at
# machine Z -80 (the spoilboard), so G54 Z is -62 and the plate's top -42.95
STOCK_MM, PLATE_MM = 18.0, 19.05
PLATE_TOP = -80.0 + STOCK_MM + PLATE_MM


def prb(line: str) -> tuple[tuple[float, ...], bool]:
    report = parse_response(line)
    assert report.name == "PRB", line
    return report.xyz, report.is_probe_ok


def test_a_touch_plate_stops_the_probe_on_its_top_and_gives_the_zero(connect):
    _grbl, port = connect(speed="instant", stock_mm=STOCK_MM, touch_plate_mm=PLATE_MM)
    assert command(port, "G21 G90 G0 X10 Y20 Z30") == ["ok"]  # 30 mm above the stock
    first, ok = command(port, "G38.2 Z-10 F200")  # would end 10 mm into the stock
    assert ok == "ok"
    (x, y, z), touched = prb(first)
    assert touched
    assert (x, y, z) == pytest.approx((-795.0 + 10, -795.0 + 20, PLATE_TOP), abs=1e-3)
    assert mpos(port) == pytest.approx((x, y, z), abs=1e-3)
    # the usual next line: the tip is a plate's thickness above the stock's top
    assert command(port, f"G92 Z{PLATE_MM}") == ["ok"]
    assert command(port, "G0 Z5") == ["ok"]
    assert mpos(port)[2] == pytest.approx(PLATE_TOP - PLATE_MM + 5.0, abs=1e-3)
    # $# keeps the last probe's result
    listed = [line for line in command(port, "$#") if line.startswith("[PRB:")]
    assert [prb(line) for line in listed] == [((x, y, z), True)]


def test_a_probe_off_the_plate_stops_where_the_tip_leaves_it(connect):
    _grbl, port = connect(speed="instant", stock_mm=STOCK_MM, touch_plate_mm=PLATE_MM)
    assert command(port, "G90 G0 Z30")[-1] == "ok"
    assert prb(command(port, "G38.2 Z-30 F300")[0])[1]  # onto the plate
    # on it, a probe toward it cannot start (the input is on already): ALARM:4
    assert command(port, "G38.2 Z-30 F300") == ["ALARM:4"]
    assert mpos_any(port)[2] == pytest.approx(PLATE_TOP, abs=1e-3)  # did not move
    assert command(port, "$X")[-1] == "ok"
    # away from it: the input goes off at once, where the tip rests
    first, ok = command(port, "G38.4 Z30 F100")
    assert ok == "ok"
    (x, y, z), touched = prb(first)
    assert touched
    assert (x, y, z) == pytest.approx((0.0, 0.0, PLATE_TOP), abs=1e-3)
    # a probe toward it that ends above it: G38.3 reports no touch, at its end
    assert command(port, "G0 Z30") == ["ok"]
    first, ok = command(port, "G38.3 Z25 F300")
    assert ok == "ok"
    (_, _, z), touched = prb(first)
    assert not touched
    assert z == pytest.approx(-62.0 + 25.0, abs=1e-3)  # work Z 25 on G54 Z -62
    # G38.4 off the plate: the input is off already, so it does not start
    assert command(port, "G38.4 Z40 F300") == ["ALARM:4"]


def test_the_feed_override_leaves_a_probe_move_at_its_feed(connect):
    # GRBL's default build keeps probe cycles out of the feed override
    _grbl, port = connect(speed=1.0, stock_mm=STOCK_MM, touch_plate_mm=PLATE_MM)
    port.write(b"G90 G38.2 Z-10 F60\n")  # 72 mm down at 1 mm/s: still running
    running = wait_state(port, "Run")
    port.write(b"\x91\x91\x91")  # feed +30 %
    reports = [parse_response(status(port)) for _ in range(5)]
    assert parse_response(running).feed == pytest.approx(60.0)
    feeds = [r.feed for r in reports if r.feed]
    assert feeds  # the probe still runs: every report carries its feed
    assert all(f == pytest.approx(60.0) for f in feeds)
    assert any(r.overrides is not None and r.overrides[0] == 130 for r in reports)
    port.write(b"\x18")  # reset: stop the probe


@hypothesis.settings(max_examples=25, deadline=None)
@given(
    plate=st.floats(0.0, 30.0),
    above=st.floats(0.01, 45.0),  # the tip above the plate's top at the start
    down=st.floats(0.01, 80.0),  # how far the probe is told to go down (at most
    # to the travel's end, machine Z -100)
)
def test_a_probe_down_touches_exactly_when_it_reaches_the_plate(
    machine, plate, above, down
):
    top = -80.0 + plate  # the plate on the spoilboard, the work origin's Z
    start = top + above
    target = max(start - down, -99.0)
    with VirtualGrbl(machine, touch_plate_mm=plate) as grbl:
        port = serial.Serial(grbl.port, 115200, timeout=0.05)
        try:
            assert wait_for(port, lambda line: line == BANNER_LINE)
            # work Z is machine Z + 80 (G54 on the spoilboard)
            assert command(port, f"G90 G0 Z{start + 80:.4f}") == ["ok"]
            replies = command(port, f"G38.2 Z{target + 80:.4f} F500")
            target = round(target + 80, 4) - 80  # as the line gives it
            reached = target <= top
            if reached:
                assert replies[-1] == "ok"
                (_, _, z), touched = prb(replies[0])
                assert touched
                assert z == pytest.approx(top, abs=2e-3)
            else:
                assert replies == ["ALARM:5"]
            assert mpos_any(port)[2] == pytest.approx(
                top if reached else target, abs=2e-3
            )
        finally:
            port.close()


# ------------------------------------------------------------------ jogging


def mpos(port) -> tuple[float, ...]:
    return parse_response(wait_state(port, "Idle")).mpos


def mpos_any(port) -> tuple[float, ...]:
    """The machine position once it is at rest, Idle or Alarm."""
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        report = parse_response(status(port))
        if report.state in (MachineState.IDLE, MachineState.ALARM):
            return report.mpos
    pytest.fail("the machine never came to rest")


def test_a_jog_moves_at_its_feed_in_state_jog_and_leaves_the_modes(connect):
    grbl, port = connect(speed=4.0)
    assert command(port, "$J=G91 X-20 F600") == ["ok"]  # 2 s of motion, 0.5 s here
    report = status(port)
    assert report.startswith("<Jog|"), report
    assert "|FS:600," in report
    assert command(port, "$$")[-1] == "ok"  # GRBL prints its settings while jogging
    assert command(port, "G0 X1") == ["error:9"]  # no G-code during a jog
    assert mpos(port) == pytest.approx((-20.0, 0.0, 0.0))
    # the G91 stayed in the jog: the parser is in G90 G0 as before, F untouched
    modes = command(port, "$G")[0]
    assert modes.startswith("[GC:G0 "), modes
    assert " G90 " in modes, modes
    assert " F0 " in modes, modes
    assert [text for text, _ in grbl.executed] == ["$J=G91 X-20 F600"]


def test_jogs_in_work_machine_and_inch_coordinates(connect, machine):
    _, port = connect()
    ox, oy, oz = machine.work_origin_mm
    assert command(port, "$J=G90 G21 X5 Y5 F1000") == ["ok"]  # work coordinates
    assert mpos(port) == pytest.approx((ox + 5, oy + 5, 0.0))
    assert command(port, "$J=G53 X-10 F300") == ["ok"]  # machine coordinates
    assert mpos(port) == pytest.approx((-10.0, oy + 5, 0.0))
    assert command(port, "$J=G20 G91 Y1 F10") == ["ok"]  # one inch
    assert mpos(port) == pytest.approx((-10.0, oy + 5 + 25.4, 0.0))
    assert command(port, "$J=Z-2 F100") == ["ok"]  # the parser's G90 G21 apply
    assert mpos(port) == pytest.approx((-10.0, oy + 5 + 25.4, oz - 2))


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        ("$J", "error:3"),  # no '='
        ("$JX1F100", "error:3"),
        ("$J=G91 X-1", "error:22"),  # F is required in every jog
        ("$J=G91 X-1 F0", "error:22"),
        ("$J=G91 F100", "error:16"),  # and an axis word
        ("$J=G91 G1 X-1 F100", "error:16"),  # other G-codes, M, S, T are not taken
        ("$J=G91 X-1 F100 M3", "error:16"),
        ("$J=G91 X-1 F100 S100", "error:16"),
        ("$J=G91 G54 X-1 F100", "error:16"),
    ],
)
def test_jog_lines_grbl_refuses(connect, line, reply):
    grbl, port = connect()
    assert command(port, line) == [reply]
    assert grbl.executed == []


def test_a_jog_past_the_travel_is_error_15_not_an_alarm(connect):
    grbl, port = connect()
    assert command(port, "$J=G53 X10 F500") == ["error:15"]  # machine space -800..0
    assert command(port, "$J=G91 Z-150 F500") == ["error:15"]  # Z travel is 100
    assert status(port).startswith("<Idle|MPos:0.000,0.000,0.000|")
    assert grbl.executed == []
    assert command(port, "$20=0") == ["ok"]  # soft limits off: GRBL jogs anyway
    assert command(port, "$J=G53 X10 F500") == ["ok"]
    assert mpos(port) == pytest.approx((10.0, 0.0, 0.0))


def test_jogs_are_refused_in_alarm_and_check_mode(connect):
    _, port = connect(faults={"alarm_at_line": 1})
    assert command(port, "G21") == ["ALARM:1"]
    port.write(b"\x18")
    assert wait_for(port, lambda line: line == "[MSG:'$H'|'$X' to unlock]")
    assert command(port, "$J=G91 X-1 F100") == ["error:8"]  # Idle or Jog only
    assert command(port, "$X")[-1] == "ok"
    assert command(port, "$C") == ["[MSG:Enabled]", "ok"]
    assert command(port, "$J=G91 X-1 F100") == ["error:8"]


@pytest.mark.parametrize("stop", [b"\x85", b"!"])
def test_jog_cancel_or_feed_hold_stops_a_jog_short_and_drops_it(connect, stop):
    grbl, port = connect(speed=4.0)
    assert command(port, "$J=G91 X-20 F600") == ["ok"]
    assert command(port, "$J=G91 X-20 F600") == ["ok"]  # queued behind it
    wait_state(port, "Jog")
    port.write(stop)
    stopped = mpos(port)  # Idle again, not Hold: the jog is cancelled
    assert -20.0 < stopped[0] < 0.0, stopped
    again = parse_response(status(port))
    assert again.state is MachineState.IDLE
    assert again.mpos == stopped  # nothing of either jog is left to run
    assert grbl.executed == []
    # the parser is where the machine stopped: a relative jog starts from there
    assert command(port, "$J=G91 X-1 F600") == ["ok"]
    assert mpos(port)[0] == pytest.approx(stopped[0] - 1.0, abs=1e-3)


def test_jog_cancel_does_nothing_to_a_program(connect):
    grbl, port = connect(speed=4.0)
    assert command(port, "G91 G1 X-20 F600") == ["ok"]
    wait_state(port, "Run")
    port.write(b"\x85")
    assert mpos(port) == pytest.approx((-20.0, 0.0, 0.0))
    assert [text for text, _ in grbl.executed] == ["G91 G1 X-20 F600"]


# ---------------------------------------------------------- $10, $13, states


def test_status_mask_10_chooses_mpos_or_wpos_and_bf(connect, machine):
    _, port = connect()
    origin = machine.work_origin_mm
    assert command(port, "G0 X10 Y20 Z-5") == ["ok"]
    report = wait_state(port, "Idle")
    assert "|MPos:" in report, report  # $10=3
    assert "|Bf:" in report, report
    assert command(port, "$10=0") == ["ok"]
    report = status(port)
    assert "MPos" not in report, report
    assert "|Bf:" not in report, report
    assert parse_response(report).wpos == pytest.approx((10.0, 20.0, -5.0))
    assert command(port, "$10=2") == ["ok"]
    got = parse_response(status(port))
    assert got.wpos == pytest.approx((10.0, 20.0, -5.0))
    assert got.mpos is None
    assert got.buffer_blocks is not None
    assert command(port, "$10=1") == ["ok"]
    got = parse_response(status(port))
    assert got.mpos == pytest.approx((origin[0] + 10, origin[1] + 20, origin[2] - 5))
    assert got.wpos is None
    assert got.buffer_blocks is None


def test_report_inches_13_gives_positions_offsets_and_feeds_in_inches(connect, machine):
    _, port = connect(speed=4.0)
    assert command(port, "G0 X10 Y20 Z-5") == ["ok"]
    in_mm = parse_response(wait_state(port, "Idle"))
    assert command(port, "$13=1") == ["ok"]
    report = status(port)
    in_inch = parse_response(report)
    assert report.startswith("<Idle|MPos:-30.9055,-30.5118,-3.3465|"), report
    assert in_inch.mpos == pytest.approx([v / 25.4 for v in in_mm.mpos], abs=1e-4)
    assert in_inch.wco == pytest.approx(  # sent at once after the change
        [v / 25.4 for v in machine.work_origin_mm], abs=1e-4
    )
    offsets = command(port, "$#")
    x, y, z = machine.work_origin_mm
    assert offsets[0] == f"[G54:{x / 25.4:.4f},{y / 25.4:.4f},{z / 25.4:.4f}]"
    assert "[TLO:0.0000]" in offsets
    assert command(port, "G91 G1 X20 F600") == ["ok"]
    report = status(port)
    assert report.startswith("<Run|"), report
    assert "|FS:23.6," in report, report  # 600 mm/min in inch/min
    wait_state(port, "Idle")
    assert " F23.6 " in command(port, "$G")[0]
    assert command(port, "$13=0") == ["ok"]
    assert "|MPos:-765.000,-775.000,-85.000|" in status(port)


def test_dollar_commands_during_a_move_are_error_8(connect):
    _, port = connect(speed=4.0)
    assert command(port, "G91 G1 X-20 F600") == ["ok"]
    assert status(port).startswith("<Run|")
    for line in ("$$", "$#", "$I", "$N", "$13=1", "$H", "$C", "$J=X1 F100"):
        assert command(port, line) == ["error:8"], line
    assert command(port, "$G")[-1] == "ok"  # the parser state is always there
    assert command(port, "$X") == ["ok"]  # not in Alarm: does nothing
    port.write(b"!")
    wait_state(port, "Hold:0")
    for line in ("$$", "$#", "$10=0"):
        assert command(port, line) == ["error:8"], line
    port.write(b"~")
    wait_state(port, "Idle")
    assert settings(port)[13] == 0  # the write refused while moving never happened
    assert command(port, "$C") == ["[MSG:Enabled]", "ok"]
    for line in ("$#", "$I", "$10=0"):  # check mode is not Idle either
        assert command(port, line) == ["error:8"], line
    assert command(port, "$$")[-1] == "ok"


def overrides_of(port) -> tuple[int, int, int]:
    """The Ov field of the next report that carries one (GRBL: right after a change)."""
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        report = parse_response(status(port))
        if report.overrides is not None:
            return report.overrides
    pytest.fail("no report carried Ov")


def test_overrides_scale_the_reported_feed_and_spindle_within_grbls_limits(connect):
    grbl, port = connect(speed=4.0)
    assert command(port, "M3 S10000") == ["ok"]
    assert command(port, "G91 G1 X-400 F600") == ["ok"]  # 40 s of motion, 10 s here
    port.write(b"\x91" * 5 + b"\x9a\x9a" + b"\x97")  # feed +50, spindle +20, rapids 25
    assert overrides_of(port) == (150, 25, 120)
    report = parse_response(status(port))
    assert report.state is MachineState.RUN, report
    assert (report.feed, report.spindle) == (900, 12000)  # 600 x 1.5, 10000 x 1.2
    port.write(b"\x91" * 20 + b"\x9b" * 30)  # GRBL keeps both within 10-200 %
    assert overrides_of(port) == (200, 25, 10)
    port.write(b"\x90\x95\x99\x98\x9f")  # all back to 100 %; 0x98 and 0x9f do nothing
    assert overrides_of(port) == (100, 100, 100)
    assert grbl.dropped_bytes == 0  # real-time bytes never take buffer room
    port.write(b"\x92\x96")
    assert overrides_of(port) == (90, 50, 100)
    port.write(b"\x18")  # a soft reset starts again at 100 %
    assert wait_for(port, lambda line: line == BANNER_LINE)
    assert overrides_of(port) == (100, 100, 100)


def test_a_jog_keeps_its_feed_under_the_feed_override(connect):
    _grbl, port = connect(speed=4.0)
    port.write(b"\x92" * 5)  # feed 50 %
    assert overrides_of(port) == (50, 100, 100)
    assert command(port, "$J=G91 X-200 F600") == ["ok"]  # 5 s here
    report = parse_response(status(port))
    assert report.state is MachineState.JOG, report
    assert report.feed == 600


def test_stock_puts_g54_on_the_stocks_top(connect, machine):
    # fabkit's router programs have Z0 on the stock, which lies on the spoilboard
    # (the profile's work origin): a rehearsal with G54 there cut into the bed
    _grbl, port = connect(stock_mm=6.0)
    g54 = next(line for line in command(port, "$#") if line.startswith("[G54:"))
    z = float(g54[len("[G54:") : -1].split(",")[2])
    assert z == pytest.approx(machine.work_origin_mm[2] + 6.0)
