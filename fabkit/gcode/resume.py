r"""Resuming a program part-way: the blocks that put the machine where line N expects it.

A job that stopped (a broken bit, an alarm, a lost connection, an abort) is continued
from a line chosen by the operator. Line N assumes what the lines before it set up: the
units and distance mode, the work coordinate system, the plane, the spindle or laser
and its S, the coolant, the feed rate, the motion mode, and where the tool is. The
preamble restores all of it, in the order a machinist would:

1. modes in mm and absolute (``G21 G90 G94``), the plane and the work coordinate system
   line N expects;
2. up to the program's own safe height (the highest Z it ever reaches);
3. across to above the point line N starts from;
4. spindle (with the longer of the profile's spin-up and the program's own dwell
   after its M3) or laser and its S, and coolant;
5. down into the material as fast as the program last went down (a ramp at the
   cutting feed: its Z rate, a fraction of the feed);
6. back to the program's own units, distance mode, feed mode and feed rate.

The first block from line N that moves by a modal motion mode (an ``X.. Y..`` block
after a ``G2`` line, say) is sent with its motion word written out, since the preamble
has left the controller in ``G1``. G92 and tool-length offsets are not restored: a
program that sets one before line N is refused.

Examples
--------
>>> from fabkit.gcode.machine import load_machine
>>> program = "G21 G90\nG0 Z5\nM3 S12000\nG0 X10 Y10\nG1 Z-2 F300\nG1 X50 F1200\nX90\n"
>>> r = resume_plan(program, 7, load_machine("generic-router-800"))
>>> r.line, r.position_mm
(7, (50.0, 10.0, -2.0))
>>> print("\n".join(r.preamble))
G21 G90 G94 G17 G54
G0 Z5.000
G0 X50.000 Y10.000
M3 S12000
G4 P5
G1 Z-2.000 F300
F1200
>>> r.replaced
{7: 'G1 X90'}
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from fabkit.errors import GCodeError, InvalidInputError
from fabkit.gcode.interpreter import COORDINATE_SYSTEMS, Interpreter
from fabkit.gcode.machine import Machine
from fabkit.gcode.parser import parse_line, program_lines
from fabkit.gcode.program import ARC, PROBE, Block, Motion, g_name
from fabkit.gcode.verify import arc_points

__all__ = ["LINE_AT_WITHIN_MM", "Resume", "line_at", "resume_plan"]

_MOTION_G = frozenset({0, 10, 20, 30, 382, 383, 384, 385, 800})
"""Group 1: the motion modes (times ten)."""
_AXIS_CONSUMERS = frozenset({100, 280, 300, 920, 281, 301})
"""Non-modal G-codes whose axis words are not a move in the motion mode."""
_TOL_MM = 1e-6
_MM_PER_INCH = 25.4


@dataclass(frozen=True, slots=True, kw_only=True)
class Resume:
    """How to continue a program from a line.

    Attributes
    ----------
    line : int
        The program line streaming continues from (the first block at or after the
        line asked for).
    preamble : tuple of str
        Blocks to send before it.
    replaced : mapping of int to str
        Program lines to send in another form (an implicit motion mode written out).
    position_mm : (3,) float
        The work position line ``line`` starts from, mm.
    safe_z_mm : float
        The height the preamble travels at (work Z), mm.
    """

    line: int
    preamble: tuple[str, ...]
    replaced: Mapping[int, str] = field(default_factory=dict)
    position_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    safe_z_mm: float = 0.0

    def text_of(self, number: int, line: str) -> str:
        """Program line ``number`` as it is to be sent (``line`` as written)."""
        return self.replaced.get(number, line)

    def sent(self, lines: Sequence[str]) -> list[tuple[int | None, str]]:
        """What goes to the controller, in order: (program line or None, text).

        ``lines`` are the program's (:func:`~fabkit.gcode.parser.program_lines`).
        The preamble's lines (None), then the program's from :attr:`line` on, each
        as :meth:`text_of` gives it: the stream and its dry run read this one list.
        """
        out: list[tuple[int | None, str]] = [(None, b) for b in self.preamble]
        for number in range(self.line, len(lines) + 1):
            out.append((number, self.text_of(number, lines[number - 1])))
        return out


def _not_run(number: int, err: GCodeError) -> InvalidInputError:
    return InvalidInputError(
        f"line {number}: {err}; the program must pass the dry run before a resume"
    )


def _block(text: str, number: int) -> Block:
    try:
        return parse_line(text, number)
    except GCodeError as err:
        raise _not_run(number, err) from None


def _is_empty(block: Block) -> bool:
    return not (block.g or block.m or block.words)


_OTHER_START_MM = (-1.25, -2.5, -0.75)
"""Another start for the lines before the resume point: where the position there
moves with it, the resume cannot know it (machine mm, inside any travel)."""


def resume_plan(
    text: str,
    line: int,
    machine: Machine,
    *,
    laser_mode: bool | None = None,
    work_offsets: Mapping[int, Sequence[float]] | None = None,
    g28: Sequence[float] | None = None,
    g30: Sequence[float] | None = None,
) -> Resume:
    """The preamble and the line to continue ``text`` from line ``line``.

    Parameters
    ----------
    text : str
        The whole program.
    line : int
        1-based line to resume from; comment and blank lines move it to the next block.
    machine : Machine
        The profile (its work origin, spindle spin-up and laser mode).
    laser_mode : bool, optional
        The controller's $32; by default the profile's.
    work_offsets, g28, g30 : optional
        The controller's G54-G59 zeros (keys 540 ... 590, machine mm) and its stored
        G28 and G30 positions; by default the profile's G54 and machine zero. The
        safe height is the highest machine Z the program reaches, so the preamble's
        rise is right only in the frame the controller really has: from the
        profile's G54 on a controller zeroed on the stock, a program whose G28
        goes to the top rose past it (ALARM:2, or the end stop without soft limits).

    Returns
    -------
    Resume

    Raises
    ------
    InvalidInputError
        If ``line`` is outside the program, no block follows it, a line before it
        fails to run, or a G92 or tool-length offset is in effect there.
    """
    lines = program_lines(text)
    if not 1 <= line <= len(lines):
        raise InvalidInputError(
            f"resume from line {line}: the program has lines 1 to {len(lines)}"
        )
    blocks = [_block(t, n) for n, t in enumerate(lines, start=1)]
    start = next((b.line for b in blocks[line - 1 :] if not _is_empty(b)), None)
    if start is None:
        raise InvalidInputError(
            f"resume from line {line}: no block follows it (only comments or blank "
            "lines); nothing is left to run"
        )
    laser = machine.is_laser if laser_mode is None else bool(laser_mode)
    initial = {540: tuple(machine.work_origin_mm)} if work_offsets is None else {}
    initial.update(work_offsets or {})
    homes = {
        key: tuple(map(float, value))
        for key, value in (("g28_position", g28), ("g30_position", g30))
        if value is not None
    }
    it = Interpreter(
        laser_mode=laser,
        work_offsets=initial,
        **homes,
    )
    # the same lines from another start, beside the dry run's (see ``drifted``)
    shifted = Interpreter(
        laser_mode=laser,
        work_offsets=initial,
        machine_position=_OTHER_START_MM,
        **homes,
    )
    first = it.state.work_offsets
    highest = -float("inf")
    plunge_mm_min = 0.0
    moved_z = False
    moved = [False, False, False]  # the axes a move before the line took somewhere
    probed = [0, 0, 0]  # per axis, the last probe line before the line that moved it
    spin_dwell_s = 0.0  # the program's own wait after it starts the spindle
    spun_up = False  # the block before switched the spindle on or changed its speed
    state = it.state
    for block in blocks:
        if block.line == start:
            state = it.state
        before = it.modal
        try:
            motions = it.execute(block)
        except GCodeError as err:
            if block.line < start:
                raise _not_run(block.line, err) from None
            break  # a later error is the dry run's business, not the preamble's
        if block.line < start:
            with contextlib.suppress(GCodeError):  # the dry run's pass names them
                shifted.execute(block)
        if block.line < start and not _is_empty(block):
            if spun_up and 40 in block.g:
                spin_dwell_s = max(spin_dwell_s, block.word("P") or 0.0)
            after = it.modal
            spun_up = after.spindle in (3, 4) and (
                before.spindle != after.spindle
                or before.spindle_speed != after.spindle_speed
            )
        if block.line < start and 100 in block.g and block.word("L") == 20:
            unknown = [
                a
                for k, a in enumerate("XYZ")
                if block.word(a) is not None and not moved[k]
            ]
            touched = [
                (a, probed[k])
                for k, a in enumerate("XYZ")
                if block.word(a) is not None and probed[k]
            ]
            if touched:
                axis, at = touched[0]
                raise InvalidInputError(
                    f"resume from line {start}: line {block.line} sets a work zero "
                    f"with G10 L20 where the probe on line {at} stopped on {axis}, "
                    "which a resume cannot know (setting it again from the program "
                    "would put it where the probe ends without a touch); resume from "
                    f"line {at} or before, to probe again"
                )
            if unknown:
                raise InvalidInputError(
                    f"resume from line {start}: line {block.line} sets a work zero "
                    f"with G10 L20 from where the tool stood on {', '.join(unknown)}, "
                    "which no move before it set and a resume cannot know; resume "
                    "from a line before it"
                )
        if block.line < start:
            for m in motions:
                for axis in range(3):
                    moved[axis] |= abs(m.end[axis] - m.start[axis]) > _TOL_MM
                    if m.kind == PROBE and abs(m.end[axis] - m.start[axis]) > _TOL_MM:
                        probed[axis] = block.line
        for m in motions:
            highest = max(highest, m.end[2])  # where the program goes, not the start
            moved_z |= abs(m.end[2] - m.start[2]) > _TOL_MM
            if (
                block.line < start
                and m.kind == "linear"
                and m.end[2] < m.start[2] - _TOL_MM
            ):
                # how fast Z went down: a ramp at the cutting feed descends at a
                # fraction of it, and the preamble's plunge is straight down
                drop = m.start[2] - m.end[2]
                length = math.dist(m.start, m.end)
                plunge_mm_min = m.feed_mm_min * drop / length
    # where line N starts must not depend on where the job started: after G91 moves
    # (a laser tool's "current position" job) it does, and the dry run's start
    # (machine zero) is not where the stopped job began; the preamble went there
    drifted = [
        a
        for a, here, there, done in zip(
            "XYZ", state.work_position, shifted.work_position, moved, strict=True
        )
        if done and abs(here - there) > _TOL_MM
    ]
    if drifted:
        raise InvalidInputError(
            f"resume from line {start}: where it starts on {', '.join(drifted)} "
            "depends on where the job started (its moves before it are relative, "
            "G91), which a resume cannot know; resume from a line before the first "
            "relative move, or write the program in absolute coordinates (G90)"
        )
    if any(abs(v) > _TOL_MM for v in state.g92_offset) or (
        abs(state.tool_length_offset) > _TOL_MM
    ):
        raise InvalidInputError(
            f"resume from line {start}: a G92 or tool-length offset is in effect "
            "there, and a resume does not restore it; resume from a line before the "
            "offset is set"
        )
    modal = state.modal
    offset = tuple(
        mp - wp
        for mp, wp in zip(state.machine_position, state.work_position, strict=True)
    )
    x, y, z = state.work_position
    safe_z = max(highest - offset[2], z) if moved_z else z
    preamble = [f"G21 G90 G94 {g_name(modal.plane)} {g_name(modal.coord_system)}"]
    # work zeros the lines before set (G10 L2 / L20): set again, as the lines before
    # left them (G10 L2 takes machine mm, after the G21 above)
    for code, zero in state.work_offsets.items():
        if any(abs(a - b) > _TOL_MM for a, b in zip(zero, first[code], strict=True)):
            number = COORDINATE_SYSTEMS.index(code) + 1
            axes = " ".join(f"{a}{v:.3f}" for a, v in zip("XYZ", zero, strict=True))
            preamble.append(f"G10 L2 P{number} {axes}")
    # an axis no move before the line took anywhere is where the operator left it,
    # and the program's own moves take it on from there: going to the dry run's
    # start on it (machine zero) was a soft-limit alarm with G54 on the stock
    if not moved[2]:
        safe_z = z
    elif safe_z > z + _TOL_MM or moved_z:
        preamble.append(f"G0 Z{safe_z:.3f}")
    across = " ".join(
        f"{a}{v:.3f}"
        for a, v, done in zip("XY", (x, y), moved[:2], strict=True)
        if done
    )
    if across:
        preamble.append(f"G0 {across}")
    if modal.spindle in (3, 4):
        preamble.append(f"M{modal.spindle} S{modal.spindle_speed:g}")
        # the machine's spin-up, or the program's own dwell after its M3 (a material
        # may ask for a longer one), whichever is longer
        machine_s = machine.spindle.spin_up_s if machine.spindle is not None else 0.0
        spin_up_s = max(machine_s, spin_dwell_s)
        if not laser and spin_up_s > 0:
            preamble.append(f"G4 P{spin_up_s:g}")
    if modal.coolant in (7, 8):
        preamble.append(f"M{modal.coolant}")
    if safe_z > z + _TOL_MM:
        feed = plunge_mm_min or (modal.feed_rate if modal.feed_mode == 940 else 0.0)
        preamble.append(f"G1 Z{z:.3f} F{feed:g}" if feed > 0 else f"G0 Z{z:.3f}")
    restore = []
    if modal.units == 200:
        restore.append("G20")
    if modal.distance == 910:
        restore.append("G91")
    if modal.feed_mode == 930:
        restore.append("G93")
    elif modal.feed_rate > 0:
        scale = _MM_PER_INCH if modal.units == 200 else 1.0
        restore.append(f"F{modal.feed_rate / scale:g}")
    if modal.spindle not in (3, 4) and modal.spindle_speed > 0:
        restore.append(f"S{modal.spindle_speed:g}")  # for a later M3 without S
    if restore:
        preamble.append(" ".join(restore))
    return Resume(
        line=start,
        preamble=tuple(preamble),
        replaced=_explicit_motion(blocks[start - 1 :], modal.motion),
        position_mm=(x, y, z),
        safe_z_mm=safe_z,
    )


def _explicit_motion(blocks: list[Block], motion: int) -> dict[int, str]:
    """The first block that moves in the modal ``motion``, with its G word written."""
    if motion == 800:
        return {}
    for block in blocks:
        if _MOTION_G.intersection(block.g):
            return {}
        moves = any(k in "XYZ" for k, _ in block.words)
        if moves and not _AXIS_CONSUMERS.intersection(block.g):
            return {block.line: f"{g_name(motion)} {block.text.strip()}"}
    return {}


LINE_AT_WITHIN_MM = 0.5
"""How near a move the tool must be for :func:`line_at` to name its line (GRBL
reports 0.001 mm; its arcs stray up to 0.002 mm from the curve)."""


def line_at(
    motions: Sequence[Motion],
    position_mm: Sequence[float],
    *,
    work_offset_mm: Sequence[float] = (0.0, 0.0, 0.0),
    last_line: int | None = None,
    window: int = 64,
    within_mm: float = LINE_AT_WITHIN_MM,
) -> int | None:
    """The program line whose move the tool stopped on: the line to resume from.

    For the hint after a stopped job: the controller holds up to a planner's worth
    of acknowledged lines that have not run yet, so the last acknowledged line is
    not where the tool is. The search looks at the ``window`` motions up to
    ``last_line`` (a planner's worth: every motion before them has run to its end;
    arcs along their curve, cut into segments within 0.01 mm) for the one nearest to
    ``position_mm``. Where several pass as near (a plunge and the retract above the
    same point, the start and end of a closed lap), the earliest wins: resuming there
    runs again what may have run, never skips what may not have.

    Parameters
    ----------
    motions : sequence of Motion
        The program's motions (``Simulation.motion_list``), machine coordinates, as
        simulated from where the job really started.
    position_mm : (3,) float
        Where the tool is, work coordinates, mm.
    work_offset_mm : (3,) float, optional
        Machine position of the work zero the motions were simulated with.
    last_line : int, optional
        Only motions of lines up to this one.
    window : int, optional
        How many motions back to look: the controller's planner blocks plus the one
        it runs.
    within_mm : float, optional
        The tool must be this near a move for its line to count.

    Returns
    -------
    int or None
        The line; None without motions, or when no move of the window passes within
        ``within_mm`` of the tool (the position tells nothing then).

    Examples
    --------
    >>> from fabkit.gcode.program import Motion
    >>> ms = [Motion(line=n, kind="linear", start=(x, 0.0, 0.0), end=(x + 10, 0.0, 0.0),
    ...              feed_mm_min=600) for n, x in ((3, 0.0), (4, 10.0), (5, 20.0))]
    >>> line_at(ms, (14.0, 0.2, 0.0))
    4
    >>> line_at(ms, (14.0, 5.0, 0.0)) is None  # 5 mm off every move
    True
    """
    chosen = [m for m in motions if last_line is None or m.line <= last_line]
    chosen = chosen[-window:]
    if not chosen:
        return None
    p = np.asarray(position_mm, float) + np.asarray(work_offset_mm, float)
    # every move as segments: a straight move is one, an arc is cut into short ones
    starts, ends, owners = [], [], []
    for k, m in enumerate(chosen):
        if m.kind == ARC and m.centre is not None:
            points = arc_points(m, _ARC_ERROR_MM)
        else:
            points = np.array([m.start, m.end], float)
        starts.append(points[:-1])
        ends.append(points[1:])
        owners.append(np.full(len(points) - 1, k))
    a, b = np.concatenate(starts), np.concatenate(ends)
    owner = np.concatenate(owners)
    d = b - a
    length_sq = np.einsum("ij,ij->i", d, d)
    t = np.where(
        length_sq > 0, np.einsum("ij,ij->i", p - a, d) / np.maximum(length_sq, 1e-30), 0
    )
    nearest = a + np.clip(t, 0.0, 1.0)[:, None] * d
    distance = np.full(len(chosen), np.inf)
    np.minimum.at(distance, owner, np.linalg.norm(nearest - p, axis=1))
    closest = float(distance.min())
    if closest > within_mm:
        return None
    # the earliest of the equally near (within the arcs' segment error)
    k = int(np.flatnonzero(distance <= closest + 2 * _ARC_ERROR_MM)[0])
    return chosen[k].line


_ARC_ERROR_MM = 0.01
"""How far the segments :func:`line_at` cuts an arc into may stray from it."""
