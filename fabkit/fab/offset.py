"""Tool-radius (kerf) compensation: where the centre of the tool must run.

GRBL has no cutter compensation (no G41/G42), so the CAM stage offsets the tool path
itself; this module holds the geometry of that offset:

- :func:`tool_path` gives the closed tool-centre path(s) that cut along a polygon ring,
  outside it (a part's outline) or inside it (a hole, a pocket edge).
- :func:`circle_path_radius` gives the radius of the tool-centre circle for a round
  hole cut as one G2/G3 arc (exact, no polygon involved).
- :func:`oriented` sets the direction of a path for climb or conventional milling.

The guarantee of :func:`tool_path`: every point of every segment of every path (not
only the vertices) is at a distance d from the ring with ``r <= d <= r + tolerance_mm``
(up to rounding, far below 1e-6 mm), where r is the tool radius. The path never gouges
the part and runs at most ``tolerance_mm`` wide of the exact offset.

Why not ``shapely.buffer(r)``: GEOS approximates each round join by chords whose corners
lie on the circle of radius r, so the chord midpoints are closer than r to the corner and
the part is gouged, by up to ``r * (1 - cos(3 pi / (8 quad_segs)))``: GEOS rounds the
number of join segments to the nearest integer, so one segment may span 1.5 times the
nominal angle ``pi / (2 quad_segs)``, and a turn under half of it gets a single chord
(measured with GEOS 3.14). Buffering by ``r / cos(3 pi / (8 quad_segs))`` would fix the
gouge but moves every straight run out by the same amount and depends on that rounding
rule; this module builds the offset from its own pieces instead (:func:`tool_path`,
Notes), with straight runs at exactly r and arcs as coarse as the tolerance allows.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections import deque
from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry import LinearRing, Polygon

from fabkit.errors import InvalidInputError
from fabkit.fab.part import signed_area

__all__ = ["circle_path_radius", "oriented", "tool_path"]

log = logging.getLogger(__name__)

_COLLINEAR_MM = 1e-10
"""A vertex this close to the chord of its neighbours is dropped (it only moves the path
by this much)."""
_LOWER_SLACK_MM = 1e-9
"""Rounding allowance of the lower bound when vertices are merged (the promise is 1e-6)."""
_MAX_STEP_RAD = math.pi / 2
"""Largest angle one arc segment spans, whatever the tolerance."""
_MIN_TOLERANCE_MM = 1e-6
_OVERLAP_MM = 1e-6
"""How far the edge rectangles run past the vertices (far above rounding errors)."""


def tool_path(
    ring: np.ndarray,
    radius_mm: float,
    *,
    outside: bool,
    tolerance_mm: float = 0.01,
    min_segment_mm: float = 0.0,
) -> list[np.ndarray]:
    """The closed tool-centre path(s) for cutting along ``ring`` with a round tool.

    Parameters
    ----------
    ring : (n, 2) array_like of float
        A simple polygon ring, mm, in either orientation; the first point may be
        repeated at the end.
    radius_mm : float
        Tool radius r (half the tool diameter, or half the kerf of a laser), mm, > 0.
    outside : bool
        True to cut outside the region the ring encloses (a part's outline), False to
        cut inside it (a hole, the edge of a pocket).
    tolerance_mm : float, optional
        How much farther than r from the ring the tool centre may run, mm (>= 1e-6).
    min_segment_mm : float, optional
        Merge path vertices so that segments are at least this long wherever that keeps
        the distance guarantee, mm. GRBL needs about feed x 5 ms per segment, so
        0.125 mm at 1500 mm/min. Short segments remain where the geometry needs them:
        on the arcs round sharp corners the segment length is set by r and
        ``tolerance_mm``; raise ``tolerance_mm`` to lengthen them. With
        ``min_segment_mm > 0`` the straight runs sit ``tolerance_mm / 4`` beyond r so
        that chords across finely sampled curves have room.

    Returns
    -------
    list of (m, 2) float64 arrays
        Closed paths, mm, counter-clockwise, first point not repeated. Outside: one
        path, enclosing the ring. Inside: one path per part of the region that the
        tool can reach (a waist narrower than the tool splits it), each enclosed by the
        ring. Use :func:`oriented` for the cutting direction.

    Raises
    ------
    InvalidInputError
        If the ring is not a simple polygon of at least three points, a value is out of
        range, or (inside) the ring is smaller than the tool.

    Notes
    -----
    The tool centre may not come closer than r to the ring, so it must stay out of
    ``N(r)``, the set of points within r of the ring. The path is built as the boundary
    of a union B of polygons: for every edge a rectangle reaching ``r0`` to either side
    (r0 = r, or ``r + tolerance / 4`` with ``min_segment_mm > 0``), for every vertex a
    fan over the wedge between its edges' normals (where the vertex is the nearest ring
    point) whose sides touch the circle of radius r and whose corners are at most
    ``r + 0.8 tolerance`` away. Then ``N(r) <= B <= N(r + tolerance)`` as sets, and a
    point on the boundary of the union of B and P (outside; P is the region the ring
    encloses) or of ``P - B`` (inside) lies in the interior of neither, so its distance
    to the ring is at least r and at most ``r + tolerance``. That holds along whole
    segments, since they are pieces of the polygons' sides. An arc step spans at most
    ``2 acos(r / (r + 0.8 tolerance))``; straight runs are exact offsets of the edges.

    A vertex is merged away only after checking the new segment exactly: its distance
    to the ring (``shapely.distance``, exact for segments) is at least r, and it lies
    inside a second union of polygons that is itself inside ``N(r + tolerance)``.

    Outside, material enclosed by the ring's own folds (an inlet narrower than the tool
    whose mouth closes) is not reached; inside, corners sharper than the tool and waists
    narrower than it leave material, as any round tool does. A slot exactly as wide as
    the tool (to rounding) may give a path that runs into it and back, touching itself
    there; such a path is left as it is (no merging), the distances still hold.

    Examples
    --------
    >>> square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    >>> [path] = tool_path(square, 1.0, outside=False)
    >>> np.round(np.sort(path, axis=0)[[0, -1]], 6).tolist()
    [[1.0, 1.0], [9.0, 9.0]]
    >>> [path] = tool_path(square, 1.0, outside=True)
    >>> d = shapely.distance(shapely.points(path), LinearRing(square))
    >>> bool(d.min() >= 1.0 - 1e-9 and d.max() <= 1.01)
    True
    """
    points = _as_ring(ring)
    r = _positive("radius_mm", radius_mm)
    tol = _positive("tolerance_mm", tolerance_mm)
    if tol < _MIN_TOLERANCE_MM:
        raise InvalidInputError(
            f"tool_path: tolerance_mm = {tol:g}: must be >= {_MIN_TOLERANCE_MM:g} mm"
        )
    min_seg = float(min_segment_mm)
    if not math.isfinite(min_seg) or min_seg < 0:
        raise InvalidInputError(
            f"tool_path: min_segment_mm = {min_segment_mm!r}: must be a number >= 0"
        )
    base = r + (0.25 * tol if min_seg > 0 else 0.0)
    reach = r + 0.8 * tol
    polygon = Polygon(points)
    band = shapely.union_all(_band_pieces(points, base, r, reach))
    if outside:
        region = shapely.union(polygon, band)
        biggest = max(shapely.get_parts(region), key=lambda p: p.area)
        rings = [np.asarray(biggest.exterior.coords)]
        if len(biggest.interiors):
            log.debug(
                "tool_path: %d pockets outside the ring are closed to the tool",
                len(biggest.interiors),
            )
    else:
        region = shapely.difference(polygon, band)
        rings = [
            np.asarray(ring_.coords)
            for part in shapely.get_parts(region)
            if part.area > 0
            for ring_ in (part.exterior, *part.interiors)
        ]
        if not rings:
            raise InvalidInputError(_too_small_message(polygon, r, reach))
    ring_line = LinearRing(points)
    upper = None
    if min_seg > 0:
        near = r + 0.9 * tol
        upper = shapely.union_all(_band_pieces(points, near, near, r + tol))
        shapely.prepare(upper)
    paths = []
    for coords in rings:
        path = _simplify(coords[:-1], ring_line, r, None, 0.0)
        if upper is not None and not LinearRing(path).is_simple:
            log.debug("tool_path: the path touches itself; short segments kept")
        elif upper is not None:
            merged = _simplify(path, ring_line, r, upper, min_seg)
            if _still_fits(merged, polygon, outside):
                path = merged
            else:
                log.warning("tool_path: merging short segments failed; kept them all")
        if len(path) >= 3:
            paths.append(path if signed_area(path) > 0 else path[::-1].copy())
    if not paths:
        raise InvalidInputError(_too_small_message(polygon, r, reach))
    log.debug(
        "tool_path: r = %g mm, %s, %d path(s), %d vertices",
        r,
        "outside" if outside else "inside",
        len(paths),
        sum(len(p) for p in paths),
    )
    return paths


def circle_path_radius(hole_diameter_mm: float, tool_diameter_mm: float) -> float:
    """Radius of the tool-centre circle that cuts a round hole, mm (exact).

    Parameters
    ----------
    hole_diameter_mm : float
        Diameter of the finished hole, mm, > 0.
    tool_diameter_mm : float
        Diameter of the tool (or the kerf), mm, > 0.

    Returns
    -------
    float
        ``(hole - tool) / 2``; 0 when they are equal (a plunge cuts the hole).

    Raises
    ------
    InvalidInputError
        If a diameter is not a number > 0 or the hole is smaller than the tool.

    Examples
    --------
    >>> circle_path_radius(8.0, 3.175)
    2.4125
    """
    hole = _positive("hole_diameter_mm", hole_diameter_mm)
    tool = _positive("tool_diameter_mm", tool_diameter_mm)
    if hole < tool:
        raise InvalidInputError(
            f"circle_path_radius: the hole (diameter {hole:g} mm) is smaller than the "
            f"tool (diameter {tool:g} mm); use a tool of at most {hole:g} mm"
        )
    return 0.5 * (hole - tool)


def oriented(path: np.ndarray, climb: bool, outside: bool) -> np.ndarray:
    """The closed path run in the direction of climb or conventional milling.

    For a router bit spinning clockwise seen from above (M3), the cutting edge at the
    wall moves against the tool's travel, which is climb milling, when the finished
    wall is on the right of the travel:

    ============  ==================  ==========================
    contour       climb               conventional
    ============  ==================  ==========================
    outside       clockwise           counter-clockwise
    inside        counter-clockwise   clockwise
    ============  ==================  ==========================

    A laser has no preferred direction.

    Parameters
    ----------
    path : (m, 2) array_like of float
        Closed path, mm, first point not repeated.
    climb : bool
        True for climb milling, False for conventional.
    outside : bool
        True if the path runs outside the part (an outline), False inside (a hole).

    Returns
    -------
    (m, 2) float64
        A new array, the same points starting at the same point, reversed if needed.

    Examples
    --------
    >>> square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    >>> oriented(square, climb=True, outside=True)[:2].tolist()
    [[0.0, 0.0], [0.0, 1.0]]
    """
    points = np.array(path, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 3:
        raise InvalidInputError(
            f"oriented: path must be (m, 2) with m >= 3, got shape {points.shape}"
        )
    want_clockwise = climb == outside
    if (signed_area(points) < 0) == want_clockwise:
        return points
    return np.roll(points[::-1], 1, axis=0)


# -- construction ------------------------------------------------------------------------


def _band_pieces(
    points: np.ndarray, half_width: float, inner: float, outer: float
) -> list[Polygon]:
    """Polygons whose union B has ``N(inner) <= B <= N(outer)`` (as sets) about the ring.

    One rectangle per edge (``inner <= half_width < outer`` to either side) and one fan
    per vertex. A point whose nearest ring point is inside an edge is in that edge's
    rectangle; one whose nearest point is a vertex lies in the vertex's wedge, between
    the normals of its two edges (the turn angle wide). The fan covers that wedge out to
    ``inner``: its sides touch the circle of radius ``inner`` and its corners are at
    most ``outer`` from the vertex.
    """
    edges = np.roll(points, -1, axis=0) - points
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    directions = edges / lengths[:, None]
    normals = np.column_stack([directions[:, 1], -directions[:, 0]])  # right-hand
    # each rectangle runs on a little past its ends, so that neighbours overlap instead
    # of meeting on a line through the vertex, where rounding could leave a hairline
    # crack reaching the ring; its corners stay within ``outer`` of the vertex
    overlap = min(_OVERLAP_MM, 0.5 * math.sqrt(outer**2 - half_width**2))
    offset = half_width * normals
    start = points - overlap * directions
    end = np.roll(points, -1, axis=0) + overlap * directions
    rectangles = np.stack(
        [start + offset, end + offset, end - offset, start - offset], axis=1
    )
    pieces = list(shapely.polygons(rectangles))
    max_step = min(2.0 * math.acos(inner / outer), _MAX_STEP_RAD)
    d_in, d_out = np.roll(directions, 1, axis=0), directions
    turn = np.arctan2(
        d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0],
        np.sum(d_in * d_out, axis=1),
    )
    n_in = np.roll(normals, 1, axis=0)
    first_rad = np.arctan2(n_in[:, 1], n_in[:, 0]) + np.where(turn > 0, 0.0, np.pi)
    fans = [
        np.vstack([centre, centre + _fan(first, sweep, inner, max_step)])
        for centre, first, sweep in zip(points, first_rad, turn, strict=True)
        if abs(sweep) > 1e-12
    ]
    if fans:  # one call builds them all (a ring per fan, closed by shapely)
        sizes = [len(f) for f in fans]
        rings = shapely.linearrings(
            np.concatenate(fans), indices=np.repeat(np.arange(len(fans)), sizes)
        )
        pieces += list(shapely.polygons(rings))
    return pieces


def _fan(
    first_rad: float, sweep_rad: float, radius: float, max_step: float
) -> np.ndarray:
    """Points, about centre 0, of a fan that covers a circular sector of ``radius``.

    The sector starts at angle ``first_rad`` and turns through ``sweep_rad`` (signed).
    The fan runs from the sector's first edge point, by sides that touch the circle at
    equal steps of at most ``max_step``, to its last edge point; a side touching at t
    and t + s has its corner at angle t + s/2, at ``radius / cos(s / 2)``.
    """
    n_steps = max(1, math.ceil(abs(sweep_rad) / max_step))
    touch = first_rad + sweep_rad * np.arange(n_steps + 1) / n_steps
    half = 0.5 * sweep_rad / n_steps
    corner = touch[:-1] + half
    angles = np.concatenate([touch[:1], corner, touch[-1:]])
    distance = np.full(len(angles), radius)
    distance[1:-1] = radius / math.cos(half)
    return distance[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])


def _simplify(
    path: np.ndarray,
    ring_line: LinearRing,
    radius: float,
    upper: shapely.Geometry | None,
    min_segment: float,
) -> np.ndarray:
    """Drop vertices that are collinear or end a segment shorter than ``min_segment``.

    A collinear vertex (within ``_COLLINEAR_MM`` of the chord of its neighbours) goes
    if the chord is at least ``radius`` from the ring. A segment b-c shorter than
    ``min_segment`` (a before b, d after c) joins the shorter of its neighbours: c goes
    if b-d is valid, or b if a-c is; failing both it shrinks to its midpoint m if a-m
    and m-d are valid. Growing the shortest chord first leaves slack for the remainder
    at the end of a closed curve. Then every vertex goes whose chord is valid and at
    least ``min_segment`` long (fewer blocks to stream). A segment is valid if it is at least
    ``radius`` from the ring and covered by ``upper`` (a region within r + tolerance of
    the ring).

    The vertices are visited one at a time, as described; only the exact checks of
    the chords are made in batches (:class:`_Chords`), ahead of the visits that ask
    for them.
    """
    pts = np.array(path, dtype=np.float64)
    step = np.roll(pts, -1, axis=0) - pts
    pts = pts[np.hypot(step[:, 0], step[:, 1]) > 0]
    n = len(pts)
    if min_segment <= 0 and not _any_collinear(pts):
        return pts  # no vertex is collinear and no segment too short: nothing to do
    xy = pts.tolist()  # the visits below work on Python floats, one vertex at a time
    prev = list(range(-1, n - 1))
    prev[0] = n - 1
    nxt = [*range(1, n), 0]
    alive = [True] * n
    n_alive = n
    chords = _Chords(ring_line, radius, upper)

    def remove(b: int) -> None:
        nonlocal n_alive
        alive[b] = False
        n_alive -= 1
        a, c = prev[b], nxt[b]
        nxt[a], prev[c] = c, a
        queue.extend((a, c))

    if min_segment > 0:  # the checks the visits of the short segments will ask for
        wanted = []
        for b in range(n):
            c = nxt[b]
            if math.dist(xy[b], xy[c]) < min_segment:
                wanted += [(xy[b], xy[nxt[c]]), (xy[prev[b]], xy[c])]
        chords.check_ahead(wanted)
    queue = deque(range(n))
    while queue and n_alive > 3:
        b = queue.popleft()
        if not alive[b]:
            continue
        a, c = prev[b], nxt[b]
        d = nxt[c]
        pa, pb, pc, pd = xy[a], xy[b], xy[c], xy[d]
        if _point_segment_distance(pb, pa, pc) <= _COLLINEAR_MM:
            if chords.valid(pa, pc, check_upper=False):
                remove(b)
            continue
        if math.dist(pc, pb) >= min_segment or n_alive <= 4:
            continue
        # the short segment b-c: lengthen it by the shorter of its neighbours
        options = sorted(
            [(math.dist(pd, pb), c, pb, pd), (math.dist(pc, pa), b, pa, pc)],
            key=lambda option: option[0],
        )
        for _, vertex, p, q in options:
            if chords.valid(p, q):
                remove(vertex)
                break
        else:
            middle = [0.5 * (pb[0] + pc[0]), 0.5 * (pb[1] + pc[1])]
            if chords.valid(pa, middle) and chords.valid(middle, pd):
                xy[b] = middle
                remove(c)
                queue.append(b)
    if min_segment > 0:  # then drop what is not needed: no segment gets shorter
        queue = deque(b for b in range(n) if alive[b])
        chords.check_ahead(
            [
                (xy[prev[b]], xy[nxt[b]])
                for b in queue
                if math.dist(xy[prev[b]], xy[nxt[b]]) >= min_segment
            ]
        )
        while queue and n_alive > 3:
            b = queue.popleft()
            if not alive[b]:
                continue
            pa, pc = xy[prev[b]], xy[nxt[b]]
            if math.dist(pc, pa) >= min_segment and chords.valid(pa, pc):
                remove(b)
    start = alive.index(True)
    order = [start]
    while (k := nxt[order[-1]]) != start:
        order.append(k)
    return np.array([xy[k] for k in order], dtype=np.float64)


class _Chords:
    """The exact validity checks of chords for :func:`_simplify`, with a memory.

    A chord p-q is valid if p != q, its distance to the ring (``shapely.distance``,
    exact for segments) is at least ``radius`` (less ``_LOWER_SLACK_MM``), and, unless
    asked not to check it, ``upper`` covers it (False without ``upper``). The answer
    depends on p and q only, so it is kept: :meth:`check_ahead` answers many chords
    in a few vectorised calls, and :meth:`valid` looks them up (or asks GEOS).
    """

    def __init__(
        self, ring_line: LinearRing, radius: float, upper: shapely.Geometry | None
    ) -> None:
        self.ring_line = ring_line
        self.radius = radius
        self.upper = upper
        self.far: dict[tuple[float, ...], bool] = {}  # at least r from the ring
        self.covered: dict[tuple[float, ...], bool] = {}  # covered by upper

    def check_ahead(self, pairs: list[tuple[list[float], list[float]]]) -> None:
        """Answer the chords ``pairs`` (of p and q, each [x, y]) in batches."""
        keys = list(dict.fromkeys((*p, *q) for p, q in pairs if p != q))
        keys = [k for k in keys if k not in self.far]
        if not keys:
            return
        lines = shapely.linestrings(np.array(keys, dtype=np.float64).reshape(-1, 2, 2))
        with np.errstate(all="ignore"):  # GEOS may raise spurious FP flags
            distance = shapely.distance(lines, self.ring_line)
        far = distance >= self.radius - _LOWER_SLACK_MM  # NaN is not far
        self.far.update(zip(keys, far.tolist(), strict=True))
        if self.upper is not None and far.any():
            covered = shapely.covers(self.upper, lines[far])
            self.covered.update(
                zip(itertools.compress(keys, far), covered.tolist(), strict=True)
            )

    def valid(self, p: list[float], q: list[float], check_upper: bool = True) -> bool:
        """Whether the chord p-q is valid (see the class docstring)."""
        if p == q:
            return False
        key = (*p, *q)
        far = self.far.get(key)
        if far is None:  # not asked ahead: check this one chord
            line = shapely.linestrings([p, q])
            with np.errstate(all="ignore"):  # GEOS may raise spurious FP flags
                distance = shapely.distance(line, self.ring_line)
            far = self.far[key] = bool(distance >= self.radius - _LOWER_SLACK_MM)
            if far and self.upper is not None:
                self.covered[key] = bool(self.upper.covers(line))
        if not far:
            return False
        return not check_upper or (self.upper is not None and self.covered[key])


def _any_collinear(pts: np.ndarray) -> bool:
    """Whether a vertex of the closed path (n, 2) may be collinear.

    That is, within ``_COLLINEAR_MM`` of the chord of its neighbours: a vectorised
    :func:`_point_segment_distance`, with slack for its rounding.
    """
    a, b = np.roll(pts, 1, axis=0), np.roll(pts, -1, axis=0)
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", pts - a, ab) / np.where(denom > 0, denom, 1.0)
    foot = a + np.clip(t, 0.0, 1.0)[:, None] * ab
    distance = np.hypot(*(pts - foot).T)
    return bool((distance <= 2.0 * _COLLINEAR_MM).any())


def _point_segment_distance(
    p: Sequence[float], a: Sequence[float], b: Sequence[float]
) -> float:
    abx, aby = b[0] - a[0], b[1] - a[1]
    apx, apy = p[0] - a[0], p[1] - a[1]
    denom = abx * abx + aby * aby
    t = 0.0 if denom == 0 else min(1.0, max(0.0, (apx * abx + apy * aby) / denom))
    return math.hypot(apx - t * abx, apy - t * aby)


def _still_fits(path: np.ndarray, polygon: Polygon, outside: bool) -> bool:
    """Whether a merged path is still a simple ring on the right side of the polygon."""
    if len(path) < 3 or not LinearRing(path).is_simple:
        return False
    inside_of_path = Polygon(path)
    if outside:
        return bool(inside_of_path.contains(polygon))
    return bool(polygon.contains(inside_of_path))


# -- input checks ------------------------------------------------------------------------


def _as_ring(ring: np.ndarray) -> np.ndarray:
    points = np.array(ring, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise InvalidInputError(f"tool_path: ring must be (n, 2), got {points.shape}")
    if not np.isfinite(points).all():
        raise InvalidInputError("tool_path: ring has non-finite coordinates")
    step = np.roll(points, -1, axis=0) - points
    points = points[np.hypot(step[:, 0], step[:, 1]) > 0]  # repeated points
    if len(points) < 3:
        raise InvalidInputError(
            f"tool_path: ring has {len(points)} distinct points; expected >= 3"
        )
    polygon = Polygon(points)
    if not polygon.is_valid or polygon.area <= 0:
        raise InvalidInputError(
            "tool_path: ring is not a simple polygon "
            f"({shapely.is_valid_reason(polygon)}, area {polygon.area:g} mm^2)"
        )
    return points


def _positive(name: str, value: float) -> float:
    number = float(value)
    if not math.isfinite(number) or number <= 0:
        raise InvalidInputError(f"{name} = {value!r}: must be a number > 0 (mm)")
    return number


def _too_small_message(polygon: Polygon, radius: float, reach: float) -> str:
    with np.errstate(all="ignore"):  # GEOS's search sets spurious flags on slivers
        widest = shapely.maximum_inscribed_circle(
            polygon, 1e-4 * math.sqrt(polygon.area)
        )
    return (
        f"tool_path: the ring (inside cut, area {polygon.area:.4g} mm^2) is smaller "
        f"than the tool (diameter {2 * radius:g} mm): the widest circle in it has "
        f"diameter {2 * widest.length:.4g} mm, and no tool-centre path fits "
        f"(a path needs a circle of diameter up to {2 * reach:.4g} mm)"
    )
