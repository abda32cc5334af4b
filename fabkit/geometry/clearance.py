"""Beams that pass through each other: the clearance between beams that share no joint.

Beams meet only at their joints: two beams with a joint in common cross there by
design (the joint cylinders trim them back). Any other pair must keep apart by at
least the material's thickness, or their slabs overlap and the structure cannot be
put together. Where the model is thinner than about twice the beam height (a leg, a
thin handle, a narrow waist), the beams of opposite sides, each offset inwards by
its height, reach through one another; no tessellation of that model at that size
avoids it.

Distances are between the beams' mid-quads (v_i^-, v_i^+, v_j^+, v_j^-; the callers
pass them trimmed at their joints, :func:`fabkit.geometry.joints.trimmed_quads`, as
the parts stage cuts them: a trimmed end moves square to its joint's normal edge and
can stand out of the untrimmed quad where the beam's height changes), each split
into two triangles: 0 where they intersect, else the least of the vertex-to-triangle
and edge-to-edge distances, which is the exact distance of two disjoint triangles.
Candidate pairs come from a k-d tree on the quads' centres, so the check is about
linear in the number of beams.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "CLASH_CAUSES",
    "Clash",
    "beam_clashes",
    "clash_causes",
    "edge_gaps",
    "near_pairs",
    "quad_distances",
    "segment_distances",
    "surface_gap",
    "triangle_distances",
]

_TRIANGLES = np.array([[0, 1, 2], [0, 2, 3]])
"""A quad's two triangles, by corner."""


@dataclass(frozen=True)
class Clash:
    """Two beams (edge indices) closer than the clearance; ``at`` is midway, mm."""

    beams: tuple[int, int]
    distance_mm: float
    at_mm: tuple[float, float, float]


def beam_clashes(
    quads: np.ndarray, edges: np.ndarray, clearance_mm: float
) -> list[Clash]:
    """Pairs of beams that share no joint and come closer than ``clearance_mm``.

    Parameters
    ----------
    quads : (E, 4, 3) float
        Beam mid-quads, mm.
    edges : (E, 2) int
        The joints (vertices) at each beam's ends.
    clearance_mm : float
        The least distance allowed between beams that share no joint: the material
        thickness (two slabs, each half of it on either side of its quad).

    Returns
    -------
    list of Clash
        Closest first.

    Examples
    --------
    Two beams 4 mm apart, one above the other, and a third far away:

    >>> q = np.array([[0, 0, 0], [10, 0, 0], [10, 0, 5], [0, 0, 5]], float)
    >>> quads = np.stack([q, q + [0, 4, 0], q + [0, 50, 0]])
    >>> clash, = beam_clashes(quads, np.array([[0, 1], [2, 3], [4, 5]]), 6.0)
    >>> clash.beams, round(clash.distance_mm, 6)
    ((0, 1), 4.0)
    """
    quads = np.asarray(quads, float)
    edges = np.asarray(edges)
    a, b = near_pairs(quads, edges, clearance_mm)
    if not len(a):
        return []
    # every pair of triangles of the two quads: 4 per pair of beams
    ta = quads[a][:, _TRIANGLES]  # (P, 2, 3, 3)
    tb = quads[b][:, _TRIANGLES]
    tri_a = np.repeat(ta, 2, axis=1).reshape(-1, 3, 3)
    tri_b = np.tile(tb, (1, 2, 1, 1)).reshape(-1, 3, 3)
    dist, pa, pb = triangle_distances(tri_a, tri_b)
    dist = dist.reshape(-1, 4)
    best = dist.argmin(axis=1)
    rows = np.arange(len(a)) * 4 + best
    found = dist[np.arange(len(a)), best] < clearance_mm
    out = [
        Clash(
            (int(a[k]), int(b[k])),
            float(dist[k, best[k]]),
            tuple(float(v) for v in 0.5 * (pa[rows[k]] + pb[rows[k]])),
        )
        for k in np.flatnonzero(found)
    ]
    return sorted(out, key=lambda c: (c.distance_mm, c.beams))


def near_pairs(
    quads: np.ndarray, edges: np.ndarray, margin_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Quads with no joint in common whose bounding spheres come within ``margin_mm``.

    The candidates any closer test needs, from a k-d tree of the quads' centres;
    returns the two index arrays ``a`` < ``b``.
    """
    from scipy.spatial import cKDTree

    none = np.zeros(0, np.int64)
    if len(quads) < 2:
        return none, none
    centre = quads.mean(axis=1)
    reach = np.linalg.norm(quads - centre[:, None], axis=2).max(axis=1)
    pairs = cKDTree(centre).query_pairs(
        2.0 * float(reach.max()) + margin_mm, output_type="ndarray"
    )
    if not len(pairs):
        return none, none
    a, b = pairs[:, 0], pairs[:, 1]
    near = (
        np.linalg.norm(centre[a] - centre[b], axis=1) <= reach[a] + reach[b] + margin_mm
    )
    near &= ~(edges[a][:, :, None] == edges[b][:, None, :]).any(axis=(1, 2))
    return a[near], b[near]


def quad_distances(points: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Distance from ``points[k]`` to the quad ``quads[k]`` (its two triangles), mm.

    >>> q = np.array([[[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]]], float)
    >>> quad_distances(np.array([[5.0, 5, 3]]), q).tolist()
    [3.0]
    """
    points = np.asarray(points, float)
    tris = np.asarray(quads, float)[:, _TRIANGLES]  # (n, 2, 3, 3)
    first, _ = _point_triangle(points, tris[:, 0])
    second, _ = _point_triangle(points, tris[:, 1])
    return np.minimum(first, second)


def surface_gap(
    points: np.ndarray, vertices: np.ndarray, faces, *, candidates: int = 8
) -> np.ndarray:
    """Distance from each point to a polygon mesh (its faces fanned into triangles).

    Each point is measured against the ``candidates`` triangles whose centres are
    nearest to it, so the result never underestimates the distance and is exact
    wherever one of those triangles is the closest, which for a mesh that follows
    the surface is everywhere (mm, like the input).

    >>> square = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float)
    >>> surface_gap(np.array([[5.0, 5, 3], [20, 5, 0]]), square, [[0, 1, 2, 3]]).tolist()
    [3.0, 10.0]
    """
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, float)
    tris = np.array(
        [(f[0], f[k], f[k + 1]) for f in faces for k in range(1, len(f) - 1)], np.int64
    )
    triangles = vertices[tris]
    k = min(candidates, len(triangles))
    _, nearest = cKDTree(triangles.mean(axis=1)).query(points, k=k)
    nearest = np.asarray(nearest).reshape(len(points), k)
    repeated = np.repeat(np.asarray(points, float), k, axis=0)
    dist, _ = _point_triangle(repeated, triangles[nearest.reshape(-1)])
    return dist.reshape(len(points), k).min(axis=1)


def triangle_distances(
    t1: np.ndarray, t2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance between triangles ``t1[k]`` and ``t2[k]``, with a closest point on each.

    ``t1``, ``t2``: (n, 3, 3). Intersecting triangles are 0 apart (the points are
    where an edge of one passes through the other). Degenerate triangles are
    measured by their edges.
    """
    n = len(t1)
    best = np.full(n, np.inf)
    p1 = np.zeros((n, 3))
    p2 = np.zeros((n, 3))

    def take(d, q1, q2):
        better = d < best
        best[better] = d[better]
        p1[better] = q1[better]
        p2[better] = q2[better]

    for i in range(3):
        s0, s1 = t1[:, i], t1[:, (i + 1) % 3]
        for j in range(3):
            d, q1, q2 = segment_distances(s0, s1, t2[:, j], t2[:, (j + 1) % 3])
            take(d, q1, q2)
    planes_1, planes_2 = _planes(t1), _planes(t2)
    for i in range(3):
        d, q = _point_triangle(t1[:, i], t2, planes_2)
        take(d, t1[:, i], q)
        d, q = _point_triangle(t2[:, i], t1, planes_1)
        take(d, q, t2[:, i])
    for first, second, planes in ((t1, t2, planes_2), (t2, t1, planes_1)):
        for i in range(3):
            hit, point = _segment_through(
                first[:, i], first[:, (i + 1) % 3], second, planes
            )
            if hit.any():
                take(np.where(hit, 0.0, np.inf), point, point)
    return best, p1, p2


def segment_distances(p0, p1, q0, q1):
    """Closest points of segments p0-p1 and q0-q1 (rows), and their distance.

    The usual clamped solution of the two-parameter least-squares problem, with a
    segment of no length treated as a point.
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = np.einsum("ij,ij->i", d1, r)
    b = np.einsum("ij,ij->i", d1, d2)
    tiny = 1e-24
    point_1, point_2 = a <= tiny, e <= tiny
    a_safe = np.where(point_1, 1.0, a)
    e_safe = np.where(point_2, 1.0, e)
    denom = a * e - b * b
    general = np.clip(
        (b * f - c * e) / np.where(denom > tiny * a_safe * e_safe, denom, 1.0), 0.0, 1.0
    )
    general = np.where(denom > tiny * a_safe * e_safe, general, 0.0)  # parallel
    t_general = (b * general + f) / e_safe
    low, high = t_general < 0.0, t_general > 1.0
    s = np.where(low, np.clip(-c / a_safe, 0.0, 1.0), general)
    s = np.where(high, np.clip((b - c) / a_safe, 0.0, 1.0), s)
    t = np.clip(t_general, 0.0, 1.0)
    # one or both segments are points
    s = np.where(point_2, np.clip(-c / a_safe, 0.0, 1.0), s)
    t = np.where(point_2, 0.0, t)
    s = np.where(point_1, 0.0, s)
    t = np.where(point_1, np.clip(f / e_safe, 0.0, 1.0), t)
    t = np.where(point_1 & point_2, 0.0, t)
    c1 = p0 + s[:, None] * d1
    c2 = q0 + t[:, None] * d2
    return np.linalg.norm(c1 - c2, axis=1), c1, c2


def edge_gaps(a, b, edges: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """The distances between the polygon-mesh edges of beams ``a`` and ``b`` (rows), mm."""
    edges = np.asarray(edges)
    vertices = np.asarray(vertices, float)
    ea, eb = edges[np.asarray(a)], edges[np.asarray(b)]
    return segment_distances(
        vertices[ea[:, 0]], vertices[ea[:, 1]], vertices[eb[:, 0]], vertices[eb[:, 1]]
    )[0]


CLASH_CAUSES = {
    "cell": "on two edges of one cell narrower than the beams are high",
    "thin": "where the model is thinner than about twice the beam height, folds "
    "inwards or turns a sharp edge",
    "moved": "whose polygon-mesh edges lie a beam height or more apart, which the "
    "beams stage moved together",
}
"""What brings two beams with no joint in common together, by the name
:func:`clash_causes` gives it."""


def clash_causes(
    pairs,
    edges: np.ndarray,
    vertices: np.ndarray,
    faces,
    height_mm: float,
) -> tuple[np.ndarray, list[str]]:
    """Why each pair of beams comes too close: the polygon-mesh gap and a cause.

    Beams stand centred on their polygon-mesh edges, half a height to either side.
    Two beams on edges of one face (``"cell"``) converge into the cell and meet when
    it is narrower than they are high: the cells are small for the beams. Two on
    edges closer than a beam height otherwise (``"thin"``) meet through the model,
    where it is thin, folds or turns a sharp edge. Edges a beam height or more apart
    (``"moved"``) cannot meet unless the beams stage moved or tilted them together
    (it shifts joints to lengthen edges shorter than the least length and to open
    narrow joint angles, and where many edges are short that folds the structure).

    Parameters
    ----------
    pairs : (k, 2) int
        Beams (edge indices).
    edges : (E, 2) int
        The joints (polygon-mesh vertices) at each beam's ends.
    vertices : (V, 3) float
        The polygon mesh's vertices, mm.
    faces : sequence of sequences of int
        The polygon mesh's faces.
    height_mm : float
        The beam height.

    Returns
    -------
    gaps : (k,) float
        How far apart the two beams' polygon-mesh edges are, mm.
    causes : list of str
        Keys of :data:`CLASH_CAUSES`.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [10, 0, 0], [0, 50, 0], [10, 50, 0]], float)
    >>> clash_causes([[0, 1]], np.array([[0, 1], [2, 3]]), v, [], 40.0)
    (array([50.]), ['moved'])
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    edges = np.asarray(edges)
    gaps = edge_gaps(pairs[:, 0], pairs[:, 1], edges, vertices)
    a, b = edges[pairs[:, 0]], edges[pairs[:, 1]]
    faces_of: dict[int, set[int]] = {}  # vertex -> the faces around it
    for f, face in enumerate(faces):
        for v in face:
            faces_of.setdefault(int(v), set()).add(f)

    def faces_on(edge) -> set[int]:
        return faces_of.get(int(edge[0]), set()) & faces_of.get(int(edge[1]), set())

    causes = [
        "cell"
        if faces_on(ea) & faces_on(eb)
        else ("thin" if gap < height_mm else "moved")
        for ea, eb, gap in zip(a, b, gaps, strict=True)
    ]
    return gaps, causes


def _planes(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of triangles ``tri`` (rows), and which have one (not degenerate)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b - a, c - a)
    size = np.linalg.norm(normal, axis=1)
    ok = size > 1e-12 * np.maximum(np.einsum("ij,ij->i", b - a, b - a), 1e-300)
    return normal / np.where(ok, size, 1.0)[:, None], ok


def _point_triangle(p, tri, planes=None):
    """Distance from points ``p`` to triangles ``tri`` (rows), and the closest points.

    ``planes`` is :func:`_planes` of ``tri``, when the caller has it.
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    unit, ok = _planes(tri) if planes is None else planes
    height = np.einsum("ij,ij->i", p - a, unit)
    foot = p - height[:, None] * unit
    inside = ok & _inside(foot, a, b, c, unit)
    dist = np.where(inside, np.abs(height), np.inf)
    closest = np.where(inside[:, None], foot, 0.0)
    for u, v in ((a, b), (b, c), (c, a)):  # outside: the nearest edge
        d, q, _ = segment_distances(u, v, p, p)
        better = d < dist
        dist = np.where(better, d, dist)
        closest = np.where(better[:, None], q, closest)
    return dist, closest


def _inside(point, a, b, c, unit):
    """Whether ``point`` (in the triangle's plane) lies in triangle a, b, c."""
    signs = [
        np.einsum("ij,ij->i", np.cross(v - u, point - u), unit)
        for u, v in ((a, b), (b, c), (c, a))
    ]
    return (signs[0] >= 0) & (signs[1] >= 0) & (signs[2] >= 0)


def _segment_through(p0, p1, tri, planes):
    """Whether segment p0-p1 passes through triangle ``tri`` (rows), and where.

    ``planes`` is :func:`_planes` of ``tri``; a degenerate triangle is passed by none.
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    unit, ok = planes
    h0 = np.einsum("ij,ij->i", p0 - a, unit)
    h1 = np.einsum("ij,ij->i", p1 - a, unit)
    crosses = ok & (h0 * h1 < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, h0 / (h0 - h1), 0.0)
    point = p0 + t[:, None] * (p1 - p0)
    return crosses & _inside(point, a, b, c, unit), point
