"""Single-stroke labels: text as engraving polylines, and where a label fits on a part.

The parts stage engraves every part's id on it. :func:`text_strokes` renders text with
the Hershey simplex roman font (``futural`` of the Hershey-Fonts package) as open
polylines in mm; :func:`place_label` finds where the text fits inside a part outline,
clear of its edge and its holes, shrinking the text when it must.

Size is set by cap height, measured on the font's ``H``: 21 font units from baseline to
the top of a capital. Renderers that normalise from the descender line (the package's
``normalize_rendering`` divides by the 28 units from the cap line to the lowest
descender) make capitals 21 / 28 = 75 % of the size asked for. The Hershey data's
acknowledgements ship beside this module in ``HERSHEY-NOTICE.txt``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache, lru_cache

import numpy as np
import shapely
from shapely.geometry import Point, Polygon
from shapely.geometry.base import BaseGeometry

from fabkit.errors import InvalidInputError

__all__ = [
    "FONT_NAME",
    "LabelRoom",
    "label_room",
    "place_in",
    "place_label",
    "text_size",
    "text_strokes",
    "turn_matrix",
]

FONT_NAME = "futural"
"""The Hershey simplex roman font: one stroke per line, no serifs."""

_SHRINK = 0.9
"""Each next cap height tried by :func:`place_label` is this share of the one before."""
_QUAD_SEGS = 16
"""Segments per quarter circle of the shapely buffers that make the allowed region."""
_CHORD = 1.0 / math.cos(math.pi / (4 * _QUAD_SEGS))
"""Buffer distances are enlarged by this factor: the chords of a buffered arc lie
inside the true arc (by up to 1 - cos(pi / (4 quad_segs)) of its radius, 0.12 % at 16
segments), so the enlarged buffer still keeps the whole clearance."""
_EPSILON_MM = 1e-6
"""Slack kept between the text's box and the edge of the allowed region, so that a
stroke never lies on that edge (``within`` is false for lines on the boundary)."""
_ROWS = 11
"""Number of heights across the part at which :func:`place_label` tries a text row."""


@dataclass(frozen=True, eq=False)
class _Glyph:
    strokes: tuple[np.ndarray, ...]  # each (m, 2) float64, font units, y up, x from 0
    advance: float  # font units from this glyph's origin to the next one's


@dataclass(frozen=True, eq=False)
class _Font:
    glyphs: dict[str, _Glyph]
    cap_units: float  # top of 'H' above the baseline, font units


def _joined(strokes: Sequence[Sequence[tuple[int, int]]]) -> list[list[tuple]]:
    """Merge strokes where one ends at the point the next starts; drop single points."""
    out: list[list[tuple]] = []
    for stroke in strokes:
        points = [tuple(p) for p in stroke]
        points = [p for i, p in enumerate(points) if i == 0 or p != points[i - 1]]
        if out and out[-1][-1] == points[0]:
            out[-1].extend(points[1:])
        else:
            out.append(points)
    return [s for s in out if len(s) >= 2]


@cache
def _font() -> _Font:
    """Load and convert the font once per process (about 30 ms)."""
    from HersheyFonts import HersheyFonts

    source = HersheyFonts()
    source.load_default_font(FONT_NAME)
    raw = source.all_glyphs
    # Hershey coordinates grow downwards; the capital H stands on the baseline.
    h_y = [y for stroke in raw["H"].strokes for _, y in stroke]
    baseline, cap_line = max(h_y), min(h_y)
    glyphs = {}
    for char, glyph in raw.items():
        strokes = tuple(
            np.array(
                [(x - glyph.left_offset, baseline - y) for x, y in stroke],
                dtype=np.float64,
            )
            for stroke in _joined(glyph.strokes)
        )
        glyphs[char] = _Glyph(strokes=strokes, advance=float(glyph.char_width))
    return _Font(glyphs=glyphs, cap_units=float(baseline - cap_line))


def _check_text(text: str, where: str) -> None:
    glyphs = _font().glyphs
    for index, char in enumerate(text):
        if char not in glyphs:
            raise InvalidInputError(
                f"{where}: character {char!r} (U+{ord(char):04X}) at index {index} "
                f"of {text!r} is not in the Hershey font {FONT_NAME!r}; it has the "
                "printable ASCII characters only"
            )


def _check_positive(value: float, name: str, where: str) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise InvalidInputError(f"{where}: {name} = {value} mm; expected a number > 0")
    return value


def text_strokes(text: str, cap_height: float) -> list[np.ndarray]:
    """Render ``text`` as single-stroke polylines.

    Parameters
    ----------
    text : str
        Printable ASCII; spaces advance without strokes.
    cap_height : float
        Height of a capital letter (the font's ``H``) above the baseline, mm.

    Returns
    -------
    list of (m, 2) float64
        Open polylines, mm, m >= 2. The baseline is y = 0, the leftmost ink is at
        x = 0 (leading spaces take no room); descenders go below y = 0. Line segments
        that meet end to start within a glyph are joined into one polyline.

    Raises
    ------
    InvalidInputError
        (a ValueError) if ``text`` holds a character the font lacks, or
        ``cap_height`` is not > 0.

    Examples
    --------
    >>> strokes = text_strokes("H", 5.0)
    >>> len(strokes), float(np.vstack(strokes)[:, 1].max())
    (3, 5.0)
    """
    where = "text_strokes"
    cap_height = _check_positive(cap_height, "cap_height", where)
    _check_text(text, where)
    scale = cap_height / _font().cap_units
    return [units * scale for units in _text_units(text)]


@lru_cache(maxsize=4096)
def _text_units(text: str) -> tuple[np.ndarray, ...]:
    """The strokes of ``text`` in font units, leftmost ink at x = 0 (read-only).

    :func:`text_strokes` scales these; a part's label is rendered at up to a dozen cap
    heights, so the glyphs are laid out once per text.
    """
    font = _font()
    placed: list[np.ndarray] = []
    x_units = 0.0
    for char in text:
        glyph = font.glyphs[char]
        shift = np.array([x_units, 0.0])
        placed.extend(s + shift for s in glyph.strokes)
        x_units += glyph.advance
    if not placed:
        return ()
    left = min(float(s[:, 0].min()) for s in placed)
    origin = np.array([left, 0.0])
    units = tuple(s - origin for s in placed)
    for array in units:
        array.flags.writeable = False
    return units


def text_size(text: str, cap_height: float) -> tuple[float, float, float]:
    """Extent of the strokes :func:`text_strokes` makes.

    Parameters
    ----------
    text : str
    cap_height : float
        mm.

    Returns
    -------
    (width, height, descender) : tuple of float
        mm: the ink spans x in [0, width] and y in [-descender, height]. ``height``
        equals ``cap_height`` for text of capitals and digits; ``descender`` is 0 for
        text without descenders. All 0 for text without strokes.

    Raises
    ------
    InvalidInputError
        As :func:`text_strokes`.

    Examples
    --------
    >>> [round(v, 3) for v in text_size("Hg", 21.0)]
    [33.0, 21.0, 7.0]
    """
    where = "text_size"
    cap_height = _check_positive(cap_height, "cap_height", where)
    _check_text(text, where)
    return _size(text, cap_height / _font().cap_units)


def _size(text: str, scale: float) -> tuple[float, float, float]:
    """:func:`text_size` of checked text; ``scale`` is mm per font unit (> 0).

    Scaling by a positive number keeps the order of floats, so the extent of the
    scaled strokes is the scaled extent of the strokes in font units.
    """
    right, top, bottom = _units_extent(text)
    return right * scale, top * scale, max(0.0, -(bottom * scale))


@lru_cache(maxsize=4096)
def _units_extent(text: str) -> tuple[float, float, float]:
    """(max x, max y, min y) of the strokes of ``text`` in font units; 0s if none."""
    units = _text_units(text)
    if not units:
        return 0.0, 0.0, 0.0
    points = np.vstack(units)
    return (
        float(points[:, 0].max()),
        float(points[:, 1].max()),
        float(points[:, 1].min()),
    )


def _keepout_region(
    keepouts: Sequence[BaseGeometry | tuple[float, float, float]],
    distance: float,
    where: str,
) -> BaseGeometry:
    """The union of the keepouts grown by ``distance`` (circles exactly, see _CHORD)."""
    shapes, grow = [], []  # a circle is its centre grown by its radius and distance
    for index, keepout in enumerate(keepouts):
        if isinstance(keepout, BaseGeometry):
            shapes.append(keepout)
            grow.append(distance * _CHORD)
            continue
        try:
            x, y, r = (float(v) for v in keepout)
        except (TypeError, ValueError) as err:
            raise InvalidInputError(
                f"{where}: keepouts[{index}] = {keepout!r}; expected a shapely "
                "geometry or an (x, y, r) circle in mm"
            ) from err
        shapes.append(Point(x, y))
        grow.append((r + distance) * _CHORD)
    if not shapes:
        return Polygon()
    return shapely.union_all(shapely.buffer(shapes, grow, quad_segs=_QUAD_SEGS))


def _boundary_edges(region: BaseGeometry) -> np.ndarray:
    """Every edge of every ring of the polygons in ``region``: (e, 4) x0, y0, x1, y1."""
    parts = shapely.get_parts(region)
    rings = shapely.get_rings(parts[shapely.get_type_id(parts) == 3])
    coords, ring = shapely.get_coordinates(rings, return_index=True)
    same = ring[:-1] == ring[1:]  # rings are closed: each edge joins two rows
    return np.hstack([coords[:-1][same], coords[1:][same]])


def _free_intervals(
    edges: np.ndarray, y_low: np.ndarray, y_high: np.ndarray
) -> list[np.ndarray]:
    """The x-intervals over which each whole band y_low <= y <= y_high is inside.

    ``edges`` are the region's boundary edges (:func:`_boundary_edges`); band k is
    ``y_low[k] <= y <= y_high[k]``. A column of a band is blocked where an edge
    crosses or touches the band, so the blocked x are the union of the edges' x-spans
    within the band; between two blocked spans the band is either wholly inside the
    region or wholly outside, which the even-odd rule at the gap's middle tells.
    Returns one (n_k, 2) array of (low, high) per band, sorted by x.
    """
    x0, y0, x1, y1 = (edges[:, i] for i in range(4))
    low, high = y_low[:, None], y_high[:, None]  # (bands, 1) against (edges,)
    e_low, e_high = np.minimum(y0, y1), np.maximum(y0, y1)
    meets = (e_low <= high) & (e_high >= low)
    dy = y1 - y0
    flat = dy == 0
    slope = (x1 - x0) / np.where(flat, 1.0, dy)
    x_left, x_right = np.minimum(x0, x1), np.maximum(x0, x1)

    def x_at(y: np.ndarray, flat_x: np.ndarray) -> np.ndarray:
        return np.where(flat, flat_x, np.clip(x0 + (y - y0) * slope, x_left, x_right))

    xa = x_at(np.maximum(low, e_low), x_left)
    xb = x_at(np.minimum(high, e_high), x_right)
    span_low = np.where(meets, np.minimum(xa, xb), np.inf)
    span_high = np.where(meets, np.maximum(xa, xb), -np.inf)
    order = np.argsort(span_low, axis=1, kind="stable")
    span_low = np.take_along_axis(span_low, order, axis=1)
    reach = np.maximum.accumulate(np.take_along_axis(span_high, order, axis=1), axis=1)
    # gaps between the blocked spans; left of the first and right of the last is outside
    gap_start, gap_end = reach[:, :-1], span_low[:, 1:]
    band, k = np.nonzero((gap_end > gap_start) & np.isfinite(gap_end))
    starts, ends = gap_start[band, k], gap_end[band, k]
    middle_x = 0.5 * (starts + ends)[:, None]
    middle_y = 0.5 * (y_low + y_high)[band, None]
    crosses = (y0 <= middle_y) != (y1 <= middle_y)
    left_of = x0 + (middle_y - y0) * slope < middle_x
    inside = (crosses & left_of).sum(axis=1) % 2 == 1
    free = np.column_stack([starts, ends])[inside]
    band = band[inside]
    return [free[band == i] for i in range(len(y_low))]


def _cap_heights(cap_height: float, min_cap_height: float) -> list[float]:
    heights = [cap_height]
    while heights[-1] * _SHRINK >= min_cap_height:
        heights.append(heights[-1] * _SHRINK)
    if heights[-1] > min_cap_height:
        heights.append(min_cap_height)
    return heights


def _fit(
    edges: np.ndarray,
    bounds: tuple[float, float, float, float],
    size: tuple[float, float, float],
    centre_x: float,
) -> tuple[float, float] | None:
    """Offset (dx, dy) that puts text of ``size`` inside a region, or None.

    The region is given by its boundary ``edges`` (:func:`_boundary_edges`) and its
    ``bounds``. Rows are tried from the middle of the region outwards; in a row, the
    free interval whose centre is nearest ``centre_x`` wins and the text is centred
    in it.
    """
    width, height, descender = size
    x_min, y_min, x_max, y_max = bounds
    slack = (y_max - y_min) - (height + descender) - 2 * _EPSILON_MM
    if slack < 0 or width + 2 * _EPSILON_MM > x_max - x_min:
        return None
    bottom = y_min + _EPSILON_MM  # lowest y of the text's box
    rows = np.array(
        sorted(
            (bottom + slack * i / (_ROWS - 1) for i in range(_ROWS)),
            key=lambda b: abs(b - (bottom + slack / 2)),
        )
    )
    for row, free in zip(
        rows,
        _free_intervals(edges, rows, rows + height + descender),
        strict=True,
    ):
        fits = free[free[:, 1] - free[:, 0] >= width + 2 * _EPSILON_MM]
        if len(fits):
            low, high = fits[np.argmin(np.abs(fits.sum(axis=1) / 2 - centre_x))]
            return (float(low) + float(high) - width) / 2, float(row) + descender
    return None


@dataclass(frozen=True, eq=False)
class LabelRoom:
    """Where a label's strokes may go on one part: :func:`label_room` makes it.

    The allowed region is the outline shrunk by the clearance and half the stroke
    width, minus every keepout grown by as much. Several texts and layouts tried on one
    part share it: :meth:`without` takes more keepouts out (the strokes of a line
    already placed), :meth:`turned` gives the same room for text along another
    direction, neither building the region again.
    """

    outline: np.ndarray  # (n, 2) the part's polygon, mm
    allowed: BaseGeometry  # prepared
    edges: np.ndarray  # the allowed region's boundary edges (_boundary_edges)
    distance: float  # clearance plus half the stroke width, mm

    @classmethod
    def _of(cls, outline: np.ndarray, allowed: BaseGeometry, distance: float):
        shapely.prepare(allowed)  # for the final check of the strokes
        return cls(outline, allowed, _boundary_edges(allowed), distance)

    def without(self, keepouts: Sequence[BaseGeometry | tuple]) -> LabelRoom:
        """The room less ``keepouts``, each grown by the room's distance."""
        if not keepouts:
            return self
        grown = _keepout_region(keepouts, self.distance, "LabelRoom.without")
        return LabelRoom._of(
            self.outline, self.allowed.difference(grown), self.distance
        )

    def turned(self, degrees: float) -> LabelRoom:
        """The room seen with the part turned by ``-degrees``.

        Text along x in it runs along ``degrees`` on the part. Points map as
        ``p @ turn``; strokes placed in the turned room go back with ``@ turn.T``
        (:func:`turn_matrix`).
        """
        if degrees == 0.0:
            return self
        turn = turn_matrix(degrees)
        allowed = shapely.transform(self.allowed, lambda xy: xy @ turn)
        return LabelRoom._of(self.outline @ turn, allowed, self.distance)


def turn_matrix(degrees: float) -> np.ndarray:
    """(2, 2): row vectors ``p @ turn`` are turned by ``-degrees`` about the origin."""
    a = math.radians(degrees)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def label_room(
    outline: np.ndarray,
    keepouts: Sequence[BaseGeometry | tuple[float, float, float]],
    clearance: float,
    *,
    line_width: float = 0.0,
) -> LabelRoom | None:
    """The room a label has inside ``outline``, clear of its edge and the keepouts.

    Arguments as for :func:`place_label`. None if no room is left at all.

    Raises
    ------
    InvalidInputError
        If ``outline`` is not a valid polygon of >= 3 points, or ``clearance`` or
        ``line_width`` is negative.
    """
    where = "place_label"
    for name, value in (("clearance", clearance), ("line_width", line_width)):
        if not math.isfinite(float(value)) or float(value) < 0:
            raise InvalidInputError(f"{where}: {name} = {value} mm; expected >= 0")
    points = np.asarray(outline, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 3:
        raise InvalidInputError(
            f"{where}: outline must be (n, 2) with n >= 3, got shape {points.shape}"
        )
    polygon = Polygon(points)
    if not polygon.is_valid or polygon.area <= 0:
        raise InvalidInputError(
            f"{where}: outline is not a valid polygon ({shapely.is_valid_reason(polygon)})"
        )
    distance = float(clearance) + 0.5 * float(line_width)
    if distance < 1e-12:  # GEOS buffers a polygon by -5e-324 to nothing
        distance = 0.0
    allowed = polygon.buffer(-distance * _CHORD, quad_segs=_QUAD_SEGS).difference(
        _keepout_region(keepouts, distance, where)
    )
    if allowed.is_empty:
        return None
    return LabelRoom._of(points, allowed, distance)


def place_label(
    text: str,
    outline: np.ndarray,
    keepouts: Sequence[BaseGeometry | tuple[float, float, float]],
    cap_height: float,
    min_cap_height: float,
    clearance: float,
    *,
    line_width: float = 0.0,
    above: float = 0.0,
) -> tuple[list[np.ndarray], float] | None:
    """Place ``text`` horizontally inside ``outline``, clear of its edge and the keepouts.

    The allowed region is the outline shrunk by the clearance, minus every keepout grown
    by it. Cap heights from ``cap_height`` down to ``min_cap_height`` are tried, each
    90 % of the one before (the last one exactly ``min_cap_height``); the largest that
    fits wins. At a size, rows of text are tried from the middle of the region (in y)
    outwards; in a row, the text is centred in the free x-interval nearest the middle
    of the outline.

    Parameters
    ----------
    text : str
        As for :func:`text_strokes`.
    outline : (n, 2) float64
        The part's polygon, mm, counter-clockwise.
    keepouts : sequence of shapely geometry or (x, y, r)
        Regions the strokes must stay clear of: holes as (x, y, radius) circles, mm,
        or any shapely geometry.
    cap_height, min_cap_height : float
        The cap height wanted and the smallest acceptable one, mm.
    clearance : float
        Least distance from every stroke to the outline and to every keepout, mm.
    line_width : float
        Width of the engraved line, mm; half of it is added to the clearance.
    above : float
        Only cap heights larger than this are tried, mm (the same sizes as without
        it, the smaller ones left out): a caller comparing layouts asks each next
        one only to beat the best so far.

    Returns
    -------
    (strokes, cap_height) or None
        The strokes of :func:`text_strokes` moved into place (every one within the
        allowed region) and the cap height used; None if the text fits at no size
        (above ``above``).

    Raises
    ------
    InvalidInputError
        If ``outline`` is not a valid polygon of >= 3 points, a size is not > 0,
        ``min_cap_height > cap_height``, ``clearance`` or ``line_width`` is negative,
        or the text holds a character the font lacks.

    Examples
    --------
    >>> beam = np.array([[0, 0], [100, 0], [100, 20], [0, 20]], float)
    >>> strokes, used = place_label("B12", beam, [(10, 10, 3)], 8, 3, 2)
    >>> used
    8.0
    >>> bool(np.vstack(strokes)[:, 0].min() > 15)  # clear of the hole at x = 10
    True
    """
    cap_height, min_cap_height = _check_sizes(text, cap_height, min_cap_height)
    if cap_height <= above:
        return None
    room = label_room(outline, keepouts, clearance, line_width=line_width)
    if room is None:
        return None
    return place_in(room, text, cap_height, min_cap_height, above=above)


def _check_sizes(
    text: str, cap_height: float, min_cap_height: float
) -> tuple[float, float]:
    """The two cap heights as floats, checked with the text."""
    where = "place_label"
    cap_height = _check_positive(cap_height, "cap_height", where)
    min_cap_height = _check_positive(min_cap_height, "min_cap_height", where)
    if min_cap_height > cap_height:
        raise InvalidInputError(
            f"{where}: min_cap_height = {min_cap_height} mm is above cap_height = "
            f"{cap_height} mm; expected min_cap_height <= cap_height"
        )
    _check_text(text, where)
    return cap_height, min_cap_height


def place_in(
    room: LabelRoom,
    text: str,
    cap_height: float,
    min_cap_height: float,
    *,
    above: float = 0.0,
) -> tuple[list[np.ndarray], float] | None:
    """:func:`place_label` in a room made once (:func:`label_room`) for many texts."""
    cap_height, min_cap_height = _check_sizes(text, cap_height, min_cap_height)
    if cap_height <= above:
        return None
    bounds = room.allowed.bounds
    centre_x = (room.outline[:, 0].min() + room.outline[:, 0].max()) / 2
    units = _text_units(text)
    sizes = [size for size in _cap_heights(cap_height, min_cap_height) if size > above]
    if not sizes:
        return None
    if not units:
        return [], sizes[0]

    def placed(size_mm: float) -> list[np.ndarray] | None:
        scale = size_mm / _font().cap_units  # what text_strokes(text, size_mm) uses
        offset = _fit(room.edges, bounds, _size(text, scale), centre_x)
        if offset is None:
            return None
        shift = np.array(offset)
        strokes = [u * scale + shift for u in units]
        n_points = [len(stroke) for stroke in strokes]
        lines = shapely.linestrings(
            np.vstack(strokes), indices=np.repeat(np.arange(len(strokes)), n_points)
        )
        return strokes if shapely.within(lines, room.allowed).all() else None

    # Whatever fits at a size fits at every smaller one: _fit's row k puts the text's
    # box at the same fraction k / (_ROWS - 1) of the room left above it, so the
    # smaller box of row k lies inside the larger one's. Bisection then finds the
    # largest size that fits, trying the smallest first: a layout that must beat
    # ``above`` mostly cannot, and then one try says so.
    best = placed(sizes[-1])
    if best is None:
        return None
    low, high = 0, len(sizes) - 1  # sizes[high] fits; the largest that does is in here
    while low < high:
        middle = (low + high) // 2
        strokes = placed(sizes[middle])
        if strokes is None:
            low = middle + 1
        else:
            best, high = strokes, middle
    return best, sizes[high]
