"""The streamer over a real pty with pyserial, against the virtual GRBL.

No test sleeps for a fixed time: each waits for replies, with a deadline.
"""

from __future__ import annotations

import time

import pytest

from fabkit.control.protocol import Alarm, MachineState, Ok, clean_block
from fabkit.control.stream import GrblClient, preflight, stream
from fabkit.control.virtual import Faults, VirtualGrbl
from fabkit.errors import ConnectionLostError
from fabkit.gcode.machine import load_machine

DEADLINE_S = 5.0


@pytest.fixture(scope="module")
def machine():
    return load_machine("generic-router-800")


@pytest.fixture
def connect(machine):
    """Start a virtual GRBL and connect: ``connect(**kwargs) -> (grbl, client)``."""
    opened = []

    def make(**kwargs):
        grbl = VirtualGrbl(machine, speed="instant", **kwargs).start()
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
        on_progress=lambda done, total: progress.append((done, total)),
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


def test_preflight_passes_a_good_job(connect, machine):
    _grbl, client = connect()
    assert preflight(client, machine, program(segments(50))) == []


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
