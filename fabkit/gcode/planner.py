"""GRBL 1.1's motion model: how long a list of :class:`~fabkit.gcode.program.Motion` s takes.

:func:`plan` times the motions that :mod:`fabkit.gcode.interpreter` produces the way a
GRBL 1.1 controller executes them; :mod:`fabkit.gcode.simulate` reports the result and a
preview can draw the planned segments. The model, step by step (GRBL is GPL; this is our
own description and code):

1. **Arcs become chords.** G2/G3 are cut into straight segments as GRBL does: the number
   of segments is ``floor(|angle| r / (2 sqrt(tol (2 r - tol))))`` (at least one), with
   ``tol`` the arc tolerance ($12), so that each chord is about as long as the chord whose
   sagitta is ``tol`` (arcs with ``r < tol``, where that rule breaks down, get the fewest
   chords within the tolerance); a helix moves its linear axis by the same amount on
   every segment, and the last segment ends exactly on the arc's end point.
2. **Blocks.** Every straight segment is a planner block with a unit vector ``u``. Its
   axis-limited rate is the smallest ``max_rate_i / |u_i|`` over the moving axes, which
   is the nominal speed of a rapid and the ceiling of a feed move; feeds below the
   minimum feed are raised to it. Its acceleration is the smallest ``a_i / |u_i|``.
   Zero-length segments are dropped, as GRBL drops blocks without steps.
3. **Junctions** use the junction-deviation rule: with ``theta`` the angle between the
   reversed previous direction and the new one, ``v^2 = a delta sin(theta/2) / (1 -
   sin(theta/2))``, where ``a`` is the acceleration limit along the difference of the two
   unit vectors and ``delta`` the junction deviation ($11). Straight continuations are
   unlimited and reversals stop. No junction is faster than either block's nominal speed.
4. **Look-ahead.** The planner holds ``planner_blocks`` blocks (15) counting the one being
   executed, and must be able to stop at the end of the last one it holds. So when a block
   starts, its exit speed is limited by a stop at the end of the ``planner_blocks - 1``
   blocks behind it (a backward pass over that window), and by what it can reach from its
   own entry speed with its acceleration (the forward pass). The streamer is assumed to
   keep the buffer full.
5. **Profiles** are trapezoids (or triangles when the block is too short to reach its
   nominal speed) at the block's acceleration between its entry and exit speeds.
6. **Stops.** The machine is at rest at the start and end of the program, before a motion
   with ``sync_before``, before and after a dwell (which then waits ``dwell_s``), and
   before and after a probe move (GRBL empties its buffer around a probing cycle); a probe
   move itself is timed like a linear move.

The forward and backward passes are vectorised over all blocks: the backward pass over a
fixed window is ``planner_blocks - 1`` sweeps of one numpy expression, and the forward
recurrence ``s[i+1] = min(c[i+1], s[i] + 2 a L)`` is a doubling scan that stops as soon
as the longest acceleration run is covered, so 100,000 motions take a few tens of
milliseconds.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from itertools import chain
from operator import attrgetter

import numpy as np

from fabkit.errors import InvalidInputError
from fabkit.gcode.program import ARC, DWELL, LINEAR, PROBE, RAPID, Kinematics, Motion
from fabkit.tolerances import TOL

__all__ = ["Plan", "PlannedSegments", "arc_segment_counts", "plan"]

log = logging.getLogger(__name__)

ARC_ANGULAR_EPSILON_RAD = 5e-7
"""An arc whose start and end angles differ by less than this is a full circle."""
JUNCTION_COS_LIMIT = 0.999999
"""Junctions this close to a reversal stop; this close to straight are unlimited."""
MIN_BLOCK_MM = 1e-9
"""Shorter segments move no steps; GRBL drops such blocks and so does the planner."""
CHUNK_BLOCKS = 1 << 18
"""Blocks whose per-block work is done together: a program of millions of arc chords
holds that work's temporaries for one chunk at a time, not for the whole program."""
CONTINUITY_MM = 1e-6
"""Under ``TOL.strict``, a motion must start this close to where the previous ended."""

_KIND_CODES = {LINEAR: 0, RAPID: 1, ARC: 2, DWELL: 3, PROBE: 4}
_LINEAR, _RAPID, _ARC, _DWELL, _PROBE = range(5)
_START, _END, _SYNC = attrgetter("start"), attrgetter("end"), attrgetter("sync_before")


def _frozen(value, dtype, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    """``value`` as a read-only array of ``dtype``, checked against ``shape`` (None: any).

    Writable arrays are copied; an array that is already read-only is kept as it is,
    which is how :func:`plan` hands over its own arrays without copying them.
    """
    if isinstance(value, np.ndarray) and not value.flags.writeable:
        array = value.astype(dtype, copy=False)
    else:
        array = np.array(value, dtype=dtype)
    if array.ndim != len(shape) or any(
        want is not None and have != want
        for have, want in zip(array.shape, shape, strict=True)
    ):
        raise InvalidInputError(f"{name} must have shape {shape}, got {array.shape}")
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False, kw_only=True)
class PlannedSegments:
    """The planner blocks: the straight segments GRBL executes, in order.

    Every array has one row per block (``k`` blocks); speeds are mm/s, not mm/min.
    A block accelerates from ``entry_mm_s`` to ``peak_mm_s``, cruises there when
    ``peak_mm_s`` equals ``nominal_mm_s``, then decelerates to ``exit_mm_s``; the
    exit speed of a block is the entry speed of the next.
    """

    starts_mm: np.ndarray
    """(k, 3) float64, mm: where each block starts (machine coordinates)."""
    ends_mm: np.ndarray
    """(k, 3) float64, mm: where each block ends."""
    motion_indices: np.ndarray
    """(k,) int64: the index of the input motion each block comes from."""
    nominal_mm_s: np.ndarray
    """(k,) float64, mm/s: programmed feed limited by the axes' rates (rapids: the rate)."""
    entry_mm_s: np.ndarray
    """(k,) float64, mm/s: speed at the start of the block."""
    exit_mm_s: np.ndarray
    """(k,) float64, mm/s: speed at the end of the block."""
    peak_mm_s: np.ndarray
    """(k,) float64, mm/s: the highest speed reached in the block."""
    acceleration_mm_s2: np.ndarray
    """(k,) float64, mm/s^2: the block's acceleration limit along its direction."""
    durations_s: np.ndarray
    """(k,) float64, s: time to execute the block."""

    def __post_init__(self) -> None:
        n = np.shape(self.motion_indices)[0] if np.ndim(self.motion_indices) else -1
        for name, dtype, shape in (
            ("starts_mm", np.float64, (n, 3)),
            ("ends_mm", np.float64, (n, 3)),
            ("motion_indices", np.int64, (n,)),
            ("nominal_mm_s", np.float64, (n,)),
            ("entry_mm_s", np.float64, (n,)),
            ("exit_mm_s", np.float64, (n,)),
            ("peak_mm_s", np.float64, (n,)),
            ("acceleration_mm_s2", np.float64, (n,)),
            ("durations_s", np.float64, (n,)),
        ):
            value = _frozen(
                getattr(self, name), dtype, shape, f"PlannedSegments.{name}"
            )
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(self.motion_indices.shape[0])

    @cached_property
    def lengths_mm(self) -> np.ndarray:
        """(k,) float64, mm: the length of each block."""
        lengths = np.linalg.norm(self.ends_mm - self.starts_mm, axis=1)
        lengths.flags.writeable = False
        return lengths


@dataclass(frozen=True, eq=False, kw_only=True)
class Plan:
    """How GRBL executes a list of motions: times, lengths and the planned blocks.

    ``durations_s``, ``lengths_mm`` and ``is_rapid`` have one entry per input motion
    (``n``); a dwell's duration is its ``dwell_s``; a motion's length is the length of the
    path the machine follows (the chords of an arc). ``segments`` holds the blocks.
    """

    total_s: float
    """s: the time of the whole program, from rest to rest."""
    durations_s: np.ndarray
    """(n,) float64, s: the time each motion takes (its blocks, or its dwell)."""
    lengths_mm: np.ndarray
    """(n,) float64, mm: the distance each motion moves the tool."""
    is_rapid: np.ndarray
    """(n,) bool: the motion is a rapid (travel); every other move cuts."""
    segments: PlannedSegments
    """The planner blocks, in execution order."""

    def __post_init__(self) -> None:
        n = np.shape(self.durations_s)[0] if np.ndim(self.durations_s) else -1
        for name, dtype in (
            ("durations_s", np.float64),
            ("lengths_mm", np.float64),
            ("is_rapid", np.bool_),
        ):
            value = _frozen(getattr(self, name), dtype, (n,), f"Plan.{name}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "total_s", float(self.total_s))

    @cached_property
    def cut_length_mm(self) -> float:
        """mm: the length of every feed move (G1, G2/G3, probes)."""
        return float(self.lengths_mm[~self.is_rapid].sum())

    @cached_property
    def travel_length_mm(self) -> float:
        """mm: the length of every rapid move."""
        return float(self.lengths_mm[self.is_rapid].sum())

    @cached_property
    def motion_start_times_s(self) -> np.ndarray:
        """(n,) float64, s: when each motion starts, counted from the program start."""
        starts = np.cumsum(self.durations_s) - self.durations_s
        starts.flags.writeable = False
        return starts

    @cached_property
    def segment_start_times_s(self) -> np.ndarray:
        """(k,) float64, s: when each block starts, counted from the program start."""
        seg = self.segments
        within = np.cumsum(seg.durations_s) - seg.durations_s
        if len(seg):
            first = np.r_[True, seg.motion_indices[1:] != seg.motion_indices[:-1]]
            offset = within[first][np.cumsum(first) - 1]
            within = within - offset + self.motion_start_times_s[seg.motion_indices]
        within.flags.writeable = False
        return within


def plan(motions: Sequence[Motion], kinematics: Kinematics) -> Plan:
    """Time ``motions`` with GRBL 1.1's planner (see the module docstring for the model).

    Parameters
    ----------
    motions : Sequence[Motion]
        Executed motions in machine mm and mm/min, as the interpreter gives them; rapids
        carry ``feed_mm_min = math.inf``. Each motion starts where the previous one
        ended (GRBL plans from its last target); only the first ``start`` is read.
    kinematics : Kinematics
        Axis rates (mm/min) and accelerations (mm/s^2), junction deviation, arc
        tolerance and the size of the planner buffer.

    Returns
    -------
    Plan
        ``total_s`` is the program's duration in seconds; per-motion durations and
        lengths, and the planned blocks with their speeds in mm/s.

    Raises
    ------
    InvalidInputError
        If a motion has an unknown kind, a coordinate that is not finite, an arc
        without a centre or a negative dwell, if ``kinematics`` has a value out of
        range, or (under ``TOL.strict``) if a motion does not start where the previous
        one ended.

    Examples
    --------
    A 100 mm move at 600 mm/min (10 mm/s) with 100 mm/s^2: 0.1 s to accelerate over
    0.5 mm, 9.9 s at speed, 0.1 s to stop.

    >>> from fabkit.gcode.program import Kinematics, Motion
    >>> machine = Kinematics(max_rate_mm_min=(3000.0,) * 3, acceleration_mm_s2=(100.0,) * 3)
    >>> move = Motion(line=1, kind="linear", start=(0.0, 0.0, 0.0),
    ...               end=(100.0, 0.0, 0.0), feed_mm_min=600.0)
    >>> round(plan([move], machine).total_s, 6)
    10.1
    """
    rate, accel = _check_kinematics(kinematics)
    n = len(motions)
    kinds, starts, ends, feeds, sync = _gather(motions)
    is_rapid = kinds == _RAPID

    arcs = _arcs(motions, kinds, starts, ends, kinematics.arc_tolerance_mm)
    counts = (kinds != _DWELL).astype(np.int64)
    counts[arcs.index] = arcs.chords
    blocks = _Blocks(int(counts.sum()))
    before = None  # the unit vector and nominal speed of the last block planned
    for lo, hi in _chunks(counts, CHUNK_BLOCKS):
        seg_end, seg_motion = _chord_ends(lo, hi, counts, arcs, ends)
        if not seg_motion.size:
            continue
        delta = np.zeros_like(seg_end)
        delta[0] = seg_end[0] - starts[seg_motion[0]]
        np.subtract(seg_end[1:], seg_end[:-1], out=delta[1:])
        lengths = np.sqrt(np.einsum("ij,ij->i", delta, delta))
        keep = lengths > MIN_BLOCK_MM
        if not keep.all():
            seg_end, seg_motion = seg_end[keep], seg_motion[keep]
            delta, lengths = delta[keep], lengths[keep]
        if not lengths.size:
            continue
        # unit vectors as three contiguous rows, (3, k)
        units = np.ascontiguousarray((delta / lengths[:, None]).T)
        del delta
        magnitudes = np.abs(units)
        # the limit along a direction is the smallest limit_i / |u_i| over the axes
        block_accel = 1.0 / np.max(magnitudes / accel[:, None], axis=0)
        block_rate = 1.0 / np.max(magnitudes / rate[:, None], axis=0)
        del magnitudes
        nominal = np.minimum(feeds[seg_motion] / 60.0, block_rate)
        rapid_blocks = is_rapid[seg_motion]
        nominal[rapid_blocks] = block_rate[rapid_blocks]
        np.maximum(nominal, kinematics.minimum_feed_mm_min / 60.0, out=nominal)
        if before is None:  # the program's first block
            max_entry = _max_entry_speeds_sq(
                units, nominal, accel, kinematics.junction_deviation_mm
            )
            blocks.first_start = starts[seg_motion[0]]
        else:  # its junction with the last block of the chunk before
            max_entry = _max_entry_speeds_sq(
                np.concatenate([before[0], units], axis=1),
                np.r_[before[1], nominal],
                accel,
                kinematics.junction_deviation_mm,
            )[1:]
        before = (units[:, -1:].copy(), nominal[-1])
        blocks.add(seg_end, seg_motion, nominal, block_accel, lengths, max_entry)
    _, seg_motion, nominal, block_accel, lengths, max_entry_sq = blocks.arrays()
    points = blocks.points()

    max_entry_sq[_stops_before(kinds, sync, seg_motion)] = 0.0
    reach_sq = 2.0 * block_accel * lengths
    speeds_sq = _plan_speeds_sq(max_entry_sq, reach_sq, kinematics.planner_blocks)
    del max_entry_sq, reach_sq
    seg_time, peak = _profile_times(speeds_sq, nominal, block_accel, lengths)

    durations = np.bincount(seg_motion, weights=seg_time, minlength=n).astype(float)
    motion_lengths = np.bincount(seg_motion, weights=lengths, minlength=n).astype(float)
    dwell_index = np.flatnonzero(kinds == _DWELL)
    if dwell_index.size:
        dwells = np.array([motions[i].dwell_s for i in dwell_index], dtype=np.float64)
        if (bad := np.flatnonzero(~(np.isfinite(dwells) & (dwells >= 0)))).size:
            m = motions[int(dwell_index[bad[0]])]
            raise InvalidInputError(
                f"line {m.line}: dwell_s = {m.dwell_s}: must be a finite number >= 0"
            )
        durations[dwell_index] += dwells
    total = float(durations.sum())
    log.debug("planned %d motions as %d blocks: %.3f s", n, lengths.size, total)

    speeds = np.sqrt(speeds_sq, out=speeds_sq)
    for array in (points, seg_motion, nominal, speeds, peak, block_accel, lengths):
        array.flags.writeable = False  # ours: handed over without a copy
    for array in (seg_time, durations, motion_lengths, is_rapid):
        array.flags.writeable = False
    segments = PlannedSegments(
        starts_mm=points[:-1],  # each block starts where the one before it ended
        ends_mm=points[1:],
        motion_indices=seg_motion,
        nominal_mm_s=nominal,
        entry_mm_s=speeds[:-1],
        exit_mm_s=speeds[1:],
        peak_mm_s=peak,
        acceleration_mm_s2=block_accel,
        durations_s=seg_time,
    )
    segments.__dict__["lengths_mm"] = lengths  # the cached property, known already
    return Plan(
        total_s=total,
        durations_s=durations,
        lengths_mm=motion_lengths,
        is_rapid=is_rapid,
        segments=segments,
    )


def _check_kinematics(kinematics: Kinematics) -> tuple[np.ndarray, np.ndarray]:
    """The axis rates (mm/s) and accelerations (mm/s^2), after checking every setting."""
    max_rate = np.array(kinematics.max_rate_mm_min, dtype=np.float64)
    accel = np.array(kinematics.acceleration_mm_s2, dtype=np.float64)
    for name, values in (("max_rate_mm_min", max_rate), ("acceleration_mm_s2", accel)):
        if values.shape != (3,) or not (
            np.isfinite(values).all() and (values > 0).all()
        ):
            raise InvalidInputError(
                f"Kinematics.{name} = {tuple(values.tolist())}: "
                "must be three finite numbers > 0 (X, Y, Z)"
            )
    for name, value, low_ok in (
        ("junction_deviation_mm", kinematics.junction_deviation_mm, True),
        ("arc_tolerance_mm", kinematics.arc_tolerance_mm, False),
        ("minimum_feed_mm_min", kinematics.minimum_feed_mm_min, False),
    ):
        if not (math.isfinite(value) and (value >= 0 if low_ok else value > 0)):
            raise InvalidInputError(
                f"Kinematics.{name} = {value}: must be a finite number "
                + (">= 0" if low_ok else "> 0")
            )
    blocks = kinematics.planner_blocks
    if (
        isinstance(blocks, bool)
        or not isinstance(blocks, int | np.integer)
        or blocks < 1
    ):
        raise InvalidInputError(
            f"Kinematics.planner_blocks = {blocks!r}: must be an integer >= 1"
        )
    return max_rate / 60.0, accel


def _gather(motions: Sequence[Motion]):
    """Kinds (codes), starts, ends (n, 3), feeds (mm/min) and sync flags as arrays.

    A motion starts where the previous one ended, as GRBL plans from its last target:
    only the first motion's ``start`` is read, and under ``TOL.strict`` every other
    ``start`` is checked against the previous ``end``.
    """
    n = len(motions)
    try:
        kinds = np.fromiter([_KIND_CODES[m.kind] for m in motions], np.int8, n)
    except KeyError as err:
        bad = next(m for m in motions if m.kind not in _KIND_CODES)
        raise InvalidInputError(
            f"line {bad.line}: motion kind {bad.kind!r} is not one of "
            f"{sorted(_KIND_CODES)}"
        ) from err
    ends = np.fromiter(chain.from_iterable(map(_END, motions)), np.float64, 3 * n)
    ends = ends.reshape(n, 3)
    feeds = np.fromiter([m.feed_mm_min for m in motions], np.float64, n)
    sync = np.fromiter(map(_SYNC, motions), np.bool_, n)
    starts = np.zeros((n, 3))
    if n:
        starts[0] = motions[0].start
        starts[1:] = ends[:-1]
    if (
        not (np.isfinite(ends).all() and np.isfinite(starts[:1]).all())
        or np.isnan(feeds).any()
    ):
        bad = ~np.isfinite(ends).all(axis=1) | np.isnan(feeds)
        bad[0] |= not np.isfinite(starts[0]).all()
        m = motions[int(np.flatnonzero(bad)[0])]
        raise InvalidInputError(
            f"line {m.line}: motion from {m.start} to {m.end} at {m.feed_mm_min} "
            "mm/min: coordinates must be finite and the feed a number"
        )
    if TOL.strict and n > 1:
        given = np.fromiter(
            chain.from_iterable(map(_START, motions)), np.float64, 3 * n
        )
        gap = np.abs(given.reshape(n, 3) - starts).max(axis=1)
        if (jumps := np.flatnonzero(gap > CONTINUITY_MM)).size:
            m, i = motions[int(jumps[0])], int(jumps[0])
            raise InvalidInputError(
                f"line {m.line}: motion starts at {m.start} but the previous motion "
                f"ended at {motions[i - 1].end}; motions must be continuous"
            )
    return kinds, starts, ends, feeds, sync


@dataclass(frozen=True, eq=False)
class _Arcs:
    """The arcs among the motions, one row each, as the chords need them."""

    index: np.ndarray
    """(a,) int64, ascending: the motion each arc is."""
    chords: np.ndarray
    """(a,) int64: how many chords GRBL cuts it into (:func:`arc_segment_counts`)."""
    axes: np.ndarray
    """(a, 3) int64: the plane's two axes, then its linear axis."""
    centre: np.ndarray
    """(a, 2) float64, mm: the centre in the plane's two axes."""
    radius: np.ndarray
    """(a,) float64, mm."""
    angle: np.ndarray
    """(a,) float64, rad: the start's angle about the centre."""
    sweep: np.ndarray
    """(a,) float64, rad: signed, negative clockwise."""
    linear: np.ndarray
    """(a, 2) float64, mm: the linear axis at the start and at the end (a helix)."""


def _arcs(motions, kinds, starts, ends, tolerance_mm: float) -> _Arcs:
    """The :class:`_Arcs` of ``motions``, after checking that each has a finite centre."""
    arc_index = np.flatnonzero(kinds == _ARC)
    arcs = [motions[i] for i in arc_index]
    if missing := [m for m in arcs if m.centre is None]:
        raise InvalidInputError(
            f"line {missing[0].line}: arc motion without a centre; the interpreter "
            "must set Motion.centre for G2/G3"
        )
    centre = np.array([m.centre for m in arcs], dtype=np.float64).reshape(-1, 3)
    plane = np.array([m.plane for m in arcs], dtype=np.int64).reshape(-1, 3)
    clockwise = np.array([m.clockwise for m in arcs], dtype=bool)
    turns = np.array([m.turns for m in arcs], dtype=np.float64)
    if not np.isfinite(centre).all():
        m = arcs[int(np.flatnonzero(~np.isfinite(centre).all(axis=1))[0])]
        raise InvalidInputError(f"line {m.line}: arc centre {m.centre} is not finite")
    rows = np.arange(arc_index.size)
    a0, a1, lin = plane[:, 0], plane[:, 1], plane[:, 2]
    s, e = starts[arc_index], ends[arc_index]
    c0, c1 = centre[rows, a0], centre[rows, a1]
    rx, ry = s[rows, a0] - c0, s[rows, a1] - c1
    tx, ty = e[rows, a0] - c0, e[rows, a1] - c1
    sweep = _arc_sweep_rad(rx, ry, tx, ty, clockwise, turns)
    radius = np.hypot(rx, ry)
    return _Arcs(
        index=arc_index.astype(np.int64),
        chords=arc_segment_counts(sweep, radius, tolerance_mm),
        axes=plane,
        centre=np.stack([c0, c1], axis=1),
        radius=radius,
        angle=np.arctan2(ry, rx),
        sweep=sweep,
        linear=np.stack([s[rows, lin], e[rows, lin]], axis=1),
    )


def _chunks(counts: np.ndarray, size: int):
    """``(lo, hi)`` runs of motions with about ``size`` blocks each (``counts``: per motion).

    A run ends at the first motion that takes it to ``size`` blocks or more, so a run
    is never empty and holds more only by that one motion's blocks.
    """
    n = counts.size
    if not n:
        return
    total = np.cumsum(counts)
    lo = 0
    while lo < n:
        before = total[lo - 1] if lo else 0
        hi = int(np.searchsorted(total, before + size, side="left")) + 1
        hi = min(max(hi, lo + 1), n)
        yield lo, hi
        lo = hi


def _chord_ends(lo: int, hi: int, counts, arcs: _Arcs, ends):
    """Ends (k, 3) and motion indices (k,) of the straight segments of motions lo..hi-1.

    Lines, rapids and probes give one segment ending at their end, dwells none, arcs
    ``counts`` chords: the last ends on the arc's end point, the others on the arc at
    equal steps of angle (and of the linear axis, for a helix).
    """
    local = counts[lo:hi]
    seg_motion = np.repeat(np.arange(lo, hi, dtype=np.int64), local)
    seg_end = ends[seg_motion]
    a_lo, a_hi = np.searchsorted(arcs.index, (lo, hi))
    if a_hi == a_lo:
        return seg_end, seg_motion
    rows = np.arange(a_lo, a_hi)
    inner = arcs.chords[rows] - 1  # the chords that end inside each arc
    first = np.cumsum(local) - local  # each motion's first segment in this run
    row = np.repeat(rows, inner)
    ordinal = np.arange(row.size, dtype=np.int64) + 1  # 1-based within its arc
    ordinal -= np.repeat(np.cumsum(inner) - inner, inner)
    where = np.repeat(first[arcs.index[rows] - lo], inner) + ordinal - 1
    fraction = ordinal / arcs.chords[row]
    angle = arcs.angle[row] + arcs.sweep[row] * fraction
    radius = arcs.radius[row]
    axes = arcs.axes[row]
    seg_end[where, axes[:, 0]] = arcs.centre[row, 0] + radius * np.cos(angle)
    seg_end[where, axes[:, 1]] = arcs.centre[row, 1] + radius * np.sin(angle)
    start, end = arcs.linear[row, 0], arcs.linear[row, 1]
    seg_end[where, axes[:, 2]] = start + (end - start) * fraction
    return seg_end, seg_motion


class _Blocks:
    """The planner blocks of a program, filled in chunks into arrays made once.

    ``capacity`` is the number of segments before zero-length ones are dropped, so
    the arrays are never copied to grow; :meth:`arrays` gives views of the filled part.
    """

    def __init__(self, capacity: int) -> None:
        self.first_start = np.zeros(3)
        self._points = np.zeros((capacity + 1, 3))
        self._motion = np.zeros(capacity, np.int64)
        self._columns = [np.zeros(capacity) for _ in range(4)]
        self._size = 0

    def add(self, ends, motion, *columns) -> None:
        """Append blocks: their ends, motion indices, nominal, accel, lengths, entry."""
        k, at = motion.size, self._size
        self._points[at + 1 : at + 1 + k] = ends
        self._motion[at : at + k] = motion
        for into, values in zip(self._columns, columns, strict=True):
            into[at : at + k] = values
        self._size += k

    def points(self) -> np.ndarray:
        """(k + 1, 3): where the first block starts, then where each block ends."""
        self._points[0] = self.first_start
        return self._points[: self._size + 1]

    def arrays(self):
        """Ends (k, 3), motion indices and the four columns, each (k,)."""
        k = self._size
        return (
            self._points[1 : k + 1],
            self._motion[:k],
            *(column[:k] for column in self._columns),
        )


def _arc_sweep_rad(rx, ry, tx, ty, clockwise, turns):
    """Signed angle (rad) an arc turns through: negative clockwise, full circle if closed.

    ``(rx, ry)`` is the start and ``(tx, ty)`` the end relative to the centre, in the
    plane's two axes; ``turns`` adds whole turns (a P word).
    """
    sweep = np.arctan2(rx * ty - ry * tx, rx * tx + ry * ty)
    sweep = np.where(
        clockwise & (sweep >= -ARC_ANGULAR_EPSILON_RAD), sweep - 2 * np.pi, sweep
    )
    sweep = np.where(
        ~clockwise & (sweep <= ARC_ANGULAR_EPSILON_RAD), sweep + 2 * np.pi, sweep
    )
    return sweep + np.where(clockwise, -2 * np.pi, 2 * np.pi) * turns


def arc_segment_counts(sweep_rad, radius_mm, tolerance_mm: float) -> np.ndarray:
    """Number of chords for arcs of ``sweep_rad`` at ``radius_mm``: GRBL's $12 rule.

    A chord whose sagitta is the tolerance has half-length ``sqrt(tol (2 r - tol))``;
    the arc length divided by that chord length, rounded down, at least 1. Rounding
    down lets the sagitta exceed the tolerance by up to a factor ``((n + 1) / n)^2``,
    as on the controller. Below ``r = tol`` that formula reads the sagitta on the
    wrong side of the centre and asks for ever more chords as ``r`` nears ``tol / 2``
    (GRBL's count overflows there); such small arcs get the fewest chords that keep
    the sagitta within the tolerance instead, which is one when ``r <= tol / 2``.
    """
    radius = np.asarray(radius_mm, dtype=np.float64)
    sweep = np.abs(np.asarray(sweep_rad, dtype=np.float64))
    big = radius >= tolerance_mm
    half_chord = np.sqrt(
        np.where(big, tolerance_mm * (2.0 * radius - tolerance_mm), 1.0)
    )
    counts = np.floor(0.5 * sweep * radius / half_chord)
    # small arcs: a chord of angle phi has sagitta r (1 - cos(phi / 2))
    cos_half = np.clip(1.0 - tolerance_mm / np.maximum(radius, 1e-300), -1.0, 1.0)
    small = np.ceil(sweep / (2.0 * np.arccos(cos_half)) - 1e-9)
    return np.maximum(np.where(big, counts, small), 1).astype(np.int64)


def _stops_before(kinds, sync, seg_motion) -> np.ndarray:
    """(k,) bool: the machine is at rest when block ``j`` starts.

    True for the first block, and for a block when a sync, a dwell or a probe lies
    between it and the previous block (zero-length motions pass their sync on).
    """
    k = seg_motion.size
    halts = kinds == _DWELL
    halts |= kinds == _PROBE
    boundary = sync | halts
    boundary[1:] |= halts[:-1]  # stop after a dwell or probe too
    seen = np.cumsum(boundary)
    stops = np.ones(k, dtype=bool)
    if k > 1:
        stops[1:] = seen[seg_motion[1:]] > seen[seg_motion[:-1]]
    return stops


def _max_entry_speeds_sq(units, nominal, accel, deviation_mm: float) -> np.ndarray:
    """(k,) float64, mm^2/s^2: the highest entry speed of each block, squared.

    The junction-deviation speed with the previous block (``units`` is (3, k)),
    capped by both blocks' nominal speeds; 0 for the first block.
    """
    k = nominal.size
    max_entry = np.zeros(k)
    if k < 2:
        return max_entry
    prev, cur = units[:, :-1], units[:, 1:]
    cos_theta = -np.sum(prev * cur, axis=0)
    turn = cur - prev
    turn_len = np.sqrt(np.sum(turn * turn, axis=0))
    bend = np.flatnonzero(np.abs(cos_theta) <= JUNCTION_COS_LIMIT)
    junction_sq = np.where(cos_theta > JUNCTION_COS_LIMIT, 0.0, np.inf)
    # acceleration along the difference of the unit vectors, limited per axis
    turn_accel = turn_len[bend] / np.max(np.abs(turn[:, bend]) / accel[:, None], axis=0)
    sin_half = np.sqrt(0.5 * (1.0 - cos_theta[bend]))
    junction_sq[bend] = turn_accel * deviation_mm * sin_half / (1.0 - sin_half)
    nominal_sq = nominal * nominal
    max_entry[1:] = np.minimum(junction_sq, np.minimum(nominal_sq[1:], nominal_sq[:-1]))
    return max_entry


def _plan_speeds_sq(max_entry_sq, reach_sq, planner_blocks: int) -> np.ndarray:
    """(k + 1,) float64, mm^2/s^2: the speed squared at each block boundary.

    Entry ``i`` is where block ``i`` starts; the last is the program's end (0).
    ``reach_sq`` is ``2 a L`` per block: the change of speed squared it allows.
    """
    k = max_entry_sq.size
    # backward: limit[m] = the entry of block m if the machine stops at the end of
    # block m + planner_blocks - 2, which is the last one buffered while block m - 1 runs
    limit = np.zeros(k + 1)
    scratch = np.zeros(k)
    for _ in range(planner_blocks - 1):
        np.add(limit[1:], reach_sq, out=scratch)
        np.minimum(max_entry_sq, scratch, out=limit[:k])
    limit[0] = 0.0
    # forward: s[i + 1] = min(limit[i + 1], s[i] + reach[i]) from s[0] = 0. Each step
    # is x -> min(c, x + d), and composing two such maps gives another, so a doubling
    # scan composes spans of 1, 2, 4, ... blocks. Once doubling the span changes
    # nothing, no longer acceleration run binds either (a run that binds at its end
    # binds at every block along it). Sums stay local to each run, so no cancellation.
    speeds_sq = limit
    run = np.zeros(k + 1)
    run[1:] = reach_sq
    span = 1
    while span <= k:
        candidate = speeds_sq[:-span] + run[span:]
        if not (candidate < speeds_sq[span:]).any():
            break
        np.minimum(speeds_sq[span:], candidate, out=speeds_sq[span:])
        run[span:] = run[span:] + run[:-span]
        span *= 2
    return speeds_sq


def _profile_times(entry_sq, nominal, accel, lengths):
    """Trapezoid (or triangle) time of each block, and its peak speed (mm/s).

    Worked out over chunks of :data:`CHUNK_BLOCKS`, each into the two results.
    """
    k = nominal.size
    times, peak = np.zeros(k), np.zeros(k)
    for lo in range(0, k, CHUNK_BLOCKS):
        hi = min(lo + CHUNK_BLOCKS, k)
        v0_sq, v1_sq = entry_sq[lo:hi], entry_sq[lo + 1 : hi + 1]
        a, length, cap = accel[lo:hi], lengths[lo:hi], nominal[lo:hi]
        peak_sq = np.minimum(cap * cap, 0.5 * (2.0 * a * length + v0_sq + v1_sq))
        peak_sq = np.maximum(peak_sq, np.maximum(v0_sq, v1_sq))
        top = np.sqrt(peak_sq, out=peak[lo:hi])
        ramps = (2.0 * peak_sq - v0_sq - v1_sq) / (2.0 * a)
        cruise = np.maximum(length - ramps, 0.0)
        times[lo:hi] = (2.0 * top - np.sqrt(v0_sq) - np.sqrt(v1_sq)) / a + cruise / top
    return times, peak
