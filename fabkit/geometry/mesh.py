"""Reading surface meshes: the ``surface`` stage, and fabkit's only use of trimesh.

:func:`load_surface` reads STL, OBJ, PLY or OFF, repairs what is safe to repair (welds
duplicate vertices, drops zero-area faces, turns an inside-out mesh outward), refuses
everything else with a one-line :class:`~fabkit.errors.TopologyError`, then turns the
model's up axis to +Z and scales it so the longest side of its bounding box is
``size_mm``. The tessellation stage reads the :class:`~fabkit.geometry.surface.Surface`
it returns.
"""

from __future__ import annotations

import codecs
import contextlib
import io
import logging
import re
import struct
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from fabkit.errors import InvalidInputError, TopologyError, counted
from fabkit.geometry import polygons
from fabkit.geometry.surface import Surface, check_closed_manifold

__all__ = [
    "DEFAULT_MODEL_UP",
    "SUPPORTED_SUFFIXES",
    "default_model_path",
    "load_surface",
    "mesh_digest",
    "parse_axis",
    "subdivide",
]

log = logging.getLogger(__name__)

SUPPORTED_SUFFIXES = (".stl", ".obj", ".ply", ".off")
DEFAULT_MODEL_UP = "+Y"
"""Spot, the bundled model, is modelled with +Y up."""

_AXES = {"X": 0, "Y": 1, "Z": 2}


def default_model_path() -> Path:
    """Path of the bundled default model (Spot, by Keenan Crane, public domain)."""
    return Path(str(resources.files("fabkit") / "models" / "spot.obj"))


def parse_axis(text: str) -> np.ndarray:
    """Turn ``"+Z"``, ``"-y"`` or ``"x"`` into a unit axis vector.

    Examples
    --------
    >>> parse_axis("-y").tolist()
    [0.0, -1.0, 0.0]
    """
    t = text.strip().upper()
    sign = -1.0 if t.startswith("-") else 1.0
    if t[:1] in ("+", "-"):
        t = t[1:]  # one sign only: "+-X" and "--X" are not axes
    if t not in _AXES:
        raise InvalidInputError(
            f"up axis {text!r} is not one of +X, -X, +Y, -Y, +Z, -Z"
        )
    axis = np.zeros(3)
    axis[_AXES[t]] = sign
    return axis


def _rotation_to_z(up: np.ndarray) -> np.ndarray:
    """A proper rotation (det +1) that maps ``up`` to +Z."""
    r3 = up
    r1 = np.array([0.0, 1.0, 0.0]) if abs(up[0]) > 0.5 else np.array([1.0, 0.0, 0.0])
    r2 = np.cross(r3, r1)
    return np.array([r1, r2, r3])


def _content_type(data: bytes) -> str | None:
    """The mesh format the bytes hold (".stl", ".obj", ".ply", ".off"), if clear."""
    if len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        if 84 + 50 * count == len(data):
            return ".stl"  # binary STL: an 80-byte header, a count, 50 bytes a facet
    head = data[:4096].lstrip()
    if head.startswith(b"ply"):
        return ".ply"
    if head[:4] in (b"OFF\n", b"OFF\r", b"OFF ") or head.startswith((b"COFF", b"NOFF")):
        return ".off"
    if head.lower().startswith(b"solid") and b"facet" in data[:65536].lower():
        return ".stl"
    if re.search(rb"(?m)^v[ \t]", head) and re.search(rb"(?m)^f[ \t]", data):
        return ".obj"
    return None


def _read(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh  # heavy import kept out of module level

    try:
        data = path.read_bytes()
    except OSError as err:
        raise InvalidInputError(
            f"{path.name}: cannot read the file ({err.strerror}); check its permissions"
        ) from None
    kind = path.suffix.lower()
    if data[:2] == b"\x1f\x8b":  # gzip: model.stl.gz, as repositories keep scans
        import gzip
        import zlib

        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as err:
            raise InvalidInputError(
                f"{path.name}: a gzip file that does not unpack ({err}); download or "
                "copy it again"
            ) from None
        kind = Path(path.stem).suffix.lower() if kind == ".gz" else kind
    if data.startswith(codecs.BOM_UTF8):  # Windows tools mark UTF-8 text with it
        data = data[len(codecs.BOM_UTF8) :]
    found = _content_type(data)
    if found is not None and found != kind:
        log.info(
            "%s: the contents are %s, not %s; read as %s",
            path.name,
            found[1:].upper(),
            kind[1:].upper(),
            found[1:].upper(),
        )
        kind = found
    if kind not in SUPPORTED_SUFFIXES:  # by its ending, and its contents say nothing
        raise InvalidInputError(
            f"{path.name}: unknown mesh type {path.suffix or '(no ending)'!r}, and the "
            "contents are none of them either; export it as one of "
            + ", ".join(SUPPORTED_SUFFIXES)
        )
    # an ASCII STL starts with "solid" and has facets; a binary one's free 80-byte
    # header may start with "solid" too (some exporters write it there)
    # keywords in any case: some exporters write SOLID, FACET NORMAL, VERTEX
    ascii_stl = (
        data[:4096].lstrip().lower().startswith(b"solid")
        and b"facet" in data[:65536].lower()
    )
    if kind == ".stl" and found is None and len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        held = (len(data) - 84) // 50
        if not ascii_stl and count == 0 < held and (len(data) - 84) % 50 == 0:
            # some exporters leave the count at 0: the facets are all there
            log.info(
                "%s: a binary STL whose header counts no triangles; read "
                "the %d its bytes hold",
                path.name,
                held,
            )
            data = data[:80] + struct.pack("<I", held) + data[84:]
        elif not ascii_stl and 0 < 84 + 50 * count < len(data):
            log.info(
                "%s: %d bytes after the %d triangles of a binary STL; left unread",
                path.name,
                len(data) - 84 - 50 * count,
                count,
            )
            data = data[: 84 + 50 * count]
        elif not ascii_stl and 84 + 50 * count > len(data):
            raise InvalidInputError(
                f"{path.name}: a binary STL whose header promises {count} triangles "
                f"but whose {len(data)} bytes hold {max(len(data) - 84, 0) // 50}: the "
                "file is cut short (a copy or an export that stopped early); export it "
                "again as STL, OBJ, PLY or OFF"
            )
    obj = kind == ".obj"
    if obj:
        data = data.replace(b"\t", b" ")  # OBJ allows tabs between fields
    if obj and _UNUSUAL_OBJ_INDEX.search(data) is not None:
        # trimesh reads index 0 as the first vertex and counts negative indices from
        # the end of the file, so it would load a different surface without a word
        where = _obj_face_problem(data)
        if where is not None:
            raise InvalidInputError(
                f"{path.name}: {where}; export it again as STL, OBJ, PLY or OFF"
            )
    # trimesh splits polygons as fans from their first corner, wrong on a concave
    # face: an OBJ with polygons is read here (fabkit.geometry.polygons), not twice
    found = polygons.obj_polygons(data, path.name) if obj else None
    if found is None:
        try:
            loaded = trimesh.load(
                io.BytesIO(data), file_type=kind[1:], force="mesh", process=False
            )
        except Exception as err:  # trimesh raises many kinds; all mean "cannot read"
            # trimesh refuses OFF and binary PLY files whose faces are of mixed
            # sizes, in words of its own: read them here (an OFF's errors say more)
            if kind == ".off":
                found = polygons.off_polygons(data, path.name)
            elif kind == ".ply":
                with contextlib.suppress(InvalidInputError):
                    found = polygons.ply_polygons(data, path.name)
            if found is None:
                where = _obj_face_problem(data) if obj else None
                if obj and where is None:
                    where = polygons.obj_vertex_problem(data)
                reason = where or " ".join(str(err).split()) or type(err).__name__
                raise InvalidInputError(
                    f"{path.name}: cannot read the file ({reason}); "
                    "export it again as STL, OBJ, PLY or OFF"
                ) from err
        else:
            vertices = np.asarray(
                getattr(loaded, "vertices", np.zeros((0, 3))), np.float64
            )
            faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), np.int64)
            found = _polygon_file(data, kind, path.name, len(faces))
    if found is not None:
        vertices, faces = found
        faces = polygons.triangulate(vertices, faces, path.name)
    if (len(faces) == 0 or len(vertices) == 0) and kind == ".stl" and ascii_stl:
        ends = (
            data.rstrip().rsplit(b"\n", 1)[-1].strip().lower().startswith(b"endsolid")
        )
        raise InvalidInputError(
            f"{path.name}: an ASCII STL from which no triangle could be read"
            + ("" if ends else " (it stops before its endsolid line: it is cut short)")
            + "; export it again as STL, OBJ, PLY or OFF"
        )
    if len(faces) == 0 or len(vertices) == 0:
        raise InvalidInputError(
            f"{path.name}: the file holds no triangles; "
            "export the surface as a triangle mesh (STL, OBJ, PLY or OFF)"
        )
    outside = (faces < 0) | (faces >= len(vertices))
    if outside.any():  # trimesh passes PLY indices through unchecked
        face = int(np.flatnonzero(outside.any(axis=1))[0])
        raise InvalidInputError(
            f"{path.name}: face {face + 1} of {len(faces)} uses vertex "
            f"{int(faces[face][outside[face]][0])}, but the file has {len(vertices)} "
            f"vertices (0-{len(vertices) - 1}); export it again as STL, OBJ, PLY or OFF"
        )
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices).all(axis=1)).sum())
        raise InvalidInputError(
            f"{path.name}: {counted(bad, 'vertex', 'vertices')} "
            f"{'has' if bad == 1 else 'have'} NaN or infinite coordinates; "
            "remove or repair them in the modelling program"
        )
    largest = float(np.abs(vertices).max())
    if largest > MAX_COORDINATE:
        # far beyond any model in any unit: the volume and the cell sizes overflow
        raise InvalidInputError(
            f"{path.name}: coordinates up to {largest:.3g}, beyond {MAX_COORDINATE:.0e} "
            "in any unit (a billion km in mm): the file is damaged, or its numbers "
            "are not coordinates; export it again"
        )
    return vertices, faces


MAX_COORDINATE = 1e15
"""A coordinate beyond this size, in the file's units, is refused as damage."""


def _polygon_file(
    data: bytes, kind: str, name: str, triangles: int
) -> tuple[np.ndarray, list] | None:
    """An OFF or PLY file's own vertices and polygons, if it has polygons; else None.

    ``triangles``: how many trimesh read. The file has polygons when that is more
    than the faces its header counts (or trimesh read none: the readers here then
    say what is wrong, with its line).
    """
    if kind not in (".off", ".ply"):
        return None
    match = (_OFF_COUNTS if kind == ".off" else _PLY_FACES).search(data[:65536])
    if match is None or 0 < triangles <= int(match.group(1)):
        return None
    read = polygons.off_polygons if kind == ".off" else polygons.ply_polygons
    return read(data, name)


_OFF_COUNTS = re.compile(
    rb"\A(?:\s*#[^\n]*\n)*\s*[A-Z]*OFF\s+(?:#[^\n]*\n\s*)*\d+\s+(\d+)"
)
"""The face count in an ASCII OFF header."""
_PLY_FACES = re.compile(rb"(?m)^element[ \t]+face[ \t]+(\d+)")
"""The face count in a PLY header."""

_UNUSUAL_OBJ_INDEX = re.compile(rb"(?m)^f[^\n]*?[ \t](?:-|0+(?:[/ \t\r]|$))")
"""An OBJ face index 0 or a negative one (a quick scan before the full one)."""


def _obj_face_problem(data: bytes) -> str | None:
    """The first OBJ face line that names a vertex the file does not have, if any.

    OBJ counts vertices from 1 over the whole file; a negative index counts back from
    the last vertex read so far. trimesh reports a bad index without its line.
    """
    lines = data.decode("utf-8", errors="replace").splitlines()
    total = sum(1 for line in lines if line.startswith("v "))  # tabs are spaces now
    seen = 0
    for number, line in enumerate(lines, 1):
        words = line.split()
        if not words:
            continue
        if words[0] == "v":
            seen += 1
        elif words[0] == "f":
            for word in words[1:]:
                try:
                    index = int(word.split("/")[0])
                except ValueError:
                    return f"line {number}: {word!r} is not a vertex index"
                if index == 0 or index > total or -index > seen:
                    return (
                        f"line {number}: face vertex {index}, but the file has {total} "
                        f"vertices (1-{total}, or -1 to -{seen} counting back here)"
                    )
    return None


MAX_CAPS_MENDED = 1000
"""At most this many flat triangles (caps) are mended; more are only dropped."""


def _mend_caps(vertices: np.ndarray, faces: np.ndarray, caps: np.ndarray) -> np.ndarray:
    """Split the neighbour of each cap at the cap's middle vertex; returns new faces.

    A cap is a triangle of no area with three distinct corners, one of them on the
    edge between the other two: what mesh repair leaves where an edge was split on
    one side only. Dropping it alone would open a slit (a T-junction); splitting the
    triangle across its long edge at the middle corner closes the surface again.
    The caps themselves are left in place (same indices) for the caller to drop.
    """
    faces = faces.copy()
    flat = set(caps.tolist())
    extra: list[list[int]] = []
    owner: dict[tuple[int, int], int] = {}  # directed edge -> face (index in all)

    for k, f in enumerate(faces.tolist()):
        for u, v in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            owner[(u, v)] = k
    for cap in caps.tolist():
        a, b, c = faces[cap].tolist()
        sides = ((a, b, c), (b, c, a), (c, a, b))  # edge (u, v) and the corner across
        lengths = [np.linalg.norm(vertices[v] - vertices[u]) for u, v, _ in sides]
        u, v, m = sides[int(np.argmax(lengths))]
        other = owner.get((v, u))
        if other is None or other == cap:
            continue
        if owner.get((m, v)) in (None, cap) or owner.get((u, m)) in (None, cap):
            continue  # no split edge on the other side: a stray face, only dropped
        current = faces[other] if other < len(faces) else extra[other - len(faces)]
        w = next((int(x) for x in current if x not in (u, v, m)), None)
        if w is None or other in flat:
            continue  # the neighbour is degenerate too: nothing to split
        # (v, u, w) in its own cyclic order becomes (v, m, w) and (m, u, w)
        first, second = [v, m, w], [m, u, w]
        if other < len(faces):
            faces[other] = first
        else:
            extra[other - len(faces)] = first
        extra.append(second)
        new = len(faces) + len(extra) - 1
        for p, q in ((v, m), (m, w), (w, v)):
            owner[(p, q)] = other
        for p, q in ((m, u), (u, w), (w, m)):
            owner[(p, q)] = new
        for p, q in ((a, b), (b, c), (c, a)):
            if owner.get((p, q)) == cap:
                del owner[(p, q)]
    return np.vstack([faces, np.array(extra, np.int64).reshape(-1, 3)])


def _degenerate(
    vertices: np.ndarray, faces: np.ndarray, tiny: float | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Faces with a corner twice, faces of no area, and the area counted as none.

    ``tiny`` defaults to 1e-12 of the faces' mean area (mm^2 or the file's units).
    """
    repeated = (
        (faces[:, 0] == faces[:, 1])
        | (faces[:, 1] == faces[:, 2])
        | (faces[:, 2] == faces[:, 0])
    )
    c = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
    if tiny is None:
        tiny = 1e-12 * max(float(area.mean()), 1e-300)
    return repeated, area <= tiny, tiny


def _weld(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int, int, int]:
    """Merge coincident vertices, mend caps, drop degenerate faces and unused vertices.

    Returns the vertices, the faces, and how many vertices were welded, faces
    dropped and faces split to mend a cap (see :func:`_mend_caps`).
    """
    scale = float(np.ptp(vertices, axis=0).max()) or 1.0
    key = np.round(vertices / (scale * 1e-9)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    welded = len(vertices) - len(first)
    faces = inverse[faces]
    vertices = vertices[first]
    repeated, flat, tiny = _degenerate(vertices, faces)
    caps = np.flatnonzero(flat & ~repeated)
    mended = 0
    if 0 < len(caps) <= MAX_CAPS_MENDED and len(caps) < len(faces):
        before = len(faces)
        faces = _mend_caps(vertices, faces, caps)
        mended = len(faces) - before
        repeated, flat, _ = _degenerate(vertices, faces, tiny)
    zero = repeated | flat
    faces = faces[~zero]
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], welded, int(zero.sum()), mended


def load_surface(
    path: str | Path | None = None,
    *,
    size_mm: float = 500.0,
    up: str | None = None,
) -> Surface:
    """Read a closed surface and bring it into fabkit's frame.

    Parameters
    ----------
    path : str or Path, optional
        STL, OBJ, PLY or OFF file; ``None`` reads the bundled model (Spot).
    size_mm : float
        Length of the longest side of the bounding box after scaling.
    up : str, optional
        The model's up axis (``"+Z"``, ``"-Y"``, ...); it becomes +Z. Defaults to +Z for
        files and to +Y for the bundled model.

    Returns
    -------
    Surface
        Outward-oriented, centred over the origin in x and y, standing on z = 0.

    Raises
    ------
    InvalidInputError
        The file is missing, unreadable, or of an unknown type.
    TopologyError
        The mesh is not one closed, oriented 2-manifold.
    """
    if path is None:
        path = default_model_path()
        up = DEFAULT_MODEL_UP if up is None else up
    path = Path(path)
    try:
        up_axis = parse_axis("+Z" if up is None else up)  # "" is not an axis
    except InvalidInputError as err:
        raise InvalidInputError(f"{path.name}: {err}") from err
    if not (np.isfinite(size_mm) and size_mm > 0):
        raise InvalidInputError(
            f"{path.name}: size_mm = {size_mm}: must be a length > 0 mm; "
            "give the size of the longest side"
        )
    if path.is_dir():
        raise InvalidInputError(
            f"{path.name}: is a folder ({path}), not a mesh file; give the file"
        )
    if path.exists() and not path.is_file():
        raise InvalidInputError(
            f"{path.name}: not a regular file ({path}: a pipe or a device); save "
            "the mesh to a file and give that"
        )
    if not path.is_file():
        raise InvalidInputError(
            f"{path.name}: no such file ({path}); "
            "check the path and the working directory"
        )
    vertices, faces = _prepared(path)
    rotation = _rotation_to_z(up_axis)
    rotated = vertices @ rotation.T
    lo, hi = rotated.min(axis=0), rotated.max(axis=0)
    scale = size_mm / float((hi - lo).max())
    offset = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]) * scale
    transform = np.eye(4)
    transform[:3, :3] = scale * rotation
    transform[:3, 3] = offset
    return Surface(
        vertices=rotated * scale + offset,
        faces=faces,
        name=path.name,
        transform=transform,
    )


_PREPARED: dict[tuple[str, bytes], tuple[np.ndarray, np.ndarray]] = {}
"""The last mesh read, welded, checked and oriented, by file name and content: a run
checks its cell size, tessellates and builds beams from one file (three reads, 1.7 s
each for a 269k-face model, now one)."""


def mesh_digest(path: str | Path) -> str:
    """A digest of the file's bytes (BLAKE2b, 128 bits, hex): whether it changed."""
    import hashlib

    return hashlib.blake2b(Path(path).read_bytes(), digest_size=16).hexdigest()


def _prepared(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The closed, outward-oriented mesh in ``path``, in the file's units (read-only)."""
    key = (path.name, bytes.fromhex(mesh_digest(path)))
    if key in _PREPARED:
        return _PREPARED[key]
    vertices, faces = _read(path)
    n_read = len(faces)
    vertices, faces, welded, dropped, mended = _weld(vertices, faces)
    if welded or dropped:
        log.info(
            "%s: welded %d duplicate vertices, dropped %d zero-area faces, split %d "
            "faces to close the edges such a face had filled",
            path.name,
            welded,
            dropped,
            mended,
        )
    if len(faces) < 4 <= n_read:
        raise InvalidInputError(
            f"{path.name}: {n_read} faces, but {len(faces)} keep an area once vertices "
            f"closer than 1e-9 of the model's size are merged: the surface is "
            "degenerate (collapsed to a point, a line or a plane); export it again"
        )
    faces = _mend_t_junctions(vertices, faces, path.name)
    faces = _mend_duplicates_and_winding(vertices, faces, path.name)
    used = np.unique(faces)  # a stray piece dropped leaves its vertices unused
    if len(used) < len(vertices):
        remap = np.full(len(vertices), -1, np.int64)
        remap[used] = np.arange(len(used))
        vertices, faces = vertices[used], remap[faces]
    check_closed_manifold(vertices, faces, path.name)
    _check_bounds_a_solid(vertices, faces, path.name)

    # about the centroid: far from the origin (e.g. UTM coordinates) the sum cancels out
    c = (vertices - vertices.mean(axis=0))[faces]
    volume = float(
        np.einsum("ij,ij->i", c[:, 0], np.cross(c[:, 1], c[:, 2])).sum() / 6.0
    )
    extent = float(np.ptp(vertices, axis=0).max())
    if abs(volume) <= FLAT_VOLUME * extent**3:
        raise TopologyError(
            f"{path.name}: the surface encloses no volume ({abs(volume):.3g} cubic "
            f"units in a bounding box {extent:.4g} across): it is flat, or its two "
            "sides lie on each other; fabkit needs the surface of a solid"
        )
    if volume < 0:
        # safe to mend, but worth a word: the exporter wrote the solid inside out,
        # and other tools may read the file otherwise
        log.warning("%s: faces point inward; turned them outward", path.name)
        faces = faces[:, ::-1].copy()

    vertices.flags.writeable = False
    faces.flags.writeable = False
    _PREPARED.clear()
    _PREPARED[key] = (vertices, faces)
    return vertices, faces


def _mend_t_junctions(vertices: np.ndarray, faces: np.ndarray, name: str) -> np.ndarray:
    """Close cracks at T-junctions; returns the faces (the same array if none).

    A T-junction is a vertex lying inside an edge of the face across it, as
    partial subdivision or a CAD tessellator leaves: the surface is closed, but the
    edges on the two sides do not match, so every one of them looked like a hole's.
    Each such boundary edge's face is split into a fan at the vertices on it; the
    shape is unchanged. Kept only when it leaves no boundary edge at all, so a
    real hole is still reported as one.
    """
    from scipy.spatial import cKDTree

    def boundary(f: np.ndarray) -> np.ndarray:
        he = np.stack([f, np.roll(f, -1, axis=1)], axis=2).reshape(-1, 2)
        key = np.sort(he, axis=1)
        _, inverse, counts = np.unique(
            key, axis=0, return_inverse=True, return_counts=True
        )
        return np.flatnonzero(counts[inverse.reshape(-1)] == 1)  # half-edge ids

    edges = boundary(faces)
    if not len(edges):
        return faces
    scale = float(np.ptp(vertices, axis=0).max()) or 1.0
    tol = 1e-7 * scale
    out = faces.copy()
    for _ in range(8):  # a face may have T-junctions on more than one edge
        edges = boundary(out)
        if not len(edges):
            break
        he = np.stack([out, np.roll(out, -1, axis=1)], axis=2).reshape(-1, 2)
        ends = np.unique(he[edges])
        tree = cKDTree(vertices[ends])
        new: list[list[int]] = []
        done: set[int] = set()
        for h in edges.tolist():
            f, k = divmod(h, 3)
            if f in done:
                continue
            u, v = (int(x) for x in he[h])
            w = int(out[f][(k + 2) % 3])
            a, b = vertices[u], vertices[v]
            d = b - a
            length = float(np.linalg.norm(d))
            on = []
            for c in tree.query_ball_point((a + b) / 2, length / 2 + tol):
                p = int(ends[c])
                if p in (u, v, w):
                    continue
                t = float(np.dot(vertices[p] - a, d)) / length**2
                if 0 < t < 1 and np.linalg.norm(vertices[p] - a - t * d) <= tol:
                    on.append((t, p))
            if not on:
                continue
            chain = [u] + [p for _, p in sorted(on)] + [v]
            out[f] = [chain[0], chain[1], w]
            new.extend([chain[i], chain[i + 1], w] for i in range(1, len(chain) - 1))
            done.add(f)
        if not done:
            break
        out = np.vstack([out, np.array(new, np.int64).reshape(-1, 3)])
    if len(boundary(out)):
        return faces  # a real hole (or more than cracks): the check names it
    log.warning(
        "%s: closed %d boundary edges at T-junctions (vertices lying on an edge of the "
        "face across) with %d more triangles",
        name,
        len(boundary(faces)),
        len(out) - len(faces),
    )
    return out


def _mend_duplicates_and_winding(
    vertices: np.ndarray, faces: np.ndarray, name: str
) -> np.ndarray:
    """Drop stray pieces and faces given twice; turn faces wound against the rest.

    Safe repairs of a surface that is otherwise one closed manifold: a speck apart
    from it (:func:`_without_debris`); a face listed twice (a careless merge) made
    its three edges look shared by four faces, refused as "touching sheets"; a face
    wound against its neighbours (some CAD exports, a hand edit) was refused, though
    only one way round closes the surface. The inside-out test afterwards turns the
    whole surface outward. Every edge is paired once (:func:`_edge_pairs`), and
    again only where faces were dropped: this runs on every mesh read.
    """
    corners = np.sort(faces, axis=1).astype(np.int64)
    n = int(faces.max()) + 1 if len(faces) else 1
    if n < 2_000_000:  # one int64 a face: 10x faster than unique rows
        _, first = np.unique((corners[:, 0] * n + corners[:, 1]) * n + corners[:, 2],
                             return_index=True)  # fmt: skip
    else:
        _, first = np.unique(corners, axis=0, return_index=True)
    if len(first) < len(faces):
        log.info(
            "%s: dropped %d faces given twice (the same three corners)",
            name,
            len(faces) - len(first),
        )
        faces = faces[np.sort(first)]
    pairs = _edge_pairs(faces)
    kept = _without_debris(vertices, faces, name, pairs)
    if kept is not None:
        faces, pairs = kept, _edge_pairs(kept)
    if not pairs.same.any() or not pairs.closed:
        return faces  # nothing to turn, or refused for what else is wrong
    turned = _wound_alike(faces, pairs)
    if _edge_pairs(turned).same.any():
        return faces  # not orientable this way: the check says what is wrong
    log.warning(
        "%s: %d faces were wound against their neighbours; turned them to agree",
        name,
        int((turned != faces).any(axis=1).sum()),
    )
    return turned


@dataclass(frozen=True)
class _EdgePairs:
    """Faces that share an edge: ``a[k]`` and ``b[k]``, the edge's first two faces."""

    a: np.ndarray
    b: np.ndarray
    same: np.ndarray
    """(k,) bool: both faces run the edge the same way (they disagree in winding)."""
    closed: bool
    """Every edge in exactly two faces."""


def _edge_pairs(faces: np.ndarray) -> _EdgePairs:
    """The pairs of faces across each edge (an edge in three faces gives two pairs)."""
    m = len(faces)
    tail = faces.reshape(-1)
    head = np.roll(faces, -1, axis=1).reshape(-1)
    span = int(faces.max()) + 1 if m else 1
    key = np.minimum(tail, head).astype(np.int64) * span + np.maximum(tail, head)
    order = np.argsort(key, kind="stable")
    key, owner, tail = key[order], np.repeat(np.arange(m), 3)[order], tail[order]
    shared = key[1:] == key[:-1]
    _, counts = np.unique(key, return_counts=True)
    return _EdgePairs(
        a=owner[:-1][shared],
        b=owner[1:][shared],
        same=tail[:-1][shared] == tail[1:][shared],
        closed=bool(len(counts)) and bool((counts == 2).all()),
    )


DEBRIS_SHARE = 0.01
"""A piece apart from the surface with less than this share of its area is debris (a
scan's floating speck) and is dropped."""


def _without_debris(
    vertices: np.ndarray, faces: np.ndarray, name: str, pairs: _EdgePairs
) -> np.ndarray | None:
    """The faces without stray pieces apart from the surface, or None if none goes.

    Pieces joined through shared edges; every piece but the largest, when together they have
    less than :data:`DEBRIS_SHARE` of the area, goes, with a warning. A
    stray triangle was refused as "a hole: fill it", which no hole-filler mends.
    Two real parts (neither that small) are left for the check to refuse.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = len(faces)
    if m < 2:
        return None
    graph = coo_matrix((np.ones(len(pairs.a)), (pairs.a, pairs.b)), shape=(m, m))
    count, label = connected_components(graph, directed=False)
    if count == 1:
        return None
    c = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
    piece_area = np.bincount(label, weights=area, minlength=count)
    main = int(np.argmax(piece_area))
    others = np.flatnonzero(np.arange(count) != main)
    # all of them together, not each: 120 equal parts are each under 1 % of the
    # area, yet dropping all but one would keep 1/120 of the model
    if not piece_area[others].sum() < DEBRIS_SHARE * area.sum():  # by area
        return None  # a part of its own among them: refused as several components
    log.warning(
        "%s: dropped %d stray %s apart from the surface (%d faces, %.2g %% of "
        "its area)",
        name,
        len(others),
        "piece" if len(others) == 1 else "pieces",
        int((label != main).sum()),
        100.0 * piece_area[others].sum() / area.sum(),
    )
    return faces[label == main]


def _wound_alike(faces: np.ndarray, pairs: _EdgePairs) -> np.ndarray:
    """The faces of a closed manifold, wound alike: the fewer turned to agree.

    Two faces across an edge agree when they run it in opposite directions. A
    breadth-first walk over the faces from face 0 turns each face whose edge with
    the face it was reached from runs the same way in both (which face is turned
    where the surface cannot be oriented, the check after this finds).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order

    m = len(faces)
    a, b = np.concatenate([pairs.a, pairs.b]), np.concatenate([pairs.b, pairs.a])
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(m, m)).tocsr()
    visit, parent = breadth_first_order(graph, 0, directed=False)
    # whether each face's tree edge to its parent disagrees: looked up by pair key
    pair_key = a.astype(np.int64) * m + b
    order = np.argsort(pair_key)
    child = visit[1:]
    at = order[
        np.searchsorted(pair_key[order], parent[child].astype(np.int64) * m + child)
    ]
    disagrees = np.zeros(m, bool)
    disagrees[child] = np.concatenate([pairs.same, pairs.same])[at]
    flip = np.zeros(m, bool)
    for f in child.tolist():  # parents come first in a breadth-first order
        flip[f] = flip[parent[f]] ^ disagrees[f]
    if flip.sum() > m / 2:  # turn the fewer: face 0 was one of those wound wrong
        flip = ~flip
    turned = faces.copy()
    turned[flip] = turned[flip][:, ::-1]
    return turned


FLAT_VOLUME = 1e-6
"""A surface enclosing less than this fraction of its bounding cube is refused as flat."""
CROSSING_FACES = (8, 0.002)
"""A surface is refused as passing through itself when more faces than the larger of
these (a count, a fraction of all faces) cross another: a few crossings in a tiny fold
of a scan (bunny.obj has 3 pairs) change nothing that fabkit builds."""


def _check_bounds_a_solid(vertices: np.ndarray, faces: np.ndarray, name: str) -> None:
    """Refuse a surface that passes through itself (:mod:`fabkit.geometry.crossing`)."""
    from fabkit.geometry.crossing import crossing_faces

    pairs = crossing_faces(vertices, faces)
    if not len(pairs):
        return
    involved = np.unique(pairs)
    where = vertices[faces[involved]].mean(axis=(0, 1))
    extent = float(np.ptp(vertices, axis=0).max())
    near = ", ".join(f"{v:.4g}" if abs(v) > 1e-6 * extent else "0" for v in where)
    count, fraction = CROSSING_FACES
    if len(involved) > max(count, fraction * len(faces)):
        raise TopologyError(
            f"{name}: the surface passes through itself ({len(pairs)} pairs of faces "
            f"cross, {len(involved)} faces of {len(faces)}, around {near} in the "
            "file's units): it bounds no single solid; repair it (remesh it, or "
            "make it one solid with a boolean union in a mesh editor)"
        )
    log.info(
        "%s: %d pairs of faces cross in a small fold around %s; left as they are",
        name,
        len(pairs),
        near,
    )


def subdivide(surface: Surface) -> Surface:
    """Split every triangle into four at its edge midpoints; the shape is unchanged."""
    import trimesh  # heavy import kept out of module level

    vertices, faces = trimesh.remesh.subdivide(
        np.asarray(surface.vertices), np.asarray(surface.faces)
    )
    return Surface(
        vertices=vertices, faces=faces, name=surface.name, transform=surface.transform
    )
