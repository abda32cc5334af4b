"""Joints with material thickness (paper §6.1, Eq. 22-26): cylinders and trimmed beams.

A beam is its planar quad thickened by the material thickness t, **centred** on the
quad (t/2 to either side); that choice is made here and kept by every later stage.
Every beam quad at joint i contains the normal edge d_i, so looking along
n_i = d_i / |d_i| each beam is a strip of width t starting at the joint's axis, in the
direction e'_ij, the beam's mid-edge projected onto the plane normal to n_i (Eq. 22).
Two neighbouring strips whose directions make the angle theta < pi first stop
overlapping at the distance r_ijk = (t/2) / tan(theta/2) from the axis, where their
facing sides cross on the bisector at d_ijk = (t/2) / sin(theta/2) (Eq. 23, with t/2 for
the centred thickness). The joint cylinder gets the radius r_i = max over the pairs
(Eq. 24), so the two beams with the smallest angle just touch and no two overlap; a
radius policy may round it up. Every beam then starts on the cylinder:
v_ij^+- = v_i^+- + r_i e'_ij (Eq. 25), and the cylinder is as high as the mean normal
edge (Eq. 26).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fabkit.errors import DesignError, InvalidInputError

__all__ = [
    "RADIUS_POLICIES",
    "JointOptions",
    "Structure",
    "joint_checks",
    "pair_radius",
    "structure",
]

RADIUS_POLICIES = ("per-joint", "global", "stock")


@dataclass(frozen=True, kw_only=True)
class JointOptions:
    """Thickness and radius policy; lengths in mm."""

    thickness_mm: float = 6.0
    radius_policy: str = "per-joint"
    """``per-joint`` (Eq. 24), ``global`` (the largest for all) or ``stock`` (each
    rounded up to the next of ``stock_radii_mm``)."""
    stock_radii_mm: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not self.thickness_mm > 0:
            raise InvalidInputError(
                f"thickness {self.thickness_mm}: must be a length > 0 mm"
            )
        if self.radius_policy not in RADIUS_POLICIES:
            raise InvalidInputError(
                f"--radius-policy {self.radius_policy!r}: use one of "
                + ", ".join(RADIUS_POLICIES)
            )
        if self.radius_policy == "stock" and not self.stock_radii_mm:
            raise InvalidInputError(
                "--radius-policy stock: the material profile lists no stock_radii_mm"
            )


@dataclass(frozen=True, eq=False)
class Structure:
    """Joint cylinders and trimmed beams.

    Attributes
    ----------
    edges : (E, 2) int64
    centre : (V, 3) float64
        The joint's centre, the mid-point of its normal edge, mm.
    axis : (V, 3) float64
        n_i, unit, from v_i^- to v_i^+.
    radius : (V,) float64
        r_i after the radius policy, mm.
    radius_needed : (V,) float64
        r_i of Eq. 24, mm.
    height : (V,) float64
        h_i of Eq. 26, mm.
    direction : (E, 2, 3) float64
        e'_ij at end i (``[:, 0]``) and e'_ji at end j (``[:, 1]``), unit.
    trimmed : (E, 4, 3) float64
        v_ij^-, v_ij^+, v_ji^+, v_ji^- (Eq. 25), mm.
    thickness : float
    """

    edges: np.ndarray
    centre: np.ndarray
    axis: np.ndarray
    radius: np.ndarray
    radius_needed: np.ndarray
    height: np.ndarray
    direction: np.ndarray
    trimmed: np.ndarray
    thickness: float


def pair_radius(theta: np.ndarray, thickness: float) -> tuple[np.ndarray, np.ndarray]:
    """r_ijk and d_ijk of Eq. 23 for strips of width t meeting at the angle theta.

    Solves r e + (t/2) e_perp = d b for the unit edge e, its normal e_perp towards the
    other strip and the unit bisector b at theta/2 from e: r = (t/2) / tan(theta/2),
    d = (t/2) / sin(theta/2). At theta >= pi the strips never overlap: r = 0.
    """
    theta = np.asarray(theta, float)
    half = 0.5 * thickness
    with np.errstate(divide="ignore"):
        r = np.where(theta < np.pi, half / np.tan(0.5 * theta), 0.0)
        d = half / np.sin(0.5 * theta)
    return np.maximum(r, 0.0), d


def _frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors a, b with (a, b, n) right-handed, for each row of n."""
    helper = np.where(
        (np.abs(n[:, 0]) < 0.9)[:, None], np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    )
    a = np.cross(helper, n)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    return a, np.cross(n, a)


@dataclass(frozen=True, eq=False)
class EndGeometry:
    """What the joint cylinders of a planar beam mesh are made from (Eq. 22-24).

    Attributes
    ----------
    centre, axis : (V, 3) float64
        The mid-point of each normal edge (mm) and n_i, unit, from v_i^- to v_i^+.
    direction : (E, 2, 3) float64
        e'_ij at end i (``[:, 0]``) and e'_ji at end j (``[:, 1]``), unit.
    radius_needed : (V,) float64
        r_i of Eq. 24, mm.
    smallest_deg : (V,) float64
        The smallest angle between two beams of each joint, seen along n_i.
    """

    centre: np.ndarray
    axis: np.ndarray
    direction: np.ndarray
    radius_needed: np.ndarray
    smallest_deg: np.ndarray


def end_geometry(
    v_minus: np.ndarray, v_plus: np.ndarray, edges: np.ndarray, thickness: float
) -> EndGeometry:
    """Beam directions at every joint and the cylinder radius each joint needs.

    Vectorised over joints of any valence: the neighbours around each joint are its
    beams sorted by their angle about n_i, the last one's neighbour the first.
    """
    centre = 0.5 * (v_minus + v_plus)
    d = v_plus - v_minus
    axis = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    i, j = edges[:, 0], edges[:, 1]
    V = len(v_minus)

    def projected(at: np.ndarray, to: np.ndarray) -> np.ndarray:
        e = centre[to] - centre[at]
        n = axis[at]
        p = e - np.sum(e * n, axis=1, keepdims=True) * n
        return p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-300)

    direction = np.stack([projected(i, j), projected(j, i)], axis=1)  # (E, 2, 3)

    # the angles between neighbouring beams around every joint, seen along n_i
    ends = np.concatenate([i, j])
    dirs = np.concatenate([direction[:, 0], direction[:, 1]])
    a, b = _frame(axis)
    phi = np.arctan2(np.sum(dirs * b[ends], axis=1), np.sum(dirs * a[ends], axis=1))
    order = np.lexsort((phi, ends))
    key, angle = ends[order], phi[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]][: len(key)])
    last = np.r_[first[1:], len(key)][: len(first)] - 1
    nxt = np.arange(len(key)) + 1  # each beam's neighbour counter-clockwise ...
    nxt[last] = first  # ... the last one's is the first again, a turn on
    gaps = (angle[nxt] - angle) % (2 * np.pi)
    gaps[first[first == last]] = 2 * np.pi  # a joint with a single beam
    r, _ = pair_radius(gaps, thickness)
    needed = np.zeros(V)
    np.maximum.at(needed, key, r)
    smallest = np.full(V, 2 * np.pi)
    np.minimum.at(smallest, key, gaps)
    return EndGeometry(centre, axis, direction, needed, np.degrees(smallest))


def trim_offsets(
    edges: np.ndarray, direction: np.ndarray, radius: np.ndarray
) -> np.ndarray:
    """(E, 4, 3): how each corner v_i^-, v_i^+, v_j^+, v_j^- moves to its cylinder.

    Eq. 25: both corners at end i move r_i along e'_ij, both at end j r_j along
    e'_ji; added to a beam's quad (in either corner order at j) it gives the trimmed
    beam.
    """
    at_i = radius[edges[:, 0]][:, None, None] * direction[:, None, 0]
    at_j = radius[edges[:, 1]][:, None, None] * direction[:, None, 1]
    return np.concatenate([at_i, at_i, at_j, at_j], axis=1)


def _left_along(
    centre: np.ndarray, direction: np.ndarray, radius: np.ndarray, edges: np.ndarray
) -> np.ndarray:
    """(E,): what the cylinders at a beam's ends leave of it; <= 0 when swallowed.

    Measured along the beam, times its length between the joint centres.
    """
    i, j = edges[:, 0], edges[:, 1]
    start = centre[i] + radius[i][:, None] * direction[:, 0]
    stop = centre[j] + radius[j][:, None] * direction[:, 1]
    return np.sum((stop - start) * (centre[j] - centre[i]), axis=1)


def trimmed_quads(
    quads: np.ndarray,
    v_minus: np.ndarray,
    v_plus: np.ndarray,
    edges: np.ndarray,
    thickness: float,
    cap_mm: float = math.inf,
) -> np.ndarray:
    """(E, 4, 3): beam quads trimmed at the cylinders their joints need (Eq. 24-25).

    The radius is each joint's own (the ``per-joint`` policy, the parts stage's
    default), at most ``cap_mm``. ``quads`` are the untrimmed beams in either corner
    order at j (:func:`~fabkit.geometry.beams.beam_quads`). A beam that the cylinders
    at its two ends would swallow (which :func:`structure` refuses) keeps its
    untrimmed quad, so that it is measured as the largest it could be rather than
    turned inside out.
    """
    edges = np.asarray(edges, np.int64)
    ends = end_geometry(v_minus, v_plus, edges, thickness)
    radius = np.minimum(ends.radius_needed, cap_mm)
    with np.errstate(invalid="ignore"):  # endless cylinders (beams in line): inf * 0
        trimmed = quads + trim_offsets(edges, ends.direction, radius)
        swallowed = ~(_left_along(ends.centre, ends.direction, radius, edges) > 0)
    trimmed[swallowed] = quads[swallowed]
    return trimmed


def structure(
    v_minus: np.ndarray,
    v_plus: np.ndarray,
    edges: np.ndarray,
    options: JointOptions,
    joint_names: dict[int, str] | None = None,
    beam_names: dict[int, str] | None = None,
) -> Structure:
    """Joint radii, cylinder heights and trimmed beams for a planar beam mesh.

    Parameters
    ----------
    v_minus, v_plus : (V, 3) float64
        The offset points, mm.
    edges : (E, 2) int64
    options : JointOptions
    joint_names, beam_names : dict, optional
        Ids (``J3``, ``B7``) to name joints and beams in errors.

    Raises
    ------
    InvalidInputError
        When a stock radius is too small for a joint; :class:`DesignError` (a kind of
        InvalidInputError) when the cylinders at a beam's two ends leave nothing of it.
    """
    v_minus = np.asarray(v_minus, float)
    v_plus = np.asarray(v_plus, float)
    edges = np.asarray(edges, np.int64)
    V, E = len(v_minus), len(edges)
    jn = joint_names or {v: f"joint {v}" for v in range(V)}
    bn = beam_names or {e: f"beam {e}" for e in range(E)}
    t = options.thickness_mm
    ends = end_geometry(v_minus, v_plus, edges, t)
    centre, axis, direction = ends.centre, ends.axis, ends.direction
    needed = ends.radius_needed
    i, j = edges[:, 0], edges[:, 1]
    # the design's own cylinders first: beams in line need an endless one, which no
    # stock radius (nor a global one) could be
    _refuse_swallowed(ends, needed, edges, jn, bn)
    radius = _apply_policy(needed, options, jn)
    _refuse_swallowed(ends, radius, edges, jn, bn)
    height = np.linalg.norm(v_plus - v_minus, axis=1)  # Eq. 26: the three are equal
    untrimmed = np.stack([v_minus[i], v_plus[i], v_plus[j], v_minus[j]], axis=1)
    trimmed = untrimmed + trim_offsets(edges, direction, radius)
    return Structure(
        edges=edges,
        centre=centre,
        axis=axis,
        radius=radius,
        radius_needed=needed,
        height=height,
        direction=direction,
        trimmed=trimmed,
        thickness=t,
    )


def _refuse_swallowed(
    ends: EndGeometry, radius: np.ndarray, edges: np.ndarray, jn: dict, bn: dict
) -> None:
    """DesignError when the cylinders of ``radius`` at a beam's two ends leave nothing."""
    i, j = edges[:, 0], edges[:, 1]
    with np.errstate(invalid="ignore"):  # endless cylinders at both ends: inf - inf
        left = _left_along(ends.centre, ends.direction, radius, edges)
    gone = np.flatnonzero(~(left > 0))
    if not len(gone):
        return
    e = int(gone[0])
    v = int(i[e]) if radius[i[e]] >= radius[j[e]] else int(j[e])
    smallest = ends.smallest_deg

    def shown(r: float) -> str:  # two beams in line need a cylinder without end
        return f"{r:.3g} mm" if r < 1e4 else "unbounded"

    in_line = (
        f"two beams at {jn[v]} lie in line (seen along its normal edge they make "
        f"{smallest[v]:.1f} degrees)"
        if max(radius[i[e]], radius[j[e]]) >= 1e4
        else f"seen along its normal edge, two beams at {jn[v]} make "
        f"{smallest[v]:.1f} degrees"
    )
    raise DesignError(
        f"{bn[e]} ({jn[int(i[e])]}-{jn[int(j[e])]}): the joint cylinders at its "
        f"ends (r = {shown(radius[i[e]])} and {shown(radius[j[e]])}) leave "
        f"nothing of it ({len(gone)} beams in all); {in_line} - run fabkit beams "
        "with a larger --min-joint-angle or --min-length, or use fewer --sites, a "
        "larger --size, lower beams (--height) or a thinner material"
    )


def _apply_policy(needed: np.ndarray, options: JointOptions, names: dict) -> np.ndarray:
    if options.radius_policy == "per-joint":
        return needed.copy()
    if options.radius_policy == "global":
        return np.full_like(needed, needed.max(initial=0.0))
    stock = np.sort(np.asarray(options.stock_radii_mm, float))
    k = np.searchsorted(stock, needed - 1e-9)
    too_big = np.flatnonzero(k >= len(stock))
    if len(too_big):
        v = int(too_big[np.argmax(needed[too_big])])
        raise InvalidInputError(
            f"{names[v]} needs a cylinder of radius {needed[v]:.1f} mm but the largest "
            f"stock radius is {stock[-1]:g} mm ({len(too_big)} joints too large); add a "
            "larger one to stock_radii_mm or use --radius-policy per-joint"
        )
    return stock[k]


def joint_checks(s: Structure, tol: float = 0.01) -> dict:
    """The promises of §6.1, checked from the trimmed beams themselves.

    Looking along each joint's axis, every beam near the joint is a strip t wide from
    its trimmed end; the check builds those footprints with shapely and measures:

    - ``overlaps``: pairs of beams at a joint whose footprints overlap by more than
      ``tol`` (must be none);
    - ``not_touching``: joints whose two beams with the smallest angle are more than
      ``tol`` apart (none for the per-joint radius; a larger radius opens gaps);
    - ``off_cylinder``: beam ends whose end face is not on the joint's cylinder.

    Returns
    -------
    dict
        Each key a list of (joint, beams...) tuples, empty when all is well, plus
        ``smallest_gap_mm`` per joint.
    """
    from shapely.geometry import Polygon

    edges = s.edges
    V = len(s.centre)
    a, b = _frame(s.axis)
    half = 0.5 * s.thickness
    by_joint: list[list[tuple[int, int]]] = [[] for _ in range(V)]
    for e, (i, j) in enumerate(edges):
        by_joint[i].append((e, 0))
        by_joint[j].append((e, 1))
    overlaps, not_touching, off = [], [], []
    gaps = np.zeros(V)
    for v in range(V):
        feet, angles = [], []
        for e, end in by_joint[v]:
            corners = s.trimmed[e, [0, 1]] if end == 0 else s.trimmed[e, [3, 2]]
            rel = corners - s.centre[v]
            radial = rel - np.sum(rel * s.axis[v], axis=1, keepdims=True) * s.axis[v]
            dist = np.linalg.norm(radial, axis=1)
            if np.abs(dist - s.radius[v]).max() > tol:
                off.append((v, e))
            u = s.direction[e, end]
            w = np.cross(s.axis[v], u)
            other = edges[e, 1 - end]
            reach = max(
                np.linalg.norm(s.centre[other] - s.centre[v]) * 0.5, s.radius[v] + 1
            )
            pts = [
                s.radius[v] * u + half * w,
                reach * u + half * w,
                reach * u - half * w,
                s.radius[v] * u - half * w,
            ]
            feet.append(Polygon([(p @ a[v], p @ b[v]) for p in pts]))
            angles.append(np.arctan2(u @ b[v], u @ a[v]))
        k = len(feet)
        for p in range(k):
            for q in range(p + 1, k):
                inter = (
                    feet[p].buffer(-0.5 * tol).intersection(feet[q].buffer(-0.5 * tol))
                )
                if not inter.is_empty and inter.area > 0:
                    overlaps.append((v, by_joint[v][p][0], by_joint[v][q][0]))
        if k >= 2:
            order = np.argsort(angles)
            ang = np.array(angles)[order]
            gap = np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))
            p = int(np.argmin(gap))
            fp, fq = feet[order[p]], feet[order[(p + 1) % k]]
            gaps[v] = fp.distance(fq)
            if gaps[v] > tol:
                not_touching.append((v, by_joint[v][order[p]][0]))
    return {
        "overlaps": overlaps,
        "not_touching": not_touching,
        "off_cylinder": off,
        "smallest_gap_mm": gaps,
    }
