"""Dry run: a G-code program checked and timed against a machine profile.

:func:`simulate` parses and interprets a program the way GRBL 1.1 would (every line
GRBL rejects is an error with its line number and GRBL's error number), times it with
GRBL's motion model (:mod:`fabkit.gcode.planner`), and checks it against the machine:

errors
    a line GRBL rejects; a move that leaves the machine's travel (machine coordinates,
    with the profile's G54 origin as the work offset).

Warnings
--------
    a feed move below the stock surface (work Z < 0) with the spindle off (routers);
    a rapid below the stock surface; the laser on during G0 when the controller is not
    in laser mode (it then stays on while moving fast); a feed above what the moving
    axes allow (GRBL quietly slows down to their max rates); a spindle speed or laser
    power above S max (on the line of the S word in force: S is modal).

Warnings of one kind are reported once, with the first line and how many more lines
have the same problem, so a program with a systematic mistake stays readable.

Lengths, extents and the travel and surface checks follow the path the machine
takes, arcs as the chords the planner cuts them into. They are computed with array
operations over all motions and planned segments at once, not motion by motion.
"""

from __future__ import annotations

import re
from array import array
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from itertools import chain
from operator import attrgetter

import numpy as np

from fabkit.errors import counted
from fabkit.gcode.interpreter import ModalState, interpret
from fabkit.gcode.machine import Machine
from fabkit.gcode.parser import iter_blocks, outside_comments, program_lines
from fabkit.gcode.planner import CHUNK_BLOCKS, Plan, plan
from fabkit.gcode.program import ARC, DWELL, LINEAR, PROBE, RAPID, Block, Motion

__all__ = [
    "NO_AIR_NOTE",
    "Finding",
    "Simulation",
    "made_for",
    "operator_notes",
    "simulate",
    "stock_of",
    "stock_work_zero",
    "tool_of",
]

SURFACE_TOL_MM = 1e-6
"""How far below work Z = 0 a point must be to count as below the stock surface."""

SPOILBOARD_TOL_MM = 1.0
"""How far a router's feed move may go below the spoilboard's top (the profile's
work_origin_mm Z, machine) before it is named: a through cut's breakthrough goes
0.2-0.3 mm into it, a surfacing pass about as much."""

MAX_LISTED = 20
"""Errors listed one by one before the rest are only counted."""


@dataclass(frozen=True)
class Finding:
    """An error or warning: where (1-based line), what, and how often it recurs."""

    line: int
    message: str
    code: int | None = None
    more: int = 0  # further lines with the same problem
    kind: str = ""  # what the dry run checked ("travel-x-max", "below-spoilboard", ...)

    @property
    def of_frames(self) -> bool:
        """Whether it depends on where the work zeros are (travel, spoilboard)."""
        return self.kind.startswith("travel-") or self.kind == "below-spoilboard"

    def __str__(self) -> str:
        tail = f" (and {counted(self.more, 'more line')})" if self.more else ""
        return f"line {self.line}: {self.message}{tail}"


@dataclass(frozen=True)
class Simulation:
    """What a dry run found; lengths in mm, time in s, extents (low, high) (3,) mm."""

    machine: str
    laser_mode: bool
    lines: int
    motions: int
    time_s: float
    cut_mm: float
    feed_mm: float
    rapid_mm: float
    work_extents: tuple[np.ndarray, np.ndarray] | None
    machine_extents: tuple[np.ndarray, np.ndarray] | None
    all_errors: tuple[Finding, ...]
    """Every error, in line order (each line GRBL would refuse is one; travel errors
    stay one per axis and side, counted in ``more``)."""
    warnings: tuple[Finding, ...]
    motion_list: tuple[Motion, ...] = field(repr=False, default=())
    plan: Plan | None = field(repr=False, default=None)
    work_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Machine position the program started from (machine zero: home)."""
    operator_notes: tuple[str, ...] = ()
    """What the program's header asks of the operator (:func:`operator_notes`)."""
    arc_tolerance_mm: float = 0.002
    """The machine's $12: GRBL cuts arcs as chords this close to them."""
    link_wait_s: float = 0.0
    """Of ``time_s``, what the machine waits for lines to arrive over the serial link:
    a line takes its bytes / (baud / 10) to arrive, so a motion quicker than that
    waits (short raster blocks at high feeds; see :func:`_link_floor_s`)."""
    motion_times_s: np.ndarray | None = field(repr=False, default=None)
    """(motions,) s: each motion's time, the planner's or its lines' over the link,
    whichever is longer; they add up to ``time_s``."""
    touch_ranges: Mapping[int, tuple[tuple[float, ...], tuple[float, ...]]] = field(
        default_factory=dict
    )
    """Per probe line whose stop a later zero (G92, G10 L20) rests on: the first and
    the last touch point along the probe move, machine mm, for which every move from
    that zero lies inside the travel (the dry run takes the probe to its end; ``send``
    checks where it really touched against this before it sends the next line)."""

    @cached_property
    def errors(self) -> tuple[Finding, ...]:
        """The first :data:`MAX_LISTED` errors, the last counting the rest in ``more``."""
        found = self.all_errors
        if len(found) <= MAX_LISTED:
            return found
        last = found[MAX_LISTED - 1]
        rest = len(found) - MAX_LISTED
        return (
            *found[: MAX_LISTED - 1],
            Finding(last.line, last.message, last.code, last.more + rest, last.kind),
        )

    @property
    def ok(self) -> bool:
        """No errors (warnings allowed)."""
        return not self.errors

    def to_json(self) -> dict:
        """A JSON-ready summary (no per-motion data)."""

        def box(b):
            return None if b is None else {"min": b[0].tolist(), "max": b[1].tolist()}

        def findings(fs):
            return [
                {"line": f.line, "message": f.message, "code": f.code, "more": f.more}
                for f in fs
            ]

        return {
            "machine": self.machine,
            "laser_mode": self.laser_mode,
            "lines": self.lines,
            "motions": self.motions,
            "time_s": self.time_s,
            "link_wait_s": self.link_wait_s,
            "cut_mm": self.cut_mm,
            "feed_mm": self.feed_mm,
            "rapid_mm": self.rapid_mm,
            "start_mm": list(self.start),
            "work_extents_mm": box(self.work_extents),
            "machine_extents_mm": box(self.machine_extents),
            "errors": findings(self.all_errors),  # none left out
            "warnings": findings(self.warnings),
            "operator_notes": list(self.operator_notes),
            "ok": self.ok,
        }


class _Collector:
    """Findings grouped by kind: the first line of each kind, and a count."""

    def __init__(self) -> None:
        self.first: dict[str, Finding] = {}
        self.count: dict[str, int] = {}

    def add(
        self,
        kind: str,
        line: int,
        message: str,
        code: int | None = None,
        times: int = 1,
    ) -> None:
        """Record ``times`` lines with problem ``kind``, the first of them at ``line``."""
        if kind not in self.first:
            self.first[kind] = Finding(line, message, code)
            self.count[kind] = times - 1
        else:
            self.count[kind] += times

    def findings(self) -> tuple[Finding, ...]:
        out = [
            Finding(f.line, f.message, f.code, self.count[k], k)
            for k, f in self.first.items()
        ]
        return tuple(sorted(out, key=lambda f: f.line))


@dataclass(frozen=True, eq=False, kw_only=True)
class _MotionTable:
    """The motions as arrays, one row per motion (``n`` rows).

    ``kinds`` holds the kind strings (:data:`~fabkit.gcode.program.RAPID`, ...);
    ``starts`` and ``ends`` are each motion's own (n, 3) float machine mm.
    """

    lines: np.ndarray
    kinds: np.ndarray
    spindles: np.ndarray
    powers: np.ndarray
    feeds_mm_min: np.ndarray
    lasers: np.ndarray
    floods: np.ndarray
    dwells_s: np.ndarray
    starts: np.ndarray
    ends: np.ndarray

    @classmethod
    def of(cls, motions: Sequence[Motion]) -> _MotionTable:
        """The table of ``motions``."""
        n = len(motions)

        def column(name, dtype):
            return np.fromiter(map(attrgetter(name), motions), dtype, n)

        def points(name):
            values = chain.from_iterable(map(attrgetter(name), motions))
            return np.fromiter(values, np.float64, 3 * n).reshape(n, 3)

        return cls(
            lines=column("line", np.int64),
            kinds=np.array([m.kind for m in motions], dtype=str),
            spindles=column("spindle", np.int64),
            powers=column("power", np.float64),
            feeds_mm_min=column("feed_mm_min", np.float64),
            lasers=column("laser", np.bool_),
            floods=column("flood", np.bool_),
            dwells_s=column("dwell_s", np.float64),
            starts=points("start"),
            ends=points("end"),
        )


@dataclass(frozen=True, eq=False, kw_only=True)
class _Paths:
    """The polyline of every motion, flattened (``n`` motions, ``p`` points).

    Motion ``k`` runs from ``starts[k]`` through ``points[offsets[k]:offsets[k + 1]]``
    (at least one point): the ends of its planned segments (the chords of an arc), or
    its own end when the planner dropped it for moving no steps; a dwell's one point
    is its start. A piece is the straight line from a point's predecessor
    (:attr:`previous`) to the point.
    """

    starts: np.ndarray
    """(n, 3) float64, machine mm."""
    points: np.ndarray
    """(p, 3) float64, machine mm."""
    offsets: np.ndarray
    """(n + 1,) int64: where each motion's points begin in ``points``."""

    @cached_property
    def owners(self) -> np.ndarray:
        """(p,) int64: the motion each point belongs to."""
        return np.repeat(np.arange(self.offsets.size - 1), np.diff(self.offsets))

    @cached_property
    def previous(self) -> np.ndarray:
        """(p, 3) float64, machine mm: the point before each point on its motion."""
        before = np.zeros_like(self.points)
        before[1:] = self.points[:-1]
        before[self.offsets[:-1]] = self.starts
        return before

    def pieces(self, size: int | None = None):
        """The pieces a chunk of ``size`` (:data:`CHUNK_BLOCKS`) at a time.

        Yields ``(lo, hi, before, after)``.

        ``before`` and ``after`` are (hi - lo, 3): where pieces ``lo .. hi - 1`` start
        and end, as :attr:`previous` and :attr:`points` have them. A program of
        millions of arc chords then holds one chunk's temporaries, not the whole
        program's (and never the whole of :attr:`previous`).
        """
        p, size = self.points.shape[0], size or CHUNK_BLOCKS
        firsts = self.offsets[:-1]
        for lo in range(0, p, size):
            hi = min(lo + size, p)
            after = self.points[lo:hi]
            before = np.zeros_like(after)
            before[1:] = self.points[lo : hi - 1]
            before[0] = self.points[lo - 1] if lo else self.starts[0]
            a, b = np.searchsorted(firsts, (lo, hi))
            before[firsts[a:b] - lo] = self.starts[a:b]
            yield lo, hi, before, after


def _paths(table: _MotionTable, timing: Plan | None) -> _Paths:
    """The :class:`_Paths` of the motions of ``table`` as ``timing`` planned them."""
    n = table.kinds.size
    if timing is None:
        index = np.zeros(0, np.int64)
        seg_starts = seg_ends = np.zeros((0, 3))
    else:
        index = timing.segments.motion_indices
        seg_starts = timing.segments.starts_mm
        seg_ends = timing.segments.ends_mm
        if index.size > 1 and (index[1:] < index[:-1]).any():  # the planner's are
            order = np.argsort(index, kind="stable")  # in order: no copies then
            index, seg_starts, seg_ends = (
                index[order],
                seg_starts[order],
                seg_ends[order],
            )
    seg_counts = np.bincount(index, minlength=n)
    planned = seg_counts > 0
    counts = np.where(planned, seg_counts, 1)
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    seg_first = np.cumsum(seg_counts) - seg_counts  # first segment of each motion
    points = np.zeros((offsets[-1], 3))
    points[np.arange(index.size) + (offsets[:-1] - seg_first)[index]] = seg_ends
    is_dwell = table.kinds == DWELL
    lone = np.flatnonzero(~planned)
    points[offsets[lone]] = np.where(
        is_dwell[lone, None], table.starts[lone], table.ends[lone]
    )
    starts = table.starts.copy()
    starts[planned] = seg_starts[seg_first[planned]]
    return _Paths(starts=starts, points=points, offsets=offsets)


def _extents(paths: _Paths, zeros: np.ndarray) -> tuple[tuple, tuple]:
    """The job's own extents, in machine and in work coordinates: (lo, hi) each.

    Every point of every motion counts, but not where the machine was before the job
    (home, usually): along each axis, only from the first move that leaves the
    starting position along it. A program that starts with ``G0 Z5`` at home does
    not stretch the X and Y extents to home. In work coordinates each point is taken
    from the work zero its motion ran in (``zeros``, one row per motion).
    """
    # one axis at a time and on slices: stacking points and starts into (2n, 3)
    # arrays, in machine and in work coordinates, was the dry run's peak memory
    owners = paths.owners
    boxes = [np.zeros((2, 3)), np.zeros((2, 3))]
    for axis in range(3):
        column = paths.points[:, axis]
        moved = column != paths.starts[0, axis]
        hit = int(moved.argmax())
        # from the motion that leaves the start (its points, and the starts after
        # it); a job that never moves along this axis keeps all: its one position
        first = int(owners[hit]) if moved[hit] else 0
        del moved
        points = column[paths.offsets[first] :]
        starts = paths.starts[first + 1 :, axis]
        work_points = points - zeros[owners[paths.offsets[first] :], axis]
        work_starts = starts - zeros[first + 1 :, axis]
        for box, a, b in (
            (boxes[0], points, starts),
            (boxes[1], work_points, work_starts),
        ):
            box[0, axis] = min(a.min(), b.min(initial=np.inf))
            box[1, axis] = max(a.max(), b.max(initial=-np.inf))
    return (boxes[0][0], boxes[0][1]), (boxes[1][0], boxes[1][1])


def simulate(
    text: str,
    machine: Machine,
    *,
    laser_mode: bool | None = None,
    work_offset: tuple[float, float, float] | None = None,
    work_offsets: Mapping[int, Sequence[float]] | None = None,
    start: Sequence[float] | None = None,
    g28: Sequence[float] | None = None,
    g30: Sequence[float] | None = None,
    modal: ModalState | None = None,
    spoilboard_is_error: bool = False,
) -> Simulation:
    """Dry-run ``text`` (a whole program) on ``machine``.

    Parameters
    ----------
    text : str
        The program.
    machine : Machine
        Travel, rates, accelerations and laser settings.
    laser_mode : bool, optional
        The controller's $32; by default the profile's.
    work_offset : (3,) float, optional
        Machine position of G54's zero; by default the profile's work origin.
    work_offsets : mapping of int to (3,) float, optional
        G54..G59 (keys 540..590) -> machine position of that system's zero, as a
        controller reports them (``$#``); its G54, when given, overrides
        ``work_offset``. Systems not given have their zero at machine zero, as on a
        controller where they were never set.
    start : (3,) float, optional
        Machine position of the tool when the program starts; by default machine
        zero, where homing leaves it. A program's first move, and every G91 move,
        depends on it (a laser job in "current position" mode is all G91).
    g28, g30 : (3,) float, optional
        The positions stored by G28.1 and G30.1 (``$#``), machine mm; by default
        machine zero, as on a controller where they were never set.
    modal : ModalState, optional
        The controller's parser state (``$G``) when the program starts; by default
        GRBL's power-on state.
    spoilboard_is_error : bool
        A router's feed move more than :data:`SPOILBOARD_TOL_MM` below the
        spoilboard's top (the profile's ``work_origin_mm`` Z, machine) is an error
        (``send``: its frames are the controller's own; a plain dry run of a program
        without fabkit's header has its Z0 on the spoilboard by assumption, so it is
        not checked there).

    Returns
    -------
    Simulation
    """
    laser = machine.is_laser if laser_mode is None else bool(laser_mode)
    origin = tuple(machine.work_origin_mm if work_offset is None else work_offset)
    systems = {540: origin}
    systems.update(
        {int(k): tuple(map(float, v)) for k, v in (work_offsets or {}).items()}
    )
    origin = systems[540]
    errors = _Collector()
    warnings = _Collector()
    made = made_for(text)
    if made is not None and made[1] != machine.name:
        warnings.add(
            "other-machine",
            made[0],
            f"the program says it was made for {made[1]}, not {machine.name}: make "
            f"it again for {machine.name}, or dry-run it on {made[1]}",
        )
    header = _header(text)  # its operator notes, and whether it asks for no air
    # the blocks stream from the parser to the interpreter and are dropped once run:
    # held all at once they were about a third of the dry run's peak memory
    parse_errors: list = []
    scan = _BlockScan(warnings)
    at = {
        key: tuple(map(float, value))
        for key, value in (
            ("machine_position", start),
            ("g28_position", g28),
            ("g30_position", g30),
        )
        if value is not None
    }
    program = interpret(
        scan.watch(iter_blocks(text, parse_errors)),
        strict=False,
        laser_mode=laser,
        work_offsets=systems,
        modal=modal,
        **at,
    )
    listed: list[Finding] = []
    for err in parse_errors:
        listed.append(
            Finding(err.line_number or 0, _bare(err), getattr(err, "code", None))
        )
    for err in program.errors:
        listed.append(
            Finding(err.line_number or 0, _bare(err), getattr(err, "code", None))
        )
    for line, kind, message in program.notes:
        warnings.add(kind, line, message)
    _left_on_warning(scan, program.state.modal, machine, laser, warnings)
    motions = tuple(program.motions)
    timing = plan(motions, machine.kinematics) if motions else None
    link_wait, times = 0.0, None
    if timing is not None:
        floor = _link_floor_s(motions, scan, machine.baud_rate)
        times = np.maximum(timing.durations_s, floor)
        link_wait = float((times - timing.durations_s).sum())
        times.flags.writeable = False

    machine_box = work_box = None
    cut = feed = rapid = 0.0
    touch_ranges = {}
    if motions:
        table = _MotionTable.of(motions)
        # the work Z zero of each motion: where the stock surface is, as the program
        # itself may move it (G10 L20, G92, another coordinate system)
        zeros = np.zeros((len(motions), 3))
        bounds = [start for start, _ in program.work_zeros[1:]] + [len(motions)]
        for (first, zero), end in zip(program.work_zeros, bounds, strict=True):
            zeros[first:end] = zero
        z_zero = zeros[:, 2]
        probed = _zero_after_probe(table, program.work_zeros, scan.zero_lines)
        paths = _paths(table, timing)
        cut, feed, rapid = _lengths(table, paths, z_zero, machine.is_laser)
        # a program's own G10 may set them: then the dry run's zero is its
        unset = () if scan.g10 else sorted(scan.systems - set(systems))
        touch_ranges = _check(
            table,
            paths,
            machine,
            z_zero,
            scan,
            errors,
            warnings,
            start is not None,
            unset,
            np.all(zeros == 0.0, axis=1),
            no_air=any(line.lstrip().startswith(NO_AIR_NOTE) for line in header),
            spoilboard_is_error=spoilboard_is_error,
            probed=probed,
        )
        machine_box, work_box = _extents(paths, zeros)
    found = sorted(listed + list(errors.findings()), key=lambda f: f.line)
    return Simulation(
        machine=machine.name,
        laser_mode=laser,
        lines=scan.lines if text else 0,
        motions=len(motions),
        time_s=float(timing.total_s) + link_wait if timing is not None else 0.0,
        link_wait_s=link_wait,
        motion_times_s=times,
        cut_mm=cut,
        feed_mm=feed,
        rapid_mm=rapid,
        work_extents=work_box,
        machine_extents=machine_box,
        all_errors=tuple(found),
        warnings=warnings.findings(),
        motion_list=motions,
        plan=timing,
        work_offset=origin,
        arc_tolerance_mm=machine.arc_tolerance_mm,
        start=at.get("machine_position", (0.0, 0.0, 0.0)),
        operator_notes=_notes_in(header),
        touch_ranges=touch_ranges,
    )


def _left_on_warning(scan, final: ModalState, machine, laser: bool, warnings) -> None:
    """A program that ends with the spindle or laser still on (no M5, M2 or M30).

    GRBL keeps it running once the last line is done: a router's bit turns where it
    stopped, and a laser in M3 (constant power) keeps firing at S at one spot, moving
    or not (GRBL's laser mode turns it off only during G0 and in M4 at rest).
    """
    if final.spindle not in (3, 4) or scan.last_line is None:
        return
    on = scan.last_on_line if scan.last_on_line is not None else scan.last_line
    what = f"M{final.spindle} S{final.spindle_speed:g} from line {on}"
    if machine.is_laser:
        if laser and final.spindle == 4:
            risk = "M4 keeps it dark at rest, but any later G1 fires it"
        elif laser and final.motion not in (10, 20, 30):
            risk = "it is dark in G0, but the next G1 (a console line) fires it"
        else:  # M3 in a feed mode: GRBL's constant power, moving or not
            risk = "in M3 the laser keeps firing at that power where the job stopped"
        thing = "laser"
    else:
        risk = "the spindle keeps turning where the job stopped"
        thing = "spindle"
    warnings.add(
        "left-on",
        scan.last_line,
        f"the program ends with the {thing} on ({what}): {risk}; end it with M5 "
        "and M30",
    )


def _link_floor_s(motions: Sequence[Motion], scan: _BlockScan, baud: int) -> np.ndarray:
    """(n,) s: the least time each motion takes, for its lines to arrive at ``baud``.

    A serial line with 8N1 framing carries baud / 10 bytes a second; GRBL runs a line
    only once it has all of it. So a motion takes at least the bytes of its own line
    and of the lines since the previous motion's (modes, comments stripped) over that
    rate. The receive buffer and the planner smooth this over a few lines only, so
    it is taken motion by motion: a raster of 15-byte blocks at 11,520 bytes/s (115200
    baud) runs at most about 770 blocks a second, however fast the planner could.
    """
    lines = np.fromiter((m.line for m in motions), np.int64, len(motions))
    sent_lines = np.frombuffer(scan.sent_lines, np.int64) if scan.sent_lines else None
    if sent_lines is None or not len(lines):
        return np.zeros(len(lines))
    total = np.cumsum(np.frombuffer(scan.sent_bytes, np.int64))
    upto = np.searchsorted(sent_lines, lines, side="right")  # blocks up to that line
    through = np.where(upto > 0, total[np.maximum(upto, 1) - 1], 0)
    own = np.diff(through, prepend=0)  # a second motion of the same line: nothing
    return own / (baud / 10.0)


class _BlockScan:
    """What the dry run needs of the parsed blocks, gathered as they pass by once.

    :meth:`watch` hands the blocks on (to the interpreter) and keeps only these
    figures, so the blocks themselves need not be held: the flow warnings of
    :func:`_program_flow_warnings`, whether any block is G91 (``relative``) or G10
    (``g10``), the G55-G59 selected (``systems``), the lines with an S word
    (``s_lines``), the last block's line and the last with M3 or M4, and the number
    of lines in the program (``lines``).
    """

    def __init__(self, warnings: _Collector) -> None:
        self.warnings = warnings
        self.relative = False
        self.g10 = False
        self.systems: set[int] = set()
        self.s_lines = array("q")
        self.zero_lines = array("q")  # G92 or G10 L20: a zero set where the tool is
        self.last_line: int | None = None
        self.last_on_line: int | None = None
        self.lines = 0
        self.sent_lines = array("q")  # each block's line, and the bytes a sender sends
        self.sent_bytes = array("q")

    def watch(self, blocks):
        """Yield ``blocks`` (a generator from :func:`iter_blocks`), noting each."""
        flow = _FlowWatch(self.warnings)
        s_lines = self.s_lines.append
        other = _OTHER_SYSTEMS
        self.lines = yield from _noting(blocks, self, flow, s_lines, other)

    def s_word_lines(self) -> np.ndarray:
        return (
            np.frombuffer(self.s_lines, np.int64)
            if self.s_lines
            else np.zeros(0, np.int64)
        )


def _noting(blocks, scan: _BlockScan, flow, s_lines, other):
    """Each of ``blocks`` noted in ``scan``; returns what ``blocks`` returns."""
    following = blocks.__next__
    while True:
        try:
            block = following()
        except StopIteration as done:
            return done.value
        flow(block)
        g = block.g
        if g:
            if 910 in g:
                scan.relative = True
            if 100 in g:
                scan.g10 = True
            if 920 in g or (100 in g and block.word("L") == 20):
                scan.zero_lines.append(block.line)
            for code in g:
                if code in other:
                    scan.systems.add(code)
        if block.m and (3 in block.m or 4 in block.m):
            scan.last_on_line = block.line
        for letter, _ in block.words:
            if letter == "S":
                s_lines(block.line)
                break
        scan.last_line = block.line
        # what a sender puts on the wire: no comments, spaces or tabs, and a newline
        text = outside_comments(block.text)
        scan.sent_lines.append(block.line)
        scan.sent_bytes.append(len(text) - text.count(" ") - text.count("\t") + 1)
        yield block


class _FlowWatch:
    """:func:`_program_flow_warnings` one block at a time."""

    def __init__(self, warnings: _Collector) -> None:
        self.warnings = warnings
        self.end: tuple[int, int] | None = None

    def __call__(self, block: Block) -> None:
        if "/" in block.text and "/" in outside_comments(block.text):
            self.warnings.add(
                "block-delete",
                block.line,
                "'/' (block delete): GRBL 1.1 has no block-delete switch and runs the "
                "line as if the '/' were not there; delete the line if it must not run",
            )
        end = self.end
        if end is not None and (block.g or block.m or block.words):
            self.warnings.add(
                "after-end",
                block.line,
                f"this line comes after the program's end (M{end[1]} on line "
                f"{end[0]}): GRBL runs on past M2 and M30 (they reset modes, they do "
                f"not stop it); remove the lines after it, or the M{end[1]}",
            )
        if end is None and (flow := next((m for m in block.m if m in (2, 30)), None)):
            self.end = (block.line, flow)


def _program_flow_warnings(blocks: Sequence[Block], warnings: _Collector) -> None:
    """Lines that run although their author may have meant them not to.

    GRBL 1.1 has no block-delete switch: it drops a ``/`` and runs the line. And M2
    or M30 ends nothing: it resets modes and GRBL reads on, so what follows runs.
    """
    watch = _FlowWatch(warnings)
    for block in blocks:
        watch(block)


def _lengths(
    table: _MotionTable, paths: _Paths, z_zero: np.ndarray, laser_machine: bool = False
) -> tuple[float, float, float]:
    """Cut, feed and rapid length (mm) of all motions.

    A move cuts when :func:`_cutting` says so: a laser move over its whole length, a
    router move where work Z < 0 (pieces crossing Z 0 are clipped there).
    """
    n = table.kinds.size
    per_motion, below = np.zeros(n), np.zeros(n)
    owners = paths.owners
    for lo, hi, before, after in paths.pieces():
        lengths = np.linalg.norm(after - before, axis=1)  # of each piece
        owner = owners[lo:hi]
        per_motion += np.bincount(owner, lengths, minlength=n)
        z1 = after[:, 2] - z_zero[owner]
        z0 = before[:, 2] - z_zero[owner]
        low, high = np.minimum(z0, z1), np.maximum(z0, z1)
        span = high - low
        with np.errstate(divide="ignore", invalid="ignore"):
            part = np.where(
                span > 0, np.clip(-low / span, 0.0, 1.0), (low < 0).astype(float)
            )
        below += np.bincount(owner, lengths * part, minlength=n)
    is_rapid = table.kinds == RAPID
    is_feed = np.isin(table.kinds, (LINEAR, ARC, PROBE))
    cutting = _cutting(table, _lowest_work_z(paths, z_zero), laser_machine)
    beam = _beams(table, laser_machine)
    cut = per_motion[cutting & beam].sum() + below[cutting & ~beam].sum()
    return (
        float(cut),
        float(per_motion[is_feed].sum()),
        float(per_motion[is_rapid].sum()),
    )


def _lowest_work_z(paths: _Paths, z_zero: np.ndarray) -> np.ndarray:
    """(n,) float64, mm: the lowest work Z of each motion (its start included).

    Measured from each motion's own work Z zero ``z_zero`` (n,).
    """
    lowest = np.minimum.reduceat(paths.points[:, 2], paths.offsets[:-1])
    return np.minimum(lowest, paths.starts[:, 2]) - z_zero


def _beams(table: _MotionTable, laser_machine: bool) -> np.ndarray:
    """(n,) bool: motions made by a laser beam rather than a spindle.

    In laser mode ($32=1) every motion; on a laser machine with laser mode off the
    laser still burns, as a spindle would run, on every move while it is on.
    """
    return table.lasers | laser_machine


def _cutting(
    table: _MotionTable, lowest_work_z: np.ndarray, laser_machine: bool = False
) -> np.ndarray:
    """(n,) bool: moves that remove material.

    The laser on at a power above 0, or the spindle on (M3 or M4, whatever the S word:
    a relay-switched spindle runs at S0 too) below the surface, on a feed move; on a
    laser machine out of laser mode ($32=0) GRBL leaves the laser on during G0 too,
    so rapids burn as well.
    """
    spinning = np.isin(table.spindles, (3, 4))
    beam = _beams(table, laser_machine)
    fires = beam & (table.powers > 0)
    below = ~beam & (lowest_work_z < -SURFACE_TOL_MM)
    moves = np.isin(table.kinds, (LINEAR, ARC)) | (
        (table.kinds == RAPID) & beam & ~table.lasers
    )
    return moves & spinning & (fires | below)


_OTHER_SYSTEMS = frozenset((550, 560, 570, 580, 590))
"""G55-G59 as block codes: coordinate systems whose zero a dry run must be given."""


LONG_DWELL_S = 60.0
"""A dwell longer than this is named: P in milliseconds (Mach3 style) is a common
mistake, and GRBL reads seconds."""


_MADE_FOR = re.compile(r"^\((?:router|laser) ([^\s,:()]+)[,:]")


_OPERATOR_NOTE = re.compile(r"^\(operator:\s*(.+?)\s*\)$")
NO_AIR_NOTE = "(no air assist:"
"""The start of a header comment that says the laser cuts without air on purpose
(its material asks for none): the dry run then does not warn of the missing M8."""
NOTE_LINES = 10
"""The program lines :func:`operator_notes` reads: the header."""


def operator_notes(text: str) -> tuple[str, ...]:
    r"""What the program's header asks of the operator before it runs.

    fabkit's CAM writes such a note as a comment ``(operator: ...)`` in the first
    :data:`NOTE_LINES` lines (air assist to switch on by hand, say); ``fabkit send``
    and ``simulate`` say them before anything moves.

    Examples
    --------
    >>> operator_notes("(laser x: kerf 0.2 mm)\nG21\n(operator: switch the pump on)\n")
    ('switch the pump on',)
    """
    return _notes_in(_header(text))


def _header(text: str) -> list[str]:
    """The first :data:`NOTE_LINES` lines of a program, where fabkit writes its notes."""
    return program_lines(text[:8192])[:NOTE_LINES]


def _notes_in(header: Sequence[str]) -> tuple[str, ...]:
    return tuple(
        found.group(1)
        for line in header
        if (found := _OPERATOR_NOTE.match(line.strip())) is not None
    )


_STOCK = re.compile(r"\(.*Z0 = stock top, stock ([0-9]+(?:\.[0-9]*)?) mm\)")


def stock_of(text: str) -> float | None:
    """The stock thickness a router program's header says its Z0 is on top of, mm.

    fabkit's CAM writes ``(... Z0 = stock top, stock 6 mm)``; the profile's work
    origin is the spoilboard's top, so the dry run's Z0 belongs that much higher
    (:func:`stock_work_zero`). None for a program without it.
    """
    for line in _header(text):
        if found := _STOCK.search(line):
            return float(found.group(1))
    return None


_TOOL = re.compile(
    r"^\((?:router [^\s,:()]+, tool|laser [^\s,:()]+: kerf) ([0-9]+(?:\.[0-9]*)?) mm"
)


def tool_of(text: str) -> float | None:
    r"""The cutting tool's diameter (router) or the kerf (laser) a header names, mm.

    fabkit's CAM writes ``(router NAME, tool 3.175 mm)`` or ``(laser NAME: kerf 0.2
    mm, ...)``; None for a program without it.

    >>> tool_of("(fabkit sheet 1 of 2)\n(router r800, tool 3.175 mm)\nG21\n")
    3.175
    >>> tool_of("(laser d400: kerf 0.2 mm, 2 passes)\n"), tool_of("G21\n")
    (0.2, None)
    """
    for line in _header(text):
        if found := _TOOL.match(line.strip()):
            return float(found.group(1))
    return None


def stock_work_zero(text: str, machine: Machine) -> tuple[float, float, float]:
    """The machine position of ``text``'s G54 zero for a dry run on the profile.

    The profile's ``work_origin_mm``, raised by the stock its header names (a
    router's Z0 on the stock's top, the origin on the spoilboard's): without it,
    ``simulate`` put Z0 6 mm low on 6 mm plywood, its travel check and rapid
    lengths 6 mm off the gcode stage's own.
    """
    x, y, z = machine.work_origin_mm
    stock = stock_of(text) if not machine.is_laser else None
    return (x, y, z + (stock or 0.0))


def made_for(text: str) -> tuple[int, str] | None:
    """(line, machine name) from the header fabkit's CAM writes, or None.

    The header is ``(router NAME, ...)`` or ``(laser NAME: ...)`` in the first five
    lines; a program from elsewhere has none.
    """
    for number, line in enumerate(program_lines(text[:4096])[:5], start=1):
        if found := _MADE_FOR.match(line.strip()):
            return number, found.group(1)
    return None


def _check(
    table: _MotionTable,
    paths: _Paths,
    machine: Machine,
    z_zero: np.ndarray,
    scan: _BlockScan,
    errors: _Collector,
    warnings: _Collector,
    started_at_given: bool = False,
    unset_systems: Sequence[int] = (),
    at_machine_zero: np.ndarray | None = None,
    no_air: bool = False,
    spoilboard_is_error: bool = False,
    probed: np.ndarray | None = None,
) -> dict[int, tuple[tuple[float, ...], tuple[float, ...]]]:
    """Add the travel errors and the warnings of all motions to the collectors.

    Returns the touch ranges of the probes whose zero later motions use
    (:attr:`Simulation.touch_ranges`).

    ``probed``: per motion, the index of the probe move the work zero in force was
    set after (G92 or G10 L20 after G38.x), else -1 (:func:`_zero_after_probe`); a
    travel or spoilboard message there says the zero comes from an assumed probe.

    ``no_air``: the header says the laser cuts without air on purpose
    (:data:`NO_AIR_NOTE`), so a missing M8 is not named.

    ``unset_systems``: the G55-G59 (550 .. 590) the program selects whose zero was
    not given (taken at machine zero); the travel errors of motions whose work zero
    is machine zero (``at_machine_zero``, (n,) bool) name ``--wcs`` for them.

    ``scan`` is what the parsed program's blocks said (:class:`_BlockScan`): an S
    above S max is named on the line of the S word in force. ``started_at_given``
    says whether the start position was given (the travel message of a G91 program
    then does not ask for it).

    Each kind of problem is found for every motion at once; the kinds are then added
    in the order a motion-by-motion pass would meet them (by first motion, then in
    the order below: the sort is stable), so findings on one line keep that order.
    """
    kinds = table.kinds
    lowest = _lowest_work_z(paths, z_zero)
    below = lowest < -SURFACE_TOL_MM
    is_rapid = kinds == RAPID
    is_feed = np.isin(kinds, (LINEAR, ARC, PROBE))
    # (first motion, collector, kind, message maker, lines with the problem, the line
    # to name when it is not the first motion's own)
    found: list[tuple[int, _Collector, str, Callable[[int], str], int, int | None]] = []

    def note(into, kind, mask, message):
        if (hits := np.flatnonzero(mask)).size:
            found.append((int(hits[0]), into, kind, message, hits.size, None))

    low, high = (np.asarray(b, float) for b in machine.machine_bounds)
    # per axis and side, the motions whose path leaves the travel there, and how far
    # each goes (an arc's bulge, not its first point out: the origin must move by
    # that much): a move that takes Z out while X is out already is named for Z too
    leaving = []  # (axis, side, motions, each motion's farthest value out)
    for axis in range(3):
        column = paths.points[:, axis]
        for high_side, side in enumerate(("low", "high")):
            if high_side:
                rows = np.flatnonzero(column > high[axis] + 1e-6)
            else:
                rows = np.flatnonzero(column < low[axis] - 1e-6)
            mask = np.zeros(kinds.size, bool)
            mask[paths.owners[rows]] = True
            values = np.zeros(kinds.size)
            farthest = np.maximum if high_side else np.minimum
            values[mask] = -np.inf if high_side else np.inf
            farthest.at(values, paths.owners[rows], paths.points[rows, axis])
            leaving.append((axis, side, mask, values))

    fix = "move the work origin or shrink the job"

    def probe_hint(k: int, axis: int | None = None) -> str:
        if probed is None or probed[k] < 0 or kinds[k] == PROBE:
            return ""
        p = int(probed[k])
        if (
            axis is not None
            and abs(table.ends[p, axis] - table.starts[p, axis]) <= 1e-9
        ):
            return ""  # the probe did not move along this axis: its zero is exact
        end = ", ".join(
            f"{'XYZ'[a]} {table.ends[p, a]:.3f}"
            for a in range(3)
            if abs(table.ends[p, a] - table.starts[p, a]) > 1e-9
        )
        return (
            f" (the work zero here was set after the probe move on line "
            f"{int(table.lines[p])}, which the dry run takes to its end, machine "
            f"{end}, as if nothing touched: on the machine it stops where it touches "
            "and the zero lands there, so this figure is not where the tool will go; "
            "dry-run the moves after the probe with the zero it gives, --work-origin, "
            "or leave probing to a separate program)"
        )

    unset_hint = ""
    if unset_systems:
        names = ", ".join(f"G{code // 10}" for code in unset_systems)
        unset_hint = (
            f" ({names}: no zero given, so the dry run has it at machine zero, as on "
            f"a controller where it was never set; give it with --wcs "
            f"G{unset_systems[0] // 10}=X,Y,Z, as $# reports it)"
        )
    relative = scan.relative
    if relative:  # G91: the moves depend on where it starts
        first = (
            "move the tool,"
            if started_at_given
            else "give the tool's position with --start, move"
        )
        fix = (
            f"{first} the work origin or shrink the job (a G91 program moves from "
            "wherever the tool is)"
        )

    probe_end = (
        "the probe move's end, where it stops if nothing touches (a dry run has no "
        "touch; on the machine a soft limit alarm or the end of the travel stops it "
        "first): probe a shorter distance, or start it closer"
    )

    def travel(axis, side, values):
        def message(k):
            text = plain(k) + probe_hint(k, axis)
            if unset_hint and at_machine_zero is not None and at_machine_zero[k]:
                text += unset_hint
            return text

        def plain(k):
            if axis != 2:
                return (
                    f"{'XYZ'[axis]} = {values[k]:.3f} mm (machine) is outside the "
                    f"travel {low[axis]:.3f} .. {high[axis]:.3f} mm of "
                    f"{machine.name}; {probe_end if kinds[k] == PROBE else fix}"
                )
            # depth is the common case (a cut deeper than the Z travel leaves below
            # the work zero): say it in the program's own Z
            reach = (low if side == "low" else high)[2] - z_zero[k]
            what = (
                "zero Z higher (the controller's G54; --work-origin in a dry run) or "
                "cut less deep"
                if side == "low"
                else "zero Z lower or keep the moves lower"
            )
            if relative:
                what = fix
            if kinds[k] == PROBE:
                what = probe_end
            return (
                f"Z = {values[k]:.3f} mm (machine), work Z {values[k] - z_zero[k]:.3f} "
                "mm, "
                f"is outside the travel {low[2]:.3f} .. {high[2]:.3f} mm of "
                f"{machine.name}, which reaches work Z {reach:.3f} mm here; {what}"
            )

        return message

    # after a zero set where a probe stopped, the moves shift with the touch: those
    # that fit the travel for some touch along the probe move are warned of, with
    # that range; only a program that fits for none is refused
    # a router's spoilboard top (the profile's work origin Z): no touch is under it,
    # and with spoilboard_is_error no cut may go far below it
    board = (
        float(machine.work_origin_mm[2])
        if machine.spindle is not None and not machine.is_laser
        else None
    )
    touch_fits = _touch_ranges(table, paths, probed, low, high, board)
    shifted = np.zeros(kinds.size, bool)
    if touch_fits:
        shifted = np.isin(probed, np.fromiter(touch_fits, np.int64))

    def touch_note(axis, values):
        def message(k):
            p = int(probed[k])
            where = touch_span(*touch_fits[p])
            return (
                f"{'XYZ'[axis]} = {values[k]:.3f} mm (machine) is outside the travel "
                f"{low[axis]:.3f} .. {high[axis]:.3f} mm of {machine.name} with the "
                f"zero set where the probe move on line {int(table.lines[p])} ends "
                "(the dry run has no touch); the program fits the travel if the "
                f"probe touches between machine {where}: check that the plate lies "
                "there (with soft limits on, $20=1, GRBL stops with ALARM:2 before a "
                "move out of the travel)"
            )

        return message

    for axis, side, mask, values in leaving:
        made = travel(axis, side, values)
        note(errors, f"travel-{axis}-{side}", mask & ~shifted, made)
        shift = touch_note(axis, values)
        note(warnings, f"travel-{axis}-{side}-probed", mask & shifted, shift)
    if spoilboard_is_error and board is not None:
        # a feed move far below the spoilboard's top cuts it, or the bed under it,
        # whatever the travel
        # each motion's own points (its end among them): the move that goes down is
        # the one named, not the next one that starts down there
        deepest = np.minimum.reduceat(paths.points[:, 2], paths.offsets[:-1])
        depth = board - deepest
        # rapids too: a G0 into the spoilboard is worse than a feed move
        # (its own name: ``below``, the moves under the stock surface, is for the
        # rapid and spindle-off warnings after this)
        into_board = np.isin(kinds, (RAPID, LINEAR, ARC)) & (
            depth > SPOILBOARD_TOL_MM + 1e-9
        )
        # after a probe set the zero, the depth is the dry run's guess (it takes the
        # probe to its end): a warning, for the operator to weigh, not a refusal
        assumed = np.zeros(kinds.size, bool) if probed is None else (probed >= 0)

        def spoilboard(k):
            return (
                f"the tool goes {depth[k]:.3f} mm below the spoilboard's top (machine Z "
                f"{deepest[k]:.3f}, work Z {deepest[k] - z_zero[k]:.3f} mm; "
                f"{machine.name} "
                f"puts the spoilboard's top at machine Z {board:g}, its work_origin_mm): "
                "zero Z on the stock's top or cut less deep (or, if the spoilboard's "
                "top is elsewhere, set work_origin_mm in the machine profile)"
                + probe_hint(k, 2)
            )

        note(errors, "below-spoilboard", into_board & ~assumed, spoilboard)
        note(warnings, "below-spoilboard-probed", into_board & assumed, spoilboard)
    # a rapid straight up out of a cut is normal; one that ends below the surface
    # or moves sideways while below it runs the tool through the stock
    last_z = paths.points[paths.offsets[1:] - 1, 2] - z_zero
    moved = table.ends - table.starts
    sideways = np.hypot(moved[:, 0], moved[:, 1]) > 1e-9
    note(
        warnings,
        "rapid-below",
        # (a laser's Z is its focus, no tool in the stock: wherever it stands)
        is_rapid
        & (not machine.is_laser)
        & ((last_z < -SURFACE_TOL_MM) | (sideways & below)),
        lambda k: (
            f"rapid (G0) below the stock surface (work Z {lowest[k]:.3f} mm): "
            "rapids should stay above Z 0"
        ),
    )
    # GRBL takes S0 for "off" on a PWM spindle (its PWM goes to 0 even with M3): a
    # bit at S0 may stand still in the stock as surely as one after M5
    still = (table.spindles == 0) | (table.powers <= 0)
    note(
        warnings,
        "cut-spindle-off",
        np.isin(kinds, (LINEAR, ARC)) & ~table.lasers & still & below,
        lambda k: (
            f"feed move below the stock surface (work Z {lowest[k]:.3f} mm) "
            + (
                "with the spindle off: add M3 S... before cutting"
                if table.spindles[k] == 0
                else f"with the spindle at S{table.powers[k]:g}, which GRBL turns off "
                "on a PWM spindle (a relay-switched one runs): give the cutting speed "
                "with M3 S... before cutting"
            )
        ),
    )
    # a cut before any move in X or Y plunges (or runs) from wherever the tool stood
    # when the job started (home, in a dry run): the extents leave that start out
    home_xy = table.starts[0, :2]
    left_home = np.any(np.abs(table.ends[:, :2] - home_xy) > 1e-9, axis=1)
    at_home = ~np.concatenate(([False], np.logical_or.accumulate(left_home)[:-1]))
    note(
        warnings,
        "cut-from-start",
        np.isin(kinds, (LINEAR, ARC)) & (not machine.is_laser) & below & at_home,
        lambda k: (
            f"the tool goes below the stock surface (work Z {lowest[k]:.3f} mm) on a "
            "feed move before any move in X or Y: it cuts from wherever the tool "
            f"stands when the job starts (machine X {home_xy[0]:.3f} Y "
            f"{home_xy[1]:.3f} in this dry run, left out of the extents); go to the "
            "start with G0 above the stock first"
        ),
    )
    fires = np.isin(table.spindles, (3, 4)) & (table.powers > 0)
    note(
        warnings,
        "laser-g0",
        is_rapid & machine.is_laser & ~table.lasers & fires,
        lambda _: (
            "the laser is on during G0 because the controller is not in laser "
            "mode ($32=0): set $32=1 or turn the laser off (M5) before rapids"
        ),
    )
    feeding = np.isin(kinds, (LINEAR, ARC))
    if machine.is_laser and not (feeding & fires).any():
        # a router cutting with its spindle off is warned of above; a laser that never
        # fires cuts nothing at all, and its figures say so only as "cut 0.00 m"
        note(
            warnings,
            "laser-never-fires",
            feeding,
            lambda k: (
                "no feed move fires the laser "
                + (
                    "(it is never switched on: M3 or M4 is missing)"
                    if not np.isin(table.spindles, (3, 4)).any()
                    else "(it is on only at S0)"
                )
                + ": the job would trace its paths and cut nothing; give M4 S... "
                "(or M3 S...) before the cuts"
            ),
        )
    # GRBL limits each planned segment by its own direction: an arc's chords turn
    # with it (a full-circle helix is no Z move), so the slowest piece counts
    limits = np.full(kinds.size, np.inf)
    for lo, hi, before, after in paths.pieces():
        rates = _axis_limited_rates(after - before, machine)
        np.minimum.at(limits, paths.owners[lo:hi], rates)
    feeds = table.feeds_mm_min
    note(
        warnings,
        "feed-above-max",
        is_feed & np.isfinite(feeds) & (feeds > limits * (1 + 1e-9)),
        lambda k: (
            f"F{feeds[k]:g} mm/min is above what the moving axes allow "
            f"({limits[k]:.0f} mm/min); GRBL will run at {limits[k]:.0f}"
        ),
    )
    if machine.is_laser and machine.laser.air_assist == "M8" and not no_air:
        note(
            warnings,
            "laser-no-air",
            np.isin(kinds, (LINEAR, ARC)) & fires & ~table.floods,
            lambda _: (
                f"the laser cuts without air assist: {machine.name} switches it "
                "with M8; add M8 before the first cut (flare-ups, smoke on the lens)"
            ),
        )
    note(
        warnings,
        "probe",
        kinds == PROBE,
        lambda _: (
            "probe move: the dry run takes it to its end without a touch, so the "
            "positions after it (and a zero set there with G10 L20) are assumed"
        ),
    )
    dwells = table.dwells_s
    note(
        warnings,
        "long-dwell",
        (kinds == DWELL) & (dwells > LONG_DWELL_S),
        lambda k: (
            f"G4 P{dwells[k]:g} waits {dwells[k] / 60:.1f} min: GRBL reads P in "
            f"seconds; for {dwells[k]:g} milliseconds write P{dwells[k] / 1000:g}"
        ),
    )
    s_max = machine.s_max
    over = np.flatnonzero((table.spindles != 0) & (table.powers > s_max * (1 + 1e-9)))
    s_lines = scan.s_word_lines() if over.size else np.zeros(0, np.int64)
    if s_lines.size:
        # S is modal: the power of a move was set by the last S word at or before
        # it, and that line is the one to fix; it counts once for all its moves
        setters = s_lines[
            np.maximum(np.searchsorted(s_lines, table.lines[over], side="right") - 1, 0)
        ]
        k = int(over[0])

        def too_high(k: int) -> str:
            first_move = int(table.lines[k])
            where = (
                ""
                if first_move == setters[0]
                else f" (the first move at it is on line {first_move})"
            )
            return (
                f"S{table.powers[k]:g} is above S max {s_max:g} ($30); the "
                f"controller clamps it{where}"
            )

        found.append(
            (
                k,
                warnings,
                "power-above-max",
                too_high,
                np.unique(setters).size,
                int(setters[0]),
            )
        )
    for k, into, kind, message, times, line in sorted(found, key=lambda f: f[0]):
        named = int(table.lines[k]) if line is None else line
        into.add(kind, named, message(k), times=times)
    return {
        int(table.lines[p]): (tuple(map(float, first)), tuple(map(float, last)))
        for p, (first, last) in touch_fits.items()
    }


def touch_span(first: Sequence[float], last: Sequence[float]) -> str:
    """A touch range as the messages say it, machine mm: ``Z -78.950 .. -70.000``."""
    return ", ".join(
        f"{'XYZ'[a]} {first[a]:.3f} .. {last[a]:.3f}"
        for a in range(3)
        if abs(first[a] - last[a]) > 1e-9
    )


def _touch_ranges(
    table: _MotionTable,
    paths: _Paths,
    probed: np.ndarray | None,
    low,
    high,
    floor_z: float | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per probe move whose zero some motions use: where a touch fits them all.

    The dry run takes the probe to its end; on the machine it stops where it
    touches, anywhere along its move, and every motion after the zero it sets moves
    by as much: by ``u * (start - end)`` for some ``u`` in [0, 1]. The motions of one
    probe's zero share that ``u``; this finds the ``u`` for which all their paths lie
    inside the travel [``low``, ``high``] (an interval, per axis a pair of linear
    bounds). Returns, for each probe (motion index) with such a ``u``, the first and
    the last touch point (machine mm) that fit; probes with none are left out. The
    touch itself lies inside the travel, and no lower than ``floor_z`` (a router's
    spoilboard top: the plate lies on the stock on it) when that is given.
    """
    if probed is None or not (probed >= 0).any():
        return {}
    bounds = paths.offsets[:-1]
    lowest = np.minimum.reduceat(paths.points, bounds, axis=0)
    highest = np.maximum.reduceat(paths.points, bounds, axis=0)
    found = {}
    for p in np.unique(probed[probed >= 0]).tolist():
        group = probed == p
        lo, hi = lowest[group].min(axis=0), highest[group].max(axis=0)
        start, end = table.starts[p], table.ends[p]
        step = start - end
        # a probe that itself starts from an earlier probe's zero (a second, slower
        # touch after a retract) moves with that touch too: along the same line the
        # shifts add up (a fast probe of 35 mm then a slow one of 5 mm: 40 mm)
        q = int(probed[p])
        while q >= 0:
            earlier = table.starts[q] - table.ends[q]
            if (
                np.linalg.norm(np.cross(earlier, step))
                > 1e-9 * (np.linalg.norm(earlier) * np.linalg.norm(step) + 1e-12)
                or float(np.dot(earlier, step)) < 0
            ):
                break  # not along the same line: left as it was
            step = step + earlier
            q = int(probed[q])
        u_min, u_max = 0.0, 1.0
        for a in range(3):
            # low <= lo + u * step and hi + u * step <= high, within 1e-6 mm
            room_low, room_high = low[a] - 1e-6 - lo[a], high[a] + 1e-6 - hi[a]
            if abs(step[a]) <= 1e-12:
                if room_low > 0 or room_high < 0:
                    u_min, u_max = 1.0, 0.0
                continue
            # the moves, and the touch point end + u * step itself, where they can be
            least = low[a] if a != 2 or floor_z is None else max(low[a], floor_z)
            for below, above in (
                (room_low, room_high),
                (least - 1e-6 - end[a], high[a] + 1e-6 - end[a]),
            ):
                lower, upper = below / step[a], above / step[a]
                if step[a] < 0:  # dividing by it turns the bounds round
                    lower, upper = upper, lower
                u_min, u_max = max(u_min, lower), min(u_max, upper)
        if u_min <= u_max:
            found[p] = (end + u_min * step, end + u_max * step)
    return found


def _zero_after_probe(table: _MotionTable, work_zeros, set_lines=None) -> np.ndarray:
    """(n,) int64: per motion, the probe move its work zero was set after, or -1.

    ``work_zeros`` are the interpreter's (first motion, zero) changes; a zero that a
    G92 or G10 L20 sets after a G38.x (a touch plate: ``G38.2 Z-20`` then ``G92 Z0``)
    rests on where the probe stopped, which a dry run cannot know.
    """
    n = table.kinds.size
    out = np.full(n, -1, np.int64)
    probes = np.flatnonzero(table.kinds == PROBE)
    if not probes.size or len(work_zeros) < 2:
        return out
    bounds = [first for first, _ in work_zeros[1:]] + [n]
    lines = np.asarray(table.lines)
    sets = np.sort(np.asarray(set_lines if set_lines is not None else [], np.int64))
    previous, carried = None, -1
    for (first, zero), end in zip(work_zeros, bounds, strict=True):
        set_here = True
        if set_lines is not None and 0 < first < n:
            low, high = int(lines[first - 1]), int(lines[first])
            hit = np.searchsorted(sets, low, side="right")
            set_here = bool(hit < sets.size and sets[hit] <= high)
        if previous is not None and not set_here and tuple(zero) == tuple(previous):
            # the same zero again, no G92 / G10 L20 between (a G90/G91 or G20/G21
            # switch recomputes it): it still rests on the probe it rested on
            out[first:end] = carried
            continue
        previous, carried = zero, -1
        before = np.searchsorted(probes, first, side="left") - 1
        if not (0 < first < n and before >= 0):
            continue
        # only a zero a G92 or G10 L20 set (where the probe left the tool): a
        # G55 selected, or a G92.1, does not rest on the probe
        if not set_here:
            continue
        out[first:end] = carried = probes[before]
    return out


def _bare(err: Exception) -> str:
    """The message of a GCodeError without its ``line N: `` prefix."""
    text = str(err)
    if text.startswith("line ") and ": " in text:
        return text.split(": ", 1)[1]
    return text


def _axis_limited_rates(moves: np.ndarray, machine: Machine) -> np.ndarray:
    """(n,) float64, mm/min: the fastest feed each move (n, 3) mm allows its axes.

    The smallest axis rate divided by the axis's share of the direction, over the
    moving axes; ``inf`` for a move that does not move.
    """
    norms = np.linalg.norm(moves, axis=1)
    rates = np.asarray(machine.kinematics.max_rate_mm_min, float)
    fastest = np.full(norms.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in range(3):  # one axis at a time: no (n, 3) temporaries
            share = np.abs(moves[:, axis]) / norms
            limit = np.where(share > 1e-12, rates[axis] / share, np.inf)
            np.minimum(fastest, limit, out=fastest)
    return fastest
