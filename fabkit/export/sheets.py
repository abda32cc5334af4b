"""Cut plans: one sheet of a nesting layout as DXF, SVG and a PNG preview.

The nesting stage leaves a :class:`~fabkit.fab.layout.Layout`; these writers draw one of
its sheets with every part moved into sheet coordinates (mm, origin at the sheet's
lower-left corner) by its :class:`~fabkit.fab.layout.Placement`. The DXF and the SVG
hold the same five layers:

========  ==========================================================  =====
layer     contents                                                    cut?
========  ==========================================================  =====
SHEET     the sheet's border and the usable area inside its margin    no
OUTLINE   every part outline, closed                                  yes
HOLES     the round holes, as circles                                 yes
ENGRAVE   the label strokes, open polylines                           engrave
IDS       every part's id at its centroid                             no
========  ==========================================================  =====

:func:`read_dxf_parts` reads a DXF cut plan back, for tests and later stages. Every file
is written to a temporary file beside the target and then renamed over it, so a crash
never leaves a partial file under the final name.
"""

from __future__ import annotations

import contextlib
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from itertools import pairwise
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.ops import polylabel

from fabkit.errors import InvalidInputError
from fabkit.fab.layout import Layout
from fabkit.fab.part import Part
from fabkit.files import write_atomically

__all__ = [
    "LAYERS",
    "read_dxf_parts",
    "render_sheet_png",
    "write_sheet_dxf",
    "write_sheet_svg",
]

LAYERS = ("SHEET", "OUTLINE", "HOLES", "ENGRAVE", "IDS")
"""The layer names, in drawing order."""

_ACI = {"SHEET": 8, "OUTLINE": 1, "HOLES": 6, "ENGRAVE": 5, "IDS": 3}
"""AutoCAD colour index of each DXF layer: grey, red, magenta, blue, green."""
_RGB = {
    "SHEET": "#808080",
    "OUTLINE": "#ff0000",
    "HOLES": "#ff00ff",
    "ENGRAVE": "#0000ff",
    "IDS": "#008000",
}
"""The same colours for the SVG and the PNG."""
_NOT_CUT = ("SHEET", "IDS")
"""Layers that only annotate; their DXF layers are marked not to plot."""
_ID_HEIGHT_MM = 5.0
"""Height of the id text, unless the part is too small for it."""
_ID_SHARE = 0.3
"""The id text is at most this share of the part's smaller bounding-box side high."""
_TITLE_IN = 0.45
"""Height of the title band above the sheet in the PNG, inches."""
_ID_GAP_MM = 1.0
"""Least room the preview leaves between an id and the engraving."""
_SPOT_TOLERANCE_MM = 0.1
"""How near the preview's id spot is to the point farthest from everything taken."""
_HOLE_QUAD_SEGS = 4
"""Segments per quarter circle of the polygons that stand for holes in the preview."""
_PNG_ID_POINTS = 9.0
"""Size of the ids in the preview, points (bold)."""
_PNG_CIRCLE_SEGMENTS = 32
"""Sides of the polygons the preview draws holes as (a few pixels across at 150 dpi)."""
_PNG_COMPRESS_LEVEL = 3
"""zlib level of the preview: the same pixels in a file about 10 % larger than at
Pillow's default 6, written in two thirds of the time."""
_SVG_LINE_MM = 0.2
_SVG_NAMESPACE = "http://www.w3.org/2000/svg"
_INKSCAPE_NAMESPACE = "http://www.inkscape.org/namespaces/inkscape"


@dataclass(frozen=True, eq=False)
class _Sheet:
    """One sheet's geometry, all in sheet coordinates, mm."""

    index: int
    width: float
    height: float
    margin: float
    outlines: tuple[np.ndarray, ...]  # (n, 2) each, counter-clockwise
    circles: tuple[tuple[float, float, float], ...]  # x, y, radius
    strokes: tuple[np.ndarray, ...]  # (m, 2) each
    ids: tuple[tuple[str, float, float, float], ...]  # text, x, y, text height
    part_area: float  # mm^2, sum of the outlines' areas
    circle_owner: tuple[int, ...]  # index into outlines of every circle's part
    stroke_owner: tuple[int, ...]  # the same for every stroke

    @cached_property
    def free_spots(self) -> tuple[tuple[float, float], ...]:
        """A point in every part as far as possible from its edge, holes and engraving.

        The preview writes the id there, where it hides nothing; the centroid, where
        the DXF and SVG put it, is usually under the engraved label. Each stroke is
        kept out by its bounding box grown by ``_ID_GAP_MM`` and each hole by a
        polygon around its circle: both hold what they stand for, so the spot is
        more than ``_ID_GAP_MM`` from every stroke and outside every hole, and they
        take a fraction of the time of buffering the strokes and merging the buffers.
        """
        n_parts = len(self.outlines)
        outlines = np.array([Polygon(o) for o in self.outlines], dtype=object)
        low = np.array([s.min(axis=0) for s in self.strokes]).reshape(-1, 2)
        high = np.array([s.max(axis=0) for s in self.strokes]).reshape(-1, 2)
        low, high = low - _ID_GAP_MM, high + _ID_GAP_MM
        boxes = shapely.box(low[:, 0], low[:, 1], high[:, 0], high[:, 1])
        circles = np.array(self.circles, dtype=np.float64).reshape(-1, 3)
        holes = shapely.buffer(
            shapely.points(circles[:, :2]),
            circles[:, 2] / math.cos(math.pi / (4 * _HOLE_QUAD_SEGS)),
            quad_segs=_HOLE_QUAD_SEGS,
        )
        taken = np.concatenate([boxes, holes])
        owner = np.array([*self.stroke_owner, *self.circle_owner], dtype=np.int64)
        order = np.argsort(owner, kind="stable")
        start = np.searchsorted(owner[order], np.arange(n_parts + 1))
        free = shapely.difference(
            outlines,
            [shapely.union_all(taken[order[i:j]]) for i, j in pairwise(start)],
        )
        pieces, piece_owner = shapely.get_parts(free, return_index=True)
        area = shapely.area(pieces)
        spots = []
        for index, outline in enumerate(outlines):
            mine = np.flatnonzero((piece_owner == index) & (area > 0))
            if len(mine):
                biggest = pieces[mine[np.argmax(area[mine])]]
                spot = polylabel(biggest, tolerance=_SPOT_TOLERANCE_MM)
            else:
                spot = outline.centroid
            spots.append((float(spot.x), float(spot.y)))
        return tuple(spots)

    @property
    def usable(self) -> tuple[float, float, float, float] | None:
        """(x0, y0, x1, y1) of the area inside the margin, or None if there is none.

        Also None without a margin: the area is then the sheet itself, and its
        rectangle drawn again on the border made two identical entities.
        """
        if self.margin <= 0:
            return None
        x0, y0 = self.margin, self.margin
        x1, y1 = self.width - self.margin, self.height - self.margin
        return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def _points(array: object, what: str, where: str, least: int) -> np.ndarray:
    a = np.asarray(array, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or len(a) < least:
        raise InvalidInputError(
            f"{where}: {what} must be (n, 2) with n >= {least}, got shape {a.shape}"
        )
    if not np.isfinite(a).all():
        raise InvalidInputError(f"{where}: {what} holds NaN or infinite coordinates")
    return a


def _collect(
    layout: Layout, sheet_index: int, parts: Mapping[str, Part], where: str
) -> _Sheet:
    """Move every part on sheet ``sheet_index`` into sheet coordinates."""
    if not 0 <= sheet_index < layout.n_sheets:
        raise InvalidInputError(
            f"{where}: sheet_index = {sheet_index}; the layout has sheets 0 to "
            f"{layout.n_sheets - 1}"
        )
    outlines, circles, strokes, ids = [], [], [], []
    circle_owner, stroke_owner = [], []
    area = 0.0
    for placement in layout.on_sheet(sheet_index):
        part = parts.get(placement.part)
        if part is None:
            raise InvalidInputError(
                f"{where}: the layout places part {placement.part!r} on sheet "
                f"{sheet_index}, but parts holds no part of that id"
            )
        name = f"part {part.id!r}"
        outline = placement.apply(_points(part.outline, f"{name}: outline", where, 3))
        polygon = Polygon(outline)
        if polygon.exterior.is_ccw is False:
            outline = outline[::-1]  # a rotation keeps the turn; a bad input may not
        outlines.append(outline)
        area += abs(polygon.area)
        for hole in part.holes:
            x, y = placement.apply(np.array([[hole.x, hole.y]]))[0]
            circles.append((float(x), float(y), 0.5 * float(hole.diameter)))
            circle_owner.append(len(outlines) - 1)
        for i, stroke in enumerate(part.engraving):
            strokes.append(
                placement.apply(_points(stroke, f"{name}: engraving[{i}]", where, 2))
            )
            stroke_owner.append(len(outlines) - 1)
        centre = polygon.centroid
        x0, y0, x1, y1 = polygon.bounds
        text_height = min(_ID_HEIGHT_MM, _ID_SHARE * min(x1 - x0, y1 - y0))
        ids.append((part.id, float(centre.x), float(centre.y), text_height))
    spec = layout.sheet
    return _Sheet(
        index=sheet_index,
        width=float(spec.width),
        height=float(spec.height),
        margin=float(spec.margin),
        outlines=tuple(outlines),
        circles=tuple(circles),
        strokes=tuple(strokes),
        ids=tuple(ids),
        part_area=area,
        circle_owner=tuple(circle_owner),
        stroke_owner=tuple(stroke_owner),
    )


def _count(n_parts: int) -> str:
    return f"{n_parts} part" if n_parts == 1 else f"{n_parts} parts"


def _rectangle(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def write_sheet_dxf(
    path: str | os.PathLike[str],
    layout: Layout,
    sheet_index: int,
    parts: Mapping[str, Part],
) -> Path:
    """Write sheet ``sheet_index`` of ``layout`` as a DXF cut plan (R2010, mm).

    Parameters
    ----------
    path : str or os.PathLike
        The DXF to write; replaced atomically.
    layout : Layout
    sheet_index : int
        0-based.
    parts : mapping of str to Part
        At least every part the sheet holds, by id.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InvalidInputError
        If the sheet does not exist, a part is missing or its geometry is malformed.

    Notes
    -----
    ``$INSUNITS`` is 4 (mm); ``$EXTMIN`` / ``$EXTMAX`` hold the drawing's extents
    (the sheet, unless a part sticks out of it), ``$LIMMIN`` / ``$LIMMAX`` the sheet,
    and the file opens with the whole sheet in view. Outlines and label strokes are
    LWPOLYLINEs (closed and open), holes CIRCLEs, ids TEXT centred on each part's
    centroid. Each layer has its own colour, which every entity also carries as its
    own; SHEET and IDS are marked not to plot.
    """
    import ezdxf
    from ezdxf import units
    from ezdxf.enums import TextEntityAlignment

    sheet = _collect(layout, sheet_index, parts, "write_sheet_dxf")
    with _fixed_dxf_metadata():
        doc = ezdxf.new("R2010", setup=False)
    doc.units = units.MM
    doc.header["$MEASUREMENT"] = 1  # metric
    for name in LAYERS:
        layer = doc.layers.add(name, color=_ACI[name])
        if name in _NOT_CUT:
            layer.dxf.plot = 0
    msp = doc.modelspace()

    def attribs(layer: str) -> dict:
        # the layer's colour on every entity too, not BYLAYER only: importers that
        # map colours to operations and read only an entity's own colour saw one
        return {"layer": layer, "color": _ACI[layer]}

    def polyline(points: np.ndarray, *, close: bool, layer: str) -> None:
        # add_lwpolyline() appends the points one at a time, which took a third of
        # the writer's time on a full sheet; the same entity, given all at once as
        # (x, y, start width, end width, bulge) rows, the last three 0
        entity = msp.add_lwpolyline((), close=close, dxfattribs=attribs(layer))
        vertices = np.zeros((len(points), 5), dtype=np.float64)
        vertices[:, :2] = points
        entity.lwpoints.set(vertices)

    polyline(_rectangle(0.0, 0.0, sheet.width, sheet.height), close=True, layer="SHEET")
    if sheet.usable is not None:
        polyline(_rectangle(*sheet.usable), close=True, layer="SHEET")
    for outline in sheet.outlines:
        polyline(outline, close=True, layer="OUTLINE")
    for x, y, r in sheet.circles:
        msp.add_circle((x, y), r, dxfattribs=attribs("HOLES"))
    for stroke in sheet.strokes:
        polyline(stroke, close=False, layer="ENGRAVE")
    for text, x, y, height in sheet.ids:
        msp.add_text(text, height=height, dxfattribs=attribs("IDS")).set_placement(
            (x, y), align=TextEntityAlignment.MIDDLE_CENTER
        )

    _set_dxf_extents(doc, sheet)

    def save(temporary: Path) -> None:
        with _fixed_dxf_metadata():
            _classes_in_a_fixed_order(doc)
            doc.saveas(temporary)

    return write_atomically(path, save)


def _classes_in_a_fixed_order(doc) -> None:
    """The CLASSES section sorted, so that the same sheet is the same file every run.

    ezdxf adds a class for each entity type in use when it saves, in the order of a
    set of names, which changes with Python's hash seed from run to run (the LAYOUT
    and ACDBPLACEHOLDER classes changed places). Added here first, then sorted, they
    stay as they are when it saves; no reader depends on the order.
    """
    doc.classes.add_required_classes(doc.dxfversion)
    doc.classes.classes = dict(sorted(doc.classes.classes.items()))


def _set_dxf_extents(doc, sheet: _Sheet) -> None:
    """Extents, limits and the opening view of a cut plan: the sheet and what is on it.

    ezdxf leaves ``$EXTMIN`` / ``$EXTMAX`` at AutoCAD's "empty drawing" values
    (+1e20 / -1e20), ``$LIMMAX`` at an A3 page (420 x 297) and the active view at
    the origin; a viewer or CAM program that trusts the header (zoom to extents,
    thumbnails, "fit to stock") then finds no drawing, or one A3 page of it.
    """
    corners = [np.array([[0.0, 0.0], [sheet.width, sheet.height]])]
    corners += [o.reshape(-1, 2) for o in sheet.outlines]
    corners += [s.reshape(-1, 2) for s in sheet.strokes]
    if sheet.circles:
        c = np.array(sheet.circles, dtype=np.float64).reshape(-1, 3)
        corners += [c[:, :2] - c[:, 2:], c[:, :2] + c[:, 2:]]
    every = np.vstack(corners)
    (x0, y0), (x1, y1) = every.min(axis=0), every.max(axis=0)
    extmin, extmax = (float(x0), float(y0), 0.0), (float(x1), float(y1), 0.0)
    msp = doc.modelspace()
    msp.reset_extents(extmin, extmax)
    msp.reset_limits((0.0, 0.0), (sheet.width, sheet.height))
    # set in the header too: on saving ezdxf copies the modelspace's extents there
    # only when neither corner is (0, 0, 0), and a sheet's lower-left corner is
    doc.header["$EXTMIN"] = extmin
    doc.header["$EXTMAX"] = extmax
    # the opening view: the whole drawing, a little room round it, on a 16:10 screen
    # (the active VPORT ezdxf.new() made, changed in place: no handle moves)
    view = doc.viewports.get("*Active")[0]
    view.dxf.center = (0.5 * (x0 + x1), 0.5 * (y0 + y1))
    view.dxf.height = 1.04 * max(y1 - y0, (x1 - x0) / 1.6)


@contextlib.contextmanager
def _fixed_dxf_metadata():
    """Fixed DXF metadata (ezdxf's test mode) while a cut plan is made and saved.

    ezdxf stamps a file with the time and fresh GUIDs when it is made and saved
    ($TDCREATE, $TDUPDATE, $VERSIONGUID, $FINGERPRINTGUID): the same layout gave
    other bytes on every run, so a rerun looked like a change to anything that
    compares files.
    """
    import ezdxf

    before = ezdxf.options.write_fixed_meta_data_for_testing
    ezdxf.options.write_fixed_meta_data_for_testing = True
    try:
        yield
    finally:
        ezdxf.options.write_fixed_meta_data_for_testing = before


def _number(value: float) -> str:
    """A coordinate for the SVG: 0.1 um resolution, no trailing zeros, no '-0'."""
    text = f"{value:.4f}".rstrip("0").rstrip(".")
    return "0" if text in ("", "-0") else text


def _svg_points(points: np.ndarray, height: float) -> str:
    return " ".join(f"{_number(x)},{_number(height - y)}" for x, y in points)


def write_sheet_svg(
    path: str | os.PathLike[str],
    layout: Layout,
    sheet_index: int,
    parts: Mapping[str, Part],
) -> Path:
    """Write sheet ``sheet_index`` of ``layout`` as an SVG cut plan (mm).

    The document is ``width x height`` mm with a viewBox in mm, y flipped so that the
    sheet's lower-left corner is at the bottom left. There is one ``<g>`` per layer (id
    and Inkscape layer label = the layer name), drawn with strokes only, no fill; the
    ids are text in the IDS group.

    Parameters
    ----------
    path : str or os.PathLike
        The SVG to write; replaced atomically.
    layout, sheet_index, parts
        As for :func:`write_sheet_dxf`.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InvalidInputError
        As :func:`write_sheet_dxf`.
    """
    sheet = _collect(layout, sheet_index, parts, "write_sheet_svg")
    h = sheet.height
    ET.register_namespace("", _SVG_NAMESPACE)
    ET.register_namespace("inkscape", _INKSCAPE_NAMESPACE)
    root = ET.Element(
        f"{{{_SVG_NAMESPACE}}}svg",
        {
            "version": "1.1",
            "width": f"{_number(sheet.width)}mm",
            "height": f"{_number(h)}mm",
            "viewBox": f"0 0 {_number(sheet.width)} {_number(h)}",
        },
    )
    ET.SubElement(root, f"{{{_SVG_NAMESPACE}}}title").text = (
        f"fabkit cut plan: sheet {sheet.index + 1} of {layout.n_sheets}, "
        f"{_count(len(sheet.outlines))}"
    )

    def layer(name: str) -> ET.Element:
        return ET.SubElement(
            root,
            f"{{{_SVG_NAMESPACE}}}g",
            {
                "id": name,
                f"{{{_INKSCAPE_NAMESPACE}}}groupmode": "layer",
                f"{{{_INKSCAPE_NAMESPACE}}}label": name,
                "fill": "none",
                "stroke": _RGB[name],
                "stroke-width": _number(_SVG_LINE_MM),
                "stroke-linejoin": "round",
                "stroke-linecap": "round",
            },
        )

    def shape(group: ET.Element, tag: str, **attributes: str) -> None:
        ET.SubElement(group, f"{{{_SVG_NAMESPACE}}}{tag}", attributes)

    group = layer("SHEET")
    rectangles = [(0.0, 0.0, sheet.width, h)]
    if sheet.usable is not None:
        rectangles.append(sheet.usable)
    for x0, y0, x1, y1 in rectangles:
        shape(group, "polygon", points=_svg_points(_rectangle(x0, y0, x1, y1), h))
    group = layer("OUTLINE")
    for outline in sheet.outlines:
        shape(group, "polygon", points=_svg_points(outline, h))
    group = layer("HOLES")
    for x, y, r in sheet.circles:
        shape(group, "circle", cx=_number(x), cy=_number(h - y), r=_number(r))
    group = layer("ENGRAVE")
    for stroke in sheet.strokes:
        shape(group, "polyline", points=_svg_points(stroke, h))
    group = layer("IDS")
    for text, x, y, size in sheet.ids:
        label = ET.SubElement(
            group,
            f"{{{_SVG_NAMESPACE}}}text",
            {
                "x": _number(x),
                "y": _number(h - y),
                "font-size": _number(size),
                "font-family": "sans-serif",
                "text-anchor": "middle",
                "dominant-baseline": "central",
                "stroke-width": _number(_SVG_LINE_MM / 2),
            },
        )
        label.text = text  # ElementTree escapes &, < and >

    tree = ET.ElementTree(root)
    ET.indent(tree)
    return write_atomically(
        path, lambda p: tree.write(p, encoding="utf-8", xml_declaration=True)
    )


def _circle_polygons(circles: tuple[tuple[float, float, float], ...]) -> np.ndarray:
    """(n, _PNG_CIRCLE_SEGMENTS, 2) polygons of circles (x, y, r), for the preview."""
    angle = np.linspace(0.0, 2.0 * np.pi, _PNG_CIRCLE_SEGMENTS, endpoint=False)
    unit = np.column_stack([np.cos(angle), np.sin(angle)])
    c = np.array(circles, dtype=np.float64).reshape(-1, 3)
    return c[:, None, :2] + c[:, None, 2:] * unit


def render_sheet_png(
    path: str | os.PathLike[str],
    layout: Layout,
    sheet_index: int,
    parts: Mapping[str, Part],
    dpi: int = 150,
    groove_mm: float = 0.0,
) -> Path:
    """Write a PNG preview of sheet ``sheet_index`` of ``layout``.

    The sheet border and its margin (dashed), the part outlines filled lightly, the
    holes, the engraving strokes and the part ids (each where it hides no engraving),
    titled ``sheet N of M: k parts, utilisation X %``. Utilisation is the parts'
    outline area (holes not subtracted) over the usable area inside the margin.
    With ``groove_mm``, the strokes are drawn as wide as the tool engraves them, so
    that labels too small for their groove show as the blots they will be.

    Parameters
    ----------
    path : str or os.PathLike
        The PNG to write; replaced atomically.
    layout, sheet_index, parts
        As for :func:`write_sheet_dxf`.
    dpi : int
        Resolution; the picture is 10 inches wide.
    groove_mm : float
        Width of an engraved stroke, mm (the engraving tool, the end mill or the
        kerf); 0 draws thin lines.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InvalidInputError
        As :func:`write_sheet_dxf`, or if ``dpi`` is not a positive number.
    """
    where = "render_sheet_png"
    if not dpi or not np.isfinite(dpi) or dpi <= 0:
        raise InvalidInputError(f"{where}: dpi = {dpi!r}; expected a number > 0")
    sheet = _collect(layout, sheet_index, parts, where)

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection, PathCollection, PolyCollection
    from matplotlib.figure import Figure
    from matplotlib.font_manager import FontProperties
    from matplotlib.patches import Rectangle
    from matplotlib.textpath import TextPath
    from matplotlib.transforms import Affine2D

    width_in = 10.0
    plot_height_in = width_in * sheet.height / sheet.width
    fig = Figure(
        figsize=(width_in, plot_height_in + _TITLE_IN), dpi=dpi, facecolor="white"
    )
    FigureCanvasAgg(fig)
    ax = fig.add_axes(
        (0.02, 0.02, 0.96, 0.96 * plot_height_in / (plot_height_in + _TITLE_IN))
    )
    ax.set_aspect("equal")
    ax.set_axis_off()
    pad = 0.01 * max(sheet.width, sheet.height)
    ax.set_xlim(-pad, sheet.width + pad)
    ax.set_ylim(-pad, sheet.height + pad)

    ax.add_patch(
        Rectangle(
            (0, 0),
            sheet.width,
            sheet.height,
            fill=False,
            edgecolor=_RGB["SHEET"],
            lw=1.2,
        )
    )
    if sheet.usable is not None:
        x0, y0, x1, y1 = sheet.usable
        ax.add_patch(
            Rectangle(
                (x0, y0),
                x1 - x0,
                y1 - y0,
                fill=False,
                edgecolor=_RGB["SHEET"],
                lw=0.6,
                linestyle="--",
            )
        )
    ax.add_collection(
        PolyCollection(
            list(sheet.outlines),
            closed=True,
            facecolors="#fde3e0",
            edgecolors=_RGB["OUTLINE"],
            linewidths=0.8,
        )
    )
    ax.add_collection(
        PolyCollection(
            _circle_polygons(sheet.circles),
            closed=True,
            facecolors="white",
            edgecolors=_RGB["HOLES"],
            linewidths=0.7,
        )
    )
    # points per mm on the sheet: the axes are 96 % of the 10 in width, the sheet
    # and its pads across them
    points_per_mm = 0.96 * width_in * 72.0 / (sheet.width + 2 * pad)
    ax.add_collection(
        LineCollection(
            list(sheet.strokes),
            colors=_RGB["ENGRAVE"],
            linewidths=max(0.8, groove_mm * points_per_mm),
            capstyle="round",
            joinstyle="round",
            zorder=3,
        )
    )
    # the ids as glyph outlines in one collection: 500 text artists, each laid out
    # and rasterised on its own, took a fifth of the preview's time
    font = FontProperties(size=_PNG_ID_POINTS, weight="bold")
    ids = []
    for text, _, _, _ in sheet.ids:
        glyphs = TextPath((0.0, 0.0), text, prop=font)  # points
        # centred on the box of its control points (get_extents() solves the curves)
        middle = 0.5 * (glyphs.vertices.min(axis=0) + glyphs.vertices.max(axis=0))
        ids.append(glyphs.transformed(Affine2D().translate(*-middle)))
    ax.add_collection(
        PathCollection(
            ids,
            offsets=np.array(sheet.free_spots, dtype=np.float64).reshape(-1, 2),
            offset_transform=ax.transData,
            transform=Affine2D().scale(dpi / 72.0),  # points to pixels
            facecolors=_RGB["IDS"],
            edgecolors="none",
            zorder=4,
        ),
        autolim=False,
    )

    usable = layout.sheet.usable_area
    share = 100.0 * sheet.part_area / usable if usable > 0 else 0.0
    fig.suptitle(
        f"sheet {sheet.index + 1} of {layout.n_sheets}: "
        f"{_count(len(sheet.outlines))}, utilisation {share:.1f} %",
        y=1.0 - 0.1 / (plot_height_in + _TITLE_IN),
        va="top",
        fontsize=12,
    )
    return write_atomically(
        path,
        lambda p: fig.savefig(
            p,
            format="png",
            dpi=dpi,
            facecolor="white",
            pil_kwargs={"compress_level": _PNG_COMPRESS_LEVEL},
        ),
    )


def read_dxf_parts(path: str | os.PathLike[str]) -> dict[str, list]:
    """Read a cut plan written by :func:`write_sheet_dxf` back.

    Parameters
    ----------
    path : str or os.PathLike
        A DXF file.

    Returns
    -------
    dict
        ``outlines``: list of (n, 2) float64, the closed polylines of layer OUTLINE;
        ``circles``: list of (x, y, r), layer HOLES; ``strokes``: list of (m, 2)
        float64, the polylines of layer ENGRAVE; ``ids``: list of (text, x, y), layer
        IDS; ``sheet``: list of (n, 2) float64, layer SHEET. All mm, sheet
        coordinates, in file order.

    Raises
    ------
    InvalidInputError
        If the file cannot be read or is not a DXF file.
    """
    import ezdxf

    try:
        doc = ezdxf.readfile(os.fspath(path))
    except OSError as err:
        raise InvalidInputError(
            f"{os.fspath(path)}: cannot read the cut plan "
            f"({err.strerror or 'not a DXF file'}); "
            "give the sheet's .dxf that `fabkit parts` wrote"
        ) from err
    except ezdxf.DXFError as err:
        raise InvalidInputError(
            f"{os.fspath(path)}: not a readable DXF cut plan ({err}); give the sheet's "
            ".dxf that `fabkit parts` wrote"
        ) from err
    found: dict[str, list] = {
        "outlines": [],
        "circles": [],
        "strokes": [],
        "ids": [],
        "sheet": [],
    }
    polyline_key = {"OUTLINE": "outlines", "ENGRAVE": "strokes", "SHEET": "sheet"}
    for entity in doc.modelspace():
        kind, layer = entity.dxftype(), entity.dxf.layer.upper()
        if kind == "LWPOLYLINE" and layer in polyline_key:
            points = np.array(entity.get_points("xy"), dtype=np.float64).reshape(-1, 2)
            found[polyline_key[layer]].append(points)
        elif kind == "CIRCLE" and layer == "HOLES":
            centre = entity.dxf.center
            found["circles"].append(
                (float(centre.x), float(centre.y), float(entity.dxf.radius))
            )
        elif kind == "TEXT" and layer == "IDS":
            _, point, _ = entity.get_placement()
            found["ids"].append((entity.dxf.text, float(point.x), float(point.y)))
    return found
