"""Lowering beams that pass through each other: fabkit.geometry.beams.keep_clear.

Hand-built pairs of beams (one cleared, one the polygon mesh itself keeps too close,
one the least offset length forbids), random ones for the invariants (offset points
stay on their normal edges, mid-points stay, at most half of each normal edge goes,
the pairs reported left are exactly those still too close), and a capsule thinner
than twice the beam height through the whole optimisation.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from fabkit.geometry.beams import (
    CLEAR_FLOOR,
    BeamOptions,
    _twisted,
    beam_quads,
    end_heights,
    keep_clear,
    optimize,
    quad_planarity_mm,
)
from fabkit.geometry.clearance import beam_clashes
from fabkit.geometry.cvt import CVTOptions
from fabkit.geometry.joints import trimmed_quads
from fabkit.geometry.polymesh import build_base_mesh
from fabkit.pipeline import clash_warning
from tests.shapes import _scaled

EDGES = np.array([[0, 1], [2, 3]])


def _joint(x, v, mid, direction, length):
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    x[2 * v] = np.asarray(mid, float) - 0.5 * length * d
    x[2 * v + 1] = np.asarray(mid, float) + 0.5 * length * d


def _facing(z_top, z_bottom, length=40.0):
    """Beam 0 along x at z_top, beam 1 below it at z_bottom, in one plane."""
    x = np.zeros((8, 3))
    for v, (px, z) in enumerate(
        [(0, z_top), (100, z_top), (0, z_bottom), (100, z_bottom)]
    ):
        _joint(x, v, (px, 0, z), (0, 0, 1), length)
    return x


def _distance(x):
    quads = beam_quads(x[0::2], x[1::2], EDGES)
    clashes = beam_clashes(quads, EDGES, 1e9)
    return clashes[0].distance_mm


def _invariants(before, after):
    mid0 = 0.5 * (before[0::2] + before[1::2])
    mid1 = 0.5 * (after[0::2] + after[1::2])
    np.testing.assert_allclose(mid1, mid0, atol=1e-9)
    d0 = before[1::2] - before[0::2]
    d1 = after[1::2] - after[0::2]
    l0, l1 = np.linalg.norm(d0, axis=1), np.linalg.norm(d1, axis=1)
    assert np.all(l1 <= l0 + 1e-9)
    assert np.all(l1 >= CLEAR_FLOOR * l0 - 1e-9)
    # same line, same sense: every offset point stays on its normal edge
    assert np.all(np.linalg.norm(np.cross(d0, d1), axis=1) <= 1e-9 * l0 * l0)
    assert np.all(np.einsum("ij,ij->i", d0, d1) > 0)


def test_two_beams_reaching_into_each_other_are_lowered_until_clear():
    x = _facing(15.0, -15.0)  # mid-edges 30 mm apart, inner halves overlap by 10 mm
    assert _distance(x) == 0.0
    out, record = keep_clear(x, EDGES, BeamOptions(clearance_mm=6.0, min_length_mm=0))
    _invariants(x, out)
    assert record.pairs_before == 1
    assert record.left == ()
    assert _distance(out) >= 6.0 - 1e-9
    # the inner edges end 30 - L apart: four 4 mm steps (L = 24) are the fewest
    lengths = np.linalg.norm(out[1::2] - out[0::2], axis=1)
    assert lengths.max() <= 24.0 + 1e-9
    assert set(record.lowered) == {0, 1, 2, 3}
    for before, after in record.lowered.values():
        assert before == pytest.approx(40.0)
        assert after == pytest.approx(24.0)


def test_a_pair_whose_mid_edges_are_too_close_is_left_at_full_height():
    # no height parts beams whose mid-edges lie 2 mm apart: lowering them to half
    # height would give up their heights for nothing, so they keep them
    x = _facing(1.0, -1.0)
    out, record = keep_clear(x, EDGES, BeamOptions(clearance_mm=6.0, min_length_mm=0))
    _invariants(x, out)
    assert [c.beams for c in record.left] == [(0, 1)]
    assert record.left[0].distance_mm < 6.0
    assert record.steps >= round((1 - CLEAR_FLOOR) / 0.1)  # it tried to the floor
    np.testing.assert_array_equal(out, x)
    assert record.lowered == {}
    assert record.left == tuple(
        beam_clashes(beam_quads(out[0::2], out[1::2], EDGES), EDGES, 6.0)
    )


def test_lowering_stops_at_the_first_height_that_parts_what_it_can():
    # two pairs: one parted by lowering, one whose mid-edges lie 2 mm apart (no
    # height parts it); its beams go no lower than the step that parted the first
    edges = np.array([[0, 1], [2, 3], [4, 5], [6, 7]])
    x = np.zeros((16, 3))
    parted = [(0, 15), (100, 15), (0, -15), (100, -15)]
    too_close = [(300, 1), (400, 1), (300, -1), (400, -1)]
    for v, (px, z) in enumerate([*parted, *too_close]):
        _joint(x, v, (px, 0, z), (0, 0, 1), 40.0)
    out, record = keep_clear(x, edges, BeamOptions(clearance_mm=6.0, min_length_mm=0))
    _invariants(x, out)
    assert [c.beams for c in record.left] == [(2, 3)]
    lengths = np.linalg.norm(out[1::2] - out[0::2], axis=1)
    # the first pair parted, at the fewest steps (inner edges 30 - L apart: L <= 24)
    assert 20.0 <= lengths[:4].max() <= 24.0 + 1e-9
    assert _distance(out[:8]) >= 6.0 - 1e-9
    # the second pair's joints went down in the same steps, and no further: not
    # all of them to the floor, where going on to the last step would take them
    assert lengths[4:].min() < 40.0
    assert lengths[4:].max() > CLEAR_FLOOR * 40.0 + 1.0


def test_no_step_shortens_an_offset_edge_below_the_least_length():
    x = _facing(15.0, -15.0)
    # beam 0's normal edges lean apart: its upper offset edge is 100 + 40 sin(a)
    # long, and shortening the normal edges would shorten it
    _joint(x, 0, (0, 0, 15), (-0.5, 0, 1), 40.0)
    _joint(x, 1, (100, 0, 15), (0.5, 0, 1), 40.0)
    upper = np.linalg.norm(x[3] - x[1])
    options = BeamOptions(clearance_mm=6.0, min_length_mm=upper - 0.5)
    out, record = keep_clear(x, EDGES, options)
    _invariants(x, out)
    np.testing.assert_array_equal(out[:4], x[:4])  # beam 0 kept its height
    assert not {0, 1} & set(record.lowered)
    q = beam_quads(out[0::2], out[1::2], EDGES)
    assert np.linalg.norm(q[0, 2] - q[0, 1]) >= options.min_length_mm


points = st.tuples(*[st.floats(-60, 60)] * 3)
directions = st.tuples(*[st.floats(-1, 1)] * 3).filter(
    lambda d: np.linalg.norm(d) > 0.2
)


@given(
    mids=st.lists(points, min_size=6, max_size=6),
    dirs=st.lists(directions, min_size=6, max_size=6),
    lengths=st.lists(st.floats(10, 50), min_size=6, max_size=6),
)
@settings(max_examples=40, deadline=None)
def test_keep_clear_invariants_on_random_beams(mids, dirs, lengths):
    x = np.zeros((12, 3))
    for v in range(6):
        _joint(x, v, mids[v], dirs[v], lengths[v])
    edges = np.array([[0, 1], [2, 3], [4, 5]])
    out, record = keep_clear(x, edges, BeamOptions(clearance_mm=6.0, min_length_mm=0))
    _invariants(x, out)
    quads = beam_quads(out[0::2], out[1::2], edges, _twisted(x, edges))
    left = beam_clashes(quads, edges, 6.0)
    assert [c.beams for c in record.left] == [c.beams for c in left]
    assert len(record.left) <= record.pairs_before
    moved = np.flatnonzero(np.any(out != x, axis=1))
    assert {int(r) // 2 for r in moved} == set(record.lowered)


@pytest.fixture(scope="module")
def capsule_beams():
    """A capsule 50 mm across and 200 mm long, beams 40 mm high: opposite sides
    reach through each other; optimised with and without the clearance."""
    m = trimesh.creation.capsule(height=6.0, radius=1.0, count=[16, 16])
    surface = _scaled(m.vertices, m.faces, "capsule")
    mesh = build_base_mesh(surface, CVTOptions(n_sites=40, seed=0)).mesh
    plain = optimize(mesh, surface, BeamOptions(min_length_mm=30.0))
    clear = optimize(mesh, surface, BeamOptions(min_length_mm=30.0, clearance_mm=6.0))
    return plain, clear


def _trimmed(result):
    return trimmed_quads(result.quads, result.v_minus, result.v_plus, result.edges, 6.0)


def test_a_thin_capsule_keeps_planarity_and_loses_clashes(capsule_beams):
    plain, clear = capsule_beams
    rep = clear.report["clearance"]
    assert plain.report["clearance"] is None
    # counted as the parts stage cuts them: trimmed at their joints
    before = beam_clashes(_trimmed(plain), plain.edges, 6.0)
    after = beam_clashes(_trimmed(clear), clear.edges, 6.0)
    assert rep["pairs_found"] == len(before) > 0
    assert rep["pairs_left"] == len(after) < len(before)
    assert {tuple(p["beams"]) for p in rep["left"]} == {c.beams for c in after}
    assert (
        sorted({b for c in after for b in c.beams})
        == clear.report["unmet"]["clearance"]
    )
    assert quad_planarity_mm(clear.quads).max() <= 1e-6 * 40.0
    assert np.array_equal(clear.twisted, plain.twisted)
    lowered = {j["joint"] for j in rep["joints_lowered"]}
    x0 = np.zeros((2 * len(plain.v_minus), 3))
    x0[0::2], x0[1::2] = plain.v_minus, plain.v_plus
    x1 = np.zeros_like(x0)
    x1[0::2], x1[1::2] = clear.v_minus, clear.v_plus
    _invariants(x0, x1)
    still = np.setdiff1d(np.arange(len(plain.v_minus)), list(lowered))
    np.testing.assert_array_equal(clear.v_minus[still], plain.v_minus[still])
    np.testing.assert_array_equal(clear.v_plus[still], plain.v_plus[still])
    # every height at a lowered joint shrinks in its normal edge's ratio, none else
    ratio = np.ones(len(plain.v_minus))
    for j in rep["joints_lowered"]:
        before_mm, after_mm = j["normal_edge_mm"]
        ratio[j["joint"]] = after_mm / before_mm
    ends = np.concatenate([plain.edges[:, 0], plain.edges[:, 1]])
    np.testing.assert_allclose(
        end_heights(x1, clear.edges),
        end_heights(x0, plain.edges) * ratio[ends],
        rtol=1e-9,
    )
    at_lowered = ratio[ends] < 1
    h0, h1 = end_heights(x0, plain.edges), end_heights(x1, clear.edges)
    assert np.all(h1[at_lowered] >= CLEAR_FLOOR * h0[at_lowered] - 1e-9)
    assert rep["lowest_lowered_end_mm"] == pytest.approx(h1[at_lowered].min())
    # lowering mends heights (too high ones shrink), never hides a low one
    assert set(clear.report["unmet"]["height"]) <= set(plain.report["unmet"]["height"])
    for p in rep["left"]:
        assert p["why"]


def test_the_clash_warning_suggests_keep_clear_only_when_not_used():
    clashes = [{"beams": ["B1", "B7"], "distance_mm": 0.0, "at_mm": [1.0, 2.0, 3.0]}]
    assert "--keep-clear" in clash_warning(clashes)
    assert "--keep-clear" not in clash_warning(clashes, kept_clear=True)


def test_the_clash_warning_counts_each_cause_with_what_helps_against_it():
    at = (1.0, 2.0, 3.0)

    def clash(a, b, distance, cause=None):
        entry = {"beams": [a, b], "distance_mm": distance, "at_mm": at}
        return entry if cause is None else {**entry, "cause": cause}

    clashes = [
        clash("B1", "B7", 0.0, "moved"),
        clash("B2", "B8", 0.0, "moved"),
        clash("B3", "B9", 1.0, "cell"),
        clash("B4", "B5", 2.0, "thin"),
        clash("B6", "B5", 2.0),  # an older parts.json: no cause, a thin model
    ]
    text = clash_warning(clashes)
    assert text.startswith("5 pairs of beams pass through each other")
    moved = text.index("2 whose polygon-mesh edges lie a beam height or more apart")
    cell = text.index("1 on two edges of one cell")
    thin = text.index("2 where the model is thinner")
    assert moved < cell < thin  # the commonest cause on real models first
    assert "fewer --sites" in text[moved:cell]
    assert "--keep-clear" in text[thin:]
    assert "--keep-clear" not in text[:thin]
    only = clash_warning(clashes[:1])
    assert "thinner" not in only
    assert "one cell" not in only
    assert only.startswith("1 pair of beams passes through each other")
