"""The streamer over a real pty with pyserial, against the virtual GRBL.

No test sleeps for a fixed time: each waits for replies, with a deadline.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from fabkit.control.protocol import Alarm, MachineState, Ok, clean_block, parse_response
from fabkit.control.stream import GrblClient, Streamer, preflight, preflight_job, stream
from fabkit.control.virtual import Faults, VirtualGrbl
from fabkit.errors import ConnectionLostError, MachineError
from fabkit.gcode.interpreter import ModalState
from fabkit.gcode.machine import load_machine
from fabkit.gcode.simulate import simulate

DEADLINE_S = 5.0


@pytest.fixture(scope="module")
def machine():
    return load_machine("generic-router-800")


@pytest.fixture
def connect(machine):
    """Start a virtual GRBL and connect: ``connect(speed, **kwargs) -> (grbl, client)``."""
    opened = []

    def make(speed="instant", **kwargs):
        grbl = VirtualGrbl(machine, speed=speed, **kwargs).start()
        client = GrblClient(grbl.port, timeout_s=DEADLINE_S)
        opened.append((grbl, client))
        return grbl, client

    yield make
    for grbl, client in opened:
        client.close()
        grbl.stop()
        assert grbl.failure is None


def segments(n: int) -> list[str]:
    """``n`` short G1 moves zig-zagging inside the work area (first one sets F)."""
    lines = []
    for i in range(n):
        x = 10 + (i % 100) * 0.5
        y = 10 + (i // 100) * 0.5
        feed = " F3000" if i == 0 else ""
        lines.append(f"G1 X{x:.3f} Y{y:.3f}{feed}")
    return lines


HEADER = ["(fabkit test job)", "G21 G90 G94", "G0 Z5", "; start cutting"]


def program(motion_lines: list[str]) -> str:
    return "\n".join(HEADER + motion_lines) + "\n"


def wait_idle(client: GrblClient) -> None:
    """Poll the status until the controller is Idle (the last blocks executed)."""
    deadline = time.monotonic() + DEADLINE_S
    while client.status().state is not MachineState.IDLE:
        assert time.monotonic() < deadline, "controller never became Idle"


def test_long_job_executes_every_block_once_in_order(connect):
    grbl, client = connect()
    moves = segments(5000)
    events = []
    progress = []
    result = stream(
        client,
        program(moves),
        log=events.append,
        on_progress=lambda p: progress.append((p.acked, p.total)),
    )
    assert result.ok, result
    assert result.error is None
    assert result.alarm is None
    n_blocks = len(moves) + 2  # two header blocks; comment lines are skipped
    assert result.lines_sent == result.lines_acked == n_blocks
    assert result.last_acked_line == len(HEADER) + len(moves)
    wait_idle(client)
    executed = [text for text, _ in grbl.executed]
    assert executed == [clean_block("G0 Z5")] + [clean_block(m) for m in moves]
    assert grbl.overflows == 0
    assert grbl.dropped_bytes == 0
    assert max(e["bytes_in_flight"] for e in events if e["event"] == "sent") <= 127
    assert sum(e["event"] == "ack" for e in events) == n_blocks
    assert progress[-1] == (n_blocks, n_blocks)


def test_overrides_asked_for_mid_job_reach_the_controller_outside_the_count(connect):
    grbl, client = connect(speed=20.0)
    moves = segments(300)
    events = []
    seen = []
    asked = []

    def on_progress(p):
        seen.append(p.overrides)
        if p.acked >= 20 and not asked:  # the operator presses keys once it runs
            asked.append(p.acked)
            for command in (b"\x91", b"\x91", b"\x91", b"\x96", b"\x9b"):
                streamer.request_override(command)

    streamer = Streamer(
        client, program(moves), log=events.append, on_progress=on_progress
    )
    with pytest.raises(ValueError, match="is not a GRBL"):
        streamer.request_override(b"!")  # a hold is request_hold's
    result = streamer.run()
    assert result.ok, result
    assert grbl.overrides == (130, 50, 90)
    assert (130, 50, 90) in seen  # the controller's reports said what it took
    assert streamer.overrides == (130, 50, 90)
    names = [e["command"] for e in events if e["event"] == "override"]
    assert names == ["feed +10 %"] * 3 + ["rapids 50 %", "spindle -10 %"]
    # every line still arrived once and in order, and the count never overflowed
    wait_idle(client)
    executed = [text for text, _ in grbl.executed]
    assert executed == [clean_block("G0 Z5")] + [clean_block(m) for m in moves]
    assert grbl.overflows == 0
    assert grbl.dropped_bytes == 0


def test_setting_line_is_sent_alone(connect):
    _grbl, client = connect()
    text = program(["$110=4000", *segments(20)])
    events = []
    result = stream(client, text, log=events.append)
    assert result.ok, result
    assert client.settings()[110] == 4000.0
    order = [(e["event"], e["line"]) for e in events if e["event"] in ("sent", "ack")]
    setting_line = len(HEADER) + 1
    at = order.index(("sent", setting_line))
    # everything before was acknowledged, and the setting's own ack comes next
    assert order[at - 1] == ("ack", 3)  # line 4 is a comment
    assert order[at + 1] == ("ack", setting_line)


def test_error_stops_the_stream_at_that_line(connect):
    _grbl, client = connect()
    moves = segments(400)
    moves[200] = "G93 G1 X5 Y5"  # inverse time without F: error:22
    error_line = len(HEADER) + 201
    events = []
    result = stream(client, program(moves), log=events.append)
    assert not result.ok
    assert result.error is not None
    assert result.error.line == error_line
    assert result.error.code == 22
    assert result.error.text == "G93 G1 X5 Y5"
    assert result.error.meaning
    assert result.alarm is None
    assert result.lines_sent < len(moves) + 2
    assert all(n > error_line for n in result.in_controller)
    assert result.lines_acked == sum(e["event"] in ("ack", "error") for e in events)
    assert [e["line"] for e in events if e["event"] == "error"] == [error_line]
    # held, then reset: nothing sent after the error runs, spindle and coolant off
    assert result.reset
    assert result.switched_off
    assert [e["event"] for e in events].count("reset") == 1
    assert client.status().state is MachineState.IDLE
    words = client.command("$G")[0].words
    assert "M5" in words
    assert "M9" in words


@pytest.mark.parametrize("inside", ["\x0c", "\x0b", "\u0085", "\u2028"])
def test_lines_are_numbered_as_the_dry_run_numbers_them(connect, machine, inside):
    # str.splitlines() ends a line at each of these; GRBL and the parser do not
    from fabkit.gcode.simulate import simulate

    _grbl, client = connect()
    moves = segments(30)
    moves[5] = f"(a comment with {inside} in it)"
    moves[8] = f"G1 X12 Y12{inside if inside.isascii() else ''}"
    moves[20] = "G93 G1 X5 Y5"  # error:22 on the controller and in the dry run
    text = program(moves)
    dry = simulate(text, machine)
    assert [f.line for f in dry.errors] == [len(HEADER) + 21]
    result = stream(client, text)
    assert result.error is not None
    assert result.error.line == len(HEADER) + 21
    assert result.error.text == "G93 G1 X5 Y5"


def test_check_mode_is_left_when_the_stream_fails(connect, monkeypatch):
    from fabkit.control import stream as streaming

    _grbl, client = connect()

    def broken(self):
        raise RuntimeError("the stream failed")

    monkeypatch.setattr(streaming.Streamer, "run", broken)
    with pytest.raises(RuntimeError, match="the stream failed"):
        streaming.check_program(client, program(segments(5)))
    assert client.status().state is MachineState.IDLE  # not left in Check


def test_alarm_mid_job_is_reported_and_acks_are_not_miscounted(connect):
    alarm_at = 300  # the 300th line the controller receives
    _grbl, client = connect(faults=Faults(alarm_at_line=alarm_at, alarm_code=1))
    moves = segments(1000)
    events = []
    result = stream(client, program(moves), log=events.append)
    assert not result.ok
    assert result.alarm is not None
    assert result.alarm.code == 1
    assert result.alarm.meaning
    assert result.error is None
    oks = sum(e["event"] == "ack" for e in events)
    assert result.lines_acked == oks == alarm_at - 1
    assert [e["event"] for e in events].count("alarm") == 1
    assert client.status().state is MachineState.ALARM


def test_disconnect_fails_naming_the_last_acknowledged_line(connect):
    grbl, client = connect(faults=Faults(disconnect_after=100))
    moves = segments(500)
    events = []
    with pytest.raises(ConnectionLostError) as info:
        stream(client, program(moves), log=events.append)
    acks = [e["line"] for e in events if e["event"] == "ack"]
    # the pty may drop the last replies when it closes, so at most 100 arrive
    assert 0 < len(acks) <= 100
    assert f"last acknowledged line {acks[-1]}" in str(info.value)
    assert grbl.port in str(info.value)


def test_no_banner_names_the_port():
    with pytest.raises(ConnectionLostError, match="loop://"):
        GrblClient("loop://", timeout_s=0.3)


def test_a_controller_still_booting_is_not_called_a_wrong_port(tmp_path):
    # an ESP32 (FluidNC) printing its boot lines, slower than the waits: the port and
    # baud are right, so the message says what else to try
    import os
    import threading
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    done = threading.Event()

    def chatter():
        while not done.wait(0.05):
            os.write(master, b"[MSG:INFO: Connecting to STA SSID:workshop]\r\n")

    talker = threading.Thread(target=chatter, daemon=True)
    talker.start()
    try:
        with pytest.raises(ConnectionLostError) as info:
            GrblClient(os.ttyname(slave), timeout_s=0.4)
    finally:
        done.set()
        talker.join()
        os.close(master)
        os.close(slave)
    message = str(info.value)
    assert "readable lines" in message
    assert "Connecting to STA" in message
    assert "--timeout" in message
    assert "wrong port" not in message


def test_a_second_connection_without_a_banner_still_connects(connect, machine):
    # a board that does not reset on open (here: the virtual GRBL, still running
    # after the first client left) sends no banner; a status query finds it
    grbl, first = connect()
    assert first.banner is not None
    assert isinstance(first.command("G21")[-1], Ok)  # a job ran: no fresh banner
    first.close()
    second = GrblClient(grbl.port, timeout_s=DEADLINE_S)
    try:
        assert second.banner is None
        assert second.status().state is MachineState.IDLE
        assert preflight(second, machine, program(segments(5))) == []
    finally:
        second.close()


def test_a_banner_that_comes_late_is_taken(monkeypatch):
    # a board still in its bootloader when the first wait ends: the status query
    # is lost, but the banner that follows shows GRBL is there
    from fabkit.control.protocol import Banner

    waits = []

    def wait_for(self, kinds, what, *, within=None):
        waits.append(kinds)
        if len(waits) == 1:
            raise ConnectionLostError("no GRBL banner")
        return [Banner("1.1h")]

    monkeypatch.setattr(GrblClient, "wait_for", wait_for)
    client = GrblClient("loop://", timeout_s=0.3)
    try:
        assert client.banner == Banner("1.1h")
        assert Banner in waits[1]  # the status wait takes a late banner too
    finally:
        client.close()


def test_preflight_passes_a_good_job(connect, machine):
    _grbl, client = connect()
    assert preflight(client, machine, program(segments(50))) == []


def test_preflight_notes_overrides_left_from_before(connect, machine):
    grbl, client = connect()
    client.write(b"\x91\x91\x97")  # an earlier session's feed +20 %, rapids 25 %
    deadline = time.monotonic() + DEADLINE_S
    while grbl.overrides != (120, 25, 100):
        assert time.monotonic() < deadline
    checked = preflight_job(client, machine, program(segments(5)))
    assert checked.problems == [], checked.problems
    assert any(
        "overrides stand at feed 120 %, rapids 25 %, spindle 100 %" in n
        for n in checked.notes
    ), checked.notes


def test_preflight_reports_g41_and_alarm(connect, machine):
    _grbl, client = connect(faults=Faults(alarm_at_line=1))
    replies = client.command("G0 X1")  # provokes the injected alarm
    assert isinstance(replies[-1], Alarm)
    moves = segments(10)
    moves[4] = "G41 G1 X20 Y20"
    g41_line = len(HEADER) + 5
    problems = preflight(client, machine, program(moves))
    assert any(f"line {g41_line}" in p and "20" in p for p in problems), problems
    assert any("Alarm" in p and "$H" in p and "$X" in p for p in problems), problems


def test_preflight_reports_settings_that_differ(connect, machine):
    _grbl, client = connect()
    for line in ("$32=1", "$130=500", "$111=2000"):
        assert isinstance(client.command(line)[-1], Ok)
    problems = preflight(client, machine, program(segments(5)))
    assert any(p.startswith("$32") for p in problems), problems
    assert any(p.startswith("$130") for p in problems), problems
    assert any(p.startswith("$111") for p in problems), problems
    assert not any(p.startswith("$131") for p in problems), problems


@pytest.mark.parametrize(
    ("line", "start", "refused"),
    [
        ("$30=255", "$30 S max = 255 on the controller", True),
        ("$31=100", "$31 S min = 100", True),
        ("$12=0.05", "$12 arc tolerance = 0.05 mm", True),
        # these change only the time the job takes: said, not refused
        ("$121=2000", "$121 Y acceleration = 2000", False),
        ("$11=0.1", "$11 junction deviation = 0.1 mm", False),
    ],
)
def test_preflight_reports_scale_settings_that_differ(
    connect, machine, line, start, refused
):
    # $30 = 255 on a controller whose profile says 1000: S650 would run at full
    # power, the engraving's S150 at 59 %
    from fabkit.control.stream import preflight_job

    _grbl, client = connect()
    assert isinstance(client.command(line)[-1], Ok)
    checked = preflight_job(client, machine, program(segments(5)))
    problems = [p for p in checked.problems if p.startswith("$")]
    notes = [n for n in checked.notes if n.startswith("$")]
    found = problems if refused else notes
    assert len(found) == 1, checked
    assert found[0].startswith(start), checked
    assert (notes if refused else problems) == [], checked


def test_preflight_dry_runs_from_the_controllers_own_work_offsets(connect, machine):
    _grbl, client = connect()
    text = program(segments(50))  # X 10..34.5, Y 10..10.5 in work coordinates
    # G54 set on the stock somewhere else on the bed: the job still fits
    assert isinstance(client.command("G10 L2 P1 X-400 Y-400 Z-60")[-1], Ok)
    assert preflight(client, machine, text) == []
    # G54 20 mm from the far corner: X would reach +14.5, past the travel's 0
    assert isinstance(client.command("G10 L2 P1 X-20 Y-20 Z-50")[-1], Ok)
    problems = preflight(client, machine, text)
    assert problems, "a job outside the travel from the real G54 was let through"
    assert all("G54 at X-20 Y-20 Z-50 (machine)" in p for p in problems), problems
    assert all("not the profile's X-795 Y-795 Z-80" in p for p in problems), problems
    assert any("outside the travel" in p for p in problems), problems


RELATIVE = "G21 G91 G94\nM3 S12000\nG1 X100 F2000\nG1 Y50\nG1 X-100\nG1 Y-50\nM5\nG90\n"
"""A G91 job, as laser tools write for "current position": it goes where the tool is."""


def test_preflight_dry_runs_a_relative_job_from_where_the_tool_is(connect, machine):
    _grbl, client = connect()
    # from machine zero (the corner, travel -800 .. 0) X+100 leaves the travel
    problems = preflight(client, machine, RELATIVE)
    assert any("outside the travel" in p for p in problems), problems
    assert all("MPos" not in p for p in problems), problems
    # with the tool moved out onto the bed, the same job fits
    assert isinstance(client.command("G90 G53 G0 X-300 Y-200")[-1], Ok)
    wait_idle(client)
    assert preflight(client, machine, RELATIVE) == []
    # 50 mm from the X end of the travel, it does not: named with the position
    assert isinstance(client.command("G90 G53 G0 X-50 Y-200")[-1], Ok)
    wait_idle(client)
    problems = preflight(client, machine, RELATIVE)
    assert any("outside the travel" in p for p in problems), problems
    assert all("tool position (MPos X-50 Y-200 Z0)" in p for p in problems), problems
    assert all("--start" not in p for p in problems), problems


def test_preflight_takes_the_controllers_g28_position(connect, machine):
    _grbl, client = connect()
    text = "G21 G90 G94\nG0 Z5\nG0 X10 Y10\nG28 G91 Z0\nG90\nG28\n"
    assert preflight(client, machine, text) == []  # G28 at machine zero
    assert isinstance(client.command("G53 G0 X-100 Y-100 Z-10")[-1], Ok)
    wait_idle(client)
    assert isinstance(client.command("G28.1")[-1], Ok)  # stores X-100 Y-100 Z-10
    assert isinstance(client.command("G53 G0 X0 Y0 Z0")[-1], Ok)
    wait_idle(client)
    assert preflight(client, machine, text) == []
    # and the dry run went there: stored in the problems' phrase when one is found
    from fabkit.control.stream import _offset_check

    _, setup, where = _offset_check(client.offsets(), machine, text, False, (0, 0, 0))
    assert "G28 at X-100 Y-100 Z-10" in where
    assert setup is not None
    again = simulate(text, machine, **setup)
    assert np.allclose(again.motion_list[-1].end, (-100, -100, -10))


NO_UNITS = "G90 G94\nG0 Z5\nG0 X10 Y10\nG1 Z-1 F300\nG1 X30\nG0 Z5\nM30\n"
"""A job that sets no units: it runs in whatever units the controller is left in."""


def test_preflight_refuses_a_job_that_leans_on_leftover_modes(connect, machine):
    _grbl, client = connect()
    assert preflight(client, machine, NO_UNITS) == []
    # an earlier inch job (M30 does not reset G20) or a console left G20 active
    assert isinstance(client.command("G20")[-1], Ok)
    problems = preflight(client, machine, NO_UNITS)
    assert len(problems) == 1, problems
    assert "controller is in G20" in problems[0]
    assert "line 2 would run differently" in problems[0]  # G0 Z5: 5 inches up
    assert "put G21 at the top" in problems[0]
    # the same job with its units set is not the controller's leftovers' to change
    assert preflight(client, machine, "G21\n" + NO_UNITS) == []
    # of several leftovers only those that change the job are named (it has no arc)
    assert isinstance(client.command("G18")[-1], Ok)
    (problem,) = preflight(client, machine, NO_UNITS)
    assert "controller is in G20 (" in problem
    assert "G18" not in problem


def test_preflight_names_an_arc_that_would_turn_in_the_leftover_plane(connect, machine):
    _grbl, client = connect()
    arc = "G21 G90 G94\nG0 Z5\nG0 X10 Y10\nG1 Z0 F300\nG2 X20 Y10 I5 J0\nG0 Z5\n"
    assert isinstance(client.command("G18")[-1], Ok)
    problems = preflight(client, machine, arc)
    assert len(problems) == 1, problems
    assert "controller is in G18" in problems[0]
    assert "line 5 would run differently" in problems[0]
    assert "ZX (G18) plane" in problems[0]
    assert "put G17 at the top" in problems[0]


def test_preflight_names_the_first_line_a_leftover_mode_breaks(connect, machine):
    # G80 left: the bare "Z5" on line 2 fails (axis words, no motion mode); the
    # message named line 5, the first move whose place in the list differed
    _grbl, client = connect()
    text = "G21 G90 G17 G94\nZ5\nX50 Y50\nM3 S10000\nG1 Z-1 F300\nG1 X60\nM5\nM30\n"
    assert isinstance(client.command("G80")[-1], Ok)
    problems = preflight(client, machine, text)
    assert len(problems) == 1, problems
    assert "controller is in G80" in problems[0]
    assert "line 2 would fail" in problems[0]


def test_preflight_names_a_line_that_runs_only_on_a_leftover_feed(connect, machine):
    # no F before the G1 on line 4: refused from power-on (error 22), it cuts at the
    # F an earlier job left; the message paired it with line 5's G0 as "instead of"
    _grbl, client = connect()
    text = "G21 G90 G17 G94\nG0 X10 Y10 Z5\nM3 S10000\nG1 Z-1\nG0 Z5\nM5\nM30\n"
    assert isinstance(client.command("G1 X-0 F300")[-1], Ok)
    wait_idle(client)
    problems = [p for p in preflight(client, machine, text) if "controller is in" in p]
    assert len(problems) == 1, problems
    assert "line 4 would run (linear to" in problems[0]
    assert "where the dry run from power-on refuses it" in problems[0]
    assert "GRBL error 22" in problems[0]
    assert "instead of rapid" not in problems[0]


def test_preflight_lets_harmless_leftovers_be(connect, machine):
    _grbl, client = connect()
    # what any finished job leaves: the last F, and G1 as the motion mode
    assert isinstance(client.command("G1 X-0 F1234")[-1], Ok)
    wait_idle(client)
    assert isinstance(client.command("G91")[-1], Ok)
    text = program(segments(20)).replace("G21 G90 G94", "G21 G90 G94 G17")
    assert preflight(client, machine, text) == []


def test_preflight_lets_a_leftover_s_be_on_a_laser_s_rapids():
    # a LightBurn-style job: M4, then a G0 before the first S word; in laser mode
    # the G0 never fires, so the S an earlier job left changes nothing
    laser = load_machine("diode-laser-400")
    with VirtualGrbl(laser, speed="instant") as grbl:
        client = GrblClient(grbl.port, timeout_s=DEADLINE_S)
        try:
            job = "G21 G90\nM4\nG0 X10 Y10\nG1 X60 S800 F1000\nG1 Y40\nM5\nM2\n"
            assert preflight(client, laser, job) == []
            assert isinstance(client.command("S800")[-1], Ok)
            assert preflight(client, laser, job) == []
            # where the leftover S does fire (a G1 before the first S), it is named
            fires = job.replace("G0 X10 Y10", "G1 X10 Y10 F1000")
            (problem,) = preflight(client, laser, fires)
            assert "controller is in S800" in problem
        finally:
            client.close()


@pytest.mark.parametrize(
    ("status", "words", "inch", "expected"),
    [
        # MPos reported ($10=1): taken as it is
        ({"mpos": (-1.0, -2.0, -3.0)}, (), False, (-1, -2, -3)),
        # WPos with WCO in the same report: MPos = WPos + WCO
        (
            {"wpos": (1.0, 2.0, 3.0), "wco": (-10.0, -20.0, -30.0)},
            (),
            False,
            (-9, -18, -27),
        ),
        # WPos alone: WCO from the active system (G55 here), G92 and TLO on Z
        ({"wpos": (1.0, 2.0, 3.0)}, ("G1", "G55", "G21"), False, (-99, -198, -293.5)),
        # reported in inches ($13=1)
        ({"mpos": (-1.0, 0.0, 0.0)}, (), True, (-25.4, 0, 0)),
    ],
)
def test_the_machine_position_comes_from_mpos_or_wpos(status, words, inch, expected):
    from fabkit.control.protocol import Offsets, Status
    from fabkit.control.stream import _machine_position

    offsets = {
        "G54": Offsets("G54", (-5.0, -5.0, -5.0)),
        "G55": Offsets("G55", (-100.0, -200.0, -300.0)),
        "G92": Offsets("G92", (0.0, 0.0, 2.0)),
        "TLO": Offsets("TLO", (1.5,)),
    }
    got = _machine_position(
        Status(state=MachineState.IDLE, **status),
        offsets,
        inch,
        ModalState.from_words(words),
    )
    assert np.allclose(got, expected)


def test_preflight_refuses_a_g92_or_tool_length_offset(connect, machine):
    _grbl, client = connect()
    text = program(segments(5))
    assert isinstance(client.command("G92 X0 Y0")[-1], Ok)
    problems = preflight(client, machine, text)
    assert any("G92 offset" in p and "G92.1" in p for p in problems), problems
    assert isinstance(client.command("G92.1")[-1], Ok)
    assert isinstance(client.command("G43.1 Z-2.5")[-1], Ok)
    problems = preflight(client, machine, text)
    assert problems == [
        "the controller has a tool length offset of -2.5 mm: clear it with G49 "
        "(the program's Z would be shifted)"
    ]


def test_a_tool_length_offset_per_axis_is_read_along_z(machine):
    # grblHAL reports [TLO:x,y,z]: the Z value is the offset, as GRBL's one value
    from fabkit.control.protocol import Offsets, Status
    from fabkit.control.stream import _machine_position, _offset_check

    text = program(segments(5))
    for tlo in ((2.5,), (0.0, 0.0, 2.5)):
        problems, _, _ = _offset_check(
            {"TLO": Offsets("TLO", tlo)}, machine, text, False
        )
        assert any("tool length offset of 2.5 mm" in p for p in problems), problems
        got = _machine_position(
            Status(state=MachineState.IDLE, wpos=(1.0, 2.0, 3.0)),
            {"G54": Offsets("G54", (0.0, 0.0, 0.0)), "TLO": Offsets("TLO", tlo)},
            False,
            ModalState.from_words(()),
        )
        assert np.allclose(got, (1.0, 2.0, 5.5))
    problems, _, _ = _offset_check(
        {"TLO": Offsets("TLO", (0.0, 0.0, 0.0))}, machine, text, False
    )
    assert not any("tool length" in p for p in problems)


@pytest.mark.parametrize("firmware", ["GRBL", "FluidNC"])
def test_settings_fluidnc_does_not_report_are_noted_not_refused(
    connect, machine, monkeypatch, firmware
):
    # FluidNC's $$ lists only what it derives from config.yaml ($31, $12, $13, $11
    # are not among them): there the profile's values stand, with a note; a GRBL
    # reply without them is garbled, and refused
    from fabkit.control.protocol import Banner
    from fabkit.control.stream import preflight_job

    _grbl, client = connect()
    full = client.settings
    monkeypatch.setattr(
        client,
        "settings",
        lambda: {n: v for n, v in full().items() if n not in (11, 12, 13, 31)},
    )
    client.banner = Banner("3.7" if firmware == "FluidNC" else "1.1h", firmware)
    checked = preflight_job(client, machine, program(segments(5)))
    unreported = [p for p in checked.problems if "did not report it" in p]
    if firmware == "FluidNC":
        assert checked.problems == []
        (note,) = [n for n in checked.notes if n.startswith("FluidNC does not report")]
        assert "$11, $12, $31 in $$" in note  # $13: reports in mm, as GRBL's default
        assert "config.yaml" in note
    else:
        assert sorted(p.split(":")[0] for p in unreported) == ["$12", "$31"]


def test_preflight_uses_the_controllers_g55(connect, machine):
    _grbl, client = connect()
    text = "G21 G90 G94\nG55\nG0 Z5\n" + "\n".join(segments(5)) + "\n"
    # never set, G55's zero is machine zero: the job would leave the travel
    problems = preflight(client, machine, text)
    assert any("outside the travel" in p for p in problems), problems
    assert isinstance(client.command("G10 L2 P2 X-300 Y-300 Z-60")[-1], Ok)
    assert preflight(client, machine, text) == []


# ---------------------------------------------------------------- hold, abort


def long_moves(n: int) -> list[str]:
    """``n`` moves of 5 mm at 100 mm/s, back and forth in rows of 40."""
    lines = ["G1 X10 Y10 F6000"]
    for i in range(1, n + 1):
        row, k = divmod(i, 40)
        x = 10 + 5 * (k if row % 2 == 0 else 40 - k)
        lines.append(f"X{x:.1f} Y{10 + 5 * row:.1f}")
    return lines


def held_job(connect, choice: str, *, hold_at: int = 40):
    """Stream 150 long moves at 20x real time; ask for a hold after ``hold_at`` acks."""
    from fabkit.control.stream import Streamer

    grbl, client = connect(speed=20)
    moves = long_moves(150)
    seen = {}
    events = []

    def on_progress(p):
        if p.acked == hold_at and "asked" not in seen:
            seen["asked"] = True
            streamer.request_hold()

    def on_hold(p):
        seen["state"] = grbl.state
        seen["position"] = grbl.position_mm
        seen["executed"] = len(grbl.executed)
        seen["progress"] = p
        return choice

    streamer = Streamer(
        client,
        program(moves),
        log=events.append,
        on_progress=on_progress,
        on_hold=on_hold,
    )
    result = streamer.run()
    return grbl, client, moves, result, seen, events


@pytest.mark.parametrize("choice", ["resume", "abort"])
def test_a_program_pause_asks_the_operator_and_waits(connect, choice):
    # GRBL's M0: once the moves before it have run, Hold:0, and no answer to the M0
    # line until cycle start; the stream must ask, not wait in silence
    from fabkit.control.stream import Streamer

    grbl, client = connect(speed=50)
    before, after = long_moves(6), long_moves(12)[6:]
    text = program([*before, "M5", "M0 (change the bit)", "M3 S10000", *after, "M5"])
    pause_line = len(HEADER) + len(before) + 2
    asked, events = [], []

    def on_hold(p):
        asked.append((p.paused_at, grbl.state, len(grbl.executed)))
        return choice

    result = Streamer(client, text, log=events.append, on_hold=on_hold).run()
    assert [a[0] for a in asked] == [pause_line]  # asked once, naming the M0 line
    assert asked[0][1].startswith("Hold")
    assert asked[0][2] == 1 + len(before)  # the header's G0 Z5 and every move before
    assert [e["line"] for e in events if e["event"] == "pause"] == [pause_line]
    if choice == "resume":
        assert result.ok, result
        wait_idle(client)
        assert [t for t, _ in grbl.executed] == [
            clean_block(m) for m in ("G0 Z5", *before, *after)
        ]
        acks = [e["line"] for e in events if e["event"] == "ack"]
        assert acks == sorted(acks)
        assert len(acks) == len(set(acks)) == result.lines_total
    else:
        assert result.aborted
        assert result.reset
        assert len(grbl.executed) == 1 + len(before)  # nothing after the M0 ran


@pytest.mark.parametrize("choice", ["resume", "abort"])
def test_an_operator_slower_than_the_timeout_is_no_lost_connection(machine, choice):
    # the controller is silent while held and nobody asks it: an answer after more
    # than timeout_s ended every hold and every M0 pause as "no reply", reset
    from fabkit.control.stream import Streamer

    grbl = VirtualGrbl(machine, speed=50).start()
    client = GrblClient(grbl.port, timeout_s=0.5)
    try:
        moves = long_moves(12)
        text = program([*moves[:6], "M0 (clamp the sheet)", *moves[6:], "M5"])
        asked = []

        def on_hold(p):
            asked.append(p.paused_at)
            time.sleep(1.5)  # three timeouts at the prompt
            return choice

        events = []
        result = Streamer(client, text, log=events.append, on_hold=on_hold).run()
        assert len(asked) == 1
        assert "lost" not in [e["event"] for e in events]
        if choice == "resume":
            assert result.ok, result
            wait_idle(client)
            assert len(grbl.executed) == 1 + len(moves)
        else:
            assert result.aborted
            assert result.switched_off  # M5 M9 after the reset, as on a quick abort
    finally:
        client.close()
        grbl.stop()
    assert grbl.failure is None


def test_hold_then_resume_runs_every_block_once_in_order(connect):
    grbl, client, moves, result, seen, events = held_job(connect, "resume")
    assert result.ok, result
    # the hold was complete and the machine stopped part-way through the job
    assert seen["state"] == "Hold:0"
    assert 0 < seen["executed"] < len(moves)
    kinds = [e["event"] for e in events]
    hold, resume = kinds.index("hold"), kinds.index("resume")
    assert hold < resume
    held = [
        e
        for e in events[hold:resume]
        if e["event"] == "status" and e["state"] == "Hold" and e["sub_state"] == 0
    ]
    assert held, "no Hold:0 report before the resume"
    assert all(e["mpos"] == held[0]["mpos"] for e in held)  # nothing moved in hold
    wait_idle(client)
    executed = [text for text, _ in grbl.executed]
    assert executed == [clean_block("G0 Z5")] + [clean_block(m) for m in moves]


def test_hold_then_abort_resets_discards_the_rest_and_stops_the_spindle(connect):
    grbl, client, moves, result, seen, events = held_job(connect, "abort")
    assert result.aborted
    assert not result.ok
    assert result.alarm is None  # a reset in a completed hold is no alarm
    assert [e["event"] for e in events].count("reset") == 1
    status = client.status()
    assert status.state is MachineState.IDLE
    # nothing ran after the hold; what ran is the program's start, once, in order
    executed = [text for text, _ in grbl.executed]
    expected = [clean_block("G0 Z5")] + [clean_block(m) for m in moves]
    assert executed == expected[: len(executed)]
    assert len(executed) == seen["executed"] < len(expected)
    assert grbl.position_mm == seen["position"]
    words = client.command("$G")[0].words
    assert "M5" in words
    assert "M9" in words
    assert result.last_acked_line is not None


def test_status_is_polled_about_five_times_a_second(connect):
    _grbl, client = connect(speed=20)
    events = []
    result = stream(client, program(long_moves(100)), log=events.append)
    assert result.ok
    times = [e["t"] for e in events if e["event"] == "status"]
    assert result.elapsed_s > 0.5
    assert len(times) >= 0.5 * result.elapsed_s / 0.2
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert max(gaps) < 1.0


def test_progress_estimates_the_remaining_time(connect, machine):
    from fabkit.gcode.simulate import simulate

    _grbl, client = connect(speed=20)
    text = program(long_moves(100))
    sim = simulate(text, machine)
    samples = []
    result = stream(client, text, simulation=sim, on_progress=samples.append)
    assert result.ok
    assert samples[0].remaining_s is not None
    # at the start the estimate is the simulator's time; it falls to nothing
    assert samples[0].remaining_s == pytest.approx(sim.time_s, rel=0.1)
    assert samples[-1].remaining_s == pytest.approx(0.0, abs=1e-6)
    # the stream ends when the machine has stopped, not when the last line is answered
    assert result.status.state is MachineState.IDLE
    assert samples[-1].status.state is MachineState.IDLE
    assert any(
        s.status is not None and s.status.state is MachineState.RUN for s in samples
    )
    # every line answered while the planner still runs the last moves: time is left
    # (GRBL answers a line when it enters the planner, not when it has run)
    draining = [
        s
        for s in samples
        if s.acked == s.total
        and s.status is not None
        and s.status.state is MachineState.RUN
        and s.status.buffer_blocks is not None
        and s.status.buffer_blocks < 15
    ]
    assert draining
    assert all(s.remaining_s > 0 for s in draining)
    assert [s.remaining_s for s in draining] == sorted(
        (s.remaining_s for s in draining), reverse=True
    )


def test_a_lost_reply_is_caught_when_the_controller_goes_idle(connect):
    grbl, client = connect(faults=Faults(drop_reply_at=50))
    client.timeout_s = 1.0
    events = []
    with pytest.raises(ConnectionLostError, match="reply was lost") as err:
        stream(client, program(segments(200)), log=events.append)
    # what the controller still held must not run on unattended
    assert "fabkit sent a feed hold and a soft reset" in str(err.value)
    deadline = time.monotonic() + DEADLINE_S
    while grbl.resets < 1:
        assert time.monotonic() < deadline, "no soft reset reached the controller"
        time.sleep(0.01)
    lost = [e for e in events if e["event"] == "lost"]
    assert len(lost) == 1
    assert lost[0]["stop_sent"] is True
    assert lost[0]["last_acked_line"] == events[-2].get(
        "line", lost[0]["last_acked_line"]
    )
    assert not any(e["event"] == "done" for e in events)


def test_doubled_oks_stop_the_job_early(connect):
    """Three replies doubled: fabkit counts three lines fewer in the controller than
    it holds, and its receive buffer overruns. The job must stop soon, by the Bf
    check of a status report or by the controller's error on a garbled line, never
    run on to the end."""
    grbl, client = connect(
        speed=5.0, faults=Faults(double_replies=frozenset({60, 61, 62}))
    )
    events = []
    stopped = None
    try:
        result = stream(client, program(segments(2000)), log=events.append)
    except ConnectionLostError as err:
        stopped = str(err)
    if stopped is not None:
        assert "an ok came twice" in stopped, stopped
        assert "fabkit sent a feed hold and a soft reset" in stopped
    else:
        assert result.error is not None, result
    assert not any(e["event"] == "done" for e in events)
    assert len(grbl.executed) < 400


def test_a_garbled_reply_stops_the_job_at_once(connect):
    """A reply garbled on the way (an ok, or an error:N) answers some line fabkit
    cannot tell: every later ok would be taken for the line before its own, and a
    refused line would go unnoticed. The job stops there, not at its end."""
    grbl, client = connect(speed=5.0, faults=Faults(garble_reply_at=60))
    events = []
    with pytest.raises(ConnectionLostError, match="unreadable reply"):
        stream(client, program(segments(2000)), log=events.append)
    assert not any(e["event"] == "done" for e in events)
    assert len(grbl.executed) < 400


@pytest.mark.parametrize("at", [60, 700])
def test_one_doubled_ok_stops_the_job_within_a_few_lines(connect, at):
    """One ``ok`` twice: fabkit takes the next line for answered, and from then on
    counts the line the controller runs as done. The first status report with
    anything waiting in the receive buffer shows it (it ran to the end before,
    1986 of 2000 lines later, and was noticed only by the last ``ok`` left over)."""
    grbl, client = connect(speed=5.0, faults=Faults(double_replies=frozenset({at})))
    with pytest.raises(ConnectionLostError, match="an ok came twice") as err:
        stream(client, program(segments(2000)))
    assert "fabkit sent a feed hold and a soft reset" in str(err.value)
    # the program's line at is block at - 2 of the motions (two setup lines first)
    # (a loaded machine lets the virtual GRBL run some 40 lines more before the stop)
    assert len(grbl.executed) < at + 80, len(grbl.executed)


def test_the_receive_buffer_check_trips_on_more_bytes_held_than_counted(connect):
    from fabkit.control.protocol import Status
    from fabkit.control.stream import Streamer

    _grbl, client = connect()
    streamer = Streamer(client, program(segments(10)), rx_buffer=128)
    first, second = streamer._blocks[:2]
    for index, block in enumerate((first, second)):  # two blocks unanswered
        streamer._in_flight.append((index, block))
        streamer._bytes += block.size

    def report(held):
        return Status(state=MachineState.RUN, buffer_blocks=0, buffer_bytes=128 - held)

    # the first is being run (GRBL read it out of its buffer), the second waits
    streamer._check_count(report(second.size))
    streamer._check_count(report(0))  # fewer held (on the wire, being read): fine
    # both held: nothing can be running, so an ok was taken for a line not run
    with pytest.raises(
        ConnectionLostError, match=f"holds {first.size + second.size} bytes"
    ):
        streamer._check_count(report(first.size + second.size))
    more = report(second.size + 1)
    with pytest.raises(ConnectionLostError, match=f"at most {second.size} behind"):
        streamer._check_count(more)


def test_a_dwell_longer_than_the_timeout_is_waited_out(connect):
    """GRBL reports Idle during a G4 and answers it afterwards: not a lost reply."""
    grbl, client = connect(speed=20.0)  # the 30 s dwell takes 1.5 s
    client.timeout_s = 0.6
    text = program(["M3 S1000", "G4 P30", "G1 X12 Y10 F3000", "M5"])
    events = []
    result = stream(client, text, log=events.append)
    assert result.ok, result
    assert [t for t, _ in grbl.executed][-1] == "G1X12Y10F3000"
    assert result.lines_acked == result.lines_total
    assert any(e["event"] == "done" for e in events)
    idle = [e for e in events if e["event"] == "status" and e["state"] == "Idle"]
    assert idle  # the dwell was reported Idle, as GRBL does


def test_an_alarm_seen_only_in_the_status_stops_the_job(connect):
    _grbl, client = connect(faults=Faults(silent_alarm_at=40, alarm_code=1))
    client.timeout_s = 2.0
    start = time.monotonic()
    result = stream(client, program(segments(300)))
    assert time.monotonic() - start < 2 * DEADLINE_S
    assert not result.ok
    assert result.alarm is not None
    assert "reports Alarm" in result.alarm.meaning
    assert result.lines_acked == 39


def test_a_controller_stuck_in_run_after_the_last_answer_is_given_up(connect):
    grbl, client = connect(faults=Faults(stuck_run_after=10))
    client.timeout_s = 1.0
    start = time.monotonic()
    with pytest.raises(ConnectionLostError, match="reports Run without moving"):
        stream(client, program(segments(20)))
    assert time.monotonic() - start < DEADLINE_S
    deadline = time.monotonic() + DEADLINE_S
    while grbl.resets < 1:
        assert time.monotonic() < deadline, "no soft reset reached the controller"
        time.sleep(0.01)


# ------------------------------------------------------------------ check mode


def test_check_mode_reports_every_error_and_leaves_cleanly(connect):
    from fabkit.control.stream import check_program

    grbl, client = connect()
    moves = segments(100)
    bad = {20: "G41 G1 X20 Y20", 50: "G1 X10 Q5", 80: "G2 X30"}
    for k, line in bad.items():
        moves[k] = line
    text = program(moves)
    result = check_program(client, text)
    lines = [e.line for e in result.errors]
    assert lines == [len(HEADER) + k + 1 for k in sorted(bad)]
    assert [e.code for e in result.errors] == [
        20,
        20,
        35,
    ]  # G41; Q unsupported; arc without I/J/R
    assert all(e.meaning for e in result.errors)
    assert result.lines_acked == result.lines_total  # every line answered
    assert grbl.executed == []  # check mode moves nothing
    assert client.status().state is MachineState.IDLE  # and it was left


def test_preflight_with_check_reports_controller_errors(connect, machine):
    _grbl, client = connect()
    good = program(segments(30))
    assert preflight(client, machine, good, check=True) == []
    assert client.status().state is MachineState.IDLE


def test_check_mode_is_left_by_a_controller_that_does_not_reset(connect, machine):
    # a fork that leaves check mode without GRBL's soft reset sends no banner: its
    # state says it has left
    grbl, client = connect(faults=Faults(check_exit_resets=False))
    good = program(segments(30))
    assert preflight(client, machine, good, check=True) == []
    assert client.status().state is MachineState.IDLE
    assert grbl.resets == 0


# ------------------------------------------------------------- resume from N


RESUME_JOB = [
    "G21 G90 G17 G94",
    "G0 Z5",
    "M3 S12000",
    "G0 X20 Y20",
    "G1 Z-2 F300",
    "G1 X60 F1500",
    "Y40",
    "G2 X80 Y60 I20 J0",
    "X100 Y40 I0 J-20",  # modal G2
    "G1 X120",
    "G91",
    "X5 Y5",  # incremental
    "X5",
    "G90 G0 Z5",
    "M5",
    "M30",
]


@pytest.mark.parametrize("start", [7, 9, 12, 13])
def test_resume_from_a_line_continues_as_the_whole_job_would(connect, machine, start):
    from fabkit.gcode.resume import resume_plan

    text = "\n".join(RESUME_JOB) + "\n"
    whole, whole_client = connect()
    assert stream(whole_client, text).ok
    wait_idle(whole_client)
    resumed, client = connect()
    resume = resume_plan(text, start, machine)
    result = stream(client, text, resume=resume)
    assert result.ok, result
    assert result.lines_total == len(resume.preamble) + len(RESUME_JOB) - start + 1
    wait_idle(client)

    def motions(executed, skip):
        return [
            (
                m.kind,
                tuple(round(v, 6) for v in m.end),
                m.feed_mm_min,
                m.spindle,
                m.power,
            )
            for _, ms in executed[skip:]
            for m in ms
        ]

    # the lines from `start` on ran as in the whole job: same moves, feeds, spindle
    tail = _moving_lines_from(start)
    assert 0 < tail < len(resumed.executed)  # the preamble moved first
    whole_from = len(whole.executed) - tail
    resumed_from = len(resumed.executed) - tail
    assert motions(resumed.executed, resumed_from) == motions(
        whole.executed, whole_from
    )
    # and the first of them started where it did in the whole job
    first_whole = whole.executed[whole_from][1][0]
    first_resumed = resumed.executed[resumed_from][1][0]
    assert first_resumed.start == pytest.approx(first_whole.start)
    # the preamble went up to the job's safe height before crossing over
    preamble_moves = [m for _, ms in resumed.executed[:resumed_from] for m in ms]
    crossing = next(m for m in preamble_moves if m.end[:2] != m.start[:2])
    assert crossing.start[2] == pytest.approx(crossing.end[2])
    assert crossing.end[2] == pytest.approx(max(m.end[2] for m in preamble_moves))


def _moving_lines_from(start: int) -> int:
    """How many lines of RESUME_JOB from ``start`` on move the machine."""
    from fabkit.gcode.interpreter import Interpreter
    from fabkit.gcode.parser import parse_line

    it = Interpreter()
    return sum(
        1
        for k, line in enumerate(RESUME_JOB, start=1)
        if it.execute(parse_line(line)) and k >= start
    )


def test_a_garbled_offsets_reply_is_refused_not_replaced(connect, machine, monkeypatch):
    _grbl, client = connect()
    real = client.command

    def garbled(line):
        replies = real(line)
        if line != "$#":
            return replies
        out = []
        for r in replies:  # one noise byte in G54, as a long USB cable gives
            out.append(
                parse_response("[G54:0.000,0.0\x7f#0,0.000]")
                if str(r).startswith("Offsets(name='G54'")
                else r
            )
        return out

    monkeypatch.setattr(client, "command", garbled)
    with pytest.raises(MachineError, match=r"\$# reply lacks G54 \(unreadable"):
        preflight(client, machine, program(segments(5)))


def test_preflight_refuses_a_receive_buffer_smaller_than_the_profiles(
    connect, machine, monkeypatch
):
    import fabkit.control.virtual as virtual

    monkeypatch.setattr(virtual, "RX_BUFFER_BYTES", 64)  # a board built with less
    _grbl, client = connect()
    problems = preflight(client, machine, program(segments(5)))
    assert any(
        "receive buffer is 64 bytes" in p and "rx_buffer_bytes = 64" in p
        for p in problems
    ), problems
    monkeypatch.setattr(virtual, "RX_BUFFER_BYTES", 128)
    _grbl, client = connect()
    assert preflight(client, machine, program(segments(5))) == []


@pytest.mark.parametrize("choice", ["resume", "abort"])
def test_ctrl_c_while_the_safety_door_holds_asks_the_operator(connect, choice):
    """GRBL reports a door hold as Door:N, never Hold:0: it still counts as held."""
    from fabkit.control.stream import Streamer

    grbl, client = connect(speed=20, faults=Faults(door_at_line=40))
    moves = long_moves(80)
    seen = {}

    def on_progress(p):
        if grbl.state.startswith("Door") and "asked" not in seen:
            seen["asked"] = True
            streamer.request_hold()  # the operator presses Ctrl-C

    def on_hold(p):
        seen["state"] = grbl.state
        grbl.close_door()
        return choice

    streamer = Streamer(
        client, program(moves), on_progress=on_progress, on_hold=on_hold
    )
    result = streamer.run()
    assert seen["state"] in ("Door:1", "Door:0"), seen
    if choice == "resume":
        assert result.ok, result
        wait_idle(client)
        assert [t for t, _ in grbl.executed] == [clean_block("G0 Z5")] + [
            clean_block(m) for m in moves
        ]
    else:
        assert result.aborted
        assert result.reset
        assert grbl.resets == 1


@pytest.mark.parametrize("version", ["0.9j", "0.8c"])
def test_grbl_before_1_1_is_named_and_refused(machine, monkeypatch, version):
    import re

    import fabkit.control.virtual as virtual

    monkeypatch.setattr(virtual, "BANNER", f"\r\nGrbl {version} ['$' for help]\r\n")
    grbl = VirtualGrbl(machine, speed="instant").start()
    try:
        with pytest.raises(MachineError) as refused:
            GrblClient(grbl.port, timeout_s=DEADLINE_S)
    finally:
        grbl.stop()
    v = re.escape(version)
    assert re.search(
        rf"is GRBL {v}; fabkit speaks GRBL 1\.1 \({v}'s", str(refused.value)
    )


def _square_program(machine, holes=((80.0, 80.0, 5.0),)) -> str:
    """fabkit's router program of one 100 x 60 mm square on 6 mm plywood."""
    import numpy as np

    from fabkit.fab.cam import SheetPart, router_program
    from fabkit.fab.material import load_material

    square = np.array([[50.0, 50.0], [150.0, 50.0], [150.0, 110.0], [50.0, 110.0]])
    part = SheetPart("B1", square, holes, ())
    return router_program(
        [part], load_material("plywood-6mm"), machine, sheet=1, sheets=1
    ).text


def test_fabkits_own_programs_set_every_mode_they_rely_on(connect, machine):
    text = _square_program(machine)
    _grbl, client = connect(stock_mm=6.0)  # G54 zeroed on the stock's top
    # what an inch job, a lathe-plane arc, a fixture offset and a G91 jog leave
    assert isinstance(client.command("G20 G18 G55 G91 G93")[-1], Ok)
    assert preflight(client, machine, text) == []


def test_a_router_program_sent_with_z_zeroed_on_the_spoilboard_is_refused(
    connect, machine
):
    # G54 Z left where the profile puts the spoilboard: every through cut would go
    # the stock's thickness into it; the header names the stock, so it is refused
    text = _square_program(machine, holes=())
    assert "Z0 = stock top, stock 6 mm" in text
    _grbl, client = connect()
    problems = preflight(client, machine, text)
    assert any("the cuts would go 6 mm into it" in p for p in problems), problems
    _grbl, client = connect(stock_mm=6.0)
    assert preflight(client, machine, text) == []
    # a program from elsewhere says nothing of its stock: not judged
    other = text.replace(", stock 6 mm", "")
    _grbl, client = connect()
    assert not any("into it" in p for p in preflight(client, machine, other))


def test_a_resume_with_the_door_still_open_asks_again(connect):
    # GRBL ignores cycle start while the door is open; fabkit waited on for ever
    from fabkit.control.stream import RESUME, Streamer

    grbl, client = connect(speed=20, faults=Faults(door_at_line=40))
    moves = long_moves(80)
    notices, asked, pressed = [], [], []

    def on_progress(p):
        if grbl.state == "Door:1" and notices and not pressed:
            pressed.append(True)
            streamer.request_hold()  # the operator presses Ctrl-C, once

    def on_hold(p):
        asked.append((grbl.state, p.note))
        if len(asked) == 2:  # told the door is open: now it is shut
            grbl.close_door()
        return RESUME

    streamer = Streamer(
        client,
        program(moves),
        on_progress=on_progress,
        on_hold=on_hold,
        on_notice=notices.append,
    )
    result = streamer.run()
    assert result.ok, result
    # the door's hold was told as it came, once, though fabkit never asked for it
    assert len(notices) == 1
    assert "safety door is open" in notices[0]
    assert asked[0] == ("Door:1", None)
    assert asked[1][1] is not None, asked
    assert "safety door is still open" in asked[1][1]
    assert len(asked) == 2
    wait_idle(client)
    assert [t for t, _ in grbl.executed] == [clean_block("G0 Z5")] + [
        clean_block(m) for m in moves
    ]


def test_a_signal_during_the_wait_for_a_write_to_leave_is_not_a_lost_connection():
    # Ctrl-C (a feed hold) landing in tcdrain made send stop with "connection lost
    # (write failed: (4, 'Interrupted system call'))"; the bytes had been written
    import termios

    class Port:
        def __init__(self, interruptions):
            self.written, self.drains, self.left = [], 0, interruptions

        def write(self, data):
            self.written.append(data)

        def flush(self):
            self.drains += 1
            if self.left:
                self.left -= 1
                raise termios.error(4, "Interrupted system call")

    client = object.__new__(GrblClient)
    client.port = "/dev/pts/test"
    client._serial_errors = (OSError, termios.error)
    client._serial = Port(interruptions=2)
    client.write(b"G1 X1\n")
    assert client._serial.written == [b"G1 X1\n"]  # never sent twice
    assert client._serial.drains == 3
    client._serial = Port(interruptions=0)
    client._serial.flush = lambda: (_ for _ in ()).throw(termios.error(5, "I/O error"))
    with pytest.raises(ConnectionLostError, match="write failed"):
        client.write(b"G1 X2\n")  # any other failure is a lost port still


def test_a_controller_held_from_before_is_refused_before_its_settings_are_asked(
    connect, machine
):
    # GRBL lists no settings in a hold: the pre-flight waited 5 s for $$ and said
    # "no reply", where the controller was held with a job of an earlier session
    grbl, client = connect(speed=4.0)
    client.command("G91 G1 X-200 F600")
    client.write(b"!")
    deadline = time.monotonic() + DEADLINE_S
    while not grbl.state.startswith("Hold"):
        assert time.monotonic() < deadline
    started = time.monotonic()
    checked = preflight_job(client, machine, program(segments(5)))
    assert time.monotonic() - started < 2.0  # no wait for a $$ that never comes
    assert any("controller is in state Hold" in p for p in checked.problems)
    assert any("resume it (~, cycle start)" in p for p in checked.problems)


def test_status_reports_without_buffer_state_are_said_before_the_job(connect, machine):
    # GRBL's own default $10=1 has no Bf: the streamer's count of the receive buffer
    # cannot be checked, so a doubled ok went unnoticed until bytes were dropped
    _grbl, client = connect()
    assert isinstance(client.command("$10=1")[-1], Ok)
    checked = preflight_job(client, machine, program(segments(5)))
    assert checked.problems == []
    (note,) = [n for n in checked.notes if "Bf" in n]
    assert "$10=3" in note
    assert isinstance(client.command("$10=3")[-1], Ok)
    checked = preflight_job(client, machine, program(segments(5)))
    assert not [n for n in checked.notes if "Bf" in n]


def test_an_alarm_in_check_mode_asks_for_a_reset_before_the_unlock(connect, machine):
    # after a limit alarm GRBL answers nothing, not even $G, until a soft reset: the
    # pre-flight's $G after check mode timed out, hiding the alarm
    _grbl, client = connect(faults=Faults(alarm_at_line=8, alarm_code=2))
    checked = preflight_job(client, machine, program(segments(20)), check=True)
    (problem,) = [p for p in checked.problems if "ALARM:2" in p]
    assert "reset the controller (Ctrl-X), then unlock it with $X" in problem


def test_the_virtual_grbl_has_the_buffers_its_profile_gives(machine):
    # a grblHAL board's 1024 bytes and 35 blocks could not be rehearsed: the
    # virtual kept GRBL's 128 and 15, and send refused the profile's values
    with VirtualGrbl(machine, rx_buffer_bytes=1024, planner_blocks=35) as grbl:
        client = GrblClient(grbl.port, timeout_s=DEADLINE_S)
        try:
            (options,) = [r for r in client.command("$I") if hasattr(r, "rx_bytes")]
            status = client.status()
        finally:
            client.close()
    assert (options.blocks, options.rx_bytes) == (35, 1024)
    assert status.buffer_bytes == 1024
    assert status.buffer_blocks == 35


def test_a_refused_resume_move_has_nothing_queued_behind_it(connect, machine):
    # the preamble was streamed by character counting: when the controller refused
    # the move to the resume point, "M3 S12000" and the plunge were in its buffer
    # already, and the spindle started where the tool stood
    from fabkit.gcode.resume import resume_plan

    text = "\n".join(RESUME_JOB) + "\n"
    resume = resume_plan(text, 9, machine)
    move = next(p for p in resume.preamble if p.startswith("G0 X"))
    refused = clean_block(move)
    grbl, client = connect(faults=Faults(error_on_block=refused))
    result = stream(client, text, resume=resume)
    assert not result.ok
    assert "resume preamble" in str(result.error), result
    received = [r for r in grbl.received if not r.startswith("$")]
    after = received[received.index(refused) + 1 :]
    assert after in ([], ["M5M9"])  # nothing of the preamble, only the safe stop
    assert not any(r.startswith("M3") for r in received)


def test_giving_up_waits_for_the_hold_to_stop_the_machine_before_the_reset():
    # the reset came 0.2 s after the feed hold; from 1000 mm/min at 30 mm/s^2 the
    # axes decelerate for 0.56 s, and a reset before they stop loses the position
    from types import SimpleNamespace

    replies = iter(
        [
            parse_response("<Hold:1|MPos:10.000,0.000,0.000|FS:900,0>"),
            parse_response("ok"),  # a late reply: dropped, the stream being over
            parse_response("<Hold:1|MPos:12.000,0.000,0.000|FS:300,0>"),
            parse_response("<Hold:0|MPos:12.400,0.000,0.000|FS:0,0>"),
        ]
    )
    written = []
    client = SimpleNamespace(
        write=written.append, read_response=lambda until: next(replies, None)
    )
    streamer = SimpleNamespace(client=client, _last_line=7, _status=None, _wco=None)
    Streamer._settle_hold(streamer, 2.0)
    assert streamer._status.state is MachineState.HOLD
    assert streamer._status.sub_state == 0  # it returned on the machine stopped
    assert streamer._status.mpos[0] == pytest.approx(12.4)
    assert next(replies, None) is None  # and not before
    assert written
    assert set(written) == {b"?"}


def test_a_failed_write_says_so_once():
    # pyserial's own message starts "write failed:": the error read "write failed:
    # write failed: [Errno 5] ..."
    import serial

    class Port:
        def write(self, data):
            raise serial.SerialException("write failed: [Errno 5] Input/output error")

    client = GrblClient.__new__(GrblClient)
    client.port, client._serial = "/dev/ttyUSB0", Port()
    client._serial_errors = (serial.SerialException, OSError)
    with pytest.raises(ConnectionLostError) as lost:
        client.write(b"G0 X1\n")
    assert str(lost.value) == "/dev/ttyUSB0: write failed: [Errno 5] Input/output error"
