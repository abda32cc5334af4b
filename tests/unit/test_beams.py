"""Beam projections (each meets its constraint and is the nearest such point) and the
solver on valence-3 meshes whose answer is known by symmetry."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fabkit.geometry import beams as bm
from fabkit.geometry.polymesh import PolyMesh, polymesh_problems
from fabkit.geometry.surface import Surface

finite = st.floats(-100, 100, allow_nan=False, allow_infinity=False)


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, (5, 4, 3), elements=finite), st.integers(0, 2**32 - 1))
def test_planar_projection_is_planar_and_nearest(quads, seed):
    out = bm.project_planar(quads)
    assert np.allclose(out.mean(axis=1), quads.mean(axis=1))
    assert bm.quad_planarity_mm(out).max() <= 1e-9 * (1 + np.abs(quads).max())
    # no other plane gives closer coplanar points
    rng = np.random.default_rng(seed)
    ours = np.linalg.norm(out - quads, axis=(1, 2))
    for _ in range(20):
        n = rng.normal(size=(5, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        centred = quads - quads.mean(axis=1, keepdims=True)
        other = np.linalg.norm(np.einsum("eki,ei->ek", centred, n), axis=1)
        assert np.all(ours <= other + 1e-9)


@settings(max_examples=100, deadline=None)
@given(
    arrays(np.float64, (6, 3), elements=finite),
    arrays(np.float64, (6, 3), elements=st.floats(-1, 1)),
    st.floats(5, 50),
    st.floats(0, 4),
)
def test_height_projection_meets_bounds_and_keeps_the_part_along_the_edge(d, e, h, tol):
    e = e + np.array([1e-3, 0, 0])
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    out = bm.project_heights(d, e, h - tol, h + tol)
    across = out - np.sum(out * e, axis=1, keepdims=True) * e
    height = np.linalg.norm(across, axis=1)
    before = np.linalg.norm(d - np.sum(d * e, axis=1, keepdims=True) * e, axis=1)
    # a normal edge (almost) along the beam has no height to scale and is left alone
    size = np.linalg.norm(d, axis=1)
    ok = (before > 1e-8 * size) & (size > 1e-6)  # mm-sized normal edges
    assert np.all(height[ok] >= h - tol - 1e-9)
    assert np.all(height[ok] <= h + tol + 1e-9)
    assert np.allclose(np.sum(out * e, axis=1), np.sum(d * e, axis=1))
    # nearest: the perpendicular part moves radially, by exactly the height change
    moved = np.linalg.norm(out - d, axis=1)
    assert np.allclose(moved[ok], np.abs(height - before)[ok], atol=1e-9)


def test_stock_heights_give_both_ends_of_a_beam_one_stock_height():
    options = bm.BeamOptions(heights_mm=(30.0, 40.0, 50.0), height_tol_mm=0.0)
    h_i = np.array([33.0, 46.0, 29.0, 36.0])
    h_j = np.array([31.0, 47.0, 52.0, 43.0])  # means 32, 46.5, 40.5, 39.5
    low, high, level = bm.height_bounds(h_i, h_j, options)
    assert level.tolist() == [30.0, 50.0, 40.0, 40.0]
    assert np.array_equal(low, high)
    assert low.tolist() == level.tolist() * 2
    e = np.tile([[1.0, 0, 0]], (8, 1))
    d = np.column_stack([np.full(8, 5.0), np.zeros(8), np.concatenate([h_i, h_j])])
    out = bm.project_heights(d, e, low, high)  # equal bounds snap
    assert np.allclose(np.linalg.norm(out[:, 1:], axis=1), level.tolist() * 2)
    assert np.allclose(out[:, 0], d[:, 0])


def test_parallel_and_min_length_projections():
    e = np.array([[0, 0, 1.0], [1.0, 0, 0]])
    q = np.array([[3.0, 4.0, 5.0], [0.5, 0.1, 0.0]])
    par = bm.project_parallel(q, e)
    assert np.allclose(np.cross(par, e), 0)
    assert np.allclose(np.sum((q - par) * e, axis=1), 0)  # residual is perpendicular
    out = bm.project_min_length(q, 2.0, e)
    assert np.isclose(np.linalg.norm(out[1]), 2.0)
    assert np.allclose(out[0], q[0])  # long enough: unchanged
    assert np.allclose(np.cross(out[1], q[1]), 0)  # scaled, not turned


def _polymesh_of(tm: trimesh.Trimesh) -> PolyMesh:
    """The dual of a triangle mesh: vertices at face centroids, a face per vertex."""
    faces = []
    tm_faces = tm.faces
    for v in range(len(tm.vertices)):
        around = list(np.flatnonzero((tm_faces == v).any(axis=1)))
        ring = [around.pop(0)]
        while around:  # walk the fan: the next face shares the edge (v, w)
            f = tm_faces[ring[-1]]
            k = list(f).index(v)
            w = f[(k + 2) % 3]
            nxt = next(g for g in around if w in tm_faces[g])
            around.remove(nxt)
            ring.append(nxt)
        faces.append(ring)
    return PolyMesh.from_faces(tm.triangles_center, faces)


@pytest.mark.parametrize("name", ["cube", "dodecahedron"])
def test_solver_on_symmetric_solids(name):
    if name == "cube":
        dual_of = trimesh.Trimesh(*_octahedron())
    else:
        dual_of = trimesh.creation.icosahedron()
    dual_of.apply_scale(300.0)
    mesh = _polymesh_of(dual_of)
    assert polymesh_problems(mesh) == []
    # the surface: the convex hull of the polygon mesh (its vertices lie on it)
    hull = trimesh.convex.convex_hull(mesh.vertices)
    surface = Surface(vertices=hull.vertices, faces=hull.faces, name=name)
    result = bm.optimize(
        mesh, surface, bm.BeamOptions(height_mm=40, height_tol_mm=0.5, min_length_mm=0)
    )
    rep = result.report
    assert rep["planarity_mm"]["max"] <= 1e-6 * 40
    heights = np.array(rep["heights_at_ends_mm"])
    assert np.all(np.abs(heights - 40) <= 0.5 + 1e-6)
    assert np.ptp(heights) < 0.05  # symmetric: all ends alike
    assert rep["unmet"] == {
        "planarity": [],
        "height": [],
        "min_length": [],
        "simple": [],
        "joint_angle": [],
        "end_angle": [],
        "tilt": [],
        "parallel": [],
        "clearance": [],
    }
    assert rep["surface_distance_mm"]["max"] < 1.0


def _octahedron():
    v = np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float
    )
    f = np.array(
        [
            [0, 2, 4],
            [2, 1, 4],
            [1, 3, 4],
            [3, 0, 4],
            [2, 0, 5],
            [1, 2, 5],
            [3, 1, 5],
            [0, 3, 5],
        ]
    )
    return v, f


def test_exact_finish_reaches_machine_precision_from_a_perturbed_start():
    tm = trimesh.creation.icosphere(subdivisions=2)
    tm.apply_scale(400.0)
    mesh = _polymesh_of(tm)
    n = bm.polygon_normals(mesh)
    rng = np.random.default_rng(3)
    x = np.zeros((2 * mesh.n_vertices, 3))
    x[0::2] = mesh.vertices - 20 * n + rng.normal(scale=0.3, size=mesh.vertices.shape)
    x[1::2] = mesh.vertices + 20 * n + rng.normal(scale=0.3, size=mesh.vertices.shape)
    before = bm.quad_planarity_mm(bm._quads(x, mesh.edges)).max()
    assert before > 0.05
    y, info = bm._exact_finish(x, mesh.edges)
    assert info["converged"]
    assert bm.quad_planarity_mm(bm._quads(y, mesh.edges)).max() <= 1e-9 * 40
    assert np.abs(y - x).max() < 2.0  # a small, least-norm correction


def test_options_are_checked():
    with pytest.raises(ValueError, match="--height -1"):
        bm.BeamOptions(height_mm=-1)
    with pytest.raises(ValueError, match="--normals"):
        bm.BeamOptions(normals="vertex")
    # a low --height names itself with the (default) tolerance it meets
    with pytest.raises(ValueError, match=r"--height 1 with --height-tol 2 \(the"):
        bm.BeamOptions(height_mm=1)
    with pytest.raises(ValueError, match=r"--heights 1\.5 with --height-tol 2"):
        bm.BeamOptions(heights_mm=(1.5, 40.0))
    with pytest.raises(ValueError, match="--height-tol -1: must be >= 0"):
        bm.BeamOptions(height_tol_mm=-1)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_joint_angle_gradient_matches_finite_differences(seed):
    """The polish's joint-angle rows: their gradient is the residual's derivative."""
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=30.0, size=(6, 3))  # joint 0, far ends 1 and 2

    def rows(y):
        mids = 0.5 * (y[0::2] + y[1::2])
        pairs = (np.array([0]), np.array([1]), np.array([2]))
        return bm.joint_angle_rows(y, mids, pairs, np.pi, 1.0)

    theta, res, terms = rows(x)
    assume(0.05 < theta[0] < np.pi - 0.05)
    grad = np.zeros(18)
    for var, g in terms:
        for k, v in enumerate(var):
            grad[3 * v : 3 * v + 3] += g[k]
    h = 1e-6
    numeric = np.zeros(18)
    for k in range(18):
        step = np.zeros(18)
        step[k] = h
        hi = rows(x + step.reshape(6, 3))[1][0]
        lo = rows(x - step.reshape(6, 3))[1][0]
        numeric[k] = (hi - lo) / (2 * h)
    assert np.allclose(grad, numeric, atol=1e-6 * (1 + np.abs(numeric).max()))
    assert res[0] == pytest.approx(np.pi - theta[0])


def test_the_surface_distance_sees_cells_sag_between_their_joints():
    # a dodecahedron's corners on a sphere: its flat cells lie inside it, their
    # centres (R - inradius) away; the joints alone would say the beams touch it
    dual_of = trimesh.creation.icosahedron()
    dual_of.apply_scale(300.0)
    mesh = _polymesh_of(dual_of)
    radius = float(np.linalg.norm(mesh.vertices, axis=1).mean())
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    surface = Surface(vertices=sphere.vertices, faces=sphere.faces, name="sphere")
    result = bm.optimize(
        mesh, surface, bm.BeamOptions(height_mm=40, height_tol_mm=0.5, min_length_mm=0)
    )
    sag = radius - float(np.linalg.norm(mesh.face_centroids(), axis=1).min())
    assert sag > 20.0  # a sag worth seeing: about 0.2 R
    chord_error = radius * (1 - np.cos(np.pi / (5 * 2**5)))  # the icosphere's faces
    assert result.report["surface_distance_mm"]["max"] >= sag - chord_error - 1.0


def test_twisted_beams_say_how_far_the_surface_folds_along_them():
    # the note said every twisted beam lies where "the surface folds by more than
    # 90 degrees"; on a ball at 100 cells the twisted beams are split corners
    # (polygon-mesh edges of a few mm) that the polish lengthened and turned over
    from fabkit.geometry.cvt import CVTOptions
    from fabkit.geometry.polymesh import build_base_mesh
    from tests.shapes import _scaled

    ball = trimesh.creation.icosphere(subdivisions=4)
    surface = _scaled(ball.vertices, ball.faces, "ball")
    mesh = build_base_mesh(surface, CVTOptions(n_sites=100, seed=0)).mesh
    result = bm.optimize(mesh, surface, bm.BeamOptions())
    tw = result.report["twisted"]
    assert tw["beams"]  # there are some to explain
    assert len(tw["fold_deg"]) == len(tw["beams"]) == len(tw["mesh_edge_mm"])
    assert "fold_deg" in tw["note"]
    # each figure, measured here: the polygon-mesh edge from the mesh, and the fold,
    # which on a ball stays far under 90 degrees
    for beam, edge_mm, fold in zip(
        tw["beams"], tw["mesh_edge_mm"], tw["fold_deg"], strict=True
    ):
        a, b = result.edges[beam]
        assert edge_mm == pytest.approx(
            np.linalg.norm(mesh.vertices[a] - mesh.vertices[b]), abs=0.05
        )
        assert edge_mm < 10.0  # far under the least length (35 mm)
        assert 0.0 <= fold < 60.0
