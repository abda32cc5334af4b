"""The input surface: a closed, oriented, manifold triangle mesh in millimetres.

:class:`Surface` is the value that the ``surface`` stage gives and the ``tessellate``,
``dual`` and ``optimize`` stages read. Its connectivity (edges, face adjacency, vertex
fans) is derived lazily and cached; the arrays themselves are read-only.

:func:`check_closed_manifold` is the one place that decides whether a triangle mesh is
usable, and says what is wrong with it when it is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from fabkit.errors import InvalidInputError, TopologyError, counted

__all__ = ["Surface", "check_closed_manifold", "closest_points", "describe_topology"]


def _frozen(array: np.ndarray, dtype: type, width: int, name: str) -> np.ndarray:
    a = np.array(array, dtype=dtype)
    if a.ndim != 2 or a.shape[1] != width:
        raise InvalidInputError(f"{name} must be (n, {width}), got shape {a.shape}")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False, kw_only=True)
class Surface:
    """A closed triangle mesh, millimetres, +Z up, faces oriented outward.

    Parameters
    ----------
    vertices : (n, 3) float64, mm
    faces : (m, 3) int64
        Counter-clockwise seen from outside.
    name : str
        Where the mesh came from (a file name), used in messages.
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = "surface"
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) float64: from the source file's coordinates to these, in mm."""

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "vertices", _frozen(self.vertices, np.float64, 3, "vertices")
        )
        object.__setattr__(self, "faces", _frozen(self.faces, np.int64, 3, "faces"))
        object.__setattr__(
            self, "transform", _frozen(self.transform, np.float64, 4, "transform")
        )
        if self.transform.shape != (4, 4):
            shape = self.transform.shape
            raise InvalidInputError(f"transform must be (4, 4), got shape {shape}")
        if self.faces.size and (
            self.faces.min() < 0 or self.faces.max() >= len(self.vertices)
        ):
            raise InvalidInputError(f"{self.name}: face indices out of range")

    # -- geometry ---------------------------------------------------------------------
    @cached_property
    def corners(self) -> np.ndarray:
        """(m, 3, 3) float64, mm: the corner positions of every face."""
        return self.vertices[self.faces]

    @cached_property
    def face_cross(self) -> np.ndarray:
        """(m, 3) float64: (b - a) x (c - a), twice the area along the normal."""
        c = self.corners
        return np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(m,) float64, mm^2."""
        return 0.5 * np.linalg.norm(self.face_cross, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(m, 3) float64, unit outward normals."""
        n = self.face_cross
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    @cached_property
    def face_centroids(self) -> np.ndarray:
        """(m, 3) float64, mm."""
        return self.corners.mean(axis=1)

    @property
    def area(self) -> float:
        """Total surface area, mm^2."""
        return float(self.face_areas.sum())

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64, mm: the lower and upper corner of the bounding box."""
        return np.array([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def diagonal(self) -> float:
        """Length of the bounding-box diagonal, mm."""
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    # -- connectivity -----------------------------------------------------------------
    @cached_property
    def half_edges(self) -> np.ndarray:
        """(m, 3, 2) int64: half-edge k of face f runs from corner k to corner k+1."""
        return _half_edges(self.faces).reshape(-1, 3, 2)

    @cached_property
    def face_adjacency(self) -> np.ndarray:
        """(m, 3) int64: the face across half-edge k of face f (closed meshes only)."""
        he = self.half_edges.reshape(-1, 2)
        n = len(self.vertices)
        key = he[:, 0] * n + he[:, 1]
        twin = he[:, 1] * n + he[:, 0]
        order = np.argsort(key, kind="stable")
        pos = np.searchsorted(key[order], twin)
        pos = np.minimum(pos, len(key) - 1)
        found = key[order][pos] == twin
        if not found.all():
            raise TopologyError(
                f"{self.name}: {int((~found).sum())} half-edges have no twin; "
                "the surface must be closed and consistently oriented"
            )
        return (order[pos] // 3).reshape(-1, 3)

    @cached_property
    def vertex_faces(self) -> np.ndarray:
        """(n, d) int64: faces around each vertex, padded with -1 (d = largest valence)."""
        m = len(self.faces)
        v = self.faces.ravel()
        f = np.repeat(np.arange(m), 3)
        order = np.argsort(v, kind="stable")
        v, f = v[order], f[order]
        counts = np.bincount(v, minlength=len(self.vertices))
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(len(v)) - start[v]
        out = np.full((len(self.vertices), int(counts.max(initial=1))), -1, np.int64)
        out[v, slot] = f
        return out

    @cached_property
    def euler_characteristic(self) -> int:
        """V - E + F of the triangle mesh."""
        n_edges = len(self.faces) * 3 // 2
        return len(self.vertices) - n_edges + len(self.faces)

    @property
    def genus(self) -> int:
        """Genus of the closed, connected surface."""
        return (2 - self.euler_characteristic) // 2


def describe_topology(vertices: np.ndarray, faces: np.ndarray) -> dict[str, int]:
    """Count what stands between a triangle mesh and a closed oriented 2-manifold.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    dict
        ``boundary_edges``, ``holes`` (boundary loops), ``nonmanifold_edges``
        (used by more than two faces), ``flipped_edges`` (used twice in the same
        direction), ``nonmanifold_vertices``, ``components``, ``unused_vertices``.
    """
    n, m = len(vertices), len(faces)
    he = _half_edges(faces)
    undirected, inverse, uses = np.unique(
        he.min(axis=1) * n + he.max(axis=1), return_inverse=True, return_counts=True
    )
    _, d_uses = np.unique(he[:, 0] * n + he[:, 1], return_counts=True)
    boundary = uses == 1
    # holes: connected components of the boundary-edge graph
    b_edges = np.stack([undirected[boundary] // n, undirected[boundary] % n], axis=1)
    holes = 0
    if len(b_edges):
        g = sp.coo_matrix(
            (np.ones(len(b_edges)), (b_edges[:, 0], b_edges[:, 1])), shape=(n, n)
        )
        _, comp = connected_components(g, directed=False)
        holes = len(np.unique(comp[np.unique(b_edges)]))
    components = _face_components(m, inverse)[0]
    # non-manifold vertices: the faces around a vertex must form one edge-connected fan
    nonmanifold_vertices = _count_split_fans(n, faces, inverse, uses)
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    return {
        "boundary_edges": int(boundary.sum()),
        "holes": int(holes),
        "nonmanifold_edges": int((uses > 2).sum()),
        "flipped_edges": int((d_uses > 1).sum()),
        "nonmanifold_vertices": int(nonmanifold_vertices),
        "components": int(components),
        "unused_vertices": int((~used).sum()),
    }


def _count_split_fans(
    n: int, faces: np.ndarray, edge_id: np.ndarray, uses: np.ndarray
) -> int:
    """Vertices whose incident faces fall into more than one edge-connected fan."""
    m = len(faces)
    # corner c = (face f, slot k); the two edges of the face at that corner
    edge_id = edge_id.reshape(m, 3)
    corner_v = faces.ravel()
    e_out = edge_id.ravel()  # edge k runs from corner k
    e_in = np.roll(edge_id, 1, axis=1).ravel()  # edge k-1 arrives at corner k
    corners = np.arange(3 * m)
    # join two corners of the same vertex that share an edge
    keys = np.concatenate([corner_v * len(uses) + e_out, corner_v * len(uses) + e_in])
    ids = np.concatenate([corners, corners])
    order = np.argsort(keys, kind="stable")
    k, i = keys[order], ids[order]
    same = k[1:] == k[:-1]
    g = sp.coo_matrix(
        (np.ones(int(same.sum())), (i[:-1][same], i[1:][same])), shape=(3 * m,) * 2
    )
    _, fan = connected_components(g, directed=False)
    fans_per_vertex = np.bincount(
        np.unique(corner_v * (3 * m) + fan) // (3 * m), minlength=n
    )
    return int((fans_per_vertex > 1).sum())


def _half_edges(faces: np.ndarray) -> np.ndarray:
    """(3 m, 2): the half-edges of the faces, face k's at rows 3k, 3k + 1, 3k + 2."""
    return np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2)


def _face_components(m: int, edge_of: np.ndarray) -> tuple[int, np.ndarray]:
    """Faces joined through shared edges: (count, label per face).

    ``edge_of``: the undirected edge of each of the 3 m half-edges (face k's are
    3k, 3k + 1, 3k + 2).
    """
    if not m:
        return 0, np.zeros(0, dtype=np.int64)
    face_of = np.repeat(np.arange(m), 3)
    order = np.argsort(edge_of, kind="stable")
    sorted_edges = edge_of[order]
    same = sorted_edges[1:] == sorted_edges[:-1]
    a, b = face_of[order][:-1][same], face_of[order][1:][same]
    g = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(m, m))
    count, label = connected_components(g, directed=False)
    return int(count), label


COMPONENTS_COMPARED = 50
"""The largest components whose boxes :func:`_components_remedy` compares."""


def _components_remedy(vertices: np.ndarray, faces: np.ndarray) -> str:
    """What to do about a mesh of several components, by how their boxes lie.

    Boxes that overlap without one holding the other: shells that pass through each
    other (parts modelled touching, exported unjoined), which a boolean union makes
    one surface. A box inside another's: most likely a hollow model's inner wall,
    or a part inside a part. Apart: separate parts.
    """
    n = len(vertices)
    he = _half_edges(faces)
    edge = np.unique(he.min(axis=1) * n + he.max(axis=1), return_inverse=True)[1]
    count, label = _face_components(len(faces), edge)
    corners = vertices[faces]  # (m, 3, 3)
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    np.minimum.at(lo, label, corners.min(axis=1))
    np.maximum.at(hi, label, corners.max(axis=1))
    sizes = np.bincount(label, minlength=count)
    largest = int(np.argmax(sizes))
    keep = f"keep the largest ({counted(int(sizes[largest]), 'face')} of {len(faces)})"
    # the largest pieces only: a scan in ten thousand fragments made pairwise tables
    # of a hundred million entries
    big = np.argsort(-sizes, kind="stable")[:COMPONENTS_COMPARED]
    lo, hi, sizes = lo[big], hi[big], sizes[big]
    count = len(big)
    overlap = (lo[:, None] < hi[None]) & (lo[None] < hi[:, None])
    overlap = overlap.all(axis=2) & ~np.eye(count, dtype=bool)
    inside = (lo[:, None] >= lo[None]).all(axis=2) & (hi[:, None] <= hi[None]).all(
        axis=2
    )  # inside[i, j]: i's box within j's
    crossing = overlap & ~inside & ~inside.T
    if crossing.any():
        pairs = int(crossing.sum()) // 2
        which = (
            "two of them overlap" if pairs == 1 else f"{pairs} pairs of them overlap"
        )
        return (
            f"{which}, as shells that pass through each other do: join them with a "
            f"boolean union in the modeller, or {keep}"
        )
    if (overlap & inside).any():
        outer = int(np.argmax(np.prod(hi - lo, axis=1)))
        return (
            "one lies inside another (a hollow model's inner wall, or a part within a "
            f"part): keep the outer surface ({counted(int(sizes[outer]), 'face')} of "
            f"{len(faces)})"
        )
    return f"they lie apart: {keep}, or join them into one piece in the modeller"


def check_closed_manifold(vertices: np.ndarray, faces: np.ndarray, name: str) -> None:
    """Raise :class:`TopologyError` unless the mesh is one closed, oriented 2-manifold.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    name : str
        The file name, which starts every message.

    Raises
    ------
    TopologyError
        One line: what is wrong, how much of it, and how to fix it.
    """
    if len(faces) < 4:
        raise TopologyError(
            f"{name}: {len(faces)} faces; a closed surface needs at least 4"
        )
    t = describe_topology(vertices, faces)
    if t["nonmanifold_edges"]:
        raise TopologyError(
            f"{name}: {counted(t['nonmanifold_edges'], 'edge')} "
            f"{'is' if t['nonmanifold_edges'] == 1 else 'are'} shared by more than two "
            "faces; "
            "the surface must be a 2-manifold - separate the touching sheets"
        )
    if t["boundary_edges"]:
        raise TopologyError(
            f"{name}: {counted(t['boundary_edges'], 'boundary edge')} in "
            f"{counted(t['holes'], 'hole')}; "
            "the surface must be closed - fill the holes first"
        )
    if t["nonmanifold_vertices"]:
        raise TopologyError(
            f"{name}: {counted(t['nonmanifold_vertices'], 'vertex', 'vertices')} "
            f"{'joins' if t['nonmanifold_vertices'] == 1 else 'join'} surface parts at "
            "a single point; "
            "the surface must be a 2-manifold - split those vertices (where two "
            "shells touch or pass through each other there, join them with a "
            "boolean union in the modeller first)"
        )
    if t["components"] != 1:
        raise TopologyError(
            f"{name}: {t['components']} separate components; fabkit builds one connected "
            f"surface - {_components_remedy(vertices, faces)}"
        )
    if t["flipped_edges"]:
        raise TopologyError(
            f"{name}: faces are not consistently oriented "
            f"({counted(t['flipped_edges'], 'edge')} "
            f"{'runs' if t['flipped_edges'] == 1 else 'run'} the same way in both "
            "faces); re-orient the faces consistently"
        )


def _closest_on_triangles(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """Closest point of each triangle (a, b, c) to p; all (n, 3). Regions after Ericson."""

    def dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.einsum("...i,...i->...", u, v)

    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[..., None] + ac * w[..., None]  # inside the face
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out = np.where(on_bc[..., None], b + (c - b) * t[..., None], out)
        t = d2 / (d2 - d6)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out = np.where(on_ac[..., None], a + ac * t[..., None], out)
        out = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, out)
        t = d1 / (d1 - d3)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out = np.where(on_ab[..., None], a + ab * t[..., None], out)
        out = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, out)
        out = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, out)
    return out


def closest_points(
    surface: Surface, points: np.ndarray, candidates: int = 16
) -> np.ndarray:
    """The closest point of the surface to each point, (n, 3) -> (n, 3), mm.

    Exact among the ``candidates`` triangles whose centroids are nearest, which is the
    true closest point for points near a finely triangulated surface (the use here:
    keeping a coarse mesh's vertices on its input).
    """
    from scipy.spatial import cKDTree

    tree = surface.__dict__.get("_centroid_tree")
    if tree is None:
        tree = cKDTree(surface.face_centroids)
        surface.__dict__["_centroid_tree"] = tree
    points = np.asarray(points, np.float64)
    k = min(candidates, len(surface.faces))
    _, near = tree.query(points, k=k)
    near = near.reshape(len(points), k)
    corners = surface.corners[near]  # (n, k, 3, 3)
    p = np.broadcast_to(points[:, None, :], (len(points), k, 3))
    best = _closest_on_triangles(
        p, corners[:, :, 0], corners[:, :, 1], corners[:, :, 2]
    )
    d = np.linalg.norm(best - p, axis=2)
    pick = np.argmin(d, axis=1)
    return best[np.arange(len(points)), pick]
