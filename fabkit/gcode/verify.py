"""Cut verification: what a program cuts out of the sheet, and how far that is from the design.

Three steps, each a pure function:

1. :func:`swept_region` sweeps the tool (a disk of the tool's diameter, or of the
   laser's kerf) along the cutting :class:`~fabkit.gcode.program.Motion` s that the
   interpreter produced, keeping only what cuts through the material.
2. :func:`freed_pieces` subtracts that region from the sheet and returns the pieces it
   separates from the skeleton (the component holding the sheet's border), hole slugs
   included.
3. :func:`compare` matches the pieces to the designed parts (the OUTLINE and HOLES of a
   cut plan, see :mod:`fabkit.export.sheets`) and measures the Hausdorff distance of
   every outline and hole, giving a :class:`Report`.

The dry-run stage and the tests consume the report. Everything is in millimetres.
Motions are in machine coordinates and designed parts in sheet coordinates: translate
one into the other first (``shapely.affinity.translate``) if the work offset is not
zero.

Accuracy: arcs become polylines of tangent segments, on or outside the exact arc and
at most half of ``arc_tolerance_mm`` from it, and the tool disk a polygon inscribed in
it within the other half. So the swept region's boundary lies within
``arc_tolerance_mm`` of the exact one (plus GEOS's own offset heuristics, at most
4e-6 of the tool radius where we measured them), and a correctly offset cut frees a piece whose
Hausdorff distance from the design is within ``arc_tolerance_mm``, sharp corners
included. Given the controller's $12 (``grbl_arc_tolerance_mm``), arcs are swept as
the chords GRBL cuts (their count by GRBL's rule, their ends on the arc, so inside
it by up to $12): a coarse $12 cuts a tie hole as a rounded polygon, and the check
measures that. Without it the model is of exact arcs.
"""

from __future__ import annotations

import itertools
import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.errors
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from fabkit.errors import InvalidInputError
from fabkit.gcode.planner import arc_segment_counts
from fabkit.gcode.program import ARC, LINEAR, Motion

__all__ = [
    "PartCheck",
    "Report",
    "arc_points",
    "compare",
    "freed_pieces",
    "swept_region",
]

_Z_SLACK_MM = 1e-7
"""A path this little above ``through_z_mm`` still counts as through (rounding in the
program's decimals and in the work offsets)."""
_SAME_POINT_MM = 1e-9
"""Points closer than this are one point."""
_ARC_EPSILON_RAD = 5e-7
"""An arc whose end is this close (in angle) to its start is a full circle (GRBL's
ARC_ANGULAR_TRAVEL_EPSILON, grbl/motion_control.c)."""
_MAX_STEP_RAD = 0.5 * math.pi
"""No step of an arc spans more than a quarter turn, however coarse the tolerance."""
_MAX_QUAD_SEGS = 1024
_MAX_PIECE_TURN_RAD = 0.5 * math.pi
"""Polylines are buffered in pieces that turn at most this much (see _pieces_of)."""
_GRID_MM = 1e-6
"""Grid of the snap-rounding fallback of an overlay that GEOS finds degenerate."""
_DESIGN_ARC_ERROR_MM = 1e-4
"""Chord error of the polygons that stand for designed round holes."""
_HAUSDORFF_EPS_MM = 1e-6
""":func:`_hausdorff` is exact to within this."""
_MATCH_SHARE = 0.5
"""A piece matches a part (a ring a hole) if their overlap is at least this share of
the smaller of the two areas."""


# --------------------------------------------------------------------------------------
# swept region


def arc_points(
    motion: Motion, error_mm: float, *, chords_mm: float | None = None
) -> np.ndarray:
    """The points of an arc (or helix) motion, start and end included, (k, 3) mm.

    Follows GRBL's conventions: the angle is measured in the plane's two axes
    (``plane[0]``, ``plane[1]``), clockwise is the negative sense, an end that
    coincides with the start in the plane makes a full circle, and ``turns`` adds
    full circles. The radius goes linearly from the start's to the end's (so a
    slightly inconsistent end is reached smoothly), as does the linear axis.

    The polyline is made of tangent segments: the arc is cut into n equal steps and
    the tangents at the n + 1 step points meet at the mid-step angles, radius
    ``rho / cos(step / 2)``, so every point of the polyline is on or outside the
    arc and at most ``error_mm`` from it. Chords (GRBL's own way) would pass inside
    the arc, and the tool would gouge a sharp corner at the arc's centre by
    chord error / sin(corner angle).

    ``chords_mm``: GRBL's arc tolerance ($12); the points are then the ends of the
    chords GRBL cuts the arc into (on the arc), and ``error_mm`` is not used.
    """
    a, b, linear = motion.plane
    start = np.asarray(motion.start, dtype=np.float64)
    end = np.asarray(motion.end, dtype=np.float64)
    if motion.centre is None:
        raise InvalidInputError(
            f"arc_points: line {motion.line}: arc motion without a centre; "
            "expected Motion.centre to be set for kind 'arc'"
        )
    centre = np.asarray(motion.centre, dtype=np.float64)
    u0, v0 = start[a] - centre[a], start[b] - centre[b]
    u1, v1 = end[a] - centre[a], end[b] - centre[b]
    r0, r1 = math.hypot(u0, v0), math.hypot(u1, v1)
    if r0 < _SAME_POINT_MM or r1 < _SAME_POINT_MM:
        return np.stack([start, end])
    travel = math.atan2(u0 * v1 - v0 * u1, u0 * u1 + v0 * v1)
    if motion.clockwise:
        if travel >= -_ARC_EPSILON_RAD:
            travel -= 2.0 * math.pi
        travel -= 2.0 * math.pi * motion.turns
    else:
        if travel <= _ARC_EPSILON_RAD:
            travel += 2.0 * math.pi
        travel += 2.0 * math.pi * motion.turns
    radius = max(r0, r1)
    if chords_mm is not None:  # GRBL's chords: their ends on the arc
        n = int(arc_segment_counts(np.array([travel]), np.array([r0]), chords_mm)[0])
        f = np.arange(n + 1, dtype=np.float64) / n
        rho = np.full(f.size, r0)  # GRBL turns the start's radius; the end is exact
    else:
        step = min(_MAX_STEP_RAD, 2.0 * math.acos(radius / (radius + error_mm)))
        n = max(1, math.ceil(abs(travel) / step))
        f = np.concatenate([[0.0], (np.arange(n, dtype=np.float64) + 0.5) / n, [1.0]])
        rho = r0 + (r1 - r0) * f
        rho[1:-1] /= math.cos(0.5 * travel / n)
    angle = math.atan2(v0, u0) + travel * f
    points = np.zeros((f.size, 3), dtype=np.float64)
    points[:, a] = centre[a] + rho * np.cos(angle)
    points[:, b] = centre[b] + rho * np.sin(angle)
    points[:, linear] = start[linear] + (end[linear] - start[linear]) * f
    points[0], points[-1] = start, end
    return points


def _below(
    points: Sequence[Sequence[float]], level: float
) -> list[list[Sequence[float]]]:
    """The stretches of a polyline (3D points) at or below z = ``level``.

    A segment that crosses the level is cut where it crosses it (z is linear along a
    segment), so a ramp or a helix cuts through only from that point on.
    """
    z = [p[2] for p in points]
    if max(z) <= level:
        return [list(points)]
    if min(z) > level:
        return []
    runs: list[list[Sequence[float]]] = []
    run: list[Sequence[float]] | None = None
    for i in range(len(points) - 1):
        p, q = points[i], points[i + 1]
        p_in, q_in = z[i] <= level, z[i + 1] <= level
        if p_in and q_in:
            if run is None:
                run = [p]
            run.append(q)
        elif p_in or q_in:
            t = (level - z[i]) / (z[i + 1] - z[i])
            x = (p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), level)
            if p_in:
                runs.append([p, x] if run is None else [*run, x])
                run = None
            else:
                run = [x, q]
    if run is not None:
        runs.append(run)
    return runs


def _pieces_of(xy: np.ndarray) -> list[BaseGeometry]:
    """One motion's path (k, 2) as a point or open linestrings turning < 90 degrees.

    Each motion is buffered on its own, and a long arc in pieces, because GEOS's
    offset curves are heuristics where they degenerate, and an outward tool offset
    makes them degenerate at every corner of the part: the tool centre follows an
    arc of radius r around the corner, whose inner offset collapses onto it. Buffered
    as one line, a straight edge running into such an arc over-cut the corner by
    0.0009 mm with a 25 mm tool, which an acute corner magnifies by 1 / sin(angle)
    (0.012 mm at 3.4 degrees), and a closed contour round a thin triangle came back
    without its hole (GEOS 3.14). A segment, or an arc turning less than a quarter
    turn, buffers exactly (within 4e-6 of the radius); where pieces meet, the union
    computes the cusp as an overlay, which GEOS does robustly.
    """
    moved = np.ones(len(xy), dtype=bool)
    moved[1:] = np.abs(np.diff(xy, axis=0)).max(axis=1) > _SAME_POINT_MM
    xy = xy[moved]
    if len(xy) == 1:
        return [shapely.points(xy[0])]
    if len(xy) == 2:
        return [shapely.linestrings(xy)]
    step = np.diff(xy, axis=0)
    heading = np.arctan2(step[:, 1], step[:, 0])
    turn = np.abs(np.angle(np.exp(1j * np.diff(heading))))
    group = np.floor(np.concatenate([[0.0], np.cumsum(turn)]) / _MAX_PIECE_TURN_RAD)
    cuts = [0, *(np.flatnonzero(np.diff(group)) + 1).tolist(), len(step)]
    return [shapely.linestrings(xy[i : j + 1]) for i, j in itertools.pairwise(cuts)]


def _linear_pieces(
    ends: np.ndarray, is_laser: np.ndarray, level: float
) -> list[BaseGeometry | None]:
    """What :func:`_below` and :func:`_pieces_of` make of linear motions, vectorised.

    ``ends`` is (m, 6), start then end (x, y, z) of each motion, mm; ``is_laser``
    (m,) bool. Per motion: the part of its segment at or below z = ``level`` (all
    of it for a laser) as a linestring, a point if it does not move in XY, or None
    if no part of it cuts.
    """
    start, end = ends[:, :3], ends[:, 3:]
    z0, z1 = start[:, 2], end[:, 2]
    in0 = is_laser | (z0 <= level)
    in1 = is_laser | (z1 <= level)
    crossing = in0 != in1
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crossing, (level - z0) / (z1 - z0), 0.0)
    # the crossing point, as _below computes it
    cross = start[:, :2] + t[:, None] * (end[:, :2] - start[:, :2])
    a = np.where(in0[:, None], start[:, :2], cross)
    b = np.where(in1[:, None], end[:, :2], cross)
    moved = np.abs(b - a).max(axis=1) > _SAME_POINT_MM
    cuts = in0 | in1
    pieces: list[BaseGeometry | None] = [None] * len(ends)
    lines = np.flatnonzero(cuts & moved)
    for i, g in zip(
        lines, shapely.linestrings(np.stack([a[lines], b[lines]], axis=1)), strict=True
    ):
        pieces[i] = g
    dots = np.flatnonzero(cuts & ~moved)
    for i, g in zip(dots, shapely.points(a[dots]), strict=True):
        pieces[i] = g
    return pieces


def _robust(operation, *geometries):
    """``operation(*geometries)``, snapped to a fine grid if GEOS finds it degenerate."""
    try:
        return operation(*geometries)
    except shapely.errors.GEOSException:
        return operation(*geometries, grid_size=_GRID_MM)


def _quad_segs(radius_mm: float, error_mm: float) -> int:
    """Segments per quarter circle so that the inscribed polygon is within ``error_mm``."""
    if error_mm >= radius_mm:
        return 2
    half_step = math.acos(1.0 - error_mm / radius_mm)
    return min(_MAX_QUAD_SEGS, max(2, math.ceil(math.pi / (4.0 * half_step))))


def _positive(value: float, name: str) -> float:
    if not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
        raise InvalidInputError(
            f"swept_region: {name} = {value!r}; expected a finite number > 0 (mm)"
        )
    return float(value)


def swept_region(
    motions: Iterable[Motion],
    tool_diameter_mm: float,
    through_z_mm: float,
    *,
    laser: bool | None = None,
    arc_tolerance_mm: float = 0.01,
    grbl_arc_tolerance_mm: float | None = None,
) -> BaseGeometry:
    """The area the tool cuts through the material, as a shapely geometry (mm).

    Router (``Motion.laser`` False, or ``laser=False``): LINEAR and ARC motions with
    the spindle on (M3 or M4, whatever the S word) cut where the tool's tip is at or
    below ``through_z_mm``. A motion that crosses that level cuts through only for its
    part below it: a ramp from the bottom of the previous pass to below the level
    starts cutting through where it crosses the level, a helix where its turns go
    below it, and a plunge below the level drills a disk. Laser (``Motion.laser``
    True, or ``laser=True``): LINEAR and ARC motions with the laser on (M3 or M4) and
    power S > 0 cut, at any Z. Rapids, probes and dwells never cut (GRBL never fires
    a laser on G0; a router rapid through the stock is a crash for the dry run to
    report, not a cut).

    Parameters
    ----------
    motions : iterable of Motion
        In program order, machine coordinates.
    tool_diameter_mm : float
        The cutter's diameter, or the laser's kerf width; > 0.
    through_z_mm : float
        Machine Z of the sheet's underside: a tool tip at or below it cuts through.
        Ignored for laser motions.
    laser : bool or None
        None: each motion's ``laser`` flag decides; True or False: force the laser or
        the router model for every motion.
    arc_tolerance_mm : float
        Bound on the region's deviation from the exact swept area: half goes to the
        polylines that stand for arcs (tangent segments, never inside the arc), half
        to the polygon that stands for the tool disk (inscribed, so straight cuts are
        exact).
    grbl_arc_tolerance_mm : float or None
        The controller's $12: arcs are then swept as the chords GRBL cuts them into
        (see :func:`arc_points`), not as exact arcs.

    Returns
    -------
    shapely.Polygon or shapely.MultiPolygon
        The union of the tool disk swept along every cutting path; empty if nothing
        cuts through.

    Raises
    ------
    InvalidInputError
        If the diameter or the tolerance is not a positive number, ``through_z_mm`` is
        NaN, or an arc has no centre.

    Notes
    -----
    Each cutting motion's path below the level is buffered once (an arc in pieces of
    at most a quarter turn) and the buffers are unioned, about a second for a
    20,000-motion sheet program. Joining consecutive motions into one polyline first
    would be faster but less exact; see ``_pieces_of``. Arcs in the
    XZ or YZ plane (G18, G19) are discretised in their plane like any other arc and
    then seen from above: the tool sweeps the XY projection of their polylines.

    Examples
    --------
    >>> from fabkit.gcode.program import LINEAR, Motion
    >>> cut = Motion(1, LINEAR, (0.0, 0.0, -7.0), (10.0, 0.0, -7.0), 600.0, spindle=3)
    >>> round(swept_region([cut], 6.0, -6.0).area, 1)  # 10 x 6 plus the two half disks
    88.2
    """
    radius = 0.5 * _positive(tool_diameter_mm, "tool_diameter_mm")
    tolerance = _positive(arc_tolerance_mm, "arc_tolerance_mm")
    if not isinstance(through_z_mm, numbers.Real) or math.isnan(through_z_mm):
        raise InvalidInputError(
            f"swept_region: through_z_mm = {through_z_mm!r}; expected a number (mm)"
        )
    level = float(through_z_mm) + _Z_SLACK_MM
    arc_error = 0.5 * tolerance

    # each cutting motion's place in ``paths``: arcs get their pieces here, linear
    # motions (most of a program) a slot filled in one vectorised step below
    paths: list[BaseGeometry | None] = []
    slots: list[int] = []
    ends: list[tuple[float, ...]] = []
    lasers: list[bool] = []
    for motion in motions:
        is_laser = motion.laser if laser is None else laser
        if not (
            motion.kind in (LINEAR, ARC)
            and motion.spindle in (3, 4)
            and (not is_laser or motion.power > 0)
        ):
            continue
        if motion.kind == LINEAR:
            slots.append(len(paths))
            paths.append(None)
            ends.append((*motion.start[:3], *motion.end[:3]))
            lasers.append(is_laser)
            continue
        if (
            not is_laser
            and motion.plane[2] == 2
            and min(motion.start[2], motion.end[2]) > level
        ):
            continue  # a G17 arc or helix entirely above the level
        points = arc_points(motion, arc_error, chords_mm=grbl_arc_tolerance_mm).tolist()
        for run in [points] if is_laser else _below(points, level):
            paths += _pieces_of(np.asarray(run, dtype=np.float64)[:, :2])
    if slots:
        for slot, piece in zip(
            slots, _linear_pieces(np.array(ends), np.array(lasers), level), strict=True
        ):
            paths[slot] = piece
    paths = [g for g in paths if g is not None]
    if not paths:
        return Polygon()
    # repeated passes over one path (common on lasers) are swept once
    first = dict.fromkeys(shapely.to_wkb(paths)).keys()
    if len(first) < len(paths):
        paths = list(shapely.from_wkb(list(first)))
    swept = shapely.buffer(
        np.asarray(paths, dtype=object),
        radius,
        quad_segs=_quad_segs(radius, tolerance - arc_error),
    )
    return _robust(shapely.union_all, swept)


# --------------------------------------------------------------------------------------
# freed pieces


def _as_stock(stock: object) -> Polygon:
    if isinstance(stock, Polygon):
        sheet = stock
    else:
        try:
            x0, y0, x1, y1 = (float(v) for v in stock)  # type: ignore[attr-defined]
        except (TypeError, ValueError) as err:
            raise InvalidInputError(
                f"freed_pieces: stock = {stock!r}; expected a shapely Polygon or "
                "bounds (x0, y0, x1, y1) in mm"
            ) from err
        if not (x1 > x0 and y1 > y0):
            raise InvalidInputError(
                f"freed_pieces: stock bounds {(x0, y0, x1, y1)}; expected x1 > x0 and "
                "y1 > y0"
            )
        sheet = shapely.box(x0, y0, x1, y1)
    if sheet.is_empty or not sheet.is_valid:
        raise InvalidInputError(
            "freed_pieces: the stock polygon is empty or invalid "
            f"({shapely.is_valid_reason(sheet)})"
        )
    return sheet


def freed_pieces(
    region: BaseGeometry, stock: object, *, min_area_mm2: float = 1e-3
) -> list[Polygon]:
    """The pieces of the sheet that ``region`` separates from the skeleton.

    Parameters
    ----------
    region : shapely geometry
        What the tool cut through, from :func:`swept_region` (sheet coordinates).
    stock : shapely.Polygon or (x0, y0, x1, y1)
        The sheet, or its bounds, mm.
    min_area_mm2 : float
        Smaller components are dust, not pieces (numerical slivers where two cuts
        nearly coincide).

    Returns
    -------
    list of shapely.Polygon
        Every connected component of ``stock - region`` except the skeleton, the one
        that holds most of the sheet's border (if no component touches the border,
        there is no skeleton). Slugs inside the holes of other pieces are pieces too.
        Sorted by their lower bound, then their left bound.

    Raises
    ------
    InvalidInputError
        If ``stock`` is neither a valid polygon nor bounds.

    Examples
    --------
    >>> ring = shapely.box(10, 10, 30, 30).exterior.buffer(1.0)
    >>> [round(p.area, 1) for p in freed_pieces(ring, (0, 0, 100, 100))]
    [324.0]
    """
    sheet = _as_stock(stock)
    rest = sheet if region.is_empty else _robust(shapely.difference, sheet, region)
    components = [
        g for g in shapely.get_parts(rest) if isinstance(g, Polygon) and g.area > 0
    ]
    if not components:
        return []
    border = sheet.exterior
    touching = np.flatnonzero(shapely.intersects(np.asarray(components), border))
    skeleton = None
    if touching.size:
        contact = [
            (shapely.intersection(border, components[i]).length, components[i].area, i)
            for i in touching
        ]
        skeleton = max(contact)[2]
    pieces = [
        g for i, g in enumerate(components) if i != skeleton and g.area >= min_area_mm2
    ]
    pieces.sort(key=lambda g: (g.bounds[1], g.bounds[0], -g.area))
    return pieces


# --------------------------------------------------------------------------------------
# comparison


def _segment_distance(
    points: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray
) -> np.ndarray:
    """Distance (k,) of each point (k, 2) to its segment, seg_a to seg_b (k, 2), mm."""
    d = seg_b - seg_a
    length2 = np.einsum("ij,ij->i", d, d)
    t = np.einsum("ij,ij->i", points - seg_a, d) / np.where(length2 > 0, length2, 1.0)
    t = np.clip(t, 0.0, 1.0)
    foot = seg_a + t[:, None] * d
    return np.hypot(*(points - foot).T)


class _Ring:
    """A closed polyline with a tree of its segments, for nearest-segment queries."""

    def __init__(self, vertices: np.ndarray) -> None:
        self.vertices = vertices  # (n, 2), first point not repeated
        a, b = vertices, np.roll(vertices, -1, axis=0)
        keep = np.hypot(*(b - a).T) > 0
        self.a, self.b = a[keep], b[keep]
        self.tree = shapely.STRtree(shapely.linestrings(np.stack([self.a, self.b], 1)))

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the nearest segment of each point (k, 2), and the distance."""
        found = self.tree.query_nearest(shapely.points(points), all_matches=False)
        index = np.zeros(len(points), dtype=np.int64)
        index[found[0]] = found[1]
        return index, self.distance(points, index)

    def distance(self, points: np.ndarray, index: np.ndarray) -> np.ndarray:
        return _segment_distance(points, self.a[index], self.b[index])


def _directed_hausdorff(source: _Ring, target: _Ring) -> float:
    """The largest distance from a point of ``source`` to ``target``, mm.

    Branch and bound over the source's segments: along a segment the distance to any
    one target segment is convex, so the distance to the target never exceeds the
    larger of its end values for the target segment nearest either end; and it is
    1-Lipschitz. Segments whose bound cannot raise the best value by more than
    ``_HAUSDORFF_EPS_MM`` are dropped, the others halved.
    """
    p = source.vertices
    ip, dp = target.nearest(p)
    q, iq, dq = np.roll(p, -1, axis=0), np.roll(ip, -1), np.roll(dp, -1)
    best = float(dp.max())
    for _ in range(80):
        bound = np.minimum(
            np.maximum(dp, target.distance(q, ip)),
            np.maximum(target.distance(p, iq), dq),
        )
        bound = np.minimum(bound, 0.5 * (dp + dq + np.hypot(*(q - p).T)))
        open_ = bound > best + _HAUSDORFF_EPS_MM
        if not open_.any():
            return best
        p, q, ip, iq, dp, dq = (x[open_] for x in (p, q, ip, iq, dp, dq))
        m = 0.5 * (p + q)
        im, dm = target.nearest(m)
        best = max(best, float(dm.max()))
        p, q = np.concatenate([p, m]), np.concatenate([m, q])
        ip, iq = np.concatenate([ip, im]), np.concatenate([im, iq])
        dp, dq = np.concatenate([dp, dm]), np.concatenate([dm, dq])
    return max(best, float(bound.max()))  # not converged: an upper bound


def _hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    """Hausdorff distance between two closed polylines, (n, 2) and (m, 2), mm."""
    ring_a, ring_b = _Ring(a), _Ring(b)
    return max(_directed_hausdorff(ring_a, ring_b), _directed_hausdorff(ring_b, ring_a))


def _ring_vertices(coords: object) -> np.ndarray:
    xy = np.asarray(coords, dtype=np.float64)[:, :2]
    if len(xy) > 1 and np.array_equal(xy[0], xy[-1]):
        xy = xy[:-1]
    return xy


def _circle_hausdorff(
    circle: tuple[float, float, float], ring: np.ndarray
) -> float | None:
    """Hausdorff distance between a circle (x, y, radius) and a ring (n, 2), mm.

    Exact, in closed form, if every ray from the centre meets the ring once (the
    ring's vertices turn monotonically round the centre); None otherwise. Then a
    point of the circle and the ring point on its ray are ``|rho - radius|`` apart,
    and ``rho`` is largest at a vertex and smallest at a segment's nearest point.
    """
    x, y, radius = circle
    offset = ring - (x, y)
    angle = np.arctan2(offset[:, 1], offset[:, 0])
    turn = np.angle(np.exp(1j * (np.roll(angle, -1) - angle)))
    if not (np.all(turn > 0) or np.all(turn < 0)):
        return None
    if abs(abs(float(turn.sum())) - 2.0 * math.pi) > 1e-6:
        return None
    centre = np.broadcast_to(np.array([x, y]), ring.shape)
    nearest = _segment_distance(centre, ring, np.roll(ring, -1, axis=0)).min()
    farthest = np.hypot(*offset.T).max()
    return float(max(farthest - radius, radius - nearest))


@dataclass(frozen=True, eq=False)
class _Shape:
    """A designed outline or hole: its vertices, and the circle it stands for."""

    ring: np.ndarray  # (n, 2), first point not repeated
    circle: tuple[float, float, float] | None = None  # x, y, radius

    def deviation(self, vertices: np.ndarray) -> float:
        """Hausdorff distance to the closed polyline ``vertices`` (m, 2), mm."""
        if self.circle is not None:
            found = _circle_hausdorff(self.circle, vertices)
            if found is not None:
                return found
        return _hausdorff(self.ring, vertices)


def _design_shape(points: object, where: str) -> _Shape:
    xy = np.asarray(points, dtype=np.float64)
    if xy.shape == (3,):
        x, y, diameter = (float(v) for v in xy)
        if not (math.isfinite(diameter) and diameter > 0):
            raise InvalidInputError(
                f"compare: {where}: diameter = {diameter}; expected a number > 0 (mm)"
            )
        r = 0.5 * diameter
        n = 8
        if r > _DESIGN_ARC_ERROR_MM:
            n = max(n, math.ceil(math.pi / math.acos(1.0 - _DESIGN_ARC_ERROR_MM / r)))
        angle = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        ring = np.column_stack([x + r * np.cos(angle), y + r * np.sin(angle)])
        return _Shape(ring=ring, circle=(x, y, r))
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise InvalidInputError(
            f"compare: {where} must be (n, 2) points or (x, y, diameter), got shape "
            f"{xy.shape}"
        )
    xy = _ring_vertices(xy)
    if len(xy) < 3 or not np.isfinite(xy).all():
        raise InvalidInputError(
            f"compare: {where} needs at least 3 finite points, got {len(xy)}"
        )
    return _Shape(ring=xy)


def _polygon(ring: np.ndarray, where: str) -> Polygon:
    polygon = Polygon(ring)
    if not polygon.is_valid or polygon.area <= 0:
        raise InvalidInputError(
            f"compare: {where} is not a simple polygon "
            f"({shapely.is_valid_reason(polygon)})"
        )
    return polygon


def _best_match(
    shape: Polygon, candidates: Sequence[Polygon], tree: shapely.STRtree
) -> int | None:
    """The candidate overlapping ``shape`` most, if enough (``_MATCH_SHARE``)."""
    best, best_overlap = None, 0.0
    for i in tree.query(shape, predicate="intersects"):
        other = candidates[i]
        overlap = shape.intersection(other).area
        if overlap < _MATCH_SHARE * min(shape.area, other.area):
            # GEOS's floating overlay can lose two near-coincident polygons
            # altogether (their intersection came out as a few points); snap
            # rounding to 1e-9 mm cannot
            overlap = shapely.intersection(shape, other, grid_size=1e-9).area
        if overlap >= _MATCH_SHARE * min(shape.area, other.area) and (
            overlap > best_overlap
        ):
            best, best_overlap = int(i), overlap
    return best


@dataclass(frozen=True, kw_only=True, slots=True)
class PartCheck:
    """How one designed part came out of the sheet.

    Attributes
    ----------
    part_id : str
    piece_index : int or None
        Index into the ``pieces`` given to :func:`compare` of the piece that overlaps
        the part most; None if no piece does: the part is not freed.
    outline_mm : float or None
        Hausdorff distance between the piece's exterior and the designed outline.
    holes_mm : tuple of (float or None)
        Per designed hole, in the order given, the Hausdorff distance between it and
        the piece's interior ring that overlaps it most; None if the piece has no such
        ring (the hole is not cut), or the part is not freed.
    extra_holes : int
        Interior rings of the piece that match no designed hole.
    shares_piece_with : tuple of str
        Other parts matched to the same piece: the cut between them is missing.
    """

    part_id: str
    piece_index: int | None
    outline_mm: float | None
    holes_mm: tuple[float | None, ...] = ()
    extra_holes: int = 0
    shares_piece_with: tuple[str, ...] = ()

    @property
    def freed(self) -> bool:
        """Whether a piece of the sheet matches the part."""
        return self.piece_index is not None

    @property
    def holes_not_cut(self) -> tuple[int, ...]:
        """Indices of the designed holes the freed piece lacks (empty if not freed)."""
        if not self.freed:
            return ()
        return tuple(i for i, d in enumerate(self.holes_mm) if d is None)

    @property
    def worst_mm(self) -> float | None:
        """The largest of the outline and hole distances; None if not freed."""
        if not self.freed or self.outline_mm is None:
            return None
        return max([self.outline_mm, *(d for d in self.holes_mm if d is not None)])


@dataclass(frozen=True, kw_only=True)
class Report:
    """What was cut, against what was designed.

    Attributes
    ----------
    parts : tuple of PartCheck
        One per designed part, sorted by part id.
    extra_pieces : tuple of int
        Indices of the pieces that match no part and are no slug: scrap the design
        does not expect (a part cut in two, a stray cut).
    slugs : tuple of int
        Indices of the pieces that fill designed holes.
    worst_mm : float or None
        The largest deviation of any freed part; None if no part is freed.
    worst_part_id : str or None
        The part it belongs to.
    """

    parts: tuple[PartCheck, ...]
    extra_pieces: tuple[int, ...] = ()
    slugs: tuple[int, ...] = ()
    worst_mm: float | None = None
    worst_part_id: str | None = None

    def part(self, part_id: str) -> PartCheck:
        """The check of part ``part_id``.

        Raises
        ------
        KeyError
            If the design has no such part.
        """
        for check in self.parts:
            if check.part_id == part_id:
                return check
        raise KeyError(part_id)

    @property
    def not_freed(self) -> tuple[str, ...]:
        """Ids of the parts no piece matches."""
        return tuple(c.part_id for c in self.parts if not c.freed)

    @property
    def problems(self) -> tuple[str, ...]:
        """One line per flag: parts not freed or merged, holes not cut, extra pieces."""
        lines = []
        for c in self.parts:
            if not c.freed:
                lines.append(f"{c.part_id}: not freed")
                continue
            if c.shares_piece_with:
                lines.append(
                    f"{c.part_id}: one piece with {', '.join(c.shares_piece_with)}"
                )
            lines += [f"{c.part_id}: hole {i} not cut" for i in c.holes_not_cut]
            if c.extra_holes:
                lines.append(
                    f"{c.part_id}: {c.extra_holes} interior cut(s) not designed"
                )
        lines += [f"piece {i}: matches no part" for i in self.extra_pieces]
        return tuple(lines)

    def within(self, tolerance_mm: float) -> bool:
        """No problem and every freed part within ``tolerance_mm`` of its design."""
        return not self.problems and all(
            c.worst_mm is not None and c.worst_mm <= tolerance_mm for c in self.parts
        )


def compare(
    pieces: Sequence[Polygon],
    designed: Mapping[str, tuple[object, Sequence[object]]],
) -> Report:
    """Match freed pieces to designed parts and measure how far each is off.

    Parameters
    ----------
    pieces : sequence of shapely.Polygon
        From :func:`freed_pieces`, sheet coordinates.
    designed : mapping of str to (outline, holes)
        Part id to its outline, (n, 2) float in sheet mm, and its holes, each an
        (m, 2) polygon or ``(x, y, diameter)`` for a round hole. (The HOLES layer that
        :func:`fabkit.export.sheets.read_dxf_parts` reads holds radii: double them.)

    Returns
    -------
    Report

    Raises
    ------
    InvalidInputError
        If a piece is not a polygon, or an outline or hole is malformed.

    Notes
    -----
    A part matches the piece that overlaps its designed area (holes taken out) most,
    provided the overlap is at least half the smaller of the two areas, which keeps a
    neighbour's sliver from matching; several parts may match one piece. A piece's
    interior ring matches a designed hole by the same rule. Distances are exact
    Hausdorff distances between the polylines to within 1e-6 mm, and for round holes
    exact distances to the circle (whenever every ray from its centre meets the ring
    once; otherwise the circle is a polygon within 1e-4 mm of it).

    Examples
    --------
    >>> square = [(0, 0), (10, 0), (10, 10), (0, 10)]
    >>> piece = shapely.box(0.0, 0.0, 10.0, 10.5)
    >>> report = compare([piece], {"B1": (square, [])})
    >>> round(report.worst_mm, 3), report.not_freed
    (0.5, ())
    """
    pieces = list(pieces)
    for i, piece in enumerate(pieces):
        if not isinstance(piece, Polygon) or piece.is_empty:
            raise InvalidInputError(
                f"compare: pieces[{i}] is a {type(piece).__name__}; expected a "
                "non-empty shapely Polygon"
            )
    tree = shapely.STRtree(pieces)
    shapes: dict[str, tuple[_Shape, list[_Shape]]] = {}
    areas: dict[str, Polygon] = {}
    hole_polygons: list[Polygon] = []
    for part_id in sorted(designed):
        outline, holes = designed[part_id]
        where = f"part {part_id!r}: outline"
        shape = _design_shape(outline, where)
        area = _polygon(shape.ring, where)
        hole_shapes = []
        for k, h in enumerate(holes):
            where = f"part {part_id!r}: holes[{k}]"
            hole_shapes.append(_design_shape(h, where))
            hole_polygons.append(_polygon(hole_shapes[-1].ring, where))
        if hole_shapes:
            area = area.difference(shapely.union_all(hole_polygons[-len(holes) :]))
        shapes[part_id] = (shape, hole_shapes)
        areas[part_id] = area

    matched = {part_id: _best_match(areas[part_id], pieces, tree) for part_id in shapes}
    checks = []
    for part_id, (shape, hole_shapes) in shapes.items():
        index = matched[part_id]
        if index is None:
            checks.append(
                PartCheck(
                    part_id=part_id,
                    piece_index=None,
                    outline_mm=None,
                    holes_mm=(None,) * len(hole_shapes),
                )
            )
            continue
        piece = pieces[index]
        interiors = [_ring_vertices(r.coords) for r in piece.interiors]
        interior_polygons = [Polygon(r) for r in interiors]
        interior_tree = shapely.STRtree(interior_polygons)
        used = set()
        holes_mm: list[float | None] = []
        for hole in hole_shapes:
            k = _best_match(Polygon(hole.ring), interior_polygons, interior_tree)
            if k is None:
                holes_mm.append(None)
            else:
                used.add(k)
                holes_mm.append(hole.deviation(interiors[k]))
        checks.append(
            PartCheck(
                part_id=part_id,
                piece_index=index,
                outline_mm=shape.deviation(_ring_vertices(piece.exterior.coords)),
                holes_mm=tuple(holes_mm),
                extra_holes=sum(
                    1
                    for k, p in enumerate(interior_polygons)
                    if k not in used and p.area >= 1e-3
                ),
                shares_piece_with=tuple(
                    other
                    for other, j in matched.items()
                    if j == index and other != part_id
                ),
            )
        )

    taken = {i for i in matched.values() if i is not None}
    hole_tree = shapely.STRtree(hole_polygons)
    slugs, extra = [], []
    for i, piece in enumerate(pieces):
        if i in taken:
            continue
        inside = sum(
            piece.intersection(hole_polygons[k]).area
            for k in hole_tree.query(piece, predicate="intersects")
        )
        (slugs if inside >= _MATCH_SHARE * piece.area else extra).append(i)

    measured = [(c.worst_mm, c.part_id) for c in checks if c.worst_mm is not None]
    worst = max(measured) if measured else (None, None)
    return Report(
        parts=tuple(checks),
        extra_pieces=tuple(extra),
        slugs=tuple(slugs),
        worst_mm=worst[0],
        worst_part_id=worst[1],
    )
