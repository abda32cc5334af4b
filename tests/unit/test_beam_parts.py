"""A beam part's tie holes, and the error when a trimmed beam has no room for them."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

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
    # 8 mm high: the groove's edge cannot keep 1.5 mm at 3 mm cap height, the
    # centre line can
    s = _structure([(10, -4), (10, 4), (90, 4), (90, -4)])
    part, _, _ = _beam_part(s, 0, JIDS, "B1", m)
    gap = _groove_gap(part)
    assert m.label_clearance - 1e-6 <= gap < m.label_clearance + engrave_width(m) / 2
