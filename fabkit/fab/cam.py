"""CAM: one GRBL program per sheet, for a router or a laser cutter.

GRBL has no cutter compensation (G41/G42 answer error 20) and no canned cycles, so the
tool paths carry their own offsets (:mod:`fabkit.fab.offset`): outlines are cut with
the tool centre outside the part, holes with it inside, so that what is left is the
designed shape. Work coordinates: X, Y on the sheet (mm, origin at its lower-left
corner), Z 0 on the stock's top face; the operator sets G54 there.

Router program, in this order (the usual order of workshop CAM tools):

1. preamble: ``G21 G90 G17 G94 G54`` (every mode the program relies on: GRBL
   keeps modes between jobs), the tool up to the safe height, spindle on, a dwell
   for the spindle to reach speed;
2. labels, engraved as single strokes, shallow;
3. holes, as helices (G2/G3) down to the through depth, then one flat circle;
4. outlines, in depth passes no deeper than the step-down down to the thickness plus
   the breakthrough, each pass entered on a ramp along the path; on the passes below
   the tab height the tool lifts over the holding tabs so that parts stay in the sheet;
5. epilogue: safe height, ``M5``, park at X0 Y0, ``M30``.

Laser program: ``M4`` (dynamic power, GRBL's laser mode), S within [0, S max], no Z
moves, kerf compensation, engraving at its own power and speed, holes and outlines cut
``cut_passes`` times, air assist (M8/M9) where the profile asks, and every travel a
G0, during which GRBL keeps the laser off.

Within each phase the features are visited in the order :func:`fabkit.fab.order.
visit_order` finds (nearest neighbour, then 2-opt and Or-opt); rapids happen only at
the safe height. Coordinates are written with 3 decimals (GRBL works in 0.001 mm),
feeds and powers as integers, every line far below GRBL's 80 characters, and no
segment shorter than the machine can stream at its feed (about feed x 5 ms) except
where the geometry needs it. Part and sheet ids are in comments.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fabkit.errors import InvalidInputError, counted
from fabkit.fab.offset import circle_path_radius, oriented, tool_path
from fabkit.fab.order import visit_order
from fabkit.gcode.simulate import NO_AIR_NOTE

__all__ = [
    "CamProgram",
    "SheetPart",
    "laser_program",
    "router_program",
    "router_programs",
]

PATH_TOLERANCE_MM = 0.005
"""How far beyond the tool radius an offset path may stray (chords of the corners)."""

STREAM_S = 0.005
"""GRBL streams a segment in about this long; shorter segments starve its planner."""
ENGRAVE_TOLERANCE_MM = 0.02
"""How far the engraving may stray from a label's strokes where short segments are
dropped: as far as the cut check lets a cut stray from its arcs (arc_tolerance_mm)."""


@dataclass(frozen=True)
class SheetPart:
    """One part on a sheet: outline, holes (x, y, diameter) and label strokes, mm."""

    id: str
    outline: np.ndarray
    holes: tuple[tuple[float, float, float], ...] = ()
    strokes: tuple[np.ndarray, ...] = ()


@dataclass(frozen=True)
class CamProgram:
    """A sheet's program and what it took to make it."""

    text: str
    sheet: int
    through_z_mm: float
    """Work Z at or below which a move cuts through (routers: tab lifts included)."""
    tool_diameter_mm: float
    """The bit, or the laser's kerf."""
    travel_mm: float
    plain_travel_mm: float
    """Rapid travel in the optimised order, and in the plain part order."""
    notes: tuple[str, ...] = ()
    """What the program does otherwise than the profile asks (fewer tabs on a part
    whose outline is too short for them), one sentence each."""

    @property
    def lines(self) -> int:
        """Lines in the program."""
        return self.text.count("\n")


class _Writer:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def __call__(self, line: str) -> None:
        self.lines.append(line)

    def comment(self, text: str) -> None:
        clean = "".join(ch for ch in text if ch not in "()\n\r")[:76]  # lines < 80
        self.lines.append(f"({clean})")

    @property
    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def _xy(p) -> str:
    return f"X{p[0]:.3f} Y{p[1]:.3f}"


def _thinned(
    points: np.ndarray, min_len: float, tolerance: float = ENGRAVE_TOLERANCE_MM
) -> np.ndarray:
    """Drop interior points closer than ``min_len`` to the last kept one.

    A dropped point stays within ``tolerance`` of the path kept: where it would not
    (a tight curve of a small letter), the dropped point farthest from its chord is
    kept after all, until none strays. Without that bound the laser's engraving ran
    0.08-0.19 mm off the strokes of 2-4 mm letters.
    """
    if len(points) <= 2 or min_len <= 0:
        return points
    kept = [0]
    for k in range(1, len(points) - 1):
        if np.hypot(*(points[k] - points[kept[-1]])) >= min_len:
            kept.append(k)
    kept.append(len(points) - 1)
    out = [kept[0]]
    for a, b in itertools.pairwise(kept):
        out += _within(points, a, b, tolerance)
    return points[out]


def _within(points: np.ndarray, a: int, b: int, tolerance: float) -> list[int]:
    """Indices after ``a`` up to ``b`` to keep so points a..b stay near the chords."""
    if b - a < 2:
        return [b]
    inner = points[a + 1 : b]
    start, chord = points[a], points[b] - points[a]
    length2 = float(chord @ chord)
    t = np.clip((inner - start) @ chord / length2, 0.0, 1.0) if length2 else 0.0
    off = np.linalg.norm(inner - (start + np.outer(t, chord)), axis=1)
    worst = int(np.argmax(off))
    if off[worst] <= tolerance:
        return [b]
    k = a + 1 + worst
    return _within(points, a, k, tolerance) + _within(points, k, b, tolerance)


def _walk(path: np.ndarray, s0: float, s1: float) -> tuple[np.ndarray, np.ndarray]:
    """Points of the closed ``path`` from arc length ``s0`` to ``s1``, and where.

    Arc lengths grow past the perimeter over further laps. The points are the one at
    ``s0``, every vertex strictly between (more than 1e-9 mm from the last point
    taken and from ``s1``), and the one at ``s1``.
    """
    ring = np.vstack([path, path[:1]])
    seg = np.linalg.norm(np.diff(ring, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if not seg.min() > 4e-9:  # vertices this close are not taken one by one below
        return _walk_stepwise(ring, seg, cum, s0, s1)
    # the vertices' arc lengths over the laps from s0's up to s1's: lap l has
    # l * total + cum[1:], increasing by more than 1e-9 from one to the next
    first_lap, last_lap = math.floor(s0 / total), math.floor(s1 / total) + 1
    laps = np.arange(first_lap, last_lap + 1, dtype=np.float64) * total
    between = (laps[:, None] + cum[None, 1:]).ravel()
    between = between[(between > s0 + 1e-9) & (between < s1 - 1e-9)]
    where = np.concatenate([[s0], between, [s1]])
    return _at(ring, seg, cum, where), where


def _at(
    ring: np.ndarray, seg: np.ndarray, cum: np.ndarray, s: np.ndarray
) -> np.ndarray:
    """Points (k, 2) of the closed ring at arc lengths ``s`` (k,), over any lap."""
    s = np.remainder(s, cum[-1])
    k = np.minimum(np.searchsorted(cum, s, side="right") - 1, len(seg) - 1)
    t = np.where(seg[k] > 0, (s - cum[k]) / np.where(seg[k] > 0, seg[k], 1.0), 0.0)
    return ring[k] + t[:, None] * (ring[k + 1] - ring[k])


def _walk_stepwise(
    ring: np.ndarray, seg: np.ndarray, cum: np.ndarray, s0: float, s1: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_walk` one vertex at a time, for paths with (near) repeated vertices."""
    total = cum[-1]
    where = [s0]
    laps = math.floor(s0 / total)
    s = s0
    while True:
        base = laps * total
        nxt = [base + c for c in cum[1:] if base + c > s + 1e-9]
        if not nxt:
            laps += 1
            continue
        s_next = nxt[0]
        if s_next >= s1 - 1e-9:
            break
        where.append(s_next)
        s = s_next
    where.append(s1)
    at = np.asarray(where, dtype=np.float64)
    return _at(ring, seg, cum, at), at


def _strokes(parts: Sequence[SheetPart], min_len: float) -> list:
    """(part id, stroke) of every label stroke, thinned to ``min_len`` segments."""
    out = [
        (p.id, _thinned(np.asarray(s, float), min_len))
        for p in parts
        for s in p.strokes
    ]
    return [(pid, s) for pid, s in out if len(s) >= 2]


def _pass_depths(through: float, step_down: float) -> list[float]:
    n = max(1, math.ceil(through / step_down - 1e-9))
    return [through * (k + 1) / n for k in range(n)]


def _order(entries, exits, start, optimise=True):
    """Visiting order of features (by entry and exit point), with travel in mm.

    Returns the order, its travel, and the travel of the plain order.
    """
    tour = visit_order(
        np.asarray(entries, float),
        np.asarray(exits, float),
        start=start,
        effort=1.0 if optimise else 0.0,
    )
    if not optimise:
        return list(range(len(entries))), tour.plain_travel_mm, tour.plain_travel_mm
    return list(tour.order), tour.travel_mm, tour.plain_travel_mm


def router_program(
    parts: Sequence[SheetPart],
    material,
    machine,
    *,
    sheet: int,
    sheets: int,
    optimise: bool = True,
    part: str = "all",
) -> CamProgram:
    """The router program of one sheet (see the module docstring).

    ``part`` is ``"all"`` (labels, holes, outlines with the cutting tool),
    ``"engrave"`` (the labels alone, with the profile's engraving tool) or ``"cut"``
    (holes and outlines); :func:`router_programs` picks them for a material.

    Raises
    ------
    InvalidInputError
        A hole smaller than the tool (naming the part), or a material without a
        [router] section.
    """
    cut = material.router
    if cut is None:
        raise InvalidInputError(
            f"material {material.name}: no [router] section; it is a "
            f"{material.process} profile, choose a router material for {machine.name}"
        )
    if machine.spindle is None:
        raise InvalidInputError(
            f"machine {machine.name}: no [spindle] section; it is a {machine.kind}, "
            "not a router"
        )
    if part not in ("all", "engrave", "cut"):
        raise InvalidInputError(f"router_program: part {part!r} is not all/engrave/cut")
    engrave_only = part == "engrave"
    r = 0.5 * cut.tool_diameter_mm
    t = material.thickness
    through = t + cut.breakthrough_mm
    z_tab = -(t - cut.tab_height_mm)
    min_seg = cut.feed_mm_min / 60.0 * STREAM_S
    w = _Writer()
    w.comment(
        f"fabkit sheet {sheet} of {sheets}: {counted(len(parts), 'part')}, {material.name}"
    )
    tool = cut.engrave_tool_diameter_mm if engrave_only else cut.tool_diameter_mm
    rpm = (
        (cut.engrave_spindle_rpm or cut.spindle_rpm)
        if engrave_only
        else cut.spindle_rpm
    )
    what = {"all": "", "engrave": " engraving only, run first", "cut": " cut"}[part]
    w.comment(f"router {machine.name}, tool {tool:g} mm{what}")
    # the stock's thickness: simulate and send put the dry run's Z0 on its top
    # (fabkit.gcode.simulate.stock_of)
    w.comment(
        f"{'climb' if cut.climb else 'conventional'} milling, Z0 = stock top, "
        f"stock {t:g} mm"
    )
    # operator notes (fabkit.gcode.simulate.operator_notes): send says them first
    if engrave_only:
        w.comment(f"operator: the {tool:g} mm engraving tool in, Z0 on the stock top")
    elif part == "cut":
        w.comment(f"operator: the {tool:g} mm end mill in, Z0 on the stock top again")
    w("G21 G90 G17 G94 G54")  # every mode it relies on: GRBL keeps them between jobs
    w(f"G0 Z{cut.safe_z_mm:.3f}")
    w(f"M3 S{round(machine.spindle.s_for_rpm(rpm))}")
    # the spindle's own ramp (machine) or the material's wish, whichever is longer;
    # the resume preamble waits the machine's
    spin_up = max(cut.spin_up_s, machine.spindle.spin_up_s)
    if spin_up > 0:
        w(f"G4 P{spin_up:g}")
    here = np.zeros(2)
    travel = plain = 0.0

    # 1. engraving
    strokes = _strokes(parts, min_seg) if part != "cut" else []
    if strokes:
        w.comment("engrave labels")
        order, tr, pl = _order(
            [s[0] for _, s in strokes], [s[-1] for _, s in strokes], here, optimise
        )
        travel, plain = travel + tr, plain + pl
        last = None
        for k in order:
            pid, s = strokes[k]
            if pid != last:
                w.comment(f"label {pid}")
                last = pid
            w(f"G0 {_xy(s[0])}")
            w(f"G0 Z{cut.retract_z_mm:.3f}")
            w(f"G1 Z{-cut.engrave_depth_mm:.3f} F{round(cut.engrave_plunge_mm_min)}")
            w(f"G1 {_xy(s[1])} F{round(cut.engrave_feed_mm_min)}")
            for p in s[2:]:
                w(_xy(p))
            w(f"G0 Z{cut.safe_z_mm:.3f}")
            here = s[-1]

    # 2. holes: helices, then a flat circle at the through depth
    holes = []
    for p in parts if not engrave_only else ():
        for hx, hy, d in p.holes:
            try:
                rc = circle_path_radius(d, cut.tool_diameter_mm)
            except InvalidInputError as exc:
                raise InvalidInputError(f"part {p.id}: {exc}") from None
            holes.append((p.id, hx, hy, rc))
    if holes:
        w.comment("holes")
        starts = [(hx + rc, hy) for _, hx, hy, rc in holes]
        order, tr, pl = _order(starts, starts, here, optimise)
        travel, plain = travel + tr, plain + pl
        arc = "G3" if cut.climb else "G2"  # inside a hole climb runs counter-clockwise
        for k in order:
            pid, hx, hy, rc = holes[k]
            w.comment(f"hole of {pid}")
            sx, sy = hx + rc, hy
            w(f"G0 X{sx:.3f} Y{sy:.3f}")
            w(f"G0 Z{cut.retract_z_mm:.3f}")
            w(f"G1 Z0.000 F{round(cut.plunge_mm_min)}")
            if rc < 1e-3:  # the hole is the tool: drill it
                w(f"G1 Z{-through:.3f}")
            else:
                pitch = cut.step_down_mm
                if cut.ramp_angle_deg > 0:
                    pitch = min(
                        pitch,
                        2 * math.pi * rc * math.tan(math.radians(cut.ramp_angle_deg)),
                    )
                z = 0.0
                while z > -through + 1e-9:
                    z_was, z = z, max(z - pitch, -through)
                    helix_feed = _descent_feed(cut, 2 * math.pi * rc, z_was - z)
                    w(f"{arc} X{sx:.3f} Y{sy:.3f} Z{z:.3f} I{-rc:.3f} J0 F{helix_feed}")
                w(f"{arc} X{sx:.3f} Y{sy:.3f} I{-rc:.3f} J0 F{round(cut.feed_mm_min)}")
            w(f"G0 Z{cut.safe_z_mm:.3f}")
            here = np.array([sx, sy])

    # 3. outlines: depth passes, ramped entries, tabs on the deep passes
    paths = []
    short: list[tuple[str, int]] = []  # parts whose outline holds fewer tabs
    for p in parts if not engrave_only else ():
        for ring in tool_path(
            p.outline,
            r,
            outside=True,
            tolerance_mm=PATH_TOLERANCE_MM,
            min_segment_mm=min_seg,
        ):
            paths.append((p.id, oriented(ring, cut.climb, True)))
    if paths:
        w.comment("outlines")
        order, tr, pl = _order(
            [q[0] for _, q in paths], [q[0] for _, q in paths], here, optimise
        )
        travel, plain = travel + tr, plain + pl
        depths = _pass_depths(through, cut.step_down_mm)
        for k in order:
            pid, path = paths[k]
            w.comment(f"outline of {pid}")
            tabs = _outline(w, path, depths, cut, z_tab, r)
            if tabs < cut.tab_count:
                short.append((pid, tabs))
            here = path[0]

    if w.lines[-1] != f"G0 Z{cut.safe_z_mm:.3f}":  # an outline ends there already
        w(f"G0 Z{cut.safe_z_mm:.3f}")
    w("M5")
    w("G0 X0.000 Y0.000")
    w("M30")
    if engrave_only:
        return CamProgram(w.text, sheet, -cut.engrave_depth_mm, tool, travel, plain)
    notes = ()
    if short:
        listed = ", ".join(f"{pid} {n}" for pid, n in short[:5])
        more = f" and {len(short) - 5} more" if len(short) > 5 else ""
        notes = (
            f"{len(short)} parts hold fewer than the profile's {cut.tab_count} tabs "
            f"(no more tabs of {cut.tab_width_mm:g} mm and the tool fit their "
            f"outlines: {listed}{more}); a part with none is cut "
            "free and may move: take those out by hand, or lower tab_count or "
            "tab_width_mm",
        )
    return CamProgram(
        w.text,
        sheet,
        z_tab if cut.tab_count else -through,
        cut.tool_diameter_mm,
        travel,
        plain,
        notes,
    )


def router_programs(
    parts: Sequence[SheetPart], material, machine, *, sheet: int, sheets: int
) -> dict[str, CamProgram]:
    """A sheet's router programs by file-name suffix, in the order they run.

    ``{"": everything}``, or, when the material engraves with a tool of its own,
    ``{"-engrave": the labels, "": holes and outlines}``: the engraving runs first,
    while the sheet is whole.
    """
    if material.router is not None and material.router.engraves_separately:
        return {
            "-engrave": router_program(
                parts, material, machine, sheet=sheet, sheets=sheets, part="engrave"
            ),
            "": router_program(
                parts, material, machine, sheet=sheet, sheets=sheets, part="cut"
            ),
        }
    return {"": router_program(parts, material, machine, sheet=sheet, sheets=sheets)}


def _descent_feed(cut, run: float, drop: float) -> int:
    """Feed (mm/min, along the path as GRBL's F is) of a move ``run`` across, ``drop`` down.

    The cutting feed, unless Z would then go down faster than the plunge feed. On a
    ramp or a helix the angle limits the tool's load: at the plunge feed along the
    path, a 5° ramp would lower Z at a twelfth of the plunge feed. A plunge straight
    down gets the plunge feed.
    """
    feed = round(cut.feed_mm_min)
    if abs(drop) <= 1e-12:
        return feed
    limit = math.floor(cut.plunge_mm_min * math.hypot(run, drop) / abs(drop))
    return max(1, min(feed, limit))


def _tab_intervals(total: float, count: int, width: float) -> list[tuple[float, float]]:
    """Arc-length intervals of the path where the tool lifts over a tab.

    ``count`` tabs, or as many as fit with some path left between them (a short
    outline holds fewer; the caller says so).
    """
    if width > 0:
        count = min(count, math.ceil(total / width) - 1)
    if count <= 0:
        return []
    step = total / count
    return [
        ((k + 0.5) * step - width / 2, (k + 0.5) * step + width / 2)
        for k in range(count)
    ]


def _outline(w: _Writer, path: np.ndarray, depths, cut, z_tab: float, r: float) -> int:
    """Every depth pass of one closed tool path: a ramped entry, then a full lap.

    Returns the number of holding tabs the path got.

    Ramps and laps alike never go below ``z_tab`` over a tab: a ramp that reaches
    below the tab height while it crosses a tab (the deep passes start with one)
    would cut the tab away.
    """
    ring = np.vstack([path, path[:1]])
    total = float(np.linalg.norm(np.diff(ring, axis=0), axis=1).sum())
    tabs = _tab_intervals(total, cut.tab_count, cut.tab_width_mm + 2 * r)
    w(f"G0 {_xy(path[0])}")
    w(f"G0 Z{cut.retract_z_mm:.3f}")
    w(f"G1 Z0.000 F{round(cut.plunge_mm_min)}")
    z_prev = 0.0
    along = _Along(w, path, total, tabs, z_tab, cut)
    s = 0.0  # where along the path the tool is (arc length, grows over the laps)
    for depth in depths:
        z = -depth
        ramp = 0.0
        if cut.ramp_angle_deg > 0:
            ramp = min((z_prev - z) / math.tan(math.radians(cut.ramp_angle_deg)), total)
        if ramp > 1e-6:
            along.cut(s, s + ramp, z_prev, z)  # ramp entry
            s += ramp
        else:
            along.plunge(z)
        along.cut(s, s + total, z, z)
        s += total
        z_prev = z
    w(f"G0 Z{cut.safe_z_mm:.3f}")
    return len(tabs)


class _Along:
    """Moves along a closed tool path, Z linear in arc length, lifted over tabs.

    ``tabs`` are arc-length intervals of one lap; over them the tool stays at or
    above ``z_tab`` (lifting straight up where a tab starts and going straight down
    where it ends); a ramp is split where it crosses ``z_tab`` so that every move is
    exact.
    """

    def __init__(self, w, path, total, tabs, z_tab, cut) -> None:
        self.w, self.path, self.total, self.tabs, self.z_tab = (
            w,
            path,
            total,
            tabs,
            z_tab,
        )
        self.cut_profile = cut
        self.feed, self.slow = round(cut.feed_mm_min), round(cut.plunge_mm_min)
        self.z = 0.0  # where the tool is

    def plunge(self, z: float) -> None:
        self.w(f"G1 Z{z:.3f} F{self.slow}")
        self.z = z

    def over_tab(self, s: float) -> bool:
        at = s % self.total
        return any(lo <= at <= hi for lo, hi in self.tabs)

    def cut(self, s0: float, s1: float, z0: float, z1: float) -> None:
        """From arc length ``s0`` to ``s1``, Z from ``z0`` to ``z1``."""
        ramp = abs(z1 - z0) > 1e-12
        # every piece of one ramp has its slope, so one feed serves them all
        ramp_feed = (
            _descent_feed(self.cut_profile, s1 - s0, z0 - z1) if ramp else self.slow
        )

        def z_at(s):
            return z0 + (z1 - z0) * (s - s0) / (s1 - s0) if ramp else z1

        marks = {s0, s1}
        if self.tabs and min(z0, z1) < self.z_tab - 1e-9:
            first = math.floor(s0 / self.total) - 1
            for lap in range(first, math.floor(s1 / self.total) + 2):
                for lo, hi in self.tabs:
                    marks.update(
                        m
                        for m in (lap * self.total + lo, lap * self.total + hi)
                        if s0 < m < s1
                    )
            if ramp and min(z0, z1) < self.z_tab < max(z0, z1):
                marks.add(s0 + (self.z_tab - z0) / (z1 - z0) * (s1 - s0))
        for a, b in itertools.pairwise(sorted(marks)):
            over = self.over_tab(0.5 * (a + b))

            def height(s, over=over):
                z = z_at(s)
                return max(z, self.z_tab) if over else z

            if abs(height(a) - self.z) > 1e-9:  # up onto a tab, or down off it
                self.plunge(height(a))
            pts, at = _walk(self.path, a, b)
            for p, s in zip(pts[1:], at[1:], strict=True):
                z = height(s)
                if abs(z - self.z) > 1e-12:
                    self.w(f"G1 {_xy(p)} Z{z:.3f} F{ramp_feed}")
                else:
                    self.w(f"G1 {_xy(p)} F{self.feed}")
                self.z = z


def laser_program(
    parts: Sequence[SheetPart],
    material,
    machine,
    *,
    sheet: int,
    sheets: int,
    optimise: bool = True,
) -> CamProgram:
    """The laser program of one sheet (see the module docstring)."""
    cut = material.laser
    if cut is None:
        raise InvalidInputError(
            f"material {material.name}: no [laser] section; it is a "
            f"{material.process} profile, choose a laser material for {machine.name}"
        )
    # GRBL maps S from $31 (its lowest output) to $30 (full power)
    s_cut = round(machine.laser.s_for_power(cut.cut_power_pct / 100.0))
    s_engrave = round(machine.laser.s_for_power(cut.engrave_power_pct / 100.0))
    k = 0.5 * cut.kerf_mm
    w = _Writer()
    w.comment(
        f"fabkit sheet {sheet} of {sheets}: {counted(len(parts), 'part')}, {material.name}"
    )
    passes = counted(cut.cut_passes, "pass", "passes")
    w.comment(f"laser {machine.name}: kerf {cut.kerf_mm:g} mm, {passes}")
    w("G21 G90 G17 G94 G54")  # every mode it relies on: GRBL keeps them between jobs
    w("M4 S0")
    # M8 only where the machine's air pump is on the coolant output; a pump with a
    # switch of its own is the operator's to turn on
    air = cut.air_assist and machine.laser.air_assist == "M8"
    if air:
        w("M8")
    elif machine.laser.air_assist == "M8":  # the dry run then does not ask for M8
        w.comment(f"{NO_AIR_NOTE[1:]} {material.name} asks for none")
    elif cut.air_assist:
        # an operator note (fabkit.gcode.simulate.operator_notes): send, simulate and
        # report.md say it before the job, not only in a comment
        w.comment("operator: switch the air pump on by hand")
    here = np.zeros(2)
    travel = plain = 0.0
    min_cut = cut.cut_speed_mm_min / 60.0 * STREAM_S
    min_eng = cut.engrave_speed_mm_min / 60.0 * STREAM_S

    strokes = _strokes(parts, min_eng)
    if strokes:
        w.comment("engrave labels")
        order, tr, pl = _order(
            [s[0] for _, s in strokes], [s[-1] for _, s in strokes], here, optimise
        )
        travel, plain = travel + tr, plain + pl
        for n in order:
            pid, s = strokes[n]
            w(f"G0 {_xy(s[0])}")
            w(f"G1 {_xy(s[1])} S{s_engrave} F{round(cut.engrave_speed_mm_min)}")
            for p in s[2:]:
                w(_xy(p))
            here = s[-1]

    features = []
    for p in parts:
        for hx, hy, d in p.holes:
            if d <= cut.kerf_mm:
                raise InvalidInputError(
                    f"part {p.id}: hole of {d:g} mm is not wider than the kerf "
                    f"({cut.kerf_mm:g} mm)"
                )
            features.append((p.id, "hole", (hx, hy, 0.5 * d - k)))
    n_holes = len(features)
    for p in parts:
        for ring in tool_path(
            p.outline,
            k,
            outside=True,
            tolerance_mm=PATH_TOLERANCE_MM,
            min_segment_mm=min_cut,
        ):
            features.append((p.id, "outline", ring))
    for phase, chosen in (
        ("holes", features[:n_holes]),
        ("outlines", features[n_holes:]),
    ):
        if not chosen:
            continue
        w.comment(phase)
        starts = [
            (f[2][0] + f[2][2], f[2][1]) if f[1] == "hole" else f[2][0] for f in chosen
        ]
        order, tr, pl = _order(starts, starts, here, optimise)
        travel, plain = travel + tr, plain + pl
        for n in order:
            pid, kind, geom = chosen[n]
            w.comment(f"{kind} of {pid}")
            if kind == "hole":
                hx, hy, rc = geom
                w(f"G0 X{hx + rc:.3f} Y{hy:.3f}")
                for _ in range(cut.cut_passes):
                    speed = round(cut.cut_speed_mm_min)
                    w(f"G2 X{hx + rc:.3f} Y{hy:.3f} I{-rc:.3f} J0 S{s_cut} F{speed}")
                here = np.array([hx + rc, hy])
            else:
                ring = geom
                w(f"G0 {_xy(ring[0])}")
                first = True
                for _ in range(cut.cut_passes):
                    for p in [*ring[1:], ring[0]]:
                        if first:
                            w(f"G1 {_xy(p)} S{s_cut} F{round(cut.cut_speed_mm_min)}")
                            first = False
                        else:
                            w(_xy(p))
                here = ring[0]
    w("M5")
    if air:
        w("M9")
    w("G0 X0.000 Y0.000")
    w("M2")
    return CamProgram(w.text, sheet, 0.0, cut.kerf_mm, travel, plain)
