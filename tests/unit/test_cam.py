"""The router and laser programs of one small sheet, read back by the interpreter."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabkit.errors import InvalidInputError
from fabkit.fab.cam import (
    PATH_TOLERANCE_MM,
    SheetPart,
    _walk,
    _walk_stepwise,
    laser_program,
    router_program,
)
from fabkit.fab.material import load_material
from fabkit.fab.part import signed_area
from fabkit.gcode.interpreter import interpret
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import parse_program
from fabkit.gcode.simulate import NO_AIR_NOTE, operator_notes, simulate
from fabkit.gcode.verify import compare, freed_pieces, swept_region

ROUTER = load_machine("generic-router-800")
LASER = load_machine("diode-laser-400")
SQUARE = np.array([[50.0, 50.0], [150.0, 50.0], [150.0, 110.0], [50.0, 110.0]])
PART = SheetPart(
    "B1", SQUARE, ((80.0, 80.0, 5.0),), (np.array([[60, 60], [90, 60.0]]),)
)


def _with(profile, section: str, **changes):
    """``profile`` with some fields of its ``section`` (a frozen dataclass) changed."""
    part = dataclasses.replace(getattr(profile, section), **changes)
    return dataclasses.replace(profile, **{section: part})


def motions(program, laser=False):
    return interpret(parse_program(program.text)[0], laser_mode=laser).motions


@pytest.mark.parametrize("climb", [False, True])
def test_router_passes_tabs_ramps_and_direction(climb):
    material = load_material("plywood-6mm")
    cut = dataclasses.replace(material.router, climb=climb)
    material = dataclasses.replace(material, router=cut)
    program = router_program([PART], material, ROUTER, sheet=1, sheets=1)
    assert program.notes == ()  # the profile's tabs fit the part
    ms = motions(program)
    through = material.thickness + cut.breakthrough_mm
    z_tab = -(material.thickness - cut.tab_height_mm)
    deepest = min(min(m.start[2], m.end[2]) for m in ms)
    assert deepest == pytest.approx(-through)
    # outline passes: the XY-moving cuts at constant Z outside the hole and label
    outline = [
        m
        for m in ms
        if m.kind == "linear"
        and m.start[2] == m.end[2]
        and m.end[2] < -cut.engrave_depth_mm - 1e-9
        and not (55 < m.end[0] < 145 and 55 < m.end[1] < 105)
    ]
    levels = sorted({round(m.end[2], 6) for m in outline} - {round(z_tab, 6)})
    steps = np.diff([0.0, *sorted(-z for z in levels)])
    assert (steps <= cut.step_down_mm + 1e-9).all()
    assert len(levels) == int(np.ceil(through / cut.step_down_mm - 1e-9))
    # tabs: on every pass below the tab height, tab_count lifts to the tab height
    lifts = [m for m in ms if m.kind == "linear" and m.end[2] == pytest.approx(z_tab)]
    deep_passes = sum(1 for z in levels if z < z_tab - 1e-9)
    assert len([m for m in lifts if m.start[2] < z_tab]) == cut.tab_count * deep_passes
    # ramped entries (moves that go down while moving sideways) and hole helices run
    # as fast as they can with Z going down no faster than the plunge feed and the
    # tool along the path no faster than the cutting feed
    ramps = [
        m
        for m in ms
        if m.kind == "linear"
        and m.end[2] < m.start[2] - 1e-9
        and np.hypot(m.end[0] - m.start[0], m.end[1] - m.start[1]) > 1e-9
    ]
    helices = [m for m in ms if m.kind == "arc" and m.end[2] < m.start[2] - 1e-9]
    assert ramps
    assert helices
    for m in ramps + helices:
        if m.kind == "arc":  # full turns: the circle's length across
            across = (
                2 * np.pi * np.hypot(m.start[0] - m.centre[0], m.start[1] - m.centre[1])
            )
        else:
            across = np.hypot(m.end[0] - m.start[0], m.end[1] - m.start[1])
        drop = m.start[2] - m.end[2]
        z_rate = m.feed_mm_min * drop / np.hypot(across, drop)
        fastest = min(
            cut.feed_mm_min, cut.plunge_mm_min * np.hypot(across, drop) / drop
        )
        assert z_rate <= cut.plunge_mm_min * (1 + 1e-9)
        assert m.feed_mm_min <= cut.feed_mm_min
        assert m.feed_mm_min > fastest - 1.0  # F is an integer
    assert max(m.feed_mm_min for m in ramps) == pytest.approx(cut.feed_mm_min)
    # direction: conventional runs an outline counter-clockwise, climb clockwise
    first_pass = [m for m in outline if m.end[2] == pytest.approx(levels[-1])]
    loop = np.array([m.end[:2] for m in first_pass])
    assert (signed_area(loop) > 0) == (not climb)
    # holes: a circle inside, cut the other way round
    arcs = [m for m in ms if m.kind == "arc"]
    assert arcs
    assert all(m.clockwise == (not climb) for m in arcs)
    r_path = np.hypot(arcs[-1].end[0] - 80.0, arcs[-1].end[1] - 80.0)
    assert r_path == pytest.approx(2.5 - cut.tool_diameter_mm / 2, abs=1e-3)


def test_a_hole_smaller_than_the_tool_names_its_part():
    material = load_material("plywood-6mm")
    tiny = SheetPart("B7", SQUARE, ((80.0, 80.0, 2.0),))
    with pytest.raises(InvalidInputError, match="part B7"):
        router_program([tiny], material, ROUTER, sheet=1, sheets=1)


def test_laser_program_powers_and_no_z():
    material = load_material("plywood-3mm")
    cut = material.laser
    program = laser_program([PART], material, LASER, sheet=1, sheets=1)
    assert " Z" not in program.text
    ms = motions(program, laser=True)
    assert all(m.laser for m in ms)
    firing = [m for m in ms if m.kind != "rapid" and m.power > 0]
    powers = sorted({m.power for m in firing})
    assert powers == [
        round(LASER.s_max * cut.engrave_power_pct / 100),
        round(LASER.s_max * cut.cut_power_pct / 100),
    ]
    # every outline and hole is cut cut_passes times
    holes = [m for m in ms if m.kind == "arc"]
    assert len(holes) == cut.cut_passes
    # LASER (diode-laser-400) has no air pump on M8: the operator is told instead
    assert LASER.laser.air_assist == "none"
    assert "M8" not in program.text
    assert operator_notes(program.text) == ("switch the air pump on by hand",)


@pytest.mark.parametrize("s_min", [0.0, 100.0, 250.0])
def test_laser_power_is_the_share_of_grbls_s_range_from_31_to_30(s_min):
    # GRBL gives (S - $31) / ($30 - $31) of full power: with $31 = 100 the old S300
    # for 30 % ran the laser at 22 %
    material = load_material("plywood-3mm")
    cut = material.laser
    machine = _with(LASER, "laser", s_min=s_min)
    ms = motions(
        laser_program([PART], material, machine, sheet=1, sheets=1), laser=True
    )
    firing = sorted({m.power for m in ms if m.kind != "rapid" and m.power > 0})
    span = machine.laser.s_max - s_min
    shares = [100 * (s - s_min) / span for s in firing]
    expected = [cut.engrave_power_pct, cut.cut_power_pct]
    assert shares == pytest.approx(expected, abs=100 * 0.5 / span)  # S is whole


@pytest.mark.parametrize(
    ("machine_air", "material_air"),
    [("M8", True), ("M8", False), ("none", True), ("none", False)],
)
def test_air_assist_is_switched_only_where_the_machine_can(machine_air, material_air):
    material = _with(load_material("plywood-3mm"), "laser", air_assist=material_air)
    machine = _with(LASER, "laser", air_assist=machine_air)
    lines = laser_program(
        [PART], material, machine, sheet=1, sheets=1
    ).text.splitlines()
    on = machine_air == "M8" and material_air
    assert ("M8" in lines) == on
    assert ("M9" in lines) == on
    # the dry run asks for M8 only where the material wanted air and did not get it
    # (it warned on every cut of a material that asks for none)
    text = "\n".join(lines) + "\n"
    asks = [w for w in simulate(text, machine).warnings if "air assist" in w.message]
    assert not asks, asks
    if machine_air == "M8" and not material_air:  # a program without the note does
        bare = "\n".join(x for x in lines if not x.startswith(NO_AIR_NOTE)) + "\n"
        asks = [w for w in simulate(bare, machine).warnings if "M8" in w.message]
        assert asks
    if on:
        assert lines.index("M8") < next(
            k for k, x in enumerate(lines) if x.startswith("G1")
        )
        assert lines.index("M9") > lines.index("M5")


def _cut_report(parts, design):
    """Router program of ``parts``, simulated cut, compared with ``design``."""
    program = router_program(
        parts, load_material("plywood-6mm"), ROUTER, sheet=1, sheets=1
    )
    region = swept_region(
        motions(program), program.tool_diameter_mm, program.through_z_mm + 1e-6
    )
    return compare(freed_pieces(region, (0.0, 0.0, 300.0, 200.0)), design)


def test_the_cut_matches_the_design_and_a_wrong_program_is_caught():
    # a finely sampled arc (segment merging), an acute corner and a round hole
    angle = np.linspace(0.0, np.pi, 90)
    arc = np.column_stack([100 + 40 * np.cos(angle), 80 + 40 * np.sin(angle)])
    outline = np.vstack([[[60.0, 80.0], [100.0, 20.0], [140.0, 80.0]], arc[1:-1]])
    outline = outline[np.argsort(np.arctan2(*(outline - [100, 70]).T[::-1]))]
    hole = (100.0, 85.0, 8.0)
    design = {"B2": (outline, [hole])}
    good = _cut_report([SheetPart("B2", outline, (hole,))], design)
    assert good.problems == ()
    assert good.worst_mm <= PATH_TOLERANCE_MM + 0.011  # path + sweep tolerance
    # the same part moved by 0.05 mm, or with a hole 0.1 mm too big: both fail
    moved = SheetPart("B2", outline + np.array([0.05, 0.0]), ((100.05, 85.0, 8.0),))
    assert not _cut_report([moved], design).within(0.02)
    wide = SheetPart("B2", outline, ((100.0, 85.0, 8.1),))
    report = _cut_report([wide], design)
    assert not report.within(0.02)
    assert report.worst_mm == pytest.approx(0.05, abs=0.01)


@pytest.mark.parametrize("seed", range(5))
def test_walk_takes_every_vertex_between_its_ends(seed):
    rng = np.random.default_rng(seed)
    path = rng.uniform(0, 50, (int(rng.integers(3, 30)), 2))
    total = float(
        np.linalg.norm(np.diff(np.vstack([path, path[:1]]), axis=0), axis=1).sum()
    )
    for _ in range(20):
        s0 = float(rng.uniform(0, 3 * total))
        s1 = s0 + float(rng.uniform(1e-6, 2 * total))
        pts, where = _walk(path, s0, s1)
        ring = np.vstack([path, path[:1]])
        seg = np.linalg.norm(np.diff(ring, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        ref_pts, ref_where = _walk_stepwise(ring, seg, cum, s0, s1)
        np.testing.assert_array_equal(where, ref_where)
        np.testing.assert_array_equal(pts, ref_pts)
        assert (where[0], where[-1]) == (s0, s1)
        assert (np.diff(where) > 0).all()


def test_a_separate_engraving_tool_splits_the_sheet_into_two_programs():
    from fabkit.fab.cam import router_programs
    from fabkit.gcode.simulate import simulate

    material = load_material("plywood-6mm")
    same = dataclasses.replace(material.router, engrave_tool_diameter_mm=0.0)
    material = dataclasses.replace(material, router=same)
    one = router_programs([PART], material, ROUTER, sheet=1, sheets=1)
    assert list(one) == [""]  # the cutting tool engraves, in the one program
    vbit = dataclasses.replace(
        material.router, engrave_tool_diameter_mm=0.6, engrave_spindle_rpm=12000.0
    )
    material = dataclasses.replace(material, router=vbit)
    two = router_programs([PART], material, ROUTER, sheet=1, sheets=1)
    assert list(two) == ["-engrave", ""]  # engraving first
    engrave, cut = two["-engrave"], two[""]
    depth = vbit.engrave_depth_mm
    em, cm = motions(engrave), motions(cut)
    # the engraving program goes no deeper than the strokes, and draws each stroke
    assert min(min(m.start[2], m.end[2]) for m in em) == pytest.approx(-depth)
    at_depth = [
        m for m in em if m.kind == "linear" and m.end[2] == pytest.approx(-depth)
    ]
    assert at_depth
    ends = {tuple(np.round(m.end[:2], 6)) for m in at_depth}
    assert (90.0, 60.0) in ends  # the stroke of PART
    assert "tool 0.6 mm engraving only" in engrave.text
    assert f"M3 S{round(ROUTER.spindle.s_for_rpm(12000.0))}" in engrave.text
    assert engrave.tool_diameter_mm == 0.6
    # the cutting program has holes and outlines, no stroke at the engraving depth
    assert not [
        m
        for m in cm
        if m.end[2] == pytest.approx(-depth)
        and m.kind == "linear"
        and m.start[2] == m.end[2]
    ]
    assert "label" not in cut.text
    assert min(min(m.start[2], m.end[2]) for m in cm) == pytest.approx(
        -(material.thickness + vbit.breakthrough_mm)
    )
    for program in (engrave, cut):
        assert simulate(program.text, ROUTER).errors == ()


@pytest.mark.parametrize(("machine_s", "material_s"), [(7.0, 5.0), (2.0, 9.0), (0, 0)])
def test_the_spin_up_dwell_is_the_longer_of_machine_and_material(machine_s, material_s):
    material = _with(load_material("plywood-6mm"), "router", spin_up_s=material_s)
    machine = _with(ROUTER, "spindle", spin_up_s=machine_s)
    lines = router_program(
        [PART], material, machine, sheet=1, sheets=1
    ).text.splitlines()
    dwells = [line for line in lines if line.startswith("G4")]
    longer = max(machine_s, material_s)
    assert dwells == ([f"G4 P{longer:g}"] if longer else [])
    # the dwell comes after M3 and before the first move down into the stock
    if longer:
        first_cut = next(k for k, line in enumerate(lines) if line.startswith("G1 Z-"))
        spindle_on = next(k for k, line in enumerate(lines) if line.startswith("M3"))
        assert spindle_on < lines.index(dwells[0]) < first_cut


def test_a_program_ends_with_one_move_to_safe_height():
    material = load_material("plywood-6mm")
    lines = router_program(
        [PART], material, ROUTER, sheet=1, sheets=1
    ).text.splitlines()
    safe = f"G0 Z{material.router.safe_z_mm:.3f}"
    assert lines[-4:] == [safe, "M5", "G0 X0.000 Y0.000", "M30"]
    assert lines[-5] != safe


@pytest.mark.parametrize(
    ("count", "width", "expected"), [(1000, 4.0, None), (2, 500.0, 0)]
)
def test_a_part_too_short_for_its_tabs_gets_what_fits_and_is_named(
    count, width, expected
):
    material = load_material("plywood-6mm")
    material = _with(material, "router", tab_count=count, tab_width_mm=width)
    cut = material.router
    program = router_program([PART], material, ROUTER, sheet=1, sheets=1)
    (note,) = program.notes
    assert "B1" in note
    assert f"the profile's {count} tabs" in note
    # the lifts at tab height on the deepest pass are the tabs the part got
    z_tab = -(material.thickness - cut.tab_height_mm)
    ms = motions(program)
    through = -(material.thickness + cut.breakthrough_mm)
    lifts = [
        m
        for m in ms
        if m.kind == "linear"
        and m.start[2] == pytest.approx(through)
        and m.end[2] == pytest.approx(z_tab)
    ]
    got = int(note.split("B1 ")[1].split(")")[0])
    assert len(lifts) == got
    assert got < count
    if expected is not None:
        assert got == expected
    else:  # as many as fit: each tab and the tool, with some path between them
        assert got * (width + cut.tool_diameter_mm) < 2 * (100 + 60) + 20


@settings(deadline=None)
@given(
    cap=st.floats(1.5, 8.0),
    text=st.text(alphabet="BJD0123456789", min_size=1, max_size=5),
    min_len=st.floats(0.05, 1.5),
)
def test_thinned_label_strokes_stay_within_the_tolerance_of_the_strokes(
    cap, text, min_len
):
    # dropping points closer than feed x 5 ms ran a laser's engraving 0.08-0.19 mm
    # off the strokes of 2-4 mm letters
    import shapely

    from fabkit.fab.cam import ENGRAVE_TOLERANCE_MM, _thinned
    from fabkit.fab.labels import text_strokes

    for stroke in text_strokes(text, cap):
        stroke = np.asarray(stroke, float)
        thin = _thinned(stroke, min_len)
        assert np.array_equal(thin[[0, -1]], stroke[[0, -1]])
        assert {tuple(p) for p in thin} <= {tuple(p) for p in stroke}  # no new point
        if len(thin) >= 2:
            kept = shapely.LineString(thin)
            far = max(kept.distance(shapely.Point(p)) for p in stroke)
            assert far <= ENGRAVE_TOLERANCE_MM + 1e-9
    # on a straight stroke nothing strays: one point every min_len, as before
    line = np.column_stack([np.linspace(0, 10, 101), np.zeros(101)])
    assert len(_thinned(line, 2.0)) == 6
