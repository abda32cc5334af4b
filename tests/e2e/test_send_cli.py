"""fabkit send against the virtual GRBL: pre-flight first, then every block once."""

from __future__ import annotations

import contextlib
import json
import re
import time

import numpy as np
import pytest

from fabkit.cli import main
from fabkit.control.protocol import clean_block
from fabkit.control.virtual import Faults, VirtualGrbl
from fabkit.gcode.interpreter import Interpreter
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import parse_line

MACHINE = load_machine("generic-router-800")


def program(n: int) -> str:
    lines = ["(test job)", "G21 G90 G17 G94", "G0 Z5", "M3 S12000", "G1 Z-1 F600"]
    lines += [f"X{10 + (k % 50) * 2:.3f} Y{10 + (k // 50) * 0.5:.3f}" for k in range(n)]
    return "\n".join([*lines, "G0 Z5", "M5", "M30"]) + "\n"


@pytest.fixture
def grbl():
    with VirtualGrbl(MACHINE, speed="instant") as vg:
        yield vg


def test_a_job_is_sent_once_in_order_and_logged(grbl, tmp_path, capsys):
    nc = tmp_path / "job.nc"
    text = program(600)
    nc.write_text(text)
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
    sent = [b for b in (clean_block(line) for line in text.splitlines()) if b]
    # every program block once, in order (the $ lines are the pre-flight's)
    program_lines = [r for r in grbl.received if not r.startswith("$")]
    assert program_lines == sent
    # and every block that moves the machine was executed, in order
    interpreter = Interpreter()
    moving = [b for b in sent if interpreter.execute(parse_line(b))]
    assert [line for line, _ in grbl.executed] == moving
    assert grbl.overflows == 0
    events = [
        json.loads(line)
        for line in nc.with_suffix(".log.jsonl").read_text().splitlines()
    ]
    assert events[0]["event"] == "start"
    assert events[0]["machine"] == "generic-router-800"
    assert events[1]["event"] == "preflight"
    assert events[1]["problems"] == []
    assert events[-1]["event"] == "done"
    acks = [e for e in events if e["event"] == "ack"]
    assert len(acks) == len([b for b in sent if b])
    assert "blocks acknowledged" in capsys.readouterr().out
    # a second attempt is appended, the first one's record kept
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
    again = [
        json.loads(x) for x in nc.with_suffix(".log.jsonl").read_text().splitlines()
    ]
    assert again[: len(events)] == events
    assert [e["event"] for e in again].count("start") == 2


def _refused(grbl, tmp_path, capsys, text: str, *extra: str) -> str:
    """Send ``text``: it must be refused (exit 3) with nothing moved; the message."""
    nc = tmp_path / "job.nc"
    nc.write_text(text)
    assert main(["send", str(nc), "--port", grbl.port, "--yes", *extra]) == 3
    assert grbl.executed == []  # nothing moved
    return capsys.readouterr().err


def test_a_program_that_fails_the_dry_run_is_refused_before_any_motion(
    grbl, tmp_path, capsys
):
    assert "line 3" in _refused(grbl, tmp_path, capsys, "G21 G90\nG0 X10\nG41 X5\n")


def test_a_work_zero_that_puts_the_job_outside_the_travel_is_refused(
    grbl, tmp_path, capsys
):
    from fabkit.control.stream import GrblClient

    # the operator zeroed G54 20 mm from the far corner; then fabkit send connects
    # again (no banner this time: the controller did not reset)
    with GrblClient(grbl.port) as client:
        client.command("G10 L2 P1 X-20 Y-20 Z-50")
    err = _refused(grbl, tmp_path, capsys, program(100))
    assert "from the controller's work offsets ($#: G54 at X-20 Y-20 Z-50" in err
    assert "outside the travel" in err


def test_a_program_with_utf8_comments_and_a_bom_is_sent(grbl, tmp_path, capsys):
    nc = tmp_path / "job.nc"
    text = program(20).replace("(test job)", "(Fräser Ø3 mm, Tiefe 1 mm)")
    nc.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
    sent = [b for b in (clean_block(line) for line in text.splitlines()) if b]
    assert [r for r in grbl.received if not r.startswith("$")] == sent
    assert "blocks acknowledged" in capsys.readouterr().out


@pytest.mark.parametrize("work_zero", [None, "G10 L2 P1 X-400 Y-400 Z-60"])
def test_a_program_made_for_another_machine_is_refused(
    grbl, tmp_path, capsys, work_zero
):
    # with G54 zeroed on the stock (not where the profile puts it) the dry run is
    # redone from the controller's offsets: the refusal went with the old dry run
    if work_zero is not None:
        from fabkit.control.stream import GrblClient

        with GrblClient(grbl.port) as client:
            client.command(work_zero)
    header = "(router desktop-router-300, tool 3.175 mm)\n"
    text = header + program(10)
    err = _refused(grbl, tmp_path, capsys, text, "--machine", "generic-router-800")
    assert "made for desktop-router-300, not generic-router-800" in err
    # without --machine the header's is taken, and this controller is not one
    err = _refused(grbl, tmp_path, capsys, text)
    assert "for desktop-router-300, as its header says" in err
    assert "desktop-router-300 expects" in err


@pytest.mark.parametrize(
    ("code", "way_out"),
    [(1, "home it again (fabkit send --home)"), (2, "unlock it ($X)")],
)
def test_an_alarm_mid_job_names_the_last_acknowledged_line(
    tmp_path, capsys, code, way_out
):
    # and the way out: after a limit alarm GRBL answers nothing until a reset, and
    # after a hard limit its position is no longer to be trusted
    faults = Faults(alarm_at_line=40, alarm_code=code)
    with VirtualGrbl(MACHINE, speed="instant", faults=faults) as vg:
        nc = tmp_path / "job.nc"
        nc.write_text(program(200))
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress
    assert err.startswith("fabkit: error: ")
    assert f"ALARM:{code}" in err
    assert "last acknowledged line" in err
    assert way_out in err


# ------------------------------------------------- Ctrl-C: hold, then choose


class _Reader:
    """Collects a child's stderr in a thread; ``wait_for(text)`` with a deadline."""

    def __init__(self, stream) -> None:
        import threading

        self.text = ""
        self._lock = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        while (
            chunk := stream.read1(4096) if hasattr(stream, "read1") else stream.read(1)
        ):
            with self._lock:
                self.text += chunk.decode("utf-8", "replace")
                self._lock.notify_all()

    def join(self) -> None:
        self._thread.join(10)

    def wait_for(self, predicate, timeout: float = 20.0) -> None:
        with self._lock:
            assert self._lock.wait_for(lambda: predicate(self.text), timeout), self.text


def long_program(n: int) -> str:
    lines = ["G21 G90 G94", "G0 Z5", "M3 S12000", "G1 Z-1 F600", "G1 X10 Y10 F6000"]
    for i in range(1, n + 1):
        row, k = divmod(i, 40)
        x = 10 + 5 * (k if row % 2 == 0 else 40 - k)
        lines.append(f"X{x:.1f} Y{10 + 5 * row:.1f}")
    return "\n".join([*lines, "G0 Z5", "M5", "M30"]) + "\n"


@contextlib.contextmanager
def _sending(tmp_path, stdin, program: str | None = None, **virtual):
    """``fabkit send`` of a job (160 moves unless ``program``) in a child process.

    The virtual GRBL runs at 20 times real speed, with ``virtual``'s settings.
    Yields (virtual GRBL, program path, child, its stderr as a :class:`_Reader`); the
    child's stdout is read to its end on leaving, into ``child.out``.
    """
    import subprocess
    import sys

    vg = VirtualGrbl(MACHINE, speed=20, **virtual).start()
    nc = tmp_path / "job.nc"
    nc.write_text(long_program(160) if program is None else program)
    child = subprocess.Popen(
        [sys.executable, "-m", "fabkit", "send", str(nc), "--port", vg.port, "--yes"],
        stdin=stdin,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        err = _Reader(child.stderr)
        yield vg, nc, child, err
        child.out = child.stdout.read().decode()  # until the child exits
        child.wait(timeout=30)
        err.join()
    finally:
        if child.poll() is None:
            child.kill()
        vg.stop()


def _interrupted_send(tmp_path, answer: str):
    import signal
    import subprocess

    with _sending(tmp_path, subprocess.PIPE) as (vg, nc, child, err):
        err.wait_for(lambda t: "send:  10." in t or "send:  2" in t)
        child.send_signal(signal.SIGINT)
        err.wait_for(lambda t: "[a]bort, then Enter: " in t)
        held_state = vg.state
        executed_at_hold = len(vg.executed)
        child.stdin.write(answer.encode() + b"\n")
        child.stdin.flush()
        child.stdin.close()
    return (
        vg,
        nc,
        child.returncode,
        child.out,
        err.text,
        held_state,
        executed_at_hold,
    )


def test_ctrl_c_holds_and_resume_finishes_the_job(tmp_path):
    vg, nc, code, out, err, held, _ = _interrupted_send(tmp_path, "r")
    assert held == "Hold:0", err
    assert code == 0, err
    assert "machine held after line" in err
    sent = [b for b in (clean_block(line) for line in nc.read_text().splitlines()) if b]
    assert [r for r in vg.received if not r.startswith("$")] == sent
    interpreter = Interpreter()
    moving = [b for b in sent if interpreter.execute(parse_line(b))]
    assert [line for line, _ in vg.executed] == moving
    events = [json.loads(x)["event"] for x in nc.with_suffix(".log.jsonl").open()]
    assert events.index("hold") < events.index("resume")
    assert "blocks acknowledged" in out


@pytest.mark.parametrize("at_question", [True, False])
def test_a_closed_terminal_aborts_with_the_spindle_off(tmp_path, at_question):
    # killed at the hold question (the terminal closed), send left the machine held,
    # spindle on, a buffer full of moves; now SIGHUP or SIGTERM holds and aborts
    import signal
    import subprocess

    with _sending(tmp_path, subprocess.PIPE) as (vg, nc, child, err):
        err.wait_for(lambda t: "send:  10." in t or "send:  2" in t)
        if at_question:
            child.send_signal(signal.SIGINT)
            err.wait_for(lambda t: "[a]bort, then Enter: " in t)
        child.send_signal(signal.SIGHUP if at_question else signal.SIGTERM)
        child.stdin.close()
    # a SIGTERM ends it as a shell reports one, 143 (it said 130, as for Ctrl-C)
    assert child.returncode == (130 if at_question else 143), err.text
    assert "aborted" in err.text
    assert "spindle switched off" in err.text
    assert vg.resets >= 1
    events = [json.loads(x)["event"] for x in nc.with_suffix(".log.jsonl").open()]
    assert "abort" in events
    assert "switch-off" in events


def test_ctrl_c_then_abort_resets_and_names_the_line_to_resume_from(tmp_path):
    vg, nc, code, _out, err, held, executed_at_hold = _interrupted_send(tmp_path, "a")
    assert held == "Hold:0", err
    assert code == 130, err
    assert "aborted" in err
    assert "spindle switched off" in err
    assert len(vg.executed) == executed_at_hold  # nothing moved after the hold
    assert "--resume-from" in err
    line = int(err.rsplit("--resume-from", 1)[1].split()[0])
    # the line named is the one whose move the tool stopped on
    import numpy as np

    from fabkit.gcode.simulate import simulate

    motion_list = simulate(nc.read_text(), MACHINE).motion_list
    # never past the move that had not run to its end when the machine held (resuming
    # from a later line would skip it)
    moving_lines = sorted({m.line for m in motion_list})
    assert line <= moving_lines[executed_at_hold]
    motions = [m for m in motion_list if m.line == line]
    assert motions
    p = np.array(vg.position_mm)
    a, b = np.array(motions[0].start), np.array(motions[-1].end)
    t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0, 1)
    assert np.linalg.norm(a + t * (b - a) - p) < 0.01


@pytest.mark.parametrize("answer", ["r", "a"])
def test_ctrl_c_during_a_probe_holds_it_and_the_answer_finishes_or_stops_it(
    tmp_path, answer
):
    # the probe creeps 15 mm down to a plate at machine Z -65 (10 mm stock, 5 mm plate):
    # Ctrl-C while it moves holds it there; resumed, it touches and the job runs on
    # from the zero it set; aborted, nothing after it runs and the hint names it
    import signal
    import subprocess

    lines = ["G21 G90", "G0 X50 Y50 Z30", "G38.2 Z0 F30", "G92 Z5", "G0 Z10"]
    lines += ["M3 S12000", "G1 Z-1 F300", "G1 X60 F600", "G0 Z10", "M5", "M30"]
    program = "\n".join(lines) + "\n"
    with _sending(
        tmp_path, subprocess.PIPE, program, stock_mm=10.0, touch_plate_mm=5.0
    ) as (vg, nc, child, err):
        deadline = time.monotonic() + 20
        # on the probe move: the rapid down to Z30 (machine -50) is done
        while not (vg.state == "Run" and vg.position_mm[2] < -50.5):
            assert time.monotonic() < deadline, err.text
            time.sleep(0.01)
        child.send_signal(signal.SIGINT)
        err.wait_for(lambda t: "[a]bort, then Enter: " in t)
        held_z = vg.position_mm[2]
        held = vg.state
        child.stdin.write(answer.encode() + b"\n")
        child.stdin.flush()
        child.stdin.close()
    assert held == "Hold:0", err.text
    # held on the way down, above the plate: the tip had not reached it
    assert -65.0 < held_z < -50.0 - 0.1, held_z
    events = [json.loads(x) for x in nc.with_suffix(".log.jsonl").open()]
    kinds = [e["event"] for e in events]
    if answer == "r":
        assert child.returncode == 0, err.text
        assert "line 3: the probe touched at machine" in err.text, err.text
        (probe,) = [e for e in events if e["event"] == "probe"]
        assert probe["touched"]
        assert probe["mpos"][2] == pytest.approx(-65.0)
        # each line once, in order; the cut ran 1 mm under the plate's zero
        assert [r for r in vg.received if not r.startswith("$")] == [
            clean_block(x) for x in lines
        ]
        cut = [m for text, ms in vg.executed if text == "G1Z-1F300" for m in ms]
        assert cut[-1].end[2] == pytest.approx(-65.0 - 5.0 - 1.0)
        assert kinds.index("hold") < kinds.index("resume") < kinds.index("probe")
    else:
        assert child.returncode == 130, err.text
        assert "aborted" in err.text
        assert vg.resets >= 1
        # nothing after the probe reached the controller, and the resume is the probe
        assert "G92Z5" not in vg.received
        assert "--resume-from 3" in err.text, err.text
        assert "probe" not in kinds


def test_keys_on_the_terminal_override_the_feed_and_a_hold_still_asks(tmp_path):
    # stdin a terminal: keys act at once (no Enter), the hold question takes a line
    import os
    import signal

    keyboard, side = os.openpty()
    try:
        with _sending(tmp_path, side) as (vg, nc, child, err):
            os.close(side)
            err.wait_for(lambda t: "keys while it runs" in t and "send:  10." in t)
            os.write(keyboard, b"+++r")
            err.wait_for(lambda t: "overrides feed 130 % rapids 50 %" in t)
            child.send_signal(signal.SIGINT)
            err.wait_for(lambda t: "[a]bort, then Enter: " in t)
            os.write(keyboard, b"r\n")
    finally:
        os.close(keyboard)
    assert child.returncode == 0, err.text
    assert vg.overrides == (130, 50, 100)
    events = [json.loads(x) for x in nc.with_suffix(".log.jsonl").open()]
    names = [e["command"] for e in events if e["event"] == "override"]
    assert names == ["feed +10 %"] * 3 + ["rapids 50 %"]  # the "r" answer is no key
    kinds = [e["event"] for e in events]
    assert kinds.index("hold") < kinds.index("resume")
    sent = [b for b in (clean_block(line) for line in nc.read_text().splitlines()) if b]
    assert [r for r in vg.received if not r.startswith("$")] == sent
    assert "blocks acknowledged" in child.out


def test_frame_traces_the_jobs_box_spindle_off_then_sends_the_job(
    grbl, tmp_path, capsys
):
    nc = tmp_path / "job.nc"
    text = program(200).replace("G0 Z5\n", "G0 Z5\nG0 X10 Y10\n", 1)
    nc.write_text(text)
    assert main(["send", str(nc), "--port", grbl.port, "--frame", "--yes"]) == 0
    out, err = capsys.readouterr()
    assert "framed" in out
    assert "blocks acknowledged" in out
    job = [b for b in (clean_block(line) for line in text.splitlines()) if b]
    received = [r for r in grbl.received if not r.startswith("$")]
    frame, sent = received[: -len(job)], received[-len(job) :]
    assert sent == job  # the whole job after the frame, once, in order
    assert frame[0] == "G21G90G94"
    assert frame[-1] == "G0"
    # the frame's moves go round the box of the job's feed moves, nothing switched on
    origin = np.array(MACHINE.work_origin_mm)
    traced = [m for line, ms in grbl.executed if line in frame for m in ms]
    assert all(m.spindle == 0 for m in traced)
    corners = {
        tuple(np.round(np.array(m.end[:2]) - origin[:2], 3)) for m in traced[-5:-1]
    }
    # then back where the tool stood (homed: machine zero), where the job starts
    assert np.allclose(traced[-1].end, (0.0, 0.0, 0.0))
    xs = [10 + (k % 50) * 2 for k in range(200)]
    ys = [10 + (k // 50) * 0.5 for k in range(200)]
    box = {(x, y) for x in (min(xs), max(xs)) for y in (min(ys), max(ys))}
    assert corners == box
    # at the job's safe height, or the tool's if higher: homed, it is at the top
    assert {m.end[2] for m in traced} == {0.0}
    # the frame's display ends where the frame left the tool, not at its last answer
    done = [line for line in err.splitlines() if line.startswith("send: done")]
    assert len(done) == 2, err  # the frame's, then the job's
    x, y, z = traced[-1].end
    assert f"MPos {x:.2f},{y:.2f},{z:.2f}" in done[0]
    events = [json.loads(x) for x in nc.with_suffix(".log.jsonl").open()]
    kinds = [e["event"] for e in events]
    # pre-flighted again from where the frame left the tool, before the job
    assert kinds.index("frame") < len(kinds) - 1 - kinds[::-1].index("preflight")
    assert kinds.count("preflight") == 2


def test_frame_of_a_job_without_feed_moves_is_one_line(grbl, tmp_path, capsys):
    nc = tmp_path / "job.nc"
    nc.write_text("G21 G90\nG0 X10 Y10\nG0 X20\n")
    assert main(["send", str(nc), "--port", grbl.port, "--frame", "--yes"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "--frame: the program has no feed move" in err[0]
    assert not [r for r in grbl.received if not r.startswith("$")]  # nothing moved


def test_check_runs_the_program_in_check_mode_before_sending_it(grbl, tmp_path, capsys):
    nc = tmp_path / "job.nc"
    text = program(100)
    nc.write_text(text)
    assert main(["send", str(nc), "--port", grbl.port, "--yes", "--check"]) == 0
    assert "check mode found no error" in capsys.readouterr().out
    sent = [b for b in (clean_block(line) for line in text.splitlines()) if b]
    assert grbl.received.count("$C") == 2  # entered, and left again
    program_lines = [r for r in grbl.received if not r.startswith("$")]
    assert program_lines == sent + sent  # the check pass, then the job
    interpreter = Interpreter()
    moving = [b for b in sent if interpreter.execute(parse_line(b))]
    assert [line for line, _ in grbl.executed] == moving  # moved once


def test_resume_from_sends_the_preamble_then_the_rest(grbl, tmp_path, capsys):
    nc = tmp_path / "job.nc"
    text = long_program(100)
    nc.write_text(text)
    start = 60
    assert (
        main(
            ["send", str(nc), "--port", grbl.port, "--yes", "--resume-from", str(start)]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert f"resuming {nc} at line {start}" in out
    rest = [clean_block(line) for line in text.splitlines()[start - 1 :]]
    rest[0] = "G1" + rest[0]  # its modal G1 written out: the preamble ends in G1
    received = [r for r in grbl.received if not r.startswith("$")]
    assert received[-len(rest) :] == rest
    preamble = received[: -len(rest)]
    assert preamble[0].startswith("G21G90G94")
    assert "M3S12000" in preamble
    assert any(p.startswith("G4P") for p in preamble)  # the spindle spins up first


@pytest.mark.parametrize("soft_limits", [True, False])
def test_a_resume_rises_only_as_high_as_the_job_in_the_controllers_own_frame(
    tmp_path, capsys, soft_limits
):
    # a program that goes home in Z first (G28 G91 Z0, as CAM posts write it), G54
    # zeroed on 6 mm stock: the preamble rose to the program's top in the profile's
    # G54, 6 mm above the machine's travel (ALARM:2; without soft limits, the end stop)
    text = "G21 G90 G17 G94\nG28 G91 Z0\nG90\nG0 X10 Y10\nG0 Z5\nM3 S10000\n"
    text += "G1 Z-1 F300\nG1 X50 F1000\nG1 Y50\nG0 Z5\nM5\nM30\n"
    nc = tmp_path / "job.nc"
    nc.write_text(text)
    with VirtualGrbl(MACHINE, speed="instant", stock_mm=6.0) as vg:
        if not soft_limits:
            from fabkit.control.stream import GrblClient

            with GrblClient(vg.port) as client:
                client.command("$20=0")
        argv = ["send", str(nc), "--port", vg.port, "--yes", "--resume-from", "9"]
        assert main(argv) == 0, capsys.readouterr().err
        moves = [m for _, ms in vg.executed for m in ms]
    low, high = MACHINE.machine_bounds
    assert moves
    for m in moves:
        inside = zip(m.end, low, high, strict=True)
        assert all(lo - 1e-6 <= v <= hi + 1e-6 for v, lo, hi in inside), m
    # up to the program's own top (its G28: machine Z 0), across, down, then line 9
    assert max(m.end[2] for m in moves) == pytest.approx(0.0, abs=1e-6)
    assert "G0 Z74.000" in capsys.readouterr().out  # work Z, G54 on the stock


def test_a_resume_sets_again_the_work_zeros_the_lines_before_it_set(grbl, tmp_path):
    # G10 L2 P2 before the line: the preamble selected G55 and trusted whatever zero
    # the controller held for it (machine zero on a fresh one: ALARM:2)
    from fabkit.gcode.resume import resume_plan

    text = "G21 G90\nG0 Z5\nG10 L2 P2 X-700 Y-700 Z-80\nG55\nG0 X10 Y10\n"
    text += "M3 S9000\nG1 Z-1 F300\nG1 X20\nM5\nM30\n"
    plan = resume_plan(text, 8, MACHINE)
    assert "G10 L2 P2 X-700.000 Y-700.000 Z-80.000" in plan.preamble
    assert plan.preamble.index("G10 L2 P2 X-700.000 Y-700.000 Z-80.000") == 1
    nc = tmp_path / "job.nc"
    nc.write_text(text)
    argv = ["send", str(nc), "--port", grbl.port, "--yes", "--resume-from", "8"]
    assert main(argv) == 0
    moves = [m for _, ms in grbl.executed for m in ms]
    assert moves[-1].end[:2] == pytest.approx((-680.0, -690.0))  # X20 Y10 in G55


def test_a_resume_after_a_g10_l20_from_an_unknown_position_is_refused():
    from fabkit.errors import InvalidInputError
    from fabkit.gcode.resume import resume_plan

    text = "G21 G90\nG10 L20 P1 X0 Y0\nG0 Z5\nG0 X10 Y10\nM3 S9000\nG1 Z-1 F300\n"
    text += "G1 X20\nM30\n"
    with pytest.raises(InvalidInputError, match="line 2 sets a work zero with G10 L20"):
        resume_plan(text, 7, MACHINE)
    moved_first = text.replace(
        "G10 L20 P1 X0 Y0\nG0 Z5\nG0 X10 Y10\n", "G0 X10 Y10 Z5\nG10 L20 P1 X0 Y0\n"
    )
    assert resume_plan(moved_first, 6, MACHINE).line == 6


def test_a_resumed_dry_run_names_the_preamble_block_that_fails():
    from fabkit.control.stream import _controller_frames, _resume_problems
    from fabkit.gcode.interpreter import ModalState
    from fabkit.gcode.resume import Resume

    text = "G21 G90\nG0 Z5\nG1 X10 F300\nM30\n"
    bad = Resume(line=3, preamble=("G21 G90 G94 G17 G54", "G0 X900"))
    frames = _controller_frames({}, MACHINE, False)
    found = _resume_problems(text, bad, MACHINE, frames, (0.0, 0.0, 0.0), ModalState())
    assert found
    assert found[0].startswith("--resume-from 3: the resume preamble's 'G0 X900': ")
    assert "outside the travel" in found[0]


def test_resume_from_past_the_end_is_one_line(grbl, tmp_path, capsys):
    nc = tmp_path / "job.nc"
    nc.write_text(program(10))
    assert (
        main(["send", str(nc), "--port", grbl.port, "--yes", "--resume-from", "999"])
        == 1
    )
    err = capsys.readouterr().err
    assert "resume from line 999" in err
    assert len(err.strip().splitlines()) == 1
    assert grbl.executed == []


def _answered_send(tmp_path, program: str, answer: str):
    """``fabkit send`` of ``program`` in a child process, ``answer`` typed at its prompt.

    Returns the virtual GRBL (instant) and the finished child.
    """
    import subprocess
    import sys

    vg = VirtualGrbl(MACHINE, speed="instant").start()
    nc = tmp_path / "job.nc"
    nc.write_text(program)
    try:
        run = subprocess.run(
            [
                sys.executable,
                "-m",
                "fabkit",
                "send",
                str(nc),
                "--port",
                vg.port,
                "--yes",
            ],
            input=answer + "\n",
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
    finally:
        vg.stop()
    return vg, run


def test_a_program_pause_is_named_and_resumed_from_the_prompt(tmp_path):
    vg, run = _answered_send(
        tmp_path,
        "G21 G90 G94\nG0 Z5\nM5\nM0 (change the bit)\nM3 S12000\nG0 X20\nM5\n",
        "r",
    )
    assert run.returncode == 0, run.stderr
    # with what the pause is for: GRBL shows no comment, the prompt has to
    assert "program paused by M0 on line 4 (change the bit)" in run.stderr
    assert [line for line, _ in vg.executed] == ["G0Z5", "G0X20"]


def test_an_abort_at_a_pause_resumes_from_the_m0(tmp_path):
    # GRBL holds at M0 only once every move before it has run: the tool stands at
    # the end of line 4, which had been named as "answered but not run to its end"
    _, run = _answered_send(
        tmp_path,
        "G21 G90 G94\nG0 Z5\nG0 X10 Y10\nG0 Z10\nM5\nM0\nM3 S12000\nG0 X20\nM5\n",
        "a",
    )
    assert run.returncode == 130, run.stderr
    assert "paused by M0 on line 6, every line before it had run" in run.stderr
    assert "continue with --resume-from 6" in run.stderr
    assert "not run to their end" not in run.stderr


def test_a_pause_is_named_with_the_comments_at_its_m0():
    from fabkit.cli import _pause_comments

    # a CAM post's tool change: the comments on the lines right above the M0
    text = "G0 Z10\nM5\n(T2 D=3.175 - flat end mill)\n(MSG, put in T2)\nM0\nM3\n"
    assert _pause_comments(text, 5) == "T2 D=3.175 - flat end mill; put in T2"
    assert _pause_comments("G0 Z10\nM0 ; clamp the sheet\n", 2) == "clamp the sheet"
    # a comment above a line of code is that line's, not the pause's
    assert _pause_comments("(rough pass)\nG0 Z10\nM0\n", 3) == ""


def test_the_port_defaults_to_the_machine_profiles(grbl, tmp_path, capsys):
    import re

    text = MACHINE.path.read_text()
    mine = tmp_path / "my-router.toml"
    mine.write_text(re.sub(r'(?m)^port = "[^"]*"', f'port = "{grbl.port}"', text))
    nc = tmp_path / "job.nc"
    nc.write_text(program(20))
    assert main(["send", str(nc), "--machine", str(mine), "--yes"]) == 0
    assert "blocks acknowledged" in capsys.readouterr().out
    # a profile that names no port: one line asking for --port
    mine.write_text(re.sub(r'(?m)^port = "[^"]*"', 'port = ""', text))
    assert main(["send", str(nc), "--machine", str(mine), "--yes"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "names no [connection] port; give --port" in err[0]


def test_no_answer_at_the_prompt_sends_nothing(grbl, tmp_path, capsys, monkeypatch):
    import io

    nc = tmp_path / "job.nc"
    nc.write_text(program(10))
    monkeypatch.setattr("sys.stdin", io.StringIO(""))  # stdin at its end: EOF
    assert main(["send", str(nc), "--port", grbl.port]) == 3
    assert grbl.executed == []
    captured = capsys.readouterr()
    assert "not sent" in captured.out
    assert "Traceback" not in captured.err


def test_the_dry_runs_warnings_are_shown_before_the_job_goes(grbl, tmp_path, capsys):
    nc = tmp_path / "job.nc"
    # a block-delete line: GRBL runs it, a sender with block delete on would not
    nc.write_text(program(10).replace("G0 Z5\nM5", "G0 Z5\n/G0 X20\nM5"))
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
    err = capsys.readouterr().err
    assert f"fabkit: warning: {nc}: line " in err
    assert "'/' (block delete)" in err  # the path holds a '/' too


def test_a_port_another_sender_holds_is_busy(grbl, tmp_path, capsys):
    from fabkit.control.stream import GrblClient

    nc = tmp_path / "job.nc"
    nc.write_text(program(10))
    with GrblClient(grbl.port):
        assert main(["send", str(nc), "--port", grbl.port, "--yes"]) != 0
    err = capsys.readouterr().err
    assert "the port is busy: another program has it open" in err
    assert grbl.executed == []


@pytest.mark.parametrize(
    "fault",
    [
        Faults(alarm_at_line=60),  # the hint came from a status up to 0.2 s old
        Faults(disconnect_after=60),  # the hint was missing: only the last answer
    ],
    ids=["alarm", "lost"],
)
def test_a_stop_mid_job_names_the_line_the_tool_was_on(tmp_path, capsys, fault):
    from fabkit.gcode.simulate import simulate

    text = program(200)
    nc = tmp_path / "job.nc"
    nc.write_text(text)
    with VirtualGrbl(MACHINE, speed=10.0, faults=fault) as vg:
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 1
        where = np.array(vg.position_mm)  # machine mm, where the alarm stopped it
    err = capsys.readouterr().err
    # a lost link leaves the controller running what it holds: where it was seen
    found = re.search(r"(?:the tool stopped|had the tool) on line (\d+)", err)
    assert found, err
    stopped = int(found[1])
    assert f"--resume-from {stopped}" in err
    if fault.disconnect_after is not None and "had the tool on line" in err:
        # a report older than the last answer: where the tool was seen, and that it
        # may have gone on (when the last report came after it, it stopped there)
        assert "it may have gone on with what the controller held" in err
    last = int(re.search(r"last acknowledged line (\d+)", err)[1])
    assert stopped <= last
    # the line named is a move of the program that had started when it stopped
    moves = [m for m in simulate(text, MACHINE).motion_list if m.line == stopped]
    assert moves
    if fault.alarm_at_line is not None:  # stopped at once: on the move named
        a, b = np.array(moves[0].start), np.array(moves[0].end)
        t = np.clip((where - a) @ (b - a) / max((b - a) @ (b - a), 1e-12), 0, 1)
        assert np.linalg.norm(a + t * (b - a) - where) < 0.05, (stopped, where)


def test_a_controller_reporting_inches_is_followed_in_mm(tmp_path, capsys):
    # $13=1: GRBL reports positions in inches and feeds in inch/min; the display
    # and the stop hint read them as such (17.4 "mm" found no line to resume from)
    from fabkit.control.stream import GrblClient

    text = program(200)
    nc = tmp_path / "job.nc"
    nc.write_text(text)
    with VirtualGrbl(MACHINE, speed=10.0, faults=Faults(alarm_at_line=60)) as vg:
        with GrblClient(vg.port) as client:
            client.command("$13=1")
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 1
    err = capsys.readouterr().err
    # the program's F600 mm/min (as reported to 0.1 inch/min), not 23.6 inch/min
    assert re.search(r" F(59[5-9]|60[0-5]) ", err), err
    found = re.search(r"the tool stopped on line (\d+)", err)
    assert found, err
    assert f"--resume-from {found[1]}" in err


def test_a_board_that_comes_up_locked_is_homed_with_home(tmp_path, capsys, monkeypatch):
    # homing on ($22=1) and GRBL's power-up lock: Alarm until $H; an Arduino resets
    # when the port opens, so homing it with another program first cannot help
    import io
    import json

    nc = tmp_path / "job.nc"
    nc.write_text(program(10))
    with VirtualGrbl(MACHINE, homing_lock=True) as vg:
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 3
        err = capsys.readouterr().err
        assert "controller is in Alarm" in err
        assert "fabkit send --home" in err
        assert vg.executed == []
        # --home without --yes asks first; no answer homes nothing
        monkeypatch.setattr("sys.stdin", io.StringIO(""))
        assert main(["send", str(nc), "--port", vg.port, "--home"]) == 3
        assert "not homed, not sent" in capsys.readouterr().out
        assert "$H" not in vg.received
        assert main(["send", str(nc), "--port", vg.port, "--home", "--yes"]) == 0
        out = capsys.readouterr().out
        assert "homed generic-router-800" in out
        assert "blocks acknowledged" in out
        assert vg.received.count("$H") == 1
        assert vg.executed
    events = [json.loads(x) for x in nc.with_suffix(".log.jsonl").open()]
    (home,) = [e for e in events if e["event"] == "home"]
    assert home["reply"] == "ok"


def test_home_with_homing_off_is_refused_in_one_line(tmp_path, capsys):
    from fabkit.control.stream import GrblClient

    nc = tmp_path / "job.nc"
    nc.write_text(program(10))
    with VirtualGrbl(MACHINE) as vg:
        with GrblClient(vg.port) as client:
            client.command("$22=0")
        assert main(["send", str(nc), "--port", vg.port, "--home", "--yes"]) == 3
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert "--home: $H got error:5" in err[0]
        assert "homing is off on the controller ($22=0)" in err[0]
        assert vg.executed == []


def test_homing_off_is_said_before_the_job_goes(grbl, tmp_path, capsys):
    from fabkit.control.stream import GrblClient

    with GrblClient(grbl.port) as client:
        client.command("$22=0")
    nc = tmp_path / "job.nc"
    nc.write_text(program(10))
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
    assert "homing is off on the controller ($22=0)" in capsys.readouterr().err
    with GrblClient(grbl.port) as client:
        client.command("$22=1")
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
    assert "homing is off" not in capsys.readouterr().err


def test_soft_limits_off_is_said_before_the_job_goes(grbl, tmp_path, capsys):
    from fabkit.control.stream import GrblClient

    nc = tmp_path / "job.nc"
    nc.write_text(program(10))
    try:
        for value, said in (("0", True), ("1", False)):
            with GrblClient(grbl.port) as client:
                client.command(f"$20={value}")
            assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
            err = capsys.readouterr().err
            assert ("soft limits are off on the controller ($20=0)" in err) is said
    finally:
        with GrblClient(grbl.port) as client:
            client.command("$20=1")


@pytest.mark.parametrize("speed", ["instant", 20.0])
def test_a_refused_line_is_never_skipped_by_the_resume_hint(tmp_path, capsys, speed):
    """GRBL runs nothing of a line it answers with an error, and goes on with the
    lines after it: the hint named a line past the refused one (from where the tool
    ended up), and resuming there would never cut it."""
    lines = ["G21 G90 G17", "G0 X10 Y10 Z5", "M3 S10000", "G1 Z-1 F300"]
    lines += ["G1 X20 F600", "G1 Y20", "G1 X30", "G1 Y30", "G1 X40", "G1 Y40"]
    text = "\n".join([*lines, "G0 Z5", "M5", "M30"]) + "\n"
    nc = tmp_path / "job.nc"
    nc.write_text(text)
    faults = Faults(error_on_block="G1Y30")  # line 8
    with VirtualGrbl(MACHINE, speed=speed, faults=faults) as vg:
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 1
    err = capsys.readouterr().err
    assert "line 8: 'G1 Y30': error:33" in err, err
    resume = int(re.search(r"--resume-from (\d+)", err)[1])
    assert resume <= 8, err
    if resume == 8:
        assert "line 8 did not run" in err


def test_a_stop_before_any_wco_finds_the_line_from_the_controllers_g54(
    tmp_path, capsys
):
    from fabkit.control.stream import GrblClient

    # the operator zeroed at the sheet's corner (not the profile's G54); the job
    # stops before a status report carried WCO: the tool's work position is from
    # the controller's G54, as the dry run is, so the hint still names the line
    lines = ["G21 G90 G17", "G0 X10 Y10 Z5", "M3 S10000", "G1 Z-1 F300"]
    lines += ["G1 X20 F600", "G1 Y20", "G1 X30", "G1 Y30", "G1 X40", "G1 Y40"]
    nc = tmp_path / "job.nc"
    nc.write_text("\n".join([*lines, "G0 Z5", "M5", "M30"]) + "\n")
    faults = Faults(error_on_block="G1Y30")
    with VirtualGrbl(MACHINE, speed=20.0, faults=faults) as vg:
        with GrblClient(vg.port) as client:
            client.command("G10 L2 P1 X-700 Y-600 Z-80")
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 1
    err = capsys.readouterr().err
    assert "on none of the last" not in err, err
    assert int(re.search(r"--resume-from (\d+)", err)[1]) <= 8, err


def test_a_failed_probe_names_the_probe_line_to_resume_from(tmp_path, capsys):
    # GRBL answers G38.2 only once it has run: when it ends without touching
    # (ALARM:5) the tool is at the end of the unanswered line, which the hint, on
    # answered lines only, found on none of them
    text = "G21 G90\nG0 X10 Y10 Z5\nG38.2 Z-5 F100\nG0 Z5\nG0 X20\nM30\n"
    nc = tmp_path / "probe.nc"
    nc.write_text(text)
    with VirtualGrbl(MACHINE, speed=50.0) as vg:
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 1
    err = capsys.readouterr().err
    assert "ALARM:5" in err, err
    assert "last acknowledged line 2" in err, err
    assert "the tool stopped on line 3: continue with --resume-from 3" in err, err


def test_a_touch_plate_program_runs_and_says_where_the_probe_touched(tmp_path, capsys):
    # zeroing Z on a touch plate: probe down onto it, then G92 Z<its thickness>. The
    # probe is told to go far (30 mm into the stock), so the dry run, which takes it
    # to its end, has the cut out of the travel; it fits for a touch on the plate
    stock, plate = 18.0, 19.05
    lines = ["G21 G90", "G0 X50 Y50 Z30", "G38.2 Z-30 F300", f"G92 Z{plate}"]
    lines += ["G0 Z5", "M3 S12000", "G1 Z-2 F300", "G1 X80 F600", "G0 Z5", "M5", "M30"]
    nc = tmp_path / "plate.nc"
    nc.write_text("\n".join(lines) + "\n")
    top = -80.0 + stock + plate  # the plate's top, machine Z
    with VirtualGrbl(
        MACHINE, speed="instant", stock_mm=stock, touch_plate_mm=plate
    ) as vg:
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 0
        executed = vg.executed
    err = capsys.readouterr().err
    assert f"line 3: the probe touched at machine X-745.000 Y-745.000 Z{top:.3f}" in err
    assert "fits the travel if the probe touches between machine Z" in err
    moving = [x for x in lines if x.startswith(("G0", "G1", "G38"))]
    # each once, in order (as sent: without spaces)
    assert [text for text, _ in executed] == [clean_block(x) for x in moving]
    (probe,) = executed[1][1]
    assert probe.end[2] == pytest.approx(top)  # it stopped on the plate
    cut = executed[3][1][0]  # G1 Z-2: 2 mm into the stock, under the plate
    assert cut.end[2] == pytest.approx(-80.0 + stock - 2.0)
    log = [json.loads(x) for x in nc.with_suffix(".log.jsonl").read_text().splitlines()]
    (event,) = [e for e in log if e["event"] == "probe"]
    assert event["line"] == 3
    assert event["touched"]
    assert event["mpos"][2] == pytest.approx(top)


def test_check_mode_is_not_asked_for_a_program_that_fits_only_for_a_touch(
    tmp_path, capsys
):
    # GRBL's check mode runs no probe cycle: the probe goes to its end and the cut
    # from the zero set there trips a soft limit (ALARM:2, then a reset); refused
    # before $C, saying so
    lines = ["G21 G90", "G0 X50 Y50 Z30", "G38.2 Z-15 F300", "G92 Z5", "G0 Z5"]
    lines += ["M3 S12000", "G1 Z-20 F300", "G1 X80 F600", "G0 Z5", "M5", "M30"]
    nc = tmp_path / "plate.nc"
    nc.write_text("\n".join(lines) + "\n")
    with VirtualGrbl(MACHINE, speed="instant", touch_plate_mm=5.0) as vg:
        args = ["send", str(nc), "--port", vg.port, "--yes", "--check"]
        assert main(args) == 3
        received = list(vg.received)
        assert main(args[:-1]) == 0  # without --check it runs: the touch fits
    err = capsys.readouterr().err
    assert "--check cannot run this program" in err, err
    assert "line 7 leaves the travel" in err, err
    assert "$C" not in received


@pytest.mark.parametrize(
    ("probe", "expected"),
    [
        # the plate's top is at machine Z -75; the cut 25 mm below the zero fits the
        # travel (-100) only for a touch at -70 or higher
        ("G38.2 Z-15 F300", "touched at machine X-745.000 Y-745.000 Z-75.000"),
        # a probe that stops short of the plate finds nothing: the zero is wrong
        ("G38.3 Z10 F300", "found nothing"),
    ],
)
def test_send_stops_after_a_probe_whose_touch_the_program_does_not_fit(
    tmp_path, capsys, probe, expected
):
    lines = ["G21 G90", "G0 X50 Y50 Z30", probe, "G92 Z5", "G0 Z5", "M3 S12000"]
    lines += ["G1 Z-25 F300", "G1 X80 F600", "G0 Z5", "M5", "M30"]
    nc = tmp_path / "plate.nc"
    nc.write_text("\n".join(lines) + "\n")
    with VirtualGrbl(MACHINE, speed="instant", touch_plate_mm=5.0) as vg:
        vg.settings[20] = 0.0  # soft limits off: nothing but fabkit would stop it
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 1
        received = list(vg.received)
    err = capsys.readouterr().err
    assert expected in err, err
    assert "nothing after it was sent" in err, err
    assert "last acknowledged line 3" in err, err
    # the controller never got a line after the probe
    assert clean_block(probe) in received
    assert "G92Z5" not in received
    if "G38.2" in probe:
        assert "fit for a touch between machine Z -70.000 .. " in err, err


def test_an_interrupted_homing_cycle_is_stopped_by_a_soft_reset(
    tmp_path, capsys, monkeypatch
):
    # Ctrl-C during --home printed "interrupted" and left the cycle running: GRBL's
    # homing heeds no feed hold, only a soft reset
    from fabkit.control.stream import GrblClient

    nc = tmp_path / "job.nc"
    nc.write_text(program(10))

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(GrblClient, "home", interrupted)
    with VirtualGrbl(MACHINE, homing_lock=True) as vg:
        before = vg.resets
        assert main(["send", str(nc), "--port", vg.port, "--home", "--yes"]) == 130
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert "soft reset" in err[0]
        assert "not sent" in err[0]
        deadline = time.monotonic() + 5.0
        while vg.resets == before and time.monotonic() < deadline:
            time.sleep(0.01)
        assert vg.resets == before + 1
        assert vg.executed == []


def test_an_incremental_program_beyond_the_travel_asks_for_no_option_send_lacks(
    grbl, tmp_path, capsys
):
    # the refusal told the user to "give the tool's position with --start", an
    # option of simulate's that send does not have
    nc = tmp_path / "g91.nc"
    nc.write_text("G21 G91\nG0 X400\nG0 X400\nG0 X400\nM30\n")
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 3
    err = capsys.readouterr().err
    assert "travel" in err
    assert "--start" not in err
    assert grbl.executed == []


def test_a_resume_of_a_program_that_changed_since_it_was_sent_is_refused(
    grbl, tmp_path, capsys
):
    nc = tmp_path / "job.nc"
    nc.write_text(long_program(100))
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
    events = nc.with_suffix(".log.jsonl").read_text().splitlines()
    assert json.loads(events[0])["sha256"]
    # the same file resumes; written again (another nest, say), its lines are others
    resume = ["send", str(nc), "--port", grbl.port, "--yes", "--resume-from", "60"]
    assert main(resume) == 0
    capsys.readouterr()
    nc.write_text(long_program(120))
    received = len(grbl.received)
    assert main(resume) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "is not the one its job log job.log.jsonl last sent" in err
    assert len(grbl.received) == received  # refused before it connected
    # a log cut short mid-line by a dying attempt is read past
    with nc.with_suffix(".log.jsonl").open("a") as log:
        log.write('{"t": 1, "event": "st')
    assert main(resume) == 1


def test_a_cut_far_below_the_spoilboard_is_refused(grbl, tmp_path, capsys):
    from fabkit.control.stream import GrblClient

    # a program from another CAM tool, zeroed on 6 mm stock: Z-15 is 9 mm into the
    # spoilboard, inside the travel, so only the spoilboard's top tells
    with GrblClient(grbl.port) as client:
        client.command("G10 L2 P1 X-795 Y-795 Z-74")
    text = "G21 G90\nG0 X10 Y10 Z5\nM3 S10000\nG1 Z-15 F300\nG1 X50\nG0 Z5\nM5\nM30\n"
    err = _refused(grbl, tmp_path, capsys, text)
    assert "line 4" in err, err
    assert "9.000 mm below the spoilboard's top" in err, err
    # a through cut (0.3 mm into it) goes, and so does its resume, whose dry run on
    # the profile alone (Z0 on the spoilboard, as if unzeroed) is not the one that counts
    through = text.replace("Z-15", "Z-6.3")
    nc = tmp_path / "through.nc"
    nc.write_text(through)
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0, (
        capsys.readouterr()
    )
    deep = tmp_path / "deep.nc"
    deep.write_text(text.replace("Z-15", "Z-5"))
    resume = ["send", str(deep), "--port", grbl.port, "--yes", "--resume-from", "5"]
    assert main(resume) == 0, capsys.readouterr().err
