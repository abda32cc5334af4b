"""Small closed test surfaces, about 200 mm across, built in memory.

``icosphere`` (genus 0), ``torus`` (genus 1) and ``voxel_plate`` (genus 3) are the
shapes the tessellation and dual tests run on; :func:`voxel_surface` turns any
face-connected set of unit cubes whose boundary is a 2-manifold into a
:class:`~fabkit.geometry.surface.Surface`.
"""

from __future__ import annotations

import itertools
from functools import cache

import numpy as np
import trimesh
from scipy import ndimage

from fabkit.geometry.surface import Surface

SIZE_MM = 200.0
"""Length of the longest side of every shape's bounding box."""

# the six faces of a unit cube: outward normal axis and sign, and the four corners of
# the face counter-clockwise seen from outside (offsets from the cube's low corner)
_CUBE_FACES = {
    (0, -1): ((0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)),
    (0, +1): ((1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)),
    (1, -1): ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)),
    (1, +1): ((0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)),
    (2, -1): ((0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)),
    (2, +1): ((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)),
}

_FACE_NEIGHBOURS = np.zeros((3, 3, 3), bool)  # the 6-neighbourhood for ndimage.label
_FACE_NEIGHBOURS[1, 1, :] = _FACE_NEIGHBOURS[1, :, 1] = _FACE_NEIGHBOURS[:, 1, 1] = True


def _scaled(vertices: np.ndarray, faces: np.ndarray, name: str) -> Surface:
    """Centre on the origin and scale so the longest bounding-box side is SIZE_MM."""
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    v = (v - (lo + hi) / 2) * (SIZE_MM / float((hi - lo).max()))
    return Surface(vertices=v, faces=np.asarray(faces, np.int64), name=name)


def _manifold_corners(filled: np.ndarray) -> np.ndarray:
    """Per lattice point, whether the boundary surface is a 2-manifold there.

    ``filled`` is padded by one empty voxel on every side. Around a lattice point lie
    eight voxels (a 2x2x2 block); the boundary is a disk there exactly when both the
    filled and the empty voxels of the block are face-connected within the block. A
    diagonal pair across an edge (the edge-only contact) always fails one of the two, so
    this covers edge contacts as well as vertex-only contacts.
    """
    shape = np.array(filled.shape) - 1
    ok = np.ones(shape, bool)
    for corner in itertools.product(*(range(s) for s in shape)):
        x, y, z = corner
        block = filled[x : x + 2, y : y + 2, z : z + 2]
        for part in (block, ~block):
            if part.any() and ndimage.label(part, structure=_FACE_NEIGHBOURS)[1] > 1:
                ok[corner] = False
    return ok


def voxel_triangles(filled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The boundary squares of the voxels as outward triangles, without any checks.

    Returns integer-coordinate vertices (welded) and (2 * squares, 3) faces; the
    result is a 2-manifold only for voxels that :func:`voxel_surface` accepts.
    """
    filled = np.asarray(filled, bool)
    padded = np.pad(filled, 1)
    index: dict[tuple[int, int, int], int] = {}
    triangles: list[tuple[int, int, int]] = []

    def vertex(p: tuple[int, int, int]) -> int:
        return index.setdefault(p, len(index))

    for cube in map(tuple, np.argwhere(filled)):
        for (axis, sign), quad in _CUBE_FACES.items():
            nb = [int(c) + 1 for c in cube]
            nb[axis] += sign
            if padded[tuple(nb)]:
                continue
            a, b, c, d = (
                vertex(tuple(int(cube[i]) + q[i] for i in range(3))) for q in quad
            )
            triangles += [(a, b, c), (a, c, d)]
    vertices = np.array(sorted(index, key=index.__getitem__), np.float64)
    return vertices.reshape(-1, 3), np.array(triangles, np.int64).reshape(-1, 3)


def voxel_surface(filled: np.ndarray, name: str = "voxels") -> Surface:
    """The outward-oriented boundary of a set of unit cubes, as triangles.

    Parameters
    ----------
    filled : (a, b, c) bool
        Which voxels are solid.
    name : str

    Returns
    -------
    Surface
        Every boundary square split into two triangles, vertices welded by their integer
        coordinates, centred and scaled to SIZE_MM.

    Raises
    ------
    ValueError
        The voxels are empty, not face-connected, enclose a cavity, or touch along an
        edge or at a vertex only (the boundary would not be a 2-manifold).
    """
    filled = np.asarray(filled, bool)
    if filled.ndim != 3:
        raise ValueError(f"filled must be 3D, got shape {filled.shape}")
    if not filled.any():
        raise ValueError("no voxel is filled")
    padded = np.pad(filled, 1)
    if ndimage.label(padded, structure=_FACE_NEIGHBOURS)[1] != 1:
        raise ValueError("the filled voxels are not face-connected")
    if ndimage.label(~padded, structure=_FACE_NEIGHBOURS)[1] != 1:
        raise ValueError("the filled voxels enclose a cavity")
    bad = np.argwhere(~_manifold_corners(padded))
    if len(bad):
        raise ValueError(
            f"{len(bad)} lattice points where voxels touch along an edge or at a "
            f"vertex only (first: lattice point {tuple(int(c) for c in bad[0])})"
        )
    vertices, triangles = voxel_triangles(filled)
    return _scaled(vertices, triangles, name)


def plate_voxels(
    nx: int = 7, ny: int = 3, nz: int = 1, holes=((1, 1), (3, 1), (5, 1))
) -> np.ndarray:
    """A plate of ``nx x ny x nz`` voxels with square 1x1 holes through it."""
    filled = np.ones((nx, ny, nz), bool)
    for x, y in holes:
        filled[x, y, :] = False
    return filled


@cache
def icosphere(subdivisions: int = 2) -> Surface:
    """A sphere (genus 0): trimesh's icosphere, 320 triangles by default."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return _scaled(mesh.vertices, mesh.faces, "icosphere")


@cache
def torus() -> Surface:
    """A ring torus (genus 1) with radii 2 : 1, 1152 triangles."""
    mesh = trimesh.creation.torus(
        major_radius=2.0, minor_radius=1.0, major_sections=32, minor_sections=18
    )
    return _scaled(mesh.vertices, mesh.faces, "torus")


@cache
def voxel_plate() -> Surface:
    """The genus-3 plate: 7 x 3 x 1 voxels with three holes, 140 triangles."""
    return voxel_surface(plate_voxels(), name="voxel_plate")


SHAPES = {"icosphere": icosphere, "torus": torus, "voxel_plate": voxel_plate}
"""Name to builder; each builder caches its Surface (they are immutable)."""


def beam_height_error(
    heights: np.ndarray, stock: tuple[float, ...], target: float, tol: float
) -> np.ndarray:
    """(E, 2): how far each beam end's height is outside its bounds, mm.

    Written here from the definition, independently of the solver: a beam is cut from
    one height, the stock height nearest to the mean of its two ends (or the target),
    and both ends must be within tol of it.
    """
    levels = np.array(stock or (target,), float)
    mean = heights.mean(axis=1)
    level = levels[np.argmin(np.abs(mean[:, None] - levels[None, :]), axis=1)]
    return np.maximum(level[:, None] - tol - heights, 0) + np.maximum(
        heights - level[:, None] - tol, 0
    )


def read_obj(path) -> tuple[np.ndarray, list[list[int]]]:
    """(vertices (n, 3), faces as 0-based index lists) of an OBJ file, read here
    independently of fabkit's writer (``v`` and ``f`` lines; ``f 1/2/3`` forms too)."""
    vertices, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            vertices.append([float(v) for v in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(i.split("/")[0]) - 1 for i in line.split()[1:]])
    return np.array(vertices), faces


def thin_capsule_args(folder) -> list[str]:
    """A capsule 60 mm across and 300 mm long, as STL in ``folder``, with the
    ``--sites`` and ``--size`` under which its 40 mm beams of opposite sides pass
    through each other: the mesh argument and options of ``fabkit design``.
    """
    path = folder / "capsule.stl"
    trimesh.creation.capsule(height=240, radius=30, count=[24, 24]).export(path)
    return [str(path), "--sites", "24", "--size", "500"]


def segment_meets_slab(start, end, part, t: float, grow: float = 0.0) -> bool:
    """Whether a point of the segment (sampled 0.1 mm apart) lies inside ``part``'s
    slab, ``t`` thick, grown by ``grow`` mm all round: a cable tie's path, tested
    against a part put back in place by its ``to_3d``."""
    from shapely import contains_xy
    from shapely.geometry import Polygon

    n = max(2, int(np.linalg.norm(end - start) / 0.1))
    path = start + np.linspace(0.0, 1.0, n)[:, None] * (end - start)
    local = (path - part.to_3d[:3, 3]) @ part.to_3d[:3, :3]
    within = np.abs(local[:, 2]) < 0.5 * t + grow
    rim = Polygon(part.outline).buffer(grow)
    return bool(contains_xy(rim, local[within, 0], local[within, 1]).any())
