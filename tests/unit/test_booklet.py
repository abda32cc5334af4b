"""The booklet's pieces: viewpoint, job file checks, text wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from reportlab.pdfgen.canvas import Canvas

from fabkit.errors import InvalidInputError
from fabkit.export.booklet import (
    _STEP_RAD,
    _broadest,
    _outer_edge,
    _view_from,
    _wrap,
    load_job,
)

unit_vectors = st.tuples(*[st.floats(-1, 1)] * 3).filter(
    lambda v: 0.2 < math.hypot(*v) <= 1.0
)


@settings(max_examples=60, deadline=None)
@given(unit_vectors, st.floats(0, 2 * math.pi))
def test_view_is_a_right_handed_orthonormal_frame_above_the_horizon(up, azimuth):
    up = np.array(up) / np.linalg.norm(up)
    v = _view_from(up, azimuth)
    frame = np.array([v.right, v.up, v.towards_eye])
    assert np.allclose(frame @ frame.T, np.eye(3), atol=1e-12)
    assert np.allclose(np.cross(v.right, v.up), v.towards_eye, atol=1e-12)
    assert abs(v.right @ up) < 1e-12  # verticals stay vertical on paper
    assert math.degrees(math.asin(v.towards_eye @ up)) == pytest.approx(25.0)


def test_view_shows_the_broad_side_of_a_long_thin_structure():
    # a wall 1000 mm long (x), 60 mm deep (y), 300 mm high (z)
    corners = np.array(
        [[x, y, z] for x in (0, 1000) for y in (0, 60) for z in (0, 300)], float
    )
    up = np.array([0.0, 0.0, 1.0])
    view = _view_from(up, _broadest([corners], up) * _STEP_RAD)
    assert abs(view.right[0]) > 0.95  # looking at the wall, not along it
    best = shapely.MultiPoint(view.project(corners)).convex_hull.area
    for a in np.linspace(0, 2 * math.pi, 720, endpoint=False):
        other = _view_from(np.array([0.0, 0.0, 1.0]), a)
        area = shapely.MultiPoint(other.project(corners)).convex_hull.area
        assert area <= best * 1.01


def test_outer_edge_is_the_top_edge_of_the_part():
    outline = np.array([[0.0, -20.0], [100.0, -20.0], [90.0, 20.0], [10.0, 20.0]])
    assert _outer_edge(outline) == (2, 3)
    assert _outer_edge(outline[::-1].copy()) == (0, 1)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.text("ABJ0123456789", min_size=1, max_size=9), max_size=60))
def test_wrapped_lines_fit_and_keep_every_word_in_order(ids):
    c = Canvas("/dev/null")
    lines = _wrap(c, " ".join(ids), "Helvetica", 7.5, 120.0)
    assert " ".join(lines).split() == ids
    for line in lines:
        assert c.stringWidth(line, "Helvetica", 7.5) <= 120.0 or len(line.split()) == 1


def minimal_parts():
    outline = [[0.0, -20.0], [80.0, -20.0], [80.0, 20.0], [0.0, 20.0]]
    return {
        "format": "fabkit-parts",
        "version": 1,
        "material": {"name": "m", "sheet_mm": [600, 400], "thickness_mm": 6},
        "up": [0, 0, 1],
        "parts": [
            {
                "id": "B1",
                "kind": "beam",
                "label": "J1 B1 J2",
                "outline_mm": outline,
                "holes_mm": [],
                "engraving_mm": [],
                "to_3d": np.eye(4).tolist(),
                "sheet": 1,
                "placement": {"angle_deg": 0, "x_mm": 10, "y_mm": 30},
            }
        ],
        "beams": [{"id": "B1", "joints": ["J1", "J2"], "twisted": False}],
        "joints": [
            {"id": "J1", "centre_mm": [0, 0, 0], "disk": None},
            {"id": "J2", "centre_mm": [80, 0, 0], "disk": None},
        ],
        "steps": [{"step": 1, "beam": "B1", "from": "J1", "to": "J2"}],
        "sheets": [{"number": 1, "parts": ["B1"], "utilisation": 0.1}],
        "summary": {},
    }


def test_a_minimal_job_loads():
    job = load_job(minimal_parts(), {"source": {"file": "x.obj"}})
    assert job.model == "x.obj"
    assert job.steps[0].new_joints == ("J1", "J2")
    assert job.parts["B1"].size[0] == 80.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.update(format="other"), "not a fabkit parts file"),
        (lambda d: d.pop("steps"), "field 'steps' is missing"),
        (lambda d: d["steps"][0].update(beam="B9"), "step 1 names B9"),
        (lambda d: d["steps"][0].update(to="J7"), "step 1 names J7"),
        (lambda d: d["steps"][0].update(step=3), "not numbered 1, 2, 3"),
        (lambda d: d["parts"][0].update(to_3d=[1, 2]), "malformed"),
        (lambda d: d["parts"][0].pop("placement"), "field 'placement' is missing"),
    ],
)
def test_a_broken_job_file_is_named(change, message):
    doc = minimal_parts()
    change(doc)
    with pytest.raises(InvalidInputError, match=message) as info:
        load_job(doc, {}, "DIR/parts.json")
    assert str(info.value).startswith("DIR/parts.json")


@settings(max_examples=40, deadline=None)
@given(
    dims=st.tuples(st.floats(10, 2000), st.floats(10, 2000), st.floats(10, 2000)),
    turn=st.floats(0, 360),
    up=st.sampled_from(["+Z", "+Y", "-X"]),
)
def test_the_finished_size_is_the_boxs_whatever_its_turn(dims, turn, up):
    # a box turned about the up axis keeps its width, depth and height; measured
    # along the drawing's view a 1236 x 335 mm box printed as 1259 x 582 mm
    from fabkit.export.booklet import footprint_size

    w, d, h = dims
    corners = np.array(
        [[x, y, z] for x in (0, w) for y in (0, d) for z in (0, h)], float
    )
    a = np.radians(turn)
    spin = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    # the box stands on +Z; then the whole thing is turned so that +Z goes to ``up``
    to_up = {
        "+Z": np.eye(3),
        "+Y": np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float),
        "-X": np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float),
    }[up]
    points = corners @ spin.T @ to_up.T
    axis = to_up @ np.array([0, 0, 1.0])
    size = footprint_size(points, axis)
    assert size == pytest.approx((max(w, d), min(w, d), h), rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("turn_deg", [0.0, 25.0, 70.0, 95.0, 160.0])
@pytest.mark.parametrize(
    ("long", "holes"),
    [
        (60.0, []),
        # a short beam whose tie holes take the middle: the id goes between them
        # or beside them, never under a hole's circle
        (36.0, [(13.0, 4.5, 3.0), (23.0, 4.5, 3.0)]),
        (30.0, [(15.0, 4.5, 2.5)]),
    ],
)
def test_a_map_id_runs_along_its_part_and_fits_inside_clear_of_holes(
    turn_deg, long, holes
):
    # written level, "B252" stuck out of a thin slanted beam (24 % of its box)
    import io

    from fabkit.export.booklet import SANS_BOLD, _id_placement, register_fonts

    register_fonts()
    c = Canvas(io.BytesIO())
    a = math.radians(turn_deg)
    u, v = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    # a trapezoid `long` pt long, 9 pt high: a beam on a sheet map
    corners = [(0, 0), (long, 0), (long - 4, 9), (4, 9)]
    outline = np.array([100 + x * u + y * v for x, y in corners])
    circles = [(*(100 + x * u + y * v), r) for x, y, r in holes]
    text = "B252" if not holes else "B7"
    cx, cy, angle, size = _id_placement(c, text, outline, circles)
    assert -90 < angle <= 90  # never upside down
    assert abs((angle - turn_deg + 90) % 180 - 90) < 1e-6  # along the long side
    assert size >= (5.0 if not holes else 3.0)
    w = c.stringWidth(text, SANS_BOLD, size)  # the face the map draws it in
    r = math.radians(angle)
    du, dv = np.array([math.cos(r), math.sin(r)]), np.array([-math.sin(r), math.cos(r)])
    box = shapely.Polygon(
        [
            (cx, cy) + p * w / 2 * du + q * size / 2 * dv
            for p, q in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
    )
    assert shapely.Polygon(outline).contains(box)
    for x, y, radius in circles:
        assert box.distance(shapely.Point(x, y)) >= radius


def test_text_beyond_latin_1_and_too_wide_is_fitted():
    # a model named in Cyrillic and Chinese printed as black boxes, and a long name
    # ran off the cover and into every footer's page number
    import io

    from fabkit.export import booklet

    c = Canvas(io.BytesIO())
    name = "Кролик_兔子_workshop_model_with_a_rather_long_descriptive_name.obj"
    # a base font (no TrueType copy loaded): what is beyond cp1252 becomes "?"
    text = booklet._fitted_text(c, name, "Helvetica", 10, 200)
    assert "?" in text
    assert text.endswith("...")
    assert c.stringWidth(text, "Helvetica", 10) <= 200
    text.encode("cp1252")  # all of it shows in the base font
    short = booklet._fitted_text(c, "spot.obj", "Helvetica", 10, 200)
    assert short == "spot.obj"  # what fits is left alone


def test_the_booklet_face_shows_cyrillic_and_marks_what_it_has_no_glyph_for():
    import io

    from fabkit.export import booklet

    # matplotlib, a dependency, ships DejaVu Sans: the booklet never lacks it
    assert booklet.register_fonts()
    c = Canvas(io.BytesIO())
    text = booklet._fitted_text(c, "Кролик_兔子.obj", booklet.SANS, 10, 200)
    # DejaVu Sans has Cyrillic but no CJK: a "?" each, not an empty box
    assert text == "Кролик_??.obj"


@settings(max_examples=40, deadline=None)
@given(
    st.floats(-1e-9, 1e-9),
    st.floats(20.0, 80.0),
    st.booleans(),
)
def test_map_ids_of_upright_parts_all_read_upwards_and_disks_level(wobble, long, flip):
    # an upright beam's id read upwards or downwards by the rounding of its side's
    # angle (-90 or +90), so ids on one sheet map faced both ways; disks' ids stood
    # at whatever angle their polygon's box came out
    import io

    from fabkit.export.booklet import _id_placement, register_fonts

    register_fonts()
    c = Canvas(io.BytesIO())
    beam = np.array([[0, 0], [10, wobble], [10 + wobble, long], [0, long]], float)
    if flip:
        beam = beam[::-1].copy()
    *_, angle, _ = _id_placement(c, "B12", beam + 100.0)
    assert angle == pytest.approx(90.0, abs=1e-3)
    disk = np.array(
        [
            (100 + 20 * math.cos(t), 100 + 20 * math.sin(t))
            for t in np.arange(0, 6.28, 0.3)
        ]
    )
    *_, angle, size = _id_placement(c, "J7", disk + wobble)
    assert angle == 0.0
    assert size == 7.0


def test_a_new_beam_behind_a_built_one_is_drawn_behind_it_and_dashed_over_it():
    # painted over everything, a new beam on the far side of the structure looked as
    # if it went in front of the built beams that hide it
    import io

    from fabkit.export.booklet import _NEW_EDGE, _NEW_FILL, _rgb, _Structure

    def slab(offset):  # part x -> model x, part y -> model z, at model y = offset
        return [[1, 0, 0, 0], [0, 0, -1, offset], [0, 1, 0, 0], [0, 0, 0, 1]]

    doc = minimal_parts()
    second = dict(doc["parts"][0], id="B2", label="J3 B2 J4", to_3d=slab(30.0))
    doc["parts"][0]["to_3d"] = slab(0.0)
    doc["parts"].append(second)
    doc["beams"].append({"id": "B2", "joints": ["J3", "J4"], "twisted": False})
    doc["joints"] += [
        {"id": "J3", "centre_mm": [0, 30, 0], "disk": None},
        {"id": "J4", "centre_mm": [80, 30, 0], "disk": None},
    ]
    doc["steps"].append({"step": 2, "beam": "B2", "from": "J3", "to": "J4"})
    doc["sheets"][0]["parts"].append("B2")
    structure = _Structure(load_job(doc, {}))
    polygons = structure.job.beam_polygons
    view = structure.fixed.view
    if view.depth(polygons["B2"]) > view.depth(polygons["B1"]):
        # seen from the other side: the other beam is the far one; swap them round
        doc["parts"][0]["to_3d"], doc["parts"][1]["to_3d"] = slab(30.0), slab(0.0)
        structure = _Structure(load_job(doc, {}))
        polygons = structure.job.beam_polygons
    view, flat = structure.fixed.view, structure.fixed.flat
    assert view.depth(polygons["B2"]) < view.depth(polygons["B1"])  # B2 is behind
    overlap = shapely.Polygon(flat["B1"]).intersection(shapely.Polygon(flat["B2"]))
    assert overlap.area > 0.3 * shapely.Polygon(flat["B2"]).area

    drawn = []
    canvas = Canvas(io.BytesIO())
    canvas.addLiteral = drawn.append
    structure.draw(canvas, (0, 0, 300, 300), 2)  # step 2 puts on B2
    ops = drawn[0].splitlines()
    new_fill = next(k for k, op in enumerate(ops) if f"{_rgb(_NEW_FILL)} rg" in op)
    built_fill = next(
        k
        for k, op in enumerate(ops)
        if op.endswith(" h B") and f"{_rgb(_NEW_FILL)} rg" not in op
    )
    assert new_fill < built_fill  # the nearer built beam covers the new one
    dashed = [k for k, op in enumerate(ops) if op.startswith("[2 ")]
    assert dashed
    assert min(dashed) > built_fill  # and its outline shows over it
    assert _rgb(_NEW_EDGE) in ops[min(dashed)]


def _star(disk_at_j1: bool):
    """Three beams from J1 (to J2, J3, J4), put on in that order; J1's disk or none."""
    doc = minimal_parts()
    beam = doc["parts"][0]
    doc["parts"] = [
        {**beam, "id": f"B{k}", "label": f"J1 B{k} J{k + 1}"} for k in (1, 2, 3)
    ]
    doc["beams"] = [
        {"id": f"B{k}", "joints": ["J1", f"J{k + 1}"], "twisted": False}
        for k in (1, 2, 3)
    ]
    doc["joints"] = [
        {"id": f"J{k}", "centre_mm": [0, 0, 0], "disk": None} for k in (1, 2, 3, 4)
    ]
    doc["steps"] = [
        {"step": k, "beam": f"B{k}", "from": "J1", "to": f"J{k + 1}"} for k in (1, 2, 3)
    ]
    doc["sheets"] = [{"number": 1, "parts": ["B1", "B2", "B3"], "utilisation": 0.1}]
    if disk_at_j1:
        disk = {**beam, "id": "D1", "kind": "disk", "label": "J1"}
        disk["to_3d"] = np.eye(4).tolist()
        disk["to_3d"][2][3] = -10.0  # 10 mm below the joint; +z points at the beams
        doc["parts"].append(disk)
        doc["joints"][0]["disk"] = "D1"
        doc["sheets"][0]["parts"].append("D1")
    return load_job(doc, {"source": {"file": "x.obj"}})


def test_a_joint_without_a_disk_is_tied_once_when_its_last_beam_comes():
    from fabkit.export.booklet import _step_note, step_caption

    job = _star(disk_at_j1=False)
    # J2-J4 have one beam each: nothing to tie there; J1's three wait for B3
    assert job.ties == {1: 0, 2: 0, 3: 1}
    first, _, last = job.steps
    assert step_caption(job, first).endswith("- no cable ties yet")
    assert step_caption(job, last).endswith("- 1 cable tie")
    assert "J1: no disk; its beams are tied together at step 3." in _step_note(
        job, first
    )
    assert (
        "J1: no disk; one cable tie through the tie holes of B1, B2 and B3 at J1."
        in (_step_note(job, last))
    )


def test_a_disk_takes_one_tie_from_each_beam_and_its_face_is_named():
    from fabkit.export.booklet import _step_note, step_caption

    job = _star(disk_at_j1=True)
    assert job.ties == {1: 1, 2: 1, 3: 1}
    assert step_caption(job, job.steps[0]).endswith("- 1 cable tie")
    # the disk lies below the joint, its engraved +z face up, towards the beams
    assert '"J1" (D1); engraving towards the beams.' in _step_note(job, job.steps[0])
    assert "no disk" not in _step_note(job, job.steps[2])


def _drawn(structure, placed, highlight=True):
    """The PDF operators of one step drawing, one per line."""
    import io

    drawn = []
    canvas = Canvas(io.BytesIO())
    canvas.addLiteral = drawn.append
    structure.draw(canvas, (0, 0, 300, 300), placed, highlight)
    return drawn[0].splitlines()


@pytest.mark.parametrize("disk", [True, False])
def test_a_disk_is_drawn_from_the_step_that_puts_it_on(disk):
    """The step that reaches a joint with a disk draws the disk as new, the later
    steps as put on (blue), the cover too; a job without disks draws none."""
    from fabkit.export.booklet import _DISK_FILL, _NEW_FILL, _rgb, _Structure

    job = _star(disk_at_j1=disk)
    structure = _Structure(job)
    new, blue = f"{_rgb(_NEW_FILL)} rg", f"{_rgb(_DISK_FILL)} rg"

    def count(ops, what):
        return sum(what in op for op in ops)

    first, second = _drawn(structure, 1), _drawn(structure, 2)
    cover = _drawn(structure, 3, highlight=False)
    dashed = [op for op in first if op.startswith("[2 ")]
    assert count(first, new) == len(dashed) == (2 if disk else 1)
    assert count(first, blue) == 0
    assert count(second, new) == 1
    assert count(second, blue) == count(cover, blue) == (1 if disk else 0)
    assert count(cover, new) == 0
    if disk:  # the disk's own outline, where it is: 10 mm below the beams
        flat = structure.fixed.flat
        assert set(flat) == {"B1", "B2", "B3", "D1"}
        assert flat["D1"][:, 1].max() < flat["B1"][:, 1].max() - 5


def test_a_beam_edge_on_in_the_fixed_view_is_drawn_from_a_turned_one():
    """Four beams face +-y (the broad side, so the fixed view looks along y); a fifth
    faces x and would be a bare line: its step is seen from the nearest azimuth
    that shows it at least half face-on, and says so."""
    import io

    from fabkit.export.booklet import EDGE_ON, FACE_ON, _Structure, _view_from

    def along_x(y):  # part x -> model x, part y -> model z, at model y
        return [[1, 0, 0, 0], [0, 0, -1, y], [0, 1, 0, 0], [0, 0, 0, 1]]

    def along_y(x):  # part x -> model y, part y -> model z, at model x
        return [[0, 0, 1, x], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]

    doc = minimal_parts()
    beam = doc["parts"][0]
    frames = [along_x(0), along_x(0), along_x(0), along_x(0), along_y(200)]
    shifts = [0, 100, 200, 300, 0]
    doc["parts"] = []
    for k, (to_3d, dx) in enumerate(zip(frames, shifts, strict=True), 1):
        t = np.array(to_3d, float)
        t[0, 3] += dx
        doc["parts"].append({**beam, "id": f"B{k}", "label": f"J{k} B{k} J{k + 1}"})
        doc["parts"][-1]["to_3d"] = t.tolist()
    doc["beams"] = [
        {"id": f"B{k}", "joints": [f"J{k}", f"J{k + 1}"], "twisted": False}
        for k in range(1, 6)
    ]
    doc["joints"] = [
        {"id": f"J{k}", "centre_mm": [0, 0, 0], "disk": None} for k in range(1, 7)
    ]
    doc["steps"] = [
        {"step": k, "beam": f"B{k}", "from": f"J{k}", "to": f"J{k + 1}"}
        for k in range(1, 6)
    ]
    doc["sheets"][0]["parts"] = [f"B{k}" for k in range(1, 6)]
    structure = _Structure(load_job(doc, {}))
    up = np.array([0.0, 0.0, 1.0])

    # the beams' planes by construction: B1-B4 in x-z (normal y), B5 in y-z (normal x)
    normals = {f"B{k}": np.array([0.0, 1.0, 0.0]) for k in (1, 2, 3, 4)}
    normals["B5"] = np.array([1.0, 0.0, 0.0])

    def facing(beam, azimuth):
        eye = _view_from(up, 2 * np.pi * azimuth / 24).towards_eye
        return abs(float(normals[beam] @ eye))

    assert facing("B5", structure.azimuth) < EDGE_ON
    assert all(
        structure.azimuth_for(f"B{k}") == structure.azimuth for k in (1, 2, 3, 4)
    )
    turned = structure.azimuth_for("B5")
    assert facing("B5", turned) >= FACE_ON
    # the nearest such azimuth: none closer to the fixed one, either way, will do
    gap = abs(structure.turn_deg("B5")) // 15
    for t in range(1, gap):
        for k in (structure.azimuth + t, structure.azimuth - t):
            assert facing("B5", k % 24) < FACE_ON
    drawn = []
    canvas = Canvas(io.BytesIO())
    canvas.drawString = lambda x, y, text: drawn.append(text)
    canvas.setFont = lambda *args: None  # the booklet registers its face; not here
    structure.draw(canvas, (0, 0, 300, 300), 5)
    assert drawn == [
        f"seen {abs(structure.turn_deg('B5'))}\u00b0 round to the "
        + ("right" if structure.turn_deg("B5") > 0 else "left")
    ]
    drawn.clear()
    structure.draw(canvas, (0, 0, 300, 300), 4)
    assert drawn == []
