"""Holding tabs survive every pass: fabkit.fab.cam.router_program.

For random rectangular parts, step-downs, ramp angles (0 plunges straight down),
tab counts and heights, and both milling directions, the program is interpreted and
every move below the tab height is sampled every 0.05 mm. Projected onto the outline's
tool path, the places where the tool went below the tab height must cover the whole
path except ``tab_count`` bridges, each at least the tab width plus the tool
diameter long on the tool centre line (so at least the tab width of wood). The ramped
entries of the deep passes used to run straight through a tab.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString

from fabkit.fab.cam import SheetPart, router_program
from fabkit.fab.material import load_material
from fabkit.fab.offset import tool_path
from fabkit.gcode.interpreter import interpret
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import parse_program

ROUTER = load_machine("generic-router-800")
SAMPLE_MM = 0.05


def _deep_samples(program: str, z_tab: float) -> np.ndarray:
    """XY of points every SAMPLE_MM along every move where Z < z_tab."""
    out = []
    for m in interpret(parse_program(program)[0]).motions:
        if m.kind != "linear":
            continue
        a, b = np.asarray(m.start, float), np.asarray(m.end, float)
        n = max(2, math.ceil(np.linalg.norm(b[:2] - a[:2]) / SAMPLE_MM) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        p = a + t * (b - a)
        out.append(p[p[:, 2] < z_tab - 1e-3, :2])  # (Z is written to 3 decimals)
    return np.concatenate(out) if out else np.zeros((0, 2))


@given(
    w=st.floats(30, 200),
    h=st.floats(30, 150),
    step=st.floats(0.8, 6.3),
    angle=st.sampled_from([0.0, 2.0, 5.0, 10.0, 30.0]),
    tabs=st.integers(1, 6),
    tab_h=st.floats(0.5, 3.0),
    climb=st.booleans(),
)
@settings(max_examples=30, deadline=None)
def test_every_tab_keeps_its_wood(w, h, step, angle, tabs, tab_h, climb):
    material = load_material("plywood-6mm")
    cut = dataclasses.replace(
        material.router,
        step_down_mm=step,
        ramp_angle_deg=angle,
        tab_count=tabs,
        tab_height_mm=tab_h,
        climb=climb,
    )
    material = dataclasses.replace(material, router=cut)
    outline = np.array([[20.0, 20], [20 + w, 20], [20 + w, 20 + h], [20, 20 + h]])
    program = router_program(
        [SheetPart("B1", outline)], material, ROUTER, sheet=1, sheets=1
    )
    z_tab = -(material.thickness - tab_h)
    r = 0.5 * cut.tool_diameter_mm
    (ring,) = tool_path(outline, r, outside=True)
    line = LineString(np.vstack([ring, ring[:1]]))
    total = line.length
    deep = _deep_samples(program.text, z_tab)
    assert len(deep)
    # every deep sample lies on the tool path ...
    points = shapely.points(deep)
    along = shapely.line_locate_point(line, points)
    # (the program's path is the CAM's, within its path tolerance and 3 decimals)
    assert shapely.distance(line, points).max() < 0.02
    # ... and the places it leaves out are the tabs, each wide enough
    s = np.sort(along)
    gaps = np.diff(np.concatenate([s, [s[0] + total]]))
    bridges = gaps[gaps > 4 * SAMPLE_MM]
    width = cut.tab_width_mm + 2 * r
    expected = tabs if width < total / tabs else 0
    assert len(bridges) == expected, (bridges, expected)
    assert np.all(bridges >= width - 4 * SAMPLE_MM)
