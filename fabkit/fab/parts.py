"""Flat parts from the joint structure (paper §6.2, §7): beams and support disks.

Each trimmed beam becomes a flat outline in its own plane: x along the beam from its
lower-numbered joint to the other, y across it towards the v^+ side (outwards), z = x
cross y; the part's z = 0 plane is the beam's mid-plane, its slab spans z in [-t/2,
t/2]. A cable-tie hole sits near each end, on the line through the mid-points of the
two trimmed ends, ``tie_hole_from_end`` in from the end (a beam too short for that
gets them nearer its ends, a hole and 1.5 mm apart; a stub too short for two in a
row gets both at its middle, one above the other). The label "J3 B12 J7" reads
the joint at the left end, the beam, the joint at the right end, engraved on the +z
face, sized down from the profile's cap height until it fits clear of edges and holes.

A support disk (Fig. 9, right) lies in the plane normal to its joint's axis, beyond
the v^- or the v^+ ends of its beams, where :func:`fabkit.fab.disks.place_disks` finds
it room clear of its own beams, the other joints' beams and the other disks (or leaves
it out); for each beam it has two holes, one to either side of the beam, in line
(seen along the axis) with the beam's tie hole, so one cable tie goes down through
the disk, through the beam and back up; a hole that would lie under a beam (seen
along the axis) moves to the nearest point clear of every slab, no farther from the
disk's centre where one is. Its id is ``D<n>`` for joint J<n>. Its outline
(:attr:`fabkit.fab.material.Material.disk_shape`): the convex hull of its holes, the
profile's ``disk_margin_mm`` round each, and of the joint's cylinder, or (``round``)
the paper's circle round the joint's axis.

Where a beam's two normal edges point to opposite sides of it (a "twisted" beam, where
the surface folds by more than 90 degrees between two joints or the beams stage turned
a normal edge over on a very short polygon-mesh edge; see the beams report), its flat
outline then joins v_i^+ to v_j^- and v_i^- to v_j^+, which is a simple quad in the
same plane, and the part records ``twisted``.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from fabkit.errors import DesignError
from fabkit.fab.disks import DiskLeftOut, place_disks
from fabkit.fab.labels import label_room, place_in, turn_matrix
from fabkit.fab.material import HOLE_WOOD_MM, Material, engrave_width
from fabkit.fab.part import Hole, Part, signed_area
from fabkit.geometry.assembly import AssemblyOrder
from fabkit.geometry.joints import Structure

__all__ = ["BeamInfo", "make_parts", "narrowest_width", "part_checks"]

DISK_SEGMENTS = 64


@dataclass(frozen=True)
class BeamInfo:
    """What a beam part stands for: its beam index, its joints (left, right), twist."""

    edge: int
    left: int
    right: int
    twisted: bool
    hole_from_end: tuple[float, float] = (0.0, 0.0)
    """How far each tie hole's centre lies from the mid-point of its trimmed end, mm
    (left, right): the profile's ``tie_hole_from_end_mm`` where the beam has room."""
    hole_layout: str = "along"
    """"along": the holes on the line through the mid-points of the trimmed ends;
    "across": a stub's holes, one above the other at its middle."""
    length: float = 0.0
    """Between the mid-points of the trimmed ends, mm."""


def make_parts(
    s: Structure,
    order: AssemblyOrder,
    material: Material,
    *,
    disks: bool = True,
    workers: int = 1,
) -> tuple[list[Part], dict[str, BeamInfo], list[DiskLeftOut]]:
    """Every beam (in assembly order) and, optionally, every joint's support disk.

    Returns the parts (beams, then disks, each in assembly order), what each beam
    part stands for, and the disks left out for want of room (see
    :func:`fabkit.fab.disks.place_disks`).

    A part with no room for even its id at the profile's smallest cap height is made
    without a label (``label`` empty, no engraving); the parts stage warns of it.

    The beams, and then the disks, are made (their labels found) in ``workers``
    processes; the parts are the same for any number.

    Raises
    ------
    DesignError
        When a beam has no room for its two tie holes or its trimmed ends cross. The
        message names the part.
    """
    jid, bid = order.joint_id, order.beam_id
    parts: list[Part] = []
    info: dict[str, BeamInfo] = {}
    holes_3d: dict[int, list[tuple[int, np.ndarray]]] = {
        v: [] for v in range(len(s.centre))
    }
    edges = [int(e) for e in order.beam_order]
    made = _made_in(_beam_parts, edges, workers, s, jid, bid, material)
    for e, (part, beam, holes) in zip(edges, made, strict=True):
        parts.append(part)
        info[part.id] = beam
        holes_3d[beam.left].append((e, holes[0]))
        holes_3d[beam.right].append((e, holes[1]))
    left_out: list[DiskLeftOut] = []
    if disks:
        joints = [(n + 1, int(v)) for n, v in enumerate(order.joint_order)]
        made = _made_in(_disk_parts, joints, workers, s, holes_3d, material)
        # (disk, its joint, its ties)
        blanks = [(d, v, ties) for (_, v), (d, ties) in zip(joints, made, strict=True)]
        beams = [(p, (info[p.id].left, info[p.id].right)) for p in parts]
        placed, left_out = place_disks(
            blanks, beams, s.centre, s.axis, s.height, s.thickness
        )
        parts.extend(placed)
    return parts, info, left_out


CHUNKS_PER_WORKER = 4
"""Chunks of parts per process: a few even out parts that take longer than others."""
PARALLEL_FROM = 128
"""Fewer beams (or disks) than this are made in this process: starting the others
costs about as much CPU as they save (a 40-cell design's 114 beams and 76 disks
took 1.4-2 s more CPU in two processes, for 0-1 s less time)."""


def _made_in(work, items: list, workers: int, *shared) -> list:
    """``work`` over ``items`` in chunks, in ``workers`` processes: the results in order.

    ``work(k, chunk, *shared)`` makes the list of a chunk's results. Fewer than
    :data:`PARALLEL_FROM` items are worked on here.
    """
    from fabkit.errors import each_in_processes

    if len(items) < PARALLEL_FROM:
        workers = 1
    n = max(1, min(len(items), CHUNKS_PER_WORKER * workers)) if workers > 1 else 1
    chunks = [c.tolist() for c in np.array_split(np.arange(len(items)), n)]
    tasks = [(k, [items[i] for i in c], *shared) for k, c in enumerate(chunks)]
    out: list = []
    for _, made in each_in_processes(
        work,
        tasks,
        min(workers, len(tasks)),
        lambda _: (
            "a process making the parts was stopped by the system (out of memory?); "
            "run fabkit parts with --jobs 1"
        ),
        ordered=True,
    ):
        out.extend(made)
    return out


def _beam_parts(_k: int, edges: list[int], s: Structure, jid, bid, m: Material):
    """:func:`_beam_part` of each of ``edges``, in order."""
    return [_beam_part(s, e, jid, bid[e], m) for e in edges]


def _disk_parts(_k: int, joints: list, s: Structure, holes_3d, m: Material):
    """:func:`_disk_part` of each ``(number, joint)``, in order."""
    return [_disk_part(s, v, n, holes_3d[v], m) for n, v in joints]


def _beam_part(s: Structure, e: int, jid: dict, name: str, m: Material):
    i, j = (int(k) for k in s.edges[e])
    corners = s.trimmed[e]  # v_ij^-, v_ij^+, v_ji^+, v_ji^-
    if int(jid[j][1:]) < int(jid[i][1:]):  # x runs from the lower joint id
        i, j = j, i
        corners = corners[[3, 2, 1, 0]]
    origin = s.centre[i]
    x = s.centre[j] - s.centre[i]
    x /= np.linalg.norm(x)
    d_i = corners[1] - corners[0]
    y = d_i - (d_i @ x) * x
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    to_3d = np.eye(4)
    to_3d[:3, 0], to_3d[:3, 1], to_3d[:3, 2], to_3d[:3, 3] = x, y, z, origin
    flat = (corners - origin) @ np.stack([x, y], axis=1)  # (4, 2)
    lo_i, hi_i, hi_j, lo_j = flat
    # + joined to + (and - to -), else, on a twisted beam, + to -
    twisted = bool((hi_j - lo_j) @ (hi_i - lo_i) < 0)
    tries = [[lo_i, lo_j, hi_j, hi_i], [lo_i, hi_j, lo_j, hi_i]]
    if twisted:
        tries.reverse()
    for k, corners_2d in enumerate(tries):
        outline = np.array(corners_2d)
        if signed_area(outline) < 0:
            outline = outline[::-1]
        if _is_simple(outline):
            twisted = twisted != (k == 1)
            break
    else:
        raise DesignError(
            f"{name} ({jid[i]}-{jid[j]}): its two trimmed ends cross (the joint "
            "cylinders at its ends overlap within the beam), so it cannot be cut; use a "
            "larger --min-length in fabkit beams or fewer --sites"
        )
    mid_i, mid_j = 0.5 * (lo_i + hi_i), 0.5 * (lo_j + hi_j)
    length = np.linalg.norm(mid_j - mid_i)
    candidates = _tie_holes(outline, mid_i, mid_j, m)
    if not candidates:
        across = _widest_circle(outline)
        hole = f"{m.tie_hole_diameter:g} mm tie hole"
        wood = f"{HOLE_WOOD_MM:g} mm of wood round it"
        ends_2d = (hi_i - lo_i, hi_j - lo_j)
        sliver = ""
        if across < 0.5 * min(abs(float(d[1])) for d in ends_2d):
            lean = [
                np.degrees(np.arccos(min(abs(d[0]) / np.linalg.norm(d), 1.0)))
                for d in ends_2d
            ]
            sliver = (
                f" (a sliver: its trimmed ends lie at {lean[0]:.0f} and "
                f"{lean[1]:.0f} degrees to the beam)"
            )
        # two holes in a row: each with its wood, a hole and 1.5 mm apart
        in_a_row = 2 * (m.tie_hole_diameter + HOLE_WOOD_MM) + 1.5
        if across < m.tie_hole_diameter + 2 * HOLE_WOOD_MM:
            what = (
                f"is at most {across:.1f} mm across{sliver}, too narrow for a {hole} "
                f"with {wood}"
            )
        elif length >= in_a_row:  # long enough: too narrow for a second hole
            what = (
                f"is {length:.1f} mm long between its joint cylinders but at most "
                f"{across:.1f} mm across{sliver}: room for one {hole} with {wood}, "
                "not for two"
            )
        else:
            what = (
                f"is {length:.1f} mm long between its joint cylinders: no room for "
                f"two {m.tie_hole_diameter:g} mm tie holes"
            )
        raise DesignError(
            f"{name} ({jid[i]}-{jid[j]}) {what}; use a larger --min-length in fabkit "
            "beams, fewer --sites, or a smaller tie_hole_diameter_mm in the material "
            f"profile ({m.path})"
        )
    text = f"{jid[i]} {name} {jid[j]}"
    # the first hole layout that leaves room for the full label, else the first one
    # that takes any label: the joint ids are worth more than holes where asked; where
    # none takes even the id, the first layout, unlabelled (unlabelled_line says so)
    hole_layout, ends = candidates[0]
    strokes, label, cap = (), "", 0.0
    for alone, (layout, at) in itertools.product((False, True), candidates):
        holes = tuple(Hole(float(p[0]), float(p[1]), m.tie_hole_diameter) for p in at)
        labelled = _label(text, name, outline, holes, m, alone=alone)
        if labelled is not None:
            (strokes, label, cap), hole_layout, ends = labelled, layout, at
            break
    holes = tuple(Hole(float(p[0]), float(p[1]), m.tie_hole_diameter) for p in ends)
    part = Part(
        id=name,
        kind="beam",
        outline=outline,
        holes=holes,
        engraving=tuple(strokes),
        to_3d=to_3d,
        label=label,
        label_cap_height=cap,
    )
    hole_3d = tuple(origin + p[0] * x + p[1] * y for p in ends)
    insets = tuple(
        float(np.linalg.norm(np.asarray(p) - mid))
        for p, mid in zip(ends, (mid_i, mid_j), strict=True)
    )
    beam = BeamInfo(
        edge=e,
        left=i,
        right=j,
        twisted=twisted,
        hole_from_end=insets,
        hole_layout=hole_layout,
        length=float(length),
    )
    return part, beam, hole_3d


def _tie_holes(outline, mid_i, mid_j, m: Material) -> list[tuple[str, tuple]]:
    """Where the two tie holes may go, best first, each with ``HOLE_WOOD_MM`` of wood.

    Each is ``(layout, (hole i, hole j))``, layout "along" or "across" the beam.

    Along the line through the mid-points of the trimmed ends, ``tie_hole_from_end``
    in from each end, or nearer the ends where the beam is too short for that with
    the holes a hole and 1.5 mm apart; each moved to the nearest point where it has
    its wood all round (a slanted end). Then, for a stub too short for two holes in a
    row, the two ends of the longest extent of the part (one above the other, leaving
    its middle for the label). Empty when neither has room.
    """
    from shapely.geometry import LineString, Point, Polygon
    from shapely.ops import nearest_points

    r = 0.5 * m.tie_hole_diameter
    apart = 2 * r + 1.5
    safe = Polygon(outline).buffer(-(r + HOLE_WOOD_MM))
    if safe.is_empty or safe.area <= 0:
        return []
    length = float(np.linalg.norm(mid_j - mid_i))
    u = (mid_j - mid_i) / max(length, 1e-300)

    def inside(point):
        return np.array(nearest_points(safe, Point(point))[0].coords[0])

    found = []
    for inset in dict.fromkeys(
        (min(m.tie_hole_from_end, 0.5 * length), 0.5 * (length - apart))
    ):
        if inset <= 0.0:
            continue
        ends = (inside(mid_i + inset * u), inside(mid_j - inset * u))
        if np.linalg.norm(ends[1] - ends[0]) >= apart - 1e-9:
            found.append(("along", ends))
            if inset >= m.tie_hole_from_end - 1e-9:
                return found  # where asked: nothing better to try
            break
    # a stub: along the longest extent of where holes may go
    box = np.array(safe.minimum_rotated_rectangle.exterior.coords)[:3]
    sides = np.diff(box, axis=0)
    k = int(np.argmax(np.linalg.norm(sides, axis=1)))
    axis = sides[k] / np.linalg.norm(sides[k])
    centre = np.array(safe.centroid.coords[0])
    reach = float(np.linalg.norm(sides[k]))
    chord = safe.intersection(
        LineString([centre - reach * axis, centre + reach * axis])
    )
    if chord.is_empty or chord.geom_type != "LineString" or chord.length < apart:
        return found
    # as far apart as they may go, to leave the middle for the label
    first, second = (np.array(pt) for pt in (chord.coords[0], chord.coords[-1]))
    # the hole nearer to end i serves joint i
    if np.linalg.norm(first - mid_i) > np.linalg.norm(second - mid_i):
        first, second = second, first
    return [*found, ("across", (first, second))]


def _widest_circle(outline: np.ndarray) -> float:
    """Diameter (mm) of about the largest circle inside the outline (0.05 mm)."""
    from shapely.geometry import Polygon
    from shapely.ops import polylabel

    poly = Polygon(outline)
    if not poly.is_valid or poly.area <= 0:
        return 0.0
    with np.errstate(all="ignore"):  # GEOS's search sets spurious flags on slivers
        centre = polylabel(poly, tolerance=0.05)
    return 2.0 * float(poly.exterior.distance(centre))


def _long_axis(outline: np.ndarray) -> float:
    """Angle (degrees) of the long side of the part's smallest enclosing rectangle."""
    from shapely.geometry import Polygon

    box = np.array(Polygon(outline).minimum_rotated_rectangle.exterior.coords)[:3]
    sides = np.diff(box, axis=0)
    long = sides[np.argmax(np.linalg.norm(sides, axis=1))]
    return float(np.degrees(np.arctan2(long[1], long[0])))


LABEL_NICK_MM = 0.1
"""How far a label's groove may cross a part's edge or a hole where the full
clearance leaves no room (a 3.175 mm bit with 1.5 mm clearance: 0.09 mm)."""


def _label(text, name, outline, holes, m: Material, *, alone=True):
    """The label's strokes, its text and its cap height (mm), or None where none fits.

    The full text in one line, or on two lines (the beam id, and the joint ids left
    and right), each along x and along the part's longest extent: the layout whose
    smallest letters are largest wins, the earlier one on a tie (an id is read by its
    smallest letters, and three widths of an end mill's groove is about the least
    that stays legible). Only where none fits, the id alone, along and across. The
    groove is as wide as the engraving tool, so each is tried first with the
    clearance kept by the groove's edge (the centre line alone let a 3.175 mm bit
    nick 16 of 153 beam edges by up to 0.09 mm), then letting the groove cross by at
    most :data:`LABEL_NICK_MM`: the joint ids are worth more to the person who puts
    the beams together than a nick of a tenth of a millimetre.
    """
    keep = [(h.x, h.y, 0.5 * h.diameter) for h in holes]
    slant = (_long_axis(outline) + 90.0) % 180.0 - 90.0  # keeps left on the left
    along = tuple(dict.fromkeys((0.0, slant)))
    words = text.split()
    # the groove's edge keeps the clearance; failing that, it may nick the part's
    # edge by LABEL_NICK_MM at most (the centre line alone let a 20 mm tool's groove
    # run 8.5 mm past the part, into the gap to the next one)
    width = engrave_width(m)
    widths = tuple(
        dict.fromkeys(
            (width, max(0.0, width - 2.0 * (m.label_clearance + LABEL_NICK_MM)))
        )
    )

    place = functools.partial(_place, m=m)
    full = [(a, functools.partial(place, text)) for a in along]
    if len(words) == 3:
        full += [(a, functools.partial(_apart, words, place)) for a in along]
    name_only = [(a, functools.partial(place, name)) for a in (*along, 90.0)]

    @functools.cache
    def room(width, angle):  # the part's room for the label: one region per width
        if angle != 0.0:
            level = room(width, 0.0)
            return None if level is None else level.turned(angle)
        return label_room(outline, keep, m.label_clearance, line_width=width)

    for tries, label in ((full, text), (name_only, name))[: 2 if alone else 1]:
        for width in widths:
            best = None
            for angle, make in tries:
                turned = room(width, angle)
                if turned is None:
                    break  # no room at all, whichever way the text runs
                placed = make(turned, 0.0 if best is None else best[1])
                if placed is not None:
                    turn = turn_matrix(angle)
                    best = [st @ turn.T for st in placed[0]], placed[1]
                    if best[1] >= m.label_cap_height - 1e-9:
                        break  # as large as asked: no layout does better
            if best is not None:
                return best[0], label, best[1]
    return None


def narrowest_width(outline: np.ndarray) -> float:
    """The least width of a polygon over all directions (of its convex hull), mm."""
    try:
        hull = outline[ConvexHull(outline).vertices]
    except Exception:  # degenerate (flat) outlines: no width at all
        return 0.0
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.column_stack([-edges[:, 1], edges[:, 0]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    return float(np.ptp(hull @ normals.T, axis=0).min())


def _place(text, room, above, *, m: Material):
    """Strokes of ``text`` inside the part's ``room`` (a :class:`LabelRoom`), or None.

    With them, their cap height (mm, larger than ``above``).
    """
    return place_in(room, text, m.label_cap_height, m.label_min_cap_height, above=above)


def _apart(words, place, room, above):
    """The beam id on one line, the two joint ids (left, right) on another.

    Whichever line goes first may take the room the other needed, so the other order
    is tried too where the line placed second came out smaller; the cap height is the
    smaller line's. (Where the first line is the smaller one, it cannot grow by going
    second, among more ink.)
    """
    from shapely.geometry import LineString

    left_id, name, right_id = words
    ends_text = f"{left_id}  {right_id}"
    best = None
    for first, second in ((name, ends_text), (ends_text, name)):
        floor = above if best is None else max(above, best[1])
        one = place(first, room, floor)
        if one is None:
            return best  # alone it is no larger: second, it would be no larger either
        ink = [LineString(st) for st in one[0] if len(st) > 1]
        two = place(second, room.without(ink), floor)
        if two is None:
            continue
        strokes = [*one[0], *two[0]] if first == name else [*two[0], *one[0]]
        best = (strokes, min(one[1], two[1]))
        if two[1] >= one[1]:
            return best
    return best


def _disk_part(s: Structure, v: int, number: int, beam_holes, m: Material):
    """The support disk of joint v (its mid-plane through the joint's centre), its ties.

    The ties: (a beam's tie hole in model space, the disk's hole a tie from it goes
    to), two for each beam. Its holes and outline, seen along the axis, are fixed
    here; where along the axis it goes (beyond the v^- or the v^+ ends, clear of every
    part round it and of its ties' paths) is :func:`fabkit.fab.disks.place_disks`'s
    to find, for all the disks at once.
    """
    n = s.axis[v]
    # the disk's mid-plane, half its thickness below the v^- ends (for the holes'
    # places, seen along the axis, where along it does not matter)
    origin = s.centre[v] - 0.5 * (s.height[v] + s.thickness) * n
    first_edge = beam_holes[0][0] if beam_holes else None
    if first_edge is not None:
        end = 0 if s.edges[first_edge, 0] == v else 1
        x = s.direction[first_edge, end]
    else:
        x = np.cross(n, [1.0, 0, 0]) if abs(n[0]) < 0.9 else np.cross(n, [0, 1.0, 0])
    x = x - (x @ n) * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    to_3d = np.eye(4)
    to_3d[:3, 0], to_3d[:3, 1], to_3d[:3, 2], to_3d[:3, 3] = x, y, n, origin
    r_hole = 0.5 * m.tie_hole_diameter
    side = 0.5 * s.thickness + r_hole + DISK_HOLE_CLEAR  # clear of the beam's face
    frame = np.stack([x, y], axis=1)  # model mm -> the disk's plane
    spots: list[list[np.ndarray]] = []  # [centre, the beams' outward direction]
    ties: list[tuple[np.ndarray, int]] = []  # (a beam's tie hole, the disk hole)
    # per hole: the side (+1 left, -1 right of its beam, seen along the axis) of each
    # beam it serves; a tie goes down one side of its beam and up the other
    sides: list[list[tuple[np.ndarray, np.ndarray, float]]] = []
    for e, p in beam_holes:
        q = (p - origin) @ frame
        u = _unit(s.direction[e, 0 if s.edges[e, 0] == v else 1] @ frame)
        w = np.array([-u[1], u[0]])
        for c, sign in ((q + side * w, 1.0), (q - side * w, -1.0)):
            near = [
                k
                for k, (o, _) in enumerate(spots)
                if np.linalg.norm(o - c) < 2 * r_hole + DISK_HOLE_CLEAR
            ]
            if near:  # two beams' ties share one hole where they would crowd
                o, d = spots[near[0]]
                spots[near[0]] = [0.5 * (o + c), _unit(d + u)]
                ties.append((p, near[0]))
                sides[near[0]].append((q, u, sign))
            else:
                ties.append((p, len(spots)))
                spots.append([c, u])
                sides.append([(q, u, sign)])
    # every hole clear of every beam's slab (seen along the axis, a beam's slab is a
    # strip as wide as the material): a shared hole between two beams at a small angle,
    # or one beside a third beam, moves to the nearest point with room (_clear_of)
    footprints = [_footprint(s, e, origin, frame) for e, _ in beam_holes]
    centres = [c for c, _ in spots]
    for k, (c, d) in enumerate(spots):
        others = np.array([o for i, o in enumerate(centres) if i != k]).reshape(-1, 2)
        centres[k] = _clear_of(c, d, footprints, others, r_hole, sides[k])
    to_3d[:3, 3] = s.centre[v]  # place_disks moves it along the axis to its place
    outline = _disk_outline(centres, float(s.radius[v]), r_hole + m.disk_margin, m)
    holes = tuple(Hole(float(c[0]), float(c[1]), m.tie_hole_diameter) for c in centres)
    name = f"D{number}"
    strokes, label, cap = _label(f"J{number}", name, outline, holes, m) or ((), "", 0.0)
    part = Part(
        id=name,
        kind="disk",
        outline=outline,
        holes=holes,
        engraving=tuple(strokes),
        to_3d=to_3d,
        label=label,
        label_cap_height=cap,
    )
    return part, [(p, holes[k]) for p, k in ties]


def _disk_outline(centres, core: float, around: float, m: Material) -> np.ndarray:
    """A support disk's outline (counter-clockwise, about the joint's axis at 0, 0).

    ``round`` (:attr:`Material.disk_shape`): the circle through the point ``around``
    beyond the farthest hole centre. ``hull``: the convex hull of a circle of radius
    ``around`` about every hole centre and of the joint's cylinder (radius ``core``,
    at least ``around`` and at most the round disk's): as much disk round each hole,
    and under the beams' ends, as the round one has, without the wood between the
    beams that the round one reaches out with, which is where the neighbouring
    joints' beams and disks pass (on the bundled model it leaves 11 joints without a
    disk where the round one left 17, and nests on 6 sheets instead of 7).
    """
    a = 2 * np.pi * np.arange(DISK_SEGMENTS) / DISK_SEGMENTS
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    reach = max((float(np.linalg.norm(c)) for c in centres), default=core)
    if m.disk_shape == "round" or not centres:
        return (reach + around) * ring
    # the cylinder, but never past the round disk (holes lie outside it, as a rule)
    middle = min(max(core, around), reach + around)
    points = np.vstack([c + around * ring for c in centres] + [middle * ring])
    return points[ConvexHull(points).vertices]  # counter-clockwise in 2D


DISK_HOLE_CLEAR = 1.0
"""A support disk's tie holes keep this much of the disk between them and any beam's
slab (seen along the joint axis), and between one another, mm."""

DISK_HOLE_SLIDE = 60.0
"""How far a disk hole under a beam may slide outwards to come clear, mm."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-300)


def _footprint(s: Structure, e: int, origin, frame):
    """Beam ``e``'s slab seen along the disk's axis, in its frame (``frame``: 3 x 2)."""
    from shapely.geometry import MultiPoint

    corners = (s.trimmed[e] - origin) @ frame
    return MultiPoint(corners).convex_hull.buffer(0.5 * s.thickness)


def _clear_of(c, direction, footprints, others, r_hole: float, sides=()) -> np.ndarray:
    """Where a disk hole of radius ``r_hole`` near ``c`` has room, growing no disk.

    Room: :data:`DISK_HOLE_CLEAR` from every footprint and from the ``others`` holes.
    Tried: ``c``; points along ``direction`` (outwards, where the beams part) and on
    rings round ``c``, 0.25 mm apart up to :data:`DISK_HOLE_SLIDE`; of those with room,
    the one nearest ``c`` among those no farther from the centre than ``c`` is, else
    the one nearest the centre. ``c`` itself when nothing within reach has room.
    """
    import shapely

    def room(points: np.ndarray) -> np.ndarray:
        pts = shapely.points(points)
        gap = np.min([shapely.distance(f, pts) for f in footprints], axis=0)
        apart = np.linalg.norm(points[:, None, :] - others[None, :, :], axis=2)
        keep = np.ones(len(points), bool)
        for q, u, sign in sides:  # on the side of each beam it serves, as designed
            rel = points - q
            keep &= sign * (u[0] * rel[:, 1] - u[1] * rel[:, 0]) > 0
        return (
            keep
            & (gap >= r_hole + DISK_HOLE_CLEAR - 1e-6)
            & (apart >= 2 * r_hole + DISK_HOLE_CLEAR - 1e-6).all(axis=1)
        )

    if room(c[None, :])[0]:  # most holes have room where they are
        return c
    steps = np.arange(0.25, DISK_HOLE_SLIDE + 1e-9, 0.25)
    turn = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
    ring = np.stack([np.cos(turn), np.sin(turn)], axis=1)
    points = np.vstack(
        [c[None, :] + steps[:, None] * direction[None, :]]
        + [c[None, :] + r * ring for r in steps[:40]]  # rings up to 10 mm round c
    )
    ok = room(points)
    if not ok.any():
        return c
    points = points[ok]
    reach = np.linalg.norm(points, axis=1)
    moved = np.linalg.norm(points - c, axis=1)
    inside = reach <= np.linalg.norm(c) + 1e-9
    best = (
        np.flatnonzero(inside)[np.argmin(moved[inside])]
        if inside.any()
        else (int(np.argmin(reach)))
    )
    return points[best]


def _is_simple(p: np.ndarray) -> bool:
    from shapely.geometry import Polygon

    poly = Polygon(p)
    return bool(poly.is_valid and poly.area > 0)


def beam_clashes_of(
    parts: list[Part], info: dict[str, BeamInfo], clearance_mm: float
) -> list[tuple[str, str, float, tuple[float, float, float]]]:
    """Pairs of trimmed beams with no joint in common closer than ``clearance_mm``.

    Each beam part's outline, put back in 3D by its ``to_3d``, is its trimmed
    mid-quad; two beams at one joint meet there by design (the joint checks cover
    them), any other two must stay a material thickness apart or their slabs
    overlap. Returns (beam id, beam id, distance mm, where mm), closest first.
    """
    from fabkit.geometry.clearance import beam_clashes

    beams = [p for p in parts if p.id in info and len(p.outline) == 4]
    if len(beams) < 2:
        return []
    quads = np.stack([p.in_model(p.outline) for p in beams])
    joints = np.array([(info[p.id].left, info[p.id].right) for p in beams])
    return [
        (beams[c.beams[0]].id, beams[c.beams[1]].id, c.distance_mm, c.at_mm)
        for c in beam_clashes(quads, joints, clearance_mm)
    ]


def disk_clashes_of(
    parts: list[Part],
    info: dict[str, BeamInfo],
    disk_joints: dict[str, int],
    thickness: float,
) -> list[tuple[str, str]]:
    """Support disks that another joint's beam, or another disk, reaches into, in 3D.

    ``part_checks`` holds each disk clear of its own joint's beams only; a disk is as
    wide as its outermost tie holes and lies beyond the ends of its joint, where the
    beams of a neighbouring joint (a short beam, a thin part) and their disks may be.
    Returns (disk id, beam or disk id) pairs, each pair once.
    """
    reach: dict[str, tuple[np.ndarray, float]] = {}
    for p in parts:
        pts = p.in_model(p.outline)
        c = pts.mean(axis=0)
        reach[p.id] = (c, float(np.linalg.norm(pts - c, axis=1).max()) + thickness)
    disks = [p for p in parts if p.kind == "disk" and p.id in disk_joints]
    out = []
    found: set[tuple[str, str]] = set()  # a pair of disks is listed once
    for d in disks:
        v = disk_joints[d.id]
        cd, rd = reach[d.id]
        for q in parts:
            if q is d or (
                q.kind == "beam" and v in (info[q.id].left, info[q.id].right)
            ):
                continue
            if q.kind == "disk" and (q.id, d.id) in found:
                continue
            cq, rq = reach[q.id]
            if np.linalg.norm(cq - cd) > rd + rq:
                continue
            if _disk_through_beams(d, [q], thickness):
                out.append((d.id, q.id))
                found.add((d.id, q.id))
    return out


def part_checks(
    parts: list[Part],
    s: Structure,
    info: dict[str, BeamInfo],
    clearance: float,
    disk_joints: dict[str, int] | None = None,
) -> dict[str, list[str]]:
    """The part promises of issue #4, checked with shapely; every list empty if all hold.

    - ``not_simple``: outlines that are not simple polygons of positive area;
    - ``holes_outside``: holes not inside their part (with the label clearance);
    - ``labels_outside``: label strokes outside their part or closer than the clearance
      to its edge or a hole;
    - ``off_design``: beam parts whose corners, put back in 3D, are more than 1e-6 mm
      from the trimmed beam (the 2D-to-3D transform or the outline is wrong);
    - ``unlabelled``: parts with a label but no engraving (a part with no room for
      even its id has no label: :func:`unlabelled_line`);
    - ``disk_holes_blocked`` (with ``disk_joints``, disk id -> joint vertex): support
      disks with a tie hole less than :data:`DISK_HOLE_CLEAR` from a slab of one of
      the joint's beams (each put back in 3D and seen along the disk's axis) or from
      another hole, so that a tie could not pass;
    - ``disks_through_beams`` (with ``disk_joints``): support disks into whose slab a
      slab of one of the joint's beams reaches, in 3D.
    """
    import shapely
    from shapely.geometry import LineString, Point, Polygon

    out: dict[str, list[str]] = {
        "not_simple": [],
        "holes_outside": [],
        "labels_outside": [],
        "off_design": [],
        "unlabelled": [],
        "disk_holes_blocked": [],
        "disks_through_beams": [],
    }
    slack = 1e-6
    beams_at: dict[int, list[Part]] = {}
    for p in parts:
        if p.kind == "beam":
            for v in (info[p.id].left, info[p.id].right):
                beams_at.setdefault(v, []).append(p)
    for p in parts:
        poly = Polygon(p.outline)
        if not (poly.is_valid and poly.exterior.is_simple and poly.area > 0):
            out["not_simple"].append(p.id)
            continue
        inner = poly.buffer(-clearance + slack)
        circles = shapely.buffer(
            [Point(h.x, h.y) for h in p.holes],
            [0.5 * h.diameter for h in p.holes],
            quad_segs=64,
        )
        if not shapely.within(circles, poly.buffer(slack)).all():
            out["holes_outside"].append(p.id)
        if p.label and not p.engraving:
            out["unlabelled"].append(p.id)
        lines = np.array(
            [LineString(st) if len(st) > 1 else Point(st[0]) for st in p.engraving],
            dtype=object,
        )
        shapely.prepare(inner)
        if len(lines) and (
            not shapely.within(lines, inner).all()
            or (shapely.distance(lines[:, None], circles) < clearance - slack).any()
        ):
            out["labels_outside"].append(p.id)
        if p.kind == "beam":
            beam = info[p.id]
            corners = s.trimmed[beam.edge]
            flat = p.in_model(p.outline)
            apart = np.linalg.norm(corners[:, None] - flat[None, :], axis=2)
            # both ways: an outline that lost a corner is as wrong as one with a stray
            gap = max(apart.min(axis=0).max(), apart.min(axis=1).max())
            if gap > 1e-6:
                out["off_design"].append(p.id)
        if (
            p.kind == "disk"
            and disk_joints is not None
            and p.holes
            and _disk_holes_blocked(p, beams_at.get(disk_joints[p.id], []), s.thickness)
        ):
            out["disk_holes_blocked"].append(p.id)
        if (
            p.kind == "disk"
            and disk_joints is not None
            and _disk_through_beams(p, beams_at.get(disk_joints[p.id], []), s.thickness)
        ):
            out["disks_through_beams"].append(p.id)
    return out


def _disk_through_beams(disk: Part, beams: list[Part], thickness: float) -> bool:
    """Whether one of ``beams``, a slab put back in 3D, reaches into ``disk``'s slab.

    A beam's slab is a prism over its outline; its part between the disk's two faces
    (0.01 mm in from each) is convex, the hull of the prism's corners between them
    and of its edges' crossings with them. Seen along the disk's axis, that must not
    overlap the disk's outline (0.01 mm in from it).
    """
    import shapely
    from shapely.geometry import MultiPoint, Polygon

    n, origin = disk.to_3d[:3, 2], disk.to_3d[:3, 3]
    frame = disk.to_3d[:3, :2]
    lo, hi = -0.5 * thickness + 0.01, 0.5 * thickness - 0.01
    inside = Polygon(disk.outline).buffer(-0.01)
    for b in beams:
        flat = b.in_model(b.outline)
        side = b.to_3d[:3, 2] * 0.5 * thickness
        corners = np.vstack([flat - side, flat + side])
        k = len(flat)
        ring = np.arange(k)
        pairs = np.concatenate(
            [
                np.c_[ring, (ring + 1) % k],  # one face's edges
                np.c_[ring, (ring + 1) % k] + k,  # the other's
                np.c_[ring, ring + k],  # across the thickness
            ]
        )
        z = (corners - origin) @ n
        points = [corners[(z >= lo) & (z <= hi)]]
        a, c = corners[pairs[:, 0]], corners[pairs[:, 1]]
        za, zc = z[pairs[:, 0]], z[pairs[:, 1]]
        for level in (lo, hi):
            cross = (za - level) * (zc - level) < 0
            t = (level - za[cross]) / (zc[cross] - za[cross])
            points.append(a[cross] + t[:, None] * (c[cross] - a[cross]))
        found = np.vstack(points)
        if len(found) < 3:
            continue
        hull = MultiPoint((found - origin) @ frame).convex_hull
        if shapely.area(shapely.intersection(hull, inside)) > 1e-6:
            return True
    return False


def _disk_holes_blocked(disk: Part, beams: list[Part], thickness: float) -> bool:
    """A tie hole of ``disk`` crowds one of ``beams``' slabs or another hole."""
    import shapely
    from shapely.geometry import MultiPoint

    frame = disk.to_3d[:3, :2]
    origin = disk.to_3d[:3, 3]
    centres = np.array([[h.x, h.y] for h in disk.holes])
    r = 0.5 * max(h.diameter for h in disk.holes)
    pts = shapely.points(centres)
    for b in beams:
        mid = b.in_model(b.outline)
        z = b.to_3d[:3, 2] * 0.5 * thickness
        slab = np.vstack([mid + z, mid - z])
        hull = MultiPoint((slab - origin) @ frame).convex_hull
        if (shapely.distance(hull, pts) < r + DISK_HOLE_CLEAR - 1e-3).any():
            return True
    apart = np.linalg.norm(centres[:, None] - centres[None, :], axis=2)
    np.fill_diagonal(apart, np.inf)
    return bool((apart < 2 * r + DISK_HOLE_CLEAR - 1e-3).any())
