"""The design file, ``DIR/design.json``: what every stage writes and the next one reads.

The file is one JSON object, versioned by ``"format"`` and ``"version"``. Each stage
adds or replaces its own top-level section and leaves the others alone, so the CLI can
stop after any stage and resume later. Lengths are millimetres, areas mm^2; ids are
0-based indices until the assembly stage assigns the ids used everywhere after it.

Version 1 sections
------------------
``source``
    ``file`` (name), ``path``, ``size_mm``, ``up`` (the model's up axis, as given),
    ``transform`` (4 x 4, file coordinates to fabkit's mm, +Z up).
``surface``
    ``triangles``, ``vertices``, ``genus``, ``euler_characteristic``, ``area_mm2``,
    ``bounds_mm`` (2 x 3).
``tessellation``
    ``n_sites``, ``seed``, ``isotropy``, ``attempts``, ``iterations``, ``converged``,
    ``subdivisions``, ``energy`` (per iteration, Eq. 11), ``changed`` (triangles per
    iteration), ``sites_mm`` (k x 3), ``cell_area_mm2`` (k), ``repairs`` (text),
    ``split_corners``, ``seconds``.
``polymesh``
    ``vertices_mm`` (v x 3), ``faces`` (lists of 0-based vertex indices, counter-
    clockwise seen from outside; face i is cell i), ``checks`` (``valence_3``,
    ``closed``, ``euler_characteristic``, ``faces``), ``file`` (``polymesh.obj``).
``beams``
    ``v_minus_mm``, ``v_plus_mm`` (v x 3: the normal edge of every vertex), ``edges``
    (E x 2, 0-based vertex indices), and the beam stage's figures.

A stage checks the sections it reads (:func:`checked_polymesh`,
:func:`checked_beams`) before it removes anything; the parts file ``DIR/parts.json``
is read through :func:`read_parts`, which checks every field the later stages use.

Writes are atomic (a temporary file renamed into place), so a failed stage never leaves
a half-written design behind.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fabkit.errors import InvalidInputError
from fabkit.fab.layout import Placement
from fabkit.files import write_atomic

__all__ = [
    "DESIGN_FORMAT",
    "DESIGN_VERSION",
    "PARTS_FORMAT",
    "PARTS_VERSION",
    "checked_array",
    "checked_beams",
    "checked_polymesh",
    "read_design",
    "read_parts",
    "write_design",
]

DESIGN_FORMAT = "fabkit-design"
DESIGN_VERSION = 1
PARTS_FORMAT = "fabkit-parts"
PARTS_VERSION = 1


def write_design(path: Path, sections: dict[str, Any], *, extend: bool = True) -> None:
    """Write or extend a design file.

    Parameters
    ----------
    path : Path
        ``DIR/design.json``.
    sections : dict
        Top-level sections to add or replace.
    extend : bool
        Keep the other sections of an existing file (False starts a new design).
    """
    doc: dict[str, Any] = {}
    if extend and Path(path).exists():
        doc = read_design(path)
    doc.update({"format": DESIGN_FORMAT, "version": DESIGN_VERSION})
    doc.update(sections)
    text = json.dumps(doc, indent=1, sort_keys=False, allow_nan=False) + "\n"
    write_atomic(path, text.encode("utf-8"))


def read_design(path: Path) -> dict[str, Any]:
    """Read and check a design file; errors name the file and what is wrong."""
    path = Path(path)
    doc = _read_json(
        path,
        "design",
        missing=f"no design file; run `fabkit tessellate -o {path.parent}` first",
        fix="run the stage that wrote it again",
    )
    if not isinstance(doc, dict) or doc.get("format") != DESIGN_FORMAT:
        raise InvalidInputError(
            f'{path}: "format" is not {DESIGN_FORMAT!r}; this is not '
            "a fabkit design file"
        )
    version = doc.get("version")
    if version != DESIGN_VERSION:
        raise InvalidInputError(
            f"{path}: design version {version!r}; this fabkit reads "
            f"version {DESIGN_VERSION} - run the stages again"
        )
    return doc


# --- checked sections ------------------------------------------------------------------


def _read_json(path: Path, what: str, *, missing: str, fix: str) -> Any:
    """A JSON file fabkit wrote; NaN and Infinity (never written) are refused too."""

    def constant(name: str) -> float:
        raise ValueError(f"{name} is not a number JSON allows (fabkit never writes it)")

    if not path.is_file():
        raise InvalidInputError(f"{path}: {missing}")
    try:
        return json.loads(path.read_text(encoding="utf-8"), parse_constant=constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InvalidInputError(
            f"{path}: not a JSON {what} file ({err}); {fix}"
        ) from None
    except ValueError as err:
        raise InvalidInputError(f"{path}: {err}; {fix}") from None


MAX_COORDINATE_MM = 1e7
"""Coordinates in a job file beyond this (10 km) are a damaged file, not a model."""


def checked_array(
    value: Any,
    columns: int,
    where: str,
    *,
    min_rows: int = 0,
    integer: bool = False,
    fix: str,
) -> np.ndarray:
    """``value`` as an (n, columns) array of finite numbers (n >= ``min_rows``).

    ``where`` names the file and field, ``fix`` says what to do; both go into the
    one-line error for anything else (a string, ragged rows, NaN, fractions where
    ``integer`` indices are needed).
    """

    def fail(what: str) -> InvalidInputError:
        return InvalidInputError(f"{where}: {what}; {fix}")

    if isinstance(value, str | bytes) or not isinstance(value, list | tuple):
        raise fail(
            f"expected a list of {columns}-number rows, got {type(value).__name__}"
        )
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise fail(f"expected a list of {columns}-number rows") from None
    if a.size == 0 and len(value) == 0:  # [[]] is one row of nothing, not none
        a = a.reshape(0, columns)
    if a.ndim != 2 or a.shape[1] != columns:
        raise fail(f"expected rows of {columns} numbers, got shape {a.shape}")
    if len(a) < min_rows:
        raise fail(f"{len(a)} rows; at least {min_rows} expected")
    bad = ~np.isfinite(a)
    if bad.any():
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        raise fail(f"row {row} holds {a[row].tolist()}: not a finite number")
    if not integer and (far := np.abs(a) > MAX_COORDINATE_MM).any():
        row = int(np.flatnonzero(far.any(axis=1))[0])
        raise fail(
            f"row {row} holds {a[row].tolist()}: beyond +-{MAX_COORDINATE_MM:g} mm, "
            "farther than any model fabkit makes"
        )
    if integer:
        if (a != np.round(a)).any() or (a < 0).any():
            row = int(np.flatnonzero(((a != np.round(a)) | (a < 0)).any(axis=1))[0])
            raise fail(f"row {row} holds {a[row].tolist()}: not vertex indices")
        return a.astype(np.int64)
    return a


def checked_polymesh(design: Mapping, path: Path) -> tuple[np.ndarray, list[list[int]]]:
    """The polymesh section's vertices (v, 3) and faces, checked (see module doc)."""
    fix = "run `fabkit tessellate` again"
    mesh = _section(design, "polymesh", path, fix)
    vertices = _rows(mesh, "polymesh", "vertices_mm", path, 3, fix, min_rows=4)
    faces = _key(mesh, "faces", path, "polymesh", fix)
    if not isinstance(faces, list) or len(faces) < 4:
        raise InvalidInputError(
            f"{path}: polymesh.faces: expected a list of at least 4 faces; {fix}"
        )
    out = []
    for n, face in enumerate(faces):
        ok = (
            isinstance(face, list)
            and len(face) >= 3
            and all(
                isinstance(v, int)
                and not isinstance(v, bool)
                and 0 <= v < len(vertices)
                for v in face
            )
        )
        if not ok:
            raise InvalidInputError(
                f"{path}: polymesh.faces[{n}] = {face!r}: expected 3 or more indices "
                f"of the {len(vertices)} vertices; {fix}"
            )
        out.append(list(face))
    return vertices, out


def checked_beams(
    design: Mapping, path: Path
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The beams section's v_minus, v_plus (v, 3) and edges (E, 2), checked."""
    fix = f"run `fabkit beams {path.parent}` again"
    beams = _section(design, "beams", path, fix)
    v_minus = _rows(beams, "beams", "v_minus_mm", path, 3, fix, min_rows=4)
    v_plus = _rows(beams, "beams", "v_plus_mm", path, 3, fix)
    if len(v_plus) != len(v_minus):
        raise InvalidInputError(
            f"{path}: beams: {len(v_minus)} v_minus_mm but {len(v_plus)} v_plus_mm "
            f"rows; {fix}"
        )
    edges = _rows(beams, "beams", "edges", path, 2, fix, min_rows=6, integer=True)
    out_of_range = np.flatnonzero((edges >= len(v_minus)).any(axis=1))
    if out_of_range.size or (edges[:, 0] == edges[:, 1]).any():
        row = (
            int(out_of_range[0])
            if out_of_range.size
            else int(np.flatnonzero(edges[:, 0] == edges[:, 1])[0])
        )
        raise InvalidInputError(
            f"{path}: beams.edges row {row} = {edges[row].tolist()}: expected two "
            f"different vertices of the {len(v_minus)}; {fix}"
        )
    return v_minus, v_plus, edges


def _section(doc: Mapping, name: str, path: Path, fix: str) -> Mapping:
    section = doc.get(name)
    if not isinstance(section, Mapping):
        raise InvalidInputError(
            f"{path}: the {name} section is "
            f"{'missing' if section is None else 'not an object'}; {fix}"
        )
    return section


def _rows(
    section: Mapping, name: str, key: str, path: Path, columns: int, fix: str, **kw
) -> np.ndarray:
    """``section[key]`` through :func:`checked_array`, named ``name.key``."""
    return checked_array(
        _key(section, key, path, name, fix),
        columns,
        f"{path}: {name}.{key}",
        fix=fix,
        **kw,
    )


def _key(section: Mapping, key: str, path: Path, name: str, fix: str) -> Any:
    if key not in section:
        raise InvalidInputError(f"{path}: {name}.{key} is missing; {fix}")
    return section[key]


def read_parts(path: Path, fix: str | None = None) -> dict[str, Any]:
    """Read ``parts.json`` and check every field the gcode and booklet stages use.

    ``fix`` ends every error (default: run ``fabkit parts DIR`` again).

    Raises
    ------
    InvalidInputError
        One line naming the file, the part or field, what is wrong and how to make
        the file again.
    """
    path = Path(path)
    fix = fix or f"run `fabkit parts {path.parent}` again"
    doc = _read_json(
        path,
        "parts",
        missing=f"not found; run `fabkit parts {path.parent}` first",
        fix=fix,
    )
    if (
        not isinstance(doc, dict)
        or doc.get("format") != PARTS_FORMAT
        or doc.get("version") != PARTS_VERSION
    ):
        got = (doc.get("format"), doc.get("version")) if isinstance(doc, dict) else None
        raise InvalidInputError(
            f"{path}: not a fabkit parts file of version {PARTS_VERSION} (format and "
            f"version {got!r}); {fix}"
        )
    material = _section(doc, "material", path, fix)
    if not isinstance(material.get("name"), str):
        raise InvalidInputError(f"{path}: material.name is missing; {fix}")
    _positive(material.get("thickness_mm"), f"{path}: material.thickness_mm", fix)
    size = material.get("sheet_mm")
    if not (isinstance(size, list) and len(size) == 2):
        raise InvalidInputError(
            f"{path}: material.sheet_mm = {size!r}: expected [width, height]; {fix}"
        )
    for n, v in enumerate(size):
        _positive(v, f"{path}: material.sheet_mm[{n}]", fix)
    sheets = doc.get("sheets")
    if not isinstance(sheets, list) or not sheets:
        raise InvalidInputError(f"{path}: sheets: expected a list of sheets; {fix}")
    parts = _entries(doc, "parts", path, fix)
    if not parts:
        raise InvalidInputError(f"{path}: parts: the list is empty; {fix}")
    seen = {part["id"] for part in parts}
    for part in parts:
        where = f"{path}: part {part['id']}"
        for key in ("kind", "label"):
            if not isinstance(part.get(key), str):
                raise InvalidInputError(f"{where}: {key} is missing; {fix}")
        outline = checked_array(
            part.get("outline_mm"), 2, f"{where}: outline_mm", min_rows=3, fix=fix
        )
        holes = checked_array(part.get("holes_mm"), 3, f"{where}: holes_mm", fix=fix)
        if (holes[:, 2] <= 0).any():
            raise InvalidInputError(f"{where}: holes_mm: a hole diameter <= 0; {fix}")
        strokes = part.get("engraving_mm")
        if not isinstance(strokes, list):
            raise InvalidInputError(f"{where}: engraving_mm: expected a list; {fix}")
        for k, stroke in enumerate(strokes):
            checked_array(stroke, 2, f"{where}: engraving_mm[{k}]", min_rows=2, fix=fix)
        checked_array(part.get("to_3d"), 4, f"{where}: to_3d", min_rows=4, fix=fix)
        sheet = part.get("sheet")
        if not (
            isinstance(sheet, int)
            and not isinstance(sheet, bool)
            and 1 <= sheet <= len(sheets)
        ):
            raise InvalidInputError(
                f"{where}: sheet = {sheet!r}: expected a sheet number 1 .. "
                f"{len(sheets)}; {fix}"
            )
        placement = part.get("placement")
        if not isinstance(placement, dict):
            raise InvalidInputError(f"{where}: placement is missing; {fix}")
        angle, x, y = (
            _finite(placement.get(key), f"{where}: placement.{key}", fix)
            for key in ("angle_deg", "x_mm", "y_mm")
        )
        on_sheet = Placement(part["id"], sheet - 1, angle, x, y).apply(outline)
        w, h = size
        if (on_sheet.min(axis=0) < -1e-6).any() or (
            on_sheet.max(axis=0) > np.array([w, h]) + 1e-6
        ).any():
            raise InvalidInputError(
                f"{where}: placement puts it outside its {w:g} x {h:g} mm sheet; {fix}"
            )
    _check_assembly(doc, path, seen, fix)
    _check_clashes(doc, path, seen, fix)
    return doc


def _check_clashes(doc: Mapping, path: Path, part_ids: set[str], fix: str) -> None:
    """The ``clashes`` list (beams too close; older files have none)."""
    clashes = doc.get("clashes", [])
    if not isinstance(clashes, list):
        raise InvalidInputError(f"{path}: clashes: expected a list; {fix}")
    for n, clash in enumerate(clashes):
        where = f"{path}: clashes[{n}]"
        pair = clash.get("beams") if isinstance(clash, dict) else None
        if not (
            isinstance(pair, list)
            and len(pair) == 2
            and all(_one_of(b, part_ids) for b in pair)
        ):
            raise InvalidInputError(f"{where}: beams: expected two beam ids; {fix}")
        _finite(clash.get("distance_mm"), f"{where}: distance_mm", fix)
        checked_array([clash.get("at_mm")], 3, f"{where}: at_mm", fix=fix)
        if clash.get("mesh_gap_mm") is not None:  # older files have none
            _finite(clash["mesh_gap_mm"], f"{where}: mesh_gap_mm", fix)
        if clash.get("cause") not in (None, "cell", "thin", "moved"):
            raise InvalidInputError(
                f"{where}: cause: expected cell, thin or moved, not "
                f"{clash['cause']!r}; {fix}"
            )


def _entries(doc: Mapping, name: str, path: Path, fix: str) -> list[dict]:
    """The list ``doc[name]`` of objects, each with a string ``id`` (unique)."""
    items = doc.get(name)
    if not isinstance(items, list):
        raise InvalidInputError(f"{path}: {name}: expected a list; {fix}")
    ids = set()
    for n, item in enumerate(items):
        if not isinstance(item, dict) or not isinstance(item.get("id"), str):
            raise InvalidInputError(
                f"{path}: {name}[{n}]: expected an object with a string id; {fix}"
            )
        if item["id"] in ids:
            raise InvalidInputError(
                f"{path}: {name}: the id {item['id']} appears twice; {fix}"
            )
        ids.add(item["id"])
    return items


def _one_of(value: Any, ids: set[str]) -> bool:
    return isinstance(value, str) and value in ids


def _check_assembly(doc: Mapping, path: Path, part_ids: set[str], fix: str) -> None:
    """Sheets, joints, beams and steps of a parts file, and that they agree.

    Every part is on the one sheet it says, every beam in one step that joins its own
    joints and touches what the steps before built, and the up vector is a direction.
    """
    up = doc.get("up")
    if not (
        isinstance(up, list)
        and len(up) == 3
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in up)
        and all(math.isfinite(v) for v in up)
        and any(v != 0 for v in up)
    ):
        raise InvalidInputError(
            f"{path}: up = {up!r}: expected three numbers, not all 0 (the assembly "
            f"order's up direction); {fix}"
        )
    sheet_of = {p["id"]: p.get("sheet") for p in doc["parts"]}
    on_sheets: dict[str, int] = {}
    for n, sheet in enumerate(doc["sheets"]):
        where = f"{path}: sheets[{n}]"
        if not isinstance(sheet, dict) or sheet.get("number") != n + 1:
            raise InvalidInputError(f"{where}: expected number {n + 1}; {fix}")
        listed = sheet.get("parts")
        if not isinstance(listed, list) or not all(
            _one_of(q, part_ids) for q in listed
        ):
            raise InvalidInputError(
                f"{where}: parts: expected a list of the file's part ids; {fix}"
            )
        _finite(sheet.get("utilisation", 0.0), f"{where}: utilisation", fix)
        for q in listed:
            if q in on_sheets or sheet_of[q] != n + 1:
                raise InvalidInputError(
                    f"{where}: parts: {q} is listed here, but the part says sheet "
                    f"{sheet_of[q]!r}"
                    + (
                        f" and sheet {on_sheets[q]} lists it too"
                        if q in on_sheets
                        else ""
                    )
                    + f"; {fix}"
                )
            on_sheets[q] = n + 1
    if missing := sorted(set(part_ids) - on_sheets.keys()):
        raise InvalidInputError(
            f"{path}: sheets: no sheet lists {', '.join(missing[:5])}; {fix}"
        )
    kinds = {p["id"]: p.get("kind") for p in doc["parts"]}
    joints = _entries(doc, "joints", path, fix)
    joint_ids = {j["id"] for j in joints}
    for j in joints:
        where = f"{path}: joint {j['id']}"
        checked_array([j.get("centre_mm")], 3, f"{where}: centre_mm", fix=fix)
        disk = j.get("disk")
        if disk is not None and not (_one_of(disk, part_ids) and kinds[disk] == "disk"):
            raise InvalidInputError(
                f"{where}: disk = {disk!r}: not a disk part of the file; {fix}"
            )
        if j.get("disk_side", "inside") not in ("inside", "outside"):
            raise InvalidInputError(
                f'{where}: disk_side = {j["disk_side"]!r}: expected "inside" or '
                f'"outside"; {fix}'
            )
        off = j.get("disk_off_ends_mm", 0.0)
        _finite(off, f"{where}: disk_off_ends_mm", fix)
        if off < 0:
            raise InvalidInputError(
                f"{where}: disk_off_ends_mm = {off!r}: expected 0 or more; {fix}"
            )
    beams = _entries(doc, "beams", path, fix)
    beam_ids = {b["id"] for b in beams}
    for b in beams:
        ends = b.get("joints")
        if b["id"] not in part_ids or not (
            isinstance(ends, list)
            and len(ends) == 2
            and all(_one_of(e, joint_ids) for e in ends)
        ):
            raise InvalidInputError(
                f"{path}: beam {b['id']}: expected a part of that id and joints = "
                f"[two joint ids of the file], got {ends!r}; {fix}"
            )
        if not isinstance(b.get("twisted", False), bool):
            raise InvalidInputError(
                f"{path}: beam {b['id']}: twisted = {b['twisted']!r}: expected true or "
                f"false; {fix}"
            )
    joints_of = {b["id"]: set(b["joints"]) for b in beams}
    steps = doc.get("steps")
    if not isinstance(steps, list):
        raise InvalidInputError(f"{path}: steps: expected a list; {fix}")
    for n, step in enumerate(steps):
        ok = (
            isinstance(step, dict)
            and step.get("step") == n + 1
            and _one_of(step.get("beam"), beam_ids)
            and _one_of(step.get("from"), joint_ids)
            and _one_of(step.get("to"), joint_ids)
        )
        if not ok:
            raise InvalidInputError(
                f"{path}: steps[{n}] = {step!r}: expected step {n + 1} with a beam "
                f"and two joints of the file; {fix}"
            )
    built: set[str] = set()
    reached: set[str] = set()
    for n, step in enumerate(steps):
        beam, ends = step["beam"], {step["from"], step["to"]}
        why = None
        if beam in built:
            why = f"{beam} is put on twice"
        elif ends != joints_of[beam]:
            why = f"{beam} joins {' and '.join(sorted(joints_of[beam]))}"
        elif n and step["from"] not in reached:
            why = f"{step['from']} is not reached by the steps before"
        if why is not None:
            raise InvalidInputError(f"{path}: steps[{n}] = {step!r}: {why}; {fix}")
        built.add(beam)
        reached |= ends
    if missing := sorted(set(beam_ids) - built):
        raise InvalidInputError(
            f"{path}: steps: no step puts on {', '.join(missing[:5])}"
            f"{' and more' if len(missing) > 5 else ''}; {fix}"
        )
    if not isinstance(doc.get("summary"), dict):
        raise InvalidInputError(f"{path}: summary: expected an object; {fix}")


def _finite(value: Any, where: str, fix: str) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
    ):
        raise InvalidInputError(f"{where} = {value!r}: expected a finite number; {fix}")
    return float(value)


def _positive(value: Any, where: str, fix: str) -> float:
    if _finite(value, where, fix) <= 0:
        raise InvalidInputError(f"{where} = {value!r}: expected a number > 0; {fix}")
    return float(value)
