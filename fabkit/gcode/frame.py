r"""The job's outline traced before it runs: the frame program of ``fabkit send --frame``.

Before the first cut an operator wants to see where the job will go on the sheet:
that it misses the clamps and the screws, and stays on the stock. The frame goes
once around the bounding box of every feed move of the job (cuts, plunges, arcs
with their bulges; not the rapids between them), in machine coordinates (``G53``),
so no work offset, G92 or leftover unit can shift it, at the program's own safe
height (the highest Z it reaches, or where the tool already is, if higher), with
the spindle or laser off. A program that never moves Z (a laser's) is framed at the
height the tool stands at.

It leaves the controller in ``G21 G90 G94 G0 M5``, the power-up modes, and its feed
rate set; the tool ends where it stood before the frame (the job's first move, and
every move of a G91 job such as a laser tool's "current position" one, starts
there: left at the box's corner, such a job would run that far from the box just
traced). ``fabkit send`` dry-runs and pre-flights the frame like any program, then
pre-flights the job again from where the frame left the tool.

Examples
--------
>>> from fabkit.gcode.machine import load_machine
>>> from fabkit.gcode.simulate import simulate
>>> machine = load_machine("generic-router-800")
>>> job = "G21 G90\nG0 Z5\nM3 S12000\nG0 X10 Y20\nG1 Z-1 F300\nG1 X60 F1200\n"
>>> job += "G3 X60 Y40 J10\nG0 Z5\nM5\n"  # a half circle out to X70
>>> frame = frame_program(simulate(job, machine), machine)
>>> [round(v, 2) for v in (*frame.work_low, *frame.work_high)]
[10.0, 20.0, 70.0, 40.0]
>>> print(frame.text, end="")  # machine mm: work zero at -795, -795; home above Z5
(fabkit frame: X10.000..70.000 Y20.000..40.000 in work coordinates)
G21 G90 G94
M5
G53 G0 Z0.000
G53 G0 X-785.000 Y-775.000
G53 G1 X-725.000 Y-775.000 F3000
G53 G1 X-725.000 Y-755.000
G53 G1 X-785.000 Y-755.000
G53 G1 X-785.000 Y-775.000
G53 G0 X0.000 Y0.000
G0
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fabkit.errors import InvalidInputError
from fabkit.gcode.machine import Machine
from fabkit.gcode.program import ARC, DWELL, RAPID
from fabkit.gcode.simulate import Simulation
from fabkit.gcode.verify import arc_points
from fabkit.gcode.writer import format_number

__all__ = ["FRAME_FEED_MM_MIN", "Frame", "frame_program"]

FRAME_FEED_MM_MIN = 3000.0
"""The trace's feed (or the machine's slower X or Y max rate): slow enough to watch."""

_ARC_ERROR_MM = 0.01  # the arcs' polylines lie on or outside them, this close


@dataclass(frozen=True)
class Frame:
    """A frame program and what it traces; machine coordinates unless named work.

    Attributes
    ----------
    text : str
        The program.
    low, high : tuple of float
        The box's corners (X, Y), machine mm.
    z_mm : float or None
        The machine Z of the trace; None when the job never moves Z (the tool
        stays at its height).
    work_low, work_high : tuple of float
        The same corners in the work coordinates the job starts in.
    """

    text: str
    low: tuple[float, float]
    high: tuple[float, float]
    z_mm: float | None
    work_low: tuple[float, float]
    work_high: tuple[float, float]

    def describe(self) -> str:
        """The box in work coordinates, for the operator."""
        (x0, y0), (x1, y1) = self.work_low, self.work_high
        return f"X{x0:.1f} to X{x1:.1f}, Y{y0:.1f} to Y{y1:.1f} in work coordinates"


def _feed_points(simulation: Simulation) -> np.ndarray:
    """Every point the tool passes on a feed move, (n, 3) machine mm."""
    points = []
    for motion in simulation.motion_list:
        if motion.kind in (RAPID, DWELL):
            continue
        if motion.kind == ARC:
            points.append(arc_points(motion, _ARC_ERROR_MM))
        else:
            points.append(np.array([motion.start, motion.end], dtype=np.float64))
    return np.concatenate(points) if points else np.zeros((0, 3))


def frame_program(
    simulation: Simulation, machine: Machine, *, feed_mm_min: float = FRAME_FEED_MM_MIN
) -> Frame:
    """The program that traces the box of ``simulation``'s feed moves once.

    Parameters
    ----------
    simulation : Simulation
        The job's dry run (from the controller's own offsets and position, as the
        pre-flight makes it), with its motions.
    machine : Machine
        The machine: the trace goes no faster than its X and Y max rates.
    feed_mm_min : float, optional
        The trace's feed.

    Raises
    ------
    InvalidInputError
        If the job has no feed move to frame.
    """
    points = _feed_points(simulation)
    if not len(points):
        raise InvalidInputError(
            "--frame: the program has no feed move (G1, G2, G3) to frame; send it "
            "without --frame"
        )
    low = points[:, :2].min(axis=0)
    high = points[:, :2].max(axis=0)
    motions = simulation.motion_list
    z_values = [simulation.start[2]] + [m.end[2] for m in motions]
    z = None
    if max(z_values) - min(z_values) > 1e-9:  # the job moves Z: at its safe height
        z = max(z_values)
    feed = min(feed_mm_min, *machine.max_rate_mm_min[:2])
    offset = np.asarray(simulation.work_offset[:2])
    work_low, work_high = low - offset, high - offset
    (x0, y0), (x1, y1) = low, high
    corners = [(x1, y0), (x1, y1), (x0, y1), (x0, y0)]
    lines = [
        f"(fabkit frame: X{work_low[0]:.3f}..{work_high[0]:.3f} "
        f"Y{work_low[1]:.3f}..{work_high[1]:.3f} in work coordinates)",
        "G21 G90 G94",
        "M5",
    ]
    if z is not None:
        lines.append(f"G53 G0 Z{z:.3f}")
    lines.append(f"G53 G0 X{x0:.3f} Y{y0:.3f}")
    for k, (x, y) in enumerate(corners):
        lines.append(
            f"G53 G1 X{x:.3f} Y{y:.3f}" + (f" F{format_number(feed)}" if k == 0 else "")
        )
    # back to where the tool stood: the job's moves were dry-run from there
    sx, sy, sz = (float(v) for v in simulation.start)
    lines.append(f"G53 G0 X{sx:.3f} Y{sy:.3f}")
    if z is not None and abs(sz - z) > 1e-9:
        lines.append(f"G53 G0 Z{sz:.3f}")  # down where it was, above its own XY
    lines.append("G0")  # the power-up motion mode again
    return Frame(
        text="\n".join(lines) + "\n",
        low=(float(x0), float(y0)),
        high=(float(x1), float(y1)),
        z_mm=None if z is None else float(z),
        work_low=(float(work_low[0]), float(work_low[1])),
        work_high=(float(work_high[0]), float(work_high[1])),
    )
