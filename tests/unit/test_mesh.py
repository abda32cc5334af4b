"""Unit tests of the ``surface`` stage: fabkit.geometry.mesh and .surface.

Every mesh is tiny (< 400 faces, except the bundled Spot and the shared open bunny)
and written into ``tmp_path`` with trimesh's own exporters, so the whole file runs in
about two seconds.
"""

from __future__ import annotations

import codecs
from pathlib import Path

import numpy as np
import pytest
import trimesh

from fabkit.errors import FabkitError, InvalidInputError, TopologyError
from fabkit.geometry.mesh import (
    DEFAULT_MODEL_UP,
    SUPPORTED_SUFFIXES,
    default_model_path,
    load_surface,
    parse_axis,
    subdivide,
)
from fabkit.geometry.surface import Surface, check_closed_manifold, describe_topology

REL = 1e-9


# -- meshes ----------------------------------------------------------------------------
def _quantized_sphere() -> tuple[np.ndarray, np.ndarray]:
    """Icosphere (320 faces, 162 vertices, radius 8) on a 1/64 grid.

    Coordinates on a 1/64 grid below 16 are exact in float32 (binary STL) and in every
    decimal text format trimesh writes, so all formats must load to the same numbers.
    """
    ico = trimesh.creation.icosphere(subdivisions=2)
    vertices = np.round(np.asarray(ico.vertices) * 8 * 64) / 64
    return vertices, np.asarray(ico.faces, np.int64)


CLEAN = {
    "boundary_edges": 0,
    "holes": 0,
    "nonmanifold_edges": 0,
    "flipped_edges": 0,
    "nonmanifold_vertices": 0,
    "components": 1,
    "unused_vertices": 0,
}

SPHERE_V, SPHERE_F = _quantized_sphere()
N_FACES, N_VERTICES = len(SPHERE_F), len(SPHERE_V)

# A unit cube, faces counter-clockwise seen from outside. SQUARES: bottom, top, front,
# back, left, right; bottom/top are opposite, bottom/front are adjacent.
CUBE_V = np.array(
    [
        [0, 0, 0],
        [1, 0, 0],
        [1, 1, 0],
        [0, 1, 0],
        [0, 0, 1],
        [1, 0, 1],
        [1, 1, 1],
        [0, 1, 1],
    ],
    np.float64,
)
SQUARES = [
    (0, 3, 2, 1),
    (4, 5, 6, 7),
    (0, 1, 5, 4),
    (3, 7, 6, 2),
    (0, 4, 7, 3),
    (1, 2, 6, 5),
]


def _cube_faces(squares: list[int] | range = range(6)) -> np.ndarray:
    """Two triangles per listed square; square s gives faces 2s and 2s + 1."""
    out = []
    for s in squares:
        a, b, c, d = SQUARES[s]
        out += [(a, b, c), (a, c, d)]
    return np.array(out, np.int64).reshape(-1, 3)


CUBE_F = _cube_faces()


def _tetra(offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An outward tetrahedron with its first vertex at ``offset``."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64) + offset
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int64)
    return v, f


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    v = np.asarray(vertices, np.float64)
    c = (v - v.mean(axis=0))[np.asarray(faces)]  # about the centroid, for precision
    return float(np.einsum("ij,ij->i", c[:, 0], np.cross(c[:, 1], c[:, 2])).sum() / 6)


def _write(path: Path, vertices, faces, **export_options) -> Path:
    mesh = trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False)
    mesh.export(str(path), **export_options)
    return path


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def _face_keys(surface: Surface) -> set[bytes]:
    """Each face as its corner positions, rotated to start at the smallest corner.

    Independent of vertex numbering and of which corner a face starts at, but not of
    orientation: a flipped face gives a different key.
    """
    keys = set()
    for corners in surface.corners:
        rows = [tuple(p) for p in corners]
        k = rows.index(min(rows))
        keys.add(np.array(rows[k:] + rows[:k]).tobytes())
    return keys


def _rotation(transform: np.ndarray) -> tuple[np.ndarray, float]:
    """Split ``transform[:3, :3]`` into a rotation and a uniform scale."""
    linear = transform[:3, :3]
    scale = float(np.linalg.norm(linear[:, 0]))
    return linear / scale, scale


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


@pytest.fixture
def sphere_obj(tmp_path: Path) -> Path:
    return _write(tmp_path / "sphere.obj", SPHERE_V, SPHERE_F)


@pytest.fixture
def sphere_surface(sphere_obj: Path) -> Surface:
    return load_surface(sphere_obj, size_mm=100.0)


# -- reading each format ---------------------------------------------------------------
FORMATS = [
    pytest.param("sphere.stl", {}, id="stl-binary"),
    pytest.param("sphere_ascii.stl", {"file_type": "stl_ascii"}, id="stl-ascii"),
    pytest.param("sphere.obj", {}, id="obj"),
    pytest.param("sphere.ply", {}, id="ply-binary"),
    pytest.param("sphere_ascii.ply", {"encoding": "ascii"}, id="ply-ascii"),
    pytest.param("sphere.off", {}, id="off"),
]


@pytest.mark.parametrize(("name", "export_options"), FORMATS)
def test_every_format_reads_to_the_same_surface(
    tmp_path: Path, sphere_surface: Surface, name: str, export_options: dict
) -> None:
    path = _write(tmp_path / name, SPHERE_V, SPHERE_F, **export_options)
    surface = load_surface(path, size_mm=100.0)
    assert surface.name == name
    assert len(surface.faces) == len(sphere_surface.faces) == N_FACES
    assert len(surface.vertices) == N_VERTICES
    np.testing.assert_allclose(
        _sorted_rows(surface.vertices),
        _sorted_rows(sphere_surface.vertices),
        rtol=0,
        atol=REL * 100.0,
    )
    assert surface.area == pytest.approx(sphere_surface.area, rel=REL)
    assert _face_keys(surface) == _face_keys(
        sphere_surface
    )  # same faces, same way round


def test_binary_and_ascii_stl_really_differ(tmp_path: Path) -> None:
    binary = _write(tmp_path / "b.stl", SPHERE_V, SPHERE_F)
    ascii_ = _write(tmp_path / "a.stl", SPHERE_V, SPHERE_F, file_type="stl_ascii")
    assert ascii_.read_bytes().startswith(b"solid")
    assert binary.stat().st_size == 84 + 50 * N_FACES  # header, count, 50 B a triangle


@pytest.mark.parametrize("suffix", [".OBJ", ".Stl"])
def test_suffix_case_does_not_matter(tmp_path: Path, suffix: str) -> None:
    path = _write(tmp_path / f"sphere{suffix.lower()}", SPHERE_V, SPHERE_F)
    path = path.rename(path.with_suffix(suffix))
    assert len(load_surface(str(path)).faces) == N_FACES  # str paths work as well


def test_stl_triangle_soup_is_welded_into_a_closed_manifold(tmp_path: Path) -> None:
    path = _write(tmp_path / "soup.stl", SPHERE_V, SPHERE_F)
    raw = trimesh.load(str(path), force="mesh", process=False)
    assert len(raw.vertices) == 3 * N_FACES  # STL stores every corner separately
    surface = load_surface(path)
    assert len(surface.vertices) == N_VERTICES  # as many as the OBJ has
    topology = describe_topology(surface.vertices, surface.faces)
    assert topology == CLEAN
    assert surface.euler_characteristic == 2
    assert surface.face_adjacency.shape == (N_FACES, 3)


def _with_repeated_index(tmp_path: Path) -> Path:
    faces = np.vstack([SPHERE_F, [[0, 0, 1]]])
    return _write(tmp_path / "repeated.obj", SPHERE_V, faces)


def _with_collinear_face(tmp_path: Path) -> Path:
    # distinct indices, zero area: a new vertex at the midpoint of an existing edge
    a, b = SPHERE_F[0, :2]
    vertices = np.vstack([SPHERE_V, (SPHERE_V[a] + SPHERE_V[b]) / 2])
    faces = np.vstack([SPHERE_F, [[a, b, len(SPHERE_V)]]])
    return _write(tmp_path / "collinear.obj", vertices, faces)


def _with_coincident_corners(tmp_path: Path) -> Path:
    # in STL there are no indices: two corners at the same place weld into one vertex
    vertices = np.vstack([SPHERE_V, SPHERE_V[:1]])
    faces = np.vstack([SPHERE_F, [[0, len(SPHERE_V), 1]]])
    return _write(tmp_path / "coincident.stl", vertices, faces)


@pytest.mark.parametrize(
    "make", [_with_repeated_index, _with_collinear_face, _with_coincident_corners]
)
def test_zero_area_faces_are_dropped(tmp_path: Path, make, sphere_surface) -> None:
    path = make(tmp_path)
    assert (
        len(trimesh.load(str(path), force="mesh", process=False).faces) == N_FACES + 1
    )
    surface = load_surface(path, size_mm=100.0)
    assert len(surface.faces) == N_FACES
    assert len(surface.vertices) == N_VERTICES  # the collinear face's vertex goes too
    assert surface.face_areas.min() > 0
    assert surface.area == pytest.approx(sphere_surface.area, rel=REL)


# -- normalisation: size, placement, up axis, orientation ------------------------------
SQUASHED_V = SPHERE_V * [1.0, 2.5, 0.5] + [
    100.0,
    -50.0,
    30.0,
]  # off-centre, uneven sides


@pytest.mark.parametrize("size_mm", [1e-3, 1.0, 123.456, 500.0, 2.5e4])
def test_longest_side_equals_size(tmp_path: Path, size_mm: float) -> None:
    path = _write(tmp_path / "squashed.ply", SQUASHED_V, SPHERE_F)
    surface = load_surface(path, size_mm=size_mm)
    extents = np.ptp(surface.vertices, axis=0)
    assert extents.max() == pytest.approx(size_mm, rel=REL)
    assert extents[1] == extents.max()  # y was the longest side and stays so (up = +Z)
    source = np.ptp(SQUASHED_V, axis=0)
    np.testing.assert_allclose(extents / extents.max(), source / source.max(), rtol=REL)


def test_default_size_is_500_mm(sphere_obj: Path) -> None:
    extents = np.ptp(load_surface(sphere_obj).vertices, axis=0)
    assert extents.max() == pytest.approx(500.0, rel=REL)


@pytest.mark.parametrize("up", ["+X", "-X", "+Y", "-Y", "+Z", "-Z"])
def test_model_stands_on_z0_centred_in_xy(tmp_path: Path, up: str) -> None:
    path = _write(tmp_path / "squashed.off", SQUASHED_V, SPHERE_F)
    surface = load_surface(path, size_mm=200.0, up=up)
    (x0, y0, z0), (x1, y1, z1) = surface.bounds
    tol = REL * 200.0
    assert abs(z0) <= tol
    assert abs(x0 + x1) / 2 <= tol
    assert abs(y0 + y1) / 2 <= tol
    assert z1 > 0


def _cone_along(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A closed cone whose apex points along ``direction``, placed off the origin."""
    cone = trimesh.creation.cone(radius=1.0, height=3.0, sections=12)
    turn = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], direction)
    vertices = np.asarray(cone.vertices) @ turn[:3, :3].T + [5.0, -7.0, 2.0]
    return vertices, np.asarray(cone.faces, np.int64)


AXES = {
    "+X": [1, 0, 0],
    "-X": [-1, 0, 0],
    "+Y": [0, 1, 0],
    "-Y": [0, -1, 0],
    "+Z": [0, 0, 1],
    "-Z": [0, 0, -1],
}


@pytest.mark.parametrize("up", list(AXES))
def test_up_axis_is_turned_to_plus_z_by_a_proper_rotation(tmp_path: Path, up: str):
    direction = np.array(AXES[up], np.float64)
    vertices, faces = _cone_along(direction)
    assert _signed_volume(vertices, faces) > 0
    path = _write(tmp_path / "cone.obj", vertices, faces, digits=15)
    surface = load_surface(path, size_mm=300.0, up=up)

    rotation, scale = _rotation(surface.transform)
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)  # no mirror
    np.testing.assert_allclose(rotation @ direction, [0, 0, 1], atol=1e-12)
    # right-handed: the images of x and y still span z by the right-hand rule
    np.testing.assert_allclose(
        np.cross(rotation[:, 0], rotation[:, 1]), rotation[:, 2], atol=1e-12
    )
    np.testing.assert_allclose(surface.transform[3], [0, 0, 0, 1])
    # the transform maps the file's coordinates onto the surface's
    np.testing.assert_allclose(
        _sorted_rows(_apply(surface.transform, np.unique(vertices, axis=0))),
        _sorted_rows(surface.vertices),
        atol=REL * 300.0,
    )
    # the apex, farthest along the named axis in the file, is now the top, on the axis
    apex = _apply(surface.transform, vertices[np.argmax(vertices @ direction)])
    assert apex[2] == pytest.approx(surface.bounds[1, 2], rel=REL)
    assert apex[2] == pytest.approx(
        300.0, rel=REL
    )  # the cone is tallest along its axis
    np.testing.assert_allclose(apex[:2], 0, atol=REL * 300.0)
    assert scale == pytest.approx(100.0, rel=REL)  # 3 -> 300 mm
    assert _signed_volume(surface.vertices, surface.faces) > 0  # still outward


def test_up_spellings_give_the_same_surface(sphere_obj: Path) -> None:
    a = load_surface(sphere_obj, up="-y")
    b = load_surface(sphere_obj, up=" -Y ")
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.transform, b.transform)


def test_inward_faces_are_turned_outward(tmp_path: Path, sphere_surface: Surface):
    inside_out = SPHERE_F[:, ::-1]
    assert _signed_volume(SPHERE_V, inside_out) < 0
    path = _write(tmp_path / "inside_out.obj", SPHERE_V, inside_out)
    surface = load_surface(path, size_mm=100.0)
    assert _signed_volume(surface.vertices, surface.faces) > 0
    assert _face_keys(surface) == _face_keys(sphere_surface)
    centre = [0.0, 0.0, 50.0]  # the 100 mm sphere stands on z = 0
    outward = np.einsum(
        "ij,ij->i", surface.face_normals, surface.face_centroids - centre
    )
    assert (outward > 0).all()


def test_outward_mesh_keeps_its_orientation(sphere_obj: Path) -> None:
    surface = load_surface(sphere_obj)
    assert _signed_volume(surface.vertices, surface.faces) > 0


@pytest.mark.parametrize("inside_out", [False, True])
@pytest.mark.parametrize("offset", [1e6, 5e6])
def test_orientation_far_from_the_origin(tmp_path: Path, offset: float, inside_out):
    # a 2-unit sphere at UTM-like coordinates: the signed volume summed about the origin
    # cancels out and used to come out negative, so the loader turned it inside out
    ico = trimesh.creation.icosphere(subdivisions=2)
    faces = np.asarray(ico.faces)[:, ::-1] if inside_out else ico.faces
    path = _write(
        tmp_path / "far.obj", np.asarray(ico.vertices) + offset, faces, digits=17
    )
    surface = load_surface(path, size_mm=100.0)
    assert _signed_volume(surface.vertices, surface.faces) > 0
    centre = [0.0, 0.0, 50.0]
    outward = np.einsum(
        "ij,ij->i", surface.face_normals, surface.face_centroids - centre
    )
    assert (outward > 0).all()


def test_default_model_loads_with_plus_y_up() -> None:
    path = default_model_path()
    assert path.is_file()
    assert path.name == "spot.obj"
    assert DEFAULT_MODEL_UP == "+Y"
    surface = load_surface(None)
    assert surface.name == "spot.obj"
    assert len(surface.faces) == 5856
    assert surface.genus == 0
    rotation, _ = _rotation(surface.transform)
    np.testing.assert_allclose(rotation @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)
    assert np.ptp(surface.vertices, axis=0).max() == pytest.approx(500.0, rel=REL)
    assert abs(surface.bounds[0, 2]) <= REL * 500
    assert _signed_volume(surface.vertices, surface.faces) > 0
    # the same as asking for the file and +Y explicitly
    explicit = load_surface(path, up="+Y")
    np.testing.assert_array_equal(surface.vertices, explicit.vertices)
    # an explicit up wins over the bundled model's default; plain files default to +Z
    for same in (load_surface(None, up="+Z"), load_surface(path)):
        np.testing.assert_allclose(_rotation(same.transform)[0], np.eye(3), atol=1e-12)


def test_bundled_spot_matches_the_shared_copy(meshes_dir: Path) -> None:
    bundled = load_surface(None, size_mm=100.0)
    shared = load_surface(meshes_dir / "spot.obj", size_mm=100.0, up="+Y")
    np.testing.assert_allclose(bundled.vertices, shared.vertices, atol=REL * 100)


# -- errors ----------------------------------------------------------------------------
def _assert_one_line(err: pytest.ExceptionInfo, name: str, *fragments: str) -> str:
    message = str(err.value)
    assert message.startswith(f"{name}: "), message
    assert "\n" not in message, message
    assert "\r" not in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_open_bunny_is_refused_with_the_exact_message(meshes_dir: Path) -> None:
    with pytest.raises(TopologyError) as err:
        load_surface(meshes_dir / "bunny_open.obj")
    assert str(err.value) == (
        "bunny_open.obj: 223 boundary edges in 5 holes; "
        "the surface must be closed - fill the holes first"
    )


def _two_spheres(tmp_path: Path) -> Path:
    vertices = np.vstack([SPHERE_V, SPHERE_V + np.array([40.0, 0, 0])])
    faces = np.vstack([SPHERE_F, SPHERE_F + len(SPHERE_V)])
    return _write(tmp_path / "two_spheres.obj", vertices, faces)


def _two_spheres_crossing(tmp_path: Path) -> Path:
    # radius 8, 10 apart: two parts modelled overlapping and exported unjoined
    vertices = np.vstack([SPHERE_V, SPHERE_V + np.array([10.0, 0, 0])])
    faces = np.vstack([SPHERE_F, SPHERE_F + len(SPHERE_V)])
    return _write(tmp_path / "crossing.obj", vertices, faces)


def _sphere_in_a_sphere(tmp_path: Path) -> Path:
    # a hollow ball: the inner wall (half the size, facing inwards) is a shell of its own
    inner = SPHERE_F[:, ::-1] + len(SPHERE_V)
    vertices = np.vstack([SPHERE_V, 0.5 * SPHERE_V])
    return _write(tmp_path / "hollow.obj", vertices, np.vstack([SPHERE_F, inner]))


def _fin(tmp_path: Path) -> Path:
    # a third triangle on one edge of the closed sphere
    a, b = SPHERE_F[0, :2]
    apex = (SPHERE_V[a] + SPHERE_V[b]) / 2 + [0.0, 0.0, 20.0]
    vertices = np.vstack([SPHERE_V, apex])
    faces = np.vstack([SPHERE_F, [[a, b, len(SPHERE_V)]]])
    return _write(tmp_path / "fin.obj", vertices, faces)


def _kissing_tetras() -> tuple[np.ndarray, np.ndarray]:
    """Two outward tetrahedra, in the + and the - octant, sharing only the origin."""
    v1, f1 = _tetra(np.zeros(3))
    v2, f2 = _tetra(np.array([-1.0, -1.0, -1.0]))
    # the second one's top corner (its vertex 3) is moved to the first one's origin
    f2 = f2 + 4
    f2[f2 == 7] = 0
    return np.vstack([v1, v2[:3]]), np.vstack([f1, f2])


def _tetras_touching(tmp_path: Path) -> Path:
    vertices, faces = _kissing_tetras()
    assert _signed_volume(vertices, faces) > 0
    return _write(tmp_path / "kissing.obj", vertices, faces)


def _one_face_flipped(tmp_path: Path) -> Path:
    faces = SPHERE_F.copy()
    faces[7] = faces[7, ::-1]
    return _write(tmp_path / "flipped.obj", SPHERE_V, faces)


def _projective_plane(tmp_path: Path) -> Path:
    # the six-vertex projective plane: closed, one piece, every edge in two faces,
    # and no winding of its faces agrees across every edge
    rng = np.random.default_rng(3)
    faces = np.array(
        [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5], [0, 5, 1],
         [1, 2, 4], [2, 3, 5], [3, 4, 1], [4, 5, 2], [5, 1, 3]]
    )  # fmt: skip
    return _write_raw(tmp_path / "rp2.obj", rng.normal(size=(6, 3)), faces)


def _write_raw(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _pushed_through(tmp_path: Path) -> Path:
    # the sphere's top cap pushed down through its bottom: closed and consistently
    # oriented, but it crosses itself and bounds no single solid
    vertices = SPHERE_V.copy()
    centre = vertices.mean(axis=0)
    radius = float(np.linalg.norm(vertices - centre, axis=1).max())
    cap = vertices[:, 2] > centre[2] + 0.4 * radius
    vertices[cap, 2] -= 1.8 * radius
    return _write(tmp_path / "pushed.obj", vertices, SPHERE_F)


def _flattened(tmp_path: Path) -> Path:
    # the sphere squashed almost into its equator plane (its two sides 1e-7 of its
    # size apart, more than the welding merges): closed, no volume to speak of
    vertices = SPHERE_V.copy()
    mid = vertices[:, 2].mean()
    vertices[:, 2] = mid + 1e-7 * (vertices[:, 2] - mid)
    return _write(tmp_path / "flat.obj", vertices, SPHERE_F)


TOPOLOGY_ERRORS = [
    pytest.param(
        _pushed_through,
        ["the surface passes through itself", "pairs of faces cross", "boolean union"],
        id="self-crossing",
    ),
    pytest.param(
        _flattened,
        ["the surface encloses no volume", "the surface of a solid"],
        id="flat",
    ),
    pytest.param(
        _two_spheres,
        [
            "2 separate components",
            "they lie apart: keep the largest (320 faces of 640)",
        ],
        id="components",
    ),
    pytest.param(
        _two_spheres_crossing,
        [
            "2 separate components",
            "two of them overlap, as shells that pass through each other do",
            "boolean union",
        ],
        id="components-crossing",
    ),
    pytest.param(
        _sphere_in_a_sphere,
        [
            "2 separate components",
            "one lies inside another (a hollow model's inner wall",
            "keep the outer surface (320 faces of 640)",
        ],
        id="components-nested",
    ),
    pytest.param(
        _fin,
        ["1 edge is shared by more than two faces", "separate the touching sheets"],
        id="edge-in-3-faces",
    ),
    pytest.param(
        _tetras_touching,
        [
            "1 vertex joins surface parts at a single point",
            "split those vertices",
            "join them with a boolean union",
        ],
        id="nonmanifold-vertex",
    ),
    pytest.param(
        _projective_plane,
        ["not consistently oriented (", "re-orient the faces consistently"],
        id="not-orientable",
    ),
]


@pytest.mark.parametrize(("make", "fragments"), TOPOLOGY_ERRORS)
def test_topology_errors_are_one_line(tmp_path: Path, make, fragments) -> None:
    path = make(tmp_path)
    with pytest.raises(TopologyError) as err:
        load_surface(path)
    _assert_one_line(err, path.name, *fragments)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.obj"
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    assert not isinstance(err.value, TopologyError)
    _assert_one_line(err, "nowhere.obj", "no such file", str(path), "check the path")


@pytest.mark.parametrize("name", ["folder.obj", "models"])
def test_a_folder_is_not_a_file(tmp_path: Path, name: str) -> None:
    (tmp_path / name).mkdir()
    with pytest.raises(InvalidInputError) as err:
        load_surface(tmp_path / name)
    _assert_one_line(err, name, "is a folder")  # not "unknown mesh type ''"


@pytest.mark.parametrize("name", ["model.xyz", "model.3mf", "model", "model.obj.bak"])
def test_unknown_suffix(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(b"PK\x03\x04 a zip archive, as 3MF and GLB-like files are")
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    _assert_one_line(
        err,
        name,
        "unknown mesh type",
        "contents are none of them either",
        "export it as one of .stl, .obj, .ply, .off",
    )
    assert SUPPORTED_SUFFIXES == (".stl", ".obj", ".ply", ".off")


@pytest.mark.parametrize("name", ["model", "model.obj.bak", "scan.dat"])
def test_an_unknown_ending_is_read_by_its_contents(tmp_path: Path, name: str) -> None:
    # an icosphere as OBJ, and as a binary STL, under names that say neither
    import trimesh

    tetra = trimesh.creation.icosphere(subdivisions=1)
    for kind in ("obj", "stl"):
        path = tmp_path / f"{kind}-{name}"
        path.write_bytes(
            tetra.export(file_type=kind).encode()
            if kind == "obj"
            else tetra.export(file_type="stl")
        )
        surface = load_surface(path, size_mm=100.0)
        assert len(surface.faces) == len(tetra.faces)


UNREADABLE = [
    ("empty.stl", b""),
    ("empty.obj", b""),
    ("empty.ply", b""),
    ("empty.off", b""),
    ("garbage.stl", b"hello world\x00\x01 not a mesh at all"),
    ("garbage.obj", b"lorem ipsum dolor\nsit amet\n"),
    ("garbage.ply", b"ply\n\x86\x00\xffjunk"),
    ("garbage.off", b"OFF\nthree two one\n"),
    (
        "bad_ascii.stl",
        b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 1 2\nendloop\n",
    ),
    ("points_only.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
    ("bad_index.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99\n"),
]


@pytest.mark.parametrize(("name", "data"), UNREADABLE, ids=[u[0] for u in UNREADABLE])
def test_empty_or_garbage_files(tmp_path: Path, name: str, data: bytes) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    _assert_one_line(err, name, "STL, OBJ, PLY or OFF")


PLY_HEAD = (
    b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
    b"property float z\nelement face 4\nproperty list uchar int vertex_indices\n"
    b"end_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
)
TETRA_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
BAD_INDICES = [
    ("high.obj", TETRA_OBJ + b"f 1 3 2\nf 1 2 9\nf 1 4 3\nf 2 3 4\n", "line 6", "9"),
    ("zero.obj", TETRA_OBJ + b"f 1 3 2\nf 1 2 4\nf 0 4 3\nf 2 3 4\n", "line 7", "0"),
    # -4 is fine on line 5, but a face before the fourth vertex cannot reach back 4
    ("back.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -4\nv 0 0 1\n", "line 4", "-4"),
    (
        "high.ply",
        PLY_HEAD + b"3 0 2 1\n3 0 1 9\n3 0 3 2\n3 1 2 3\n",
        "face 2 of 4",
        "9",
    ),
]


@pytest.mark.parametrize(
    ("name", "data", "where", "index"), BAD_INDICES, ids=[b[0] for b in BAD_INDICES]
)
def test_a_face_index_out_of_range_is_named_with_its_line(
    tmp_path: Path, name: str, data: bytes, where: str, index: str
) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    _assert_one_line(err, name, where, f"vertex {index},", "STL, OBJ, PLY or OFF")


def test_truncated_binary_files(tmp_path: Path) -> None:
    for name in ("cut.stl", "cut.ply"):
        full = _write(
            tmp_path / f"full{Path(name).suffix}", SPHERE_V, SPHERE_F
        ).read_bytes()
        path = tmp_path / name
        path.write_bytes(full[: len(full) // 2])
        with pytest.raises(InvalidInputError) as err:
            load_surface(path)
        _assert_one_line(err, name, "STL, OBJ, PLY or OFF")


@pytest.mark.parametrize(
    "damage",
    [
        lambda b: b + bytes(10),  # padding after the last facet
        lambda b: b[:80] + bytes(4) + b[84:],  # the header's count left at 0
    ],
    ids=["trailing-bytes", "count-zero"],
)
def test_a_binary_stl_with_a_wrong_count_or_padding_reads_its_facets(
    tmp_path: Path, damage
) -> None:
    # both were "the file holds no triangles": trimesh fell back to ASCII
    full = _write(tmp_path / "full.stl", SPHERE_V, SPHERE_F).read_bytes()
    path = tmp_path / "odd.stl"
    path.write_bytes(damage(full))
    expected = load_surface(tmp_path / "full.stl")
    surface = load_surface(path)
    assert len(surface.faces) == len(SPHERE_F)
    np.testing.assert_allclose(surface.vertices, expected.vertices)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off", ".stl"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_coordinates(tmp_path: Path, suffix: str, bad: float) -> None:
    vertices = SPHERE_V.copy()
    vertices[5, 1] = bad
    with np.errstate(invalid="ignore"):  # trimesh computes normals while exporting
        path = _write(tmp_path / f"nan{suffix}", vertices, SPHERE_F)
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    _assert_one_line(err, path.name, "NaN or infinite", "repair")
    if suffix != ".stl":  # an STL repeats the vertex in every facet that has it
        assert "1 vertex has NaN" in str(err.value)


def test_a_pipe_is_not_taken_for_a_missing_file(tmp_path: Path) -> None:
    import os

    fifo = tmp_path / "model.obj"
    os.mkfifo(fifo)
    with pytest.raises(InvalidInputError) as err:
        load_surface(fifo)
    _assert_one_line(err, "model.obj", "not a regular file", "a pipe or a device")


@pytest.mark.parametrize("scale", [1e16, 1e300])
def test_coordinates_beyond_any_model_are_refused_in_one_line(
    tmp_path: Path, scale: float, capfd
) -> None:
    # at 1e300 the volume test overflowed: numpy warnings, then a bare OverflowError
    path = _write(tmp_path / "huge.obj", SPHERE_V * scale, SPHERE_F)
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    _assert_one_line(err, path.name, "coordinates up to", "damaged")
    assert "Warning" not in capfd.readouterr().err


def test_a_large_model_in_range_still_reads(tmp_path: Path) -> None:
    path = _write(tmp_path / "large.obj", SPHERE_V * 1e9, SPHERE_F)
    assert np.ptp(load_surface(path, size_mm=100.0).vertices, axis=0).max() == (
        pytest.approx(100.0)
    )


@pytest.mark.parametrize("size_mm", [0.0, -1.0, -0.0, float("nan"), float("inf")])
def test_size_must_be_positive(sphere_obj: Path, size_mm: float) -> None:
    with pytest.raises(InvalidInputError) as err:
        load_surface(sphere_obj, size_mm=size_mm)
    _assert_one_line(
        err, "sphere.obj", f"size_mm = {size_mm}", "must be a length > 0 mm"
    )


def test_size_is_checked_before_the_file_is_read(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="size_mm"):
        load_surface(tmp_path / "nowhere.obj", size_mm=-5)


@pytest.mark.parametrize("up", ["+W", "", "  ", "xy", "+-x", "--z", "z+", "up", "1"])
def test_bad_up_axis(sphere_obj: Path, up: str) -> None:
    with pytest.raises(InvalidInputError) as err:
        load_surface(sphere_obj, up=up)
    _assert_one_line(err, "sphere.obj", repr(up), "+X, -X, +Y, -Y, +Z, -Z")


def test_errors_keep_except_valueerror_working(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such file"):
        load_surface(tmp_path / "nowhere.stl")
    assert issubclass(TopologyError, InvalidInputError)
    assert issubclass(InvalidInputError, FabkitError)


def test_check_closed_manifold_needs_four_faces() -> None:
    v, f = _tetra(np.zeros(3))
    check_closed_manifold(v, f, "tetra.obj")  # the smallest closed surface passes
    with pytest.raises(TopologyError, match=r"^tri\.obj: 3 faces"):
        check_closed_manifold(v, f[:3], "tri.obj")


# -- parse_axis ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("+x", [1, 0, 0]),
        ("X", [1, 0, 0]),
        ("-x", [-1, 0, 0]),
        (" y ", [0, 1, 0]),
        ("-Y", [0, -1, 0]),
        ("+Z", [0, 0, 1]),
        ("-Z", [0, 0, -1]),
        ("\tz\n", [0, 0, 1]),
    ],
)
def test_parse_axis(text: str, expected: list[int]) -> None:
    axis = parse_axis(text)
    assert axis.dtype == np.float64
    assert axis.tolist() == expected


@pytest.mark.parametrize(
    "text", ["", "w", "+", "-", "xy", "++x", "+-y", "--z", "x-", "+ x"]
)
def test_parse_axis_rejects(text: str) -> None:
    with pytest.raises(
        InvalidInputError, match=r"is not one of \+X, -X, \+Y, -Y, \+Z, -Z"
    ):
        parse_axis(text)


# -- describe_topology on hand-made meshes ---------------------------------------------
def _topology(faces, vertices=CUBE_V) -> dict[str, int]:
    return describe_topology(np.asarray(vertices), np.asarray(faces, np.int64))


def test_closed_cube_is_clean() -> None:
    assert _signed_volume(CUBE_V, CUBE_F) == pytest.approx(1.0)
    assert _topology(CUBE_F) == CLEAN
    check_closed_manifold(CUBE_V, CUBE_F, "cube")


@pytest.mark.parametrize(
    ("faces", "boundary_edges", "holes", "unused"),
    [
        # one triangle missing: its 3 edges are now used once
        pytest.param(CUBE_F[1:], 3, 1, 0, id="1-triangle"),
        # one square missing: its 4 sides are boundary, its diagonal is gone
        pytest.param(_cube_faces([1, 2, 3, 4, 5]), 4, 1, 0, id="1-square"),
        # two adjacent squares missing: 8 sides, the shared one unused -> one loop of 6
        pytest.param(_cube_faces([1, 3, 4, 5]), 6, 1, 0, id="2-adjacent-squares"),
        # two opposite squares missing: a tube with two loops of 4
        pytest.param(_cube_faces([2, 3, 4, 5]), 8, 2, 0, id="2-opposite-squares"),
        # a single square left: 4 boundary edges, the other 4 vertices unused
        pytest.param(_cube_faces([0]), 4, 1, 4, id="only-1-square"),
        # a single triangle left
        pytest.param(CUBE_F[:1], 3, 1, 5, id="only-1-triangle"),
    ],
)
def test_open_cube_counts(faces, boundary_edges, holes, unused) -> None:
    t = _topology(faces)
    assert t == {
        **CLEAN,
        "boundary_edges": boundary_edges,
        "holes": holes,
        "unused_vertices": unused,
    }
    if len(faces) >= 4:  # fewer faces are refused for that first
        edges = "edge" if boundary_edges == 1 else "edges"
        in_holes = "1 hole" if holes == 1 else f"{holes} holes"
        expected = f"^open_cube.obj: {boundary_edges} boundary {edges} in {in_holes};"
        with pytest.raises(TopologyError, match=expected):
            check_closed_manifold(CUBE_V, faces, "open_cube.obj")


def test_two_missing_triangles_sharing_one_vertex() -> None:
    # bottom face 0 = (0, 3, 2) and left face 8 = (0, 4, 7) meet only at vertex 0: the
    # remaining faces around vertex 0 split into two fans
    faces = np.delete(CUBE_F, [0, 8], axis=0)
    t = _topology(faces)
    assert t["boundary_edges"] == 6
    assert t["nonmanifold_vertices"] == 1
    assert t["components"] == 1
    assert t["nonmanifold_edges"] == t["flipped_edges"] == 0


@pytest.mark.parametrize("flipped", [[7], [0, 3, 50, 51, 52], list(range(0, 80, 2))])
def test_faces_wound_against_their_neighbours_are_turned_to_agree(
    tmp_path: Path, flipped, sphere_surface: Surface, caplog
) -> None:
    # some CAD exports and hand edits: refused before, though only one way round
    # closes the surface
    faces = SPHERE_F.copy()
    faces[flipped] = faces[flipped][:, ::-1]
    with caplog.at_level("WARNING"):
        surface = load_surface(
            _write_raw(tmp_path / "mixed.obj", SPHERE_V, faces), size_mm=100.0
        )
    assert f"{len(flipped)} faces were wound against their neighbours" in caplog.text
    assert describe_topology(surface.vertices, surface.faces)["flipped_edges"] == 0
    expected = _signed_volume(sphere_surface.vertices, sphere_surface.faces)
    assert _signed_volume(surface.vertices, surface.faces) == pytest.approx(expected)
    assert expected > 0


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_a_gzip_mesh_is_read_unpacked(
    tmp_path: Path, suffix: str, sphere_surface
) -> None:
    import gzip

    plain = _write(tmp_path / f"sphere{suffix}", SPHERE_V, SPHERE_F)
    packed = tmp_path / f"sphere{suffix}.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    surface = load_surface(packed, size_mm=100.0)
    np.testing.assert_allclose(surface.vertices, sphere_surface.vertices, atol=1e-9)
    damaged = tmp_path / f"cut{suffix}.gz"
    damaged.write_bytes(packed.read_bytes()[:40])
    with pytest.raises(InvalidInputError) as err:
        load_surface(damaged)
    _assert_one_line(err, damaged.name, "a gzip file that does not unpack")


@pytest.mark.parametrize("speck", ["triangle", "closed"])
def test_a_stray_speck_apart_from_the_surface_is_dropped(
    tmp_path: Path, speck: str, sphere_surface: Surface, caplog
) -> None:
    # a scan's floating speck: a lone triangle was refused as "a hole: fill it"
    far = SPHERE_V.max(axis=0) * 3
    if speck == "triangle":
        extra_v = far + np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0]])
        extra_f = np.array([[0, 1, 2]])
    else:  # a closed tetrahedron, far smaller than the model
        extra_v, extra_f = _tetra(far)
        extra_v = far + 0.01 * (extra_v - far)
    vertices = np.vstack([SPHERE_V, extra_v])
    faces = np.vstack([SPHERE_F, extra_f + len(SPHERE_V)])
    with caplog.at_level("WARNING"):
        surface = load_surface(
            _write_raw(tmp_path / "speck.obj", vertices, faces), size_mm=100.0
        )
    assert "dropped 1 stray piece apart from the surface" in caplog.text
    assert len(surface.faces) == len(SPHERE_F)
    assert surface.genus == 0  # its corners went with it
    np.testing.assert_allclose(
        np.ptp(surface.vertices, axis=0), np.ptp(sphere_surface.vertices, axis=0)
    )


def test_a_face_given_twice_is_dropped(tmp_path: Path, sphere_surface: Surface) -> None:
    # its edges looked shared by four faces: refused as "touching sheets"
    faces = np.vstack([SPHERE_F, SPHERE_F[[5, 9, 9]], SPHERE_F[[2]][:, [1, 2, 0]]])
    surface = load_surface(
        _write_raw(tmp_path / "twice.obj", SPHERE_V, faces), size_mm=100.0
    )
    assert len(surface.faces) == len(SPHERE_F)
    expected = _signed_volume(sphere_surface.vertices, sphere_surface.faces)
    assert _signed_volume(surface.vertices, surface.faces) == pytest.approx(expected)


def test_flipped_face_counts_its_three_edges() -> None:
    faces = CUBE_F.copy()
    faces[4] = faces[4, ::-1]
    assert _topology(faces) == {**CLEAN, "flipped_edges": 3}


def test_fin_on_an_edge_is_a_nonmanifold_edge() -> None:
    vertices = np.vstack([CUBE_V, [[0.5, -1.0, -1.0]]])
    faces = np.vstack([CUBE_F, [[0, 1, 8]]])  # a third face on the edge 0-1
    t = _topology(faces, vertices)
    assert t["nonmanifold_edges"] == 1
    assert t["boundary_edges"] == 2  # the fin's two free sides
    assert t["components"] == 1


def test_two_cubes_and_a_loose_vertex() -> None:
    vertices = np.vstack([CUBE_V, CUBE_V + 3.0, [[9.0, 9.0, 9.0]]])
    faces = np.vstack([CUBE_F, CUBE_F + 8])
    assert _topology(faces, vertices) == {
        **CLEAN,
        "components": 2,
        "unused_vertices": 1,
    }


def test_tetrahedra_touching_at_a_vertex() -> None:
    vertices, faces = _kissing_tetras()
    t = _topology(faces, vertices)
    assert t == {**CLEAN, "nonmanifold_vertices": 1, "components": 2}


def test_no_faces() -> None:
    t = _topology(np.zeros((0, 3), np.int64))
    assert t == {**CLEAN, "components": 0, "unused_vertices": 8}


# -- subdivide -------------------------------------------------------------------------
def _assert_adjacency_consistent(surface: Surface) -> None:
    adjacency = surface.face_adjacency
    half_edges = surface.half_edges
    m = len(surface.faces)
    assert adjacency.shape == (m, 3)
    assert adjacency.min() >= 0
    assert adjacency.max() < m
    assert (adjacency != np.arange(m)[:, None]).all()
    # the neighbour g across half-edge (a, b) of face f holds the twin (b, a) exactly
    # once, and g's neighbour across that twin is f again
    neighbour_edges = half_edges[adjacency]  # (m, 3, 3, 2)
    twin = half_edges[:, :, None, ::-1]  # (m, 3, 1, 2)
    match = (neighbour_edges == twin).all(axis=3)  # (m, 3, 3)
    assert (match.sum(axis=2) == 1).all()
    slot = match.argmax(axis=2)
    back = adjacency[adjacency, slot]
    np.testing.assert_array_equal(back, np.broadcast_to(np.arange(m)[:, None], (m, 3)))


@pytest.mark.parametrize("which", ["sphere", "cube", "torus"])
def test_subdivide(which: str, sphere_surface: Surface) -> None:
    if which == "sphere":
        surface = sphere_surface
    elif which == "cube":
        surface = Surface(vertices=CUBE_V, faces=CUBE_F, name="cube")
    else:
        torus = trimesh.creation.torus(1.0, 0.4, major_sections=10, minor_sections=6)
        surface = Surface(vertices=torus.vertices, faces=torus.faces, name="torus")
    _assert_adjacency_consistent(surface)
    finer = subdivide(surface)
    n_edges = 3 * len(surface.faces) // 2
    assert len(finer.faces) == 4 * len(surface.faces)
    assert (
        len(finer.vertices) == len(surface.vertices) + n_edges
    )  # one per edge midpoint
    assert finer.area == pytest.approx(surface.area, rel=1e-12)
    assert _signed_volume(finer.vertices, finer.faces) == pytest.approx(
        _signed_volume(surface.vertices, surface.faces), rel=1e-12
    )
    assert finer.euler_characteristic == surface.euler_characteristic
    assert finer.genus == surface.genus == (1 if which == "torus" else 0)
    assert describe_topology(finer.vertices, finer.faces) == CLEAN
    _assert_adjacency_consistent(finer)
    assert finer.name == surface.name
    np.testing.assert_array_equal(finer.transform, surface.transform)
    np.testing.assert_allclose(
        finer.bounds, surface.bounds, atol=1e-12 * surface.diagonal
    )


def test_subdivide_twice() -> None:
    surface = subdivide(subdivide(Surface(vertices=CUBE_V, faces=CUBE_F)))
    assert len(surface.faces) == 16 * 12
    assert surface.area == pytest.approx(6.0, rel=1e-12)
    assert surface.euler_characteristic == 2


# -- Surface ---------------------------------------------------------------------------
def test_surface_freezes_its_arrays() -> None:
    vertices, faces = CUBE_V.copy(), CUBE_F.copy()
    surface = Surface(vertices=vertices, faces=faces, name="cube")
    for array in (surface.vertices, surface.faces, surface.transform):
        assert not array.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            array[0, 0] = 7
    # the inputs were copied: changing them later leaves the surface alone
    vertices[0, 0] = 99.0
    faces[0, 0] = 5
    assert surface.vertices[0, 0] == 0.0
    assert surface.faces[0, 0] == 0
    assert surface.vertices.dtype == np.float64
    assert surface.faces.dtype == np.int64
    np.testing.assert_array_equal(surface.transform, np.eye(4))


def test_surface_fields_cannot_be_reassigned() -> None:
    surface = Surface(vertices=CUBE_V, faces=CUBE_F)
    with pytest.raises(AttributeError):
        surface.vertices = CUBE_V  # type: ignore[misc]


def test_loaded_surface_is_frozen(sphere_surface: Surface) -> None:
    with pytest.raises(ValueError, match="read-only"):
        sphere_surface.vertices[:, 2] += 1.0
    with pytest.raises(ValueError, match="read-only"):
        sphere_surface.transform[0, 3] = 1.0


@pytest.mark.parametrize(
    "fields",
    [
        pytest.param({"vertices": np.zeros((8, 2))}, id="vertices-n2"),
        pytest.param({"vertices": np.zeros(24)}, id="vertices-1d"),
        pytest.param({"vertices": np.zeros((2, 4, 3))}, id="vertices-3d"),
        pytest.param({"faces": np.zeros((12, 4), np.int64)}, id="faces-m4"),
        pytest.param({"faces": np.arange(36)}, id="faces-1d"),
        pytest.param({"faces": CUBE_F + 1}, id="faces-out-of-range"),
        pytest.param({"faces": CUBE_F - 1}, id="faces-negative"),
        pytest.param({"transform": np.eye(3)}, id="transform-3x3"),
        pytest.param({"transform": np.eye(4)[:3]}, id="transform-3x4"),
        pytest.param({"transform": np.eye(5, 4)}, id="transform-5x4"),
        pytest.param({"transform": np.zeros(16)}, id="transform-flat"),
    ],
)
def test_surface_rejects_wrong_shapes(fields: dict) -> None:
    kwargs = {"vertices": CUBE_V, "faces": CUBE_F, **fields}
    with pytest.raises(InvalidInputError):
        Surface(**kwargs)


def test_surface_geometry_of_the_unit_cube() -> None:
    surface = Surface(vertices=CUBE_V, faces=CUBE_F, name="cube")
    assert surface.area == pytest.approx(6.0)
    np.testing.assert_allclose(surface.face_areas, 0.5)
    np.testing.assert_array_equal(surface.bounds, [[0, 0, 0], [1, 1, 1]])
    assert surface.diagonal == pytest.approx(np.sqrt(3))
    outward = np.einsum("ij,ij->i", surface.face_normals, surface.face_centroids - 0.5)
    assert (outward > 0).all()
    np.testing.assert_allclose(np.linalg.norm(surface.face_normals, axis=1), 1.0)
    assert surface.corners.shape == (12, 3, 3)
    assert surface.euler_characteristic == 2
    assert surface.genus == 0
    # vertex_faces lists exactly the faces that use each vertex
    fans = surface.vertex_faces
    for v in range(8):
        listed = sorted(int(f) for f in fans[v] if f >= 0)
        using = np.flatnonzero((v == CUBE_F).any(axis=1)).tolist()
        assert listed == sorted(using)


def test_face_adjacency_needs_a_closed_surface() -> None:
    surface = Surface(vertices=CUBE_V, faces=CUBE_F[2:], name="open_cube")
    with pytest.raises(TopologyError, match=r"^open_cube: 4 half-edges have no twin"):
        _ = surface.face_adjacency


def _obj_text(vertices, faces) -> str:
    return "".join(
        f"v {float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in vertices
    ) + "".join("f " + " ".join(str(i + 1) for i in f) + "\n" for f in faces)


@pytest.mark.parametrize(
    ("name", "make"),
    [
        ("tabs.obj", lambda t: t.replace(" ", "\t").encode()),
        ("bom.obj", lambda t: codecs.BOM_UTF8 + t.encode()),
        (
            "crlf-bom-tabs.obj",
            lambda t: (
                codecs.BOM_UTF8 + t.replace(" ", "\t").replace("\n", "\r\n").encode()
            ),
        ),
    ],
)
def test_obj_with_tabs_or_a_byte_order_mark_reads_the_same(tmp_path, name, make):
    path = tmp_path / name
    path.write_bytes(make(_obj_text(SPHERE_V, SPHERE_F)))
    reference = load_surface(_write(tmp_path / "plain.obj", SPHERE_V, SPHERE_F))
    got = load_surface(path)
    assert _face_keys(got) == _face_keys(reference)


@pytest.mark.parametrize(
    ("written", "named"),
    [(".stl", ".obj"), (".obj", ".stl"), (".ply", ".off"), (".off", ".stl")],
)
def test_a_file_is_read_by_its_contents_when_its_suffix_is_wrong(
    tmp_path, written, named, caplog
):
    real = _write(tmp_path / f"real{written}", SPHERE_V, SPHERE_F)
    wrong = tmp_path / f"model{named}"
    wrong.write_bytes(real.read_bytes())
    with caplog.at_level("INFO", logger="fabkit.geometry.mesh"):
        got = load_surface(wrong)
    assert _face_keys(got) == _face_keys(load_surface(real))
    assert (
        f"the contents are {written[1:].upper()}, not {named[1:].upper()}"
        in caplog.text
    )


def test_a_flat_triangle_in_a_split_edge_is_mended_not_opened(tmp_path):
    # an edge split on one side only and the slit filled with a flat triangle, as
    # mesh repair tools leave it: dropping that triangle alone would open the surface
    vertices = np.asarray(SPHERE_V, float)
    faces = [list(f) for f in np.asarray(SPHERE_F)]
    a, b, c = faces[0]
    m = len(vertices)
    vertices = np.vstack([vertices, 0.5 * (vertices[a] + vertices[b])])
    faces[0] = [a, m, c]
    faces += [[m, b, c], [b, m, a]]  # the second half, and the flat cap
    path = _write(tmp_path / "split.obj", vertices, faces)
    got = load_surface(path)
    assert len(got.faces) == len(SPHERE_F) + 2  # both neighbours of the edge split
    reference = load_surface(_write(tmp_path / "plain.obj", SPHERE_V, SPHERE_F))
    assert got.area == pytest.approx(reference.area, rel=1e-9)


def test_a_surface_that_collapses_on_welding_says_so(tmp_path):
    vertices = np.asarray(SPHERE_V, float).copy()
    vertices[:, 1:] = 0.0  # every corner on one line: no face keeps an area
    path = _write(tmp_path / "flat.obj", vertices, SPHERE_F)
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    _assert_one_line(err, "flat.obj", f"{N_FACES} faces, but", "degenerate")


def test_a_mesh_read_again_is_not_parsed_again_but_a_changed_one_is(
    tmp_path, monkeypatch
):
    import fabkit.geometry.mesh as mesh_module

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    path = tmp_path / "box.stl"
    box.export(path)
    reads = []
    real_read = mesh_module._read
    monkeypatch.setattr(mesh_module, "_read", lambda p: reads.append(p) or real_read(p))
    first = load_surface(path, size_mm=300)
    again = load_surface(path, size_mm=600, up="+Y")  # other size and up: no re-read
    assert len(reads) == 1
    assert np.ptp(first.vertices, axis=0).max() == pytest.approx(300)
    assert np.ptp(again.vertices, axis=0).max() == pytest.approx(600)
    # its y (2 of the longest 3) is up now
    assert np.ptp(again.vertices, axis=0)[2] == pytest.approx(400)
    # the same number of bytes, other content (a wider box): read again
    box.apply_scale((2.0, 1.0, 1.0))
    box.export(path)
    wider = load_surface(path, size_mm=300)
    assert len(reads) == 2
    assert np.ptp(wider.vertices, axis=0)[0] == pytest.approx(300 * 2 / 3)


def test_a_small_fold_is_let_be_and_a_valid_surface_has_no_crossing(tmp_path: Path):
    from fabkit.geometry.crossing import crossing_faces

    assert len(crossing_faces(SPHERE_V, SPHERE_F)) == 0
    # one vertex pulled through the opposite side of its own small neighbourhood:
    # a few faces cross, within what CROSSING_FACES lets be
    vertices = SPHERE_V.copy()
    k = int(np.argmax(vertices[:, 2]))
    centre = vertices.mean(axis=0)
    vertices[k] = centre + 0.9 * (vertices[k] - centre)  # a dent, no crossing
    assert len(crossing_faces(vertices, SPHERE_F)) == 0
    load_surface(_write(tmp_path / "dent.obj", vertices, SPHERE_F))


def test_a_binary_stl_cut_short_says_so(tmp_path: Path) -> None:
    whole = tmp_path / "whole.stl"
    trimesh.Trimesh(SPHERE_V, SPHERE_F).export(whole)  # binary
    data = whole.read_bytes()
    cut = tmp_path / "cut.stl"
    cut.write_bytes(data[: 84 + 50 * 10 + 7])  # ten facets and a bit of the next
    with pytest.raises(InvalidInputError) as err:
        load_surface(cut)
    _assert_one_line(
        err, "cut.stl", f"promises {len(SPHERE_F)} triangles", "hold 10", "cut short"
    )


def test_the_crossing_check_gives_up_on_huge_fans_and_says_so(monkeypatch, caplog):
    import logging

    from fabkit.geometry import crossing

    cylinder = trimesh.creation.cylinder(radius=1.0, height=0.05, sections=64)
    v, f = np.asarray(cylinder.vertices), np.asarray(cylinder.faces)
    assert len(crossing.crossing_faces(v, f)) == 0  # checked: 64-face fans are fine
    monkeypatch.setattr(crossing, "_PAIR_BUDGET", 100)
    with caplog.at_level(logging.INFO, logger="fabkit.geometry.crossing"):
        assert len(crossing.crossing_faces(v, f)) == 0
    assert "crossing check skipped" in caplog.text


def test_stl_files_cut_short_are_named_so(tmp_path: Path) -> None:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    # ASCII, stopped in the middle of a facet: it was "holds no triangles"
    text = sphere.export(file_type="stl_ascii")
    cut = tmp_path / "ascii.stl"
    cut.write_text(text[: len(text) // 2])
    with pytest.raises(InvalidInputError) as err:
        load_surface(cut)
    _assert_one_line(err, "ascii.stl", "an ASCII STL", "it is cut short")
    # binary, with a header that starts with "solid" as some exporters write it
    data = bytearray(sphere.export(file_type="stl"))
    data[:5] = b"solid"
    cut = tmp_path / "binary.stl"
    cut.write_bytes(bytes(data[:5000]))
    with pytest.raises(InvalidInputError) as err:
        load_surface(cut)
    _assert_one_line(
        err, "binary.stl", f"promises {len(sphere.faces)} triangles", "cut short"
    )


def test_an_inside_out_mesh_is_turned_with_a_word(tmp_path: Path, caplog) -> None:
    import logging

    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    sphere.invert()
    path = tmp_path / "inside-out.stl"
    sphere.export(path)
    with caplog.at_level(logging.WARNING, logger="fabkit"):
        surface = load_surface(path, size_mm=100.0)
    assert any(
        "faces point inward; turned them outward" in r.message for r in caplog.records
    )
    v, f = surface.vertices, surface.faces
    volume = (
        np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    )
    assert volume > 0


def test_faces_in_one_plane_far_apart_do_not_cross(tmp_path: Path):
    # a coarse torus turned so that two of its faces, 0.93 apart, lie in one plane to
    # 1e-8 once read back from an 8-decimal OBJ: the line where their planes "meet"
    # was rounding, and 6 such pairs were called crossing (found by hypothesis)
    from fabkit.geometry.crossing import crossing_faces

    torus = trimesh.creation.torus(2.0, 0.7, major_sections=12, minor_sections=6)
    turn = np.array(
        [[-1.0, 0.0, 0.0], [0.0, 0.8186398, 0.5743073], [0.0, 0.5743073, -0.8186398]]
    )
    path = tmp_path / "torus.obj"
    placed = 2.0 * np.asarray(torus.vertices) @ turn.T
    trimesh.Trimesh(placed, torus.faces, process=False).export(str(path))
    raw = trimesh.load(str(path), force="mesh", process=False)
    assert len(crossing_faces(np.asarray(raw.vertices), np.asarray(raw.faces))) == 0
    assert load_surface(path, size_mm=1.0, up="-X").genus == 1
    # two faces that do pass through each other at a small angle still count
    v = np.array(
        [
            [0, 0, 0],
            [2, 0, 0],
            [0, 2, 0],
            [0.5, 0.5, -0.01],
            [0.5, 0.6, 0.01],
            [1.2, 0.5, 0.01],
        ]
    )
    assert len(crossing_faces(v, np.array([[0, 1, 2], [3, 4, 5]]))) == 1


def test_a_file_of_many_equal_parts_is_several_components_not_debris(
    tmp_path: Path,
) -> None:
    # 120 equal spheres: each under 1 % of the area, so all but one were dropped as
    # debris, and a whole job was made of 1/120 of the model with exit 0
    ball = trimesh.creation.icosphere(subdivisions=1)
    shifts = 3.0 * np.c_[np.arange(120) % 12, np.arange(120) // 12, np.zeros(120)]
    parts = [ball.vertices + shift for shift in shifts]
    vertices = np.vstack(parts)
    faces = np.vstack([ball.faces + k * len(ball.vertices) for k in range(120)])
    with pytest.raises(TopologyError) as err:
        load_surface(_write_raw(tmp_path / "many.obj", vertices, faces))
    _assert_one_line(err, "many.obj", "120 separate components")


def test_an_ascii_stl_in_capitals_is_read(tmp_path: Path, sphere_surface: Surface):
    # SOLID / FACET NORMAL / VERTEX: some exporters write them so; it was refused as
    # "a binary STL ... cut short"
    lines = ["SOLID BALL"]
    for tri in SPHERE_F:
        lines += ["  FACET NORMAL 0 0 0", "    OUTER LOOP"]
        lines += [f"      VERTEX {x:.9f} {y:.9f} {z:.9f}" for x, y, z in SPHERE_V[tri]]
        lines += ["    ENDLOOP", "  ENDFACET"]
    path = tmp_path / "ball.stl"
    path.write_text("\n".join([*lines, "ENDSOLID BALL"]) + "\n")
    surface = load_surface(path, size_mm=100.0)
    assert len(surface.faces) == len(SPHERE_F)
    np.testing.assert_allclose(
        np.ptp(surface.vertices, axis=0), np.ptp(sphere_surface.vertices, axis=0)
    )


def test_t_junction_cracks_are_closed_and_a_real_hole_is_still_one(
    tmp_path: Path, caplog
) -> None:
    # one triangle split in four at its edge mid-points, its neighbours not: closed,
    # but its six half edges and the three long edges across matched nothing, and
    # the file was refused as "9 boundary edges in 1 hole ... fill the holes"
    ball = trimesh.creation.icosphere(subdivisions=1)
    v = ball.vertices.copy()
    a, b, c = ball.faces[0]
    mids = np.array([(v[a] + v[b]) / 2, (v[b] + v[c]) / 2, (v[c] + v[a]) / 2])
    m_ab, m_bc, m_ca = len(v), len(v) + 1, len(v) + 2
    vertices = np.vstack([v, mids])
    split = [[a, m_ab, m_ca], [m_ab, b, m_bc], [m_ca, m_bc, c], [m_ab, m_bc, m_ca]]
    faces = np.vstack([ball.faces[1:], split])
    with caplog.at_level("WARNING"):
        surface = load_surface(_write_raw(tmp_path / "t.obj", vertices, faces))
    assert "closed 9 boundary edges at T-junctions" in caplog.text
    assert surface.genus == 0
    check_closed_manifold(surface.vertices, surface.faces, "t.obj")
    # the area is the sphere's: nothing added, nothing left out
    scale = np.ptp(surface.vertices, axis=0).max() / np.ptp(vertices, axis=0).max()
    area = trimesh.Trimesh(surface.vertices, surface.faces).area
    assert area == pytest.approx(ball.area * scale**2, rel=1e-9)
    # with a face gone as well, the crack is no longer all there is: a hole
    with pytest.raises(TopologyError, match="hole"):
        load_surface(_write_raw(tmp_path / "holed.obj", vertices, faces[1:]))


def test_sites_that_would_subdivide_past_the_cap_are_refused_with_the_most_there_can_be(
    tmp_path: Path, monkeypatch, sphere_obj: Path
) -> None:
    # the cap was on the triangles needed, not on the count after subdividing (up to
    # 4 times more): 1280 triangles and 50000 sites were let through to 21M, ~20 GB
    from fabkit.geometry import cvt

    surface = load_surface(sphere_obj)
    monkeypatch.setattr(cvt, "MAX_TRIANGLES", 40 * len(surface.faces))
    per_cell = cvt.CVTOptions().min_faces_per_cell
    sites = 20 * len(surface.faces) // per_cell  # needs 20x: 64x once subdivided
    with pytest.raises(InvalidInputError) as err:
        cvt.run_cvt(surface, cvt.CVTOptions(n_sites=sites))
    most = 16 * len(surface.faces) // per_cell
    _assert_one_line(
        err, surface.name, f"{64 * len(surface.faces)} once", f"at most {most} sites"
    )
