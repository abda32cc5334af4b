"""Torsion-free beams: the ``optimize`` stage (paper §5, Eq. 18-21).

Every vertex i of the valence-3 polygon mesh gets two offset points ``v_i^-`` and
``v_i^+`` (Eq. 3); every edge (i, j) becomes the beam quad ``v_i^-, v_i^+, v_j^+,
v_j^-``. A beam can be cut from a flat sheet only if its quad is planar (Eq. 8).

:func:`optimize` runs in four steps:

1. ShapeUp local/global iterations (Bouaziz et al. 2012): each constraint is a
   projection of a few difference vectors of the offset points onto its feasible set
   (planar quads, heights within tolerance or at a stock height, parallel offset
   edges, offset direction along n_i*, offset edges no shorter than l_min, mid-points
   on the input surface); the global step solves one sparse least-squares system whose
   matrix never changes, factorised once.
2. An exact finish: ShapeUp only approaches the constraints, so least-norm
   Gauss-Newton steps on the normalised torsion of every quad bring planarity to
   machine precision.
3. Free moves: planarity depends only on the lines of the normal edges, so their
   lengths are chosen for the heights (:func:`fit_lengths`) and their signs so that
   as few beams as possible are twisted (:func:`_orient`); a twisted beam joins
   v_i^+ to v_j^- (:func:`beam_quads`), so none is a bow tie.
4. A polish (:func:`_polish`): the bounds still violated (heights, offset edges
   advancing at least l_min, joint angles, normal edges against their beams and
   against n_i*) are minimised under exact planarity by Levenberg-Marquardt steps,
   then the shape is brought back towards the input keeping every bound; with
   ``hold_apart`` (the default), beams with no joint in common are then pushed a
   material thickness apart, heights and tilts giving way where they must.
5. Clearance (:func:`keep_clear`, when ``clearance_mm`` > 0): beams that share no
   joint and come closer than the material thickness (opposite sides of a thin
   part) are lowered at the joints near the place; moving an offset point along its
   own normal edge keeps all three quads at that joint planar.

What cannot be met is reported beam by beam with the reason, never silently
compromised.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fabkit.errors import InvalidInputError
from fabkit.geometry.polymesh import PolyMesh
from fabkit.geometry.surface import Surface, closest_points

__all__ = [
    "BeamMesh",
    "BeamOptions",
    "beam_quads",
    "end_heights",
    "fit_lengths",
    "height_bounds",
    "keep_clear",
    "optimize",
    "polygon_normals",
    "project_heights",
    "project_min_length",
    "project_parallel",
    "project_planar",
    "quad_planarity_mm",
]

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


@dataclass(frozen=True, kw_only=True)
class BeamOptions:
    """Settings of :func:`optimize`; lengths in mm, every field has a default."""

    height_mm: float = 40.0
    """Target beam height h* (the cut width of a beam, across its length)."""
    height_tol_mm: float = 2.0
    """Heights may lie in h* (or the beam's stock height) +- this; 0 snaps exactly."""
    heights_mm: tuple[float, ...] = ()
    """Stock heights {h_l*}: when given, each beam gets the one nearest to its mean
    height, and both its ends must be within ``height_tol_mm`` of it."""
    min_length_mm: float = 35.0
    """l_min: every offset edge advances at least this far along its beam (keeps quads
    simple and leaves room for the joint cylinders and tie holes at both ends)."""
    parallel: bool = False
    """Make both offset edges of a beam parallel to its mid-edge (Eq. 21)."""
    direction: bool = False
    """Keep every normal edge v_i^+ - v_i^- parallel to n_i*."""
    normals: str = "polygon"
    """Where n_i* comes from: ``"polygon"`` (Eq. 9) or ``"surface"`` (the input)."""
    min_joint_angle_deg: float = 40.0
    """Seen along a joint's normal edge, two of its beams make at least this angle; a
    joint cylinder needs r = (t/2) / tan(angle/2), so small angles mean large
    cylinders that eat short beams (8.2 mm for t = 6 mm at 40 degrees); 0 turns the
    bound off."""
    min_end_angle_deg: float = 30.0
    """Every normal edge makes at least this angle with each of its beams: a normal
    edge that lies along a beam must be long for the height and skews the beam into a
    sliver; 0 turns the bound off."""
    max_tilt_deg: float = 60.0
    """A normal edge may lean at most this far from n_i*: a joint whose normal edge
    leans far sees two of its beams at a small angle, and its cylinder must then be
    large (r = (t/2) / tan(angle/2)), and a normal edge near the surface's tangent
    plane lays its beams flat; 90 turns the bound off."""
    w_planarity: float = 10.0
    w_height: float = 1.0
    w_parallel: float = 1.0
    w_direction: float = 1.0
    w_length: float = 1.0
    w_closeness: float = 0.1
    """Weight of keeping the mid-points v_i on the input surface."""
    clearance_mm: float = 0.0
    """Beams with no joint in common are kept at least this far apart (the material
    thickness) where lowering them allows: where two come closer, each is lowered at
    the joints near the place, at most to half height (:func:`keep_clear`); 0, the
    default, leaves every height as the other bounds make it."""
    hold_apart: bool = True
    """Beams with no joint in common are held apart: the polish keeps mid-edges that
    the polygon mesh holds a beam height or more apart from coming closer than that
    (:func:`_spread_pairs`), then pushes apart the trimmed slabs that still come
    closer than ``thickness_mm`` (:func:`clash_rows`), letting heights fall below
    their bounds and normal edges tilt where it must; a least length, an angle or an
    upper height bound met stays met (one missed gets at most ``HARD_SLACK`` worse).
    False keeps every height and lets beams pass through each other where small cells
    make the polish shift joints."""
    thickness_mm: float = 6.0
    """The material's thickness: beams are slabs this thick, centred on their quads.
    With ``hold_apart``, the polish keeps beams with no joint in common at least this
    far apart, trimmed at their joint cylinders as the parts stage trims them
    (:func:`clash_rows`)."""
    max_iterations: int = 30
    tolerance: float = 1e-4
    """ShapeUp stops when no offset point moves more than this fraction of h* per step."""

    @property
    def lowest_height_mm(self) -> float:
        """The lowest beam height asked for: the stock's lowest, or --height."""
        return min(self.heights_mm or (self.height_mm,))

    def __post_init__(self) -> None:
        if not self.height_mm > 0:
            raise InvalidInputError(
                f"--height {self.height_mm}: must be a length > 0 mm"
            )
        if any(not h > 0 for h in self.heights_mm):
            raise InvalidInputError(
                f"--heights {self.heights_mm}: every height must be > 0"
            )
        lowest = self.lowest_height_mm
        if self.height_tol_mm < 0:
            raise InvalidInputError(
                f"--height-tol {self.height_tol_mm}: must be >= 0 mm"
            )
        if not self.height_tol_mm < lowest:
            given = (
                f"--heights {min(self.heights_mm):g}"
                if self.heights_mm
                else (f"--height {self.height_mm:g}")
            )
            raise InvalidInputError(
                f"{given} with --height-tol {self.height_tol_mm:g} (the tolerance "
                f"must stay below the lowest beam height, {lowest:g} mm): give a "
                f"larger height or a --height-tol below {lowest:g}"
            )
        if self.min_length_mm < 0:
            raise InvalidInputError(
                f"--min-length {self.min_length_mm}: must be >= 0 mm"
            )
        if not 0 < self.max_tilt_deg <= 90:
            raise InvalidInputError(
                f"--max-tilt {self.max_tilt_deg}: must be in (0, 90] degrees"
            )
        if not 0 <= self.min_end_angle_deg < 90:
            raise InvalidInputError(
                f"--min-end-angle {self.min_end_angle_deg}: must be in [0, 90) degrees"
            )
        if not 0 <= self.min_joint_angle_deg < 110:
            raise InvalidInputError(
                f"--min-joint-angle {self.min_joint_angle_deg}: must be in [0, 110) "
                "degrees (three beams share 360)"
            )
        if not (np.isfinite(self.clearance_mm) and self.clearance_mm >= 0):
            raise InvalidInputError(
                f"clearance {self.clearance_mm}: must be a length >= 0 mm (the "
                "material's thickness, or 0 for none)"
            )
        if not (np.isfinite(self.thickness_mm) and self.thickness_mm >= 0):
            raise InvalidInputError(
                f"--thickness {self.thickness_mm}: must be a length >= 0 mm (the "
                "material's; 0 holds no beams apart)"
            )
        if self.normals not in ("polygon", "surface"):
            raise InvalidInputError(
                f"--normals {self.normals!r}: use polygon or surface"
            )


@dataclass(frozen=True, eq=False, kw_only=True)
class BeamMesh:
    """The optimised beam mesh: offset points per vertex, one planar quad per edge."""

    mesh: PolyMesh
    edges: np.ndarray
    """(E, 2) int64: beam e joins vertices edges[e, 0] = i and edges[e, 1] = j."""
    v_minus: np.ndarray
    """(V, 3) float64, mm."""
    v_plus: np.ndarray
    """(V, 3) float64, mm."""
    iterations: int
    seconds: float
    report: dict = field(default_factory=dict)
    twisted: np.ndarray | None = None
    """(E,) bool: beams whose normal edges point to opposite sides (see
    :func:`beam_quads`); None means none."""

    @property
    def quads(self) -> np.ndarray:
        """(E, 4, 3) float64, mm: v_i^-, v_i^+, v_j^+, v_j^- of every beam.

        On a twisted beam v_j^- and v_j^+ change places.
        """
        return beam_quads(self.v_minus, self.v_plus, self.edges, self.twisted)


def beam_quads(
    v_minus: np.ndarray,
    v_plus: np.ndarray,
    edges: np.ndarray,
    twisted: np.ndarray | None = None,
) -> np.ndarray:
    """(E, 4, 3): the corners v_i^-, v_i^+, v_j^+, v_j^- of every beam quad.

    Where the surface folds by more than 90 degrees between two joints, or where the
    polish turned a normal edge over while it lengthened a polygon-mesh edge far
    shorter than the least length, the beam's two normal edges point to opposite
    sides of it ("twisted"): joining + to + would make a bow tie, so a twisted beam
    joins v_i^+ to v_j^- instead, its corners are v_i^-, v_i^+, v_j^-, v_j^+. The
    quad is the same plane either way.
    """
    i, j = edges[:, 0], edges[:, 1]
    quads = np.stack([v_minus[i], v_plus[i], v_plus[j], v_minus[j]], axis=1)
    if twisted is not None and np.any(twisted):
        quads[twisted] = quads[twisted][:, [0, 1, 3, 2]]
    return quads


def quad_planarity_mm(quads: np.ndarray) -> np.ndarray:
    """(E,) float64, mm: largest distance of a corner from the quad's best-fit plane."""
    centred = quads - quads.mean(axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(centred)
    normal = vt[:, 2]
    return np.abs(np.einsum("eki,ei->ek", centred, normal)).max(axis=1)


def polygon_normals(mesh: PolyMesh) -> np.ndarray:
    """(V, 3) float64: n_i* of Eq. 9, sum of e_ij x e_i(j+1) around vertex i, unit length.

    For a face listed counter-clockwise from outside, (next - v) x (prev - v) points
    outward; summing it over the faces around v is Eq. 9.
    """
    he = mesh.half_edges
    nxt = he[:, 1]
    prev = np.roll(mesh.face_indices, 1)
    starts = mesh.face_offsets[:-1]
    ends = mesh.face_offsets[1:] - 1
    prev[starts] = mesh.face_indices[ends]
    v = mesh.vertices
    here = mesh.face_indices
    contrib = np.cross(v[nxt] - v[here], v[prev] - v[here])
    n = np.zeros_like(v)
    np.add.at(n, here, contrib)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


# ---------------------------------------------------------------------------------------
# projections: each the nearest point of its constraint set, vectorised over beams


def project_planar(points: np.ndarray) -> np.ndarray:
    """Nearest coplanar point sets: (E, 4, 3) -> (E, 4, 3), same centroid.

    The best-fit plane (least squares, through the centroid) is where the projection
    of the points lands; its normal is the one the paper's area vector (Eq. 19)
    approximates.
    """
    centre = points.mean(axis=1, keepdims=True)
    centred = points - centre
    _, _, vt = np.linalg.svd(centred)
    normal = vt[:, 2][:, None, :]
    return points - np.sum(centred * normal, axis=2, keepdims=True) * normal


def project_heights(
    d: np.ndarray,
    edge_dir: np.ndarray,
    low: float | np.ndarray,
    high: float | np.ndarray,
) -> np.ndarray:
    """Nearest normal edge whose height across the beam is in [low, high].

    The height is the part of the normal edge d = v_i^+ - v_i^- perpendicular to the
    beam's mid-edge (Eq. 7); the nearest d with the right height keeps the part along the
    edge and scales only the perpendicular part.

    Parameters
    ----------
    d : (n, 3) float64
    edge_dir : (n, 3) float64, unit
    low, high : float or (n,) float64
        Equal bounds snap the height to that value.
    """
    along = np.sum(d * edge_dir, axis=1, keepdims=True) * edge_dir
    across = d - along
    h = np.linalg.norm(across, axis=1)
    want = np.clip(h, low, high)
    # a normal edge along the beam has no height and no direction to scale along:
    # it is left as it is (the other constraints turn it)
    degenerate = h <= 1e-9 * np.maximum(np.linalg.norm(d, axis=1), 1e-300)
    factor = np.where(degenerate, 1.0, want / np.maximum(h, 1e-300))
    return along + across * factor[:, None]


def height_bounds(
    h_i: np.ndarray, h_j: np.ndarray, options: BeamOptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounds on the heights at both ends of every beam.

    With one target height every end must be in h* +- tol. With stock heights a beam
    is cut from one stock size, so both its ends get the stock height nearest to the
    mean of the two, +- tol (0 snaps exactly).

    Parameters
    ----------
    h_i, h_j : (E,) float64
        The current heights at the two ends of every beam, mm.

    Returns
    -------
    low, high : (2E,) float64, the ends at i first, then the ends at j
    level : (E,) float64, every beam's target height
    """
    if options.heights_mm:
        levels = np.asarray(options.heights_mm, float)
        mean = 0.5 * (h_i + h_j)
        level = levels[np.argmin(np.abs(mean[:, None] - levels[None, :]), axis=1)]
    else:
        level = np.full(len(h_i), options.height_mm)
    both = np.concatenate([level, level])
    return both - options.height_tol_mm, both + options.height_tol_mm, level


def end_heights(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(2E,) float64, mm: every beam's height at its end i, then at its end j (Eq. 7)."""
    i, j = edges[:, 0], edges[:, 1]
    d = x[1::2] - x[0::2]
    mids = 0.5 * (x[0::2] + x[1::2])
    e = _unit(mids[j] - mids[i])
    ee = np.concatenate([e, e])
    dd = d[np.concatenate([i, j])]
    return np.linalg.norm(dd - np.sum(dd * ee, axis=1, keepdims=True) * ee, axis=1)


def project_parallel(q: np.ndarray, edge_dir: np.ndarray) -> np.ndarray:
    """Nearest offset edge parallel to the mid-edge (Eq. 21)."""
    return np.sum(q * edge_dir, axis=1, keepdims=True) * edge_dir


def project_min_length(q: np.ndarray, l_min: float, fallback: np.ndarray) -> np.ndarray:
    """Nearest vector at least l_min long: too-short ones are scaled up.

    ``fallback`` (unit) gives the direction of a vector of length zero.
    """
    n = np.linalg.norm(q, axis=1)
    short = n < l_min
    out = q.copy()
    if short.any():
        direction = np.where(
            (n[short] > 1e-12)[:, None],
            q[short] / np.maximum(n[short], 1e-300)[:, None],
            fallback[short],
        )
        out[short] = direction * l_min
    return out


# ---------------------------------------------------------------------------------------
# the solver


@dataclass(frozen=True)
class _Rows:
    """One family of constraint rows: A x gives its vectors, weighted by w."""

    matrix: sp.csr_matrix
    weight: float


def _difference(
    n_rows: int, n_vars: int, plus: np.ndarray, minus: np.ndarray
) -> sp.csr_matrix:
    rows = np.arange(n_rows)
    data = np.concatenate([np.ones(n_rows), -np.ones(n_rows)])
    return sp.csr_matrix(
        (data, (np.concatenate([rows, rows]), np.concatenate([plus, minus]))),
        shape=(n_rows, n_vars),
    )


def optimize(
    mesh: PolyMesh,
    surface: Surface,
    options: BeamOptions | None = None,
    progress: Progress | None = None,
) -> BeamMesh:
    """Move the offset points until every beam quad is planar, heights within bounds.

    Parameters
    ----------
    mesh : PolyMesh
        Closed, valence 3, mm.
    surface : Surface
        The input surface the mid-points are kept on.
    options : BeamOptions
    progress : callable, optional
        ``progress(iteration, max_iterations)``.

    Returns
    -------
    BeamMesh
        ``report`` holds every residual (see :func:`_report`).
    """
    options = options or BeamOptions()
    t0 = time.perf_counter()
    V = mesh.n_vertices
    edges = mesh.edges
    E = len(edges)
    i, j = edges[:, 0], edges[:, 1]
    n_vars = 2 * V  # row 2v: v^-, row 2v + 1: v^+
    minus, plus = 2 * np.arange(V), 2 * np.arange(V) + 1

    n_star = polygon_normals(mesh)
    if options.normals == "surface":
        n_star = _surface_normals(surface, mesh.vertices)
    h0 = (
        options.heights_mm[len(options.heights_mm) // 2]
        if options.heights_mm
        else (options.height_mm)
    )
    x = np.zeros((n_vars, 3))
    x[minus] = mesh.vertices - 0.5 * h0 * n_star  # Eq. 18, scaled to the target height
    x[plus] = mesh.vertices + 0.5 * h0 * n_star

    # -- constraint rows (the global matrix never changes) --------------------------
    families: dict[str, _Rows] = {}
    corner_vars = np.stack([minus[i], plus[i], plus[j], minus[j]], axis=1)  # (E, 4)
    r = np.repeat(np.arange(4 * E), 4)
    c = np.repeat(corner_vars, 4, axis=0).ravel()
    coef = np.tile(
        np.array(
            [
                [0.75, -0.25, -0.25, -0.25],
                [-0.25, 0.75, -0.25, -0.25],
                [-0.25, -0.25, 0.75, -0.25],
                [-0.25, -0.25, -0.25, 0.75],
            ]
        ),
        (E, 1),
    ).ravel()
    families["planarity"] = _Rows(
        sp.csr_matrix((coef, (r, c)), shape=(4 * E, n_vars)), options.w_planarity
    )
    # heights: the normal edge at each end of each beam (two rows per beam)
    ends = np.concatenate([i, j])
    families["height"] = _Rows(
        _difference(2 * E, n_vars, plus[ends], minus[ends]), options.w_height
    )
    offset = _difference(
        2 * E,
        n_vars,
        np.concatenate([minus[j], plus[j]]),
        np.concatenate([minus[i], plus[i]]),
    )
    if options.parallel:
        families["parallel"] = _Rows(offset, options.w_parallel)
    if options.min_length_mm > 0:
        families["length"] = _Rows(offset, options.w_length)
    if options.direction:
        families["direction"] = _Rows(
            _difference(V, n_vars, plus, minus), options.w_direction
        )
    mid = sp.csr_matrix(
        (
            np.full(2 * V, 0.5),
            (np.repeat(np.arange(V), 2), np.stack([minus, plus], 1).ravel()),
        ),
        shape=(V, n_vars),
    )
    families["closeness"] = _Rows(mid, max(options.w_closeness, 1e-6))

    lhs = sum(f.weight * (f.matrix.T @ f.matrix) for f in families.values())
    lhs = (lhs + 1e-9 * sp.identity(n_vars)).tocsc()
    solve = spla.factorized(lhs)  # factorised once, re-solved every iteration

    iterations = 0
    for iterations in range(1, options.max_iterations + 1):
        targets = _project_all(x, families, mesh, surface, edges, options, n_star)
        rhs = sum(
            f.weight * (f.matrix.T @ targets[name]) for name, f in families.items()
        )
        new = np.column_stack([solve(rhs[:, a]) for a in range(3)])
        step = np.abs(new - x).max()
        x = new
        if progress:
            progress(iterations, options.max_iterations)
        if step <= options.tolerance * h0:
            break
    shapeup_planarity = float(quad_planarity_mm(_quads(x, edges)).max())
    x, finish = _exact_finish(x, edges)
    if finish["converged"]:
        x = fit_lengths(x, edges, options)  # planarity is blind to lengths
        x, flipped = _orient(x, edges, n_star)  # ... and to the signs of normal edges
        held = mesh.vertices if options.hold_apart else None
        x, more = _polish(x, edges, options, surface, n_star, held)
        finish.update(more, turned=flipped)
    clear = None
    if options.clearance_mm > 0 and finish["converged"]:
        x, clear = keep_clear(x, edges, options)
    seconds = time.perf_counter() - t0
    result = BeamMesh(
        mesh=mesh,
        edges=edges,
        v_minus=x[minus],
        v_plus=x[plus],
        iterations=iterations,
        seconds=seconds,
        twisted=_twisted(x, edges),
    )
    report = _report(result, surface, options, n_star, clear, finish.get("gave_way"))
    report["solver"] = {
        "shapeup_iterations": iterations,
        "shapeup_planarity_max_mm": shapeup_planarity,
        "finish_steps": finish["steps"],
        "finish_converged": finish["converged"],
        "polish_steps": finish.get("polish_steps", 0),
        "shape_steps": finish.get("shape_steps", 0),
        "apart_steps": finish.get("apart_steps", 0),
        "normal_edges_turned": finish.get("turned", 0),
        "seconds": seconds,
    }
    object.__setattr__(result, "report", report)
    return result


@dataclass(frozen=True)
class Clearance:
    """What :func:`keep_clear` did: the joints it lowered and the pairs it left."""

    clearance_mm: float
    steps: int
    pairs_before: int
    lowered: dict[int, tuple[float, float]]
    """joint -> its normal edge's length before and after, mm."""
    left: tuple
    """:class:`~fabkit.geometry.clearance.Clash` of the pairs still too close."""


CLEAR_STEP = 0.1
"""Each step of :func:`keep_clear` shortens a normal edge by this share of its length."""
CLEAR_FLOOR = 0.5
"""... down to this share of it: lower beams take too little of a label and tie holes
(at 0.3 of 40 mm, parts of the bundled Spot had no room for their ids)."""


def keep_clear(
    x: np.ndarray, edges: np.ndarray, options: BeamOptions
) -> tuple[np.ndarray, Clearance]:
    """Lower beams where two with no joint in common come closer than the clearance.

    Where a model is thinner than about twice the beam height, beams on opposite
    sides reach into one another with the halves of them inside the surface. For each
    such pair (:func:`~fabkit.geometry.clearance.beam_clashes` on the mid-quads
    trimmed at their joints, :func:`~fabkit.geometry.joints.trimmed_quads`),
    each beam is lowered at its joint nearer the place (both joints when the place is
    in its middle third, or the near one is as low as allowed): the joint's normal
    edge is shortened about its mid-point, by :data:`CLEAR_STEP` of its length per
    step, to at most :data:`CLEAR_FLOOR` of it.

    Both offset points stay on the line of the normal edge, which every quad at the
    joint contains, so planarity stays exact; the mid-points do not move, so the
    mid-edges, and the heights at every joint not lowered, are exactly as they were,
    and at a lowered joint every height shrinks in the normal edge's ratio. A step
    that would make an offset edge shorter than ``min_length_mm`` is not taken.

    Returns
    -------
    x, and a :class:`Clearance` record; the pairs still too close (where the polygon
    mesh itself comes that close, or half heights are not enough) are in ``left``.
    """
    from fabkit.geometry.clearance import beam_clashes
    from fabkit.geometry.joints import trimmed_quads

    x = x.copy()
    twisted = _twisted(x, edges)
    length0 = np.linalg.norm(x[1::2] - x[0::2], axis=1)
    at_vertex: dict[int, list[int]] = {}
    for e, ends in enumerate(edges.tolist()):
        for v in ends:
            at_vertex.setdefault(v, []).append(e)

    # as the parts stage cuts the beams: trimmed at their joints. Lowering a joint
    # keeps its normal edge's mid-point and line, so the beam directions, the radii
    # and with them the trim stay as they are: found once
    untrimmed = beam_quads(x[0::2], x[1::2], edges, twisted)
    trim = (
        trimmed_quads(untrimmed, x[0::2], x[1::2], edges, options.thickness_mm)
        - untrimmed
    )

    def clashes():
        quads = beam_quads(x[0::2], x[1::2], edges, twisted) + trim
        return beam_clashes(quads, edges, options.clearance_mm)

    def offset_edges(v):
        beams = at_vertex[v]
        return _offset_lengths(x, edges[beams], twisted[beams])

    def can_lower(v):
        length = np.linalg.norm(x[2 * v + 1] - x[2 * v])
        return length - CLEAR_STEP * length0[v] >= CLEAR_FLOOR * length0[v] - 1e-9

    found = clashes()
    before = len(found)
    best = (x.copy(), found)  # lowering one pair apart can bring another closer
    steps = 0
    # each joint takes at most (1 - floor) / step steps; a clash may move from one
    # joint's end to the other's, so allow four times that many
    while found and steps < 4 * round((1.0 - CLEAR_FLOOR) / CLEAR_STEP):
        steps += 1
        joints = set()
        for c in found:
            for beam in c.beams:
                a, b = edges[beam]
                t = _along(x, a, b, np.asarray(c.at_mm))
                near = [a] if t < 1 / 3 else [b] if t > 2 / 3 else [a, b]
                # a near joint at its floor hands the step to the far one
                joints.update(near if any(can_lower(v) for v in near) else [a, b])
        moved = 0
        for v in sorted(int(v) for v in joints if can_lower(v)):
            lo, hi = x[2 * v].copy(), x[2 * v + 1].copy()
            length = float(np.linalg.norm(hi - lo))
            scale = (length - CLEAR_STEP * length0[v]) / length
            was = offset_edges(v)
            mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * scale
            x[2 * v], x[2 * v + 1] = mid - half, mid + half
            now = offset_edges(v)
            if np.any((now < options.min_length_mm - 1e-9) & (now < was)):
                x[2 * v], x[2 * v + 1] = lo, hi
                continue
            moved += 1
        if not moved:
            break
        found = clashes()
        if len(found) < len(best[1]):
            best = (x.copy(), found)
    # the first state with the fewest pairs left: never more than before (two
    # coincident joints, say, where lowering both beams opened a third pair), and no
    # beam lowered further for a pair that lowering does not part (beams whose
    # polygon-mesh edges pass too close for any height)
    x, found = best
    length = np.linalg.norm(x[1::2] - x[0::2], axis=1)
    lowered = {
        int(v): (float(length0[v]), float(length[v]))
        for v in np.flatnonzero(length < length0 - 1e-9)
    }
    return x, Clearance(options.clearance_mm, steps, before, lowered, tuple(found))


def _along(x: np.ndarray, a: int, b: int, point: np.ndarray) -> float:
    """Where ``point`` lies along the mid-edge from joint a (0) to joint b (1)."""
    ma, mb = 0.5 * (x[2 * a] + x[2 * a + 1]), 0.5 * (x[2 * b] + x[2 * b + 1])
    along = mb - ma
    reach = float(along @ along)
    return float((point - ma) @ along) / reach if reach > 1e-18 else 0.5


def _offset_lengths(
    x: np.ndarray, edges: np.ndarray, twisted: np.ndarray
) -> np.ndarray:
    """(2n,) mm: both offset edges of beams ``edges`` (twisted ones joined across)."""
    q = beam_quads(x[0::2], x[1::2], edges, twisted)
    return np.concatenate(
        [
            np.linalg.norm(q[:, 3] - q[:, 0], axis=1),
            np.linalg.norm(q[:, 2] - q[:, 1], axis=1),
        ]
    )


def _orient(
    x: np.ndarray, edges: np.ndarray, n_star: np.ndarray
) -> tuple[np.ndarray, int]:
    """Choose which end of each normal edge is v_i^+ so that no beam is a bow tie.

    Planarity and heights see only the line of a normal edge, never its sign, so
    swapping v_i^- and v_i^+ is free. A beam whose two normal edges point to opposite
    sides of its mid-edge is a bow tie (its offset edges cross). First every normal
    edge is turned along n_i*; then, where a fold of the surface is coarser than the
    mesh, a vertex is turned over whenever two or three of its beams are bow ties
    (turning it mends those and breaks at most one), until no turn helps.

    Returns
    -------
    x and the number of vertices left turned against n_i*.
    """
    x = x.copy()
    V = len(x) // 2
    d = x[1::2] - x[0::2]
    sign = np.where(np.sum(d * n_star, axis=1) < 0, -1.0, 1.0)
    i, j = edges[:, 0], edges[:, 1]
    same = ~_twisted(x, edges)  # before any turn
    ends = np.concatenate([i, j])
    for _ in range(V):
        bow = ~same ^ (sign[i] * sign[j] < 0)
        count = np.bincount(ends, weights=np.concatenate([bow, bow]), minlength=V)
        worst = int(np.argmax(count))
        if count[worst] < 2:
            break
        sign[worst] = -sign[worst]
    turn = np.flatnonzero(sign < 0)
    x[2 * turn], x[2 * turn + 1] = x[2 * turn + 1], x[2 * turn].copy()
    against = np.sum((x[1::2] - x[0::2]) * n_star, axis=1) < 0
    return x, int(against.sum())


def smallest_joint_angles(
    v_minus: np.ndarray, v_plus: np.ndarray, edges: np.ndarray
) -> np.ndarray:
    """(V,) degrees: at each joint, the smallest angle between two of its beams.

    Seen along the joint's normal edge (the view of paper §6.1), each beam is a ray from
    the joint towards the mid-point of the beam's other end.
    """
    V = len(v_minus)
    pairs = _joint_pairs(edges, V)
    out = np.full(V, 180.0)
    if not len(pairs[0]):
        return out
    x = np.zeros((2 * V, 3))
    x[0::2], x[1::2] = v_minus, v_plus
    theta, _, _ = joint_angle_rows(x, 0.5 * (v_minus + v_plus), pairs, 0.0, 1.0)
    np.minimum.at(out, pairs[0], np.degrees(theta))
    return out


def _twisted(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) bool: beams whose normal edges point to opposite sides of the mid-edge.

    Such a quad is a bow tie whose offset edges cross; on a planar quad the two
    heights are parallel or opposite, so this is a sign, not a matter of degree.
    """
    i, j = edges[:, 0], edges[:, 1]
    d = x[1::2] - x[0::2]
    mids = 0.5 * (x[0::2] + x[1::2])
    e = _unit(mids[j] - mids[i])

    def across(v):
        return d[v] - np.sum(d[v] * e, axis=1, keepdims=True) * e

    return np.sum(across(i) * across(j), axis=1) < 0


def _quads(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    i, j = edges[:, 0], edges[:, 1]
    return np.stack([x[2 * i], x[2 * i + 1], x[2 * j + 1], x[2 * j]], axis=1)


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-300)


def _project_all(x, families, mesh, surface, edges, options, n_star):
    """The local step: every family's projected vectors for the current positions."""
    V = mesh.n_vertices
    i, j = edges[:, 0], edges[:, 1]
    v_minus, v_plus = x[0::2], x[1::2]
    mids = 0.5 * (v_minus + v_plus)
    edge_dir = _unit(mids[j] - mids[i])
    out = {}
    quads = _quads(x, edges)
    planar = project_planar(quads)
    out["planarity"] = (planar - planar.mean(axis=1, keepdims=True)).reshape(-1, 3)
    d = np.concatenate([v_plus[i] - v_minus[i], v_plus[j] - v_minus[j]])
    h = end_heights(x, edges)
    low, high, _ = height_bounds(h[: len(i)], h[len(i) :], options)
    out["height"] = project_heights(d, np.concatenate([edge_dir, edge_dir]), low, high)
    q = np.concatenate([v_minus[j] - v_minus[i], v_plus[j] - v_plus[i]])
    both = np.concatenate([edge_dir, edge_dir])
    if "parallel" in families:
        out["parallel"] = project_parallel(q, both)
    if "length" in families:
        out["length"] = project_min_length(q, options.min_length_mm, both)
    if "direction" in families:
        dd = v_plus - v_minus
        out["direction"] = np.sum(dd * n_star, axis=1, keepdims=True) * n_star
    out["closeness"] = closest_points(surface, mids, candidates=8) if V else mids
    return out


def _surface_normals(surface: Surface, points: np.ndarray) -> np.ndarray:
    """Unit normals of the input surface near the points (area-weighted, 1-ring)."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(surface.vertices).query(points)
    vf = surface.vertex_faces[nearest]
    weights = np.where(vf >= 0, surface.face_areas[np.maximum(vf, 0)], 0.0)
    n = np.einsum("vk,vki->vi", weights, surface.face_normals[np.maximum(vf, 0)])
    return _unit(n)


# ---------------------------------------------------------------------------------------
# exact finish


def _plane_residuals(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Torsion of every quad, det(d_i, d_j, e) / (|d_i| |d_j| |e|), and its gradient.

    d_i = v_i^+ - v_i^-, d_j = v_j^+ - v_j^-, e the mid-edge (Eq. 8). Normalising by
    the lengths makes the residual blind to them: the raw determinant also vanishes when
    a normal edge collapses to a point, and Gauss-Newton would happily go there.

    Returns
    -------
    (E,) float64 and (E, 4, 3) float64: the gradient by corner v_i^-, v_i^+, v_j^+, v_j^-.
    """
    vi_m, vi_p, vj_p, vj_m = quads[:, 0], quads[:, 1], quads[:, 2], quads[:, 3]
    di, dj = vi_p - vi_m, vj_p - vj_m
    e = 0.5 * (vj_p + vj_m) - 0.5 * (vi_p + vi_m)
    f = np.einsum("ei,ei->e", di, np.cross(dj, e))
    ni, nj, ne = (np.maximum(np.linalg.norm(a, axis=1), 1e-300) for a in (di, dj, e))
    g = ni * nj * ne
    c = f / g
    gi = np.cross(dj, e) / g[:, None] - (c / ni**2)[:, None] * di
    gj = np.cross(e, di) / g[:, None] - (c / nj**2)[:, None] * dj
    ge = np.cross(di, dj) / g[:, None] - (c / ne**2)[:, None] * e
    grad = np.stack(
        [-gi - 0.5 * ge, gi - 0.5 * ge, gj + 0.5 * ge, -gj + 0.5 * ge], axis=1
    )
    return c, grad


def _exact_finish(x: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, dict]:
    """Make every quad planar to machine precision with least-norm Gauss-Newton steps.

    Each step moves the offset points as little as possible for the linearised
    planarity of every quad; steps are halved until the residual falls.
    """
    return _gauss_newton(x, edges)


RHO = 1e4
"""Weight of the linearised planarity in the polish's steps."""
FEASIBLE_PULL = 0.3
"""While bounds are violated, the pull to the surface is this fraction of its weight."""
SHAPE_STEPS = 30
FULL_PULL_STEPS = 40
"""The polish first tries this many steps with the full pull to the surface."""
"""Steps of the polish's second phase (the shape, every bound kept)."""


def _polish(
    x: np.ndarray,
    edges: np.ndarray,
    options: BeamOptions,
    surface: Surface,
    n_star: np.ndarray,
    vertices: np.ndarray | None = None,
    steps: int = 200,
) -> tuple[np.ndarray, dict]:
    """Bring heights and offset edges into their bounds while every quad stays planar.

    Minimises, subject to exact planarity (the normalised torsion of every quad = 0):

    - how far each beam end's height is outside its bounds (:func:`height_bounds`;
      with stock heights, each beam's stock height is chosen once, at the start);
    - how far each offset edge falls short of advancing l_min along its beam's
      mid-edge, (v_j^+- - v_i^+-) . e_ij / |e_ij| >= l_min; this bounds the offset
      edge's length from below and keeps the normal edges at the two ends from
      crossing, so the quad stays simple (no bow tie);
    - how far two beams at a joint, seen along its normal edge, are closer than
      ``min_joint_angle_deg`` (:func:`joint_angle_rows`);
    - how far a normal edge is closer than ``min_end_angle_deg`` to one of its beams;
    - how far each normal edge leans beyond ``max_tilt_deg`` from n_i*;
    - with ``vertices`` (``options.hold_apart``), how far the mid-edges of beams with
      no joint in common, a beam height or more apart in the polygon mesh, have come
      closer than that (:func:`_spread_pairs`);
    - with ``options.parallel``, each offset edge's part across its beam's mid-edge
      (both offset edges parallel to it, Eq. 21; ShapeUp's projection alone is
      undone by these steps);
    - a pull of the mid-points onto the input surface, so the shape is kept.

    Bounds come first, with the full pull to the surface for ``FULL_PULL_STEPS``
    steps, then, if some are still violated, with a weak one (``FEASIBLE_PULL``);
    once all hold, up to ``SHAPE_STEPS`` more steps bring the mid-points back towards
    the surface, each keeping every bound. With ``vertices``, two last phases then
    hold beams apart (:func:`clash_rows`, weights ``CLASH_WEIGHTS``): a step may
    lower heights and tilt normal edges; a least length, an angle or an upper height
    bound that holds must still hold after it (one missed may get ``HARD_SLACK``
    worse); last, normal edges whose highest end is above its bound are shortened to
    it (:func:`_lower_tall`). The ends whose heights gave way are returned. The
    bounds are one-sided (a residual only where a bound is violated, aimed a little
    inside it). Each step solves the Gauss-Newton system with the linearised
    planarity as a stiff penalty and a Levenberg-Marquardt damping that grows until
    the merit falls with planarity restored below 1e-10 (and to rounding level at
    the end).
    """
    E = len(edges)
    n_vars = len(x)
    V = n_vars // 2
    i, j = edges[:, 0], edges[:, 1]
    scale = max(options.height_mm, 1.0)
    x0 = x.copy()
    w_full = np.sqrt(options.w_closeness)
    w_mid = w_full
    w_reg = 1e-3
    h0 = end_heights(x, edges)
    low, high, _ = height_bounds(h0[:E], h0[E:], options)
    # aim a little inside each bound: one-sided Gauss-Newton settles on the boundary
    # of what it aims at, from outside, at rounding level
    margin = 0.25 * (high - low) / 2
    aim_low, aim_high = low + margin, high - margin
    l_min = options.min_length_mm
    aim_l_min = 1.05 * l_min
    tilt_max = np.sin(np.radians(options.max_tilt_deg))
    end_cos_max = np.cos(np.radians(options.min_end_angle_deg))
    end_cos_aim = np.cos(np.radians(min(1.1 * options.min_end_angle_deg, 89.0)))
    aim_tilt = np.sin(np.radians(0.9 * options.max_tilt_deg))
    corner_vars = np.stack([2 * i, 2 * i + 1, 2 * j + 1, 2 * j], axis=1)
    cvars = np.repeat(corner_vars, 3, axis=1).ravel()
    comp = np.tile(np.arange(3), 4 * E)
    r_plane = np.repeat(np.arange(E), 12)
    every = np.arange(n_vars)

    # every pair of beams at a joint: the joint v and the far ends p, q
    theta_min = np.radians(options.min_joint_angle_deg)
    theta_aim = np.radians(1.1 * options.min_joint_angle_deg)
    pair_v, pair_p, pair_q = _joint_pairs(edges, V) if theta_min > 0 else ([], [], [])

    def joint_angles(x, mids, worst):
        """Seen along n_v, beams p and q must make at least the minimum angle."""
        theta, res, terms = joint_angle_rows(
            x, mids, (pair_v, pair_p, pair_q), theta_aim, scale
        )
        worst.append(scale * np.max(theta_min - theta, initial=0.0))
        return res, terms

    from fabkit.geometry.clearance import segment_distances

    w_par = POLISH_PARALLEL_WEIGHT * np.sqrt(options.w_parallel)
    spread = _spread_pairs(vertices, edges, options) if vertices is not None else None

    def spread_rows(mids):
        """Mid-edges the polygon mesh holds apart may not come closer than it did."""
        a, b, aim = spread
        p0, p1, q0, q1 = mids[i[a]], mids[j[a]], mids[i[b]], mids[j[b]]
        d, c1, c2 = segment_distances(p0, p1, q0, q1)
        rows = np.flatnonzero(d < aim)
        if not rows.size:
            return None
        u = (c1[rows] - c2[rows]) / np.maximum(d[rows], 1e-9)[:, None]
        ap, aq = p1[rows] - p0[rows], q1[rows] - q0[rows]
        s_ = np.sum((c1[rows] - p0[rows]) * ap, 1) / np.maximum(
            np.sum(ap * ap, 1), 1e-300
        )
        t_ = np.sum((c2[rows] - q0[rows]) * aq, 1) / np.maximum(
            np.sum(aq * aq, 1), 1e-300
        )
        g = -SPREAD_WEIGHT * u  # of aim - d, through the mid-points (halves)
        terms = []
        for var, share in (
            (i[a[rows]], 1 - s_), (j[a[rows]], s_),
            (i[b[rows]], -(1 - t_)), (j[b[rows]], -t_),
        ):  # fmt: skip
            for k in (0, 1):
                terms.append((2 * var + k, 0.5 * share[:, None] * g))
        return SPREAD_WEIGHT * (aim[rows] - d[rows]), terms

    def parallel_rows(x, eh, ne, through_e):
        """--parallel: each offset edge's part across its mid-edge, toward zero."""
        out = []
        for side in (0, 1):
            other = 2 * j + np.where(twist, 1 - side, side)
            q = x[other] - x[2 * i + side]
            along = np.sum(q * eh, axis=1)
            across = q - along[:, None] * eh  # P q, P = I - eh eh^T
            rows = np.arange(E)
            for c in range(3):
                unit = np.zeros(3)
                unit[c] = 1.0
                g_q = unit[None, :] - eh[:, c : c + 1] * eh  # row c of P
                # through eh = e / |e|: -((eh . q) P[c] + eh_c (P q)) / |e|
                g_e = -(along[:, None] * g_q + eh[:, c : c + 1] * across) / ne[:, None]
                out.append(
                    (
                        w_par * across[:, c],
                        [
                            (other, w_par * g_q),
                            (2 * i + side, -w_par * g_q),
                            *through_e(rows, w_par * g_e),
                        ],
                    )
                )
        return out

    def residuals(x):
        v_minus, v_plus = x[0::2], x[1::2]
        mids = 0.5 * (v_minus + v_plus)
        e = mids[j] - mids[i]
        ne = np.maximum(np.linalg.norm(e, axis=1), 1e-300)
        eh = e / ne[:, None]
        blocks = []  # (residual (n,), [(variable (n,), gradient (n, 3))])
        worst = [0.0]  # how far each bound is missed, mm
        hard = [0.0]  # ... of those holding beams apart may not give: lengths,
        # angles, and heights above their bounds (lower beams clash less)

        def through_e(rows, g_e):
            # e = (x[2j] + x[2j+1] - x[2i] - x[2i+1]) / 2
            return [
                (2 * j[rows], 0.5 * g_e),
                (2 * j[rows] + 1, 0.5 * g_e),
                (2 * i[rows], -0.5 * g_e),
                (2 * i[rows] + 1, -0.5 * g_e),
            ]

        for k, end in enumerate((i, j)):
            lo, hi = low[k * E : (k + 1) * E], high[k * E : (k + 1) * E]
            a_lo, a_hi = aim_low[k * E : (k + 1) * E], aim_high[k * E : (k + 1) * E]
            d = v_plus[end] - v_minus[end]
            along = np.sum(d * eh, axis=1)
            across = d - along[:, None] * eh
            h = np.maximum(np.linalg.norm(across, axis=1), 1e-300)
            target = np.clip(h, a_lo, a_hi)
            worst.append(np.max(lo - h, initial=0.0))
            hard.append(np.max(h - hi, initial=0.0))  # taller beams fit fewer rows
            rows = np.flatnonzero(np.abs(h - target) > 1e-12)
            g_d = across[rows] / h[rows, None]
            g_e = -(along[rows] / (h[rows] * ne[rows]))[:, None] * across[rows]
            blocks.append(
                (
                    (h - target)[rows],
                    [
                        (2 * end[rows] + 1, g_d),
                        (2 * end[rows], -g_d),
                        *through_e(rows, g_e),
                    ],
                )
            )
        if l_min > 0:
            for side in (0, 1):
                # + to + and - to -, but + to - on a twisted beam (beam_quads)
                other = 2 * j + np.where(twist, 1 - side, side)
                q = x[other] - x[2 * i + side]
                a = np.sum(q * eh, axis=1)
                hard.append(np.max(l_min - a, initial=0.0))
                rows = np.flatnonzero(a < aim_l_min)
                g_e = (q[rows] - a[rows, None] * eh[rows]) / ne[rows, None]
                blocks.append(
                    (
                        a[rows] - aim_l_min,
                        [
                            (other[rows], eh[rows]),
                            (2 * i[rows] + side, -eh[rows]),
                            *through_e(rows, g_e),
                        ],
                    )
                )
        if end_cos_max < 1:
            for end in (i, j):
                d = v_plus[end] - v_minus[end]
                nd = np.linalg.norm(d, axis=1)
                u = d / nd[:, None]
                c = np.sum(u * eh, axis=1)
                hard.append(scale * np.max(np.abs(c) - end_cos_max, initial=0.0))
                rows = np.flatnonzero(np.abs(c) > end_cos_aim)
                sign = np.sign(c[rows])[:, None]
                g_d = sign * (eh[rows] - c[rows, None] * u[rows]) / nd[rows, None]
                g_e = sign * (u[rows] - c[rows, None] * eh[rows]) / ne[rows, None]
                g_d, g_e = scale * g_d, scale * g_e
                blocks.append(
                    (
                        scale * (np.abs(c[rows]) - end_cos_aim),
                        [
                            (2 * end[rows] + 1, g_d),
                            (2 * end[rows], -g_d),
                            *through_e(rows, g_e),
                        ],
                    )
                )
        if tilt_max < 1:
            d = x[1::2] - x[0::2]
            nd = np.linalg.norm(d, axis=1)
            u = d / nd[:, None]
            cos = np.sum(u * n_star, axis=1)
            sin = np.sqrt(np.maximum(1 - cos**2, 1e-30))
            worst.append(scale * np.max(sin - tilt_max, initial=0.0))
            rows = np.flatnonzero(sin > aim_tilt)
            g = -(cos[rows] / sin[rows])[:, None] * (
                n_star[rows] - cos[rows, None] * u[rows]
            )
            g *= (scale / nd[rows])[:, None]
            blocks.append(
                (
                    scale * (sin[rows] - aim_tilt),
                    [(2 * rows + 1, g), (2 * rows, -g)],
                )
            )
        if len(pair_v):
            blocks.append(joint_angles(x, mids, hard))
        if options.parallel:
            blocks += parallel_rows(x, eh, ne, through_e)
        if spread is not None and len(spread[0]) and (rows := spread_rows(mids)):
            blocks.append(rows)
        if clash_weight > 0:
            block = clash_rows(x, edges, twist, options.thickness_mm, clash_weight)
            if block is not None:
                blocks.append(block)
        violation = max(max(worst), max(hard))  # mm, against the true bounds
        half = np.full((V, 3), 0.5 * w_mid)
        blocks.append(
            (
                (w_mid * (mids - closest_points(surface, mids, candidates=8))).ravel(),
                [(2 * np.arange(V), half), (2 * np.arange(V) + 1, half)],
            )
        )
        blocks.append(
            ((w_reg * (x - x0)).ravel(), [(every, np.full((n_vars, 3), w_reg))])
        )
        rows_, cols_, vals_, res_ = [], [], [], []
        first = 0
        for r, terms in blocks:
            n = len(r)
            if not n:
                continue
            per_point = n != len(terms[0][0])  # the two pulls have 3 rows per point
            for var, g in terms:
                if per_point:
                    rows_.append(first + np.arange(n))
                    cols_.append((var[:, None] * 3 + np.arange(3)).ravel())
                    vals_.append(g.ravel())
                else:
                    rows_.append(np.repeat(first + np.arange(n), 3))
                    cols_.append((var[:, None] * 3 + np.arange(3)).ravel())
                    vals_.append(g.ravel())
            res_.append(r)
            first += n
        R = sp.csr_matrix(
            (np.concatenate(vals_), (np.concatenate(rows_), np.concatenate(cols_))),
            shape=(first, 3 * n_vars),
        )
        return np.concatenate(res_) / scale, R / scale, violation, np.array(hard)

    def constraints(x):
        c, grad = _plane_residuals(_quads(x, edges))
        J = sp.csr_matrix(
            (grad.ravel(), (r_plane, cvars * 3 + comp)), shape=(E, 3 * n_vars)
        )
        return c, J

    twist = _twisted(x, edges)  # fixed: a step may not turn a beam over
    eye = sp.identity(3 * n_vars, format="csc")
    clash_weight = 0.0  # the clash rows come in once the bounds are done

    def run(x, max_steps, keep_feasible, hard_ceiling=None):
        """Levenberg-Marquardt steps; with ``keep_feasible`` no step may break a bound.

        With ``hard_ceiling`` (mm, one per entry of the residuals' ``hard``), the
        steps go on whatever the bounds, and none may take a length or angle bound,
        or a height's upper bound, past its ceiling.
        """
        r, R, violation, _ = residuals(x)
        c, J = constraints(x)
        taken, history = 0, []
        damping = 1e-6  # relative to the largest diagonal entry
        for _ in range(max_steps):
            if violation <= 1e-9 and not keep_feasible and hard_ceiling is None:
                break
            # linearised planarity as a stiff penalty: a symmetric positive definite
            # system, several times cheaper to factorise than the indefinite KKT
            # matrix; the restoration below makes planarity exact again
            A = (R.T @ R + RHO * (J.T @ J)).tocsc()
            g = -(R.T @ r) - RHO * (J.T @ c)
            scale_a = max(float(A.diagonal().max()), 1e-300)
            merit = float(r @ r)
            accepted = False
            for _trial in range(12):
                try:
                    sol = spla.splu(
                        (A + damping * scale_a * eye).tocsc(),
                        permc_spec="MMD_AT_PLUS_A",
                        diag_pivot_thresh=0.0,
                        options={"SymmetricMode": True},
                    ).solve(g)
                except RuntimeError:
                    break
                if not np.all(np.isfinite(sol)):
                    break
                y, _ = _gauss_newton(x + sol.reshape(-1, 3), edges, max_steps=6)
                r_new, R_new, v_new, hard = residuals(y)
                c_new, J_new = constraints(y)
                if (
                    float(r_new @ r_new) < merit
                    and np.abs(c_new).max() <= 1e-10
                    and np.array_equal(_twisted(y, edges), twist)
                    and (not keep_feasible or v_new <= 1e-9)
                    and (hard_ceiling is None or np.all(hard <= hard_ceiling))
                ):
                    accepted = True
                    damping = max(damping / 4, 1e-9)
                    break
                damping *= 8
            if not accepted:
                break
            x, r, R, violation, c, J = y, r_new, R_new, v_new, c_new, J_new
            taken += 1
            history.append(float(r @ r))
            if len(history) > 10 and history[-1] > 0.995 * history[-11]:
                break  # stalled: under 0.5 % in ten steps
        return x, violation, taken

    # the bounds with the full pull to the surface; where that stalls, with a weak
    # pull; then, once every bound holds, the shape again, keeping every bound
    x, violation, taken = run(x, FULL_PULL_STEPS, keep_feasible=False)
    shaped = 0
    if violation > 1e-9:
        w_mid = FEASIBLE_PULL * w_full
        x, violation, more = run(
            x, steps if spread is None else WEAK_STEPS, keep_feasible=False
        )
        taken += more
        if violation <= 1e-9:
            w_mid = w_full
            x, _, shaped = run(x, SHAPE_STEPS, keep_feasible=True)
    gave_way = np.zeros(2 * E, bool)
    apart = 0
    if vertices is not None and options.thickness_mm > 0:
        # beams apart: heights may go down and tilts give way; lengths, angles and
        # heights upwards that are met stay met, and the others may get worse by
        # HARD_SLACK at most
        held = _ends_within(x, edges, low, high)
        missed = residuals(x)[3]
        ceiling = np.where(missed > 1e-9, missed + HARD_SLACK, 1e-9)  # met stays met
        for weight in CLASH_WEIGHTS:
            clash_weight = weight
            x, violation, more = run(x, APART_STEPS, False, hard_ceiling=ceiling)
            apart += more
        x = _lower_tall(x, edges, high, l_min)
        gave_way = held & ~_ends_within(x, edges, low, high)
    x, _ = _gauss_newton(x, edges)  # from 1e-10 down to rounding
    return x, {
        "polish_steps": taken,
        "shape_steps": shaped,
        "apart_steps": apart,
        "gave_way": gave_way,
    }


def _lower_tall(x, edges, high, l_min) -> np.ndarray:
    """Shorten normal edges about their mid-points until no beam end is too high.

    Holding beams apart can leave a few ends above their bounds, and a beam lying
    flat on the sheet that is higher than the others costs a row. Each joint's normal
    edge is scaled by the largest factor that brings its highest end down to its
    bound: the offset points stay on their normal edges (every quad stays exactly
    planar), every beam direction and angle stays, every quad shrinks into itself (no
    two beams come closer), and the other two ends there go down in the same ratio.
    A joint where that would take an offset edge below l_min is lowered as far as
    it can be without: its lowering is halved until no offset edge it shortens is
    below l_min (on fertility at 80 cells one end stayed 42.37 mm high, all of its
    lowering undone for 0.035 mm of offset edge).
    """
    i, j = edges[:, 0], edges[:, 1]
    V = len(x) // 2
    ends = np.concatenate([i, j])
    h = end_heights(x, edges)
    ratio = np.ones(V)
    np.minimum.at(ratio, ends, np.minimum(high / np.maximum(h, 1e-300), 1.0))
    if np.all(ratio >= 1.0):
        return x
    mids = 0.5 * (x[0::2] + x[1::2])
    half = 0.5 * (x[1::2] - x[0::2])
    e = _unit(mids[j] - mids[i])
    twist = _twisted(x, edges)  # scaling a normal edge about its mid-point keeps it

    def shortest_advance(z):  # of the two offset edges, along the mid-edge
        q = beam_quads(z[0::2], z[1::2], edges, twist)
        return np.minimum(
            np.sum((q[:, 3] - q[:, 0]) * e, axis=1),
            np.sum((q[:, 2] - q[:, 1]) * e, axis=1),
        )

    was_long = shortest_advance(x) >= l_min
    for _ in range(LOWER_HALVINGS):  # less lowering where offset edges fall short
        y = x.copy()
        y[0::2], y[1::2] = mids - ratio[:, None] * half, mids + ratio[:, None] * half
        short = was_long & (shortest_advance(y) < l_min) if l_min > 0 else []
        if not np.any(short):
            return y
        for v in (i[short], j[short]):
            ratio[v] = 0.5 * (ratio[v] + 1.0)
    return x


LOWER_HALVINGS = 30
"""How often :func:`_lower_tall` halves a joint's lowering (2**-30: none left)."""


def _ends_within(x, edges, low, high) -> np.ndarray:
    """(2E,) bool: beam ends whose height is within its bounds (BOUND_SLACK)."""
    h = end_heights(x, edges)
    return (h >= low - BOUND_SLACK) & (h <= high + BOUND_SLACK)


def joint_angle_rows(x, mids, pairs, theta_aim, scale):
    """The joint-angle rows of the polish: residuals and their gradients.

    For every pair of beams (v, p), (v, q) at a joint v, theta is their angle seen along
    the normal edge n_v = d_v / |d_v|; a pair closer than ``theta_aim`` gets the
    residual scale * (theta_aim - theta).

    Returns
    -------
    theta : (P,) float64
        Every pair's angle, radians.
    residual : (R,) float64
        For the pairs below the aim.
    terms : list of (variable (R,), gradient (R, 3))
        d residual / d x[variable] for each offset point involved.
    """
    pair_v, pair_p, pair_q = pairs
    d = x[2 * pair_v + 1] - x[2 * pair_v]
    nd = np.linalg.norm(d, axis=1)
    n = d / nd[:, None]
    e_p, e_q = mids[pair_p] - mids[pair_v], mids[pair_q] - mids[pair_v]
    P_p = e_p - np.sum(e_p * n, axis=1, keepdims=True) * n
    P_q = e_q - np.sum(e_q * n, axis=1, keepdims=True) * n
    lp = np.maximum(np.linalg.norm(P_p, axis=1), 1e-300)
    lq = np.maximum(np.linalg.norm(P_q, axis=1), 1e-300)
    up, uq = P_p / lp[:, None], P_q / lq[:, None]
    c = np.sum(up * uq, axis=1)
    sn = np.sum(n * np.cross(up, uq), axis=1)  # signed sine, seen along n
    theta = np.arctan2(np.abs(sn), c)
    rows = np.flatnonzero(theta < theta_aim)
    c_, s_ = c[rows, None], sn[rows, None]
    up_, uq_, n_ = up[rows], uq[rows], n[rows]
    lp_, lq_ = lp[rows, None], lq[rows, None]
    sign = np.where(s_ >= 0, 1.0, -1.0)  # two beams on one ray: turn them apart
    # theta = atan2(|s|, c): d theta = (c d|s| - |s| dc) / (s^2 + c^2), with the
    # signed sine's gradient well defined even where the two rays coincide
    dc_p, dc_q = (uq_ - c_ * up_) / lp_, (up_ - c_ * uq_) / lq_
    ds_p = (np.cross(uq_, n_) - s_ * up_) / lp_
    ds_q = (np.cross(n_, up_) - s_ * uq_) / lq_
    norm = np.maximum(s_**2 + c_**2, 1e-300)
    g_p = -(c_ * sign * ds_p - np.abs(s_) * dc_p) / norm  # of theta_aim - theta
    g_q = -(c_ * sign * ds_q - np.abs(s_) * dc_q) / norm
    # through n = d / |d| (both parts are normal to n already)
    ep_n = np.sum(e_p[rows] * n_, axis=1, keepdims=True)
    eq_n = np.sum(e_q[rows] * n_, axis=1, keepdims=True)
    dc_n = -(ep_n * dc_p + eq_n * dc_q)
    ds_n = -(ep_n * ds_p + eq_n * ds_q)
    g_d = -((c_ * sign * ds_n - np.abs(s_) * dc_n) / norm) / nd[rows, None]
    v, pp, qq = pair_v[rows], pair_p[rows], pair_q[rows]
    g_p, g_q, g_d = scale * g_p, scale * g_q, scale * g_d
    g_v = -0.5 * (g_p + g_q)  # e = mid_far - mid_v
    terms = [
        (2 * v + 1, g_d),
        (2 * v, -g_d),
        (2 * pp, 0.5 * g_p),
        (2 * pp + 1, 0.5 * g_p),
        (2 * qq, 0.5 * g_q),
        (2 * qq + 1, 0.5 * g_q),
        (2 * v, g_v),
        (2 * v + 1, g_v),
    ]
    return theta, scale * (theta_aim - theta[rows]), terms


def _joint_pairs(edges: np.ndarray, V: int) -> tuple[np.ndarray, ...]:
    """(v, p, q) for every pair of beams (v, p), (v, q) meeting at a joint v."""
    ends = np.concatenate([edges[:, 0], edges[:, 1]])
    far = np.concatenate([edges[:, 1], edges[:, 0]])
    order = np.argsort(ends, kind="stable")
    ends, far = ends[order], far[order]
    starts = np.searchsorted(ends, np.arange(V))
    stops = np.searchsorted(ends, np.arange(V), side="right")
    out = [], [], []
    for v in range(V):
        nb = far[starts[v] : stops[v]]
        for a in range(len(nb)):
            for b in range(a + 1, len(nb)):
                out[0].append(v)
                out[1].append(nb[a])
                out[2].append(nb[b])
    return tuple(np.array(o, np.int64) for o in out)


def _gauss_newton(
    x: np.ndarray, edges: np.ndarray, max_steps: int = 40
) -> tuple[np.ndarray, dict]:
    """Damped least-norm Gauss-Newton on the planarity of every quad."""
    E = len(edges)
    n_vars = len(x)
    i, j = edges[:, 0], edges[:, 1]
    corner_vars = np.stack([2 * i, 2 * i + 1, 2 * j + 1, 2 * j], axis=1)
    cvars = np.repeat(corner_vars, 3, axis=1).ravel()
    comp = np.tile(np.arange(3), 4 * E)
    r_plane = np.repeat(np.arange(E), 12)

    def system(x):
        det, grad = _plane_residuals(_quads(x, edges))
        J = sp.csr_matrix(
            (grad.ravel(), (r_plane, cvars * 3 + comp)), shape=(E, 3 * n_vars)
        )
        return det, J

    converged = False
    steps = 0
    c, J = system(x)
    lu = None
    for steps in range(1, max_steps + 1):  # noqa: B007
        if np.abs(c).max() <= 1e-13:
            converged = True
            break
        fresh = lu is None
        if lu is None:
            # factorised afresh only when the last step fell short: near the solution
            # J J^T hardly changes, and re-using it (a chord step) is much cheaper
            JJt = (J @ J.T).tocsc()
            mu = 1e-12 * max(float(JJt.diagonal().max()), 1e-300)
            try:
                lu = spla.splu(JJt + mu * sp.identity(J.shape[0], format="csc"))
            except RuntimeError:
                break
        dx = (J.T @ lu.solve(-c)).reshape(-1, 3)
        t = 1.0
        while t > 1e-4:  # halve the step until the residual falls
            y = x + t * dx
            c_new, J_new = system(y)
            if np.linalg.norm(c_new) < np.linalg.norm(c):
                break
            t *= 0.5
        else:
            if fresh:
                break
            # a chord step on an old factorisation fell short: factorise afresh
            # before giving up (a capsule's seed was refused 0.00029 mm off plane,
            # which four fresh steps bring to rounding)
            lu = None
            continue
        if t < 1.0 or np.linalg.norm(c_new) > 0.1 * np.linalg.norm(c):
            lu = None
        x, c, J = y, c_new, J_new
    converged = converged or bool(np.abs(c).max() <= 1e-11)  # at rounding level
    return x, {"steps": steps, "converged": converged}


def fit_lengths(x: np.ndarray, edges: np.ndarray, options: BeamOptions) -> np.ndarray:
    """Choose every normal edge's length for the heights; planarity is unchanged.

    A quad's planarity depends only on the lines of its two normal edges and on the
    mid-points (v_i^+ - v_i^- and v_j^+ - v_j^- must lie in one plane with v_j - v_i),
    not on their lengths, so each normal edge can be rescaled about its mid-point
    freely. At vertex i beam k sees the height L_i sin(theta_k), theta_k the angle
    between the normal edge and the beam, and must lie in [low_k, high_k]
    (:func:`height_bounds`). L_i goes to the middle of the interval that satisfies every
    beam at i when there is one, else to where the worst violation is smallest (the
    crossing of the most violated lower and upper bound).
    """
    V = len(x) // 2
    v_minus, v_plus = x[0::2], x[1::2]
    mids = 0.5 * (v_minus + v_plus)
    d = v_plus - v_minus
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-300)[:, None]
    i, j = edges[:, 0], edges[:, 1]
    E = len(edges)
    e = _unit(mids[j] - mids[i])
    ends = np.concatenate([i, j])
    s = np.linalg.norm(np.cross(u[ends], np.concatenate([e, e])), axis=1)  # sin(theta)
    h = length[ends] * s
    low, high, _ = height_bounds(h[:E], h[E:], options)
    # the ends at each vertex as a padded (V, m) table
    order = np.argsort(ends, kind="stable")
    count = np.bincount(ends, minlength=V)
    m = max(int(count.max(initial=0)), 1)
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    slot = np.arange(2 * E) - np.repeat(first, count)
    table = np.full((V, m), -1)
    table[ends[order], slot] = order
    valid = (table >= 0) & (s[np.maximum(table, 0)] > 1e-9)
    sv = np.where(valid, s[np.maximum(table, 0)], 1.0)
    lo = np.where(valid, low[np.maximum(table, 0)] / sv, 0.0)
    hi = np.where(valid, high[np.maximum(table, 0)] / sv, np.inf)
    l_lo, l_hi = lo.max(axis=1), hi.min(axis=1)
    new = 0.5 * (l_lo + l_hi)
    infeasible = np.flatnonzero(l_lo > l_hi)
    if len(infeasible):
        # candidates L = (low_a + high_b) / (s_a + s_b): where the shortfall of end a
        # equals the excess of end b; the best has the smallest worst violation
        sa = sv[infeasible]
        la = np.where(valid[infeasible], low[np.maximum(table[infeasible], 0)], 0.0)
        hb = np.where(valid[infeasible], high[np.maximum(table[infeasible], 0)], 0.0)
        cand = (la[:, :, None] + hb[:, None, :]) / (sa[:, :, None] + sa[:, None, :])
        cand = cand.reshape(len(infeasible), -1)
        ok = (valid[infeasible][:, :, None] & valid[infeasible][:, None, :]).reshape(
            len(infeasible), -1
        )
        hv = cand[:, :, None] * sa[:, None, :]
        viol = np.maximum(la[:, None, :] - hv, hv - hb[:, None, :])
        viol = np.where(valid[infeasible][:, None, :], viol, -np.inf).max(axis=2)
        viol = np.where(ok, viol, np.inf)
        new[infeasible] = cand[np.arange(len(infeasible)), np.argmin(viol, axis=1)]
    ok = np.isfinite(new) & (new > 0) & valid.any(axis=1)
    new = np.where(ok, new, length)
    out = x.copy()
    out[0::2] = mids - 0.5 * new[:, None] * u
    out[1::2] = mids + 0.5 * new[:, None] * u
    return out


# ---------------------------------------------------------------------------------------
# report


def _stats(a: np.ndarray) -> dict:
    a = np.asarray(a, float)
    if not a.size:
        return {"max": 0.0, "p50": 0.0, "p90": 0.0, "p99": 0.0}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "max": float(a.max()),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
    }


CLASH_WEIGHTS = (0.3, 1.0)
"""Weights of the polish's clash rows (:func:`clash_rows`), one phase each, against
the pull to the surface and the one-sided bounds."""
WEAK_STEPS = 60
"""Steps of the polish's weak-pull phase when it holds beams apart (else 200): the
mid-edge term keeps the merit falling slowly long after the structure has settled."""
APART_STEPS = 60
"""Steps of each phase that pushes slabs apart (about 20-30 are taken on Spot)."""
HARD_SLACK = 0.5
"""While the polish holds beams apart, a least length, angle or upper height bound met
before stays met, and one missed may be missed by at most this much more (mm; angles
as the polish weighs them, 0.5 is about 0.7 degrees at 40 mm beams)."""
CLASH_AIM = 1.1
"""The clash rows aim this many thicknesses apart: one-sided rows settle on what they
aim at, from outside."""
TRIM_CAP = 3.0
"""The clash rows trim beam ends by at most this many thicknesses: two beams nearly
in line need an endless cylinder (the joint-angle bound is there for those)."""


def clash_rows(
    x: np.ndarray,
    edges: np.ndarray,
    twist: np.ndarray,
    thickness: float,
    weight: float,
) -> tuple | None:
    """The polish's rows that keep beams with no joint in common a thickness apart.

    Each beam is taken as the parts stage will cut it: its quad trimmed at the joint
    cylinders each joint needs (Eq. 24-25, per joint). Two flat convex quads are at
    least ``s`` apart when some axis separates their corners by ``s`` (the
    separating-axis test); the candidate axes are both quad normals, each quad's
    in-plane side normals and the cross products of a side of one with a side of the
    other. The largest such gap is the pair's separation: never more than their true
    distance, and minus the depth to push them apart by when they pass through each
    other. Every pair whose separation is below ``CLASH_AIM * thickness`` gets the row
    ``weight * (aim - s)``, its gradient through the corner of each quad that is
    extreme along the axis (the axis and the trim held fixed for the step).

    Parameters
    ----------
    x : (2V, 3) float
        Offset points, row 2v = v^-, 2v + 1 = v^+.
    edges : (E, 2) int
    twist : (E,) bool
        Twisted beams (:func:`beam_quads`).
    thickness, weight : float

    Returns
    -------
    (residuals, [(variables, gradients)]) or None
        The rows, in the polish's block form; None when no pair is too close.
    """
    from fabkit.geometry.clearance import near_pairs
    from fabkit.geometry.joints import trimmed_quads

    aim = CLASH_AIM * thickness
    i, j = edges[:, 0], edges[:, 1]
    corners = np.stack([2 * i, 2 * i + 1, 2 * j + 1, 2 * j], axis=1)
    corners[twist] = corners[twist][:, [0, 1, 3, 2]]  # as beam_quads has them
    v_minus, v_plus = x[0::2], x[1::2]
    quads = trimmed_quads(
        x[corners], v_minus, v_plus, edges, thickness, TRIM_CAP * thickness
    )
    a, b = near_pairs(quads, edges, aim)
    normal = _unit(np.cross(quads[:, 2] - quads[:, 0], quads[:, 3] - quads[:, 1]))
    # most pairs lie apart along one of their normals: no need for the other axes
    if len(a):
        n2 = np.stack([normal[a], normal[b]], axis=1)  # (P, 2, 3)
        on_a, on_b = n2 @ quads[a].transpose(0, 2, 1), n2 @ quads[b].transpose(0, 2, 1)
        gap = np.maximum(
            on_b.min(axis=2) - on_a.max(axis=2), on_a.min(axis=2) - on_b.max(axis=2)
        )
        a, b = a[gap.max(axis=1) < aim], b[gap.max(axis=1) < aim]
    if not len(a):
        return None
    sides = np.roll(quads, -1, axis=1) - quads  # (E, 4, 3)
    in_plane = np.cross(normal[:, None, :], sides)
    axes = np.concatenate(
        [
            normal[a][:, None],
            normal[b][:, None],
            in_plane[a],
            in_plane[b],
            np.cross(sides[a][:, :, None], sides[b][:, None, :]).reshape(-1, 16, 3),
        ],
        axis=1,
    )  # (P, 26, 3)
    length = np.linalg.norm(axes, axis=2)
    usable = length > 1e-9 * max(float(np.abs(quads).max()), 1.0) ** 2
    axes = axes / np.maximum(length, 1e-300)[:, :, None]
    on_a = axes @ quads[a].transpose(0, 2, 1)  # (P, 26, 4): corners along each axis
    on_b = axes @ quads[b].transpose(0, 2, 1)
    up = on_b.min(axis=2) - on_a.max(axis=2)  # b beyond a along the axis
    down = on_a.min(axis=2) - on_b.max(axis=2)  # a beyond b
    gap = np.where(usable, np.maximum(up, down), -np.inf)
    best = gap.argmax(axis=1)
    sep = gap[np.arange(len(a)), best]
    close = np.flatnonzero(sep < aim)
    if not len(close):
        return None
    k = best[close]
    flip = up[close, k] < down[close, k]
    u = axes[close, k] * np.where(flip, -1.0, 1.0)[:, None]  # b beyond a along u
    ka = np.argmax(np.sum(u[:, None] * quads[a[close]], axis=2), axis=1)
    kb = np.argmin(np.sum(u[:, None] * quads[b[close]], axis=2), axis=1)
    rows = weight * (aim - sep[close])
    grads = [
        (corners[a[close], ka], weight * u),
        (corners[b[close], kb], -weight * u),
    ]
    return rows, grads


SPREAD_WEIGHT = 1.0
"""Weight of keeping mid-edges apart that the polygon mesh holds apart (polish)."""


def _spread_pairs(vertices, edges, options):
    """The pairs of beams the polish holds apart, and how far: (a, b, distance mm).

    Pairs with no joint in common whose polygon-mesh edges lie between one and three
    beam heights apart. Beams stand half a height to either side of their mid-edges;
    two whose edges lie a height or more apart meet only where the polish brings them
    together (it shifts joints for the least length and the joint angles, and on
    small cells that folds the structure). They are kept a height apart.
    """
    from scipy.spatial import cKDTree

    from fabkit.geometry.clearance import edge_gaps

    h = options.lowest_height_mm
    vertices = np.asarray(vertices, float)
    centres = vertices[edges].mean(axis=1)
    half = 0.5 * np.linalg.norm(vertices[edges[:, 1]] - vertices[edges[:, 0]], axis=1)
    reach = 3.0 * h + 2.0 * float(half.max(initial=0.0))
    pairs = cKDTree(centres).query_pairs(reach, output_type="ndarray")
    if not len(pairs):
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    a, b = pairs[:, 0], pairs[:, 1]
    apart = ~np.any(edges[a][:, :, None] == edges[b][:, None, :], axis=(1, 2))
    a, b = a[apart], b[apart]
    gap = edge_gaps(a, b, edges, vertices)
    keep = (gap >= h) & (gap < 3.0 * h)
    return a[keep], b[keep], np.minimum(gap[keep], SPREAD_AIM * h)


SPREAD_AIM = 1.0
"""Mid-edges the polygon mesh holds at least a height apart are kept this many heights
apart."""

POLISH_PARALLEL_WEIGHT = 3.0
"""Weight of --parallel's rows in the polish, against the pull to the surface."""

BOUND_SLACK = 1e-6
"""Rounding allowed on the sine or cosine of a reported angle bound."""

PARALLEL_SIN = np.sin(np.radians(0.5))
"""With --parallel, an offset edge more than 0.5 degrees off its mid-edge is unmet."""


def _report(
    beams: BeamMesh,
    surface: Surface,
    options: BeamOptions,
    n_star: np.ndarray,
    clear: Clearance | None = None,
    gave_way: np.ndarray | None = None,
) -> dict:
    """Every constraint's residuals, the heights at both ends, the shape's distance.

    ``n_star``: the normals the beams were built with (the tilt is against them).

    At joints that :func:`keep_clear` lowered the lower height bound shrinks in the
    same ratio as the normal edge; they are listed under ``clearance``.
    """
    edges = beams.edges
    i, j = edges[:, 0], edges[:, 1]
    quads = beams.quads
    planarity = quad_planarity_mm(quads)
    mids = 0.5 * (beams.v_minus + beams.v_plus)
    edge_dir = _unit(mids[j] - mids[i])

    x = np.zeros((2 * len(beams.v_minus), 3))
    x[0::2], x[1::2] = beams.v_minus, beams.v_plus
    heights = end_heights(x, edges)
    h_i, h_j = heights[: len(edges)], heights[len(edges) :]
    low, high, level = height_bounds(h_i, h_j, options)
    # keep_clear shrinks every height at a joint in its normal edge's ratio (the
    # mid-edges stay), so the lower bound shrinks with it: an end low before is
    # still reported
    ratio = np.ones(len(beams.v_minus))
    for v, (before, after) in (clear.lowered if clear else {}).items():
        ratio[v] = after / before
    end_ratio = ratio[np.concatenate([i, j])]
    lowered_end = end_ratio < 1.0
    height_err = np.maximum(low * end_ratio - heights, 0) + np.maximum(
        heights - high, 0
    )
    offset_len = np.concatenate(
        [
            np.linalg.norm(quads[:, 3] - quads[:, 0], axis=1),
            np.linalg.norm(quads[:, 2] - quads[:, 1], axis=1),
        ]
    )
    length_err = np.maximum(options.min_length_mm - offset_len, 0)
    # the structure's mid-surface, sampled at the joints, along every beam and at
    # every cell's centre (a flat cell of a sphere sags in between its joints)
    centres = replace(beams.mesh, vertices=mids).face_centroids()
    along = [mids[i] + t * (mids[j] - mids[i]) for t in (0.25, 0.5, 0.75)]
    samples = np.vstack([mids, *along, centres])
    foot = closest_points(surface, samples)
    dist = np.linalg.norm(samples - foot, axis=1)
    E = len(edges)
    bad_height = sorted({int(b % E) for b in np.flatnonzero(height_err > 1e-6)})
    bad_length = sorted({int(b % E) for b in np.flatnonzero(length_err > 1e-6)})
    bad_plane = np.flatnonzero(planarity > 1e-6 * options.height_mm).tolist()
    # a beam must be a simple quad (a bow tie, where the offset edges cross, cannot be
    # cut as one part)
    area_vec = np.cross(quads[:, 2] - quads[:, 0], quads[:, 3] - quads[:, 1])
    turns = np.stack(
        [
            np.einsum(
                "ei,ei->e",
                np.cross(
                    quads[:, k] - quads[:, k - 1], quads[:, (k + 1) % 4] - quads[:, k]
                ),
                area_vec,
            )
            for k in range(4)
        ],
        axis=1,
    )
    # convex: no corner turns against the area; a dart (one corner against it) is still
    # simple and can be cut; two against it is a bow tie, and no area at all is none
    not_simple = np.flatnonzero((turns <= 0).sum(axis=1) >= 2).tolist()
    twisted = _twisted(x, edges)
    # the angle between the start normals at a twisted beam's two ends, and its
    # polygon-mesh edge: on a sphere the twisted beams are edges of a split corner
    # (under 3 mm) that the polish lengthened and turned over, not folds
    t_i, t_j = edges[twisted].T
    fold_cos = np.clip(np.einsum("ij,ij->i", n_star[t_i], n_star[t_j]), -1.0, 1.0)
    mesh_edge = np.linalg.norm(
        beams.mesh.vertices[t_i] - beams.mesh.vertices[t_j], axis=1
    )
    joint_angle = smallest_joint_angles(beams.v_minus, beams.v_plus, edges)
    narrow = np.flatnonzero(joint_angle < options.min_joint_angle_deg - 1e-6).tolist()
    reasons = _why_unmet(
        beams, edge_dir, heights, height_err, offset_len, length_err, options, gave_way
    )
    d_dir = _unit(beams.v_plus - beams.v_minus)
    tilt_sin = np.linalg.norm(np.cross(d_dir, n_star), axis=1)
    # the polish keeps these bounds; where heights cannot all be met it may not
    tilted = np.flatnonzero(
        tilt_sin > np.sin(np.radians(options.max_tilt_deg)) + BOUND_SLACK
    )
    end_cos = np.abs(
        np.concatenate(
            [np.sum(d_dir[i] * edge_dir, axis=1), np.sum(d_dir[j] * edge_dir, axis=1)]
        )
    )
    steep = np.flatnonzero(
        end_cos > np.cos(np.radians(options.min_end_angle_deg)) + BOUND_SLACK
    )
    parallel_err = np.concatenate(
        [
            np.linalg.norm(
                np.cross(_unit(quads[:, 3] - quads[:, 0]), edge_dir), axis=1
            ),
            np.linalg.norm(
                np.cross(_unit(quads[:, 2] - quads[:, 1]), edge_dir), axis=1
            ),
        ]
    )
    return {
        "beams": E,
        # per joint, the smallest angle between two of its beams; the least of them
        # sets the largest joint cylinder
        "joint_angle_deg": {
            "min": float(joint_angle.min()) if joint_angle.size else 0.0,
            **_stats(joint_angle),
        },
        "planarity_mm": _stats(planarity),
        "planarity_rel_height": _stats(
            planarity / np.maximum(np.minimum(h_i, h_j), 1e-300)
        ),
        "height_mm": {
            "min": float(heights.min()),
            "max": float(heights.max()),
            "target": options.height_mm,
            "tolerance": options.height_tol_mm,
            "stock": list(options.heights_mm),
        },
        "beam_height_mm": level.tolist(),
        "height_error_mm": _stats(height_err),
        "heights_at_ends_mm": np.round(np.stack([h_i, h_j], axis=1), 6).tolist(),
        "shortest_offset_edge_mm": float(offset_len.min()),
        "length_error_mm": _stats(length_err),
        "parallel_sin": _stats(parallel_err),
        # against the n_i* the beams were built with (--normals surface: the
        # surface's; it was measured against the polygon normals whatever the option)
        "direction_sin": _stats(tilt_sin),
        "surface_distance_mm": {
            "max": float(dist.max()),
            "rms": float(np.sqrt(np.mean(dist**2))),
            "max_rel_diagonal": float(dist.max() / surface.diagonal),
            "rms_rel_diagonal": float(np.sqrt(np.mean(dist**2)) / surface.diagonal),
        },
        "unmet": {
            "planarity": bad_plane,
            "height": bad_height,
            "min_length": bad_length,
            "simple": not_simple,
            "joint_angle": narrow,
            # beams with a normal edge at less than --min-end-angle to them
            "end_angle": sorted({int(b % E) for b in steep}),
            # beams with a normal edge leaning more than --max-tilt from n_i*
            "tilt": sorted(
                {
                    int(e)
                    for e in np.flatnonzero(np.isin(i, tilted) | np.isin(j, tilted))
                }
            ),
            # --parallel: beams whose offset edges are not parallel to the mid-edge
            "parallel": (
                sorted(
                    {int(b % E) for b in np.flatnonzero(parallel_err > PARALLEL_SIN)}
                )
                if options.parallel
                else []
            ),
            "clearance": sorted(
                {b for c in (clear.left if clear else ()) for b in c.beams}
            ),
        },
        "clearance": _clearance_report(beams, clear, heights, lowered_end),
        "hold_apart": {
            "on": options.hold_apart,
            "height_ends_given_up": int(
                np.count_nonzero(gave_way & (height_err > 1e-6))
                if gave_way is not None
                else 0
            ),
        },
        "twisted": {
            "beams": np.flatnonzero(twisted).tolist(),
            "fold_deg": np.round(np.degrees(np.arccos(fold_cos)), 1).tolist(),
            "mesh_edge_mm": np.round(mesh_edge, 1).tolist(),
            "note": "normal edges point to opposite sides of these beams: their "
            "quads join v_i^+ to v_j^- and v_i^- to v_j^+. Where fold_deg is over 90 "
            "the surface folds along the beam; elsewhere the beam stage turned it "
            "over while lengthening a polygon-mesh edge shorter than --min-length "
            "(mesh_edge_mm)",
        },
        "unmet_reasons": reasons
        + [
            {
                "beam": b,
                "why": "the quad is not simple (its normal edges cross), so it "
                "cannot be cut as one part"
                + (
                    "; it is twisted (its normal edges point to opposite sides of "
                    "it: see twisted, fold_deg and mesh_edge_mm)"
                    if twisted[b]
                    else ""
                ),
            }
            for b in not_simple
        ]
        + [
            {
                "joint": v,
                "angle_deg": float(joint_angle[v]),
                "why": f"seen along its normal edge, two of its beams make "
                f"{joint_angle[v]:.1f} degrees (< {options.min_joint_angle_deg:g}), so "
                "its cylinder must be larger: not reached by the solver",
            }
            for v in narrow
        ],
    }


def _clearance_report(beams, clear, heights, lowered_end) -> dict | None:
    """The ``clearance`` section: joints lowered, beams lowered, pairs left and why."""
    if clear is None:
        return None
    from fabkit.geometry.clearance import segment_distances

    edges = beams.edges
    E = len(edges)
    mids = 0.5 * (beams.v_minus + beams.v_plus)
    left = []
    for c in clear.left:
        a, b = c.beams
        gap = float(
            segment_distances(
                mids[edges[[a], 0]],
                mids[edges[[a], 1]],
                mids[edges[[b], 0]],
                mids[edges[[b], 1]],
            )[0][0]
        )
        why = (
            f"their mid-edges are {gap:.1f} mm apart: the polygon mesh itself comes "
            "closer than the clearance here (a part thinner than the cells can "
            "follow); use more --sites or a larger --size"
            if gap < clear.clearance_mm
            else f"{c.distance_mm:.1f} mm apart with both lowered as far as allowed "
            "(half the normal edge); use lower beams (--height) or a larger --size"
        )
        left.append(
            {
                "beams": [int(a), int(b)],
                "distance_mm": c.distance_mm,
                "mid_edges_mm": gap,
                "at_mm": list(c.at_mm),
                "why": why,
            }
        )
    ends = np.flatnonzero(lowered_end)
    return {
        "clearance_mm": clear.clearance_mm,
        "pairs_found": clear.pairs_before,
        "pairs_left": len(clear.left),
        "steps": clear.steps,
        "joints_lowered": [
            {"joint": v, "normal_edge_mm": [before, after]}
            for v, (before, after) in sorted(clear.lowered.items())
        ],
        "beams_lowered": sorted({int(b % E) for b in ends}),
        "lowest_lowered_end_mm": float(heights[ends].min()) if len(ends) else None,
        "left": left,
    }


def _why_unmet(
    beams, edge_dir, heights, height_err, offset_len, length_err, options, gave_way
) -> list[dict]:
    """One entry per beam end or offset edge that misses its bound, saying why.

    ``gave_way`` (2E,) bool, optional: the ends whose heights the polish gave up to
    hold beams apart.
    """
    edges = beams.edges
    E = len(edges)
    ends = np.concatenate([edges[:, 0], edges[:, 1]])
    d = beams.v_plus - beams.v_minus
    u = _unit(d)
    sines = np.linalg.norm(
        np.cross(u[ends], np.concatenate([edge_dir, edge_dir])), axis=1
    )
    s_min = np.full(len(d), np.inf)
    s_max = np.zeros(len(d))
    np.minimum.at(s_min, ends, sines)
    np.maximum.at(s_max, ends, sines)
    # the length of normal edge v must lie in [low_k / s_k, high_k / s_k] for each
    # of its beams k; no length does when the largest lower end passes the smallest upper
    low, high, _ = height_bounds(heights[:E], heights[E:], options)
    s_safe = np.maximum(sines, 1e-300)
    l_lo = np.zeros(len(d))
    l_hi = np.full(len(d), np.inf)
    np.maximum.at(l_lo, ends, low / s_safe)
    np.minimum.at(l_hi, ends, high / s_safe)
    out = []
    for b in np.flatnonzero(height_err > 1e-6):
        v = int(ends[b])
        entry = {
            "beam": int(b % E),
            "vertex": v,
            "height_mm": float(heights[b]),
            "sin_range": [float(s_min[v]), float(s_max[v])],
        }
        if gave_way is not None and gave_way[b]:
            entry["why"] = (
                "given up to hold beams apart: the polish lets a height miss its "
                "bounds before it lets two beams pass through each other "
                "(--no-hold-apart keeps the heights)"
            )
        elif heights[b] > high[b] and np.any(
            offset_len[np.tile((edges == v).any(axis=1), 2)]
            <= options.min_length_mm * (1 + 1e-2)
        ):
            entry["why"] = (
                f"lowering vertex {v} further would take an offset edge there below "
                f"--min-length {options.min_length_mm:g} mm (a smaller --min-length "
                "lets it go down)"
            )
        elif l_lo[v] > l_hi[v] * (1 + 1e-9):
            entry["why"] = (
                f"the beams at vertex {v} meet its normal edge at angles with "
                f"sines {s_min[v]:.3f}..{s_max[v]:.3f}: no one length of it gives "
                f"every one of them a height within its bounds (it would need "
                f"{l_lo[v]:.2f} mm for one and at most {l_hi[v]:.2f} mm for another)"
            )
        else:
            entry["why"] = "not reached by the solver"
        out.append(entry)
    mid_len = np.linalg.norm(
        0.5 * (beams.v_minus + beams.v_plus)[edges[:, 1]]
        - 0.5 * (beams.v_minus + beams.v_plus)[edges[:, 0]],
        axis=1,
    )
    for b in np.flatnonzero(length_err > 1e-6):
        e = int(b % E)
        out.append(
            {
                "beam": e,
                "offset_edge_mm": float(offset_len[b]),
                "why": f"its mid-edge is {mid_len[e]:.2f} mm long and the normal "
                f"edges at its ends are not parallel enough to keep both "
                f"offset edges >= {options.min_length_mm:g} mm",
            }
        )
    return out
