"""Faces of a closed mesh that pass through each other (a self-intersecting surface).

A surface that crosses itself bounds no single solid: its inside is not defined, the
orientation test by signed volume can be fooled, and the tessellation then puts beams
through one another. :func:`crossing_faces` finds the pairs of triangles that cross:

1. **Broad phase**: every triangle's bounding box goes into the cells of a uniform
   grid (cell size: the median longest edge) that it meets; two triangles are a
   candidate pair when they share a cell, counted once, in the cell that holds the
   larger of their two low corners (so no pair needs sorting out twice).
2. Pairs that share a vertex (neighbours, which meet along an edge or at a corner by
   construction) and pairs whose boxes do not overlap are dropped.
3. **Narrow phase** (the interval test of Möller 1997): the signed distances of one
   triangle's corners to the other's plane; all on one side, no crossing. Otherwise
   both triangles meet the line where the two planes cross in an interval each, and
   they cross where the intervals overlap by more than the tolerance. Coplanar pairs
   (touching flat, which a closed mesh only does when folded exactly onto itself) are
   not counted.

Everything is vectorised with numpy; igea (269k faces) takes about 3 s, the bundled
model a few milliseconds.
"""

from __future__ import annotations

import logging

import numpy as np

__all__ = ["crossing_faces"]

log = logging.getLogger(__name__)

_CHUNK = 500_000
"""Candidate pairs tested at once (memory: about 1 kB each)."""
_PAIR_BUDGET = 6_000_000
"""Candidate pairs beyond which the check is skipped (about 4 s): a grid cannot part
the faces of a fan round one vertex (a cylinder's cap of 2048 slivers: 9 million)."""
_CELLS_PER_FACE = 16
"""The grid is made coarser until faces meet at most this many cells on average."""


def crossing_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The pairs of faces that pass through each other.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Triangles, welded (a shared corner is one vertex index).

    Returns
    -------
    (k, 2) int64
        Face index pairs (i < j) that cross by more than 1e-7 of the model's size.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0.5, 0.5, -1], [0.5, 0.5, 1],
    ...               [1.5, 1.5, 0.2]], float)
    >>> crossing_faces(v, np.array([[0, 1, 2], [3, 4, 5]]))
    array([[0, 1]])
    """
    tri = np.asarray(vertices, float)[np.asarray(faces)]
    if len(tri) < 2:
        return np.zeros((0, 2), np.int64)
    size = float(np.ptp(tri.reshape(-1, 3), axis=0).max()) or 1.0
    eps = 1e-9 * size
    lo, hi = tri.min(axis=1) - eps, tri.max(axis=1) + eps
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    cell = max(float(np.median(longest)), 1e-6 * size)
    # a few large faces among many small ones (a CAD export) would meet millions of
    # cells: coarser cells, until every face meets few on average
    while _cells_met(lo, hi, cell) > _CELLS_PER_FACE * len(tri):
        cell *= 2.0
    pairs = _shared_cells(lo, hi, cell)
    if pairs is None:
        log.info(
            "crossing check skipped: more than %d candidate pairs of faces (fans of "
            "thousands of faces round one vertex)",
            _PAIR_BUDGET,
        )
        return np.zeros((0, 2), np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    fi, fj = faces[i], faces[j]
    neighbours = (fi[:, :, None] == fj[:, None, :]).any(axis=(1, 2))
    boxes = np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
    pairs = pairs[boxes & ~neighbours]
    found = [
        pairs[s : s + _CHUNK][_cross(tri, pairs[s : s + _CHUNK], eps)]
        for s in range(0, len(pairs), _CHUNK)
    ]
    return np.concatenate(found) if found else np.zeros((0, 2), np.int64)


def _cells_met(lo: np.ndarray, hi: np.ndarray, cell: float) -> int:
    """How many (face, cell) memberships the grid of ``cell`` would hold."""
    span = np.floor(hi / cell) - np.floor(lo / cell) + 1
    return int(span.prod(axis=1).sum())


def _shared_cells(lo: np.ndarray, hi: np.ndarray, cell: float) -> np.ndarray | None:
    """Pairs (i < j) of boxes that meet a common grid cell, each pair once.

    None when there would be more than :data:`_PAIR_BUDGET`.
    """
    n = len(lo)
    origin = np.floor(lo.min(axis=0) / cell)
    a = (np.floor(lo / cell) - origin).astype(np.int64)
    b = (np.floor(hi / cell) - origin).astype(np.int64)
    dims = b.max(axis=0) + 1
    span = b - a + 1
    count = span.prod(axis=1)
    owner = np.repeat(np.arange(n), count)
    k = np.arange(owner.size) - np.repeat(np.cumsum(count) - count, count)
    sx, sy = span[owner, 0], span[owner, 1]
    key = (
        ((a[owner, 0] + k % sx) * dims[1] + a[owner, 1] + (k // sx) % sy) * dims[2]
        + a[owner, 2]
        + k // (sx * sy)
    )
    order = np.argsort(key, kind="stable")
    key, owner = key[order], owner[order]
    first = np.ones(owner.size, bool)
    first[1:] = key[1:] != key[:-1]
    start = np.flatnonzero(first)
    members = np.diff(np.append(start, owner.size))
    if int((members * (members - 1) // 2).sum()) > _PAIR_BUDGET:
        return None  # fans of thousands of faces round one vertex: see crossing_faces
    # every member pairs with those after it in its cell
    after = (
        np.repeat(members, members)
        - 1
        - (np.arange(owner.size) - np.repeat(start, members))
    )
    left = np.repeat(np.arange(owner.size), after)
    right = left + 1 + np.arange(left.size) - np.repeat(np.cumsum(after) - after, after)
    i, j = owner[left], owner[right]
    corner = np.maximum(a[i], a[j])  # the one cell where the pair counts
    home = (corner[:, 0] * dims[1] + corner[:, 1]) * dims[2] + corner[:, 2]
    keep = home == key[left]
    return np.stack([np.minimum(i, j)[keep], np.maximum(i, j)[keep]], axis=1)


def _cross(tri: np.ndarray, pairs: np.ndarray, eps: float) -> np.ndarray:
    """(k,) bool: whether each pair of triangles crosses (Möller's interval test)."""
    p, q = tri[pairs[:, 0]], tri[pairs[:, 1]]
    n1 = _unit(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
    n2 = _unit(np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]))
    dp = np.einsum("mki,mi->mk", p - q[:, :1], n2)
    dq = np.einsum("mki,mi->mk", q - p[:, :1], n1)
    apart = (
        (dp > eps).all(axis=1)
        | (dp < -eps).all(axis=1)
        | (dq > eps).all(axis=1)
        | (dq < -eps).all(axis=1)
    )
    line = np.cross(n1, n2)
    length = np.linalg.norm(line, axis=1)
    # planes this close to parallel cannot make the two pass through each other by
    # the 100 eps counted below over the faces' extent (and where they "cross" is
    # rounding: two far apart faces of a coarse torus, turned just so and read back
    # from an 8-decimal OBJ, lie in one plane to 1e-8 and were counted)
    extent = np.maximum(
        np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(axis=1),
        np.linalg.norm(q - np.roll(q, 1, axis=1), axis=2).max(axis=1),
    )
    out = np.zeros(len(pairs), bool)
    k = np.flatnonzero(~apart & (length * extent > 100 * eps))
    if not k.size:
        return out
    along = line[k] / length[k, None]
    a0, a1 = _plane_interval(p[k], dp[k], along, eps)
    b0, b1 = _plane_interval(q[k], dq[k], along, eps)
    out[k] = np.minimum(a1, b1) - np.maximum(a0, b0) > 100 * eps
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)


def _plane_interval(t: np.ndarray, d: np.ndarray, along: np.ndarray, eps: float):
    """Where triangles ``t`` (m, 3, 3) meet a plane, as (lo, hi) along ``along``.

    ``d`` (m, 3) are their corners' signed distances to the plane: a corner within
    ``eps`` is on it, an edge whose ends lie on either side crosses it.
    """
    proj = np.einsum("mki,mi->mk", t, along)
    lo = np.full(len(t), np.inf)
    hi = np.full(len(t), -np.inf)
    on = np.abs(d) <= eps
    for c in range(3):
        lo = np.where(on[:, c], np.minimum(lo, proj[:, c]), lo)
        hi = np.where(on[:, c], np.maximum(hi, proj[:, c]), hi)
    for u, w in ((0, 1), (1, 2), (2, 0)):
        crosses = (d[:, u] * d[:, w] < 0) & ~on[:, u] & ~on[:, w]
        s = d[:, u] / np.where(crosses, d[:, u] - d[:, w], 1.0)
        x = proj[:, u] + s * (proj[:, w] - proj[:, u])
        lo = np.where(crosses, np.minimum(lo, x), lo)
        hi = np.where(crosses, np.maximum(hi, x), hi)
    return lo, hi
