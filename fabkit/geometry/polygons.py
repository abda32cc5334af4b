"""Polygon faces of OBJ, OFF and PLY files, split into triangles that keep their shape.

A face with more than three corners is a polygon in (about) one plane. trimesh splits
every polygon as a fan from its first corner, which is right only where that corner
sees all the others: on a concave face (an L-shaped top, a star, a letter) some fan
triangles fold back over others, and the surface read is a different, larger one
(an L-shaped prism's top came out 14 % too large, with no word said; the folded
triangles lie in one plane, so no crossing check finds them). Here each polygon is
split as follows:

1. **Fan check**: the fan from the first corner is kept when every one of its
   triangles turns the same way as the polygon (its Newell normal): such a fan tiles
   the polygon exactly. Every convex face passes, and so do most concave ones.
2. Otherwise, **a quad** is split along its other diagonal.
3. Otherwise, the polygon is laid into its plane and split by **constrained Delaunay
   triangulation** (shapely / GEOS), which adds no corners. A polygon that crosses
   itself in its plane has no inside to split: refused, naming it.

The readers here take only what the surface needs (positions and faces). They run
only where a file has polygons, or where trimesh cannot read an OFF file (it refuses
an OFF mixing faces of different sizes); everything else is read by trimesh.
"""

from __future__ import annotations

import io
import re

import numpy as np

from fabkit.errors import InvalidInputError

__all__ = [
    "obj_polygons",
    "obj_vertex_problem",
    "off_polygons",
    "ply_polygons",
    "triangulate",
]


def triangulate(
    vertices: np.ndarray, polygons: list[np.ndarray], name: str, what: str = "face"
) -> np.ndarray:
    """The (m, 3) triangles of ``polygons`` (vertex index arrays, 3 or more each).

    ``name`` and ``what`` name the file and its faces in an error (``what`` gets the
    face's number appended: ``"face"`` gives "face 12").
    """
    vertices = np.asarray(vertices, np.float64)
    out: list[np.ndarray] = []
    sizes = np.array([len(p) for p in polygons], np.int64)
    corners = np.concatenate([np.asarray(p, np.int64) for p in polygons] or [[]])
    outside = np.flatnonzero((corners < 0) | (corners >= len(vertices)))
    if len(outside):  # which face: the one whose corners hold the first bad one
        k = int(np.searchsorted(np.cumsum(sizes), outside[0], side="right"))
        bad = int(corners[outside[0]])
        raise InvalidInputError(
            f"{name}: {what} {k + 1} of {len(polygons)} uses vertex {bad}, but "
            f"the file has {len(vertices)} vertices; export it again as STL, OBJ, "
            "PLY or OFF"
        )
    for n in np.unique(sizes):
        which = np.flatnonzero(sizes == n)
        faces = np.array([polygons[k] for k in which], np.int64).reshape(len(which), n)
        if n < 3:
            k = int(which[0])
            raise InvalidInputError(
                f"{name}: {what} {k + 1} has {n} corners; a face needs 3 or more "
                "(export it again as STL, OBJ, PLY or OFF)"
            )
        if n == 3:
            out.append(faces)
            continue
        fans = _fans(n)  # (n - 2, 3) corner numbers
        good = _turns_with(vertices, faces, fans)
        out.append(faces[good][:, fans].reshape(-1, 3))
        rest, numbers = faces[~good], which[~good]
        if n == 4 and len(rest):
            other = np.array([[1, 2, 3], [1, 3, 0]])
            flip = _turns_with(vertices, rest, other)
            out.append(rest[flip][:, other].reshape(-1, 3))
            rest, numbers = rest[~flip], numbers[~flip]
        for face, number in zip(rest, numbers, strict=True):
            out.append(_split(vertices, face, f"{name}: {what} {number + 1}"))
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


def _fans(n: int) -> np.ndarray:
    """The fan from corner 0 of an n-gon, as corner numbers."""
    i = np.arange(1, n - 1)
    return np.stack([np.zeros_like(i), i, i + 1], axis=1)


def _newell(points: np.ndarray) -> np.ndarray:
    """The Newell normals (area-weighted) of polygons given as (k, n, 3) corners."""
    nxt = np.roll(points, -1, axis=1)
    return np.cross(points, nxt).sum(axis=1)


def _turns_with(
    vertices: np.ndarray, faces: np.ndarray, split: np.ndarray
) -> np.ndarray:
    """Which faces the triangles ``split`` (corner numbers) tile: all turn as the face.

    A triangle of no area (three corners in a line) counts as turning with it: it
    covers nothing, and the loader drops it.
    """
    points = vertices[faces]  # (k, n, 3)
    normal = _newell(points)
    t = points[:, split]  # (k, n - 2, 3, 3)
    cross = np.cross(t[:, :, 1] - t[:, :, 0], t[:, :, 2] - t[:, :, 0])
    turn = np.einsum("knj,kj->kn", cross, normal)
    size = np.abs(cross).sum(axis=2) * np.linalg.norm(normal, axis=1)[:, None]
    return (turn >= -1e-12 * np.maximum(size, 1e-300)).all(axis=1)


def _split(vertices: np.ndarray, face: np.ndarray, where: str) -> np.ndarray:
    """One polygon split in its own plane by constrained Delaunay triangulation."""
    import shapely

    points = vertices[face]
    normal = _newell(points[None])[0]
    length = float(np.linalg.norm(normal))
    if length == 0.0:
        return face[_fans(len(face))]  # no area: the loader drops what this gives
    normal /= length
    # two directions in the polygon's plane, right-handed about its normal
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    u = np.cross(helper, normal)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    flat = np.stack([points @ u, points @ v], axis=1)
    index = {tuple(p): k for k, p in enumerate(flat.tolist())}
    polygon = shapely.Polygon(flat)
    if len(index) < len(face) or not polygon.is_valid:
        raise InvalidInputError(
            f"{where}: a polygon of {len(face)} corners that crosses itself or comes "
            "back to a corner (seen in its own plane), so it has no inside to split "
            "into triangles; triangulate the faces in the modelling program (Blender: "
            "the OBJ exporter's Triangulate Faces) and export it again as STL, OBJ, PLY or OFF"
        )
    pieces = shapely.get_parts(shapely.constrained_delaunay_triangles(polygon))
    triangles = []
    for piece in pieces:
        corners = [index.get(p) for p in list(piece.exterior.coords)[:3]]
        if None in corners:  # GEOS moved a corner: not one of the polygon's own
            raise InvalidInputError(
                f"{where}: a polygon of {len(face)} corners that could not be split "
                "into triangles; triangulate the faces in the modelling program and "
                "export it again as STL, OBJ, PLY or OFF"
            )
        a, b, c = corners
        ab, ac = flat[b] - flat[a], flat[c] - flat[a]
        if ab[0] * ac[1] - ab[1] * ac[0] < 0:  # turn each as the polygon turns
            b, c = c, b
        triangles.append((a, b, c))
    return face[np.array(triangles, np.int64)]


# --------------------------------------------------------------------------------------
# readers


_OBJ_POLYGON = re.compile(rb"(?m)^f(?:[ \t]+[^ \t\r\n]+){4,}")
"""An OBJ face line with four or more corners."""


def obj_polygons(data: bytes, name: str) -> tuple[np.ndarray, list] | None:
    """The vertices and faces of an OBJ with polygon faces; None if it has none.

    Only ``v`` and ``f`` lines count (a face corner's texture and normal indices are
    not needed); a negative index counts back from the last vertex read.
    """
    if _OBJ_POLYGON.search(data) is None:
        return None
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    text = data.decode("utf-8", errors="replace").replace("\\\r\n", " ")
    for number, line in enumerate(text.replace("\\\n", " ").splitlines(), 1):
        words = line.split()
        if not words:
            continue
        if words[0] == "v":
            try:
                vertices.append([float(w) for w in words[1:4]])
            except ValueError:
                raise InvalidInputError(
                    f"{name}: line {number}: {line.strip()[:60]!r} is not a vertex of "
                    "three numbers (decimal points, not commas); export it again as "
                    "STL, OBJ, PLY or OFF"
                ) from None
            if len(vertices[-1]) != 3:
                raise InvalidInputError(
                    f"{name}: line {number}: a vertex with {len(vertices[-1])} "
                    "coordinates; a vertex needs x, y and z; export it again as STL, "
                    "OBJ, PLY or OFF"
                )
        elif words[0] == "f":
            seen = len(vertices)
            face = []
            for word in words[1:]:
                try:
                    index = int(word.split("/")[0])
                except ValueError:
                    raise InvalidInputError(
                        f"{name}: line {number}: {word!r} is not a vertex index; "
                        "export it again as STL, OBJ, PLY or OFF"
                    ) from None
                face.append(index - 1 if index > 0 else seen + index)
            faces.append(face)
    return np.array(vertices, np.float64).reshape(-1, 3), faces


def obj_vertex_problem(data: bytes) -> str | None:
    """The first OBJ vertex line that is not three numbers, said with its line."""
    for number, line in enumerate(
        data.decode("utf-8", errors="replace").splitlines(), 1
    ):
        words = line.split()
        if words[:1] != ["v"]:
            continue
        try:
            if len([float(w) for w in words[1:4]]) == 3:
                continue
        except ValueError:
            pass
        comma = "," in line
        return (
            f"line {number}: {line.strip()[:60]!r} is not a vertex of three numbers"
            + (" (decimal commas: the numbers need points)" if comma else "")
        )
    return None


def off_polygons(data: bytes, name: str) -> tuple[np.ndarray, list]:
    """The vertices and faces of an ASCII OFF file (faces of any sizes, mixed).

    The header is ``OFF`` (or ``COFF``, ``NOFF``, ...), then the vertex, face and
    edge counts, the vertices (x y z, anything after ignored) and the faces (a
    corner count, the corners, anything after, such as a colour, ignored); ``#``
    starts a comment.
    """
    lines = []
    for number, raw in enumerate(
        data.decode("utf-8", errors="replace").splitlines(), 1
    ):
        words = raw.split("#", 1)[0].split()
        if words:
            lines.append((number, words))
    if not lines:
        raise InvalidInputError(
            f"{name}: an empty OFF file; export it again as STL, OBJ, PLY or OFF"
        )
    number, words = lines[0]
    if words[0].upper().endswith("OFF"):
        if "BINARY" in (w.upper() for w in words[1:]):
            raise InvalidInputError(
                f"{name}: a binary OFF file, which fabkit does not read; export it "
                "as ASCII OFF, STL, OBJ or PLY"
            )
        words = words[1:]
        lines = [(number, words), *lines[1:]] if words else lines[1:]
    if not lines:
        raise InvalidInputError(
            f"{name}: an OFF file with a header and nothing after it; export it "
            "again as STL, OBJ, PLY or OFF"
        )
    number, words = lines[0]
    try:
        n_vertices, n_faces = int(words[0]), int(words[1])
    except (IndexError, ValueError):
        raise InvalidInputError(
            f"{name}: line {number}: {' '.join(words)[:60]!r} is not the vertex and "
            "face counts an OFF file starts with; export it again as STL, OBJ, PLY or OFF"
        ) from None
    body = lines[1:]
    if len(body) < n_vertices + n_faces:
        raise InvalidInputError(
            f"{name}: the OFF header promises {n_vertices} vertices and {n_faces} "
            f"faces, but {len(body)} lines follow: the file is cut short; export it "
            "again as STL, OBJ, PLY or OFF"
        )
    vertices = np.zeros((n_vertices, 3))
    for k, (number, words) in enumerate(body[:n_vertices]):
        try:
            vertices[k] = [float(w) for w in words[:3]]
        except ValueError:
            raise InvalidInputError(
                f"{name}: line {number}: {' '.join(words)[:60]!r} is not a vertex of "
                "three numbers; export it again as STL, OBJ, PLY or OFF"
            ) from None
    faces = []
    for number, words in body[n_vertices : n_vertices + n_faces]:
        try:
            count = int(words[0])
            face = [int(w) for w in words[1 : 1 + count]]
        except ValueError:
            face, count = [], -1
        if len(face) != count or count < 3:
            raise InvalidInputError(
                f"{name}: line {number}: {' '.join(words)[:60]!r} is not a face (a "
                "corner count of 3 or more, then that many vertex numbers); export it "
                "again as STL, OBJ, PLY or OFF"
            )
        bad = [i for i in face if not 0 <= i < n_vertices]
        if bad:
            raise InvalidInputError(
                f"{name}: line {number}: face corner {bad[0]}, but the file has "
                f"{n_vertices} vertices (0-{n_vertices - 1}); export it again as "
                "STL, OBJ, PLY or OFF"
            )
        faces.append(face)
    return vertices, faces


def ply_polygons(data: bytes, name: str) -> tuple[np.ndarray, list]:
    """The vertices and faces of a PLY file (ASCII or binary), polygons as they are."""
    import plyfile

    try:
        ply = plyfile.PlyData.read(io.BytesIO(data))
        vertex = ply["vertex"]
        vertices = np.stack([vertex[c] for c in "xyz"], axis=1).astype(np.float64)
        face = ply["face"]
        field = next(
            p.name for p in face.properties if isinstance(p, plyfile.PlyListProperty)
        )
        faces = [np.asarray(f, np.int64) for f in face[field]]
    except Exception as err:  # plyfile raises many kinds; all mean "cannot read"
        reason = " ".join(str(err).split()) or type(err).__name__
        raise InvalidInputError(
            f"{name}: cannot read its polygon faces ({reason}); export it again as "
            "STL, OBJ, PLY or OFF"
        ) from err
    return vertices, faces
