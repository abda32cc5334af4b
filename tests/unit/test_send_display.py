"""The live display of fabkit send: what it says of the machine's state."""

from __future__ import annotations

from fabkit.cli import _StreamDisplay
from fabkit.control.protocol import MachineState, Status
from fabkit.control.stream import Progress


def _progress(state, spindle=1000.0, overrides=None):
    return Progress(
        acked=10,
        total=10,
        line=10,
        elapsed_s=3.0,
        remaining_s=None,
        status=Status(state=state, spindle=spindle, feed=0.0),
        work_position=(1.0, 2.0, 0.0),
        overrides=overrides,
    )


def test_a_held_laser_is_said_to_be_off_whatever_s_it_reports():
    # GRBL reports the programmed S in a hold; in laser mode the beam is off
    held = _progress(MachineState.HOLD)
    assert "S1000 (laser off while held)" in _StreamDisplay(laser=True).describe(held)
    assert "laser off" not in _StreamDisplay(laser=False).describe(held)
    running = _progress(MachineState.RUN)
    assert "laser off" not in _StreamDisplay(laser=True).describe(running)


def test_overrides_are_shown_only_when_not_all_100(capsys):
    display = _StreamDisplay()
    assert "overrides" not in display.describe(
        _progress(MachineState.RUN, overrides=(100, 100, 100))
    )
    text = display.describe(_progress(MachineState.RUN, overrides=(120, 50, 100)))
    assert "overrides feed 120 % rapids 50 % spindle 100 %" in text
    display.finish(_progress(MachineState.IDLE, spindle=0.0))  # not a terminal here
    assert "send: done, " in capsys.readouterr().err
