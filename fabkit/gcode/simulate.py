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
    axes allow (GRBL quietly slows down to their max rates); a laser power above S max.

Warnings of one kind are reported once, with the first line and how many more lines
have the same problem, so a program with a systematic mistake stays readable.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from fabkit.gcode.interpreter import interpret
from fabkit.gcode.machine import Machine
from fabkit.gcode.parser import parse_program
from fabkit.gcode.planner import Plan, plan
from fabkit.gcode.program import ARC, DWELL, LINEAR, PROBE, RAPID, Motion

__all__ = ["Finding", "Simulation", "simulate"]

SURFACE_TOL_MM = 1e-6
"""How far below work Z = 0 a point must be to count as below the stock surface."""

MAX_LISTED = 20
"""Errors listed one by one before the rest are only counted."""


@dataclass(frozen=True)
class Finding:
    """An error or warning: where (1-based line), what, and how often it recurs."""

    line: int
    message: str
    code: int | None = None
    more: int = 0  # further lines with the same problem

    def __str__(self) -> str:
        tail = f" (and {self.more} more lines)" if self.more else ""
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
    errors: tuple[Finding, ...]
    warnings: tuple[Finding, ...]
    motion_list: tuple[Motion, ...] = field(repr=False, default=())
    plan: Plan | None = field(repr=False, default=None)
    work_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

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
            "cut_mm": self.cut_mm,
            "feed_mm": self.feed_mm,
            "rapid_mm": self.rapid_mm,
            "work_extents_mm": box(self.work_extents),
            "machine_extents_mm": box(self.machine_extents),
            "errors": findings(self.errors),
            "warnings": findings(self.warnings),
            "ok": self.ok,
        }


class _Collector:
    """Findings grouped by kind: the first line of each kind, and a count."""

    def __init__(self) -> None:
        self.first: dict[str, Finding] = {}
        self.count: dict[str, int] = {}

    def add(self, kind: str, line: int, message: str, code: int | None = None) -> None:
        if kind not in self.first:
            self.first[kind] = Finding(line, message, code)
            self.count[kind] = 0
        else:
            self.count[kind] += 1

    def findings(self) -> tuple[Finding, ...]:
        out = [
            Finding(f.line, f.message, f.code, self.count[k])
            for k, f in self.first.items()
        ]
        return tuple(sorted(out, key=lambda f: f.line))


def _is_cutting(m: Motion, work_z_low: float) -> bool:
    """A feed move that removes material: laser on, or spindle on below the surface."""
    if m.kind not in (LINEAR, ARC):
        return False
    if m.laser:
        return m.spindle in (3, 4) and m.power > 0
    return m.spindle in (3, 4) and work_z_low < -SURFACE_TOL_MM


def simulate(
    text: str,
    machine: Machine,
    *,
    laser_mode: bool | None = None,
    work_offset: tuple[float, float, float] | None = None,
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

    Returns
    -------
    Simulation
    """
    laser = machine.is_laser if laser_mode is None else bool(laser_mode)
    origin = tuple(machine.work_origin_mm if work_offset is None else work_offset)
    errors = _Collector()
    blocks, parse_errors = parse_program(text, strict=False)
    listed: list[Finding] = []
    for err in parse_errors:
        listed.append(
            Finding(err.line_number or 0, _bare(err), getattr(err, "code", None))
        )
    program = interpret(
        blocks, strict=False, laser_mode=laser, work_offsets={540: origin}
    )
    for err in program.errors:
        listed.append(
            Finding(err.line_number or 0, _bare(err), getattr(err, "code", None))
        )
    motions = tuple(program.motions)
    warnings = _Collector()
    timing = plan(motions, machine.kinematics) if motions else None

    low, high = (np.asarray(b, float) for b in machine.machine_bounds)
    points_m = _motion_points(motions, timing)
    machine_box = work_box = None
    cut = feed = rapid = 0.0
    s_max = machine.s_max
    for k, m in enumerate(motions):
        pts = points_m[k]
        wz = pts[:, 2] - origin[2]
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        if m.kind == RAPID:
            rapid += length
        elif m.kind in (LINEAR, ARC, PROBE):
            feed += length
            if _is_cutting(m, float(wz.min())):
                cut += length if m.laser else _length_below_surface(pts, wz)
        path = pts[1:] if len(pts) > 1 else pts  # its start is the last end
        outside = (path < low - 1e-6) | (path > high + 1e-6)
        if outside.any():
            i, axis = np.argwhere(outside)[0]
            side = "low" if path[i, axis] < low[axis] else "high"
            errors.add(
                f"travel-{axis}-{side}",
                m.line,
                f"{'XYZ'[axis]} = {path[i, axis]:.3f} mm (machine) is outside the "
                f"travel {low[axis]:.3f} .. {high[axis]:.3f} mm of {machine.name}; "
                "move the work origin or shrink the job",
            )
        # a rapid straight up out of a cut is normal; one that ends below the surface
        # or moves sideways while below it runs the tool through the stock
        sideways = np.hypot(*np.subtract(m.end, m.start)[:2]) > 1e-9
        if m.kind == RAPID and (
            wz[-1] < -SURFACE_TOL_MM or (sideways and wz.min() < -SURFACE_TOL_MM)
        ):
            warnings.add(
                "rapid-below",
                m.line,
                f"rapid (G0) below the stock surface (work Z {wz.min():.3f} mm): "
                "rapids should stay above Z 0",
            )
        below = wz.min() < -SURFACE_TOL_MM
        if m.kind in (LINEAR, ARC) and not m.laser and m.spindle == 0 and below:
            warnings.add(
                "cut-spindle-off",
                m.line,
                f"feed move below the stock surface (work Z {wz.min():.3f} mm) "
                "with the spindle off: add M3 S... before cutting",
            )
        fires = m.spindle in (3, 4) and m.power > 0
        if m.kind == RAPID and machine.is_laser and not m.laser and fires:
            warnings.add(
                "laser-g0",
                m.line,
                "the laser is on during G0 because the controller is not in laser "
                "mode ($32=0): set $32=1 or turn the laser off (M5) before rapids",
            )
        if m.kind in (LINEAR, ARC, PROBE) and math.isfinite(m.feed_mm_min):
            limit = _axis_limited_rate(m, machine)
            if m.feed_mm_min > limit * (1 + 1e-9):
                warnings.add(
                    "feed-above-max",
                    m.line,
                    f"F{m.feed_mm_min:g} mm/min is above what the moving axes allow "
                    f"({limit:.0f} mm/min); GRBL will run at {limit:.0f}",
                )
        if m.spindle and s_max and m.power > s_max * (1 + 1e-9):
            warnings.add(
                "power-above-max",
                m.line,
                f"S{m.power:g} is above S max {s_max:g} ($30); the controller clamps it",
            )
    if motions:
        # the job's own extents: every point of every motion, but not where the
        # machine was before the first one (home, usually)
        first = points_m[0][1:] if len(points_m[0]) > 1 else points_m[0]
        every = np.vstack([first, *(points_m[k] for k in range(1, len(motions)))])
        machine_box = (every.min(axis=0), every.max(axis=0))
        shift = np.asarray(origin, float)
        work_box = (machine_box[0] - shift, machine_box[1] - shift)
    found = sorted(listed + list(errors.findings()), key=lambda f: f.line)
    if len(found) > MAX_LISTED:
        rest = len(found) - MAX_LISTED
        last = found[MAX_LISTED - 1]
        found = [
            *found[: MAX_LISTED - 1],
            Finding(last.line, last.message, last.code, last.more + rest),
        ]
    return Simulation(
        machine=machine.name,
        laser_mode=laser,
        lines=text.count("\n") + (0 if text.endswith("\n") or not text else 1),
        motions=len(motions),
        time_s=float(timing.total_s) if timing is not None else 0.0,
        cut_mm=cut,
        feed_mm=feed,
        rapid_mm=rapid,
        work_extents=work_box,
        machine_extents=machine_box,
        errors=tuple(found),
        warnings=warnings.findings(),
        motion_list=motions,
        plan=timing,
        work_offset=origin,
    )


def _length_below_surface(points: np.ndarray, work_z: np.ndarray) -> float:
    """Length of the polyline ``points`` where work Z < 0 (segments clipped at 0)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    z0, z1 = work_z[:-1], work_z[1:]
    lo, hi = np.minimum(z0, z1), np.maximum(z0, z1)
    span = hi - lo
    with np.errstate(divide="ignore", invalid="ignore"):
        part = np.where(span > 0, np.clip(-lo / span, 0.0, 1.0), (lo < 0).astype(float))
    return float((seg * part).sum())


def _bare(err: Exception) -> str:
    """The message of a GCodeError without its ``line N: `` prefix."""
    text = str(err)
    if text.startswith("line ") and ": " in text:
        return text.split(": ", 1)[1]
    return text


def _axis_limited_rate(m: Motion, machine: Machine) -> float:
    d = np.subtract(m.end, m.start)
    n = float(np.linalg.norm(d))
    if n == 0:
        return math.inf
    u = np.abs(d) / n
    rates = np.asarray(machine.kinematics.max_rate_mm_min, float)
    with np.errstate(divide="ignore"):
        return float(np.min(np.where(u > 1e-12, rates / u, np.inf)))


def _motion_points(motions, timing: Plan | None) -> Mapping[int, np.ndarray]:
    """Motion index -> (k, 3) machine points along it (arcs as planned segments)."""
    out: dict[int, np.ndarray] = {}
    if timing is not None:
        index = np.asarray(timing.segments.motion_indices)
        starts = np.asarray(timing.segments.starts_mm)
        ends = np.asarray(timing.segments.ends_mm)
        order = np.argsort(index, kind="stable")
        index, starts, ends = index[order], starts[order], ends[order]
        cuts = np.flatnonzero(np.diff(index)) + 1
        for group_s, group_e, ids in zip(
            np.split(starts, cuts),
            np.split(ends, cuts),
            np.split(index, cuts),
            strict=True,
        ):
            if len(ids):
                out[int(ids[0])] = np.vstack([group_s[:1], group_e])
    for k, m in enumerate(motions):
        if k not in out:
            out[k] = np.array([m.start, m.end], float)
        if m.kind == DWELL:
            out[k] = np.array([m.start], float)
    return out
