"""Beams on every closed shared mesh at k = 100, 1000 mm, 40 +- 2 mm (and stock heights).

Planarity must hold to 1e-6 of the beam height everywhere; the heights and offset
edges must meet their bounds or be named, with a reason, in the report -- recomputed
here from the beam corners, not taken from the solver's word.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from fabkit.geometry.beams import BeamOptions, optimize, quad_planarity_mm
from fabkit.geometry.cvt import CVTOptions
from fabkit.geometry.mesh import load_surface
from fabkit.geometry.polymesh import build_base_mesh
from tests.e2e.test_tessellate_meshes import MESHES
from tests.shapes import beam_height_error


@cache
def _base(path: str, up: str | None):
    surface = load_surface(path, size_mm=1000.0, up=up)
    return surface, build_base_mesh(surface, CVTOptions(n_sites=100, seed=0)).mesh


@cache
def beams_of(path: str, up: str | None, stock: tuple[float, ...] = ()):
    """The beams of a shared mesh at k = 100, 1000 mm, 40 +- 2 mm (shared by tests)."""
    surface, mesh = _base(path, up)
    options = BeamOptions(
        height_mm=40.0, height_tol_mm=2.0, heights_mm=stock, min_length_mm=30.0
    )
    return optimize(mesh, surface, options)


def _smallest_joint_angles(v_minus, v_plus, edges):
    """Degrees, per joint: the smallest angle between two of its beams seen along its
    normal edge, from the definition (the angular gaps between the projected rays)."""
    mids = 0.5 * (v_minus + v_plus)
    out = np.full(len(mids), 360.0)
    for v in range(len(mids)):
        n = v_plus[v] - v_minus[v]
        n /= np.linalg.norm(n)
        a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        far = edges[edges[:, 0] == v, 1].tolist() + edges[edges[:, 1] == v, 0].tolist()
        phi = np.sort(
            [np.arctan2((mids[w] - mids[v]) @ b, (mids[w] - mids[v]) @ a) for w in far]
        )
        gaps = np.diff(np.concatenate([phi, [phi[0] + 2 * np.pi]]))
        out[v] = np.degrees(gaps.min())
    return out


def _cases():
    for name, (up, _, large) in MESHES.items():
        for stock in ((), (30.0, 40.0, 50.0)):
            marks = [pytest.mark.slow] if large or stock else []
            label = "stock" if stock else "tol"
            yield pytest.param(name, up, stock, id=f"{name}-{label}", marks=marks)


@pytest.mark.parametrize(("name", "up", "stock"), list(_cases()))
def test_beams_planar_and_bounds_met_or_named(meshes_dir, name, up, stock):
    beams = beams_of(str(meshes_dir / f"{name}.obj"), up, stock)
    quads = beams.quads
    report = beams.report
    assert quad_planarity_mm(quads).max() <= 1e-6 * 40.0
    assert report["unmet"]["planarity"] == []
    mid_i, mid_j = quads[:, :2].mean(axis=1), quads[:, 2:].mean(axis=1)
    e = (mid_j - mid_i) / np.linalg.norm(mid_j - mid_i, axis=1, keepdims=True)

    def height(d):
        return np.linalg.norm(d - np.sum(d * e, axis=1, keepdims=True) * e, axis=1)

    h = np.stack(
        [height(quads[:, 1] - quads[:, 0]), height(quads[:, 2] - quads[:, 3])], 1
    )
    off = beam_height_error(h, stock, 40.0, 2.0)
    named = {r["beam"] for r in report["unmet_reasons"] if "height_mm" in r}
    assert set(np.flatnonzero((off > 1e-6).any(axis=1)).tolist()) == named
    assert all(r["why"] for r in report["unmet_reasons"])
    offset = np.stack(
        [
            np.linalg.norm(quads[:, 3] - quads[:, 0], axis=1),
            np.linalg.norm(quads[:, 2] - quads[:, 1], axis=1),
        ],
        1,
    )
    short = set(np.flatnonzero((offset < 30.0 - 1e-6).any(axis=1)).tolist())
    assert short == set(report["unmet"]["min_length"])
    # heights given up to hold beams apart are named with that reason, and only go
    # down: the end named is below its lower bound in the corners recomputed above
    given_ends = [
        r
        for r in report["unmet_reasons"]
        if "height_mm" in r and r["why"].startswith("given up to hold beams apart")
    ]
    given = {r["beam"] for r in given_ends}
    assert len(given_ends) == report["hold_apart"]["height_ends_given_up"]
    for r in given_ends:
        end = 0 if beams.edges[r["beam"], 0] == r["vertex"] else 1
        assert h[r["beam"], end] == pytest.approx(r["height_mm"], abs=1e-6)
        assert off[r["beam"], end] > 1e-6
        if not stock:
            assert h[r["beam"], end] < 38.0
    # measured (2026-12-24): none short; 0-17 beams with a height given up to hold
    # beams apart (fertility, of 318), 0-7 with another height off (armadillo)
    if not stock:
        assert not short
        # holding apart lowers an end rather than raise it: no beam lies higher on
        # the sheet than the bound (a higher one costs a row)
        assert h.max() <= 42.0 + 1e-6
        assert len(named - given) <= 0.03 * len(quads)
        assert len(given) <= 0.08 * len(quads)
    # the joints need small cylinders only: seen along each normal edge, no two beams
    # closer than the minimum joint angle (40 degrees), or the joint is named
    angle = _smallest_joint_angles(beams.v_minus, beams.v_plus, beams.edges)
    named_joints = report["unmet"]["joint_angle"]
    assert np.flatnonzero(angle < 40.0 - 1e-6).tolist() == named_joints
    assert len(named_joints) <= 0.02 * len(angle)
    levels = np.array(stock or (40.0,))
    nearest = levels[np.argmin(np.abs(h.mean(axis=1)[:, None] - levels), axis=1)]
    assert report["beam_height_mm"] == nearest.tolist()
    distance = report["surface_distance_mm"]
    assert 0 <= distance["rms"] <= distance["max"]
    print(
        f"{name} {'stock' if stock else '40+-2'}: {len(quads)} beams, "
        f"{len(named)} with a height off ({len(given)} given up to hold beams apart), "
        f"{len(short)} short, "
        f"{len(report['unmet']['simple'])} bow ties, planarity "
        f"{quad_planarity_mm(quads).max():.1e} mm, surface rms {distance['rms']:.1f} mm"
    )
