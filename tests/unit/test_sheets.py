"""Tests of fabkit.export.sheets: DXF, SVG and PNG cut plans of one sheet."""

import os
import pickle
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon, box

from fabkit.errors import InvalidInputError
from fabkit.export import sheets
from fabkit.export.sheets import (
    LAYERS,
    read_dxf_parts,
    render_sheet_png,
    write_sheet_dxf,
    write_sheet_svg,
)
from fabkit.fab.labels import place_label
from fabkit.fab.layout import Layout, Placement, SheetSpec
from fabkit.fab.part import Hole, Part
from fabkit.files import write_atomically

SHEET = SheetSpec(width=600.0, height=400.0, margin=10.0)
SVG = "{http://www.w3.org/2000/svg}"


def trapezoid(part_id, length, width, slant, hole_d):
    outline = np.array(
        [[0.0, 0.0], [length, 0.0], [length - slant, width], [slant, width]]
    )
    holes = (
        Hole(slant + hole_d, width / 2, hole_d),
        Hole(length - slant - hole_d, width / 2, hole_d),
    )
    placed = place_label(
        part_id,
        outline,
        [(h.x, h.y, h.diameter / 2) for h in holes],
        cap_height=8.0,
        min_cap_height=3.0,
        clearance=1.5,
    )
    assert placed is not None
    return Part(
        id=part_id,
        kind="beam",
        outline=outline,
        holes=holes,
        engraving=tuple(placed[0]),
        label=part_id,
    )


@pytest.fixture(scope="module")
def parts():
    made = [
        trapezoid("B1", 200.0, 30.0, 10.0, 6.0),
        trapezoid("B2", 150.0, 25.0, 8.0, 5.0),
        trapezoid("B3", 120.0, 40.0, 15.0, 8.0),
        trapezoid("B4", 90.0, 20.0, 5.0, 4.0),
        trapezoid("B5", 60.0, 22.0, 6.0, 4.0),  # on sheet 1
    ]
    return {p.id: p for p in made}


@pytest.fixture(scope="module")
def layout():
    placements = (
        Placement("B1", 0, 0.0, 20.0, 20.0),
        Placement("B2", 0, 90.0, 300.0, 30.0),  # x from 275 to 300, y 30 to 180
        Placement("B3", 0, 180.0, 500.0, 300.0),  # x 380 to 500, y 260 to 300
        Placement("B4", 0, 0.0, 20.0, 200.0),
        Placement("B5", 1, 0.0, 20.0, 20.0),
    )
    return Layout(
        sheet=SHEET, spacing=5.0, placements=placements, n_sheets=2, method="hand"
    )


@pytest.fixture(scope="module")
def dxf(parts, layout, tmp_path_factory):
    path = tmp_path_factory.mktemp("sheets") / "sheet-1.dxf"
    assert write_sheet_dxf(path, layout, 0, parts) == path
    return path


def on_sheet(layout, parts, index=0):
    return [(p, parts[p.part]) for p in layout.on_sheet(index)]


def same_ring(a, b, tol=1e-6):
    """The same closed polygon, maybe starting at another vertex."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    return any(np.abs(np.roll(a, k, axis=0) - b).max() <= tol for k in range(len(a)))


def test_dxf_outlines_are_the_placed_part_outlines(dxf, parts, layout):
    read = read_dxf_parts(dxf)
    expected = [pl.apply(part.outline) for pl, part in on_sheet(layout, parts)]
    assert len(read["outlines"]) == len(expected) == 4
    for got, want in zip(read["outlines"], expected, strict=True):
        assert same_ring(got, want)
        assert Polygon(got).exterior.is_ccw
        assert Polygon(got).area == pytest.approx(Polygon(want).area, abs=1e-6)


def test_dxf_circles_strokes_and_ids(dxf, parts, layout):
    read = read_dxf_parts(dxf)
    placed = on_sheet(layout, parts)
    want = [
        (*pl.apply(np.array([[h.x, h.y]]))[0], h.diameter / 2)
        for pl, part in placed
        for h in part.holes
    ]
    assert np.allclose(read["circles"], want, atol=1e-6)
    strokes = [pl.apply(s) for pl, part in placed for s in part.engraving]
    assert len(read["strokes"]) == len(strokes)
    for got, s in zip(read["strokes"], strokes, strict=True):
        assert np.allclose(got, s, atol=1e-6)
    assert [t for t, _, _ in read["ids"]] == ["B1", "B2", "B3", "B4"]
    for (_, x, y), (pl, part) in zip(read["ids"], placed, strict=True):
        centroid = Polygon(pl.apply(part.outline)).centroid
        assert (x, y) == pytest.approx((centroid.x, centroid.y), abs=1e-6)


def test_dxf_geometry_stays_on_the_sheet_and_in_its_parts(dxf):
    read = read_dxf_parts(dxf)
    usable = box(SHEET.margin, SHEET.margin, 590.0, 390.0)
    polygons = [Polygon(o) for o in read["outlines"]]
    for polygon in polygons:
        assert polygon.within(usable)
    for a in range(len(polygons)):
        for b in range(a + 1, len(polygons)):
            assert not polygons[a].intersects(polygons[b])
    for x, y, r in read["circles"]:
        assert any(Point(x, y).buffer(r).within(p) for p in polygons)
    for stroke in read["strokes"]:
        assert any(Polygon(p).contains(Point(stroke[0])) for p in polygons)
    assert [len(r) for r in read["sheet"]] == [4, 4]
    assert np.allclose(read["sheet"][0].min(axis=0), (0, 0))
    assert np.allclose(read["sheet"][0].max(axis=0), (600, 400))
    assert np.allclose(read["sheet"][1].min(axis=0), (10, 10))


def test_dxf_header_layers_and_entity_types(dxf):
    import ezdxf

    doc = ezdxf.readfile(dxf)
    assert doc.header["$INSUNITS"] == 4
    colours = {name: doc.layers.get(name).color for name in LAYERS}
    assert len(set(colours.values())) == len(LAYERS)
    kinds = {(e.dxftype(), e.dxf.layer) for e in doc.modelspace()}
    assert kinds == {
        ("LWPOLYLINE", "SHEET"),
        ("LWPOLYLINE", "OUTLINE"),
        ("CIRCLE", "HOLES"),
        ("LWPOLYLINE", "ENGRAVE"),
        ("TEXT", "IDS"),
    }
    closed = {
        e.dxf.layer: e.closed
        for e in doc.modelspace().query("LWPOLYLINE")
        if e.dxf.layer in ("OUTLINE", "ENGRAVE")
    }
    assert closed == {"OUTLINE": True, "ENGRAVE": False}
    assert not doc.layers.get("IDS").dxf.plot
    # every entity carries its layer's colour itself (256 is BYLAYER), for importers
    # that map an entity's own colour to an operation
    assert all(e.dxf.color == colours[e.dxf.layer] for e in doc.modelspace())


def test_svg_has_the_layers_and_the_geometry(parts, layout, tmp_path):
    path = write_sheet_svg(tmp_path / "sheet-1.svg", layout, 0, parts)
    root = ET.parse(path).getroot()
    assert root.tag == f"{SVG}svg"
    assert (root.get("width"), root.get("height")) == ("600mm", "400mm")
    assert root.get("viewBox") == "0 0 600 400"
    groups = {g.get("id"): g for g in root.iter(f"{SVG}g")}
    assert list(groups) == list(LAYERS)
    for name in ("SHEET", "OUTLINE", "HOLES", "ENGRAVE"):
        assert groups[name].get("fill") == "none"
    outlines = groups["OUTLINE"].findall(f"{SVG}polygon")
    assert len(outlines) == 4
    # y flipped: sheet y = 400 - svg y
    first = np.array(
        [[float(v) for v in p.split(",")] for p in outlines[0].get("points").split()]
    )
    first[:, 1] = 400.0 - first[:, 1]
    assert same_ring(first, layout.placements[0].apply(parts["B1"].outline), 1e-4)
    assert len(groups["HOLES"].findall(f"{SVG}circle")) == 8
    n_strokes = sum(len(p.engraving) for _, p in on_sheet(layout, parts))
    assert len(groups["ENGRAVE"].findall(f"{SVG}polyline")) == n_strokes
    assert [t.text for t in groups["IDS"].findall(f"{SVG}text")] == [
        "B1",
        "B2",
        "B3",
        "B4",
    ]


def test_svg_escapes_text(tmp_path):
    outline = np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 20.0], [0.0, 20.0]])
    part = Part(id="A<&>", kind="beam", outline=outline)
    layout = Layout(
        sheet=SHEET,
        spacing=5.0,
        placements=(Placement("A<&>", 0, 0.0, 100.0, 100.0),),
        n_sheets=1,
        method="hand",
    )
    path = write_sheet_svg(tmp_path / "odd.svg", layout, 0, {part.id: part})
    assert "A&lt;&amp;&gt;" in path.read_text(encoding="utf-8")
    assert ET.parse(path).getroot().find(f".//{SVG}text").text == "A<&>"


def test_png_preview(parts, layout, tmp_path):
    path = render_sheet_png(tmp_path / "sheet-2.png", layout, 1, parts, dpi=40)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    render_sheet_png(tmp_path / "sheet-1.png", layout, 0, parts, dpi=40)
    # the preview writes each id inside its part, away from the engraved label
    sheet = sheets._collect(layout, 0, parts, "test")
    for index, (x, y) in enumerate(sheet.free_spots):
        assert Polygon(sheet.outlines[index]).contains(Point(x, y))
        for stroke, owner in zip(sheet.strokes, sheet.stroke_owner, strict=True):
            if owner == index:
                assert LineString(stroke).distance(Point(x, y)) > 1.0


def test_png_preview_draws_the_engraving_as_wide_as_its_groove(parts, layout, tmp_path):
    """With groove_mm the label strokes are drawn as wide as the tool cuts them: the
    engraving's blue covers about the groove's area on the sheet."""
    from PIL import Image

    def engraved_mm2(groove):
        path = tmp_path / f"g{groove}.png"
        render_sheet_png(path, layout, 0, parts, dpi=100, groove_mm=groove)
        rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
        blue = (rgb[..., 2] > 180) & (rgb[..., 0] < 80) & (rgb[..., 1] < 80)
        mm_per_pixel = (SHEET.width * 1.02) / (0.96 * 10.0 * 100)  # axes, padded
        return blue.sum() * mm_per_pixel**2

    sheet = sheets._collect(layout, 0, parts, "test")
    ink = sum(LineString(st).length for st in sheet.strokes)
    thin, wide = engraved_mm2(0.0), engraved_mm2(2.0)
    assert thin < 1.0 * ink  # 0.8 pt lines, 0.7 mm on this sheet
    # a 2 mm groove along every stroke, less where strokes cross, plus round caps
    assert 0.5 * 2.0 * ink < wide < 1.5 * 2.0 * ink


def test_writes_replace_the_file_atomically(parts, layout, tmp_path):
    path = tmp_path / "sheet.dxf"
    path.write_text("old")
    write_sheet_dxf(path, layout, 1, parts)
    assert len(read_dxf_parts(path)["outlines"]) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["sheet.dxf"]
    with pytest.raises(InvalidInputError, match="'B4'"):
        write_sheet_svg(path, layout, 0, {k: v for k, v in parts.items() if k != "B4"})

    # a write that dies half way leaves the old file alone and no temporary behind
    def crash(temporary):
        temporary.write_text("0\nSECTION\n")
        raise RuntimeError("disk on fire")

    before = path.read_bytes()
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_atomically(path, crash)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["sheet.dxf"]


def test_bad_sheet_index_and_unreadable_dxf(parts, layout, tmp_path):
    with pytest.raises(InvalidInputError, match="sheet_index = 2"):
        write_sheet_dxf(tmp_path / "x.dxf", layout, 2, parts)
    (tmp_path / "bad.dxf").write_text("not a dxf")
    with pytest.raises(InvalidInputError, match=r"bad\.dxf"):
        read_dxf_parts(tmp_path / "bad.dxf")


def test_the_same_sheet_gives_the_same_dxf_bytes(parts, layout, tmp_path):
    # ezdxf stamped each file with fresh GUIDs and the time: a rerun of the same
    # nest looked changed to anything that compares the files
    first, second = tmp_path / "a.dxf", tmp_path / "b.dxf"
    write_sheet_dxf(first, layout, 0, parts)
    write_sheet_dxf(second, layout, 0, parts)
    assert first.read_bytes() == second.read_bytes()
    assert len(read_dxf_parts(first)["outlines"]) > 0


def test_the_same_sheet_gives_the_same_dxf_bytes_in_every_run(parts, layout, tmp_path):
    # ezdxf lists the classes of the entity types in use in the order of a set:
    # with another hash seed (another run) LAYOUT and ACDBPLACEHOLDER changed places
    given = tmp_path / "sheet.pickle"
    given.write_bytes(pickle.dumps((layout, parts)))
    script = (
        "import pickle, sys\n"
        "from fabkit.export.sheets import write_sheet_dxf\n"
        "layout, parts = pickle.loads(open(sys.argv[1], 'rb').read())\n"
        "write_sheet_dxf(sys.argv[2], layout, 0, parts)\n"
    )
    made = []
    for seed in map(str, range(1, 9)):
        out = tmp_path / f"seed-{seed}.dxf"
        env = {**os.environ, "PYTHONHASHSEED": seed}
        subprocess.run(
            [sys.executable, "-c", script, str(given), str(out)], check=True, env=env
        )
        made.append(out.read_bytes())
    assert all(m == made[0] for m in made[1:])


def test_dxf_header_extents_limits_and_view_are_the_sheet(dxf):
    # ezdxf left $EXTMIN / $EXTMAX at +1e20 / -1e20 (an empty drawing), $LIMMAX at
    # an A3 page (420 x 297) and the opening view at the origin, 1000 high: a
    # program that zooms to the header's extents found no drawing
    import ezdxf
    from ezdxf import bbox

    doc = ezdxf.readfile(dxf)
    content = bbox.extents(doc.modelspace())

    def xy(point):
        return tuple(point)[:2]

    assert np.allclose(xy(doc.header["$EXTMIN"]), xy(content.extmin), atol=1e-6)
    assert np.allclose(xy(doc.header["$EXTMAX"]), xy(content.extmax), atol=1e-6)
    assert np.allclose(xy(doc.header["$EXTMAX"]), (SHEET.width, SHEET.height))
    assert np.allclose(xy(doc.header["$LIMMIN"]), (0.0, 0.0))
    assert np.allclose(xy(doc.header["$LIMMAX"]), (SHEET.width, SHEET.height))
    view = doc.viewports.get("*Active")[0]
    assert np.allclose(xy(view.dxf.center), (SHEET.width / 2, SHEET.height / 2))
    assert view.dxf.height >= SHEET.height


def test_a_sheet_without_margin_has_its_border_once(parts, tmp_path):
    # margin_mm = 0 (allowed) drew the usable area as a second rectangle exactly on
    # the border: a duplicate entity in the DXF and the SVG
    layout = Layout(
        sheet=SheetSpec(width=600.0, height=400.0, margin=0.0),
        spacing=5.0,
        placements=(Placement("B1", 0, 0.0, 20.0, 20.0),),
        n_sheets=1,
        method="hand",
    )
    dxf = write_sheet_dxf(tmp_path / "m0.dxf", layout, 0, parts)
    assert len(read_dxf_parts(dxf)["sheet"]) == 1
    svg = write_sheet_svg(tmp_path / "m0.svg", layout, 0, parts)
    group = ET.parse(svg).getroot().find(f"{SVG}g[@id='SHEET']")
    assert len(group.findall(f"{SVG}polygon")) == 1
    render_sheet_png(tmp_path / "m0.png", layout, 0, parts, dpi=20)
