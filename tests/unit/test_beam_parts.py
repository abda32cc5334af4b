"""A beam part's tie holes, and the error when a trimmed beam has no room for them."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabkit.errors import DesignError
from fabkit.fab.material import engrave_width, load_material
from fabkit.fab.parts import _beam_part, _widest_circle


@pytest.mark.parametrize(
    ("outline", "across"),
    [
        ([[0, 0], [40, 0], [40, 10], [0, 10]], 10.0),
        ([[0, 0], [100, 0], [100, 40], [0, 40]], 40.0),
        # sheared 60 mm along its 10 mm height: the slanted sides, 40 mm apart
        # along x, are 40 sin(atan(10 / 60)) apart
        ([[0, 0], [40, 0], [100, 10], [60, 10]], 40 * 10 / np.hypot(60, 10)),
    ],
)
def test_widest_circle(outline, across):
    assert _widest_circle(np.array(outline, float)) == pytest.approx(across, abs=0.1)


def _structure(corners):
    """One beam between joints 0 and 1 at x = 0 and 100, trimmed to ``corners``
    (v_ij^-, v_ij^+, v_ji^+, v_ji^-, in the z = 0 plane)."""
    c = np.array([[x, y, 0.0] for x, y in corners])
    return SimpleNamespace(
        edges=np.array([[0, 1]]),
        trimmed={0: c},
        centre=np.array([[0.0, 0, 0], [100.0, 0, 0]]),
    )


JIDS = {0: "J1", 1: "J2"}


def test_a_beam_with_room_gets_two_holes_inside_it():
    m = load_material("plywood-6mm")
    s = _structure([(10, -20), (10, 20), (90, 20), (90, -20)])
    part, _, _ = _beam_part(s, 0, JIDS, "B1", m)
    assert len(part.holes) == 2
    xs = sorted(h.x for h in part.holes)
    assert xs[1] - xs[0] >= m.tie_hole_diameter + 1.5


def test_a_long_sliver_with_room_for_one_hole_is_named_as_one():
    """A beam of fandisk at 400 cells: its trimmed ends lean so far that the part is a
    thin diamond 7.0 mm across at its widest, room for one tie hole, not two. It was
    refused as '31.7 mm long: no room for two tie holes', which a larger --min-length
    does not mend."""
    from fabkit.fab.parts import _widest_circle

    m = load_material("plywood-6mm")
    lo_i, hi_i, hi_j, lo_j = (
        (-29.66, -26.2),
        (37.24, 13.4),
        (67.08, 24.53),
        (0.36, -16.58),
    )
    s = _structure([lo_i, hi_i, hi_j, lo_j])
    across = _widest_circle(np.array([lo_i, lo_j, hi_j, hi_i]))
    assert m.tie_hole_diameter + 1.5 < across < 2 * m.tie_hole_diameter + 3
    with pytest.raises(DesignError) as err:
        _beam_part(s, 0, JIDS, "B1", m)
    text = str(err.value)
    assert (
        "is 31.7 mm long between its joint cylinders but at most 7.0 mm across" in text
    )
    assert f"room for one {m.tie_hole_diameter:g} mm tie hole with 0.75 mm of wood" in (
        text
    )
    assert "not for two" in text


def test_a_sliver_is_named_as_one_with_its_width():
    m = load_material("plywood-6mm")
    # ends leaning 30 degrees to the beam, the part 40 mm high but a few mm across
    lean = 40 / np.tan(np.radians(30))
    s = _structure([(10, -20), (10 + lean, 20), (18 + lean, 20), (18, -20)])
    with pytest.raises(DesignError) as err:
        _beam_part(s, 0, JIDS, "B1", m)
    text = str(err.value)
    assert text.startswith("B1 (J1-J2) is at most ")
    across = float(text.split("at most ")[1].split(" mm")[0])
    assert across == pytest.approx(8 * np.sin(np.radians(30)), abs=0.15)
    assert "a sliver: its trimmed ends lie at 30 and 30 degrees to the beam" in text
    assert f"too narrow for a {m.tie_hole_diameter:g} mm tie hole" in text


def test_a_short_wide_beam_is_named_by_its_length():
    m = load_material("plywood-6mm")
    s = _structure([(45, -20), (45, 20), (52, 20), (52, -20)])
    with pytest.raises(
        DesignError, match=r"is 7\.0 mm long between its joint cylinders"
    ):
        _beam_part(s, 0, JIDS, "B1", m)


def _groove_gap(part):
    """Least distance from a label stroke's centre line to the outline or a hole."""
    from shapely.geometry import LineString, Point, Polygon

    edges = [Polygon(part.outline).exterior] + [
        Point(h.x, h.y).buffer(h.diameter / 2, 64).exterior for h in part.holes
    ]
    return min(
        LineString(st).distance(e)
        for st in part.engraving
        if len(st) > 1
        for e in edges
    )


@pytest.mark.parametrize("material", ["plywood-6mm", "plywood-4mm", "plywood-3mm"])
def test_label_grooves_keep_the_clearance_with_their_edges(material):
    m = load_material(material)
    s = _structure([(10, -20), (10, 20), (90, 20), (90, -20)])
    part, _, _ = _beam_part(s, 0, JIDS, "B1", m)
    width = engrave_width(m)
    assert width > 0
    assert _groove_gap(part) >= m.label_clearance + width / 2 - 1e-6


def test_a_label_that_only_fits_by_its_centre_line_is_still_made():
    m = load_material("plywood-6mm")
    # engraved with the 3.175 mm cutting tool, not the profile's V-bit
    same = dataclasses.replace(m.router, engrave_tool_diameter_mm=0.0)
    m = dataclasses.replace(m, router=same)
    # 8 mm high: the groove's edge cannot keep 1.5 mm at 3 mm cap height, the
    # centre line can
    s = _structure([(10, -4), (10, 4), (90, 4), (90, -4)])
    part, _, _ = _beam_part(s, 0, JIDS, "B1", m)
    gap = _groove_gap(part)
    assert m.label_clearance - 1e-6 <= gap < m.label_clearance + engrave_width(m) / 2


def _hole_checks(part, beam, m):
    """Both holes inside the part with 0.75 mm of wood, a hole and 1.5 mm apart."""
    from shapely.geometry import Point, Polygon

    poly = Polygon(part.outline)
    r = m.tie_hole_diameter / 2
    for h in part.holes:
        assert poly.exterior.distance(Point(h.x, h.y)) >= r + 0.75 - 1e-6
        assert poly.contains(Point(h.x, h.y))
    a, b = part.holes
    assert np.hypot(a.x - b.x, a.y - b.y) >= 2 * r + 1.5 - 1e-6


def _box_beam(length):
    """A 40 mm high rectangular beam ``length`` long in plywood-6mm, holes checked."""
    m = load_material("plywood-6mm")
    s = _structure([(10, -20), (10, 20), (10 + length, 20), (10 + length, -20)])
    part, beam, _ = _beam_part(s, 0, JIDS, "B1", m)
    _hole_checks(part, beam, m)
    return part, beam


@pytest.mark.parametrize("length", [80.0, 31.0])
def test_tie_holes_sit_the_profiles_distance_from_the_ends_where_there_is_room(length):
    # plywood-6mm: 12 mm, 5.5 mm holes, so room from 2 * 12 + 7 mm
    part, beam = _box_beam(length)
    assert beam.hole_layout == "along"
    assert beam.hole_from_end == pytest.approx((12.0, 12.0), abs=1e-6)
    assert beam.length == pytest.approx(length)
    assert [h.y for h in part.holes] == pytest.approx([0.0, 0.0], abs=1e-9)


def test_a_beam_too_short_for_the_distance_keeps_its_holes_in_a_row_nearer_the_ends():
    # 25 mm: 12 mm in from each end would put the holes 1 mm apart; they go 7 mm
    # apart, 9 mm from each end, on the beam's axis (they used to stand one above
    # the other at the middle, 12.5 mm from both ends)
    part, beam = _box_beam(25.0)
    assert beam.hole_layout == "along"
    assert beam.hole_from_end == pytest.approx((9.0, 9.0), abs=1e-6)
    assert part.label == "J1 B1 J2"


def test_a_stub_gets_its_holes_one_above_the_other():
    # 12 mm long: holes in a row would overlap the wood they need
    part, beam = _box_beam(12.0)
    assert beam.hole_layout == "across"
    assert [h.x for h in part.holes] == pytest.approx([16.0, 16.0], abs=0.01)


@settings(max_examples=60, deadline=None)
@given(
    length=st.floats(14.0, 120.0),
    lean=st.tuples(st.floats(-30.0, 30.0), st.floats(-30.0, 30.0)),
    from_end=st.floats(4.0, 40.0),
)
def test_tie_holes_keep_their_wood_and_never_sit_farther_in_than_needed(
    length, lean, from_end
):
    m = dataclasses.replace(load_material("plywood-6mm"), tie_hole_from_end=from_end)
    dx = [20 * np.tan(np.radians(a)) for a in lean]
    s = _structure(
        [
            (10 - dx[0], -20),
            (10 + dx[0], 20),
            (10 + length + dx[1], 20),
            (10 + length - dx[1], -20),
        ]
    )
    try:
        part, beam, _ = _beam_part(s, 0, JIDS, "B1", m)
    except DesignError:
        return  # no room for two holes: the error names the part (tests above)
    _hole_checks(part, beam, m)
    if beam.hole_layout == "along" and length >= 2 * from_end + 7.0 + 20.0:
        # room to spare: only a slanted end moves a hole, and inwards
        assert min(beam.hole_from_end) >= from_end - 1e-6


def _beam_doc(name, length, layout, insets):
    return {
        "id": name,
        "length_mm": length,
        "tie_holes": {"layout": layout, "from_end_mm": list(insets)},
    }


def test_the_tie_hole_summary_counts_the_moved_beams_and_warns_past_half():
    from fabkit.pipeline import tie_hole_line, tie_hole_summary, tie_holes_warn

    beams = [
        _beam_doc("B1", 80.0, "along", (12.0, 12.6)),  # a slanted end: within 1 mm
        _beam_doc("B2", 25.0, "along", (9.0, 9.0)),
        _beam_doc("B3", 12.0, "across", (12.6, 12.6)),  # at the middle, one above
        _beam_doc("B4", 90.0, "along", (12.0, 12.0)),
    ]
    holes = tie_hole_summary(beams, 12.0)
    assert (holes["as_asked"], holes["across"]) == (2, 1)
    assert [b for b, _, _ in holes["moved"]] == ["B3", "B2"]  # shortest first
    line = tie_hole_line(holes)
    assert line.startswith("2 beams of 4 are too short for tie holes 12 mm from")
    assert "1 with the holes nearer the ends, 1 with them one above the other" in line
    assert "B3 12 mm long, B2 25 mm long;" in line
    assert not tie_holes_warn(holes)
    assert tie_hole_line(tie_hole_summary(beams[:1] + beams[3:], 12.0)) is None
    many = tie_hole_summary(beams[1:3], 12.0)
    assert tie_holes_warn(many)
    assert "a smaller tie_hole_from_end_mm" in tie_hole_line(many)


def _bare(part, sheet, size):
    return {"part": part, "sheet": sheet, "size_mm": size}


@pytest.mark.parametrize("bundled", [True, False])
def test_a_part_with_no_room_for_its_id_is_named_with_what_to_change(tmp_path, bundled):
    from fabkit.config import bundled_dir
    from fabkit.fab.parts import _label
    from fabkit.pipeline import unlabelled_line

    m = load_material("plywood-6mm")
    if not bundled:  # the user's own profile: edit it
        own = tmp_path / "mine.toml"
        own.write_text((bundled_dir("profiles") / "plywood-6mm.toml").read_text())
        m = load_material(str(own))
    strip = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 2.0], [0.0, 2.0]])  # 2 mm high
    assert _label("B62 J1 J2", "B62", strip, [], m) is None
    doc = {
        "material": {
            "label_min_cap_mm": 3.0,
            "label_clearance_mm": 1.5,
            "profile": str(m.path),
        },
        "unlabelled": [{**_bare("B62", 3, [40.0, 2.0]), "narrowest_mm": 2.0}],
    }
    text = unlabelled_line(doc)
    assert text.startswith(
        "B62 (40.0 x 2.0 mm, 2.0 mm across at its narrowest, sheet 3) has no room for "
        "even its id at 3 mm cap "
        "height, 1.5 mm clear of the edges and tie holes: it is cut without a label; "
        "write its id on it as it comes off the sheet (sheets/sheet-03.png"
    )
    assert "higher beams (--height), another --seed" in text
    if bundled:  # not the bundled file: a copy of it, given with --material
        assert f"in a copy of {m.path}" in text
        assert "--material FILE.toml" in text
    else:
        assert f"in {own} (parts.json: unlabelled)" in text
    assert unlabelled_line({**doc, "unlabelled": []}) is None
    many = {**doc, "unlabelled": [_bare(f"B{k}", 1 + k % 2, [9, 9]) for k in range(8)]}
    text = unlabelled_line(many)
    assert (
        "8 parts have no room for even their ids (B0 on sheet 1, B1 on sheet 2, "
        in text
    )
    assert "B5 on sheet 2, ...) at 3 mm" in text
    assert "B6" not in text


def test_a_wide_label_clearance_leaves_no_room_and_is_named(tmp_path):
    """A label that a wide label_clearance_mm crowds out names that key too."""
    from fabkit.config import bundled_dir
    from fabkit.fab.parts import _label
    from fabkit.pipeline import unlabelled_line

    text = (bundled_dir("profiles") / "plywood-6mm.toml").read_text()
    own = tmp_path / "wide.toml"
    own.write_text(
        text.replace("label_clearance_mm = 1.5", "label_clearance_mm = 20.0")
    )
    m = load_material(str(own))
    beam = np.array([[0.0, 0.0], [90.0, 0.0], [90.0, 38.0], [0.0, 38.0]])
    assert _label("J1 B1 J2", "B1", beam, [], m) is None
    doc = {
        "material": {"label_min_cap_mm": 3.0, "label_clearance_mm": 20.0},
        "unlabelled": [_bare("B1", 1, [90.0, 38.0])],
    }
    assert "20 mm clear of the edges" in unlabelled_line(doc)
    assert "label_clearance_mm in the material profile" in unlabelled_line(doc)


def test_a_wide_engraving_tool_nicks_an_edge_by_a_tenth_at_most():
    # where the groove's edge cannot keep the clearance, the label was placed by
    # its centre line whatever the tool: here an 8 mm tool's groove crossed the
    # edge by 1.0 mm (a 20 mm one's, on the sweep's parts, by 8.5 mm)
    from fabkit.fab.parts import LABEL_NICK_MM

    base = load_material("plywood-6mm")
    m = dataclasses.replace(
        base, router=dataclasses.replace(base.router, engrave_tool_diameter_mm=8.0)
    )
    width = engrave_width(m)
    assert width == 8.0
    s = _structure([(10, -6), (10, 6), (90, 6), (90, -6)])  # 12 mm high
    part, _, _ = _beam_part(s, 0, JIDS, "B1", m)
    assert part.engraving
    # the groove's edge is the centre line less half the tool
    assert _groove_gap(part) - width / 2 >= -LABEL_NICK_MM - 1e-6
    assert _groove_gap(part) < m.label_clearance + width / 2  # the fallback's case


def test_an_outline_that_lost_a_corner_is_off_the_design():
    # the check had measured the outline's corners to the trimmed beam only: an
    # outline on three of its four corners passed
    from fabkit.fab.parts import BeamInfo, part_checks

    m = load_material("plywood-6mm")
    s = _structure([(10, -20), (10, 20), (90, 20), (90, -20)])
    part, _, _ = _beam_part(s, 0, JIDS, "B1", m)
    info = {"B1": BeamInfo(edge=0, left=0, right=1, twisted=False)}
    assert part_checks([part], s, info, m.label_clearance)["off_design"] == []
    keep = np.linalg.norm(part.outline - part.outline[2], axis=1) > 1e-9
    lost = dataclasses.replace(part, outline=part.outline[keep])
    assert part_checks([lost], s, info, m.label_clearance)["off_design"] == ["B1"]


def _ink_length(strokes) -> float:
    return float(
        sum(np.linalg.norm(np.diff(st, axis=0), axis=1).sum() for st in strokes)
    )


def _layout_caps(part, m):
    """The cap heights of the one-line and the two-line label at 0°, each on its own
    (None where it does not fit), with the first groove width ``_label`` tries."""
    import functools

    from fabkit.fab.labels import label_room, place_label
    from fabkit.fab.parts import _apart, _place

    keep = [(h.x, h.y, 0.5 * h.diameter) for h in part.holes]
    one = place_label(
        part.label,
        part.outline,
        keep,
        m.label_cap_height,
        m.label_min_cap_height,
        m.label_clearance,
        line_width=engrave_width(m),
    )
    room = label_room(
        part.outline, keep, m.label_clearance, line_width=engrave_width(m)
    )
    two = _apart(part.label.split(), functools.partial(_place, m=m), room, 0.0)
    return (None if one is None else one[1]), (None if two is None else two[1])


def test_the_label_takes_the_layout_with_the_largest_letters():
    """On a 90 x 40 mm beam the one-line label fits only 6.4 mm high; on two lines
    (the beam id, then the joint ids) it fits 9.7 mm, and that one is made.

    The first layout that fitted used to win, so the one line was engraved.
    """
    m = dataclasses.replace(load_material("plywood-6mm"), label_cap_height=12.0)
    s = _structure([(0, -20), (8, 20), (92, 20), (98, -20)])
    part, _, _ = _beam_part(s, 0, JIDS, "B100", m)
    one, two = _layout_caps(part, m)
    assert one is not None
    assert two is not None
    assert two > one + 2.0
    assert part.label_cap_height == pytest.approx(two)
    # the two lines at two sizes at least as large: more ink than the text at the cap
    from fabkit.fab.labels import text_strokes

    ink = _ink_length(part.engraving)
    assert (
        ink
        >= _ink_length(text_strokes("B100", two))
        + _ink_length(text_strokes("J1  J2", two))
        - 1e-6
    )
    # measured on the engraving itself: two lines of capitals and digits, one above
    # the other, each as high as its cap; the lower one's height is the one recorded
    ys = np.sort(np.concatenate([st[:, 1] for st in part.engraving]))
    gap = int(np.argmax(np.diff(ys)))
    lines = ys[: gap + 1], ys[gap + 1 :]
    heights = [float(np.ptp(line)) for line in lines]
    assert np.diff(ys)[gap] > 1.0  # two lines apart
    assert min(heights) == pytest.approx(part.label_cap_height, abs=1e-6)
    assert min(heights) > one + 2.0


@settings(max_examples=40, deadline=None)
@given(
    length=st.floats(35.0, 160.0),
    height=st.floats(25.0, 50.0),
    lean=st.tuples(st.floats(-25.0, 25.0), st.floats(-25.0, 25.0)),
)
def test_no_single_layout_gives_larger_letters_than_the_label_made(
    length, height, lean
):
    from hypothesis import assume

    m = dataclasses.replace(load_material("plywood-6mm"), label_cap_height=14.0)
    half = height / 2
    shift = [height * np.tan(np.radians(a)) for a in lean]
    s = _structure(
        [
            (0, -half),
            (shift[0], half),
            (length + shift[1], half),
            (length, -half),
        ]
    )
    try:
        part, _, _ = _beam_part(s, 0, JIDS, "B12", m)
    except DesignError:
        assume(False)
    assert m.label_min_cap_height <= part.label_cap_height <= m.label_cap_height
    if part.label != "J1 B12 J2":
        return  # the id alone: neither full layout fits
    for cap in _layout_caps(part, m):
        assert cap is None or cap <= part.label_cap_height + 1e-9
