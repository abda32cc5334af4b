"""Nesting: place every flat part on as few sheets as possible (paper §6.2).

:func:`nest` takes the part outlines (part id -> (n, 2) polygon in the part's own
frame, mm) and a :class:`~fabkit.fab.layout.SheetSpec`, and returns a
:class:`~fabkit.fab.layout.Layout` that the cut-plan stage consumes. Three methods:

``"paper"``
    The greedy FIFO guillotine heuristic of Richter & Alexa 2015, §6.2 and Fig. 10, on
    the parts' bounding boxes (mirrored so that boxes go to the lower-left corner of a
    free rectangle instead of the upper-left one).
``"maxrects"``
    Plain MaxRects (rectpack's ``MaxRectsBssf``, first fit over the open sheets,
    largest area first) on the same bounding boxes.
``"default"``
    True shapes. Every part is first turned so that its bounding box is as low as it
    gets (:func:`_flattest_turn`; the long edges of a planar beam quad need not be
    parallel, so the beam's own frame is not always the flattest). Beams are then
    near-trapezoids: two of them side by side, one possibly turned by 180°,
    interlock at their slanted ends. Parts are chained end to end into strips as
    long as the sheet is wide or high (:func:`_chains`: the best interlocking ends
    first, then :func:`_strips` fills each strip's end), and merged greedily into
    pairs, pairs of pairs and so on (:func:`_merge_round`) while that saves box area;
    then the boxes of every merge level are packed with several MaxRects heuristics
    and orderings, and the paper's and plain MaxRects' layouts are candidates too. The
    layout with the fewest sheets wins, then the one with the least part area on its
    last sheet. Its sheets that hold round parts (support disks) only are then packed
    again staggered (:func:`_restaggered`, :func:`fabkit.fab.circles.pack_circles`):
    disks in boxes cover at most 78.5 % of the room, staggered up to 90.7 %. When
    that last sheet is under 30 % full, a gap filler then tries to
    move its parts into the gaps of the other sheets, true shape
    (:func:`_empty_last_sheets`).

Boxes include the spacing: a part whose bounding box is w x h occupies a box of
(w + spacing) x (h + spacing) in a packing area of (usable width + spacing) x (usable
height + spacing), so boxes that do not overlap keep their parts ``spacing`` apart
and inside the margin. Box sizes are rounded up to 0.01 mm, the packing area down.

How much ``default`` tries is counted, never timed: ``effort`` scales the number of
packing candidates (:data:`CANDIDATES`) and the gap filler's allowance of work units
(:data:`FILL_WORK`), so the same input, ``effort`` and ``seed`` give the same layout
on any machine and under any load.

Every layout :func:`nest` returns has passed :func:`check_layout`.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import numbers
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import rectpack
import shapely
import shapely.affinity

from fabkit.errors import (
    InvalidInputError,
    NestingError,
    counted,
    each_in_processes,
)
from fabkit.fab.circles import pack_circles
from fabkit.fab.layout import Layout, Placement, SheetSpec
from fabkit.fab.part import signed_area

__all__ = ["METHODS", "check_layout", "lower_bound", "nest", "utilisation"]

log = logging.getLogger(__name__)

METHODS = ("default", "paper", "maxrects")
"""The values ``nest`` accepts for ``method``."""

_UNITS_PER_MM = 100
"""Box sizes are integers in 0.01 mm, so that rectpack never compares floats."""

_TOL_MM = 1e-6
"""Slack of :func:`check_layout`: distances and bounds are compared within it."""

_PAIR_SLACK_MM = 1e-4
"""Extra clearance the interlocking search keeps above the spacing."""

_PROFILE_SAMPLES = 40
"""Heights at which item outlines are sampled to estimate interlocking offsets."""

_MIN_GAIN = 0.01
"""A merge must save this fraction of the smaller of its two boxes."""

_MERGE_ROUNDS = 2
"""Rounds of greedy pairing ``default`` tries (pairs, then pairs of pairs)."""

_DISSOLVE_MM = 100.0
"""A chain of :func:`_chains` shorter than the strip by more than this goes back to
single items, which fill the ends of the longer chains' strips."""

_RANDOM_ORDERS = 16
"""Randomised orderings ``default`` tries after its fixed candidates (effort allowing)."""

_RECT_CONFIGS = (
    (rectpack.MaxRectsBssf, rectpack.PackingBin.BFF, rectpack.SORT_AREA),
    (rectpack.MaxRectsBaf, rectpack.PackingBin.BFF, rectpack.SORT_AREA),
    (rectpack.MaxRectsBlsf, rectpack.PackingBin.BFF, rectpack.SORT_AREA),
    (rectpack.MaxRectsBl, rectpack.PackingBin.BFF, rectpack.SORT_AREA),
    (rectpack.MaxRectsBssf, rectpack.PackingBin.BFF, rectpack.SORT_LSIDE),
    (rectpack.MaxRectsBssf, rectpack.PackingBin.BFF, rectpack.SORT_PERI),
    (rectpack.MaxRectsBl, rectpack.PackingBin.BFF, rectpack.SORT_LSIDE),
    (rectpack.MaxRectsBssf, rectpack.PackingBin.BBF, rectpack.SORT_AREA),
    (rectpack.MaxRectsBl, rectpack.PackingBin.BBF, rectpack.SORT_AREA),
    (rectpack.MaxRectsBl, rectpack.PackingBin.BBF, rectpack.SORT_SSIDE),
)
"""(pack algorithm, bin algorithm, sort) that ``default`` runs on every merge level;
then randomised orders, then rectpack's Global bin selection (slow), as far as
:data:`CANDIDATES` times ``effort`` reaches."""


# --- public helpers -----------------------------------------------------------------


def polygon_area(points: np.ndarray) -> float:
    """Unsigned area of a simple polygon (shoelace), mm^2."""
    return abs(signed_area(points))


def lower_bound(
    outlines: Mapping[str, np.ndarray], sheet: SheetSpec, spacing: float = 0.0
) -> int:
    """Fewest sheets any layout can use: total part area over the usable sheet area.

    With ``spacing`` the bound is tighter and still valid: parts at least ``spacing``
    apart, each grown by a disk of radius spacing/2, do not overlap and stay inside
    the usable area grown by spacing/2 on every side; so the grown parts' total area
    over (w + spacing)(h + spacing) bounds the sheets from below too. (Round joins are
    drawn by chords, which only makes the grown area smaller: the bound stays valid.)

    Parameters
    ----------
    outlines : mapping of str to (n, 2) float
        Part outlines, mm.
    sheet : SheetSpec
    spacing : float
        Least distance between parts, mm.

    Returns
    -------
    int
        ``ceil(total area / usable area)``; 0 for no parts.

    Examples
    --------
    >>> square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    >>> lower_bound({"a": square, "b": square, "c": square}, SheetSpec(20, 20, 0))
    1
    """
    total = sum(polygon_area(np.asarray(p, float)) for p in outlines.values())
    if total == 0.0:
        return 0
    if spacing <= 0:
        return max(1, math.ceil(total / sheet.usable_area - 1e-9))
    grown = sum(
        shapely.Polygon(np.asarray(p, float)).buffer(0.5 * spacing, quad_segs=16).area
        for p in outlines.values()
    )
    w = sheet.width - 2 * sheet.margin + spacing
    h = sheet.height - 2 * sheet.margin + spacing
    return max(1, math.ceil(grown / (w * h) - 1e-9))


def utilisation(layout: Layout, outlines: Mapping[str, np.ndarray]) -> float:
    """Fraction of the used sheets' usable area that the parts cover.

    Parameters
    ----------
    layout : Layout
    outlines : mapping of str to (n, 2) float
        The outlines that were nested, mm.

    Returns
    -------
    float
        total part area / (``layout.n_sheets`` * usable area); 0 for no sheets.
    """
    if layout.n_sheets == 0:
        return 0.0
    total = sum(polygon_area(np.asarray(p, float)) for p in outlines.values())
    return total / (layout.n_sheets * layout.sheet.usable_area)


def check_layout(layout: Layout, outlines: Mapping[str, np.ndarray]) -> list[str]:
    """Every problem of a layout, checked with shapely on the true part shapes.

    Checks that every part of ``outlines`` is placed exactly once and nothing else is,
    on a sheet in ``[0, n_sheets)``; that every placed outline lies inside the usable
    area ``[margin, width - margin] x [margin, height - margin]``; and that any two
    outlines on one sheet are at least ``layout.spacing`` apart and do not overlap;
    and, for a ``layout.grain`` layout, that every part is turned by 0° or 180°.
    Distances and bounds are compared within 1e-6 mm.

    Parameters
    ----------
    layout : Layout
    outlines : mapping of str to (n, 2) float
        Part outlines in their own frames, mm.

    Returns
    -------
    list of str
        One line per problem; empty when the layout is valid.
    """
    problems: list[str] = []
    counts: dict[str, int] = {}
    for p in layout.placements:
        counts[p.part] = counts.get(p.part, 0) + 1
    problems += [f"part {pid} is not placed" for pid in outlines if pid not in counts]
    problems += [
        f"part {pid} is placed {n} times" for pid, n in counts.items() if n > 1
    ]
    problems += [
        f"unknown part {pid} is placed" for pid in counts if pid not in outlines
    ]
    sheet, tol = layout.sheet, _TOL_MM
    lo_x, lo_y = sheet.margin - tol, sheet.margin - tol
    hi_x, hi_y = sheet.width - sheet.margin + tol, sheet.height - sheet.margin + tol
    by_sheet: dict[int, list[tuple[str, shapely.Polygon]]] = {}
    for p in layout.placements:
        if p.part not in outlines:
            continue
        if not 0 <= p.sheet < layout.n_sheets:
            problems.append(
                f"part {p.part} is on sheet {p.sheet}, outside 0..{layout.n_sheets - 1}"
            )
            continue
        points = p.apply(np.asarray(outlines[p.part], float))
        x0, y0 = points.min(axis=0)
        x1, y1 = points.max(axis=0)
        if x0 < lo_x or y0 < lo_y or x1 > hi_x or y1 > hi_y:
            problems.append(
                f"part {p.part} on sheet {p.sheet} spans x {x0:.3f}..{x1:.3f}, "
                f"y {y0:.3f}..{y1:.3f} mm, outside the usable area "
                f"{sheet.margin:g}..{sheet.width - sheet.margin:g} x "
                f"{sheet.margin:g}..{sheet.height - sheet.margin:g} mm"
            )
        by_sheet.setdefault(p.sheet, []).append((p.part, shapely.Polygon(points)))
        across = abs((p.angle_deg + 90.0) % 180.0 - 90.0)
        if layout.grain and across > 1e-6:
            problems.append(
                f"part {p.part} on sheet {p.sheet} is turned by {p.angle_deg:g} "
                "degrees, across the grain (only 0 or 180 keep it)"
            )
    for index, placed in sorted(by_sheet.items()):
        problems += _clearance_problems(index, placed, layout.spacing)
    return problems


def _clearance_problems(
    index: int, placed: list[tuple[str, shapely.Polygon]], spacing: float
) -> list[str]:
    """Pairs of parts on sheet ``index`` closer than ``spacing`` or overlapping."""
    geoms = np.array([g for _, g in placed], dtype=object)
    tree = shapely.STRtree(geoms)
    reach = max(spacing - _TOL_MM, 0.0)
    left, right = tree.query(geoms, predicate="dwithin", distance=reach)
    problems = []
    for i, j in zip(left.tolist(), right.tolist(), strict=True):
        if i >= j:
            continue
        distance = float(shapely.distance(geoms[i], geoms[j]))
        overlap = distance == 0.0 and _overlap_area(geoms[i], geoms[j]) > _TOL_MM
        if distance < spacing - _TOL_MM or overlap:
            problems.append(
                f"parts {placed[i][0]} and {placed[j][0]} on sheet {index} are "
                f"{distance:.4f} mm apart"
                + (" and overlap" if overlap else "")
                + f", expected at least {spacing:g} mm"
            )
    return problems


def _overlap_area(a: shapely.Geometry, b: shapely.Geometry) -> float:
    """Area of the intersection of two polygons (made valid first if needed)."""
    a = a if a.is_valid else shapely.make_valid(a)
    b = b if b.is_valid else shapely.make_valid(b)
    return float(shapely.area(shapely.intersection(a, b)))


# --- items: one part, or several interlocked parts, in one box ----------------------


@dataclass(frozen=True)
class _Member:
    """A part inside an item: turned by ``angle_deg`` (a multiple of 90), then moved."""

    part: str
    angle_deg: int
    dx: float
    dy: float


@dataclass(frozen=True, eq=False)
class _Item:
    """Parts packed as one box: their outlines in the item frame fill [0, w] x [0, h]."""

    members: tuple[_Member, ...]
    polygons: tuple[np.ndarray, ...]
    width: float
    height: float
    area: float


def _rotate(points: np.ndarray, angle_deg: int) -> np.ndarray:
    """Points turned counter-clockwise by a multiple of 90°, exactly."""
    c, s = {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}[angle_deg % 360]
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def _single(part: str, outline: np.ndarray) -> _Item:
    """The item of one part, unturned, moved so that its bounding box starts at 0."""
    low = outline.min(axis=0)
    size = outline.max(axis=0) - low
    member = _Member(part, 0, float(-low[0]), float(-low[1]))
    return _Item(
        (member,),
        (outline - low,),
        float(size[0]),
        float(size[1]),
        polygon_area(outline),
    )


def _flattest_turn(outline: np.ndarray) -> float:
    """The turn (degrees, counter-clockwise) that makes ``outline``'s box lowest.

    The height of a polygon's bounding box is least when an edge of its convex hull
    lies flat (rotating calipers), so only the hull edges' directions are tried. A
    beam whose long edges are not parallel (planar quads are not always trapezoids)
    comes out lying on its longest side, which packs into rows of beams.
    """
    hull = shapely.convex_hull(shapely.MultiPoint(outline))
    ring = np.asarray(getattr(hull, "exterior", hull).coords)
    if len(ring) < 4:  # degenerate: a segment or a point
        return 0.0
    edges = np.diff(ring, axis=0)
    angles = np.arctan2(edges[:, 1], edges[:, 0])
    best, best_key = 0.0, None
    for a in angles:
        c, s = math.cos(-a), math.sin(-a)
        x = outline[:, 0] * c - outline[:, 1] * s
        y = outline[:, 0] * s + outline[:, 1] * c
        key = (round(float(np.ptp(y)), 6), -float(np.ptp(x)))
        if best_key is None or key < best_key:
            best, best_key = -math.degrees(a), key
    return best


def _lying_flat(pid: str, outline: np.ndarray) -> tuple[float, _Item]:
    """The turn of :func:`_flattest_turn` and the part's item turned by it."""
    angle = _flattest_turn(outline)
    return angle, _single(pid, _turned(outline, angle))


def _turned(outline: np.ndarray, angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return outline @ np.array([[c, s], [-s, c]])


def _transformed(item: _Item, angle_deg: int, shift: tuple[float, float]) -> _Item:
    """``item`` turned by ``angle_deg`` (a multiple of 90), its box moved to ``shift``."""
    turned_box = _rotate(np.array([[0.0, 0.0], [item.width, item.height]]), angle_deg)
    offset = np.asarray(shift, float) - turned_box.min(axis=0)
    members = tuple(
        _Member(
            m.part,
            (m.angle_deg + angle_deg) % 360,
            *(_rotate(np.array([m.dx, m.dy]), angle_deg) + offset).tolist(),
        )
        for m in item.members
    )
    polygons = tuple(_rotate(p, angle_deg) + offset for p in item.polygons)
    w, h = (item.height, item.width) if angle_deg % 180 else (item.width, item.height)
    return _Item(members, polygons, w, h, item.area)


def _combined(left: _Item, right: _Item) -> _Item:
    """Two items already placed in one frame (bottoms at y = 0), as one item."""
    polygons = left.polygons + right.polygons
    low = np.min([p.min(axis=0) for p in polygons], axis=0)
    high = np.max([p.max(axis=0) for p in polygons], axis=0)
    members = tuple(
        _Member(m.part, m.angle_deg, m.dx - low[0], m.dy - low[1])
        for m in left.members + right.members
    )
    return _Item(
        members,
        tuple(p - low for p in polygons),
        float(high[0] - low[0]),
        float(high[1] - low[1]),
        left.area + right.area,
    )


# --- interlocking: which items to put side by side, and how close -------------------


def _profiles(polygons: Sequence[np.ndarray], ys: np.ndarray) -> np.ndarray:
    """(2, K) leftmost and rightmost x of the polygons on the horizontal lines ``ys``.

    +inf and -inf where a line misses them.
    """
    left = np.full(ys.shape, np.inf)
    right = np.full(ys.shape, -np.inf)
    for p in polygons:
        q = np.roll(p, -1, axis=0)
        y0, y1 = p[:, 1, None], q[:, 1, None]
        x0, x1 = p[:, 0, None], q[:, 0, None]
        inside = (ys >= np.minimum(y0, y1)) & (ys <= np.maximum(y0, y1))
        dy = y1 - y0
        flat = dy == 0
        x = x0 + (ys - y0) / np.where(flat, 1.0, dy) * (x1 - x0)
        x_lo = np.where(flat, np.minimum(x0, x1), x)
        x_hi = np.where(flat, np.maximum(x0, x1), x)
        left = np.minimum(left, np.where(inside, x_lo, np.inf).min(axis=0))
        right = np.maximum(right, np.where(inside, x_hi, -np.inf).max(axis=0))
    return np.stack([left, right])


def _grown_right(right: np.ndarray, step: float, spacing: float) -> np.ndarray:
    """(n, K) right profiles grown by a disk of radius ``spacing`` (Minkowski sum)."""
    reach = int(spacing / step) if step > 0 else 0
    if reach == 0:
        return right + spacing
    grown = right.copy()
    for j in range(1, reach + 1):
        bump = math.sqrt(max(spacing**2 - (j * step) ** 2, 0.0))
        grown[:, j:] = np.maximum(grown[:, j:], right[:, :-j] + bump)
        grown[:, :-j] = np.maximum(grown[:, :-j], right[:, j:] + bump)
    return grown


def _estimated_offsets(
    items: Sequence[_Item], spacing: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sampled estimate of the interlocking offsets of every pair of items.

    How far right of the left item's box start the right item's box must start, for
    every ordered pair of (item, turn by 0° or 180°).

    Returns
    -------
    offsets : (2n, 2n) float
        Row a is item ``a % n`` turned by ``180 * (a // n)`` on the left, column b
        the same for the right item, mm.
    widths, heights : (2n,) float
    """
    n = len(items)
    widths = np.array([it.width for it in items] * 2)
    heights = np.array([it.height for it in items] * 2)
    top = float(heights.max()) + spacing
    ys = np.linspace(-spacing, top, _PROFILE_SAMPLES)
    step = float(ys[1] - ys[0])
    prof = np.zeros((2 * n, 2, _PROFILE_SAMPLES))
    for a, it in enumerate(items):
        prof[a] = _profiles(it.polygons, ys)
        turned = [np.array([it.width, it.height]) - p for p in it.polygons]
        prof[a + n] = _profiles(turned, ys)
    right = _grown_right(prof[:, 1], step, spacing)
    left = prof[:, 0]
    offsets = np.full((2 * n, 2 * n), -np.inf)
    for start in range(0, 2 * n, 64):
        block = right[start : start + 64, None, :] - left[None, :, :]
        block = np.where(np.isfinite(block), block, -np.inf)
        offsets[start : start + 64] = block.max(axis=2)
    return offsets, widths, heights


def _exact_offset(
    left: _Item, right: _Item, estimate: float, clearance: float
) -> float:
    """Smallest shift (within 1e-3 mm) at which ``right`` clears ``left``.

    ``right`` must be ``clearance`` away from ``left``; searched near ``estimate``
    with shapely distances.
    """
    # one Polygon each: the outlines may have different numbers of corners
    fixed = shapely.multipolygons([shapely.Polygon(p) for p in left.polygons])
    moving = shapely.multipolygons([shapely.Polygon(p) for p in right.polygons])

    def clear(t: float) -> bool:
        shifted = shapely.transform(moving, lambda c: c + np.array([t, 0.0]))
        return float(shapely.distance(fixed, shifted)) >= clearance

    hi, step = estimate, 0.5
    while not clear(hi):
        hi += step
        step *= 2.0
    lo, step = hi - 1.0, 1.0
    while clear(lo) and step < 64.0:
        hi, lo = lo, lo - step
        step *= 2.0
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if clear(mid) else (mid, hi)
    return hi


def _box_area(w: np.ndarray | float, h: np.ndarray | float, spacing: float):
    return (w + spacing) * (h + spacing)


def _merge_round(
    items: list[_Item], spacing: float, fits: Callable[[float, float], bool]
) -> list[_Item]:
    """One greedy round of pairing items side by side (either turned by 180°).

    Best box-area saving first, each item at most once; unmatched items stay as they
    are.
    """
    n = len(items)
    if n < 2:
        return items
    offsets, widths, heights = _estimated_offsets(items, spacing)
    w_a, w_b = widths[:, None], widths[None, :]
    span = np.maximum(w_a, offsets + w_b) - np.minimum(offsets, 0.0)
    tall = np.maximum(heights[:, None], heights[None, :])
    boxes = _box_area(widths, heights, spacing)
    gain = boxes[:, None] + boxes[None, :] - _box_area(span, tall, spacing)
    smaller = np.minimum(boxes[:, None], boxes[None, :])
    index = np.arange(2 * n) % n
    valid = (index[:, None] != index[None, :]) & (gain > _MIN_GAIN * smaller)
    valid &= np.isfinite(offsets)
    rows, cols = np.nonzero(valid)
    if rows.size == 0:
        return items
    order = np.argsort(-gain[rows, cols], kind="stable")
    used = np.zeros(n, bool)
    merged: list[_Item] = []
    clearance = max(spacing, 0.0) + _PAIR_SLACK_MM
    for a, b in zip(rows[order].tolist(), cols[order].tolist(), strict=True):
        i, j = a % n, b % n
        if used[i] or used[j]:
            continue
        left = _transformed(items[i], 180 * (a // n), (0.0, 0.0))
        right = _transformed(items[j], 180 * (b // n), (0.0, 0.0))
        t = _exact_offset(left, right, float(offsets[a, b]), clearance)
        pair = _combined(left, _transformed(right, 0, (t, 0.0)))
        saved = boxes[a] + boxes[b] - _box_area(pair.width, pair.height, spacing)
        if saved > _MIN_GAIN * smaller[a, b] and fits(pair.width, pair.height):
            used[i] = used[j] = True
            merged.append(pair)
    return merged + [it for it, u in zip(items, used, strict=True) if not u]


def _tail(item: _Item, from_x: float) -> _Item:
    """The outlines of ``item`` that reach right of ``from_x`` (for clearance tests)."""
    kept = tuple(p for p in item.polygons if p[:, 0].max() >= from_x)
    return _Item((), kept or item.polygons, item.width, item.height, 0.0)


def _strips(
    items: list[_Item], spacing: float, length: float, height_tol: float = 0.1
) -> list[_Item]:
    """Items chained into strips no longer than ``length`` mm, longest item first.

    A strip starts with the widest remaining item; then, while something still fits,
    the item (turned by 0° or 180°) of about the strip's height that adds the most
    width for the least strip length goes to its right end, as close as its true shape
    allows: first fit decreasing, with interlocking ends.
    """
    n = len(items)
    if n < 2:
        return items
    offsets, widths, heights = _estimated_offsets(items, spacing)
    clearance = max(spacing, 0.0) + _PAIR_SLACK_MM
    free = np.ones(n, bool)
    strips: list[_Item] = []
    for first in np.argsort(-widths[:n], kind="stable").tolist():
        if not free[first]:
            continue
        free[first] = False
        strip = _transformed(items[first], 0, (0.0, 0.0))
        last, last_x = first, 0.0
        tried = np.zeros(2 * n, bool)
        while True:
            ends = last_x + offsets[last] + widths
            close = np.abs(heights - strip.height) <= height_tol * strip.height
            ok = (
                np.tile(free, 2) & ~tried & close & (ends <= length) & np.isfinite(ends)
            )
            if not ok.any():
                break
            added = np.maximum(ends - strip.width, 0.0)
            score = np.where(ok, 2.0 * widths - added, -np.inf)
            b = int(np.argmax(score))
            tried[b] = True
            right = _transformed(items[b % n], 180 * (b // n), (0.0, 0.0))
            t = _exact_offset(
                _tail(strip, last_x - spacing),
                right,
                float(last_x + offsets[last, b]),
                clearance,
            )
            if t + right.width > length or t < 0.0:
                continue
            strip = _combined(strip, _transformed(right, 0, (t, 0.0)))
            free[b % n] = False
            tried[:] = False
            last, last_x = b, t
        strips.append(strip)
    return strips


def _chains(
    items: list[_Item],
    spacing: float,
    length: float,
    height_tol: float = 0.1,
    dissolve: float = 0.0,
) -> list[_Item]:
    """Items chained end to end by their best interlocks first, chains <= ``length``.

    Greedy on the ends: every ordered pair of (item, turn by 0° or 180°) that saves
    length by interlocking is a candidate link, the largest saving first; a link is
    taken when both its ends are still free ends of two different chains, the chains'
    heights stay within ``height_tol`` of each other and the chain's estimated length
    stays within ``length`` (a chain may be turned by 180° as a whole to bring the
    end to its side). The chains are then laid out with exact offsets
    (:func:`_exact_offset`; a chain that comes out longer than ``length`` is split)
    and chained into strips by :func:`_strips`, which fills each strip's end; with
    ``dissolve`` > 0, a chain shorter than ``length - dissolve`` first goes back to its
    single items, which then fill the ends of the longer chains. Items that do not
    interlock at all (rectangles) give :func:`_strips`' strips.
    """
    n = len(items)
    if n < 2:
        return items
    offsets, widths, heights = _estimated_offsets(items, spacing)
    save = widths[:, None] + spacing - np.maximum(offsets, 0.0)
    save = np.where(np.isfinite(save), np.maximum(save, 0.0), 0.0)
    index = np.arange(2 * n) % n
    tall = np.maximum(heights[:, None], heights[None, :])
    ok = (index[:, None] != index[None, :]) & (save > _MIN_GAIN)
    ok &= np.abs(heights[:, None] - heights[None, :]) <= height_tol * tall
    rows, cols = np.nonzero(ok)
    order = np.argsort(-save[rows, cols], kind="stable")

    def flip(a: int) -> int:
        return (a + n) % (2 * n)

    chain_of = list(range(n))  # item -> chain id
    chains: dict[int, list[int]] = {i: [i] for i in range(n)}  # oriented, left to right
    span = {i: float(widths[i] + spacing) for i in range(n)}  # est. length as listed
    back = dict(span)  # est. length of the chain turned by 180°
    low = {i: float(heights[i]) for i in range(n)}
    high = dict(low)
    # (item, turn) that can be a chain's right end / left end, the chain turned or not
    free_right = [True] * (2 * n)
    free_left = [True] * (2 * n)
    for a, b in zip(rows[order].tolist(), cols[order].tolist(), strict=True):
        if not (free_right[a] and free_left[b]):
            continue
        ca, cb = chain_of[a % n], chain_of[b % n]
        if ca == cb:
            continue
        turn_left = chains[ca][-1] != a  # then flip(a) is its left end
        turn_right = chains[cb][0] != b
        l_fwd, l_back = (back[ca], span[ca]) if turn_left else (span[ca], back[ca])
        r_fwd, r_back = (back[cb], span[cb]) if turn_right else (span[cb], back[cb])
        fwd = l_fwd + r_fwd - save[a, b]
        if fwd > length + spacing:
            continue
        lo, hi = min(low[ca], low[cb]), max(high[ca], high[cb])
        if hi - lo > height_tol * hi:
            continue
        left, right = chains[ca], chains[cb]
        for x in (left[0], left[-1], right[0], right[-1]):
            free_right[x] = free_left[x] = False
            free_right[flip(x)] = free_left[flip(x)] = False
        if turn_left:
            left = [flip(x) for x in reversed(left)]
        if turn_right:
            right = [flip(x) for x in reversed(right)]
        joined = left + right
        first, last = joined[0], joined[-1]
        free_right[last] = free_right[flip(first)] = True
        free_left[first] = free_left[flip(last)] = True
        chains[ca] = joined
        span[ca], back[ca] = fwd, l_back + r_back - save[flip(b), flip(a)]
        low[ca], high[ca] = lo, hi
        for x in right:
            chain_of[x % n] = ca
        del chains[cb], span[cb], back[cb], low[cb], high[cb]
    clearance = max(spacing, 0.0) + _PAIR_SLACK_MM
    laid: list[_Item] = []
    for key in sorted(chains, key=lambda c: (-span[c], c)):
        seq = chains[key]
        strip, last_x = None, 0.0
        for a in seq:
            item = _transformed(items[a % n], 180 * (a // n), (0.0, 0.0))
            if strip is None:
                strip, last_x, prev = item, 0.0, a
                continue
            t = _exact_offset(
                _tail(strip, last_x - spacing),
                item,
                float(last_x + max(offsets[prev, a], 0.0)),
                clearance,
            )
            if t + item.width > length or t < 0.0:
                laid.append(strip)
                strip, last_x = item, 0.0
            else:
                strip = _combined(strip, _transformed(item, 0, (t, 0.0)))
                last_x = t
            prev = a
        laid.append(strip)
    if len(laid) == n:  # nothing interlocks (rectangles): as :func:`_strips` does
        return _strips(items, spacing, length, height_tol)
    if dissolve > 0.0:
        # a chain well short of a strip leaves its strip's end empty: its items go
        # back (in their given order), to fill the ends of the longer chains
        kept = [it for it in laid if it.width >= length - dissolve]
        taken = {m.part for it in kept for m in it.members}
        laid = kept + [it for it in items if it.members[0].part not in taken]
    return _strips(laid, spacing, length, height_tol)


# --- packing boxes --------------------------------------------------------------------


@dataclass(frozen=True)
class _Packing:
    """Where each box went: sheet index, lower-left corner in units, turned by 90°."""

    sheets: np.ndarray
    x: np.ndarray
    y: np.ndarray
    turned: np.ndarray

    @property
    def n_sheets(self) -> int:
        return int(self.sheets.max()) + 1 if self.sheets.size else 0


def _units_up(mm: np.ndarray | float) -> np.ndarray:
    return np.ceil(np.asarray(mm, float) * _UNITS_PER_MM - 1e-6).astype(np.int64)


def _units_down(mm: float) -> int:
    return math.floor(mm * _UNITS_PER_MM + 1e-6)


def _pack_paper(
    sizes: np.ndarray, bin_size: tuple[int, int], turns: bool = True
) -> _Packing | None:
    """The paper's FIFO guillotine heuristic (§6.2, Fig. 10) on integer boxes.

    A FIFO queue of free rectangles starts with the whole sheet. The largest unplaced
    box that fits the rectangle taken from the queue goes to its corner (turned by 90°
    only if it fits only that way, and only if ``turns``); the rest of the rectangle is
    split in two, keeping the largest rectangle that can be built (config b of Fig. 10
    if the strip beside the box is larger than the strip above it, else config c), and
    both pieces are queued. An empty queue starts a new sheet.
    """
    n = len(sizes)
    w, h = sizes[:, 0], sizes[:, 1]
    by_area = np.argsort(-(w * h), kind="stable")
    ws, hs = w[by_area], h[by_area]
    free = np.ones(n, bool)
    sheets = np.zeros(n, np.int64)
    xs, ys = np.zeros(n, np.int64), np.zeros(n, np.int64)
    turned = np.zeros(n, bool)
    sheet = 0
    while free.any():
        queue = deque([(0, 0, bin_size[0], bin_size[1])])
        placed_here = 0
        while queue:
            rx, ry, rw, rh = queue.popleft()
            straight = free & (ws <= rw) & (hs <= rh)
            sideways = free & (hs <= rw) & (ws <= rh) & turns
            fits = straight | sideways
            if not fits.any():
                continue
            k = int(np.argmax(fits))
            turn = not straight[k]
            bw, bh = (int(hs[k]), int(ws[k])) if turn else (int(ws[k]), int(hs[k]))
            part = by_area[k]
            free[k] = False
            sheets[part], xs[part], ys[part], turned[part] = sheet, rx, ry, turn
            placed_here += 1
            beside, above = (rw - bw) * bh, bw * (rh - bh)
            if beside > above:  # Fig. 10 (b): full-height strip beside, the rest above
                pieces = [(rx + bw, ry, rw - bw, rh), (rx, ry + bh, bw, rh - bh)]
            else:  # Fig. 10 (c): full-width strip above, the rest beside
                pieces = [(rx, ry + bh, rw, rh - bh), (rx + bw, ry, rw - bw, bh)]
            queue.extend(p for p in pieces if p[2] > 0 and p[3] > 0)
        if placed_here == 0:
            return None
        sheet += 1
    return _Packing(sheets, xs, ys, turned)


def _pack_rectpack(
    sizes: np.ndarray,
    bin_size: tuple[int, int],
    pack_algo: type,
    bin_algo: int,
    sort_algo: Callable,
    order: np.ndarray | None = None,
    turns: bool = True,
) -> _Packing | None:
    """Pack integer boxes with rectpack (offline, unlimited sheets).

    Boxes are turned by 90° where that helps, if ``turns``.

    None if it dropped any box: rectpack silently leaves out rectangles that fit
    nowhere.
    """
    packer = rectpack.newPacker(
        mode=rectpack.PackingMode.Offline,
        bin_algo=bin_algo,
        pack_algo=pack_algo,
        sort_algo=rectpack.SORT_NONE if order is not None else sort_algo,
        rotation=turns,
    )
    packer.add_bin(bin_size[0], bin_size[1], count=float("inf"))
    for k in order if order is not None else range(len(sizes)):
        packer.add_rect(int(sizes[k, 0]), int(sizes[k, 1]), int(k))
    packer.pack()
    n = len(sizes)
    sheets = np.full(n, -1, np.int64)
    xs, ys = np.zeros(n, np.int64), np.zeros(n, np.int64)
    turned = np.zeros(n, bool)
    for b, x, y, w, _h, rid in packer.rect_list():
        sheets[rid], xs[rid], ys[rid] = b, x, y
        turned[rid] = w != sizes[rid, 0]
    if (sheets < 0).any():
        return None
    return _Packing(sheets, xs, ys, turned)


def _score(packing: _Packing, areas: np.ndarray) -> tuple[int, float]:
    """(sheets, part area on the last sheet): smaller is better."""
    last = packing.n_sheets - 1
    return packing.n_sheets, float(areas[packing.sheets == last].sum())


# --- the stage ------------------------------------------------------------------------


def _checked_outlines(outlines: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    checked = {}
    for pid, points in outlines.items():
        a = np.array(points, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2 or len(a) < 3:
            raise InvalidInputError(
                f"part {pid}: outline must be an (n >= 3, 2) array, got {a.shape}"
            )
        if not np.isfinite(a).all():
            raise InvalidInputError(f"part {pid}: outline has non-finite coordinates")
        checked[str(pid)] = a
    return checked


def _fits(item: _Item, bin_size, sizes_of, turns: bool = True) -> bool:
    return len(_misfits([item], bin_size, sizes_of([item]), turns)) == 0


def _misfits(items: Sequence[_Item], bin_size, sizes, turns: bool = True) -> np.ndarray:
    """Indices of the items that fit no sheet as they are or (if ``turns``) by 90°."""
    bw, bh = bin_size
    w, h = sizes[:, 0], sizes[:, 1]
    fit = (w <= bw) & (h <= bh)
    if turns:
        fit |= (h <= bw) & (w <= bh)
    return np.nonzero(~fit)[0]


def _check_fit(
    items: Sequence[_Item],
    sheet: SheetSpec,
    bin_size,
    sizes,
    turns: bool = True,
    method: str = "default",
) -> None:
    """Raise NestingError naming every part that fits no sheet in any turn allowed."""
    bad = np.zeros(len(items), bool)
    bad[_misfits(items, bin_size, sizes, turns)] = True
    if not bad.any():
        return
    usable_w, usable_h = sheet.width - 2 * sheet.margin, sheet.height - 2 * sheet.margin
    ids = tuple(items[k].members[0].part for k in np.nonzero(bad)[0])
    sizes_mm = ", ".join(
        f"{items[k].members[0].part} ({items[k].width:.1f} x {items[k].height:.1f} mm)"
        for k in np.nonzero(bad)[0][:5]
    )
    more = f" and {len(ids) - 5} more" if len(ids) > 5 else ""
    how = "in any turn tried" if turns else "along the grain (x along the sheet's x)"
    fix = (
        "; a material with larger sheets takes them, or a smaller --size makes them "
        "shorter"
        if turns
        else "; a larger sheet or a material without keep_grain takes them"
    )
    if turns and method != "default":
        # the paper's heuristic and MaxRects take the parts as drawn, or turned by
        # 90 degrees: the default lays each on its flattest side, or diagonally
        fix = (
            "; --nesting default turns each part to its flattest side (or across the "
            f"sheet's diagonal) and may fit them{fix.replace(';', ', or', 1)}"
        )
    raise NestingError(
        f"{counted(len(ids), 'part fits', 'parts fit')} no sheet {how}: "
        f"{sizes_mm}{more}; the usable "
        f"sheet area is {usable_w:g} x {usable_h:g} mm ({sheet.width:g} x "
        f"{sheet.height:g} mm sheet, margin {sheet.margin:g} mm){fix}",
        ids,
    )


def _layout(
    items: Sequence[_Item],
    sizes: np.ndarray,
    packing: _Packing,
    sheet: SheetSpec,
    spacing: float,
    method: str,
    pre_turn: Mapping[str, float],
) -> Layout:
    """The placements of the packed items; ``pre_turn`` is each part's turn before."""
    placements = []
    for k, item in enumerate(items):
        angle = 90 if packing.turned[k] else 0
        corner = (
            sheet.margin + packing.x[k] / _UNITS_PER_MM,
            sheet.margin + packing.y[k] / _UNITS_PER_MM,
        )
        placed = _transformed(item, angle, corner)
        placements += [
            Placement(
                m.part,
                int(packing.sheets[k]),
                (m.angle_deg + pre_turn[m.part]) % 360.0,
                m.dx,
                m.dy,
            )
            for m in placed.members
        ]
    placements.sort(key=lambda p: (p.sheet, p.part))
    return Layout(sheet, spacing, tuple(placements), packing.n_sheets, method)


def _candidates(
    levels: list[list[_Item]], bin_size: tuple[int, int], seed: int, turns: bool
):
    """(level, spec) in the order ``default`` tries them.

    :func:`_pack_candidate` packs a spec (a plain tuple, so that it can go to
    another process). The paper's heuristic and plain MaxRects on the single boxes
    first (these always run), then every fixed configuration on every merged level,
    then randomised orders, then Global, then the rest of :data:`_FULL_GRID`, then
    Global selection with each MaxRects heuristic on the single boxes: at most 489
    in all (five levels), so ``effort`` 7 tries every one. ``nest`` takes the first
    ``round(effort * CANDIDATES)``, so more effort only adds candidates. Boxes are
    turned by 90° only if ``turns`` (:func:`_pack_candidate` is told).
    """

    def fixed(pack_algo, bin_algo, sort_algo):
        return ("rect", pack_algo, bin_algo, _SORT_NAMES[sort_algo])

    paper = ("paper",)
    yield 0, paper
    yield 0, fixed(*_RECT_CONFIGS[0])
    merged = range(1, len(levels))
    for level in merged:
        yield level, paper
        for config in _RECT_CONFIGS:
            yield level, fixed(*config)
    rng = np.random.default_rng(seed)
    for _ in range(_RANDOM_ORDERS if len(levels) > 1 else 0):
        level = int(rng.integers(1, len(levels)))
        noise = rng.uniform(0.6, 1.4, len(levels[level]))
        pack_algo = (rectpack.MaxRectsBssf, rectpack.MaxRectsBaf)[int(rng.integers(2))]
        yield level, ("order", pack_algo, noise)
    for level in merged:
        yield (
            level,
            fixed(
                rectpack.MaxRectsBssf, rectpack.PackingBin.Global, rectpack.SORT_AREA
            ),
        )
    for config in _RECT_CONFIGS[1:]:
        yield 0, fixed(*config)
    # as far as the effort reaches: every other MaxRects configuration, every level
    tried = set(_RECT_CONFIGS)
    for level in range(len(levels)):
        for config in _FULL_GRID:
            if level > 0 or config not in tried:
                yield level, fixed(*config)
    # and rectpack's Global selection (one sheet at a time) on the single parts
    for pack_algo in _PACK_ALGOS:
        yield 0, fixed(pack_algo, rectpack.PackingBin.Global, rectpack.SORT_AREA)


def _pack_candidate(
    spec: tuple, sizes: np.ndarray, bin_size: tuple[int, int], turns: bool
) -> _Packing | None:
    """Pack ``sizes`` as the candidate ``spec`` of :func:`_candidates` says.

    ``("paper",)``: :func:`_pack_paper`; ``("rect", pack, select, sort name)``:
    rectpack with that configuration; ``("order", pack, noise)``: rectpack in order
    of decreasing box area times ``noise``. A module-level function of plain
    arguments, so that a process pool can run it.
    """
    kind = spec[0]
    if kind == "paper":
        return _pack_paper(sizes, bin_size, turns)
    if kind == "rect":
        _, pack_algo, bin_algo, sort_name = spec
        sort_algo = getattr(rectpack, sort_name)
        return _pack_rectpack(
            sizes, bin_size, pack_algo, bin_algo, sort_algo, turns=turns
        )
    _, pack_algo, noise = spec
    order = np.argsort(-(sizes[:, 0] * sizes[:, 1]) * noise, kind="stable")
    return _pack_rectpack(
        sizes, bin_size, pack_algo, rectpack.PackingBin.BFF, None, order, turns
    )


_PACK_ALGOS = (
    rectpack.MaxRectsBssf,
    rectpack.MaxRectsBaf,
    rectpack.MaxRectsBlsf,
    rectpack.MaxRectsBl,
)

_FULL_GRID = tuple(
    (pack, select, sort)
    for pack in _PACK_ALGOS
    for select in (
        rectpack.PackingBin.BNF,
        rectpack.PackingBin.BFF,
        rectpack.PackingBin.BBF,
    )
    for sort in (
        rectpack.SORT_AREA,
        rectpack.SORT_PERI,
        rectpack.SORT_DIFF,
        rectpack.SORT_SSIDE,
        rectpack.SORT_LSIDE,
        rectpack.SORT_RATIO,
        rectpack.SORT_NONE,
    )
)
"""Every MaxRects heuristic x bin selection x sort: the last candidates ``default``
tries, so that with ``effort`` >= 7 it is never worse than the best of them."""

_SORT_NAMES = {
    getattr(rectpack, name): name
    for name in (
        "SORT_AREA",
        "SORT_PERI",
        "SORT_DIFF",
        "SORT_SSIDE",
        "SORT_LSIDE",
        "SORT_RATIO",
        "SORT_NONE",
    )
}
"""rectpack's sort functions by name: a candidate names its sort, since rectpack's
are lambdas, which cannot be sent to another process."""


def nest(
    outlines: Mapping[str, np.ndarray],
    sheet: SheetSpec,
    spacing: float,
    method: str = "default",
    *,
    effort: float = 1.0,
    seed: int = 0,
    grain: bool = False,
    workers: int = 1,
) -> Layout:
    """Place every part once on as few sheets as possible.

    Parameters
    ----------
    outlines : mapping of str to (n, 2) float
        Part id -> outline polygon in the part's own frame, mm, counter-clockwise; any
        position in the frame.
    sheet : SheetSpec
        Sheet size and margin; as many sheets as needed.
    spacing : float
        Least distance between two parts, mm (the cut width plus what the material
        needs between cuts).
    method : {"default", "paper", "maxrects"}
        See the module docstring.
    effort : float
        How hard ``default`` tries, > 0: it packs ``round(effort * CANDIDATES)``
        candidates (at least the paper's and plain MaxRects' layouts, which come
        first), and the gap filler that may empty a sparse last sheet gets
        ``effort * FILL_WORK`` work units. Both are counted, not timed: the layout
        depends only on the input, ``effort`` and ``seed``, never on the machine or
        its load. The time grows about linearly with ``effort``; 1 takes about 4 s
        on the 490 parts of the bundled model (2 cores), longer when the gap filler
        has to work. Ignored by ``paper`` and ``maxrects``.
    seed : int
        Seed of the randomised orderings ``default`` tries.
    grain : bool
        Keep every part's x axis along the sheet's x axis: parts are turned by 0° or
        180° only (a beam's x axis is its length, so its length runs along the face
        grain of a sheet whose grain runs along its width). Without it, parts are
        turned by any multiple of 90°, and ``default`` first turns each one to its
        flattest box.
    workers : int
        Processes that pack ``default``'s candidates (1: none but this one). The
        layout is the same for any number: every candidate is packed and they are
        compared in the same order.

    Returns
    -------
    Layout
        Every part placed exactly once; it has passed :func:`check_layout`.

    Raises
    ------
    NestingError
        A part fits on no sheet in any turn allowed; ``part_ids`` names them all.
    InvalidInputError
        Bad outline arrays, negative spacing, an unknown method or an effort that
        is not a number > 0.

    Examples
    --------
    >>> beam = np.array([[0.0, 0.0], [200.0, 0.0], [180.0, 40.0], [20.0, 40.0]])
    >>> layout = nest({"B1": beam, "B2": beam}, SheetSpec(300, 120, 10), 6.0)
    >>> layout.n_sheets, len(layout.placements)
    (1, 2)
    """
    if method not in METHODS:
        raise InvalidInputError(f"nest: method {method!r} is not one of {METHODS}")
    if not (spacing >= 0 and math.isfinite(spacing)):
        raise InvalidInputError(f"nest: spacing = {spacing} mm: must be a number >= 0")
    if not (
        isinstance(effort, numbers.Real)
        and not isinstance(effort, bool)
        and math.isfinite(effort)
        and effort > 0
    ):
        raise InvalidInputError(
            f"nest: effort = {effort!r}: must be a finite number > 0 (1 is the default)"
        )
    parts = _checked_outlines(outlines)
    start = time.perf_counter()  # for the log line only: no decision depends on it
    bin_size = (
        _units_down(sheet.width - 2 * sheet.margin + spacing),
        _units_down(sheet.height - 2 * sheet.margin + spacing),
    )
    singles = [_single(pid, p) for pid, p in parts.items()]
    if not singles:
        return Layout(sheet, spacing, (), 0, method)

    # the bin on the packers' 0.01 mm grid, and as it is
    exact_bin = (
        np.array([sheet.width - 2 * sheet.margin, sheet.height - 2 * sheet.margin])
        + spacing
    )

    def box_units(dims: np.ndarray) -> np.ndarray:
        """Boxes (n, 2) of parts ``dims`` mm on the packers' grid, spacing added."""
        dims = np.asarray(dims, float) + spacing
        units = _units_up(dims)
        # a part exactly as long as the usable side takes the whole bin: rounded up,
        # with the sheet rounded down, it had been refused (100.004 mm on 100.004)
        whole = (units > np.array(bin_size)) & (dims <= exact_bin + 1e-9)
        return np.where(whole, np.array(bin_size), units)

    def sizes_of(items: Sequence[_Item]) -> np.ndarray:
        return box_units(np.array([[it.width, it.height] for it in items]))

    # default: every part first turned to its lowest box, unless only the part as
    # given fits a sheet (or the grain forbids the turn)
    turns = not grain
    pre_turn = dict.fromkeys(parts, 0.0)
    if method == "default" and turns:
        for n, (pid, outline) in enumerate(parts.items()):
            angle, flat = _lying_flat(pid, outline)
            if angle and (
                _fits(flat, bin_size, sizes_of)
                or not _fits(singles[n], bin_size, sizes_of)
            ):
                pre_turn[pid] = angle
                singles[n] = flat
            if not _fits(singles[n], bin_size, sizes_of):
                # a long part may still fit the sheet turned diagonally
                for angle in np.arange(0.0, 180.0, 0.25):
                    turned = _single(pid, _turned(outline, float(angle)))
                    if _fits(turned, bin_size, sizes_of):
                        pre_turn[pid], singles[n] = float(angle), turned
                        break
    single_sizes = sizes_of(singles)
    _check_fit(singles, sheet, bin_size, single_sizes, turns, method)

    if method == "paper":
        packing = _pack_paper(single_sizes, bin_size, turns)
        best = (singles, single_sizes, packing)
    elif method == "maxrects":
        packing = _pack_rectpack(
            single_sizes,
            bin_size,
            rectpack.MaxRectsBssf,
            rectpack.PackingBin.BFF,
            rectpack.SORT_AREA,
            turns=turns,
        )
        best = (singles, single_sizes, packing)
    else:
        # there are at most a few hundred candidates: an effort of 1e300 must not
        # overflow islice (round(7e301) is no index)
        n_candidates = max(2, round(min(effort, 1e6) * CANDIDATES))
        best = _best_default(
            singles, bin_size, spacing, seed, n_candidates, turns, workers, box_units
        )
    items, sizes, packing = best
    if packing is None:  # every part fits a sheet, so the packers never drop one
        raise AssertionError("nest: the packer left parts out")
    layout = _layout(items, sizes, packing, sheet, spacing, method, pre_turn)
    layout = dataclasses.replace(layout, grain=grain)
    if method == "default":
        layout = _restaggered(layout, parts)
        layout = _empty_last_sheets(layout, parts, effort * FILL_WORK)
    problems = check_layout(layout, parts)
    if problems:
        raise AssertionError("nest produced an invalid layout: " + "; ".join(problems))
    log.info(
        "nest %s: %d parts on %d sheets in %.2f s",
        method,
        len(parts),
        layout.n_sheets,
        time.perf_counter() - start,
    )
    return layout


CANDIDATES = 70
"""Packing candidates ``default`` tries at ``effort`` 1 (see :func:`_candidates`)."""
FILL_WORK = 450_000
"""Work units the gap filler gets at ``effort`` 1 to move the last sheet's parts into
gaps (only when the last sheet is under 30 % full). One unit is one containment test
of a part in a free region; building a sheet's free region costs
:data:`FREE_REGION_WORK`."""
NO_FIT_WORK = 10
"""Work units of one placed part in a no-fit search of :func:`_find_spot` (about as
long as 10 containment tests)."""
FREE_REGION_WORK = 1000
"""Work units of building one sheet's free region in :func:`_find_spot`."""
SPARSE = 0.3
"""The gap filler tries to empty a last sheet only while its parts cover less than this
fraction of the usable area."""
FILL_ATTEMPTS = 2
"""Orders the gap filler tries, each starting with the part the last one failed on."""


class _Work:
    """A counted allowance of gap-filler work units, spent as the search goes."""

    def __init__(self, units: float) -> None:
        self.left = units
        self.spent = 0

    def spend(self, units: int) -> bool:
        """Take ``units`` from the allowance; False, using it up, if it is short."""
        if units > self.left:
            self.left = 0
            return False
        self.left -= units
        self.spent += units
        return True

    @property
    def exhausted(self) -> bool:
        return self.left <= 0


def _empty_last_sheets(
    layout: Layout, outlines: Mapping[str, np.ndarray], work_units: float
) -> Layout:
    """Move the parts of the last sheet into the gaps of the others, true shape.

    For every part of the last sheet, largest first, each earlier sheet's free region
    (the usable area minus every placed part grown by the spacing, with mitred corners,
    which only adds to what is kept clear) is searched for a position: the part, turned
    by 0, 90, 180 or 270 degrees (0 or 180 on a ``grain`` layout), with one of its
    corners on a corner of the free region, entirely inside it. If every part of the
    last sheet finds a place, the sheet goes and the next last sheet is tried;
    otherwise the layout is kept as it was from that sheet on. The search may spend
    ``work_units`` (see :data:`FILL_WORK`); when they run out, the sheet being emptied
    stays, so the result depends on the count alone, never on the time taken.
    """
    sheet, spacing = layout.sheet, layout.spacing
    usable = shapely.box(
        sheet.margin,
        sheet.margin,
        sheet.width - sheet.margin,
        sheet.height - sheet.margin,
    )
    placements = list(layout.placements)
    n_sheets = layout.n_sheets
    work = _Work(work_units)
    angles = (0, 180) if layout.grain else (0, 90, 180, 270)
    last_area = sum(
        polygon_area(outlines[p.part]) for p in placements if p.sheet == n_sheets - 1
    )
    if n_sheets > 1 and last_area < SPARSE * sheet.usable_area:
        # worth a try: gather each earlier sheet's free space in one corner first
        placements = _compacted(placements, outlines, sheet, spacing, n_sheets - 1)
    while n_sheets > 1 and not work.exhausted:
        last = [p for p in placements if p.sheet == n_sheets - 1]
        if sum(polygon_area(outlines[p.part]) for p in last) >= SPARSE * usable.area:
            break  # too full to go into gaps: not worth the work
        members: dict[int, list] = {k: [] for k in range(n_sheets - 1)}
        for pl in placements:
            if pl.sheet < n_sheets - 1:
                poly = shapely.Polygon(pl.apply(outlines[pl.part]))
                members[pl.sheet].append((pl, poly))
        last.sort(key=lambda pl: -polygon_area(outlines[pl.part]))
        start = {k: list(v) for k, v in members.items()}
        placed_all = False
        for _attempt in range(FILL_ATTEMPTS):  # the part that failed goes first next
            members = {k: list(v) for k, v in start.items()}
            for n, pl in enumerate(last):
                if not _place_or_eject(
                    pl, members, outlines, usable, spacing, work, angles
                ):
                    last.insert(0, last.pop(n))
                    break
            else:
                placed_all = True
                break
            if work.exhausted:
                break
        if not placed_all:
            break
        placements = [pl for k in members for pl, _ in members[k]]
        n_sheets -= 1
        log.info(
            "nest: the last sheet's %d parts moved into gaps (%d work units so far)",
            len(last),
            work.spent,
        )
    log.debug("nest: the gap filler spent %d work units", work.spent)
    if n_sheets == layout.n_sheets:
        return layout
    return dataclasses.replace(layout, placements=tuple(placements), n_sheets=n_sheets)


def _place_or_eject(
    pl, members, outlines, usable, spacing, work, angles=(0, 90, 180, 270)
) -> bool:
    """Put part ``pl`` into a gap of some sheet in ``members``; True if it found one.

    Where it fits nowhere as things are, one smaller part of a sheet may make room:
    it is taken out, ``pl`` goes in its place, and the smaller part is put into a gap
    elsewhere (an ejection chain of length one). ``members`` is updated in place;
    the search spends ``work`` (a :class:`_Work`) and gives up when it runs out.
    """
    outline = outlines[pl.part]
    sheets = sorted(members)

    def polys(k, without=None):
        return [g for n, (_, g) in enumerate(members[k]) if n != without]

    spot = _find_spot(
        outline,
        {n: polys(k) for n, k in enumerate(sheets)},
        usable,
        spacing,
        len(sheets),
        work,
        angles,
    )
    if spot is not None:
        k = sheets[spot[0]]
        new = Placement(pl.part, k, spot[1], spot[2], spot[3])
        members[k].append((new, shapely.Polygon(new.apply(outline))))
        return True
    area = polygon_area(outline)
    for k in sheets:
        smaller = [
            n
            for n, (q, _) in enumerate(members[k])
            if 0.15 * area <= polygon_area(outlines[q.part]) <= area
        ]
        smaller.sort(key=lambda n: polygon_area(outlines[members[k][n][0].part]))
        for n in smaller[:EJECT_TRIES]:
            if work.exhausted:
                return False
            here = _find_spot(
                outline, {0: polys(k, n)}, usable, spacing, 1, work, angles
            )
            if here is None:
                continue
            new = Placement(pl.part, k, here[1], here[2], here[3])
            new_poly = shapely.Polygon(new.apply(outline))
            q = members[k][n][0]
            trial = {
                m: ([*polys(kk, n), new_poly] if kk == k else polys(kk))
                for m, kk in enumerate(sheets)
            }
            there = _find_spot(
                outlines[q.part], trial, usable, spacing, len(sheets), work, angles
            )
            if there is None:
                continue
            kq = sheets[there[0]]
            moved_q = Placement(q.part, kq, there[1], there[2], there[3])
            del members[k][n]
            members[k].append((new, new_poly))
            members[kq].append(
                (moved_q, shapely.Polygon(moved_q.apply(outlines[q.part])))
            )
            return True
    return False


EJECT_TRIES = 12
"""Smaller parts per sheet the gap filler tries to move out of a big part's way."""


def _compacted(placements, outlines, sheet, spacing, n_sheets, passes=2):
    """Slide every part on sheets 0..n_sheets-1 left, then down, as far as it goes.

    Each part moves by the largest shift (bisection to 0.05 mm) at which it stays
    inside the margin and ``spacing`` clear of every other part on its sheet, so the
    free space gathers at the top and the right, where whole parts fit. Only the parts
    whose boxes come within ``spacing`` of the box swept by the move are tested: the
    others cannot be reached.
    """
    out = list(placements)
    reach = spacing + 1e-6
    for k in range(n_sheets):
        index = [n for n, pl in enumerate(out) if pl.sheet == k]
        polys = [shapely.Polygon(out[n].apply(outlines[out[n].part])) for n in index]
        boxes = np.array([p.bounds for p in polys]).reshape(-1, 4)
        for _ in range(passes):
            for axis in (0, 1):
                for a in np.argsort([p.bounds[axis] for p in polys]):
                    room = polys[a].bounds[axis] - sheet.margin
                    swept = boxes[a].copy()
                    swept[axis] -= room
                    near = (
                        (boxes[:, 2] >= swept[0] - reach)
                        & (boxes[:, 0] <= swept[2] + reach)
                        & (boxes[:, 3] >= swept[1] - reach)
                        & (boxes[:, 1] <= swept[3] + reach)
                    )
                    near[a] = False
                    others = [polys[b] for b in np.flatnonzero(near)]
                    step = _slide(polys[a], others, axis, room, spacing)
                    if step > 0:
                        shift = (-step, 0.0) if axis == 0 else (0.0, -step)
                        polys[a] = shapely.affinity.translate(polys[a], *shift)
                        boxes[a] = polys[a].bounds
                        pl = out[index[a]]
                        out[index[a]] = Placement(
                            pl.part,
                            pl.sheet,
                            pl.angle_deg,
                            pl.x + shift[0],
                            pl.y + shift[1],
                        )
    return out


def _slide(poly, others, axis, room, spacing) -> float:
    """How far ``poly`` can move towards -x (axis 0) or -y (1), at most ``room``."""
    if room <= 0.05:
        return 0.0

    def clear(t: float) -> bool:
        shift = (-t, 0.0) if axis == 0 else (0.0, -t)
        moved = shapely.affinity.translate(poly, *shift)
        return not others or bool(
            np.min(shapely.distance(moved, others)) >= spacing + 1e-7
        )

    if clear(room):
        return room
    good, bad = 0.0, room
    while bad - good > 0.05:
        mid = 0.5 * (good + bad)
        if clear(mid):
            good = mid
        else:
            bad = mid
    return good


def _find_spot(
    outline, shapes, usable, spacing, n_sheets, work, angles=(0, 90, 180, 270)
):
    """(sheet, angle, x, y) where ``outline`` fits clear of ``shapes``, or None.

    The part is turned by one of ``angles``.

    Each sheet is searched first with no-fit polygons (:func:`_no_fit_spot`: every
    position at once, exact for convex shapes, the lowest wins), which costs
    :data:`NO_FIT_WORK` units per placed part and angle. Only where a placed part or
    the part itself is not convex, and that found nothing, are the part's corners put
    on the corners of the free region (:data:`FREE_REGION_WORK` for the region, 1 per
    containment test; only the pieces that can hold the part, by area and box, are
    tried; vectorised, but counted as one by one). None as soon as the work runs out.
    """
    area = polygon_area(outline)
    convex_part = _is_convex(outline)
    for k in range(n_sheets):
        placed = shapes[k]
        taken = sum(g.area for g in placed)
        if usable.area - taken < area:
            continue
        grown = _grown_hulls(placed, spacing)  # the same for every angle
        for angle in angles:
            if not work.spend(NO_FIT_WORK * (len(placed) + 1)):
                return None
            shift = _no_fit_spot(
                _rotate(outline, angle), placed, usable, spacing, grown
            )
            if shift is not None:
                return k, float(angle), float(shift[0]), float(shift[1])
        if convex_part and all(_is_convex(g) for g in placed):
            continue  # the no-fit search missed nothing
        if not work.spend(FREE_REGION_WORK):
            return None
        blocked = shapely.unary_union(placed).buffer(
            spacing + 1e-6, join_style="mitre", mitre_limit=10.0
        )
        free = usable.difference(blocked)
        if free.is_empty:
            continue
        shapely.prepare(free)
        pieces = [g for g in getattr(free, "geoms", [free]) if g.area >= area]
        for angle in angles:
            turned = _rotate(outline, angle)
            size = np.ptp(turned, axis=0) - 1e-9
            rings = [
                np.asarray(ring.coords)[:-1]
                for g in pieces
                if g.bounds[2] - g.bounds[0] >= size[0]
                and g.bounds[3] - g.bounds[1] >= size[1]
                for ring in (g.exterior, *g.interiors)
            ]
            if not rings:
                continue
            corners = np.concatenate(rings)
            shifts = (corners[None, :, :] - turned[:, None, :]).reshape(-1, 2)
            for start in range(0, len(shifts), _SPOT_BATCH):
                batch = shifts[start : start + _SPOT_BATCH]
                allowed = len(batch) if work.left >= len(batch) else int(work.left)
                tried = batch[:allowed]
                candidates = shapely.polygons(turned[None, :, :] + tried[:, None, :])
                hits = np.flatnonzero(shapely.contains(free, candidates))
                if hits.size:
                    work.spend(int(hits[0]) + 1)
                    x, y = tried[int(hits[0])]
                    return k, float(angle), float(x), float(y)
                work.spend(allowed)
                if allowed < len(batch):  # the next test is one unit short
                    work.spend(1)
                    return None
    return None


def _is_convex(shape) -> bool:
    """Whether a polygon (array of points or shapely Polygon) is its own hull."""
    poly = shape if isinstance(shape, shapely.Geometry) else shapely.Polygon(shape)
    return poly.area >= poly.convex_hull.area * (1.0 - 1e-9) - 1e-9


def _grown_hulls(placed, spacing) -> list[np.ndarray]:
    """The placed parts' hulls grown by the spacing (and a hair).

    As :func:`_ccw` vertex arrays: what :func:`_no_fit_spot` keeps the part's hull
    out of.
    """
    if not len(placed):
        return []
    grown = shapely.convex_hull(
        shapely.buffer(
            np.asarray(placed),
            spacing + _NFP_MARGIN_MM,
            join_style="mitre",
            mitre_limit=10.0,
        )
    )
    return [_ccw(np.asarray(g.exterior.coords)[:-1]) for g in grown]


def _no_fit_spot(turned, placed, usable, spacing, grown=None):
    """The lowest, then leftmost shift that puts ``turned`` clear of ``placed``, or None.

    ``grown`` is :func:`_grown_hulls` of ``placed`` when the caller has it.

    Works on convex hulls, which only keeps more clear: the shifts that keep the
    part's hull ``spacing`` (and a hair) away from a placed part's hull are those
    outside their no-fit polygon, the hull of the grown placed hull minus the part's
    hull (Minkowski difference, exact for convex shapes); the shifts that keep it in
    the usable area form a rectangle. Any point of that rectangle outside every
    no-fit polygon is a place; the lowest is taken, and checked once more with the
    true shapes.
    """
    part = shapely.convex_hull(shapely.MultiPoint(turned))
    ring = np.asarray(getattr(part, "exterior", part).coords)
    lo, hi = turned.min(axis=0), turned.max(axis=0)
    x0, y0, x1, y1 = usable.bounds
    room = shapely.box(x0 - lo[0], y0 - lo[1], x1 - hi[0], y1 - hi[1])
    if x1 - hi[0] < x0 - lo[0] or y1 - hi[1] < y0 - lo[1]:
        return None
    if grown is None:
        grown = _grown_hulls(placed, spacing)
    if grown:
        minus_part = _ccw(-ring[:-1])
        nfps = [shapely.Polygon(_minkowski_sum(g, minus_part)) for g in grown]
        feasible = room.difference(shapely.unary_union(nfps))
    else:
        feasible = room
    if feasible.is_empty:
        return None
    points = shapely.get_coordinates(feasible)
    roomy = usable.buffer(_TOL_MM)
    for x, y in points[np.lexsort((points[:, 0], points[:, 1]))][:_NFP_TRIES]:
        moved = shapely.Polygon(turned + np.array([x, y]))
        inside = roomy.contains(moved)
        if inside and (
            not len(placed)
            or float(np.min(shapely.distance(moved, np.asarray(placed)))) >= spacing
        ):
            return float(x), float(y)
    return None


def _ccw(points: np.ndarray) -> np.ndarray:
    """A convex polygon's vertices counter-clockwise, from its lowest (then leftmost)."""
    x, y = points[:, 0], points[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) < 0:
        points = points[::-1]
    start = np.lexsort((points[:, 0], points[:, 1]))[0]
    return np.roll(points, -start, axis=0)


def _minkowski_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Minkowski sum of two convex polygons given by :func:`_ccw`, its vertices.

    From the two vertices where the edge directions start (the lowest ones), the edges
    of both taken in the order of their direction (both polygons' edges turn once
    around, counter-clockwise). Where each polygon starts is decided from the same
    angles as the order, so that an edge that falls by a denormal's worth, whose
    angle rounds to 0, does not start a turn that its lowest vertex ends. Each
    vertex is the sum of the two vertices the walk has reached, not a running sum
    of edges: the rounding of a running sum can end a turn a hair beyond its start
    and fold the last edge back over the first (hypothesis found one, 4e-15 mm off).
    """
    a, angles_a = _from_first_edge(a)
    b, angles_b = _from_first_edge(b)
    order = np.argsort(np.r_[angles_a, angles_b], kind="stable")
    from_a = order < len(a)
    # before step k, the walk has taken this many edges of each polygon
    taken_a = np.r_[0, np.cumsum(from_a)[:-1]]
    taken_b = np.r_[0, np.cumsum(~from_a)[:-1]]
    return a[taken_a % len(a)] + b[taken_b % len(b)]


def _from_first_edge(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A counter-clockwise convex polygon from its edge of least direction angle.

    Returns the rolled vertices and the edges' angles in [0, 2 pi), in that order.
    """
    edges = np.roll(points, -1, axis=0) - points
    angles = np.mod(np.arctan2(edges[:, 1], edges[:, 0]), 2.0 * np.pi)
    start = int(np.argmin(angles))
    for _ in range(len(points) - 1):  # the first of a run of parallel edges
        if angles[start - 1] != angles[start]:
            break
        start = (start - 1) % len(points)
    return np.roll(points, -start, axis=0), np.roll(angles, -start)


_NFP_MARGIN_MM = 1e-4
"""Extra clearance the no-fit search keeps, so that a spot on the edge of a no-fit
polygon still passes the spacing check."""
_NFP_TRIES = 8
"""Lowest points of the feasible region the no-fit search checks with true shapes."""

_SPOT_BATCH = 512
"""Candidate spots :func:`_find_spot` tests with one vectorised shapely call."""


def _best_default(
    singles, bin_size, spacing, seed, n_candidates, turns, workers, box_units
):
    """The best (items, sizes, packing) of the first ``n_candidates`` candidates.

    With ``workers`` > 1 the candidates are packed in that many processes; they are
    scored in their own order all the same, so the winner does not depend on it.
    ``box_units(dims)``: the packers' boxes of parts ``dims`` (n, 2) mm, as
    :func:`nest` sizes them.
    """
    bw, bh = bin_size

    def fits(w: float, h: float) -> bool:
        a, b = box_units(np.array([[w, h]]))[0]
        return bool((a <= bw and b <= bh) or (turns and b <= bw and a <= bh))

    usable = (bw / _UNITS_PER_MM - spacing, bh / _UNITS_PER_MM - spacing)
    levels = [singles]
    for length in sorted(set(usable), reverse=True):
        levels.append(_chains(singles, spacing, length, dissolve=_DISSOLVE_MM))
    merged = singles
    for _ in range(_MERGE_ROUNDS):
        merged = _merge_round(merged, spacing, fits)
        if len(merged) == len(levels[-1]):
            break
        levels.append(merged)
    sizes = [box_units(np.array([[i.width, i.height] for i in it])) for it in levels]
    areas = [np.array([i.area for i in it]) for it in levels]
    best, best_score = None, None
    chosen = list(
        itertools.islice(_candidates(levels, bin_size, seed, turns), n_candidates)
    )
    for count, ((level, _), packing) in enumerate(
        zip(chosen, _packed(chosen, sizes, bin_size, turns, workers), strict=True)
    ):
        if packing is None:
            continue
        score = _score(packing, areas[level])
        if best_score is None or score < best_score:
            best, best_score = (levels[level], sizes[level], packing), score
        log.debug("nest candidate %d (level %d): %s", count, level, score)
    return best


def _packed(chosen, sizes, bin_size, turns, workers):
    """The packing of every candidate ``(level, spec)`` in ``chosen``, in order."""
    tasks = [
        (k, spec, sizes[level], bin_size, turns)
        for k, (level, spec) in enumerate(chosen)
    ]
    return [
        packed
        for _, packed in each_in_processes(
            _pack_numbered,
            tasks,
            min(workers, len(chosen)),
            lambda _: (
                "a process packing the nesting candidates was stopped by the system "
                "(out of memory?); run fabkit parts with --jobs 1"
            ),
            ordered=True,
        )
    ]


def _pack_numbered(_k: int, spec, boxes, bin_size, turns):
    """:func:`_pack_candidate`, for :func:`each_in_processes` (``_k``: its number)."""
    return _pack_candidate(spec, boxes, bin_size, turns)


# --- round parts: support disks packed staggered --------------------------------------


def _is_round(item: _Item) -> bool:
    """A single part whose box is square and whose area is that of its inscribed disk."""
    w, h = item.width, item.height
    if len(item.members) != 1 or abs(w - h) > 0.02 * max(w, h, _TOL_MM):
        return False
    # a disk covers pi/4 of its box; a polygon on it a little less, or a little more
    # where its box is narrower than the disk; a square 4/pi, an octagon 1.055
    return 0.97 <= item.area / (math.pi / 4.0 * w * h) <= 1.02


def _restaggered(layout: Layout, outlines: Mapping[str, np.ndarray]) -> Layout:
    """The sheets that hold round parts only, packed again staggered.

    A packing of boxes may leave disks in a square grid on sheets of their own. Their
    disks go through :func:`fabkit.fab.circles.pack_circles` together, each keeping its
    turn; the new blocks replace them when they need fewer sheets, or as many sheets
    with less disk area on the last one (which the gap filler then has less to move).
    Sheets that end up empty go, and the later ones move up.
    """
    sheet = layout.sheet
    by_sheet: dict[int, list[Placement]] = {}
    for pl in layout.placements:
        by_sheet.setdefault(pl.sheet, []).append(pl)
    round_part = {
        pid: _is_round(_single(pid, np.asarray(outlines[pid], float)))
        for pid in outlines
    }
    sheets = [
        k for k, pls in sorted(by_sheet.items()) if all(round_part[p.part] for p in pls)
    ]
    if not sheets:
        return layout
    disks = [pl for k in sheets for pl in by_sheet[k]]
    centres, radii = [], []
    for pl in disks:
        outline = np.asarray(outlines[pl.part], float)
        centre = (outline.min(axis=0) + outline.max(axis=0)) / 2.0
        centres.append(centre)
        radii.append(float(np.linalg.norm(outline - centre, axis=1).max()))
    slack = 2.0 / _UNITS_PER_MM
    try:
        blocks = pack_circles(
            radii,
            sheet.width - 2 * sheet.margin - slack,
            sheet.height - 2 * sheet.margin - slack,
            layout.spacing,
        )
    except ValueError:  # a disk about as large as the sheet: as the boxes put it
        return layout
    last = layout.n_sheets - 1
    if len(blocks) == len(sheets) and sheets[-1] == last:  # as many: a lighter last?
        before = sum(
            r**2 for r, pl in zip(radii, disks, strict=True) if pl.sheet == last
        )
        after = sum(radii[i] ** 2 for i, _, _ in blocks[-1])
        if after >= before - _TOL_MM:
            return layout
    elif len(blocks) >= len(sheets):
        return layout
    moved = []
    for k, block in zip(sheets, blocks, strict=False):
        for i, x, y in block:
            pl = disks[i]
            turned = Placement(pl.part, k, pl.angle_deg, 0.0, 0.0).apply(
                centres[i][None]
            )[0]
            target = np.array([sheet.margin + x, sheet.margin + y])
            moved.append(
                Placement(pl.part, k, pl.angle_deg, *(target - turned).tolist())
            )
    redone = set(sheets)
    kept = [pl for pl in layout.placements if pl.sheet not in redone]
    used = sorted({pl.sheet for pl in kept + moved})
    renumber = {k: n for n, k in enumerate(used)}
    placements = sorted(
        (dataclasses.replace(pl, sheet=renumber[pl.sheet]) for pl in kept + moved),
        key=lambda p: (p.sheet, p.part),
    )
    return dataclasses.replace(layout, placements=tuple(placements), n_sheets=len(used))
