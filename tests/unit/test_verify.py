"""Cut verification: swept region, freed pieces, comparison with the design.

The motions are built by hand (as the interpreter would give them), so these tests
depend on nothing but the shared :mod:`fabkit.gcode.program` records.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import shapely
from hypothesis import assume, example, given
from hypothesis import strategies as st
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from fabkit.errors import InvalidInputError
from fabkit.gcode.program import ARC, LINEAR, RAPID, Motion
from fabkit.gcode.verify import arc_points, compare, freed_pieces, swept_region

TOOL_MM = 6.35
R = TOOL_MM / 2
THROUGH_Z = -6.0  # the sheet's underside, machine Z
CUT_Z = -6.5  # final pass depth
SAFE_Z = 5.0
TOL = 0.01  # arc_tolerance_mm used throughout
SHEET = (0.0, 0.0, 300.0, 200.0)


class _Program:
    """Records motions the way the interpreter reports them (machine mm)."""

    def __init__(self, *, laser: bool = False, spindle: int = 3, power: float = 12000):
        self.motions: list[Motion] = []
        self.at = (0.0, 0.0, SAFE_Z)
        self.laser, self.spindle, self.power = laser, spindle, power

    def _add(self, kind: str, end, **extra) -> None:
        end = tuple(float(v) for v in end)
        self.motions.append(
            Motion(
                line=len(self.motions) + 1,
                kind=kind,
                start=self.at,
                end=end,
                feed_mm_min=math.inf if kind == RAPID else 1200.0,
                spindle=extra.pop("spindle", self.spindle),
                power=extra.pop("power", self.power),
                laser=self.laser,
                **extra,
            )
        )
        self.at = end

    def rapid(self, x=None, y=None, z=None) -> None:
        self._add(RAPID, self._target(x, y, z))

    def line(self, x=None, y=None, z=None, **extra) -> None:
        self._add(LINEAR, self._target(x, y, z), **extra)

    def arc(self, x, y, z, cx, cy, *, clockwise: bool, turns: int = 0, **extra) -> None:
        self._add(
            ARC,
            (x, y, z),
            centre=(float(cx), float(cy), float(z)),
            clockwise=clockwise,
            turns=turns,
            **extra,
        )

    def _target(self, x, y, z):
        x0, y0, z0 = self.at
        return (x0 if x is None else x, y0 if y is None else y, z0 if z is None else z)

    def sweep(self, diameter: float = TOOL_MM, **kwargs):
        kwargs.setdefault("arc_tolerance_mm", TOL)
        return swept_region(self.motions, diameter, THROUGH_Z, **kwargs)


def _offset_path(vertices: np.ndarray, r: float) -> list[tuple]:
    """The outward offset of a convex counter-clockwise polygon, as CAM emits it.

    Returns ``("line", end)`` and ``("arc", end, centre)`` steps (counter-clockwise
    arcs of radius r around each vertex), starting and ending at the offset start of
    edge 0: ``vertices[0] + r * normal[0]``.
    """
    n = len(vertices)
    d = np.roll(vertices, -1, axis=0) - vertices
    normal = np.column_stack([d[:, 1], -d[:, 0]]) / np.hypot(*d.T)[:, None]
    steps = []
    for i in range(n):
        j = (i + 1) % n
        steps.append(("line", vertices[j] + r * normal[i]))
        turn = math.atan2(
            normal[i, 0] * normal[j, 1] - normal[i, 1] * normal[j, 0],
            float(normal[i] @ normal[j]),
        )
        if turn > 1e-6:  # a tiny corner is a line: a zero-length G3 is a full circle
            steps.append(("arc", vertices[j] + r * normal[j], vertices[j]))
        else:
            steps.append(("line", vertices[j] + r * normal[j]))
    return steps


def _cut_contour(prog: _Program, steps, z: float, start) -> None:
    prog.rapid(z=SAFE_Z)
    prog.rapid(*start)
    prog.line(z=z)
    _follow(prog, steps, z)


def _follow(prog: _Program, steps, z: float) -> None:
    for step in steps:
        if step[0] == "line":
            prog.line(*step[1], z)
        else:
            prog.arc(*step[1], z, *step[2], clockwise=False)


def _square(x0: float, y0: float, w: float, h: float) -> np.ndarray:
    return np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]], float)


def _rounded_rectangle(x0, y0, w, h, radius, error_mm=1e-5) -> np.ndarray:
    """Counter-clockwise, vertices on the corner arcs within ``error_mm``."""
    n = math.ceil(0.5 * math.pi / (2 * math.acos(1 - error_mm / radius)))
    centres = [
        (x0 + w - radius, y0 + radius, -0.5 * math.pi),
        (x0 + w - radius, y0 + h - radius, 0.0),
        (x0 + radius, y0 + h - radius, 0.5 * math.pi),
        (x0 + radius, y0 + radius, math.pi),
    ]
    points = []
    for cx, cy, a0 in centres:
        a = a0 + np.linspace(0, 0.5 * math.pi, n + 1)
        points += list(
            zip(cx + radius * np.cos(a), cy + radius * np.sin(a), strict=True)
        )
    return np.array(points)


# --------------------------------------------------------------------------------------
# router outlines


def test_outward_offset_frees_the_designed_square():
    square = _square(20, 30, 50, 30)
    steps = _offset_path(square, R)
    prog = _Program()
    _cut_contour(prog, steps, CUT_Z, square[0] + (0, -R))
    pieces = freed_pieces(prog.sweep(), SHEET)
    assert len(pieces) == 1
    report = compare(pieces, {"B-001": (square, [])})
    check = report.part("B-001")
    assert check.freed
    assert check.outline_mm <= TOL
    assert report.worst_mm == check.outline_mm
    assert report.worst_part_id == "B-001"
    assert report.within(TOL)
    assert abs(pieces[0].area - 50 * 30) < TOL * 160  # perimeter x tolerance


def test_tool_on_the_outline_deviates_by_the_tool_radius():
    # A designed outline with corners rounder than the tool: the piece is the
    # outline inset by r everywhere, so the Hausdorff distance is r.
    corner = 5.0
    outline = _rounded_rectangle(20, 30, 60, 40, corner)
    prog = _Program()
    prog.rapid(20 + corner, 30)
    prog.line(z=CUT_Z)
    x0, y0, x1, y1 = 20, 30, 80, 70
    prog.line(x1 - corner, y0, CUT_Z)
    prog.arc(x1, y0 + corner, CUT_Z, x1 - corner, y0 + corner, clockwise=False)
    prog.line(x1, y1 - corner, CUT_Z)
    prog.arc(x1 - corner, y1, CUT_Z, x1 - corner, y1 - corner, clockwise=False)
    prog.line(x0 + corner, y1, CUT_Z)
    prog.arc(x0, y1 - corner, CUT_Z, x0 + corner, y1 - corner, clockwise=False)
    prog.line(x0, y0 + corner, CUT_Z)
    prog.arc(x0 + corner, y0, CUT_Z, x0 + corner, y0 + corner, clockwise=False)
    report = compare(freed_pieces(prog.sweep(), SHEET), {"B-002": (outline, [])})
    assert report.part("B-002").outline_mm == pytest.approx(R, abs=TOL)
    assert not report.within(R / 2)


def test_tool_on_a_sharp_outline_deviates_by_r_sqrt2_at_the_corners():
    # The same mistake on a sharp square: the piece is the square inset by r with
    # sharp corners, and a designed corner is r * sqrt(2) from the inset corner.
    square = _square(20, 30, 50, 30)
    prog = _Program()
    prog.rapid(*square[0])
    prog.line(z=CUT_Z)
    for x, y in [*square[1:], square[0]]:
        prog.line(x, y, CUT_Z)
    report = compare(freed_pieces(prog.sweep(), SHEET), {"B-003": (square, [])})
    assert report.part("B-003").outline_mm == pytest.approx(R * math.sqrt(2), abs=TOL)


def test_round_hole_cut_by_a_g2_circle_compensated_inward():
    square = _square(20, 30, 60, 60)
    hole = (50.0, 60.0, 20.0)  # x, y, diameter
    prog = _Program()
    tool_centre_radius = hole[2] / 2 - R
    start = (hole[0] + tool_centre_radius, hole[1])
    prog.rapid(*start)
    prog.line(z=CUT_Z)
    prog.arc(*start, CUT_Z, hole[0], hole[1], clockwise=True)  # full circle
    _cut_contour(prog, _offset_path(square, R), CUT_Z, square[0] + (0, -R))
    pieces = freed_pieces(prog.sweep(), SHEET)
    assert len(pieces) == 2  # the part and the slug
    report = compare(pieces, {"B-004": (square, [hole])})
    check = report.part("B-004")
    assert check.outline_mm <= TOL
    assert len(check.holes_mm) == 1
    assert check.holes_mm[0] <= TOL
    assert check.holes_not_cut == ()
    assert len(report.slugs) == 1
    assert report.extra_pieces == ()
    assert report.within(TOL)


def test_helical_hole_counts_only_below_the_through_level():
    square = _square(20, 30, 60, 60)
    hole = (50.0, 60.0, 20.0)
    start = (hole[0] + hole[2] / 2 - R, hole[1])
    outline = _offset_path(square, R)

    def program(helix: bool, final_circle: bool) -> _Program:
        prog = _Program()
        if helix:
            prog.rapid(*start)
            prog.line(z=0.0)
            # two turns (start == end in the plane is one turn, turns=1 one more)
            prog.arc(*start, CUT_Z, hole[0], hole[1], clockwise=True, turns=1)
        if final_circle:
            prog.arc(*start, CUT_Z, hole[0], hole[1], clockwise=True)
        _cut_contour(prog, outline, CUT_Z, square[0] + (0, -R))
        return prog

    design = {"B-005": (square, [hole])}
    # The helix is below -6 only for the last 0.5 / 6.5 of its two turns (55 deg):
    # a crescent slot through the sheet, no slug; the hole matches that slot and is
    # off by most of its radius.
    report = compare(freed_pieces(program(True, False).sweep(), SHEET), design)
    assert report.slugs == ()
    assert report.part("B-005").holes_mm[0] > 5.0
    assert not report.within(1.0)
    # with a full circle at the bottom the slug comes out
    report = compare(freed_pieces(program(True, True).sweep(), SHEET), design)
    assert report.part("B-005").holes_mm[0] <= TOL
    assert len(report.slugs) == 1
    # and without any hole motion the hole is flagged
    report = compare(freed_pieces(program(False, False).sweep(), SHEET), design)
    assert report.part("B-005").holes_not_cut == (0,)
    assert report.problems == ("B-005: hole 0 not cut",)


def test_cut_stopping_short():
    square = _square(20, 30, 50, 30)
    steps = _offset_path(square, R)
    design = {"B-006": (square, [])}
    edge_start = square[0] + (0, -R)  # the path starts and ends here, on edge 0

    def program(short_mm: float) -> _Program:
        prog = _Program()
        _cut_contour(prog, steps, CUT_Z, edge_start + np.array([short_mm, 0.0]))
        return prog

    # The swept cut ends 1 mm short of closing: a 1 mm bridge holds the part.
    report = compare(freed_pieces(program(1.0 + TOOL_MM).sweep(), SHEET), design)
    assert report.not_freed == ("B-006",)
    assert report.part("B-006").worst_mm is None
    assert report.worst_mm is None
    assert report.problems == ("B-006: not freed",)
    # The tool centre stopping 1 mm short frees it: the end disks overlap, leaving a
    # cusp of r - sqrt(r^2 - 0.5^2) on the part's edge.
    report = compare(freed_pieces(program(1.0).sweep(), SHEET), design)
    cusp = R - math.sqrt(R**2 - 0.25)
    assert report.part("B-006").outline_mm == pytest.approx(cusp, abs=TOL)


def test_depth_passes_cut_through_only_on_the_last():
    square = _square(20, 30, 50, 30)
    steps = _offset_path(square, R)
    start = square[0] + (0, -R)
    design = {"B-007": (square, [])}

    def passes(*depths: float) -> _Program:
        prog = _Program()
        for z in depths:
            _cut_contour(prog, steps, z, start)
        return prog

    shallow = passes(-2.0, -4.0, -5.9)
    assert shallow.sweep().is_empty
    assert compare(freed_pieces(shallow.sweep(), SHEET), design).not_freed == ("B-007",)
    through = passes(-2.0, -4.0, CUT_Z)
    region = through.sweep()
    one_pass = passes(CUT_Z).sweep()
    assert region.symmetric_difference(one_pass).area < 1e-6
    report = compare(freed_pieces(region, SHEET), design)
    assert report.part("B-007").outline_mm <= TOL


def test_ramped_passes_need_the_ramp_cleaned_up():
    # Each pass ramps down along edge 0 from the previous depth. The last ramp goes
    # from -4 to -6.5 over 50 mm and so is through only for its last 10 mm; the part
    # comes free only if edge 0 is cut again at full depth.
    square = _square(20, 30, 50, 30)
    steps = _offset_path(square, R)
    start = square[0] + (0, -R)
    design = {"B-008": (square, [])}

    def program(cleanup: bool) -> _Program:
        prog = _Program()
        prog.rapid(*start)
        prog.line(z=0.0)
        for z in (-2.0, -4.0, CUT_Z):
            prog.line(*steps[0][1], z)  # ramp along edge 0
            _follow(prog, steps[1:], z)
        if cleanup:
            _follow(prog, steps[:1], CUT_Z)
        return prog

    assert compare(freed_pieces(program(False).sweep(), SHEET), design).not_freed
    report = compare(freed_pieces(program(True).sweep(), SHEET), design)
    assert report.part("B-008").outline_mm <= TOL


def test_spindle_off_and_rapids_never_cut():
    square = _square(20, 30, 50, 30)
    prog = _Program()
    prog.rapid(*square[0])
    prog.rapid(z=CUT_Z)  # a rapid at depth is a crash, not a cut
    prog.rapid(*square[2], CUT_Z)
    prog.line(*square[0], CUT_Z, spindle=0)
    assert prog.sweep().is_empty


def test_plunge_below_the_through_level_drills_a_disk():
    prog = _Program()
    prog.rapid(40.0, 40.0)
    prog.line(z=CUT_Z)
    prog.line(z=SAFE_Z)
    region = prog.sweep()
    assert math.pi * (R - TOL) ** 2 < region.area < math.pi * R**2
    assert region.centroid.distance(shapely.Point(40, 40)) < 1e-6


@pytest.mark.parametrize(("clockwise", "through"), [(True, "all"), (False, "ends")])
def test_arc_in_the_xz_plane_sweeps_its_projection(clockwise, through):
    # G18 (plane Z, X; linear Y): a half circle of radius 5 from x=0 to x=10 at
    # z=-7. Clockwise it dips to z=-12, all below -6; counter-clockwise it rises
    # to z=-2 and is through only within 0.101 mm of its ends.
    prog = _Program()
    prog.rapid(0.0, 0.0)
    prog.line(z=-7.0)
    prog.motions.append(
        Motion(
            line=9,
            kind=ARC,
            start=(0.0, 0.0, -7.0),
            end=(10.0, 0.0, -7.0),
            feed_mm_min=600.0,
            spindle=3,
            centre=(5.0, 0.0, -7.0),
            clockwise=clockwise,
            plane=(2, 0, 1),
        )
    )
    region = prog.sweep()
    line = shapely.LineString([(0, 0), (10, 0)]).buffer(R)
    if through == "all":
        assert region.symmetric_difference(line).area < 0.05
    else:
        end = 5 - 5 * math.sin(math.acos(0.2))
        assert region.geom_type == "MultiPolygon"
        assert region.area == pytest.approx(
            2 * (math.pi * R**2 + 2 * R * end), rel=5e-3
        )


# --------------------------------------------------------------------------------------
# laser


def _laser_square_path(prog: _Program, square: np.ndarray, kerf: float, z=0.0):
    steps = _offset_path(square, kerf / 2)
    start = square[0] + (0, -kerf / 2)
    prog.rapid(*start, z)
    _follow(prog, steps, z)


def test_laser_g0_between_cuts_does_not_cut_and_kerf_is_compensated():
    kerf = 0.2
    a, b = _square(20, 30, 40, 40), _square(100, 30, 40, 40)
    prog = _Program(laser=True, spindle=4, power=800)
    _laser_square_path(prog, b, kerf)
    # Right across part A with the laser still on (M4 S800): G0 never fires it.
    prog.rapid(10.0, 50.0, 0.0)
    prog.rapid(70.0, 52.0, 0.0)
    # A G1 at S0 does not burn either.
    prog.line(10.0, 48.0, 0.0, power=0.0)
    _laser_square_path(prog, a, kerf)
    region = prog.sweep(kerf)  # Z = 0 is far above THROUGH_Z: ignored for a laser
    pieces = freed_pieces(region, SHEET)
    report = compare(pieces, {"A": (a, []), "B": (b, [])})
    assert len(pieces) == 2
    assert report.extra_pieces == ()
    assert [c.part_id for c in report.parts] == ["A", "B"]
    assert report.within(TOL)
    assert report.part("A").outline_mm <= TOL


def test_laser_stopping_1mm_short_leaves_a_bridge():
    kerf = 0.2
    square = _square(20, 30, 40, 40)
    prog = _Program(laser=True)
    steps = _offset_path(square, kerf / 2)
    prog.rapid(*(square[0] + (1.0, -kerf / 2)), 0.0)
    _follow(prog, steps, 0.0)
    report = compare(freed_pieces(prog.sweep(kerf), SHEET), {"L": (square, [])})
    assert report.not_freed == ("L",)


def test_laser_argument_overrides_the_motion_flag():
    square = _square(20, 30, 40, 40)
    router = _Program(laser=False)
    _laser_square_path(router, square, 0.2, z=0.0)
    assert router.sweep(0.2).is_empty  # a router at Z = 0 cuts nothing through
    assert router.sweep(0.2, laser=True).area > 0
    laser = _Program(laser=True)
    _laser_square_path(laser, square, 0.2, z=0.0)
    assert laser.sweep(0.2, laser=False).is_empty


# --------------------------------------------------------------------------------------
# pieces and the report


def test_freed_pieces_excludes_the_skeleton_and_keeps_slugs():
    cut = shapely.union_all(
        [
            shapely.box(10, 10, 50, 50).exterior.buffer(1.0),
            shapely.Point(30, 30).buffer(8).exterior.buffer(1.0),
        ]
    )
    stock = shapely.box(*SHEET)
    for given_stock in (stock, SHEET):
        pieces = freed_pieces(cut, given_stock)
        assert len(pieces) == 2
        assert sum(len(p.interiors) for p in pieces) == 1  # the part holds the slug
    assert freed_pieces(Polygon(), SHEET) == []
    # a cut along the whole border frees everything inside it; no skeleton
    border = stock.exterior.buffer(2.0)
    assert len(freed_pieces(border, SHEET)) == 1


def test_merged_parts_and_extra_pieces_are_flagged():
    a, b = _square(10, 10, 20, 20), _square(30, 10, 20, 20)
    # one cut around both parts (no cut between them), and a stray cut elsewhere
    cut = shapely.union_all(
        [
            shapely.box(10, 10, 50, 30).exterior.buffer(0.1),
            shapely.box(100, 100, 110, 110).exterior.buffer(0.1),
        ]
    )
    report = compare(freed_pieces(cut, SHEET), {"A": (a, []), "B": (b, [])})
    assert report.part("A").shares_piece_with == ("B",)
    assert report.part("B").shares_piece_with == ("A",)
    assert report.part("A").outline_mm == pytest.approx(20.0, abs=0.2)
    assert len(report.extra_pieces) == 1
    assert "piece" in report.problems[-1]
    assert not report.within(1.0)


def test_compare_rejects_malformed_designs():
    with pytest.raises(InvalidInputError, match="outline"):
        compare([], {"X": ([(0, 0), (1, 1)], [])})
    with pytest.raises(InvalidInputError, match="diameter"):
        compare([], {"X": (_square(0, 0, 5, 5), [(1.0, 1.0, -2.0)])})
    with pytest.raises(InvalidInputError, match="tool_diameter_mm"):
        swept_region([], 0.0, THROUGH_Z)
    with pytest.raises(InvalidInputError, match="stock"):
        freed_pieces(Polygon(), "sheet")


# --------------------------------------------------------------------------------------
# properties and speed


@given(
    points=st.lists(
        st.tuples(st.floats(0, 120), st.floats(0, 80)), min_size=3, max_size=12
    ),
    diameter=st.floats(0.1, 25.0),
    tolerance=st.sampled_from([0.002, 0.01, 0.05]),
)
# a thin triangle whose closed contour GEOS once buffered without its hole
@example(
    points=[(0.0, 24.021484375), (50.0, 53.773790063014225), (16.5, 40.0)],
    diameter=9.78125,
    tolerance=TOL,
)
# a triangle the cut matches to 1e-9 mm, whose overlap with it GEOS's floating
# overlay gave as a few points (area 0), so the part was "not freed"
@example(
    points=[
        (1.5, 39.78725756525335),
        (69.2422261871647, 76.20408036769264),
        (76.20408036769264, 1e-13),
    ],
    diameter=10.85163358386836,
    tolerance=0.01,
)
def test_offset_convex_polygon_frees_the_polygon(points, diameter, tolerance):
    hull = shapely.MultiPoint(points).convex_hull
    assume(isinstance(hull, Polygon) and hull.area > 20.0)
    hull = orient(hull.simplify(1e-3), 1.0)
    vertices = np.asarray(hull.exterior.coords)[:-1] + 40.0  # keep off the border
    steps = _offset_path(vertices, diameter / 2)
    prog = _Program()
    _cut_contour(prog, steps, CUT_Z, steps[-1][1])  # the offset start of edge 0
    region = prog.sweep(diameter, arc_tolerance_mm=tolerance)
    pieces = freed_pieces(region, (0, 0, 260, 200))
    report = compare(pieces, {"P": (vertices, [])})
    assert report.part("P").outline_mm <= tolerance + 1e-6
    assert report.extra_pieces == ()


def test_acute_corner_is_not_gouged_by_a_big_tool():
    # A 3.4 degree corner magnifies any over-cut near it by 1 / sin(3.4 deg) = 17;
    # buffering edge and corner arc as one line over-cut it 0.012 mm here.
    vertices = np.array(
        [[33.2115, 36.8028], [33.5184, 80.3901], [31.0577, 77.9188]], float
    )
    steps = _offset_path(vertices, 12.5)
    prog = _Program()
    _cut_contour(prog, steps, CUT_Z, steps[-1][1])
    region = prog.sweep(25.0, arc_tolerance_mm=0.001)
    report = compare(freed_pieces(region, (0, 0, 200, 160)), {"T": (vertices, [])})
    assert report.part("T").outline_mm <= 0.001


def _sheet_program(columns: int = 10, rows: int = 10) -> tuple[list[Motion], dict]:
    """About 20,000 motions: 100 parts, each 3 ramped passes and 2 helical holes."""
    design = {}
    prog = _Program()
    angles = np.linspace(0, 2 * math.pi, 25)[:-1]
    for i in range(columns):
        for j in range(rows):
            cx, cy = 30 + 60 * i, 30 + 50 * j
            outline = np.column_stack(
                [cx + 22 * np.cos(angles), cy + 18 * np.sin(angles)]
            )
            holes = [(cx - 10.0, cy, 14.0), (cx + 10.0, cy, 14.0)]  # 0.65 mm slugs
            design[f"B-{i:02d}{j:02d}"] = (outline, holes)
            for hx, hy, d in holes:
                s = (hx + d / 2 - R, hy)
                prog.rapid(*s, SAFE_Z)
                prog.line(z=0.0)
                prog.arc(*s, -3.0, hx, hy, clockwise=True)
                prog.arc(*s, CUT_Z, hx, hy, clockwise=True)
                prog.arc(*s, CUT_Z, hx, hy, clockwise=True)
            steps = _offset_path(outline, R)
            prog.rapid(*steps[-1][1], SAFE_Z)
            prog.line(z=0.0)
            for z in (-2.0, -4.0, CUT_Z):
                prog.line(*steps[0][1], z)
                _follow(prog, steps[1:], z)
            _follow(prog, steps[:1], CUT_Z)
            # fill the rest of the part's budget with short engraving-like moves at
            # a shallow depth (spindle on, never through)
            prog.rapid(cx - 5, cy + 10, SAFE_Z)
            prog.line(z=-0.5)
            for k in range(40):
                prog.line(cx - 5 + 0.25 * k, cy + 10 + 0.5 * (k % 2), -0.5)
            prog.rapid(z=SAFE_Z)
    return prog.motions, design


def test_sheet_program_of_20000_motions_is_fast_and_right():
    motions, design = _sheet_program()
    assert len(motions) >= 20_000
    t0 = time.perf_counter()
    region = swept_region(motions, TOOL_MM, THROUGH_Z, arc_tolerance_mm=TOL)
    pieces = freed_pieces(region, (0, 0, 620, 520))
    report = compare(pieces, design)
    elapsed = time.perf_counter() - t0
    assert report.not_freed == ()
    assert len(report.slugs) == 200
    assert report.extra_pieces == ()
    assert report.worst_mm <= TOL
    assert elapsed < 30.0  # seconds, not minutes; about 1-2 s on a laptop


def test_linear_motions_are_cut_as_below_and_pieces_of_say():
    # the vectorised path for linear motions gives exactly what the per-motion
    # helpers give: clipped at the through level, points for vertical moves
    from fabkit.gcode.verify import _below, _linear_pieces, _pieces_of

    rng = np.random.default_rng(7)
    level = -6.0
    ends = rng.uniform(-2, 2, (400, 6))
    ends[:, [2, 5]] = rng.choice([-7.0, -6.0, -5.0, -6.5, -5.5], (400, 2))
    ends[::7, 3:5] = ends[::7, 0:2]  # plunges and lifts: no XY motion
    is_laser = rng.random(400) < 0.2
    got = _linear_pieces(ends, is_laser, level)
    for row, laser, piece in zip(ends, is_laser, got, strict=True):
        points = [tuple(row[:3]), tuple(row[3:])]
        runs = [points] if laser else _below(points, level)
        want = [g for run in runs for g in _pieces_of(np.asarray(run)[:, :2])]
        assert (piece is None) == (not want)
        if want:
            [expected] = want
            assert shapely.equals_exact(piece, expected, 0.0)


@pytest.mark.parametrize("tolerance", [0.002, 0.01, 0.5])
def test_chords_are_the_ones_grbl_cuts_as_the_planner_plans_them(tolerance):
    # the cut check swept exact arcs while GRBL cuts chords within $12: at 0.5 a
    # tie hole of radius 1.16 is a triangle, and the check said 0.005 mm
    import dataclasses

    from fabkit.gcode.machine import load_machine
    from fabkit.gcode.simulate import simulate

    machine = load_machine("generic-router-800")
    machine = dataclasses.replace(machine, arc_tolerance_mm=tolerance)
    text = (
        "G21 G90 G17\nG0 X51.163 Y50\nM3 S10000\nG1 Z-1 F300\nG2 X51.163 Y50 I-1.163\n"
    )
    sim = simulate(text, machine)
    assert sim.arc_tolerance_mm == tolerance
    arc = next(m for m in sim.motion_list if m.kind == "arc")
    points = arc_points(arc, 0.005, chords_mm=tolerance)
    index = sim.motion_list.index(arc)
    seg = sim.plan.segments
    planned = seg.ends_mm[seg.motion_indices == index]
    np.testing.assert_allclose(points[1:], planned, atol=1e-9)  # the same chords
    centre = np.array(arc.centre[:2])
    assert np.allclose(np.hypot(*(points[:, :2] - centre).T), 1.163)  # on the arc
    if tolerance == 0.5:
        assert len(points) == 4  # three chords: a triangle
    # the swept hole of a 1 mm tool: a polygon inside the exact circle by the sagitta
    exact = swept_region([arc], 0.5, -0.5)
    chorded = swept_region([arc], 0.5, -0.5, grbl_arc_tolerance_mm=tolerance)
    n = len(points) - 1
    sagitta = 1.163 * (1 - math.cos(math.pi / n))
    assert exact.area > chorded.area
    assert shapely.hausdorff_distance(
        exact.exterior, chorded.exterior
    ) == pytest.approx(sagitta, rel=0.05, abs=0.01)
