"""Polygon faces (OBJ, OFF, PLY) keep their shape when split into triangles.

trimesh splits a polygon as a fan from its first corner, which folds back over itself
on a concave face: an L-shaped prism read 14 % too much surface, with no word said.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fabkit.errors import InvalidInputError
from fabkit.geometry.mesh import load_surface
from fabkit.geometry.polygons import triangulate


def _prism(outline: np.ndarray, height: float) -> tuple[np.ndarray, list[list[int]]]:
    """A prism on a counter-clockwise outline: two n-gon caps and n quad sides."""
    n = len(outline)
    bottom = np.column_stack([outline, np.zeros(n)])
    top = np.column_stack([outline, np.full(n, height)])
    vertices = np.vstack([bottom, top])
    faces = [list(range(n - 1, -1, -1)), list(range(n, 2 * n))]
    faces += [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
    return vertices, faces


def _write(path: Path, vertices: np.ndarray, faces: list[list[int]], start: int = 0):
    """The prism as OBJ, ASCII OFF, ASCII PLY or binary PLY (by ``path``'s name)."""
    faces = [f[start % len(f) :] + f[: start % len(f)] for f in faces]  # rotated
    if path.suffix == ".obj":
        lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
        lines += ["f " + " ".join(str(i + 1) for i in f) for f in faces]
        path.write_text("\n".join(lines) + "\n")
    elif path.suffix == ".off":
        lines = ["OFF", f"{len(vertices)} {len(faces)} 0"]
        lines += [f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
        lines += [f"{len(f)} " + " ".join(map(str, f)) for f in faces]
        path.write_text("\n".join(lines) + "\n")
    else:
        import plyfile

        vertex = np.array(
            [tuple(v) for v in vertices], [("x", "f8"), ("y", "f8"), ("z", "f8")]
        )
        face = np.zeros(len(faces), [("vertex_indices", "O")])
        face["vertex_indices"] = [np.array(f, np.int32) for f in faces]
        ply = plyfile.PlyData(
            [
                plyfile.PlyElement.describe(vertex, "vertex"),
                plyfile.PlyElement.describe(face, "face"),
            ],
            text="ascii" in path.name,
        )
        buffer = io.BytesIO()
        ply.write(buffer)
        path.write_bytes(buffer.getvalue())


def _area_and_volume(surface) -> tuple[float, float]:
    c = surface.vertices[surface.faces]
    cross = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    area = 0.5 * float(np.linalg.norm(cross, axis=1).sum())
    volume = float(np.einsum("ij,ij->i", c[:, 0], cross).sum()) / 6.0
    return area, volume


@st.composite
def star_outlines(draw) -> np.ndarray:
    """Simple polygons, most of them concave: corners at sorted angles, any radius."""
    n = draw(st.integers(5, 12))
    gaps = np.array(draw(st.lists(st.floats(0.3, 1.0), min_size=n, max_size=n)))
    angles = np.cumsum(gaps / gaps.sum() * 2 * math.pi)
    radii = np.array(draw(st.lists(st.floats(0.25, 1.0), min_size=n, max_size=n)))
    return np.column_stack([radii * np.cos(angles), radii * np.sin(angles)])


@pytest.mark.parametrize("name", ["m.obj", "m.off", "m-ascii.ply", "m-binary.ply"])
@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(outline=star_outlines(), start=st.integers(0, 11))
def test_a_prism_on_any_simple_outline_reads_with_its_own_area_and_volume(
    tmp_path, name, outline, start
):
    import shapely

    height = 0.7
    vertices, faces = _prism(outline, height)
    path = tmp_path / name
    _write(path, vertices, faces, start)
    surface = load_surface(path, size_mm=100.0)
    scale = 100.0 / float(np.ptp(vertices, axis=0).max())
    cap = shapely.Polygon(outline)
    area, volume = _area_and_volume(surface)
    expected_area = (2 * cap.area + cap.length * height) * scale**2
    assert area == pytest.approx(expected_area, rel=1e-9)
    assert volume == pytest.approx(cap.area * height * scale**3, rel=1e-9)
    n = len(outline)
    assert len(surface.faces) == 2 * (n - 2) + 2 * n  # no corner added, none lost


def test_an_l_shaped_prism_from_every_first_corner():
    # the case the sweep found: trimesh's fan read 7-14 % too much surface
    outline = np.array([[2, 1], [1, 1], [1, 2], [0, 2], [0, 0], [2, 0]], float)
    vertices, faces = _prism(outline[::-1], 1.0)
    for start in range(6):
        rotated = [f[start % len(f) :] + f[: start % len(f)] for f in faces]
        triangles = triangulate(vertices, rotated, "l.obj")
        c = vertices[triangles]
        area = (
            0.5
            * np.linalg.norm(
                np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1
            ).sum()
        )
        assert area == pytest.approx(2 * 3 + 8 * 1)


def test_a_concave_quad_is_split_along_its_inner_diagonal():
    # a dart: corner 1 is reflex, so the diagonal 0-2 runs outside it
    vertices = np.array([[0, 0, 0], [1, 0.4, 0], [2, 0, 0], [1, 2, 0]], float)
    triangles = triangulate(vertices, [[0, 1, 2, 3]], "dart.obj")
    assert sorted(map(sorted, triangles.tolist())) == [[0, 1, 3], [1, 2, 3]]


def test_a_polygon_that_crosses_itself_is_refused_naming_it():
    bowtie = np.array([[0, 0, 0], [2, 2, 0], [2, 0, 0], [0, 2, 0], [-1, 1, 0]], float)
    faces = [[0, 1, 2], [0, 1, 2, 3, 4]]
    with pytest.raises(InvalidInputError) as err:
        triangulate(bowtie, faces, "bow.obj")
    message = str(err.value)
    assert message.startswith("bow.obj: face 2: a polygon of 5 corners that crosses")
    assert "\n" not in message
    assert "Triangulate Faces" in message


def test_an_off_file_mixing_face_sizes_reads(tmp_path):
    # trimesh refused it with numpy's own words
    outline = np.array([[0, 0], [2, 0], [3, 1], [2, 2], [0, 2], [-1, 1]], float)
    vertices, faces = _prism(outline, 1.0)
    path = tmp_path / "mixed.off"
    _write(path, vertices, faces)
    surface = load_surface(path, size_mm=4.0)
    assert len(surface.faces) == 2 * 4 + 2 * 6


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"", "empty"),
        (b"OFF\n", "a header and nothing after it"),
        (b"OFF\n4 2\n0 0 0\n1 0 0\n0 1 0\n", "promises 4 vertices and 2 faces"),
        (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "line 6: face corner 7"),
        (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n", "line 6: '2 0 1' is not a face"),
    ],
)
def test_bad_off_files_are_one_line_errors_with_their_line(tmp_path, data, expected):
    path = tmp_path / "bad.off"
    path.write_bytes(data)
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    assert expected in str(err.value)
    assert "\n" not in str(err.value)


def test_decimal_commas_in_an_obj_name_the_line(tmp_path):
    path = tmp_path / "comma.obj"
    path.write_text(
        "# made on a German desktop\nv 0,5 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    )
    with pytest.raises(InvalidInputError) as err:
        load_surface(path)
    assert "line 2: 'v 0,5 0 0'" in str(err.value)
    assert "decimal commas" in str(err.value)
