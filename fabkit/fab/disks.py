"""Where each support disk goes along its joint's axis: clear of every part near it.

A support disk (paper Fig. 9, right) lies in the plane normal to its joint's axis,
centred on it, beyond one end of the joint: under the v^- ends or over the v^+ ends.
Its holes, seen along the axis, are fixed by its beams' tie holes; what is left to
choose is the side and how far off the ends it keeps. Four things decide it:

- its own beams: the disk starts where the last of them ends within its radius;
- the beams of the other joints, which a disk as wide as its outermost holes reaches
  where beams are short or the surface curves tightly;
- the other disks;
- the cable ties: each goes from a hole of the disk straight to a beam's tie hole,
  and no other part (beam or disk) may lie across that path, nor the disk across
  another disk's (placed only clear of the parts, 43 ties of the default job went
  through a neighbouring part);
- :data:`DISK_GAP_MAX`: a disk farther off its ends than that holds nothing.

Every part near a disk is a convex slab (a prism over its outline's hull, the material
thick). The part of it inside the disk's cylinder (its outline, seen along the axis)
is convex too, so along the axis it spans one interval, found exactly from the slab's
corners, its edges' crossings with the cylinder's walls and the walls' edges'
crossings with its faces (:func:`axial_reach`). A disk is clear of that part where its
own thickness misses the interval.

The disks are placed one after another, in assembly order, each as near its ends as
it can be on either side, clear of the beams and of the disks placed before it, its
ties too (:meth:`_Disk.ties_free`); a second pass moves each nearer where the ones
after it left room, and a disk without room moves those in its way elsewhere. A
disk with no room within :data:`DISK_GAP_MAX` on either side is left out and listed
with what is in its way; its joint is tied as with ``--no-disks``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from fabkit.fab.part import Part

__all__ = [
    "DISK_CLEAR",
    "DISK_GAP_MAX",
    "TIE_CLEAR",
    "DiskLeftOut",
    "Slab",
    "axial_reach",
    "place_disks",
]

DISK_GAP_MAX = 30.0
"""The farthest a support disk keeps off its joint's ends, mm: a cable tie from its
hole to the beam's hole (at mid-height, ``tie_hole_from_end`` in) and back stays
under 200 mm for beams up to 60 mm high."""

DISK_CLEAR = 0.1
"""The least room between a disk and another joint's beam or disk along the disk's
own axis, mm (against its own beams it rests). Two disks at an angle may come nearer
than that along the other's axis, never into each other."""

_EPS = 1e-9


@dataclass(frozen=True)
class DiskLeftOut:
    """A support disk with no place clear of the parts round it."""

    disk: str
    joint: int
    """The joint's vertex index."""
    blocked_by: tuple[str, ...]
    """The parts (other joints' beams, other disks) in its way on both sides."""


@dataclass(frozen=True, eq=False)
class Slab:
    """A part as a convex solid in model space: the prism over its outline's hull.

    ``corners`` (2k, 3): the hull's corners on the -z face, then on the +z face (of
    the part's frame); ``planes`` (k + 2, 4): rows (a, b) with a . x <= b inside.
    """

    corners: np.ndarray
    planes: np.ndarray

    @cached_property
    def ball(self) -> tuple[np.ndarray, float]:
        """A sphere round the slab: its corners' mean and their farthest distance."""
        mid = self.corners.mean(axis=0)
        return mid, float(np.linalg.norm(self.corners - mid, axis=1).max())

    @classmethod
    def of(cls, part: Part, thickness: float) -> Slab:
        """``part``'s slab, ``thickness`` mm, its mid-plane the part's z = 0."""
        from scipy.spatial import ConvexHull

        outline = np.asarray(part.outline, float)
        hull = outline[ConvexHull(outline).vertices]  # counter-clockwise in 2D
        r, o = np.asarray(part.to_3d, float)[:3, :3], np.asarray(part.to_3d)[:3, 3]
        flat = hull @ r[:, :2].T + o
        half = 0.5 * thickness * r[:, 2]
        corners = np.vstack([flat - half, flat + half])
        edge = np.roll(hull, -1, axis=0) - hull
        out2 = np.column_stack([edge[:, 1], -edge[:, 0]])
        out2 /= np.linalg.norm(out2, axis=1)[:, None]
        normals = out2 @ r[:, :2].T  # in the part's plane, outwards from each edge
        planes = np.vstack(
            [
                np.column_stack([normals, np.einsum("ij,ij->i", normals, flat)]),
                [*r[:, 2], r[:, 2] @ o + 0.5 * thickness],
                [*-r[:, 2], -(r[:, 2] @ o) + 0.5 * thickness],
            ]
        )
        return cls(corners, planes)

    @property
    def edges(self) -> np.ndarray:
        """(3k, 2) corner index pairs: both faces' rims and the edges across."""
        k = len(self.corners) // 2
        ring = np.arange(k)
        rim = np.column_stack([ring, (ring + 1) % k])
        return np.vstack([rim, rim + k, np.column_stack([ring, ring + k])])


def axial_reach(
    slab: Slab, origin: np.ndarray, frame: np.ndarray, rim: np.ndarray
) -> tuple[float, float] | None:
    """Where along an axis a convex slab lies inside a cylinder round it, or None.

    The cylinder: the convex polygon ``rim`` (m, 2), counter-clockwise, in the plane
    through ``origin`` spanned by the first two columns of ``frame`` (3 x 3, right-
    handed, orthonormal; its third column is the axis), swept along the axis. Returns
    the least and the greatest height along the axis (from ``origin``, mm) of the
    points of ``slab`` inside it: the extremes of a convex polytope lie at its
    corners, which are the slab's corners inside the cylinder, its edges' crossings
    with the cylinder's walls, and the walls' edges' crossings with its faces.

    >>> from fabkit.fab.part import Part
    >>> square = np.array([[-1.0, -1], [1, -1], [1, 1], [-1, 1]])
    >>> lifted = np.eye(4); lifted[:3, 3] = (0.5, 0, 10)  # 2 x 2 x 1 mm at z 10
    >>> axial_reach(Slab.of(Part("P", "beam", square, to_3d=lifted), 1.0),
    ...             np.zeros(3), np.eye(3), 3 * square)
    (9.5, 10.5)
    """
    local = (slab.corners - origin) @ frame
    a = slab.planes[:, :3] @ frame  # the planes in the cylinder's frame
    b = slab.planes[:, 3] - slab.planes[:, :3] @ origin
    nxt = np.roll(rim, -1, axis=0)
    wall = np.column_stack([nxt[:, 1] - rim[:, 1], rim[:, 0] - nxt[:, 0]])  # outwards
    level = np.einsum("ij,ij->i", wall, rim)
    heights = []
    # the slab's corners inside the cylinder
    inside = (local[:, :2] @ wall.T <= level + _EPS).all(axis=1)
    heights.append(local[inside, 2])
    # its edges' crossings with the walls (seen along the axis, segment by segment)
    pairs = slab.edges
    p, q = local[pairs[:, 0]], local[pairs[:, 1]]
    d = q[:, None, :2] - p[:, None, :2]  # (e, 1, 2)
    w = (nxt - rim)[None, :, :]  # (1, m, 2)
    off = rim[None, :, :] - p[:, None, :2]
    den = d[..., 0] * w[..., 1] - d[..., 1] * w[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (off[..., 0] * w[..., 1] - off[..., 1] * w[..., 0]) / den
        u = (off[..., 0] * d[..., 1] - off[..., 1] * d[..., 0]) / den
    hit = (np.abs(den) > _EPS) & (s >= -_EPS) & (s <= 1 + _EPS)
    hit &= (u >= -_EPS) & (u <= 1 + _EPS)
    e_idx, _ = np.nonzero(hit)
    heights.append(p[e_idx, 2] + s[hit] * (q[e_idx, 2] - p[e_idx, 2]))
    # the walls' edges (lines along the axis through the rim's corners) in the slab
    reach = b[None, :] - rim @ a[:, :2].T  # (m, planes): a_z * z <= reach
    az = a[:, 2][None, :]
    with np.errstate(all="ignore"):
        bound = reach / az
    up = np.where(az > _EPS, bound, np.inf).min(axis=1)
    down = np.where(az < -_EPS, bound, -np.inf).max(axis=1)
    flat_ok = np.where(np.abs(az) <= _EPS, reach >= -_EPS, True).all(axis=1)
    through = flat_ok & (down <= up) & np.isfinite(up) & np.isfinite(down)
    heights.append(up[through])
    heights.append(down[through])
    z = np.concatenate(heights)
    if not len(z):
        return None
    return float(z.min()), float(z.max())


def place_disks(
    blanks: list[tuple],
    beams: list[tuple[Part, tuple[int, int]]],
    centre: np.ndarray,
    axis: np.ndarray,
    height: np.ndarray,
    thickness: float,
    gap_max: float = DISK_GAP_MAX,
) -> tuple[list[Part], list[DiskLeftOut]]:
    """Each disk moved along its axis to its place, or left out.

    ``blanks``: (disk, joint vertex[, ties]), in assembly order, each disk with its
    mid-plane through the joint's centre (its ``to_3d`` origin there, its z the
    joint's axis); ties: (a beam's tie hole in model space, the disk's :class:`Hole`
    a tie from it goes to), which no other part may cross either. ``beams``: (beam
    part, its two joints). ``centre``, ``axis``, ``height``: the joints' centres, unit
    axes and heights (v^- to v^+), mm. Returns the placed disks (in the order of
    ``blanks``) and those left out.
    """
    t = thickness
    slabs = [Slab.of(b, t) for b, _ in beams]
    b_mid = np.array([s.ball[0] for s in slabs]).reshape(-1, 3)
    b_reach = np.array([s.ball[1] for s in slabs])
    disks = [
        _Disk.of(d, v, centre, axis, height, t, gap_max, *ties)
        for d, v, *ties in blanks
    ]
    own_of: dict[int, list[int]] = {}  # joint -> its beams
    for k, (_, ends) in enumerate(beams):
        for v in set(ends):
            own_of.setdefault(v, []).append(k)
    for d in disks:
        own = own_of.get(d.joint, [])
        reach = [axial_reach(slabs[k], d.origin, d.frame, d.rim) for k in own]
        low = min((r[0] for r in reach if r), default=0.0)
        high = max((r[1] for r in reach if r), default=0.0)
        half = 0.5 * height[d.joint]
        # the mid-plane's least distance along each side: against the farthest end
        d.start = {-1: max(-low, half) + 0.5 * t, 1: max(high, half) + 0.5 * t}
        d.own = [(*r, beams[k][0].id) for k, r in zip(own, reach, strict=True) if r]
        near = np.linalg.norm(b_mid - d.origin, axis=1) < b_reach + d.sweep
        for k in np.flatnonzero(near):
            if d.joint in beams[k][1]:
                continue
            r = axial_reach(slabs[k], d.origin, d.frame, d.rim)
            if r is not None:
                d.fixed.append((r[0], r[1], beams[k][0].id))
                d.fixed_slabs.append(slabs[k])
    origins = np.array([d.origin for d in disks]).reshape(-1, 3)
    sweeps = np.array([d.sweep for d in disks])
    for i, d in enumerate(disks):
        close = np.linalg.norm(origins - d.origin, axis=1) < d.sweep + sweeps
        close[i] = False
        d.neighbours = [disks[j] for j in np.flatnonzero(close)]
    for _ in range(4):  # until no disk moves: nearer its ends, or in at all
        moved = False
        for _ in range(4):
            step = False
            for d in disks:
                at = d.best(d.around())
                if at is not None and (d.at is None or d.gap(at) < d.gap(d.at) - _EPS):
                    d.at, step = at, True
            if not step:
                break
            moved = True
        made = [d for d in disks if d.at is None and _make_room(d)]
        if not (moved or made):
            break
    placed, left_out = [], []
    for d in disks:
        if d.at is None:
            left_out.append(DiskLeftOut(d.part.id, d.joint, d.blocking(d.around())))
        else:
            placed.append(d.placed())
    return placed, left_out


def _make_room(d: _Disk) -> bool:
    """Whether ``d``, which the disks round it leave no room for, found some.

    Tried: each place the beams leave it (the nearer side first), with the disks in
    its way moved to the nearest place they have then; where one of them has none,
    they all go back.
    """
    tries = [
        at
        for side in (-1, 1)
        if (at := d.best(d.fixed, only=side, disks=False)) is not None
    ]
    for at in sorted(tries, key=d.gap):
        d.at = at
        in_way = [e for e in d.neighbours if e.at is not None and d.clashes(e)]
        was = [(e, e.at) for e in in_way]
        for e in in_way:
            e.at = e.best(e.around())
            if e.at is None:
                break
        else:
            return True
        for e, at_before in was:
            e.at = at_before
    d.at = None
    return False


class _Disk:
    """One disk's search: its fixed frame, the room its own beams leave, its place."""

    def __init__(self, part, joint, origin, frame, thickness, half, gap_max, ties=()):
        self.part, self.joint = part, joint
        # each tie: from its hole in the disk (at the disk's mid-plane) to the
        # beam's tie hole; no other part may lie across it
        self.tie_holes = np.array([[h.x, h.y] for _, h in ties]).reshape(-1, 2)
        self.tie_ends = np.array([p for p, _ in ties], float).reshape(-1, 3)
        self.fixed_slabs: list[Slab] = []  # the other joints' beams in its reach
        self.origin, self.frame = origin, frame
        self.rim = np.asarray(part.outline, float)
        self.t, self.half, self.gap_max = thickness, half, gap_max
        radius = float(np.linalg.norm(self.rim, axis=1).max())
        self.sweep = float(np.hypot(radius, half + thickness + gap_max))
        self.start: dict[int, float] = {}
        self.fixed: list[tuple[float, float, str]] = []  # other joints' beams
        self.own: list[tuple[float, float, str]] = []  # its own beams
        self.neighbours: list[_Disk] = []
        self.at: float | None = None  # the mid-plane's height along the axis
        self._blank: Slab | None = None  # its slab with its mid-plane at the centre
        self._slab: tuple[float, Slab] | None = None
        self._reach: dict[tuple[int, float], tuple[float, float] | None] = {}

    @classmethod
    def of(cls, part, joint, centre, axis, height, thickness, gap_max, ties=()):
        frame = np.asarray(part.to_3d, float)[:3, :3]
        return cls(
            part,
            joint,
            np.asarray(centre[joint], float),
            frame,
            thickness,
            0.5 * float(height[joint]),
            gap_max,
            ties,
        )

    def ties_at(self, at: float) -> tuple[np.ndarray, np.ndarray]:
        """The ties' segments with the disk at ``at``: (starts, ends), (m, 3) mm."""
        start = (
            self.origin + at * self.frame[:, 2] + self.tie_holes @ self.frame[:, :2].T
        )
        return start, self.tie_ends

    def slab_at(self, at: float) -> Slab:
        """The disk's slab with its mid-plane at ``at``."""
        if self._blank is None:
            self._blank = Slab.of(self.part, self.t)
        shift = at * self.frame[:, 2]
        planes = self._blank.planes.copy()
        planes[:, 3] += planes[:, :3] @ shift
        return Slab(self._blank.corners + shift, planes)

    def ties_free(self, at: float, disks: bool = True) -> bool:
        """Whether the ties are free with the disk at ``at``.

        Its ties pass clear of the other joints' beams and (with ``disks``) of the
        placed disks, and the placed disks' ties clear of it.
        """
        if len(self.tie_ends):
            start, end = self.ties_at(at)
            if any(_crosses(slab, start, end) for slab in self.fixed_slabs):
                return False
        if not disks:
            return True
        mine = self.slab_at(at)
        return not any(
            e.at is not None and self.ties_meet(at, mine, e) for e in self.neighbours
        )

    def ties_meet(self, at: float, mine: Slab, other: _Disk) -> bool:
        """Whether the ties meet ``other``, where it is now, with the disk at ``at``.

        ``other`` across this disk's ties, or this disk (its slab there ``mine``)
        across ``other``'s.
        """
        if len(self.tie_ends) and _crosses(other.slab(), *self.ties_at(at)):
            return True
        return bool(len(other.tie_ends)) and _crosses(mine, *other.ties_at(other.at))

    def gap(self, at: float) -> float:
        """How far the disk at ``at`` keeps off its ends' plane, mm."""
        return abs(at) - self.half - 0.5 * self.t

    def around(self) -> list[tuple[float, float, str]]:
        """Where along the axis the parts round the disk lie within its radius.

        (from, to, id) of the other joints' beams and of the disks placed so far.
        """
        return self.fixed + [
            (*r, e.part.id)
            for e in self.neighbours
            if e.at is not None and (r := self.reach_of(e)) is not None
        ]

    def clashes(self, other: _Disk) -> bool:
        """Whether ``other``, where it is now, is in this disk's way.

        Nearer this disk than allowed, across its ties, or this disk across its ties.
        """
        r = self.reach_of(other)
        grow = 0.5 * self.t + DISK_CLEAR
        if r is not None and r[0] - grow < self.at < r[1] + grow:
            return True
        return self.ties_meet(self.at, self.slab(), other)

    def best(self, around, only: int | None = None, disks: bool = True) -> float | None:
        """The nearest place clear of ``around`` whose ties are free, or None.

        On either side (the v^- side first on a tie), or on side ``only``; None where
        each is more than ``gap_max`` off the ends. The ties are checked against the
        placed disks too with ``disks`` (see :meth:`ties_free`).
        """
        grow = 0.5 * self.t + DISK_CLEAR
        last = self.half + 0.5 * self.t + self.gap_max + _EPS
        best = None
        for side in (-1, 1) if only is None else (only,):
            spans = sorted(
                (a - grow, b + grow) if side > 0 else (-b - grow, -a + grow)
                for a, b, _ in around
            )
            # where the room clear of ``around`` begins: the start, and past each span
            pos, starts = self.start[side], []
            for a, b in spans:
                if a < pos < b:
                    pos = b
                elif a >= pos:
                    starts.append(pos)
                    pos = max(pos, b)
            starts.append(pos)
            for pos in sorted(set(starts)):
                at = side * pos
                if pos > last:
                    break
                if self.ties_free(at, disks):
                    if best is None or self.gap(at) < self.gap(best) - _EPS:
                        best = at
                    break
        return best

    def blocking(self, around) -> tuple[str, ...]:
        """The parts in the way on either side within ``gap_max``.

        Those across its ties too, and its own beams on a side where they alone
        reach past that.
        """
        grow = 0.5 * self.t + DISK_CLEAR
        last = self.half + 0.5 * self.t + self.gap_max  # the farthest mid-plane
        out = []
        for a, b, who in around:
            for side in (-1, 1):
                lo, hi = (a, b) if side > 0 else (-b, -a)
                if lo - grow < last and hi + grow > self.start[side]:
                    out.append(who)
                    break
        if len(self.tie_ends):  # across its ties, wherever it would go
            for side in (-1, 1):
                at = side * min(self.start[side], last)
                start, end = self.ties_at(at)
                out += [
                    who
                    for (_, _, who), slab in zip(
                        self.fixed, self.fixed_slabs, strict=True
                    )
                    if _crosses(slab, start, end)
                ]
                mine = self.slab_at(at)
                out += [
                    e.part.id
                    for e in self.neighbours
                    if e.at is not None and self.ties_meet(at, mine, e)
                ]
        for side in (-1, 1):  # its own beams, where they alone reach past the limit
            if self.start[side] > last + _EPS:
                out += [
                    who
                    for a, b, who in self.own
                    if (b if side > 0 else -a) + 0.5 * self.t > last + _EPS
                ]
        return tuple(dict.fromkeys(out))

    def to_3d(self) -> np.ndarray:
        m = np.asarray(self.part.to_3d, float).copy()
        m[:3, 3] = self.origin + self.at * self.frame[:, 2]
        return m

    def slab(self) -> Slab:
        """The disk's slab where it is now."""
        if self._slab is None or self._slab[0] != self.at:
            self._slab = (self.at, self.slab_at(self.at))
        return self._slab[1]

    def reach_of(self, other: _Disk) -> tuple[float, float] | None:
        """Where along this disk's axis ``other``, where it is now, lies inside it."""
        key = (id(other), other.at)
        if key not in self._reach:
            self._reach[key] = (
                None
                if np.linalg.norm(other.slab().ball[0] - self.origin)
                > self.sweep + other.slab().ball[1]
                else axial_reach(other.slab(), self.origin, self.frame, self.rim)
            )
        return self._reach[key]

    def placed(self) -> Part:
        from dataclasses import replace

        return replace(self.part, to_3d=self.to_3d())


TIE_CLEAR = 0.5
"""How far a cable tie's path (a segment, from a disk hole to a beam's tie hole) keeps
from any other part's slab, mm: about half a tie's thickness and some play."""


def _crosses(slab: Slab, start: np.ndarray, end: np.ndarray) -> bool:
    """Whether a segment ``start`` -> ``end`` ((m, 3) each) passes near ``slab``.

    Within :data:`TIE_CLEAR` of it: inside the slab with its faces moved out by that.
    """
    mid, radius = slab.ball
    lo, hi = np.minimum(start, end).min(axis=0), np.maximum(start, end).max(axis=0)
    if (
        np.linalg.norm(0.5 * (lo + hi) - mid)
        > radius + 0.5 * np.linalg.norm(hi - lo) + TIE_CLEAR
    ):
        return False  # the segments' box is out of the slab's reach
    a, b = slab.planes[:, :3], slab.planes[:, 3] + TIE_CLEAR
    room = b[None, :] - start @ a.T  # (m, planes): s * rate <= room
    rate = (end - start) @ a.T
    with np.errstate(all="ignore"):
        bound = room / rate
    high = np.where(rate > _EPS, bound, np.inf).min(axis=1, initial=1.0)
    low = np.where(rate < -_EPS, bound, -np.inf).max(axis=1, initial=0.0)
    level = np.where(np.abs(rate) <= _EPS, room >= 0, True).all(axis=1)
    return bool((level & (low < high - 1e-9)).any())
