"""The frame of ``fabkit send --frame`` holds every feed move of the job, and no more."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings

from fabkit.errors import InvalidInputError
from fabkit.gcode.frame import frame_program
from fabkit.gcode.machine import load_machine
from fabkit.gcode.program import RAPID
from fabkit.gcode.simulate import simulate
from tests.property.test_resume_props import programs

MACHINE = load_machine("generic-router-800")
LASER = load_machine("diode-laser-400")
SLACK_MM = 0.02  # the frame's arc polylines lie within 0.01 mm outside the arcs,
# GRBL's chords within $12 (0.002 mm) inside them


def planned_feed_points(simulation) -> np.ndarray:
    """The ends of every planner block of a feed move: GRBL's own path, (n, 2)."""
    seg = simulation.plan.segments
    feed = np.array(
        [simulation.motion_list[i].kind != RAPID for i in seg.motion_indices.tolist()],
        dtype=bool,
    )
    return np.concatenate([seg.starts_mm[feed, :2], seg.ends_mm[feed, :2]])


@settings(max_examples=60, deadline=None)
@given(programs())
def test_the_frame_is_the_box_of_the_planned_feed_moves(lines):
    job = simulate("\n".join(lines) + "\n", MACHINE)
    if not job.ok:
        return  # a program GRBL would refuse is never framed (the pre-flight stops it)
    points = planned_feed_points(job)
    if not len(points):
        with pytest.raises(InvalidInputError, match="no feed move"):
            frame_program(job, MACHINE)
        return
    frame = frame_program(job, MACHINE)
    low, high = np.array(frame.low), np.array(frame.high)
    assert np.all(points >= low - 1e-6)
    assert np.all(points <= high + 1e-6)
    # and tight: every side touches the path
    assert np.allclose(points.min(axis=0), low, atol=SLACK_MM)
    assert np.allclose(points.max(axis=0), high, atol=SLACK_MM)
    traced = simulate(frame.text, MACHINE, start=job.start)
    assert traced.ok, traced.errors
    assert all(m.spindle == 0 for m in traced.motion_list)  # nothing cuts
    corners = {
        tuple(np.round(m.end[:2], 3)) for m in traced.motion_list if m.kind != RAPID
    }
    expected = {(x, y) for x in (low[0], high[0]) for y in (low[1], high[1])}
    assert corners == {tuple(np.round(c, 3)) for c in expected}
    # at the job's own safe height: the highest Z it reaches, or the start's
    highest = max(job.start[2], *(m.end[2] for m in job.motion_list))
    assert frame.z_mm == pytest.approx(highest)
    assert all(m.end[2] == pytest.approx(highest) for m in traced.motion_list)


def test_a_job_that_never_moves_z_is_framed_at_the_tools_height():
    job = "G21 G90\nM4 S0\nG0 X10 Y10\nG1 X50 Y10 S800 F3000\nG1 X50 Y40\nM5\n"
    frame = frame_program(simulate(job, LASER), LASER)
    assert frame.z_mm is None
    assert "Z" not in frame.text.split(")", 1)[1]  # no Z word after the comment
    assert (frame.work_low, frame.work_high) == ((10.0, 10.0), (50.0, 40.0))
    assert "M5" in frame.text.splitlines()  # the laser off whatever was left on


def test_the_frame_leaves_the_tool_where_a_g91_job_starts():
    # a laser tool's "current position" job: all G91, so it runs from wherever the
    # tool is; left at the box's corner by the frame, it ran 5 mm off what was traced
    job = "G21 G91\nM4\nG0 X5 Y5\nG1 X20 S600 F1500\n"
    job += "G1 Y20\nG1 X-20\nG1 Y-20\nM5\nG90\n"
    start = (100.0, 100.0, 0.0)
    sim = simulate(job, LASER, start=start)
    frame = frame_program(sim, LASER)
    traced = simulate(frame.text, LASER, start=start)
    assert traced.ok, traced.errors
    end = traced.motion_list[-1].end
    assert np.allclose(end, start)
    again = simulate(job, LASER, start=tuple(end))
    assert np.allclose(
        [m.end for m in again.motion_list], [m.end for m in sim.motion_list]
    )
