"""Properties of the ``surface`` stage: load_surface, parse_axis and describe_topology.

Example counts come from the hypothesis profile (tests/conftest.py): ``dev`` by default,
``HYPOTHESIS_PROFILE=ci`` for the thorough, derandomized run.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from fabkit.errors import InvalidInputError
from fabkit.geometry.mesh import load_surface, parse_axis
from fabkit.geometry.surface import describe_topology

REL = 1e-9


# -- small closed meshes: (vertices, faces, genus) -------------------------------------
def _closed_meshes() -> dict[str, tuple[np.ndarray, np.ndarray, int]]:
    sphere = trimesh.creation.icosphere(subdivisions=1)
    torus = trimesh.creation.torus(2.0, 0.7, major_sections=12, minor_sections=6)
    cone = trimesh.creation.cone(radius=1.0, height=3.0, sections=10)
    out = {}
    for name, mesh, genus in (
        ("sphere", sphere, 0),
        ("torus", torus, 1),
        ("cone", cone, 0),
    ):
        assert mesh.is_watertight
        assert mesh.volume > 0
        out[name] = (np.asarray(mesh.vertices), np.asarray(mesh.faces, np.int64), genus)
    return out


MESHES = _closed_meshes()
AXES = {"X": 0, "Y": 1, "Z": 2}


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    v = np.asarray(vertices, np.float64)
    c = (v - v.mean(axis=0))[np.asarray(faces)]  # about the centroid, for precision
    return float(np.einsum("ij,ij->i", c[:, 0], np.cross(c[:, 1], c[:, 2])).sum() / 6)


def _euler(vertices: np.ndarray, faces: np.ndarray) -> int:
    edges = {
        frozenset(e)
        for f in faces.tolist()
        for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))
    }
    return len(np.unique(faces)) - len(edges) + len(faces)


@st.composite
def rotations(draw) -> np.ndarray:
    """A uniformly spread proper rotation matrix, from a drawn quaternion."""
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    norm = float(np.linalg.norm(q))
    if norm < 0.1:
        q, norm = np.array([1.0, 0.0, 0.0, 0.0]), 1.0
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# spellings of the six axes: an optional sign (+ only for positive), either case,
# whitespace around
_PAD = st.text(alphabet=" \t\n\r", max_size=3)


@st.composite
def axis_spellings(draw) -> tuple[str, np.ndarray]:
    letter = draw(st.sampled_from("XYZ"))
    negative = draw(st.booleans())
    sign = "-" if negative else draw(st.sampled_from(["", "+"]))
    if draw(st.booleans()):
        letter = letter.lower()
    text = draw(_PAD) + sign + letter + draw(_PAD)
    expected = np.zeros(3)
    expected[AXES[letter.upper()]] = -1.0 if negative else 1.0
    return text, expected


@pytest.fixture(scope="module")
def work_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("mesh_props")


# -- load_surface ----------------------------------------------------------------------
@given(
    which=st.sampled_from(sorted(MESHES)),
    rotation=rotations(),
    mirror=st.booleans(),
    scale=st.floats(0.01, 100.0),
    direction=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    distance=st.integers(0, 7),
    up=axis_spellings(),
    size_mm=st.floats(0.01, 1.0e4),
    suffix=st.sampled_from([".ply", ".obj", ".off", ".stl"]),
)
def test_load_surface_normalises_any_placement(
    work_dir: Path,
    which,
    rotation,
    mirror,
    scale,
    direction,
    distance,
    up,
    size_mm,
    suffix,
) -> None:
    vertices, faces, genus = MESHES[which]
    linear = scale * rotation
    if mirror:  # a reflection turns the faces inside out; the loader must undo that
        linear = linear @ np.diag([-1.0, 1.0, 1.0])
    # up to 1e7 times the model's scale away from the origin (think UTM coordinates);
    # STL and PLY store float32, so those stay within 1e3
    if suffix in (".stl", ".ply"):
        distance = min(distance, 3)
    shift = np.array(direction) * scale * 10.0**distance
    placed = vertices @ linear.T + shift
    path = work_dir / f"{which}{suffix}"
    trimesh.Trimesh(placed, faces, process=False).export(str(path))
    up_text, up_vector = up

    surface = load_surface(path, size_mm=size_mm, up=up_text)

    # what was in the file, as trimesh reads it (float32 for STL)
    raw = trimesh.load(str(path), force="mesh", process=False)
    raw_vertices = np.asarray(raw.vertices, np.float64)
    assert (_signed_volume(raw_vertices, raw.faces) < 0) == mirror

    tol = REL * size_mm
    lo, hi = surface.bounds
    assert float((hi - lo).max()) == pytest.approx(size_mm, rel=REL)
    assert abs(lo[2]) <= tol
    assert abs(lo[0] + hi[0]) / 2 <= tol
    assert abs(lo[1] + hi[1]) / 2 <= tol
    assert len(surface.faces) == len(faces)
    assert len(surface.vertices) == len(vertices)
    assert surface.genus == genus
    assert surface.euler_characteristic == _euler(vertices, faces) == 2 - 2 * genus
    assert _signed_volume(surface.vertices, surface.faces) > 0

    # a proper rotation that takes the named axis to +Z, and a uniform scale
    r_scaled = surface.transform[:3, :3]
    s = float(np.linalg.norm(r_scaled[:, 0]))
    r = r_scaled / s
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(r @ up_vector, [0.0, 0.0, 1.0], atol=1e-12)
    # the volume scales by s^3 and the transform maps the file's points onto the surface
    assert _signed_volume(surface.vertices, surface.faces) == pytest.approx(
        abs(_signed_volume(raw_vertices, raw.faces)) * s**3, rel=1e-9
    )
    mapped = raw_vertices @ r_scaled.T + surface.transform[:3, 3]
    gap, _ = cKDTree(surface.vertices).query(mapped)
    assert gap.max() <= 1e-9 * size_mm


# -- parse_axis ------------------------------------------------------------------------
@given(spelling=axis_spellings())
def test_parse_axis_accepts_every_spelling(spelling) -> None:
    text, expected = spelling
    axis = parse_axis(text)
    assert axis.shape == (3,)
    assert axis.tolist() == expected.tolist()


_AXIS_RE = re.compile(r"[+-]?[xyzXYZ]")
_NEAR_MISS = st.text(alphabet="+-xyzXYZwW01 \t.", max_size=5)
_SIGNS = st.builds(
    lambda pad, signs, letter: pad + signs + letter + pad,
    _PAD,
    st.text(alphabet="+- ", max_size=3),
    st.sampled_from(["x", "Y", "z", "w", "", "xy"]),
)


@settings(max_examples=max(200, settings.default.max_examples))  # microseconds each
@given(text=st.one_of(_SIGNS, _NEAR_MISS, st.text(max_size=8)))
def test_parse_axis_rejects_everything_else(text: str) -> None:
    if _AXIS_RE.fullmatch(text.strip()):
        np.testing.assert_allclose(np.abs(parse_axis(text)).sum(), 1.0)
        return
    with pytest.raises(InvalidInputError, match="is not one of"):
        parse_axis(text)


# -- describe_topology -----------------------------------------------------------------
_ICO = trimesh.creation.icosphere(subdivisions=2)
ICO_V = np.asarray(_ICO.vertices)
ICO_F = np.asarray(_ICO.faces, np.int64)


def _find(parent: dict, a):
    while parent.setdefault(a, a) != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


def _union(parent: dict, a, b) -> None:
    parent[_find(parent, a)] = _find(parent, b)


def _count_by_hand(faces: np.ndarray, n_vertices: int) -> dict[str, int]:
    """The same counts as describe_topology, the slow and obvious way."""
    rows = [tuple(f) for f in faces.tolist()]
    sides = [[(f[k], f[(k + 1) % 3]) for k in range(3)] for f in rows]
    undirected = Counter(frozenset(e) for face in sides for e in face)
    directed = Counter(e for face in sides for e in face)
    boundary = [e for e, n in undirected.items() if n == 1]
    # holes: loops of boundary edges, joined where they share a vertex
    parent: dict = {}
    for a, b in (tuple(e) for e in boundary):
        _union(parent, a, b)
    holes = len({_find(parent, v) for e in boundary for v in e})
    # components: faces joined across shared edges
    by_edge: dict = {}
    for i, face in enumerate(sides):
        for e in face:
            by_edge.setdefault(frozenset(e), []).append(i)
    parent = {}
    for i in range(len(rows)):
        _find(parent, i)
    for users in by_edge.values():
        for j in users[1:]:
            _union(parent, users[0], j)
    components = len({_find(parent, i) for i in range(len(rows))})
    # non-manifold vertices: the faces around a vertex form more than one fan
    faces_at: dict = {}
    edges_at: dict = {}
    for i, f in enumerate(rows):
        for v in f:
            faces_at.setdefault(v, []).append(i)
    for e in by_edge:
        for v in e:
            edges_at.setdefault(v, []).append(e)
    split = 0
    for v, around in faces_at.items():
        parent = {i: i for i in around}
        for e in edges_at[v]:
            users = by_edge[e]
            for j in users[1:]:
                _union(parent, users[0], j)
        split += len({_find(parent, i) for i in around}) > 1
    used = {v for f in rows for v in f}
    return {
        "boundary_edges": len(boundary),
        "holes": holes,
        "nonmanifold_edges": sum(n > 2 for n in undirected.values()),
        "flipped_edges": sum(n > 1 for n in directed.values()),
        "nonmanifold_vertices": split,
        "components": components,
        "unused_vertices": n_vertices - len(used),
    }


@given(
    chosen=st.sets(st.integers(0, len(ICO_F) - 1), max_size=len(ICO_F)),
    complement=st.booleans(),
)
def test_describe_topology_of_face_subsets(chosen: set[int], complement: bool) -> None:
    keep = np.zeros(len(ICO_F), bool)
    keep[sorted(chosen)] = True
    if complement:  # large subsets too: the sphere with a few faces missing
        keep = ~keep
    faces = ICO_F[keep]
    counted = describe_topology(ICO_V, faces)

    used_once = Counter(
        tuple(sorted(e))
        for f in faces.tolist()
        for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))
    )
    assert counted["boundary_edges"] == sum(n == 1 for n in used_once.values())
    assert counted == _count_by_hand(faces, len(ICO_V))
    # a subset of a closed, oriented manifold: never more than two faces on an edge,
    # never two faces running an edge the same way
    assert counted["nonmanifold_edges"] == 0
    assert counted["flipped_edges"] == 0
    assert (counted["boundary_edges"] == 0) == (len(faces) in (0, len(ICO_F)))


# -- surfaces that pass through themselves ---------------------------------------------


@given(
    name=st.sampled_from(sorted(_closed_meshes())),
    stretch=st.tuples(*[st.floats(0.05, 20.0)] * 3),
    angles=st.tuples(*[st.floats(-np.pi, np.pi)] * 3),
    shift=st.tuples(*[st.floats(-1e4, 1e4)] * 3),
)
def test_a_closed_surface_moved_and_stretched_crosses_nowhere(
    name, stretch, angles, shift
):
    from scipy.spatial.transform import Rotation

    from fabkit.geometry.crossing import crossing_faces

    vertices, faces, _ = _closed_meshes()[name]
    turned = Rotation.from_euler("xyz", angles).apply(vertices * np.array(stretch))
    assert len(crossing_faces(turned + np.array(shift), faces)) == 0


@given(
    depth=st.floats(1.2, 1.9),
    angles=st.tuples(*[st.floats(-np.pi, np.pi)] * 3),
)
def test_a_sphere_with_its_cap_pushed_through_crosses_itself(depth, angles):
    from scipy.spatial.transform import Rotation

    from fabkit.geometry.crossing import crossing_faces

    mesh = trimesh.creation.icosphere(subdivisions=3)
    vertices = np.asarray(mesh.vertices).copy()
    cap = vertices[:, 2] > 0.5
    vertices[cap, 2] -= depth  # the cap goes down through the bottom (at z = -1)
    turned = Rotation.from_euler("xyz", angles).apply(vertices)
    pairs = crossing_faces(turned, np.asarray(mesh.faces))
    assert len(pairs) > 0
    # every pair found really crosses: its faces share no vertex
    f = np.asarray(mesh.faces)
    assert not (f[pairs[:, 0]][:, :, None] == f[pairs[:, 1]][:, None, :]).any()
