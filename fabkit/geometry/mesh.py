"""Reading surface meshes: the ``surface`` stage, and fabkit's only use of trimesh.

:func:`load_surface` reads STL, OBJ, PLY or OFF, repairs what is safe to repair (welds
duplicate vertices, drops zero-area faces, turns an inside-out mesh outward), refuses
everything else with a one-line :class:`~fabkit.errors.TopologyError`, then turns the
model's up axis to +Z and scales it so the longest side of its bounding box is
``size_mm``. The tessellation stage reads the :class:`~fabkit.geometry.surface.Surface`
it returns.
"""

from __future__ import annotations

import logging
import re
from importlib import resources
from pathlib import Path

import numpy as np

from fabkit.errors import InvalidInputError
from fabkit.geometry.surface import Surface, check_closed_manifold

__all__ = [
    "DEFAULT_MODEL_UP",
    "SUPPORTED_SUFFIXES",
    "default_model_path",
    "load_surface",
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


def _read(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh  # heavy import kept out of module level

    obj = path.suffix.lower() == ".obj"
    if obj and _obj_has_unusual_indices(path):
        # trimesh reads index 0 as the first vertex and counts negative indices from
        # the end of the file, so it would load a different surface without a word
        where = _obj_face_problem(path)
        if where is not None:
            raise InvalidInputError(
                f"{path.name}: {where}; export it again as STL, OBJ, PLY or OFF"
            )
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises many kinds; all mean "cannot read"
        where = _obj_face_problem(path) if obj else None
        reason = where or " ".join(str(err).split()) or type(err).__name__
        raise InvalidInputError(
            f"{path.name}: cannot read the file ({reason}); "
            "export it again as STL, OBJ, PLY or OFF"
        ) from err
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), np.int64)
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
            f"{path.name}: {bad} vertices have NaN or infinite coordinates; "
            "remove or repair them in the modelling program"
        )
    return vertices, faces


_UNUSUAL_OBJ_INDEX = re.compile(rb"(?m)^f[^\n]*?[ \t](?:-|0+(?:[/ \t\r]|$))")


def _obj_has_unusual_indices(path: Path) -> bool:
    """Whether an OBJ file has a face index 0 or a negative one (a quick scan)."""
    try:
        return _UNUSUAL_OBJ_INDEX.search(path.read_bytes()) is not None
    except OSError:
        return False


def _obj_face_problem(path: Path) -> str | None:
    """The first OBJ face line that names a vertex the file does not have, if any.

    OBJ counts vertices from 1 over the whole file; a negative index counts back from
    the last vertex read so far. trimesh reports a bad index without its line.
    """
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return None
    total = sum(1 for line in lines if line.startswith("v ") or line.startswith("v\t"))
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


def _weld(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Merge coincident vertices, drop degenerate faces and unused vertices."""
    scale = float(np.ptp(vertices, axis=0).max()) or 1.0
    key = np.round(vertices / (scale * 1e-9)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    welded = len(vertices) - len(first)
    faces = inverse[faces]
    vertices = vertices[first]
    repeated = (
        (faces[:, 0] == faces[:, 1])
        | (faces[:, 1] == faces[:, 2])
        | (faces[:, 2] == faces[:, 0])
    )
    c = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
    zero = repeated | (area <= 1e-12 * max(float(area.mean()), 1e-300))
    faces = faces[~zero]
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], welded, int(zero.sum())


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
    if path.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise InvalidInputError(
            f"{path.name}: unknown mesh type {path.suffix!r}; use one of "
            + ", ".join(SUPPORTED_SUFFIXES)
        )
    if path.is_dir():
        raise InvalidInputError(
            f"{path.name}: is a folder ({path}), not a mesh file; give the file"
        )
    if not path.is_file():
        raise InvalidInputError(
            f"{path.name}: no such file ({path}); "
            "check the path and the working directory"
        )
    vertices, faces = _read(path)
    vertices, faces, welded, dropped = _weld(vertices, faces)
    if welded or dropped:
        log.info(
            "%s: welded %d duplicate vertices, dropped %d zero-area faces",
            path.name,
            welded,
            dropped,
        )
    check_closed_manifold(vertices, faces, path.name)

    # about the centroid: far from the origin (e.g. UTM coordinates) the sum cancels out
    c = (vertices - vertices.mean(axis=0))[faces]
    volume = float(
        np.einsum("ij,ij->i", c[:, 0], np.cross(c[:, 1], c[:, 2])).sum() / 6.0
    )
    if volume < 0:
        log.info("%s: faces point inward; turned them outward", path.name)
        faces = faces[:, ::-1].copy()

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


def subdivide(surface: Surface) -> Surface:
    """Split every triangle into four at its edge midpoints; the shape is unchanged."""
    import trimesh  # heavy import kept out of module level

    vertices, faces = trimesh.remesh.subdivide(
        np.asarray(surface.vertices), np.asarray(surface.faces)
    )
    return Surface(
        vertices=vertices, faces=faces, name=surface.name, transform=surface.transform
    )
