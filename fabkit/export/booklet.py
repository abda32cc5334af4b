"""The assembly booklet: a PDF that walks a workshop through the build (paper §6.3).

The paper suggests printing the assembly order; a person holding a pile of cut parts
needs more than a list. Following the usual rules for step-by-step instructions (one
step per diagram, what is built so far, the new part highlighted, the ids that are
engraved on the parts), the booklet holds, in this order:

1. a **cover**: a drawing of the finished structure, the model's name and size, and
   the bill of materials (sheets, beams, joints, support disks, cable ties, cut and
   engraving length);
2. the **parts table**: every part's id and engraved text, the joints it connects, its
   length and height, its sheet and the step that uses it;
3. the **sheet maps**, one page per sheet, every part drawn where it was cut with its
   id, so that parts can be found and sorted after cutting;
4. the **steps** in assembly order, :data:`GRID` per page: a line drawing from one
   fixed viewpoint with the beams already placed in grey and the support disks put
   on in blue, the new beam (and any disk its step starts) highlighted in its place
   among them (its outline dashed over the nearer ones that hide it),
   later beams as faint outlines under them, the joint ids at both of its ends, its
   outer edge drawn thick, and one line of text ("Step 12 of 294: beam B12 joins J5
   to J9 - 2 cable ties");
5. the **assembly list**: every step in one table.

Every drawing is vector graphics. The pages are numbered; :func:`page_plan` says how
many pages each section takes and on which page each step is, so that tests and
readers can find them. The output is byte-for-byte the same for the same input
(reportlab's invariant mode: no time stamps, a fixed document id).

Viewpoint: orthographic, 25° above the horizon of the job's up vector, from the
azimuth (of 24 tried) at which the structure's outline covers the most area, so that
the drawing shows the model's broad side; a step whose new beam is edge-on from there
(:data:`EDGE_ON`) is drawn from the nearest azimuth that shows its face.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import shapely
import shapely.ops
from reportlab.lib.colors import Color, HexColor, white
from reportlab.lib.pagesizes import A4, LETTER
from reportlab.lib.units import mm
from reportlab.pdfgen.canvas import Canvas

from fabkit.errors import InvalidInputError
from fabkit.fab.layout import Placement
from fabkit.fab.part import in_model

__all__ = [
    "GRID",
    "PAPERS",
    "BookletJob",
    "PagePlan",
    "footprint_size",
    "load_job",
    "page_plan",
    "step_caption",
    "write_booklet",
]

PAPERS = {"a4": A4, "letter": LETTER}
"""Paper sizes in PostScript points (width, height), portrait."""

GRID = (2, 3)
"""Step drawings per page: columns, rows."""

MARGIN = 15 * mm
"""Page margin, points."""

ELEVATION_DEG = 25.0
"""How far above the horizon (of the up vector) the viewer stands."""

AZIMUTHS = 24
"""Viewing directions around the up vector tried for the fixed viewpoint."""

FULL_VIEW_MAX = 600
"""Structures of up to this many beams are drawn whole in every step."""

CONTEXT_BEAMS = 250
"""Beams drawn around the new one in a step of a larger structure."""

SANS = "fabkit-sans"
SANS_BOLD = "fabkit-sans-bold"
"""The booklet's two faces: DejaVu Sans, embedded, so the booklet prints the same on
every printer and RIP and shows names beyond Latin-1 (a model named in Cyrillic had
printed as black boxes). Where no copy loads they stand for the PDF base fonts
Helvetica and Helvetica-Bold, which are not embedded."""

_ROW = 11.0  # table row height, points
_HEADER = 28.0  # page title band, points
_FOOTER = 18.0  # page number band, points

_INK = HexColor("#222222")
_TURNED_INK = HexColor("#a05000")
"""The note that a step is seen from another azimuth than the fixed one."""
_PLACED_EDGE = HexColor("#4d4d4d")
_LATER_EDGE = HexColor("#d9d9d9")
_NEW_FILL = HexColor("#f08c00")
_DISK_FILL = HexColor("#9ec3e6")
"""A support disk put on, blue as in parts.glb."""
_NEW_EDGE = HexColor("#7a3d00")
_HOLE = HexColor("#b3007d")


# --- the job, as read from parts.json and design.json ---------------------------------


@dataclass(frozen=True)
class PartDoc:
    """One flat part of ``parts.json``: outline and holes in its own frame, mm."""

    id: str
    kind: str
    label: str
    outline: np.ndarray
    holes: np.ndarray  # (n, 3): x, y, diameter
    engraving: tuple[np.ndarray, ...]
    to_3d: np.ndarray  # (4, 4)
    sheet: int  # 1-based
    angle_deg: float
    x: float
    y: float

    def on_sheet(self, points: np.ndarray) -> np.ndarray:
        """Part-frame points -> sheet points (mm)."""
        placement = Placement(self.id, self.sheet - 1, self.angle_deg, self.x, self.y)
        return placement.apply(points)

    def in_space(self, points: np.ndarray) -> np.ndarray:
        """Part-frame points (z = 0, the mid-plane) -> model space (mm)."""
        return in_model(points, self.to_3d)

    @cached_property
    def size(self) -> tuple[float, float]:
        """The part's overall size (mm) as a ruler measures it.

        A beam's is its length along its edge by its height. Any other part (a
        support disk, whose hull has no frame of its own) gets its smallest box
        at any angle: its own frame's box can be a quarter longer.
        """
        if self.kind == "beam":
            length, height = np.ptp(self.outline, axis=0)
            return float(length), float(height)
        box = shapely.minimum_rotated_rectangle(shapely.Polygon(self.outline))
        corners = np.asarray(box.exterior.coords)[:3]
        sides = np.linalg.norm(np.diff(corners, axis=0), axis=1)
        return float(sides.max()), float(sides.min())

    @property
    def cut_length(self) -> float:
        """Outline perimeter plus hole circumferences, mm."""
        ring = np.vstack([self.outline, self.outline[:1]])
        perimeter = float(np.linalg.norm(np.diff(ring, axis=0), axis=1).sum())
        return (
            perimeter + float(math.pi * self.holes[:, 2].sum())
            if len(self.holes)
            else perimeter
        )

    @property
    def engraving_length(self) -> float:
        return float(
            sum(
                np.linalg.norm(np.diff(st, axis=0), axis=1).sum()
                for st in self.engraving
            )
        )


@dataclass(frozen=True)
class Step:
    number: int
    beam: str
    start: str  # the joint already built (the lowest joint at step 1)
    end: str
    new_joints: tuple[str, ...]  # joints this step reaches first


@dataclass(frozen=True)
class BookletJob:
    """What the booklet needs of a job directory."""

    model: str
    material: Mapping
    up: np.ndarray
    parts: Mapping[str, PartDoc]
    beams: Mapping[str, Mapping]  # id -> {"joints": [a, b], "twisted": bool}
    joints: Mapping[str, Mapping]  # id -> {"centre_mm": [...], "disk": "D3" | None}
    steps: tuple[Step, ...]
    sheets: tuple[Mapping, ...]
    summary: Mapping
    clashes: tuple[tuple[str, str], ...] = ()
    """Pairs of beams that pass through each other away from their joints, or come
    closer than the material's thickness there (parts.json's ``clashes``)."""

    @cached_property
    def beam_polygons(self) -> dict[str, np.ndarray]:
        """Beam id -> its trimmed outline in model space (mm), in step order."""
        return {
            s.beam: self.parts[s.beam].in_space(self.parts[s.beam].outline)
            for s in self.steps
        }

    @cached_property
    def step_of(self) -> dict[str, int]:
        """Part id -> the step that uses it (a disk: the step that reaches its joint)."""
        out = {s.beam: s.number for s in self.steps}
        for s in self.steps:
            for j in s.new_joints:
                disk = self.joints[j].get("disk")
                if disk:
                    out[disk] = s.number
        return out

    @cached_property
    def with_disks(self) -> bool:
        """The job was made with support disks (even if none found room)."""
        return bool(self.summary.get("disks_left_out")) or any(
            j.get("disk") for j in self.joints.values()
        )

    @cached_property
    def joint_beams(self) -> dict[str, tuple[str, ...]]:
        """Joint id -> the beams that meet there, in step order."""
        out: dict[str, list[str]] = {}
        for s in self.steps:
            for j in (s.start, s.end):
                out.setdefault(j, []).append(s.beam)
        return {j: tuple(b) for j, b in out.items()}

    @cached_property
    def ties(self) -> dict[int, int]:
        """Step number -> the cable ties put on at it.

        At a joint with a support disk, each beam end is tied to the disk as it comes
        (one tie, down one side of the beam and up the other). At a joint without
        one, one tie goes through the tie holes of all its beams, at the step that
        brings the last of them; the ends wait loose until then.
        """

        def ties_at(joint: str, beam: str) -> int:
            there = self.joint_beams[joint]
            if self.joints[joint].get("disk"):
                return 1
            return int(len(there) > 1 and there[-1] == beam)

        return {
            s.number: ties_at(s.start, s.beam) + ties_at(s.end, s.beam)
            for s in self.steps
        }

    @property
    def disk_joint(self) -> dict[str, str]:
        """Disk id -> the id of the joint it supports."""
        return {j["disk"]: jid for jid, j in self.joints.items() if j.get("disk")}


def _field(doc: Mapping, key: str, where: str):
    try:
        return doc[key]
    except (KeyError, TypeError):
        raise InvalidInputError(
            f"{where}: field {key!r} is missing; re-run `fabkit parts` to rewrite it"
        ) from None


def load_job(
    parts_doc: Mapping, design_doc: Mapping, where: str = "parts.json"
) -> BookletJob:
    """The booklet's view of a job: ``parts.json`` and ``design.json`` as parsed JSON.

    Raises
    ------
    InvalidInputError
        A field is missing or malformed, or a step names a part that is not there;
        the message names the file and the field.
    """
    if parts_doc.get("format") != "fabkit-parts" or parts_doc.get("version") != 1:
        raise InvalidInputError(
            f"{where}: not a fabkit parts file of version 1 (format "
            f"{parts_doc.get('format')!r}, version {parts_doc.get('version')!r}); "
            "re-run `fabkit parts`"
        )
    try:
        parts = {}
        for p in _field(parts_doc, "parts", where):
            placement = _field(p, "placement", f"{where}: part {p.get('id')}")
            parts[str(p["id"])] = PartDoc(
                id=str(p["id"]),
                kind=str(p["kind"]),
                label=str(p["label"]),
                outline=np.asarray(p["outline_mm"], float).reshape(-1, 2),
                holes=np.asarray(p["holes_mm"], float).reshape(-1, 3),
                engraving=tuple(
                    np.asarray(st, float).reshape(-1, 2) for st in p["engraving_mm"]
                ),
                to_3d=np.asarray(p["to_3d"], float).reshape(4, 4),
                sheet=int(p["sheet"]),
                angle_deg=float(placement["angle_deg"]),
                x=float(placement["x_mm"]),
                y=float(placement["y_mm"]),
            )
        beams = {str(b["id"]): b for b in _field(parts_doc, "beams", where)}
        joints = {str(j["id"]): j for j in _field(parts_doc, "joints", where)}
        steps, reached = [], set()
        for s in _field(parts_doc, "steps", where):
            start, end = str(s["from"]), str(s["to"])
            new = tuple(j for j in (start, end) if j not in reached)
            reached.update(new)
            steps.append(Step(int(s["step"]), str(s["beam"]), start, end, new))
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"{where}: a part, beam, joint or step entry is malformed ({exc}); re-run "
            "`fabkit parts`"
        ) from None
    for s in steps:
        for name, table in ((s.beam, parts), (s.start, joints), (s.end, joints)):
            if name not in table:
                raise InvalidInputError(
                    f"{where}: step {s.number} names {name}, which the file does not "
                    "hold; re-run `fabkit parts`"
                )
    if [s.number for s in steps] != list(range(1, len(steps) + 1)):
        raise InvalidInputError(f"{where}: the steps are not numbered 1, 2, 3, ...")
    source, mesh = (design_doc.get(k) for k in ("source", "polymesh"))
    source = source if isinstance(source, Mapping) else {}
    mesh = mesh if isinstance(mesh, Mapping) else {}
    model = str(source.get("file") or mesh.get("file") or "model")
    return BookletJob(
        model=model,
        material=_field(parts_doc, "material", where),
        up=np.asarray(parts_doc.get("up", [0.0, 0.0, 1.0]), float),
        parts=parts,
        beams=beams,
        joints=joints,
        steps=tuple(steps),
        sheets=tuple(_field(parts_doc, "sheets", where)),
        summary=_field(parts_doc, "summary", where),
        clashes=tuple(
            (str(c["beams"][0]), str(c["beams"][1]))
            for c in parts_doc.get("clashes", [])
        ),
    )


# --- pages --------------------------------------------------------------------------


@dataclass(frozen=True)
class PagePlan:
    """How many pages each section takes, in order; pages are numbered from 1."""

    cover: int
    parts_table: int
    sheet_maps: int
    steps: int
    assembly_list: int
    steps_per_page: int

    @property
    def total(self) -> int:
        """Pages in the booklet."""
        return (
            self.cover
            + self.parts_table
            + self.sheet_maps
            + self.steps
            + self.assembly_list
        )

    @property
    def first_step_page(self) -> int:
        """The page of step 1."""
        return self.cover + self.parts_table + self.sheet_maps + 1

    def step_page(self, step: int) -> int:
        """The page (1-based) that shows step ``step`` (1-based)."""
        return self.first_step_page + (step - 1) // self.steps_per_page


def _rows_per_page(paper: tuple[float, float]) -> int:
    """Table rows that fit below the title and the column heads."""
    usable = paper[1] - 2 * MARGIN - _HEADER - _FOOTER - 2 * _ROW
    return max(int(usable // _ROW), 1)


def page_plan(job: BookletJob, paper: str = "a4") -> PagePlan:
    """The page counts of the booklet of ``job`` on ``paper``."""
    size = _paper(paper)
    rows = _rows_per_page(size)
    per_page = GRID[0] * GRID[1]
    return PagePlan(
        cover=1,
        parts_table=max(math.ceil(len(job.parts) / rows), 1),
        sheet_maps=len(job.sheets),
        steps=math.ceil(len(job.steps) / per_page),
        assembly_list=max(math.ceil(len(job.steps) / rows), 1),
        steps_per_page=per_page,
    )


def _paper(paper: str) -> tuple[float, float]:
    try:
        return PAPERS[paper.lower()]
    except KeyError:
        raise InvalidInputError(
            f"--paper {paper}: unknown paper size; use one of {', '.join(PAPERS)}"
        ) from None


def step_caption(job: BookletJob, step: Step) -> str:
    """The one line under a step's drawing (also used by the assembly list's tests)."""
    n = job.ties[step.number]
    ties = "no cable ties yet" if n == 0 else f"{n} cable tie{'s' if n > 1 else ''}"
    return (
        f"Step {step.number} of {len(job.steps)}: beam {step.beam} joins {step.start} to "
        f"{step.end} - {ties}"
    )


def _disk_where(joint: Mapping) -> str:
    """Where a joint's disk goes, for its step's note; nothing where parts.json is mute.

    " on the inner ends" or " 6 mm off the outer ends" (inner: the v^- ends, on the
    model's inside).
    """
    side = {"inside": "inner", "outside": "outer"}.get(joint.get("disk_side", ""))
    if side is None:
        return ""
    off = joint.get("disk_off_ends_mm", 0.0)
    # under 1 mm off is against them, as a hand puts it on; else whole mm, half up
    return (
        f" on the {side} ends"
        if off < 1.0
        else f" {int(off + 0.5)} mm off the {side} ends"
    )


def _disk_face(job: BookletJob, joint: str, disk: str) -> str:
    """Which way a disk's engraved face looks: away from its beams or towards them.

    Its engraving is on the sheet's top face, the part's +z; its beams lie from it
    towards the joint's centre. Turned over, a hull disk's holes nearly line up
    (1.5 mm off in the median), so the face is worth saying.
    """
    part, centre = job.parts.get(disk), job.joints[joint].get("centre_mm")
    if part is None or centre is None:
        return ""
    to_3d = np.asarray(part.to_3d, float)
    off = to_3d[:3, 3] - np.asarray(centre, float)
    along = float(to_3d[:3, 2] @ off)
    if abs(along) < 1e-6:  # in the joint's middle: no side to tell
        return ""
    return "away from the beams" if along > 0 else "towards the beams"


def _disk_name(job: BookletJob, disk: str) -> str:
    """A disk as its step note names it: by its engraving, with its part id."""
    part = job.parts.get(disk)
    if part is None:
        return disk
    return f'"{part.label}" ({disk})' if part.label else f"{disk} (not engraved)"


def _step_note(job: BookletJob, step: Step, named: int | None = None) -> str:
    """What a step's drawing says under its caption.

    ``named``: at most this many of the earlier beams it passes through by name, the
    rest counted (a step that passed through six had its note shrunk to 4.5 pt).
    """
    beam = job.parts[step.beam]
    # a part with no room for even its id is cut bare (parts.json: unlabelled)
    engraved = (
        f'Engraved "{beam.label}"'
        if beam.label
        else f"Not engraved (no room): write {beam.id} on it"
    )
    note = f"{engraved}; the thick edge faces out."
    if job.beams[step.beam].get("twisted"):
        note = f"{engraved}; twisted: the thick edge faces out at {step.start}."
    # a disk is engraved with its joint's id; its part id is the parts table's
    new = [(j, d) for j in step.new_joints if (d := job.joints[j].get("disk"))]
    faces = [_disk_face(job, j, d) for j, d in new]
    same = len(set(faces)) == 1  # said once, after them all (the note is short)
    disks = [
        _disk_name(job, d)
        + _disk_where(job.joints[j])
        + ("" if same or not face else f" (engraving {face})")
        for (j, d), face in zip(new, faces, strict=True)
    ]
    if disks:
        note += (
            f" New disk{'s' if len(disks) > 1 else ''} engraved "
            + ", ".join(disks)
            + (f"; engraving {faces[0]}" if same and faces[0] else "")
            + "."
        )
    # a joint without a disk: its beams are tied to each other, once all are there
    why = " (no room for one)" if job.with_disks else ""
    for j in dict.fromkeys((step.start, step.end)):
        if job.joints[j].get("disk"):
            continue
        there = job.joint_beams[j]
        if len(there) < 2:
            continue
        if there[-1] == step.beam:
            note += (
                f" {j}: no disk{why}; one cable tie through the tie holes of "
                f"{_listed(there)} at {j}."
            )
        else:
            last = job.step_of[there[-1]]
            note += f" {j}: no disk{why}; its beams are tied together at step {last}."
    # the beams put on before this one that it passes through: said where it happens
    before = _passed_before(job, step)
    if before:
        shown = before if named is None or named >= len(before) else before[:named]
        more = len(before) - len(shown)
        which = ", ".join(shown) + (
            f" and {more} more put on before it" if more else ""
        )
        note += (
            f" It passes through or comes within a sheet thickness of {which} as "
            "designed: shift or trim where they meet."
        )
    return note


def _listed(items: Sequence[str]) -> str:
    """The ids in a sentence: B5; B5 and B9; B5, B9 and B20."""
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} and {items[-1]}"


def _passed_before(job: BookletJob, step: Step) -> list[str]:
    """The beams put on before ``step``'s that it passes through, in step order."""
    number = job.step_of
    others = {a if b == step.beam else b for a, b in job.clashes if step.beam in (a, b)}
    before = sorted(others - {step.beam}, key=lambda other: number.get(other, 0))
    return [b for b in before if number.get(b, 0) < step.number]


_NOTE_PT = (6.8, 5.5)
"""A step note's type size: at most, and at least while beams it names can go."""


def _step_note_fitted(
    c: Canvas, job: BookletJob, step: Step, width: float
) -> tuple[float, list[str]]:
    """The step note ``width`` points wide: its size and lines.

    Two lines; three where it names beams the step's beam passes through. Where it
    would fall below :data:`_NOTE_PT`'s least size, it names fewer of them and counts
    the rest.
    """
    named = len(_passed_before(job, step))
    most = 3 if named else 2
    while True:
        note = _step_note(job, step, named)
        size, lines = _fitted(c, note, SANS, _NOTE_PT[0], width, most)
        if size >= _NOTE_PT[1] or named <= 1:
            return size, lines
        named -= 1


# --- the fixed viewpoint ----------------------------------------------------------------


@dataclass(frozen=True)
class _View:
    """Orthographic projection: model mm -> (right, up) mm on paper, and depth."""

    right: np.ndarray
    up: np.ndarray
    towards_eye: np.ndarray

    def project(self, points: np.ndarray) -> np.ndarray:
        return np.column_stack([points @ self.right, points @ self.up])

    def depth(self, points: np.ndarray) -> float:
        """Mean distance towards the viewer: larger is nearer."""
        return float(np.mean(points @ self.towards_eye))


def _horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = (
        np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    )
    a = np.cross(up, helper)
    a /= np.linalg.norm(a)
    return a, np.cross(up, a)


def _view_from(up: np.ndarray, azimuth: float) -> _View:
    a, b = _horizontal_basis(up)
    horizontal = math.cos(azimuth) * a + math.sin(azimuth) * b
    el = math.radians(ELEVATION_DEG)
    eye = math.cos(el) * horizontal + math.sin(el) * up
    right = np.cross(up, eye)
    right /= np.linalg.norm(right)
    return _View(right, np.cross(eye, right), eye)


_STEP_RAD = 2 * math.pi / AZIMUTHS
"""The angle between two neighbouring azimuths tried."""


def _broadest(polygons: Sequence[np.ndarray], up: np.ndarray) -> int:
    """The fixed viewpoint: the azimuth whose outline of the structure is largest.

    An index, 0 .. AZIMUTHS - 1; the azimuths are :data:`_STEP_RAD` apart.
    """
    up = np.asarray(up, float)
    up = up / np.linalg.norm(up)
    points = np.vstack(polygons)
    best, best_area = 0, -1.0
    for k in range(AZIMUTHS):
        view = _view_from(up, k * _STEP_RAD)
        area = shapely.MultiPoint(view.project(points)).convex_hull.area
        if area > best_area * (1 + 1e-9):
            best, best_area = k, area
    return best


DISK_SIMPLIFY = 0.002
"""A support disk's outline is drawn simplified within this share of the structure's
diagonal (1.1 mm on the bundled job, half a point on the page)."""
EDGE_ON = 0.2
"""A new beam whose plane's normal is closer than this (|cos|) to square with the
line of sight is seen nearly edge-on, its face and outer edge lost: its step is drawn
from the nearest azimuth that shows it at least :data:`FACE_ON` (from the fixed one,
68 of the bundled job's 294 steps were edge-on, one of them a bare line; turned, 34
of them by 30°, 6 by 90° at most)."""
FACE_ON = 0.4
"""How squarely (|cos|) a turned view must show the new beam."""


# --- drawing ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Frame:
    """Maps projected mm into a box on the page, keeping the aspect ratio."""

    scale: float
    dx: float
    dy: float

    @classmethod
    def fit(
        cls, low: np.ndarray, high: np.ndarray, box: tuple[float, float, float, float]
    ):
        x0, y0, w, h = box
        span = np.maximum(high - low, 1e-9)
        scale = min(w / span[0], h / span[1])
        dx = x0 + 0.5 * (w - scale * span[0]) - scale * low[0]
        dy = y0 + 0.5 * (h - scale * span[1]) - scale * low[1]
        return cls(float(scale), float(dx), float(dy))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return points * self.scale + np.array([self.dx, self.dy])


def _polygon(c: Canvas, points: np.ndarray, *, fill: bool, stroke: bool = True) -> None:
    path = c.beginPath()
    path.moveTo(*points[0])
    for p in points[1:]:
        path.lineTo(*p)
    path.close()
    c.drawPath(path, fill=int(fill), stroke=int(stroke))


def _polyline(c: Canvas, points: np.ndarray) -> None:
    path = c.beginPath()
    path.moveTo(*points[0])
    for p in points[1:]:
        path.lineTo(*p)
    c.drawPath(path, fill=0, stroke=1)


def _outer_edge(outline: np.ndarray) -> tuple[int, int]:
    """Indices of the outline edge farthest towards +y (the v^+ side: outwards)."""
    n = len(outline)
    mids = 0.5 * (outline + np.roll(outline, -1, axis=0))
    k = int(np.argmax(mids[:, 1]))
    return k, (k + 1) % n


def _grey(facing: float) -> Color:
    """A placed beam's grey: lighter the more squarely it faces the viewer."""
    return Color(*(3 * [0.58 + 0.3 * facing]))


def _rgb(color: Color) -> str:
    return f"{color.red:.3f} {color.green:.3f} {color.blue:.3f}"


def _path(points: np.ndarray) -> str:
    """PDF path operators through ``points`` (points on the page), not closed."""
    xy = [f"{x:.2f} {y:.2f}" for x, y in points.tolist()]
    return f"{xy[0]} m " + " ".join(f"{p} l" for p in xy[1:])


@dataclass(frozen=True)
class _Projection:
    """The structure seen from one azimuth."""

    view: _View
    flat: dict[str, np.ndarray]  # beam or disk id -> its outline projected, mm
    back_to_front: list[str]  # beams and disks
    shade: dict[str, Color]  # the grey of a placed beam: lighter the squarer it faces
    low: np.ndarray
    high: np.ndarray
    joint_xy: dict[str, np.ndarray]


class _Structure:
    """The beams and support disks of a job in the fixed view, for every step drawing.

    A step whose new beam the fixed view shows edge-on (:data:`EDGE_ON`) is drawn
    from the nearest azimuth that shows it face-on enough (:data:`FACE_ON`). A disk
    is drawn from the step that reaches its joint, the one whose note says to put
    it on.
    """

    def __init__(self, job: BookletJob):
        self.job = job
        self.ids = [s.beam for s in job.steps]
        polygons = job.beam_polygons
        # disk id -> the step that puts it on; its joint's beams, for a zoomed step
        self.disks = {
            d: n
            for d, n in job.step_of.items()
            if d in job.parts and job.parts[d].kind != "beam"
        }
        at = job.disk_joint
        self.disk_beams = {d: job.joint_beams.get(at[d], ()) for d in self.disks}
        # a disk's rounded outline (70 points on the bundled job) simplified to what
        # a drawing shows: it made the booklet five times the size and time
        points = np.vstack(list(polygons.values()))
        tolerance = DISK_SIMPLIFY * float(np.linalg.norm(np.ptp(points, axis=0)))
        self.polygons = dict(polygons)
        for d in self.disks:
            part = job.parts[d]
            ring = shapely.simplify(shapely.Polygon(part.outline), tolerance)
            self.polygons[d] = part.in_space(np.asarray(ring.exterior.coords)[:-1])
        self.up = np.asarray(job.up, float) / np.linalg.norm(job.up)
        self.azimuth = _broadest(list(polygons.values()), self.up)
        self.normal = {}
        for b in self.ids:
            p = polygons[b]
            normal = np.cross(p[1] - p[0], p[-1] - p[0])
            self.normal[b] = normal / max(float(np.linalg.norm(normal)), 1e-12)
        # towards the eye from each azimuth, and how squarely each beam faces it
        eyes = np.array(
            [_view_from(self.up, k * _STEP_RAD).towards_eye for k in range(AZIMUTHS)]
        )
        normals = np.array([self.normal[b] for b in self.ids]).reshape(-1, 3)
        self._facings = dict(zip(self.ids, np.abs(normals @ eyes.T), strict=True))
        self._projections: dict[int, _Projection] = {}
        self.number = {b: n for n, b in enumerate(self.ids, 1)}
        self.middle = np.array([polygons[b].mean(axis=0) for b in self.ids])
        self.thumbnail_done: set[int] = set()

    @property
    def fixed(self) -> _Projection:
        """The structure from the fixed viewpoint."""
        return self.projection(self.azimuth)

    def projection(self, azimuth: int) -> _Projection:
        """The structure seen from ``azimuth`` (0 .. AZIMUTHS - 1), made once."""
        if azimuth not in self._projections:
            polygons = self.polygons
            view = _view_from(self.up, azimuth * _STEP_RAD)
            flat = {b: view.project(p) for b, p in polygons.items()}
            depth = {b: view.depth(p) for b, p in polygons.items()}
            points = np.vstack(list(flat.values()))
            self._projections[azimuth] = _Projection(
                view=view,
                flat=flat,
                back_to_front=sorted(polygons, key=lambda b: (depth[b], b)),
                shade={b: _grey(self._facing(b, azimuth)) for b in self.ids},
                low=points.min(axis=0),
                high=points.max(axis=0),
                joint_xy={
                    j: view.project(np.asarray(d["centre_mm"], float)[None])[0]
                    for j, d in self.job.joints.items()
                },
            )
        return self._projections[azimuth]

    def _facing(self, beam: str, azimuth: int) -> float:
        """|cos| of the angle between ``beam``'s normal and the line of sight."""
        return float(self._facings[beam][azimuth])

    def azimuth_for(self, beam: str | None) -> int:
        """The azimuth ``beam``'s step is drawn from (the fixed one, unless edge-on)."""
        if beam is None or self._facing(beam, self.azimuth) >= EDGE_ON:
            return self.azimuth
        # the nearest turn either way that shows it squarely enough, else the squarest
        for t in range(1, AZIMUTHS // 2 + 1):
            for k in ((self.azimuth + t) % AZIMUTHS, (self.azimuth - t) % AZIMUTHS):
                if self._facing(beam, k) >= FACE_ON:
                    return k
        return int(np.argmax(self._facings[beam]))

    def turn_deg(self, beam: str) -> int:
        """How far (degrees, -180 .. 180) ``beam``'s view is turned from the fixed one.

        Positive: the viewer walked round to their right (the azimuth grows towards
        the view's right vector).
        """
        t = (self.azimuth_for(beam) - self.azimuth) % AZIMUTHS
        if t > AZIMUTHS // 2:
            t -= AZIMUTHS
        return round(t * 360 / AZIMUTHS)

    def draw(self, c: Canvas, box, placed: int, highlight: bool = True) -> _Frame:
        """Steps 1..placed built; step ``placed`` highlighted; later beams faint.

        The later beams are outlines under the built ones, so they never hide them.
        Support disks go with the steps that put them on, as beams do.

        A structure of more than :data:`FULL_VIEW_MAX` beams is drawn around the new
        beam only (its :data:`CONTEXT_BEAMS` nearest beams, same viewpoint), with the
        whole structure in a thumbnail that marks where the new beam goes.
        """
        current = self.ids[placed - 1] if highlight and placed else None
        azimuth = self.azimuth_for(current)
        seen = self.projection(azimuth)
        flat = seen.flat
        shown = self.ids
        zoomed = current is not None and len(self.ids) > FULL_VIEW_MAX
        if zoomed:
            shown = self._near(current)
        keep = set(shown)
        # a disk with one of its joint's beams (all of them, unzoomed)
        keep.update(
            d for d, beams in self.disk_beams.items() if keep.intersection(beams)
        )
        new = {current} | {
            d for d, n in self.disks.items() if highlight and n == placed
        }
        new.discard(None)
        points = np.vstack([flat[b] for b in keep])
        frame = _Frame.fit(points.min(axis=0), points.max(axis=0), box)
        # the later beams first, as faint outlines only: filled, the ones nearer the
        # eye hid what was built behind them (on fandisk at 150 cells 94 % of the
        # placed beams in steps 2-10); then the placed ones, back to front
        later = [f"{_rgb(_LATER_EDGE)} RG 0.25 w"]
        built = []
        for b in seen.back_to_front:
            if b not in keep:
                continue
            pts = frame(flat[b])
            if b in new:
                # filled in its place among the built parts, back to front: painted
                # over them all, a beam on the far side of the structure looked as if
                # it went in front (a third of the steps of the bunny at 200 cells)
                style = f"{_rgb(_NEW_FILL)} rg {_rgb(_NEW_EDGE)} RG 0.8 w"
                built.append(f"{style} {_path(pts)} h B")
                if b == current:
                    i, k = _outer_edge(self.job.parts[current].outline)
                    built.append(f"1 J 2.6 w {_path(pts[[i, k]])} S 0 J")
            elif self.disks.get(b, self.number.get(b)) <= placed:
                fill = _DISK_FILL if b in self.disks else seen.shade[b]
                style = f"{_rgb(fill)} rg {_rgb(_PLACED_EDGE)} RG 0.35 w"
                built.append(f"{style} {_path(pts)} h B")
            elif b not in self.disks:  # a later disk would only crowd the outline
                later.append(f"{_path(pts)} h S")
        ops = ["q 1 j", *later, *built]
        # then the new parts' outlines dashed over everything, as a hidden edge is
        # drawn: where nearer parts cover one, it still shows where it goes, and that
        # it is behind
        dashed = f"[2 1.5] 0 d {_rgb(_NEW_EDGE)} RG 0.6 w"
        ops += [f"{dashed} {_path(frame(flat[b]))} h S [] 0 d" for b in sorted(new)]
        ops.append("Q")
        c.addLiteral("\n".join(ops))
        if zoomed:
            self._thumbnail(c, box, current, azimuth)
        if azimuth != self.azimuth:  # an edge-on beam: say the view is another
            turn = self.turn_deg(current)
            side = "right" if turn > 0 else "left"
            c.setFillColor(_TURNED_INK)
            c.setFont(SANS, 6.5)
            c.drawString(
                box[0],
                box[1] + box[3] - 6.5,
                f"seen {abs(turn)}\u00b0 round to the {side}",
            )
        return frame

    def _near(self, beam: str) -> list[str]:
        """The beam and its nearest neighbours (by mid-point), :data:`CONTEXT_BEAMS`."""
        d = np.linalg.norm(self.middle - self.middle[self.number[beam] - 1], axis=1)
        nearest = np.argsort(d, kind="stable")[:CONTEXT_BEAMS]
        return [self.ids[n] for n in sorted(nearest.tolist())]

    def _thumbnail(self, c: Canvas, box, beam: str, azimuth: int) -> None:
        """The whole structure, small, in the box's top-right corner, the beam marked."""
        x0, y0, w, h = box
        size = 0.28 * min(w, h)
        corner = (x0 + w - size, y0 + h - size, size, size)
        seen = self.projection(azimuth)
        form = f"fabkit-whole-{azimuth}"
        if azimuth not in self.thumbnail_done:
            c.beginForm(form, 0, 0, 100, 100)
            whole = _Frame.fit(seen.low, seen.high, (0, 0, 100, 100))
            ops = ["q 1 j 0.85 g 0.55 G 0.2 w"]
            ops += [f"{_path(whole(seen.flat[b]))} h B" for b in seen.back_to_front]
            c.addLiteral("\n".join([*ops, "Q"]))
            c.endForm()
            self.thumbnail_done.add(azimuth)
        c.saveState()
        c.setFillColor(white)
        c.setStrokeColor(HexColor("#999999"))
        c.setLineWidth(0.3)
        c.rect(*corner, fill=1, stroke=1)
        c.translate(corner[0], corner[1])
        c.scale(size / 100, size / 100)
        c.doForm(form)
        whole = _Frame.fit(seen.low, seen.high, (0, 0, 100, 100))
        at = whole(seen.flat[beam]).mean(axis=0)
        c.setFillColor(_NEW_FILL)
        c.setStrokeColor(_NEW_EDGE)
        c.circle(float(at[0]), float(at[1]), 4.0, fill=1, stroke=1)
        c.restoreState()

    def joint_tags(self, c: Canvas, frame: _Frame, step: Step, box=None) -> None:
        """The ids of the new beam's joints, in white boxes, pushed off the beam.

        Each tag takes the first place, going out from its joint (away from the
        beam's middle first, then turned further and further round), where it
        covers neither the new beam nor the other tag and stays inside ``box`` (the
        drawing's cell): pushed a fixed 9 pt, the tags hid a short beam, each other,
        or crossed into the next cell.
        """
        seen = self.projection(self.azimuth_for(step.beam))
        beam = shapely.Polygon(frame(seen.flat[step.beam])).buffer(0.5)
        mid = np.asarray(beam.centroid.coords[0])
        cell = (
            shapely.box(box[0], box[1], box[0] + box[2], box[1] + box[3])
            if box
            else None
        )
        taken: list[shapely.Polygon] = []
        c.setFont(SANS_BOLD, 7)
        for j in (step.start, step.end):
            at = frame(seen.joint_xy[j][None])[0]
            w = c.stringWidth(j, SANS_BOLD, 7) + 3.0
            away = at - mid
            base = math.atan2(away[1], away[0]) if np.hypot(*away) > 1e-9 else 0.0
            best = None
            for distance in (9.0, 13.0, 18.0, 25.0):
                for turn in (0.0, 35.0, -35.0, 70.0, -70.0, 110.0, -110.0, 180.0):
                    a = base + math.radians(turn)
                    x, y = at + distance * np.array([math.cos(a), math.sin(a)])
                    tag = shapely.box(x - w / 2, y - 4.0, x + w / 2, y + 5.5)
                    if best is None:
                        best = (x, y, tag)
                    if (
                        not tag.intersects(beam)
                        and not any(tag.intersects(t) for t in taken)
                        and (cell is None or cell.contains(tag))
                    ):
                        best = (x, y, tag)
                        break
                else:
                    continue
                break
            x, y, tag = best
            taken.append(tag)
            c.setFillColor(white)
            c.setStrokeColor(_NEW_EDGE)
            c.setLineWidth(0.5)
            c.roundRect(x - w / 2, y - 4.0, w, 9.5, 1.5, fill=1, stroke=1)
            c.setFillColor(_INK)
            c.drawCentredString(x, y - 1.5, j)


class _Writer:
    """One booklet: pages in order, with a footer that numbers them."""

    def __init__(self, path: Path, job: BookletJob, paper: str, progress=None):
        self.job = job
        self.size = _paper(paper)
        self.plan = page_plan(job, paper)
        register_fonts()
        self.c = Canvas(
            str(path),
            pagesize=self.size,
            invariant=1,
            pageCompression=1,
            initialFontName=SANS,  # else every page names Helvetica, unembedded
        )
        self.c.setTitle(f"Assembly booklet: {job.model}")
        self.c.setAuthor("fabkit")
        self.c.setCreator("fabkit")
        self.c.setSubject(f"{len(job.steps)} steps, {len(job.parts)} parts")
        self.page = 0
        self.current = self.size
        self.progress = progress
        self.structure = _Structure(job)

    # page furniture
    def _start(
        self,
        title: str,
        landscape: bool = False,
        outline: tuple[str, int] | None = None,
    ) -> None:
        """A new page; ``outline``: its entry (title, level) in the PDF's outline."""
        self.page += 1
        w, h = self.current = self.size[::-1] if landscape else self.size
        c = self.c
        c.setPageSize(self.current)
        if outline is not None:  # a 500-page booklet wants its bookmarks
            key = f"page-{self.page}"
            c.bookmarkPage(key)
            c.addOutlineEntry(outline[0], key, level=outline[1])
        c.setFillColor(_INK)
        _draw_fitted(c, MARGIN, h - MARGIN - 13, title, SANS_BOLD, 13, w - 2 * MARGIN)
        c.setStrokeColor(_INK)
        c.setLineWidth(0.5)
        c.line(MARGIN, h - MARGIN - _HEADER + 8, w - MARGIN, h - MARGIN - _HEADER + 8)
        page = f"page {self.page} of {self.plan.total}"
        c.setFont(SANS, 7.5)
        c.drawRightString(w - MARGIN, MARGIN, page)
        room = w - 2 * MARGIN - c.stringWidth(page, SANS, 7.5) - 20
        footer = f"fabkit assembly booklet - {self.job.model}"
        _draw_fitted(c, MARGIN, MARGIN, footer, SANS, 7.5, room)

    def _end(self) -> None:
        self.c.showPage()
        if self.progress:
            self.progress(self.page, self.plan.total)

    @property
    def _content(self) -> tuple[float, float, float, float]:
        """x, y, width, height of the area between title and footer."""
        w, h = self.current
        return (
            MARGIN,
            MARGIN + _FOOTER,
            w - 2 * MARGIN,
            h - 2 * MARGIN - _HEADER - _FOOTER,
        )

    # sections
    def cover(self) -> None:
        job, c = self.job, self.c
        self._start(f"Assembly booklet: {job.model}", outline=("Cover", 0))
        x, y, w, h = self._content
        # the support disks too: on a torus they reach 22 mm below the beams
        points = np.vstack(
            [*job.beam_polygons.values()]
            + [p.in_space(p.outline) for p in job.parts.values() if p.kind != "beam"]
        )
        table = self._bill_of_materials(footprint_size(points, job.up))
        table_h = _ROW * (len(table) + 2)
        self.structure.draw(
            c, (x, y + table_h + 10, w, h - table_h - 10), len(job.steps), False
        )
        c.setFillColor(_INK)
        c.setFont(SANS_BOLD, 9)
        top = y + table_h
        c.drawString(x, top, "Bill of materials")
        c.setFont(SANS, 8.5)
        for n, (name, value) in enumerate(table, 1):
            c.setFont(SANS, 8.5)
            c.drawString(x, top - n * _ROW, name)
            _draw_fitted(c, x + 170, top - n * _ROW, value, SANS, 8.5, w - 170)
        self._end()

    def _bill_of_materials(self, size) -> list[tuple[str, str]]:
        job = self.job
        m = job.material
        beams = [p for p in job.parts.values() if p.kind == "beam"]
        disks = [p for p in job.parts.values() if p.kind != "beam"]
        cut = sum(p.cut_length for p in job.parts.values())
        engrave = sum(p.engraving_length for p in job.parts.values())
        w, h = (float(v) for v in _field(m, "sheet_mm", "parts.json: material"))
        return [
            (
                "Finished size (width x depth x height)",
                f"{size[0]:.0f} x {size[1]:.0f} x {size[2]:.0f} mm",
            ),
            (
                "Material",
                f"{m.get('name', '?')}, {m.get('thickness_mm', '?')} mm thick",
            ),
            ("Sheets", f"{len(job.sheets)} of {w:g} x {h:g} mm"),
            ("Beams", str(len(beams))),
            ("Joints", str(len(job.joints))),
            ("Support disks", str(len(disks))),
            ("Cable ties", str(sum(job.ties.values()))),
            ("Cut length (outlines and holes)", f"{cut / 1000:.2f} m"),
            ("Engraving length", f"{engrave / 1000:.2f} m"),
            ("Assembly steps", str(len(job.steps))),
        ]

    def _table_pages(
        self, title: str, heads: Sequence[str], widths: Sequence[float], rows: list
    ) -> None:
        per_page = _rows_per_page(self.size)
        chunks = [rows[k : k + per_page] for k in range(0, len(rows), per_page)] or [[]]
        for n, chunk in enumerate(chunks, 1):
            self._start(
                f"{title} ({n} of {len(chunks)})" if len(chunks) > 1 else title,
                outline=(title, 0) if n == 1 else None,
            )
            x, y, _, h = self._content
            top = y + h - _ROW
            c = self.c
            xs = np.concatenate([[x], x + np.cumsum(widths)[:-1]])
            c.setFont(SANS_BOLD, 8)
            c.setFillColor(_INK)
            for cx, head in zip(xs, heads, strict=True):
                c.drawString(cx, top, head)
            c.setLineWidth(0.4)
            c.line(x, top - 3, x + sum(widths), top - 3)
            c.setFont(SANS, 8)
            for r, row in enumerate(chunk, 1):
                if r % 2 == 0:
                    c.setFillColor(HexColor("#f0f0f0"))
                    c.rect(x, top - r * _ROW - 2.5, sum(widths), _ROW, fill=1, stroke=0)
                    c.setFillColor(_INK)
                for cx, cell, room in zip(xs, row, widths, strict=True):
                    _draw_fitted(c, cx, top - r * _ROW, cell, SANS, 8, room - 4)
            self._end()

    def parts_table(self) -> None:
        job = self.job
        disk_joint = job.disk_joint
        rows = []
        for s in job.steps:
            p = job.parts[s.beam]
            a, b = job.beams[s.beam]["joints"]
            rows.append(
                [
                    p.id,
                    p.label or "(none)",
                    f"{a} - {b}",
                    f"{p.size[0]:.1f} x {p.size[1]:.1f}",
                    str(p.sheet),
                    str(s.number),
                ]
            )
        for p in job.parts.values():
            if p.kind != "beam":
                rows.append(
                    [
                        p.id,
                        p.label or "(none)",
                        disk_joint.get(p.id, "-"),
                        f"{p.size[0]:.1f} x {p.size[1]:.1f}",
                        str(p.sheet),
                        str(job.step_of.get(p.id, "-")),
                    ]
                )
        self._table_pages(
            "Parts",
            # the part's overall size, as a ruler measures it (parts.json's beam
            # length_mm is the mid-line's, between the trimmed ends' mid-points)
            ["Part", "Engraved", "Joints", "Overall size mm", "Sheet", "Step"],
            [45, 120, 75, 130, 45, 45],
            rows,
        )

    def sheet_maps(self) -> None:
        job, c = self.job, self.c
        for doc in job.sheets:
            k = int(doc["number"])
            on = [job.parts[p] for p in doc["parts"]]
            m = job.material
            sw, sh = (float(v) for v in m["sheet_mm"])
            util = 100 * float(doc.get("utilisation", 0.0))
            self._start(
                f"Sheet {k} of {len(job.sheets)}: {len(on)} parts on {util:.0f} % "
                "of the area inside the margins",
                landscape=sw > sh,
                outline=(f"Sheet {k}", 0),
            )
            x, y, w, h = self._content
            # named as the map names them, by what is engraved on each
            listing = " ".join(_engraved_id(p) for p in sorted(on, key=_natural))
            lines = _wrap(c, listing, SANS, 7.5, w)
            text_h = _ROW * (len(lines) + 1)
            frame = _Frame.fit(
                np.zeros(2), np.array([sw, sh]), (x, y + text_h, w, h - text_h)
            )
            corners = frame(np.array([[0, 0], [sw, 0], [sw, sh], [0, sh]], float))
            c.setStrokeColor(_INK)
            c.setFillColor(HexColor("#fbf6ec"))
            c.setLineWidth(0.6)
            _polygon(c, corners, fill=True)
            margin = float(m.get("margin_mm", 0.0))
            if margin > 0:
                inner = frame(
                    np.array(
                        [
                            [margin, margin],
                            [sw - margin, margin],
                            [sw - margin, sh - margin],
                            [margin, sh - margin],
                        ]
                    )
                )
                c.setDash(2, 2)
                c.setLineWidth(0.3)
                _polygon(c, inner, fill=False)
                c.setDash()
            for p in on:
                outline = frame(p.on_sheet(p.outline))
                c.setFillColor(HexColor("#e4d3b0" if p.kind == "beam" else "#d8c8a8"))
                c.setStrokeColor(_INK)
                c.setLineWidth(0.4)
                _polygon(c, outline, fill=True)
                c.setStrokeColor(_HOLE)
                c.setLineWidth(0.3)
                circles = [
                    (
                        *frame(p.on_sheet(np.array([[hx, hy]])))[0],
                        max(0.5 * d * frame.scale, 0.4),
                    )
                    for hx, hy, d in p.holes
                ]
                for cx, cy, r in circles:
                    c.circle(cx, cy, r, fill=0, stroke=1)
                text = _engraved_id(p)
                cx, cy, angle, size = _id_placement(c, text, outline, circles)
                c.saveState()
                c.translate(cx, cy)
                c.rotate(angle)
                c.setFillColor(_INK)
                c.setFont(SANS_BOLD, size)
                c.drawCentredString(0.0, -0.35 * size, text)
                c.restoreState()
            c.setFillColor(_INK)
            c.setFont(SANS_BOLD, 8)
            c.drawString(
                x,
                y + text_h - _ROW,
                f"On sheet {k} ({sw:g} x {sh:g} mm), by what is engraved (a support "
                "disk: its joint's id):",
            )
            c.setFont(SANS, 7.5)
            for n, line in enumerate(lines, 2):
                c.drawString(x, y + text_h - n * _ROW, line)
            self._end()

    def steps(self) -> None:
        job, c = self.job, self.c
        cols, rows = GRID
        per_page = cols * rows
        pages = [
            job.steps[k : k + per_page] for k in range(0, len(job.steps), per_page)
        ]
        for n, chunk in enumerate(pages):
            span = f"Steps {chunk[0].number}-{chunk[-1].number}"
            if n == 0:  # "Steps", then its first span: two entries, two names
                self._start(f"{span} of {len(job.steps)}", outline=("Steps", 0))
                self.c.bookmarkPage(f"page-{self.page}-first")
                self.c.addOutlineEntry(span, f"page-{self.page}-first", level=1)
            else:
                self._start(f"{span} of {len(job.steps)}", outline=(span, 1))
            x0, y0, w, h = self._content
            cw, ch = w / cols, h / rows
            for k, step in enumerate(chunk):
                col, row = k % cols, k // cols
                bx, by = x0 + col * cw, y0 + (rows - 1 - row) * ch
                c.setStrokeColor(HexColor("#bbbbbb"))
                c.setLineWidth(0.3)
                c.rect(bx + 2, by + 2, cw - 4, ch - 4, fill=0, stroke=1)
                room = cw - 16
                # a twisted beam's note with a new disk or two takes two lines; one
                # that also names beams it passes through, three: the drawing,
                # the caption and the note's top go up by the third line
                size, lines = _step_note_fitted(c, job, step, room)
                lift = max(0, len(lines) - 2) * 1.05 * size
                box = (bx + 8, by + 34 + lift, cw - 16, ch - 44 - lift)
                frame = self.structure.draw(c, box, step.number)
                self.structure.joint_tags(c, frame, step, box)
                c.setFillColor(_INK)
                caption = step_caption(job, step)
                caption_size, _ = _fitted(c, caption, SANS_BOLD, 7.6, room, 1)
                c.setFont(SANS_BOLD, caption_size)
                c.drawString(bx + 8, by + 20 + lift, caption)
                c.setFont(SANS, size)
                top = by + (10 if len(lines) == 1 else 12) + lift
                for n, line in enumerate(lines):
                    c.drawString(bx + 8, top - n * 1.05 * size, line)
            self._end()

    def assembly_list(self) -> None:
        job = self.job
        rows = []
        for s in job.steps:
            # each new disk with its sheet: it is cut elsewhere than its beam often
            new = [
                f"{j} ({d}, sheet {job.parts[d].sheet})"
                if (d := job.joints[j].get("disk")) and d in job.parts
                else (f"{j} ({d})" if d else j)
                for j in s.new_joints
            ]
            rows.append(
                [
                    str(s.number),
                    s.beam,
                    s.start,
                    s.end,
                    str(job.ties[s.number]),
                    str(job.parts[s.beam].sheet),
                    ", ".join(new),
                ]
            )
        self._table_pages(
            "Assembly list",
            ["Step", "Beam", "From", "To", "Ties", "Sheet", "New joints (disk, sheet)"],
            [40, 50, 50, 50, 40, 45, 180],
            rows,
        )

    def finish(self) -> None:
        if self.page != self.plan.total:
            raise AssertionError(
                f"booklet: wrote {self.page} pages, planned {self.plan.total}"
            )
        from reportlab import rl_config

        # the page streams as binary zlib, not also ASCII85-encoded: reportlab's
        # pure-Python ASCII85 took 1.6 s of a 70-page booklet's 4 s and made the
        # file a quarter larger; every PDF reader takes binary streams
        ascii85 = rl_config.useA85
        rl_config.useA85 = 0
        try:
            self.c.save()
        finally:
            rl_config.useA85 = ascii85


_FACES = {
    SANS: ("DejaVuSans.ttf", "Helvetica"),
    SANS_BOLD: ("DejaVuSans-Bold.ttf", "Helvetica-Bold"),
}
_SYSTEM_FONT_DIRS = (
    Path("/usr/share/fonts/truetype/dejavu"),
    Path("/usr/share/fonts/dejavu"),
    Path("/Library/Fonts"),
    Path("C:/Windows/Fonts"),
)


def _font_dirs() -> tuple[Path, ...]:
    """Where DejaVu Sans is looked for: matplotlib's copy (always there), the system's."""
    import matplotlib

    return (Path(matplotlib.get_data_path()) / "fonts" / "ttf", *_SYSTEM_FONT_DIRS)


def register_fonts() -> bool:
    """Register :data:`SANS` and :data:`SANS_BOLD`; True where both are TrueType.

    Once per process: reportlab's font registry is global.
    """
    from reportlab.pdfbase import pdfmetrics
    from reportlab.pdfbase.ttfonts import TTFont

    for name, (file, base) in _FACES.items():
        if name in pdfmetrics.getRegisteredFontNames():
            continue
        font = None
        for folder in _font_dirs():
            if (folder / file).is_file():
                try:
                    font = TTFont(name, str(folder / file))
                except Exception:  # a broken copy: try the next one
                    continue
                break
        if font is None:
            font = pdfmetrics.Font(name, base, "WinAnsiEncoding")
        pdfmetrics.registerFont(font)
    return all(_glyphs(name) is not None for name in _FACES)


def _glyphs(font: str) -> dict | None:
    """The code points ``font`` has glyphs for; None for a base font (cp1252)."""
    from reportlab.pdfbase import pdfmetrics
    from reportlab.pdfbase.ttfonts import TTFont

    face = pdfmetrics.getFont(font)
    return face.face.charToGlyph if isinstance(face, TTFont) else None


def _showable(text: str, font: str) -> str:
    """``text`` with each character ``font`` has no glyph for as "?"."""
    glyphs = _glyphs(font)
    if glyphs is None:
        return text.encode("cp1252", "replace").decode("cp1252")
    return "".join(ch if ord(ch) in glyphs or ch.isspace() else "?" for ch in text)


def _fitted_text(c: Canvas, text: str, font: str, size: float, width: float) -> str:
    """``text`` as drawn in ``font`` within ``width`` points.

    Characters the font has no glyph for become "?"; text too wide ends in "...".
    """
    text = _showable(text, font)
    if c.stringWidth(text, font, size) > width:
        while text and c.stringWidth(text + "...", font, size) > width:
            text = text[:-1]
        text = text.rstrip() + "..."
    return text


def _draw_fitted(
    c: Canvas, x: float, y: float, text: str, font: str, size: float, width: float
) -> None:
    """Draw ``text`` from (x, y), fitted within ``width`` (:func:`_fitted_text`)."""
    shown = _fitted_text(c, text, font, size, width)
    c.setFont(font, size)
    c.drawString(x, y, shown)


def _engraved_id(part) -> str:
    """How a sheet map names a part: a beam by its id, a disk by its joint's engraving.

    A part cut bare (no room for a label) by its id, which the assembler writes on it.
    """
    return part.id if part.kind == "beam" or not part.label else part.label


def _natural(part: PartDoc) -> tuple:
    """B2 before B10; beams before disks."""
    head = part.id.rstrip("0123456789")
    tail = part.id[len(head) :]
    return (head, int(tail) if tail else -1, part.id)


def _wrap(c: Canvas, text: str, font: str, size: float, width: float) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        trial = f"{line} {word}".strip()
        if line and c.stringWidth(trial, font, size) > width:
            lines.append(line)
            line = word
        else:
            line = trial
    return [*lines, line] if line else lines


def footprint_size(points: np.ndarray, up: np.ndarray) -> tuple[float, float, float]:
    """Width, depth and height of a structure standing on ``up``, mm.

    Width and depth are the sides of the smallest rectangle round its footprint
    (the points seen from above), the longer one first; the height is its extent
    along ``up``. (Measured along the drawing's view they grew with the view's
    angle: a 1236 x 335 mm box printed as 1259 x 582 mm.)
    """
    import shapely

    up = np.asarray(up, float) / np.linalg.norm(up)
    across = np.eye(3)[int(np.argmin(np.abs(up)))]
    e1 = np.cross(up, across)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    flat = np.asarray(points, float) @ np.stack([e1, e2], axis=1)
    box = shapely.MultiPoint(flat).minimum_rotated_rectangle
    if box.geom_type == "Polygon":
        corners = np.array(box.exterior.coords)[:3]
        sides = sorted(np.linalg.norm(np.diff(corners, axis=0), axis=1), reverse=True)
    else:  # every point on a line (or one point)
        sides = [float(np.ptp(flat, axis=0).max()), 0.0]
    return float(sides[0]), float(sides[1]), float(np.ptp(points @ up))


def _fitted(
    c: Canvas, text: str, font: str, size: float, width: float, max_lines: int
) -> tuple[float, list[str]]:
    """A font size for ``text`` in ``max_lines`` lines ``width`` points wide; the lines.

    The largest size up to ``size`` at which it fits, down to 4.5 pt.
    """
    while True:
        lines = _wrap(c, text, font, size, width)
        widest = max((c.stringWidth(line, font, size) for line in lines), default=0.0)
        if (len(lines) <= max_lines and widest <= width) or size <= 4.5:
            return size, lines
        size -= 0.1


def _id_placement(
    c: Canvas, text: str, outline: np.ndarray, holes: Sequence = ()
) -> tuple[float, float, float, float]:
    """Where a part's id goes on a sheet map: centre, angle (degrees), size (pt).

    Along the part's long side (the nester turns parts: written level, an id stuck
    out of a narrow slanted beam), never upside down, at the largest size up to 7 pt
    (at least 3) whose box fits inside the part clear of its ``holes`` (circles
    ``(x, y, r)`` on the page, as drawn): on a short beam the tie holes take most
    of the middle, and an id centred there had the holes' circles drawn across it.
    Of the places along the long side where the largest size fits, the one nearest
    the middle.
    """
    shape = shapely.Polygon(outline)
    box = np.asarray(shape.minimum_rotated_rectangle.exterior.coords)[:4]
    sides = np.diff(np.vstack([box, box[:1]]), axis=0)
    k = int(np.argmax(np.hypot(sides[:, 0], sides[:, 1])))
    angle = math.degrees(math.atan2(sides[k, 1], sides[k, 0]))
    angle = (angle + 90.0) % 180.0 - 90.0  # reads left to right, or bottom to top
    if angle < -89.0:  # a vertical side at -90 or +90 by rounding: the ids of one
        angle += 180.0  # sheet read up and down by turns; all read upwards
    width = float(np.hypot(*sides[(k + 1) % 4]))
    length = float(np.hypot(*sides[k]))
    if width > 0.87 * length:
        angle = 0.0  # a disk (or a squat part) has no long side: its id goes level
    middle = (
        shape.centroid
        if shape.contains(shape.centroid)
        else shape.representative_point()
    )
    u = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
    v = np.array([-u[1], u[0]])
    room = shape
    if len(holes):
        room = shape.difference(
            shapely.union_all(
                [shapely.Point(x, y).buffer(r + 0.3) for x, y, r in holes]
            )
        )
    centres = [np.array([middle.x, middle.y]) + t * u for t in _ALONG * length]
    # then the middle of the largest room the holes leave, and across the long side:
    # on a triangular beam the line through its centroid runs into the tie holes,
    # and a 55 x 45 mm part had its id at 3 pt in a corner with room for 7 pt
    pieces = [g for g in shapely.get_parts(room) if g.geom_type == "Polygon"]
    if pieces:
        pole = shapely.ops.polylabel(max(pieces, key=lambda g: g.area), tolerance=0.2)
        centres.append(np.array([pole.x, pole.y]))
    centres += [centres[0] + f * width * v for f in (0.15, -0.15, 0.3, -0.3)]

    def fits(centre: np.ndarray, size: float) -> bool:
        half_w = 0.5 * c.stringWidth(text, SANS_BOLD, size)
        half_h = 0.5 * size
        corners = [
            centre + a * half_w * u + b * half_h * v
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
        return room.contains(shapely.Polygon(corners))

    for size in np.arange(7.0, 2.9, -0.5):
        for centre in centres:  # the middle first, then further out by turns
            if fits(centre, size):
                return float(centre[0]), float(centre[1]), angle, float(size)
    return float(middle.x), float(middle.y), angle, 3.0


_ALONG = np.array([0.0, *(t * s for t in np.linspace(0.03, 0.45, 15) for s in (1, -1))])
"""Where along a part's long side (a fraction of it, from its middle) an id is tried."""


def write_booklet(
    path: Path,
    job: BookletJob,
    paper: str = "a4",
    progress: Callable[[int, int], None] | None = None,
) -> PagePlan:
    """Write the booklet of ``job`` to ``path``; return its page plan.

    ``progress(pages done, pages in all)`` is called after every page.
    """
    writer = _Writer(Path(path), job, paper, progress)
    writer.cover()
    writer.parts_table()
    writer.sheet_maps()
    writer.steps()
    writer.assembly_list()
    writer.finish()
    return writer.plan
