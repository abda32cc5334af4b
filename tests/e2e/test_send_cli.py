"""fabkit send against the virtual GRBL: pre-flight first, then every block once."""

from __future__ import annotations

import json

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
    assert events[0]["event"] == "preflight"
    assert events[0]["problems"] == []
    acks = [e for e in events if e["event"] == "ack"]
    assert len(acks) == len([b for b in sent if b])
    assert "blocks acknowledged" in capsys.readouterr().out


def test_a_program_that_fails_the_dry_run_is_refused_before_any_motion(
    grbl, tmp_path, capsys
):
    nc = tmp_path / "bad.nc"
    nc.write_text("G21 G90\nG0 X10\nG41 X5\n")
    assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 3
    assert "line 3" in capsys.readouterr().err
    assert grbl.executed == []


def test_an_alarm_mid_job_names_the_last_acknowledged_line(tmp_path, capsys):
    with VirtualGrbl(MACHINE, speed="instant", faults=Faults(alarm_at_line=40)) as vg:
        nc = tmp_path / "job.nc"
        nc.write_text(program(200))
        assert main(["send", str(nc), "--port", vg.port, "--yes"]) == 1
    err = capsys.readouterr().err
    assert "ALARM:" in err
    assert "last acknowledged line" in err
