"""The stages wired together, one function per CLI command.

Each function takes plain arguments, runs its stage on the values of the previous one
(read from ``DIR/design.json`` when it is not the first stage), and writes its
artifacts. Nothing is written unless the whole stage succeeded; ``design.json`` is
written last, so a later stage never trusts the output of a failed one.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fabkit import __version__
from fabkit.errors import (
    DesignError,
    InvalidInputError,
    ProfileError,
    counted,
    each_in_processes,
)

__all__ = ["BeamsReport", "TessellateReport", "beams", "tessellate"]

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


@dataclass(frozen=True, kw_only=True)
class TessellateReport:
    """What ``fabkit tessellate`` did, for the summary it prints."""

    source: str
    n_sites: int
    n_faces: int
    n_vertices: int
    n_edges: int
    valence_3: bool
    euler: int
    surface_euler: int
    genus: int
    energy_first: float
    energy_last: float
    iterations: int
    converged: bool
    attempts: int
    repairs: int
    split_corners: int
    triangles: int
    seconds: dict[str, float]
    files: tuple[Path, ...]
    surface_gap: dict | None = None
    """:func:`surface_gap_stats`: how far the surface is from the polygon mesh."""
    draw: Callable[[Path], None] | None = field(default=None, repr=False, compare=False)
    """Renders this tessellation's picture to a path given (``fabkit run`` draws a
    design made without it once it keeps that design)."""


def tessellate(
    mesh: Path | None,
    out_dir: Path,
    *,
    sites: int = 100,
    isotropy: float | None = None,
    seed: int = 0,
    size_mm: float = 500.0,
    up: str | None = None,
    progress: Progress | None = None,
    picture: bool = True,
) -> TessellateReport:
    """Load a surface, tessellate it, take the dual, write the artifacts.

    Writes ``out_dir/polymesh.obj``, ``out_dir/tessellation.png`` and
    ``out_dir/design.json`` (a new design: earlier sections are dropped, since they
    belong to another base mesh).
    """
    from fabkit.export.design import write_design
    from fabkit.export.obj import format_obj
    from fabkit.geometry.cvt import CVTOptions
    from fabkit.geometry.mesh import load_surface, mesh_digest
    from fabkit.geometry.polymesh import build_base_mesh

    _check_not_a_job_file(mesh, Path(out_dir))
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    surface = load_surface(mesh, size_mm=size_mm, up=up)
    seconds["load"] = time.perf_counter() - t0
    fields = {"n_sites": sites, "seed": seed}
    if isotropy is not None:
        fields["isotropy"] = isotropy
    options = CVTOptions(**fields)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InvalidInputError(f"-o {out_dir}: exists and is not a folder")

    base = build_base_mesh(surface, options, progress)
    seconds["tessellate"] = base.cvt_seconds
    seconds["dual"] = base.dual_seconds
    poly = base.mesh
    tess = base.tessellation

    out_dir.mkdir(parents=True, exist_ok=True)
    obj_path = out_dir / "polymesh.obj"
    png_path = out_dir / "tessellation.png"
    design_path = out_dir / "design.json"
    header = (
        f"fabkit {__version__}: valence-3 polygon mesh of {surface.name}, "
        f"{poly.n_faces} faces, {poly.n_vertices} vertices, mm, +Z up\n"
        "faces counter-clockwise seen from outside; face i is cell i"
    )
    obj_text = format_obj(poly.vertices, poly.faces, header)
    files = [obj_path]
    area, cell_sites = base.dual.cell_areas, base.dual.sites
    lo, hi = surface.bounds
    gap = surface_gap_stats(surface, poly)
    design = {
        "generator": f"fabkit {__version__}",
        "units": "mm",
        "source": {
            "file": surface.name,
            "path": None if mesh is None else str(Path(mesh).resolve()),
            # the later stages read the mesh again: a changed one is refused
            "blake2b": None if mesh is None else mesh_digest(mesh),
            "bundled": mesh is None,
            "size_mm": size_mm,
            "up": up,
            "transform": surface.transform.tolist(),
        },
        "surface": {
            "triangles": len(surface.faces),
            "vertices": len(surface.vertices),
            "genus": surface.genus,
            "euler_characteristic": surface.euler_characteristic,
            "area_mm2": surface.area,
            "bounds_mm": [lo.tolist(), hi.tolist()],
        },
        "tessellation": {
            "n_sites": sites,
            "seed": seed,
            "isotropy": options.isotropy,
            "attempts": base.attempts,
            "cells_tessellated": tess.n_sites,
            "iterations": tess.iterations,
            "converged": tess.converged,
            "subdivisions": tess.subdivisions,
            "triangles_used": len(tess.surface.faces),
            "energy": tess.energy.tolist(),
            "changed": tess.changed.tolist(),
            "sites_mm": np.round(cell_sites, 6).tolist(),
            "cell_area_mm2": np.round(area, 6).tolist(),
            "repairs": list(base.dual.repairs),
            "split_corners": base.dual.split_corners,
            # no timings: the same input and seed give the same design.json bytes
        },
        "polymesh": {
            "file": obj_path.name,
            "vertices_mm": np.round(poly.vertices, 6).tolist(),
            "faces": [f.tolist() for f in poly.faces],
            "checks": {
                "faces": poly.n_faces,
                "valence_3": bool((poly.valence == 3).all()),
                "closed": True,
                "euler_characteristic": poly.euler_characteristic,
            },
            "surface_gap_mm": gap,
        },
    }
    from fabkit.files import move_in, staging, write_atomic

    # the OBJ and the picture are made aside and moved in just before design.json:
    # an interrupted run left the new mesh's files beside the old design.json,
    # which the later stages read
    # the arrays the picture needs, not the tessellation's whole state: fabkit run
    # keeps a few designs' reports until it has its design (TessellateReport.draw)
    drawn_from = (
        tess.surface.vertices,
        tess.surface.faces,
        base.dual.face_cell,
        poly.vertices,
        poly.edges,
        f"{surface.name}: {poly.n_faces} faces, valence 3",
    )

    def draw(path: Path) -> None:
        from fabkit.export.pictures import render_tessellation

        vertices, faces, cells, poly_vertices, poly_edges, title = drawn_from
        render_tessellation(
            vertices,
            faces,
            cells,
            path,
            poly_vertices=poly_vertices,
            poly_edges=poly_edges,
            title=title,
        )

    with staging(out_dir, ".tessellate-") as staged:
        write_atomic(staged / obj_path.name, obj_text.encode("utf-8"))
        if picture:
            t1 = time.perf_counter()
            draw(staged / png_path.name)
            seconds["picture"] = time.perf_counter() - t1
            files.append(png_path)
        else:  # an old mesh's picture would pass for this one's
            png_path.unlink(missing_ok=True)
        _drop_downstream(out_dir, "tessellate")  # beams, parts, booklet of an old mesh
        move_in(staged, out_dir)
        write_design(design_path, design, extend=False)
    files.append(design_path)
    return TessellateReport(
        source=surface.name,
        n_sites=sites,
        n_faces=poly.n_faces,
        n_vertices=poly.n_vertices,
        n_edges=len(poly.edges),
        valence_3=bool((poly.valence == 3).all()),
        euler=poly.euler_characteristic,
        surface_euler=surface.euler_characteristic,
        genus=surface.genus,
        energy_first=float(tess.energy[0]),
        energy_last=float(tess.energy[-1]),
        iterations=tess.iterations,
        converged=tess.converged,
        attempts=base.attempts,
        repairs=len(base.dual.repairs),
        split_corners=base.dual.split_corners,
        triangles=len(tess.surface.faces),
        seconds=seconds,
        files=tuple(files),
        surface_gap=gap,
        draw=draw,
    )


#: A polygon mesh farther than this share of the model's size from 1 % of the surface
#: does not follow the model (a handful of cells on a flat plate can give a small
#: tetrahedron in its middle: 70 %); the tessellation warns. Measured at k = 100,
#: 500 mm: bunny 8.5 %, armadillo 7.6 %, Spot 5.3 %, hand 3.3 % (thin ears and
#: fingers make the max alone 11-15 %).
GAP_WARNING = 0.2


def gap_warning(gap: dict) -> str | None:
    """One line for a polygon mesh that does not follow its model, else None.

    ``gap`` is :func:`surface_gap_stats`' figures; the limit :data:`GAP_WARNING`.
    """
    if gap.get("share", 0.0) <= GAP_WARNING:
        return None
    return (
        f"1 % of the surface is more than {gap['p99']:.0f} mm "
        f"({100 * gap['share']:.0f} % of the size) from the polygon mesh: it does not "
        "follow the model; use more --sites"
    )


def surface_gap_stats(surface, poly) -> dict:
    """How far the input surface is from the polygon mesh: max, 99th percentile, mm.

    Measured from the surface's vertices (at most 20,000, evenly picked) to the
    mesh's faces; ``share`` is the 99th percentile over the model's longest side
    (the max alone is a thin ear or finger the cells cut across).
    """
    from fabkit.geometry.clearance import surface_gap

    points = np.asarray(surface.vertices, float)
    if len(points) > 20_000:
        points = points[np.linspace(0, len(points) - 1, 20_000).astype(np.int64)]
    gap = surface_gap(points, poly.vertices, poly.faces)
    p99 = float(np.percentile(gap, 99))
    size = float(np.ptp(np.asarray(surface.vertices), axis=0).max()) or 1.0
    return {
        "max": round(float(gap.max()), 3),
        "p99": round(p99, 3),
        "share": round(p99 / size, 4),
    }


@dataclass(frozen=True, kw_only=True)
class BeamsReport:
    """What ``fabkit beams`` did, for the summary it prints."""

    beams: int
    report: dict
    files: tuple[Path, ...]
    draw: Callable[[Path], None] | None = field(default=None, repr=False, compare=False)
    """Renders these beams' picture to a path given (see TessellateReport.draw)."""


def beam_options(
    size_mm: float,
    *,
    keep_clear: bool = True,
    thickness_mm: float = 6.0,
    **options: Any,
):
    """:class:`~fabkit.geometry.beams.BeamOptions` for a model ``size_mm`` long, checked.

    ``options`` are the keyword arguments of :func:`beams` that are BeamOptions
    fields; with ``keep_clear`` beams that share no joint are kept ``thickness_mm``
    apart where lowering them allows. Beams as high as half the model, or a least
    length as long, cannot follow its surface; both are refused here, before a stage
    removes anything.
    """
    from fabkit.geometry.beams import BeamOptions

    options["clearance_mm"] = thickness_mm if keep_clear else 0.0
    options["thickness_mm"] = thickness_mm
    if "heights_mm" in options:
        options["heights_mm"] = tuple(options["heights_mm"])
    checked = BeamOptions(**options)
    tallest = max(checked.heights_mm or (checked.height_mm,))
    if tallest >= 0.5 * size_mm:
        raise InvalidInputError(
            f"{'--heights' if checked.heights_mm else '--height'} {tallest:g}: beams at "
            "least half as high as the model "
            f"({size_mm:g} mm) cannot follow its surface; use lower beams or a larger "
            "--size"
        )
    if checked.min_length_mm >= 0.5 * size_mm:
        raise InvalidInputError(
            f"--min-length {checked.min_length_mm:g}: beams at least half as long as "
            f"the model ({size_mm:g} mm) cannot follow its surface; use a shorter "
            "least length or a larger --size"
        )
    return checked


def _asked_heights(options) -> str:
    """The heights option as the user gave it: --heights 30,40 or --height 40."""
    if options.heights_mm:
        return "--heights " + ",".join(f"{h:g}" for h in options.heights_mm)
    return f"--height {options.height_mm:g}"


IN_LINE_DEG = 0.01
"""Beams closer than this at a joint, seen along its normal edge, are in line: the joint
cylinder that held them would be metres wide (3 mm of plywood at 0.01 degrees: 34 m)."""

FEW_SITES = 12
"""Fewer cells than this cannot follow a model: the cell-size refusal then asks for a
larger model rather than fewer sites (a 500 x 5 mm rod was told to use 6 sites, and
the polygon mesh of 6 covered half its length)."""
CELL_SIDE_FLOOR = 0.6
"""Cells whose mean side is below this share of the least beam length cannot be cut.

Measured on the bundled Spot at 500 mm with 35 mm least length: 200 cells (sides
30.5 mm, 0.87 of it) are cut; 300 (24.9 mm, 0.71) and 400 (21.6 mm) leave beams too
short for their tie holes between the joint cylinders. Below 0.6 no seed helps.
"""


def check_cell_size(
    mesh: Path | None,
    *,
    sites: int,
    size_mm: float,
    up: str | None,
    min_length_mm: float,
) -> None:
    """Refuse a cell count that leaves the beams too short, before anything is made.

    The mean cell of ``sites`` cells on the model's area, taken as a regular hexagon,
    has sides s = sqrt(2 A / (3 sqrt 3 k)); beams run along the sides, and joint
    cylinders at both ends trim them, so with s below
    :data:`CELL_SIDE_FLOOR` times ``min_length_mm`` no design of this model can be cut
    (``fabkit run`` would tessellate and build beams for three seeds first).
    """
    from fabkit.geometry.mesh import load_surface

    area = load_surface(mesh, size_mm=size_mm, up=up).area
    side = math.sqrt(2.0 * area / (3.0 * math.sqrt(3.0) * sites))
    floor = CELL_SIDE_FLOOR * min_length_mm
    if side < floor:
        most = int(2.0 * area / (3.0 * math.sqrt(3.0) * floor**2))
        # the cells grow with the model: this size gives them the least side
        larger = math.ceil(size_mm * floor / side / 10.0) * 10.0
        fewer = (
            f"use at most {most} sites (a bound: well below it designs are cut more "
            "often), "
            if most >= FEW_SITES
            else ""  # too few cells to follow any shape: only a larger model helps
        )
        raise InvalidInputError(
            f"--sites {sites}: cells about {side:.0f} mm a side on this model at "
            f"{size_mm:g} mm, too small for beams at least {min_length_mm:g} mm long "
            f"(--min-length) once the joints trim them; {fewer}a larger --size (at "
            f"least {larger:g} mm for {sites} sites) or a smaller --min-length"
        )


def check_thickness(surface, options, size_mm: float) -> None:
    """Refuse beams higher than the model is thick, before anything is made.

    Beams stand inwards from the surface by their height; where the model's
    bounding box is thinner than that along one axis (a plate, a relief), the beams
    of its two faces pass through each other all over it, and no tessellation
    helps (a 100 x 100 x 0.5 plate: 193 pairs, and ``run`` went on to cut them).
    """
    lo, hi = surface.bounds
    extent = hi - lo
    thinnest = float(extent.min())
    tallest = max(options.heights_mm or (options.height_mm,))
    if tallest >= thinnest:
        flag = "--heights" if options.heights_mm else "--height"
        larger = math.ceil(size_mm * tallest / thinnest / 10.0 + 1) * 10.0
        box = " x ".join(f"{v:.4g}" for v in extent)
        raise InvalidInputError(
            f"{flag} {tallest:g}: beams higher than the model is thick ({thinnest:.1f} "
            f"mm at its thinnest, a box of {box} mm at --size {size_mm:g}): the beams "
            "of its two faces would pass through each other everywhere; use lower "
            f"beams (well under {thinnest / 2:.1f} mm) or a larger --size (more than "
            f"{larger:g} mm)"
        )


def design_options(
    mesh: Path | None, *, sites: int, size_mm: float, up: str | None, **beam_kw: Any
):
    """Check the options of a design from a mesh before anything is made.

    The beam options (:func:`beam_options`) and the cell count against the least
    beam length (:func:`check_cell_size`); returns the checked BeamOptions.
    """
    from fabkit.geometry.mesh import load_surface

    options = beam_options(size_mm, **beam_kw)
    check_thickness(load_surface(mesh, size_mm=size_mm, up=up), options, size_mm)
    check_cell_size(
        mesh,
        sites=sites,
        size_mm=size_mm,
        up=up,
        min_length_mm=options.min_length_mm,
    )
    return options


def beams(
    out_dir: Path,
    *,
    height_mm: float = 40.0,
    height_tol_mm: float = 2.0,
    heights_mm: tuple[float, ...] = (),
    min_length_mm: float = 35.0,
    min_joint_angle_deg: float = 40.0,
    parallel: bool = False,
    normals: str = "polygon",
    thickness_mm: float = 6.0,
    keep_clear: bool = True,
    hold_apart: bool = True,
    progress: Progress | None = None,
    picture: bool = True,
) -> BeamsReport:
    """Optimise the beams of the polygon mesh in ``out_dir/design.json``.

    With ``hold_apart`` (the default) the polish holds beams with no joint in common
    a ``thickness_mm`` apart, heights giving way where they must
    (:attr:`~fabkit.geometry.beams.BeamOptions.hold_apart`).
    With ``keep_clear``, beams that share no joint are kept ``thickness_mm`` apart
    where lowering them at their joints allows it
    (:func:`~fabkit.geometry.beams.keep_clear`).

    Writes ``beams.obj`` (one quad per beam: v_i^-, v_i^+, v_j^+, v_j^-),
    ``beams.glb`` (the beams as slabs ``thickness_mm`` thick, for any glTF viewer),
    ``beams.png``, ``beams-report.json`` and a ``beams`` section in ``design.json``.
    """
    import json

    from fabkit.export.design import checked_polymesh, read_design, write_design
    from fabkit.export.obj import format_obj
    from fabkit.files import move_in, staging, write_atomic
    from fabkit.geometry.beams import optimize, smallest_joint_angles
    from fabkit.geometry.clearance import beam_clashes, clash_causes
    from fabkit.geometry.joints import trimmed_quads
    from fabkit.geometry.mesh import load_surface
    from fabkit.geometry.polymesh import PolyMesh, polymesh_problems

    out_dir = Path(out_dir)
    design_path = out_dir / "design.json"
    design = read_design(design_path)
    if "polymesh" not in design:
        raise InvalidInputError(
            f"{design_path}: no polymesh section; run `fabkit "
            f"tessellate -o {out_dir}` first"
        )
    # every input is checked before anything of the old design goes
    if not (math.isfinite(thickness_mm) and thickness_mm > 0):
        raise InvalidInputError(
            f"--thickness {thickness_mm:g}: must be a length > 0 mm (the material's)"
        )
    vertices, faces = checked_polymesh(design, design_path)
    src_path, size_mm = design_source(design, design_path)
    options = beam_options(
        size_mm,
        height_mm=height_mm,
        height_tol_mm=height_tol_mm,
        heights_mm=tuple(heights_mm),
        min_length_mm=min_length_mm,
        min_joint_angle_deg=min_joint_angle_deg,
        parallel=parallel,
        normals=normals,
        keep_clear=keep_clear,
        hold_apart=hold_apart,
        thickness_mm=thickness_mm,
    )
    surface = load_surface(src_path, size_mm=size_mm, up=design["source"].get("up"))
    check_thickness(surface, options, size_mm)
    _drop_downstream(out_dir, "beams")  # parts, sheets and booklet of old beams
    poly = PolyMesh.from_faces(vertices, faces)
    problems = polymesh_problems(poly, euler=surface.euler_characteristic)
    if problems:
        raise InvalidInputError(
            f"{design_path}: the polymesh is not a valid valence-3 "
            f"mesh ({problems[0]}); run `fabkit tessellate` again"
        )
    result = optimize(poly, surface, options, progress)
    quads = result.quads
    report = result.report
    if not report["solver"]["finish_converged"]:
        # the quads are not planar: every later figure and part would be of beams
        # that cannot be cut flat (a DesignError, so `fabkit run` tries another seed)
        worst = report["planarity_mm"]["max"]
        raise DesignError(
            f"{design_path}: the beams could not be made planar (worst quad "
            f"{worst:.2g} mm off its plane on {len(report['unmet']['planarity'])} "
            f"beams) with {_asked_heights(options)} +- {options.height_tol_mm:g} mm: "
            "lower the beams (--height), or use fewer --sites or a larger --size"
        )
    angles = smallest_joint_angles(result.v_minus, result.v_plus, result.edges)
    in_line = np.flatnonzero(angles < IN_LINE_DEG)
    if len(in_line):
        # no cylinder joins two beams in line (the parts stage refuses such a design,
        # after its work): a DesignError, so that `fabkit run` tries another seed now
        v = int(in_line[np.argmin(angles[in_line])])
        raise DesignError(
            f"{design_path}: two beams at joint {v} (a polygon-mesh vertex; "
            f"{counted(len(in_line), 'joint')} in all) lie in line, {angles[v]:.2g} "
            "degrees apart seen along its normal edge: no joint cylinder can hold them; "
            "tessellate again with another --seed, or use fewer --sites"
        )
    # the parts stage names these by beam id; said here too, where --keep-clear and
    # --height are still cheap to change, and measured the same way: on the beams
    # trimmed at the cylinders their joints need (the default radius policy)
    trimmed = trimmed_quads(
        quads, result.v_minus, result.v_plus, result.edges, thickness_mm
    )
    found = beam_clashes(trimmed, result.edges, thickness_mm)
    gaps, causes = clash_causes(
        [c.beams for c in found],
        result.edges,
        vertices,
        faces,
        options.lowest_height_mm,
    )
    report["clashes"] = [
        {
            "beams": list(c.beams),
            "distance_mm": c.distance_mm,
            "at_mm": list(c.at_mm),
            "mesh_gap_mm": float(gap),
            "cause": cause,
        }
        for c, gap, cause in zip(found, gaps, causes, strict=True)
    ]
    obj_faces = [np.arange(4 * e, 4 * e + 4) for e in range(len(quads))]
    header = (
        f"fabkit {__version__}: {len(quads)} beam quads of {surface.name}, mm; "
        "corners v_i^-, v_i^+, v_j^+, v_j^- (each quad planar; v_j^- and v_j^+ "
        "swapped on the twisted beams listed in beams-report.json)"
    )
    obj_path = out_dir / "beams.obj"
    report_path = out_dir / "beams-report.json"
    from fabkit.export.beams import render_beams, write_beams_glb

    glb_path = out_dir / "beams.glb"
    png_path = out_dir / "beams.png"
    cuttable = np.setdiff1d(np.arange(len(quads)), report["unmet"]["simple"])
    if not len(cuttable):
        raise InvalidInputError(
            f"{design_path}: no beam came out as a simple quad (all {len(quads)} "
            "cross themselves); try lower beams (--height) or fewer sites"
        )
    if len(cuttable) < len(quads):
        log.warning(
            "%d beams are not simple quads and are left out of beams.glb and "
            "beams.png (see beams-report.json)",
            len(quads) - len(cuttable),
        )
    files = [obj_path, glb_path]
    stock = (
        f"{', '.join(f'{h:g}' for h in heights_mm)} mm stock heights"
        if heights_mm
        else f"{height_mm:g} mm high"
    )

    drawn_from = (
        quads[cuttable],
        surface.vertices,
        surface.faces,
        f"{surface.name}: {len(quads)} beams, {stock}",
    )  # the arrays the picture needs (see the tessellation's)

    def draw(path: Path) -> None:
        drawn, vertices, faces, title = drawn_from
        render_beams(
            path,
            drawn,
            thickness_mm,
            surface_vertices=vertices,
            surface_faces=faces,
            title=title,
        )

    # every file is made aside and moved in just before design.json: an interrupted
    # run left the new beams.obj and beams.glb beside the old report and design,
    # and the parts stage made parts of the old beams under the new files' names
    with staging(out_dir, ".beams-") as staged:
        write_atomic(
            staged / obj_path.name,
            format_obj(quads.reshape(-1, 3), obj_faces, header, decimals=9).encode(),
        )
        write_beams_glb(staged / glb_path.name, quads[cuttable], thickness_mm)
        if picture:
            draw(staged / png_path.name)
            files.append(png_path)
        else:  # the old beams' picture would pass for these
            png_path.unlink(missing_ok=True)
        write_atomic(
            staged / report_path.name, (json.dumps(report, indent=1) + "\n").encode()
        )
        move_in(staged, out_dir)
        write_design(
            design_path,
            {
                "beams": {
                    "options": {
                        "height_mm": height_mm,
                        "height_tol_mm": height_tol_mm,
                        "heights_mm": list(heights_mm),
                        "min_length_mm": options.min_length_mm,
                        "min_joint_angle_deg": min_joint_angle_deg,
                        "parallel": parallel,
                        "normals": normals,
                        "clearance_mm": options.clearance_mm,
                        "hold_apart": hold_apart,
                    },
                    "edges": result.edges.tolist(),
                    "twisted": np.flatnonzero(result.twisted).tolist(),
                    "v_minus_mm": np.round(result.v_minus, 9).tolist(),
                    "v_plus_mm": np.round(result.v_plus, 9).tolist(),
                    "thickness_mm": thickness_mm,
                    "report_file": report_path.name,
                    "file": obj_path.name,
                }
            },
        )
    return BeamsReport(
        beams=len(quads),
        report=report,
        files=(*files, report_path, design_path),
        draw=draw,
    )


STAGE_OUTPUTS = {
    "beams": ("beams.obj", "beams.glb", "beams.png", "beams-report.json"),
    "parts": (
        "parts.json",
        "parts.glb",
        "sheets/sheet-*.dxf",
        "sheets/sheet-*.svg",
        "sheets/sheet-*.png",
    ),
    "gcode": ("sheets/sheet-*.nc", "sheets/*-toolpath.png", "sheets/programs.json"),
    "booklet": ("assembly.pdf",),
}
"""What each stage writes into a job folder (glob patterns); tessellate's files are
never removed by another stage, nor is anything else (``fabkit send``'s logs
``sheets/sheet-NN.log.jsonl``, an operator's notes)."""
STAGE_NAMES = {
    "beams": r"beams\.obj|beams\.glb|beams\.png|beams-report\.json",
    "parts": r"parts\.json|parts\.glb|sheets/sheet-\d{2,}\.(dxf|svg|png)",
    "gcode": r"sheets/sheet-\d{2,}(-engrave)?\.nc|sheets/sheet-\d{2,}-toolpath\.png"
    r"|sheets/programs\.json",
    "booklet": r"assembly\.pdf",
}
"""The exact names each stage writes (``STAGE_OUTPUTS``' globs also match a user's
``sheets/sheet-01-edited.nc``, which must not be removed)."""
READS = {"beams": "tessellate", "parts": "beams", "gcode": "parts", "booklet": "parts"}
"""The stage whose output each stage is made from."""
FINISHED_MARK = "report.md"
"""Written last by ``fabkit run``: removed whenever any stage changes the folder."""


TESSELLATE_OUTPUTS = ("polymesh.obj", "tessellation.png", "design.json")
"""What the tessellate stage writes into a job folder."""


def _check_not_a_job_file(mesh: Path | None, out_dir: Path) -> None:
    """Refuse a mesh that is one of the files the job in ``out_dir`` writes or removes.

    ``fabkit tessellate JOB/polymesh.obj -o JOB`` replaced the very file it read, and
    the design then named the new one as its source.
    """
    if mesh is None:
        return
    import fnmatch

    try:
        inside = Path(mesh).resolve().relative_to(out_dir.resolve()).as_posix()
    except ValueError:
        return  # not in the job folder
    patterns = [*TESSELLATE_OUTPUTS, *(p for ps in STAGE_OUTPUTS.values() for p in ps)]
    if any(fnmatch.fnmatchcase(inside, pattern) for pattern in patterns):
        raise InvalidInputError(
            f"{mesh}: the mesh is the job's own {inside}, which the stages write "
            f"over or remove; copy it out of {out_dir} first, or write the job "
            "elsewhere (-o)"
        )


def _replace_keeping_the_rest(new: Path, folder: Path) -> None:
    """Put the folder ``new`` in the place of ``folder``, with what else ``folder`` held.

    The stages' own old files are gone by then (:func:`_drop_downstream`); what is
    left (``fabkit send``'s job logs, an operator's notes) moves into the new folder.
    """
    if folder.is_dir() and not folder.is_symlink():
        for entry in list(folder.iterdir()):
            target = new / entry.name
            if not target.exists():
                entry.replace(target)
            elif entry.is_file() or entry.is_symlink():  # the new one of that name wins
                entry.unlink()
            else:
                raise InvalidInputError(
                    f"{entry}: a folder where fabkit writes a file of the job; move it "
                    "out of the way (fabkit deletes no folder)"
                )
        folder.rmdir()
    new.replace(folder)


def later_stages(stage: str) -> list[str]:
    """Every stage made, directly or not, from ``stage``'s output, in run order."""
    later: list[str] = []
    for name, source in READS.items():  # in run order: a source comes before
        if source == stage or source in later:
            later.append(name)
    return later


def _drop_downstream(out_dir: Path, stage: str, *, own: bool = False) -> None:
    """Remove what later stages made from ``stage``'s old output, so none outlives it.

    With ``own`` the stage's own old output goes too (a stage that writes its files
    afresh rather than over the old ones). The finished-job mark always goes. Only
    files go: a folder where fabkit writes a file (a folder named ``assembly.pdf``)
    is refused rather than deleted with what it holds.
    """
    out_dir = Path(out_dir)
    stages = ([stage] if own else []) + later_stages(stage)
    import re

    found = [
        path
        for name in stages
        for pattern in STAGE_OUTPUTS.get(name, ())
        for path in out_dir.glob(pattern)
        if re.fullmatch(STAGE_NAMES[name], path.relative_to(out_dir).as_posix())
    ]
    if folders := [p for p in found if p.is_dir() and not p.is_symlink()]:
        raise InvalidInputError(
            f"{folders[0]}: a folder where fabkit writes a file of the job; move it "
            "out of the way (fabkit deletes no folder)"
        )
    (out_dir / FINISHED_MARK).unlink(missing_ok=True)
    for path in found:
        path.unlink(missing_ok=True)
    for folder in {p.parent for p in found} - {out_dir}:  # sheets/, if nothing is left
        with contextlib.suppress(OSError):
            folder.rmdir()


def thickness_note(design: Mapping[str, Any], material: Any, remedy: str) -> str | None:
    """The note when ``design``'s beams were made for another material thickness.

    The beams stage holds beams apart, and keeps them clear, by the thickness it was
    given; parts cut from other stock pass closer than that, or further apart than
    needed. ``remedy``: how to make the beams again. None when they agree (or the
    design does not say).
    """
    made_for = (design.get("beams") or {}).get("thickness_mm")
    if not isinstance(made_for, int | float) or isinstance(made_for, bool):
        return None
    if abs(float(made_for) - material.thickness) <= 1e-9:
        return None
    return (
        f"the beams in design.json were made for {made_for:g} mm material (held "
        f"apart by that much); the parts are cut from {material.thickness:g} mm "
        f"{material.name}: {remedy}"
    )


@dataclass(frozen=True, kw_only=True)
class PartsReport:
    """What ``fabkit parts`` did, for the summary it prints."""

    beams: int
    disks: int
    sheets: int
    lower_bound: int
    lower_bound_spacing: int
    utilisation: float
    per_sheet: tuple[float, ...]
    material: str
    files: tuple[Path, ...]
    clashes: tuple[Mapping[str, Any], ...] = ()
    """Beams closer than the material thickness away from their joints (see
    :func:`~fabkit.fab.parts.beam_clashes_of`): parts.json's ``clashes`` entries."""
    kept_clear: bool = False
    """The beams were built with ``--keep-clear``."""
    held_apart: bool = False
    """The beams were built with ``--hold-apart``."""
    tie_holes: Mapping[str, Any] | None = None
    """parts.json's summary of where the tie holes went (:func:`tie_hole_summary`)."""
    disks_left_out: tuple[Mapping[str, Any], ...] = ()
    """parts.json's ``disks_left_out``: disks with no place clear of other parts."""
    disk_clashes: tuple[tuple[str, str], ...] = ()
    """parts.json's ``disk_clashes``: (disk, part) pairs that overlap, in 3D."""
    thickness_note: str | None = None
    """:func:`thickness_note`: the beams were made for another material thickness."""
    unlabelled_note: str | None = None
    """:func:`unlabelled_line`: the parts with no room for even their id."""
    legibility_note: str | None = None
    """:func:`~fabkit.fab.material.legibility_note` on the labels made: how many are
    too small for the strokes the material's profile engraves them with."""


def clearance_line(clear: Mapping[str, Any]) -> str:
    """One line on what the beams stage did to keep beams apart (beams-report.json)."""
    n = len(clear["joints_lowered"])
    found = clear["pairs_found"]
    text = (
        f"clearance {clear['clearance_mm']:g} mm: "
        f"{counted(found, 'pair') if found else 'no pair'} of beams with no joint in "
        f"common came closer"
    )
    if n:
        text += (
            f"; lowered {len(clear['beams_lowered'])} beams at {n} joints (lowest end "
            f"{clear['lowest_lowered_end_mm']:.1f} mm)"
        )
    if clear["pairs_left"]:
        text += (
            f"; {counted(clear['pairs_left'], 'pair')} left (beams-report.json: "
            "clearance)"
        )
    return text


def given_up_note(beams_report: Mapping[str, Any], name: str) -> str:
    """The note on beams that miss the ``name`` bound: ends given up to hold apart.

    How many of their ends the polish gave up to hold beams apart ("" for none).
    """
    held = beams_report.get("hold_apart")
    n = held.get("height_ends_given_up", 0) if isinstance(held, Mapping) else 0
    # a hand-edited report may hold anything here: a count or nothing said
    if name != "height" or isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        return ""
    return (
        f" ({counted(n, 'beam end')} given up to hold beams apart; --no-hold-apart "
        "keeps the heights and lets beams pass through each other)"
    )


def clash_warning(
    clashes: Sequence[Mapping[str, Any]],
    kept_clear: bool = False,
    listed: str = "parts.json",
    held_apart: bool = False,
    pair: str = "{}-{}",
) -> str:
    """One line about beams that pass through each other, for the summary and report.

    ``clashes`` are the entries of parts.json's (or beams-report.json's) ``clashes``,
    closest first: ``beams``, ``distance_mm``, ``at_mm`` and ``cause``
    (:func:`~fabkit.geometry.clearance.clash_causes`). The causes are counted, each
    with what helps against it (an entry without one, from an older file, counts as
    a thin model). ``kept_clear`` / ``held_apart``: the beams were built with
    ``--keep-clear`` / ``--hold-apart`` (else it is suggested); ``listed``: the file
    that lists every pair; ``pair``: how the two beams are named.
    """
    from fabkit.geometry.clearance import CLASH_CAUSES

    def where(c: Mapping[str, Any]) -> str:
        x, y, z = c["at_mm"]
        at = f"{x:.0f},{y:.0f},{z:.0f}"
        return f"{pair.format(*c['beams'])} ({c['distance_mm']:.1f} mm at {at})"

    shown = ", ".join(where(c) for c in clashes[:3])
    counts = collections.Counter(
        c.get("cause") if c.get("cause") in CLASH_CAUSES else "thin" for c in clashes
    )
    helps = {
        "cell": "use fewer --sites, lower beams (--height) or a larger --size",
        "thin": "use lower beams (--height), a larger --size"
        + (
            ""
            if kept_clear
            else ", or the default --keep-clear instead of --no-keep-clear (lowers "
            "them at their joints)"
        ),
        "moved": "it shifts joints to lengthen edges shorter than --min-length and to "
        "open narrow joint angles, which folds the structure where the cells are "
        "small for the least length; use "
        + (
            ""
            if held_apart
            else "the default --hold-apart instead of --no-hold-apart (more heights "
            "may miss their bounds), "
        )
        + "fewer --sites or a larger --size",
    }
    causes = [
        f"{counts[name]} {CLASH_CAUSES[name]}: {helps[name]}"
        for name in ("moved", "cell", "thin")
        if counts[name]
    ]
    return (
        f"{counted(len(clashes), 'pair')} of beams "
        f"{'passes' if len(clashes) == 1 else 'pass'} through each other or "
        f"{'comes' if len(clashes) == 1 else 'come'} closer than the material's "
        f"thickness away from their joints ({shown}"
        f"{', ...' if len(clashes) > 3 else ''}): {'; '.join(causes)} ({listed} lists "
        "every pair under clashes)"
    )


HOLE_OFF_MM = 1.0
"""A tie hole this much nearer to or farther from its end than the profile's
``tie_hole_from_end_mm`` counts as moved (a slanted end moves one by less)."""


def tie_hole_summary(beams_doc: list[dict], from_end: float) -> dict:
    """How many beams have their tie holes where the profile asks, for parts.json.

    ``moved`` lists the others, shortest first: (beam id, length mm, layout).
    """
    moved = [
        b
        for b in beams_doc
        if b["tie_holes"]["layout"] != "along"
        or any(abs(d - from_end) > HOLE_OFF_MM for d in b["tie_holes"]["from_end_mm"])
    ]
    moved.sort(key=lambda b: b["length_mm"])
    return {
        "from_end_mm": from_end,
        "beams": len(beams_doc),
        "as_asked": len(beams_doc) - len(moved),
        "across": sum(b["tie_holes"]["layout"] == "across" for b in moved),
        "moved": [[b["id"], b["length_mm"], b["tie_holes"]["layout"]] for b in moved],
    }


def tie_holes_warn(holes: Mapping[str, Any]) -> bool:
    """More than half the beams have their tie holes elsewhere than the profile says."""
    return 2 * len(holes["moved"]) > holes["beams"]


def disk_lines(left_out, clashes) -> list[str]:
    """What to say of the disks left out and of any that overlap a part.

    From parts.json's ``disks_left_out`` and ``disk_clashes``; nothing when all fit.
    """
    from fabkit.fab.disks import DISK_GAP_MAX

    lines = []
    if left_out:
        first = left_out[0]
        lines.append(
            f"{counted(len(left_out), 'joint')} without a support disk "
            f"({', '.join(d['joint'] for d in left_out[:6])}"
            f"{', ...' if len(left_out) > 6 else ''}): no room for one within "
            f"{DISK_GAP_MAX:g} mm of the ends on either side, clear of the other "
            "parts and with its ties' paths clear (at "
            f"{first['joint']}, {', '.join(first['in_the_way'][:4])} in the way); "
            "they are tied without one, as with --no-disks (parts.json: "
            "disks_left_out)"
        )
    if clashes:
        hit = sorted({p[0] for p in clashes}, key=lambda d: int(d[1:]))
        lines.append(
            f"{counted(len(hit), 'support disk')} cannot be put on as designed: "
            f"another joint's beam or disk reaches into {'it' if len(hit) == 1 else 'them'} "
            f"({', '.join(f'{a}-{b}' for a, b in clashes[:4])}"
            f"{', ...' if len(clashes) > 4 else ''}; parts.json lists every pair under "
            "disk_clashes); this is a bug - please report it with design.json"
        )
    return lines


def unlabelled_line(parts_doc: Mapping[str, Any]) -> str | None:
    """What to say of the parts cut without a label, or None when every part has one.

    From parts.json's ``unlabelled`` (each part's id, sheet and size) and the cap
    height, clearance and profile its ``material`` records.
    """
    from fabkit.config import is_bundled

    bare = parts_doc.get("unlabelled") or []
    if not bare:
        return None
    mat = parts_doc.get("material") or {}
    cap, clear = mat.get("label_min_cap_mm"), mat.get("label_clearance_mm")
    at = f" at {cap:g} mm cap height" if isinstance(cap, int | float) else ""
    keep = f" {clear:g} mm" if isinstance(clear, int | float) else ""
    where = profile = mat.get("profile")
    if not isinstance(profile, str):
        where = "the material profile"
    elif is_bundled(profile, "profiles"):
        where = f"a copy of {profile} (given with --material FILE.toml)"
    first = bare[0]
    if len(bare) == 1:
        w, h = first["size_mm"]
        narrowest = first.get("narrowest_mm")
        across = (
            f", {narrowest:.1f} mm across at its narrowest"
            if isinstance(narrowest, int | float)
            else ""
        )
        what = (
            f"{first['part']} ({w:.1f} x {h:.1f} mm{across}, sheet {first['sheet']}) "
            "has no room for even its id"
        )
        then = (
            "it is cut without a label; write its id on it as it comes off the sheet "
            f"(sheets/sheet-{first['sheet']:02d}.png and the booklet's sheet map show "
            "where it lies)"
        )
    else:
        shown = ", ".join(f"{b['part']} on sheet {b['sheet']}" for b in bare[:6])
        what = (
            f"{len(bare)} parts have no room for even their ids ({shown}"
            f"{', ...' if len(bare) > 6 else ''})"
        )
        then = (
            "they are cut without a label; write each id on its part as it comes off "
            "the sheet (sheets/sheet-NN.png and the booklet's sheet maps show where "
            "each lies)"
        )
    return (
        f"{what}{at},{keep} clear of the edges and tie holes: {then}, or make room: "
        "higher beams (--height), another --seed, or a lower label_min_cap_height_mm "
        f"or label_clearance_mm in {where} (parts.json: unlabelled)"
    )


def tie_hole_line(holes: Mapping[str, Any]) -> str | None:
    """One line on the beams whose tie holes are not where the profile asks, or None.

    It is a warning (the profile's distance suits few of this design's beams) when
    more than half of them are moved; else a note for the summary and the report.
    """
    moved = holes["moved"]
    if not moved:
        return None
    asked, n = holes["from_end_mm"], len(moved)
    shown = ", ".join(f"{b} {length:.0f} mm long" for b, length, _ in moved[:3])
    across = holes["across"]
    text = (
        f"{counted(n, 'beam')} of {holes['beams']} {'is' if n == 1 else 'are'} too "
        f"short for tie holes {asked:g} mm from {'its' if n == 1 else 'their'} ends "
        f"(tie_hole_from_end_mm): {n - across} with the holes nearer the ends, "
        f"{across} with them one above the other at the middle ({shown}"
        f"{', ...' if n > 3 else ''}; parts.json lists them under summary, tie_holes)"
    )
    if tie_holes_warn(holes):
        text += (
            f"; the profile's {asked:g} mm suits few of these beams: a smaller "
            "tie_hole_from_end_mm keeps the holes where it says"
        )
    return text


def kept_clear(design: Mapping) -> bool:
    """Whether the beams in ``design`` were built with ``--keep-clear``."""
    options = design.get("beams", {}).get("options", {})
    value = options.get("clearance_mm", 0) if isinstance(options, Mapping) else 0
    return isinstance(value, (int, float)) and value > 0


def held_apart(design: Mapping) -> bool:
    """Whether the beams in ``design`` were built with ``--hold-apart``."""
    options = design.get("beams", {}).get("options", {})
    return isinstance(options, Mapping) and options.get("hold_apart") is True


def _clash_entries(clashes, info, edges, design: Mapping, design_path: Path) -> list:
    """parts.json's ``clashes``: each pair (a, b, distance, where) with its cause.

    The polygon-mesh gap and cause come from
    :func:`~fabkit.geometry.clearance.clash_causes`; a design without its polygon
    mesh or beam height has neither (None).
    """
    from fabkit.export.design import checked_polymesh
    from fabkit.geometry.clearance import clash_causes

    height = beam_height(design)
    gaps, causes = [None] * len(clashes), [None] * len(clashes)
    if clashes and "polymesh" in design and height is not None:
        vertices, faces = checked_polymesh(design, design_path)
        pairs = [(info[a].edge, info[b].edge) for a, b, *_ in clashes]
        found, causes = clash_causes(pairs, edges, vertices, faces, height)
        gaps = [round(float(g), 3) for g in found]
    return [
        {
            "beams": [a, b],
            "distance_mm": round(d, 3),
            "at_mm": np.round(np.asarray(at, float), 6).tolist(),
            "mesh_gap_mm": gap,
            "cause": cause,
        }
        for (a, b, d, at), gap, cause in zip(clashes, gaps, causes, strict=True)
    ]


def beam_height(design: Mapping) -> float | None:
    """The beam height the design's beams were built for (the lowest stock one), mm."""
    options = design.get("beams", {}).get("options", {})
    stock = options.get("heights_mm") or []
    height = min(stock) if stock else options.get("height_mm")
    return float(height) if isinstance(height, (int, float)) else None


def _beam_design(out_dir: Path) -> tuple[Path, tuple[np.ndarray, ...], dict]:
    """design.json's path, its checked beams (v_minus, v_plus, edges), the design."""
    from fabkit.export.design import checked_beams, read_design

    design_path = Path(out_dir) / "design.json"
    design = read_design(design_path)
    if "beams" not in design:
        raise InvalidInputError(
            f"{design_path}: no beams section; run `fabkit beams {out_dir}` first"
        )
    return design_path, checked_beams(design, design_path), design


def model_axis(design: Mapping, axis: str, path: Path) -> np.ndarray:
    """``axis`` (+X ... -Z) of the model file, as a unit vector in the design's frame.

    The design stands on the up axis its tessellation was given (+Z in its frame);
    ``--up +Y`` of a model tessellated with ``--up +Y`` is that same +Z. A design
    without a recorded transform takes the axis as it is.

    Raises
    ------
    InvalidInputError
        When design.json (``path``) records a transform that is no rotation and
        scale: the axis cannot be found in the design.
    """
    from fabkit.geometry.mesh import parse_axis

    vec = parse_axis(axis)
    transform = design.get("source", {}).get("transform")
    if transform is None:
        return vec
    try:
        rotation = np.asarray(transform, float)[:3, :3]
        turned = rotation @ vec
    except (TypeError, ValueError, IndexError):
        turned = np.full(3, np.nan)
    norm = float(np.linalg.norm(turned))
    if not (np.isfinite(norm) and norm > 0):
        raise InvalidInputError(
            f"{path}: source.transform is not a 4 x 4 matrix of a rotation and scale, "
            f"so --up {axis} cannot be found in the design; run `fabkit tessellate` "
            "again, or leave --up out to build along the design's +Z"
        )
    return turned / norm


def nested_material(doc: dict, parts_path: Path):
    """The material profile the parts in ``doc`` (a read ``parts.json``) were nested for.

    The file they were nested with, where ``parts.json`` names one and it is still
    there: a copy of a bundled profile, edited (another tool, say), may keep the
    bundled name, which would load the bundled file instead. Else the profile of
    that name (a ``parts.json`` of an earlier fabkit names no file).

    Raises
    ------
    ProfileError
        If the file named is gone, or no profile has the name.
    """
    from fabkit.fab.material import load_material

    made_for = doc["material"]
    profile = made_for.get("profile")
    if isinstance(profile, str) and profile:
        if not Path(profile).is_file():
            raise ProfileError(
                f"{parts_path}: material.profile {profile}: the profile the parts were "
                f"nested with is not there; put it back, or give --material"
            )
        return load_material(Path(profile))
    try:
        return load_material(made_for["name"])
    except ProfileError as err:
        raise ProfileError(
            f"{parts_path}: material.name {made_for['name']!r} (the profile it was "
            f"nested for): {err}; or give --material"
        ) from None


def _check_spacing(mat, made_for: dict, parts_path: Path, out_dir: Path) -> None:
    """The parts were nested far enough apart for ``mat``'s tool or kerf."""
    from fabkit.fab.material import MIN_CLEARANCE_MM, cut_width, least_spacing

    width = cut_width(mat)
    need = least_spacing(mat.process, width)
    nested = made_for.get("spacing_mm")
    if isinstance(nested, int | float) and nested < need - 1e-9:
        what = "tool" if mat.router is not None else "kerf"
        raise InvalidInputError(
            f"{parts_path}: the parts were nested {nested:g} mm apart; {mat.name}'s "
            f"{width:g} mm {what} needs {need:g} mm (two cuts and "
            f"{MIN_CLEARANCE_MM[mat.process]:g} mm between them); run `fabkit parts "
            f"{out_dir}` with this material first"
        )


def design_source(design: dict, path: Path) -> tuple[Path | None, float]:
    """The mesh a design was made from (None: the bundled one) and its size, mm."""
    src = design.get("source")
    fix = "tessellate again"
    if not isinstance(src, dict):
        raise InvalidInputError(f"{path}: the source section is missing; {fix}")
    size = src.get("size_mm")
    if (
        isinstance(size, bool)
        or not isinstance(size, int | float)
        or not (math.isfinite(size) and size > 0)
    ):
        raise InvalidInputError(
            f"{path}: source.size_mm = {size!r}: expected a length > 0 mm; {fix}"
        )
    up = src.get("up")
    if up is not None and not isinstance(up, str):
        raise InvalidInputError(
            f'{path}: source.up = {up!r}: expected an axis such as "+Z"; {fix}'
        )
    if src.get("bundled"):
        return None, float(size)
    mesh = src.get("path")
    if not isinstance(mesh, str):
        raise InvalidInputError(f"{path}: source.path is missing; {fix}")
    if not Path(mesh).is_file():
        raise InvalidInputError(
            f"{path}: source.path {mesh}: the mesh this design was tessellated from is "
            "not there; put it back, or tessellate again"
        )
    digest = src.get("blake2b")
    if digest is not None:
        from fabkit.geometry.mesh import mesh_digest

        if mesh_digest(mesh) != digest:
            raise InvalidInputError(
                f"{path}: source.path {mesh}: the mesh has changed since this design "
                "was tessellated from it (its contents differ); tessellate again, or "
                "put back the mesh it was made from"
            )
    return Path(mesh), float(size)


def _disk_place(disk, s, v: int) -> dict[str, Any]:
    """Where joint v's support disk lies, for parts.json; nothing without one.

    On which side of the joint (inside: under the v^- ends, outside: over the v^+
    ends) and how far off its beams' ends, mm.
    """
    if disk is None:
        return {}
    off = float((disk.to_3d[:3, 3] - s.centre[v]) @ s.axis[v])
    gap = abs(off) - 0.5 * float(s.height[v]) - 0.5 * s.thickness
    return {
        "disk_side": "outside" if off > 0 else "inside",
        "disk_off_ends_mm": round(max(gap, 0.0), 3),
    }


def _joints(v_minus, v_plus, edges, mat, radius_policy="per-joint", up=None):
    """The assembly order (and so the ids) and the joint structure of a beam mesh."""
    from fabkit.geometry.assembly import assembly_order
    from fabkit.geometry.joints import JointOptions, structure

    order = assembly_order(0.5 * (v_minus + v_plus), edges, up)
    s = structure(
        v_minus,
        v_plus,
        edges,
        JointOptions(
            thickness_mm=mat.thickness,
            radius_policy=radius_policy,
            stock_radii_mm=mat.stock_radii,
        ),
        order.joint_id,
        order.beam_id,
    )
    return order, s


def _sheet_file_names(k: int, picture: bool) -> list[str]:
    """The cut plan's files of sheet ``k`` (from 0): DXF, SVG and, with a picture, PNG."""
    stem = f"sheet-{k + 1:02d}"
    return [f"{stem}.dxf", f"{stem}.svg"] + ([f"{stem}.png"] if picture else [])


def _sheet_files(k: int, folder: Path, layout, parts: dict, groove_mm: float | None):
    """Write sheet ``k``'s cut plan into ``folder``: DXF, SVG and (groove given) PNG.

    ``parts``: the parts on the sheet, by id; ``groove_mm``: how wide the engraving
    is drawn in the picture (None: no picture).
    """
    from fabkit.export.sheets import render_sheet_png, write_sheet_dxf, write_sheet_svg

    names = _sheet_file_names(k, groove_mm is not None)
    write_sheet_dxf(folder / names[0], layout, k, parts)
    write_sheet_svg(folder / names[1], layout, k, parts)
    if groove_mm is not None:
        render_sheet_png(folder / names[2], layout, k, parts, groove_mm=groove_mm)


def parts(
    out_dir: Path,
    *,
    material: str = "plywood-6mm",
    radius_policy: str = "per-joint",
    nesting: str = "default",
    up: str | None = None,
    disks: bool = True,
    nesting_effort: float = 1.0,
    keep_grain: bool | None = None,
    picture: bool = True,
    progress: Progress | None = None,
    jobs: int | None = None,
) -> PartsReport:
    """Joints, assembly ids, flat parts, nesting and cut plans from ``design.json``.

    ``keep_grain`` (default: the material profile's ``keep_grain``) nests every part
    with its x axis along the sheet's x axis, turned by 0° or 180° only. The default
    nesting packs its candidates in ``jobs`` processes (default: one per core); the
    layout does not depend on how many.

    Writes ``parts.json`` and ``sheets/sheet-NN.dxf``, ``.svg`` and ``.png``. The old
    ``parts.json``, ``sheets/``, booklet and ``report.md`` stay until everything new
    has been built and checked; then they go and the new ones appear, ``parts.json``
    last, so a failed run leaves the last good run (or nothing a later stage would
    take for its result).
    """
    import json

    from fabkit.errors import SolverError
    from fabkit.export.beams import write_parts_glb
    from fabkit.fab.layout import SheetSpec
    from fabkit.fab.material import engrave_width, legibility_note, load_material
    from fabkit.fab.nest import CANDIDATES, lower_bound, nest, utilisation
    from fabkit.fab.parts import (
        beam_clashes_of,
        disk_clashes_of,
        make_parts,
        narrowest_width,
        part_checks,
    )
    from fabkit.files import staging, write_atomic
    from fabkit.geometry.joints import joint_checks
    from fabkit.geometry.mesh import parse_axis

    out_dir = Path(out_dir)
    design_path, (v_minus, v_plus, edges), design = _beam_design(out_dir)
    clear = kept_clear(design)
    mat = load_material(material)
    # the model file's axis; by default the up its tessellation stood it on
    up_vec = parse_axis("+Z") if up is None else model_axis(design, up, design_path)
    parts_path = out_dir / "parts.json"
    sheets_dir = out_dir / "sheets"
    if sheets_dir.is_symlink() or (sheets_dir.exists() and not sheets_dir.is_dir()):
        # the new sheets/ is renamed into place, which a link or a file refuses only
        # after the last run's parts, sheets and booklet are gone
        raise InvalidInputError(
            f"{sheets_dir}: not a folder of its own (a link or a file); the parts "
            "stage replaces sheets/ as a whole: move it out of the way"
        )

    order, s = _joints(v_minus, v_plus, edges, mat, radius_policy, up_vec)
    jc = joint_checks(s)
    jid, bid = order.joint_id, order.beam_id
    broken = [(v, e) for v, e, _ in jc["overlaps"]] + jc["off_cylinder"]
    if radius_policy == "per-joint":
        broken += jc["not_touching"]
    if broken:
        v, e = broken[0]
        raise SolverError(
            f"joint {jid[v]}: beam {bid[e]} overlaps a neighbour or misses the joint "
            f"cylinder ({len(broken)} such joints); this is a bug - please report it "
            "with design.json"
        )
    part_list, info, left_out = make_parts(
        s, order, mat, disks=disks, workers=_workers(len(edges), jobs)
    )
    disk_joints = {f"D{n + 1}": int(v) for n, v in enumerate(order.joint_order)}
    no_disk = {d.disk for d in left_out}
    pc = part_checks(
        part_list, s, info, mat.label_clearance, disk_joints if disks else None
    )
    bad = [(k, ids) for k, ids in pc.items() if ids]
    if bad:
        k, ids = bad[0]
        raise SolverError(
            f"parts check {k!r} fails for {', '.join(ids[:5])}: if {design_path} was "
            f"edited by hand, run `fabkit beams {out_dir}` again; if not, this is a bug "
            "- please report it with design.json"
        )
    # beams that pass through each other away from their joints: where the model is
    # thinner than about twice the beam height, or folds inwards
    clashes = _clash_entries(
        beam_clashes_of(part_list, info, mat.thickness),
        info,
        edges,
        design,
        design_path,
    )
    disk_clashes = (
        [
            list(pair)
            for pair in disk_clashes_of(part_list, info, disk_joints, mat.thickness)
        ]
        if disks
        else []
    )
    sheet = SheetSpec(mat.sheet_width, mat.sheet_height, mat.sheet_margin)
    outlines = {p.id: p.outline for p in part_list}
    grain = mat.keep_grain if keep_grain is None else keep_grain
    layout = nest(
        outlines,
        sheet,
        mat.spacing,
        method=nesting,
        effort=nesting_effort,
        grain=grain,
        workers=_workers(CANDIDATES, jobs) if nesting == "default" else 1,
    )
    by_id = {p.id: p for p in part_list}
    place = {pl.part: pl for pl in layout.placements}

    sheet_docs = []
    # made aside; on success the folder itself becomes sheets/ (with what else
    # sheets/ held), else it goes
    with staging(out_dir, ".sheets-") as tmp:
        tasks = []
        for k in range(layout.n_sheets):
            on = layout.on_sheet(k)
            tasks.append(
                (
                    k,
                    tmp,
                    layout,
                    {p.part: by_id[p.part] for p in on},
                    engrave_width(mat) if picture else None,
                )
            )
            sheet_docs.append(
                {
                    "number": k + 1,
                    "files": [f"sheets/{n}" for n in _sheet_file_names(k, picture)],
                    "parts": [p.part for p in on],
                    "utilisation": sum(by_id[p.part].area for p in on)
                    / sheet.usable_area,
                }
            )
        for done, _ in enumerate(
            each_in_processes(
                _sheet_files,
                tasks,
                _workers(len(tasks), jobs),
                lambda k: (
                    f"the worker drawing sheet {k + 1}'s cut plan was stopped by the "
                    "system (out of memory?); run fabkit parts with --jobs 1"
                ),
            )
        ):
            if progress:
                progress(done + 1, layout.n_sheets)
        # only now, with every part made, checked and nested, do the old parts,
        # sheets and booklet go: a design that cannot be cut keeps the last good run
        _drop_downstream(out_dir, "parts", own=True)
        _replace_keeping_the_rest(tmp, sheets_dir)
    files = sorted(sheets_dir.iterdir())
    # every part in place (the support disks where they go): for any glTF viewer
    write_parts_glb(out_dir / "parts.glb", part_list, mat.thickness)
    files.append(out_dir / "parts.glb")

    def rounded(a):
        return np.round(np.asarray(a, float), 6).tolist()

    joints_doc = []
    for n, v in enumerate(order.joint_order):
        v = int(v)
        joints_doc.append(
            {
                "id": jid[v],
                "vertex": v,
                "centre_mm": rounded(s.centre[v]),
                "axis": rounded(s.axis[v]),
                "radius_mm": float(s.radius[v]),
                "radius_needed_mm": float(s.radius_needed[v]),
                "height_mm": float(s.height[v]),
                "disk": f"D{n + 1}" if disks and f"D{n + 1}" not in no_disk else None,
                **_disk_place(by_id.get(f"D{n + 1}"), s, v),
            }
        )
    steps, beams_doc = [], []
    for step, e in enumerate(order.beam_order):
        e = int(e)
        beam = info[bid[e]]
        frm = int(order.beam_from[step])
        to = int(edges[e, 1] if edges[e, 0] == frm else edges[e, 0])
        steps.append(
            {
                "step": step + 1,
                "beam": bid[e],
                "from": jid[frm],
                "to": jid[to],
            }
        )
        beams_doc.append(
            {
                "id": bid[e],
                "edge": e,
                "joints": [jid[beam.left], jid[beam.right]],
                "twisted": beam.twisted,
                "length_mm": round(beam.length, 3),
                "tie_holes": {
                    "layout": beam.hole_layout,
                    "from_end_mm": [round(d, 3) for d in beam.hole_from_end],
                },
            }
        )
    parts_doc = []
    for p in part_list:
        pl = place[p.id]
        parts_doc.append(
            {
                "id": p.id,
                "kind": p.kind,
                "label": p.label,
                "label_cap_mm": round(p.label_cap_height, 3),
                "outline_mm": rounded(p.outline),
                "holes_mm": [[h.x, h.y, h.diameter] for h in p.holes],
                "engraving_mm": [rounded(st) for st in p.engraving],
                # its rotation is unitless: 1e-6 there was 1.2e-4 mm at a beam's end
                "to_3d": np.round(np.asarray(p.to_3d, float), 12).tolist(),
                "area_mm2": p.area,
                "sheet": pl.sheet + 1,
                "placement": {"angle_deg": pl.angle_deg, "x_mm": pl.x, "y_mm": pl.y},
            }
        )
    unlabelled = [
        {
            "part": p.id,
            "sheet": place[p.id].sheet + 1,
            "size_mm": [round(float(w), 3) for w in np.ptp(p.outline, axis=0)],
            "narrowest_mm": round(narrowest_width(p.outline), 3),
        }
        for p in part_list
        if not p.label
    ]
    total = sum(p.area for p in part_list)
    lb = lower_bound(outlines, sheet)
    lb_spacing = lower_bound(outlines, sheet, mat.spacing)
    util = utilisation(layout, outlines)
    doc = {
        "format": "fabkit-parts",
        "version": 1,
        "design": design_path.name,
        "material": {
            "name": mat.name,
            "process": mat.process,
            "thickness_mm": mat.thickness,
            "sheet_mm": [mat.sheet_width, mat.sheet_height],
            "margin_mm": mat.sheet_margin,
            "spacing_mm": mat.spacing,
            "tie_hole_diameter_mm": mat.tie_hole_diameter,
            # how the support disks were shaped (a profile may be edited later)
            "disk_shape": mat.disk_shape,
            "disk_margin_mm": mat.disk_margin,
            # what a label had to reach to be engraved (unlabelled_line)
            "label_min_cap_mm": mat.label_min_cap_height,
            "label_clearance_mm": mat.label_clearance,
            # the file itself: a copy of a bundled profile may keep its name
            "profile": str(Path(mat.path).resolve()),
        },
        "up": rounded(up_vec),
        "radius_policy": radius_policy,
        "nesting": nesting,
        "keep_grain": grain,
        "joints": joints_doc,
        "beams": beams_doc,
        "steps": steps,
        "parts": parts_doc,
        "sheets": sheet_docs,
        "summary": {
            "beams": len(beams_doc),
            "joints": len(joints_doc),
            "disks": len(part_list) - len(beams_doc),
            "sheets": layout.n_sheets,
            "lower_bound": lb,
            "lower_bound_with_spacing": lb_spacing,
            "utilisation": util,
            "part_area_mm2": total,
            "cable_ties": 2 * len(beams_doc),
            "tie_holes": tie_hole_summary(beams_doc, mat.tie_hole_from_end),
            "radius_mm": [float(s.radius.min()), float(s.radius.max())],
            "clashes": len(clashes),
            "disk_clashes": len(disk_clashes),
            "disks_left_out": len(left_out),
            "unlabelled": len(unlabelled),
        },
        "clashes": clashes,
        "disk_clashes": disk_clashes,
        "disks_left_out": [
            {"disk": d.disk, "joint": jid[d.joint], "in_the_way": list(d.blocked_by)}
            for d in left_out
        ],
        # parts with no room for even their id: cut without a label
        "unlabelled": unlabelled,
        "checks": {
            "joints": {
                "overlaps": len(jc["overlaps"]),
                "off_cylinder": len(jc["off_cylinder"]),
                "smallest_angle_pair_gap_max_mm": float(jc["smallest_gap_mm"].max()),
            },
            "parts": {k: len(v) for k, v in pc.items()},
        },
    }
    write_atomic(parts_path, (json.dumps(doc, indent=1) + "\n").encode())
    return PartsReport(
        beams=len(beams_doc),
        disks=len(part_list) - len(beams_doc),
        sheets=layout.n_sheets,
        lower_bound=lb,
        lower_bound_spacing=lb_spacing,
        utilisation=util,
        per_sheet=tuple(d["utilisation"] for d in sheet_docs),
        material=mat.name,
        files=(*files, parts_path),
        clashes=tuple(clashes),
        kept_clear=clear,
        held_apart=held_apart(design),
        tie_holes=doc["summary"]["tie_holes"],
        disks_left_out=tuple(doc["disks_left_out"]),
        disk_clashes=tuple(tuple(p) for p in disk_clashes),
        thickness_note=thickness_note(
            design,
            mat,
            f"run `fabkit beams {out_dir} --thickness {mat.thickness:g}` to make the "
            "beams for it",
        ),
        legibility_note=legibility_note(
            mat, [p.label_cap_height for p in part_list if p.label]
        ),
        unlabelled_note=unlabelled_line(doc),
    )


@dataclass(frozen=True, kw_only=True)
class BookletReport:
    """What ``fabkit booklet`` did."""

    path: Path
    pages: int
    steps: int
    parts: int
    paper: str


def booklet(
    out_dir: Path, *, paper: str | None = None, progress: Progress | None = None
) -> BookletReport:
    """The assembly booklet ``DIR/assembly.pdf`` from ``parts.json`` and ``design.json``.

    ``paper`` None: the paper this job's booklet was last made on (design.json keeps
    it under ``booklet``), else A4. The PDF is written beside its final name and
    renamed over it only when complete, so a failed run leaves no partial booklet
    (and removes a stale one first).
    """
    from fabkit.export.booklet import PAPERS, load_job, write_booklet
    from fabkit.export.design import read_design, read_parts, write_design
    from fabkit.files import write_atomically

    out_dir = Path(out_dir)
    target = out_dir / "assembly.pdf"
    parts_path = out_dir / "parts.json"
    # an old booklet must not outlive a failed run, nor the finished job's report
    _drop_downstream(out_dir, "booklet", own=True)
    parts_doc = read_parts(parts_path)
    design = read_design(out_dir / "design.json")
    last = (design.get("booklet") or {}).get("paper")
    if paper is None:
        paper = last if last in PAPERS else "a4"
    job = load_job(parts_doc, design, str(parts_path))
    plans = []
    write_atomically(
        target,
        lambda temporary: plans.append(write_booklet(temporary, job, paper, progress)),
    )
    (plan,) = plans
    if last != paper.lower():  # remembered for the next run without --paper
        write_design(out_dir / "design.json", {"booklet": {"paper": paper.lower()}})
    return BookletReport(
        path=target,
        pages=plan.total,
        steps=len(job.steps),
        parts=len(job.parts),
        paper=paper.lower(),
    )


def simulate_program(
    program: Path,
    *,
    machine: str | Path = "generic-router-800",
    laser_mode: bool | None = None,
    work_origin: tuple[float, float, float] | None = None,
    work_offsets: dict[int, tuple[float, float, float]] | None = None,
    start: tuple[float, float, float] | None = None,
    preview: Path | None = None,
):
    """Dry-run a G-code file on a machine profile (``fabkit simulate``).

    ``work_offsets`` gives G55-G59 (keys 550..590) their zeros, machine mm; ``start``
    is the machine position the program starts from (default machine zero). A start
    outside the machine's travel is refused: no controller can be there.

    Returns the :class:`~fabkit.gcode.simulate.Simulation`; writes ``preview`` (PNG)
    when asked, also when the program has errors (the picture helps find them).
    """
    from fabkit.gcode.machine import load_machine
    from fabkit.gcode.simulate import simulate, stock_work_zero
    from fabkit.gcode.source import read_program

    program = Path(program)
    text = read_program(program)
    m = load_machine(machine)
    if work_origin is None:  # a router program's Z0 is on its stock, if it says so
        work_origin = stock_work_zero(text, m)
    if start is not None:
        low, high = m.machine_bounds
        outside = [
            f"{axis} {v:g} not in {lo:g} .. {hi:g}"
            for axis, v, lo, hi in zip("XYZ", start, low, high, strict=True)
            if not lo - 1e-6 <= v <= hi + 1e-6
        ]
        if outside:
            raise InvalidInputError(
                f"--start {','.join(f'{v:g}' for v in start)}: outside the travel of "
                f"{m.name} ({'; '.join(outside)} mm, machine coordinates); give the "
                "machine position (MPos) the controller reports"
            )
    sim = simulate(
        text,
        m,
        laser_mode=laser_mode,
        work_offset=work_origin,
        work_offsets=work_offsets,
        start=start,
    )
    if preview is not None:
        from fabkit.gcode.preview import render_preview

        shift = np.asarray(sim.work_offset, float)
        low, high = (np.asarray(b, float) for b in m.machine_bounds)
        render_preview(preview, sim, (low - shift, high - shift), title=program.name)
    return sim


@dataclass(frozen=True, kw_only=True)
class SheetProgram:
    """One sheet's program as ``fabkit gcode`` wrote and checked it."""

    path: Path
    lines: int
    time_s: float
    cut_mm: float
    rapid_mm: float
    travel_mm: float
    plain_travel_mm: float
    worst_mm: float | None
    warnings: tuple[str, ...]
    engrave_path: Path | None = None
    """The sheet's engraving program, run first with the engraving tool, when the
    material engraves with a tool of its own (``[router] engrave_tool_diameter_mm``)."""
    engrave_lines: int = 0
    engrave_time_s: float = 0.0
    engrave_cut_mm: float = 0.0
    engrave_rapid_mm: float = 0.0
    operator_notes: tuple[str, ...] = ()
    """What the programs ask the operator to do before they run (air on by hand)."""


def sheet_parts_of(doc: dict) -> dict[int, list]:
    """Sheet number (1-based) -> its parts, in sheet coordinates.

    ``doc`` is a parsed ``parts.json``; the parts are
    :class:`~fabkit.fab.cam.SheetPart` s.
    """
    from fabkit.fab.cam import SheetPart
    from fabkit.fab.layout import Placement

    by_sheet: dict[int, list] = {}
    for p in doc["parts"]:
        at = p["placement"]
        placement = Placement(
            p["id"], int(p["sheet"]) - 1, at["angle_deg"], at["x_mm"], at["y_mm"]
        )

        def put(points, placement=placement):
            return placement.apply(np.asarray(points, float).reshape(-1, 2))

        holes = tuple((*put([[hx, hy]])[0], d) for hx, hy, d in p["holes_mm"])
        part = SheetPart(
            p["id"],
            put(p["outline_mm"]),
            tuple((float(x), float(y), float(d)) for x, y, d in holes),
            tuple(put(st) for st in p["engraving_mm"]),
        )
        by_sheet.setdefault(int(p["sheet"]), []).append(part)
    return by_sheet


def _workers(tasks: int, jobs: int | None) -> int:
    """How many processes to use for ``tasks`` independent tasks."""
    import os

    if jobs is None:
        try:
            jobs = len(os.sched_getaffinity(0))
        except AttributeError:  # not on Linux
            jobs = os.cpu_count() or 1
    return max(1, min(int(jobs), tasks))


def check_machine_material(m, mat, nested: Path | None = None) -> None:
    """Refuse a machine and a material that cannot make a job together.

    ``nested``: the parts.json whose material ``mat`` is (not a --material given),
    for the message.

    Raises
    ------
    InvalidInputError
        If a laser material meets a router (or the other way round), a laser
        material tuned for a laser more than :data:`LASER_POWER_RATIO` times
        stronger or weaker than the machine's (both profiles giving the power), or
        the material's sheet does not fit the machine's work area.
    """
    if m.is_laser != (mat.process == "laser"):
        kind = "laser" if m.is_laser else "router"
        if nested is not None:
            raise InvalidInputError(
                f"{nested} was nested for {mat.name}, a {mat.process} material, but "
                f"{m.name} is a {m.kind}: nest the parts for a {kind} material first "
                f"(fabkit parts {nested.parent} --material NAME), or choose a "
                f"{mat.process} --machine"
            )
        raise InvalidInputError(
            f"--material {mat.name} is a {mat.process} profile but {m.name} is a "
            f"{m.kind}; choose a {kind} material"
        )
    _check_laser_power(m, mat)
    low, high = (np.asarray(b, float) for b in m.work_bounds)

    def fits(along_x: float, along_y: float) -> bool:
        return (
            bool(np.all(low[:2] <= 1e-9)) and high[0] >= along_x and high[1] >= along_y
        )

    if not fits(mat.sheet_width, mat.sheet_height):
        turned = fits(mat.sheet_height, mat.sheet_width)
        raise InvalidInputError(
            f"--machine {m.name}: a {mat.sheet_width:g} x {mat.sheet_height:g} mm sheet "
            f"does not fit its work area X {low[0]:g} .. {high[0]:g}, Y {low[1]:g} .. "
            f"{high[1]:g} mm (from its G54 origin); "
            + (
                f"turned it fits: swap [sheet] width_mm and height_mm in {mat.path} "
                "(width_mm lies along X)"
                if turned
                else "use a smaller sheet or another machine"
            )
        )
    _check_reach(m, mat)


LASER_POWER_RATIO = 2.0
"""How much stronger or weaker than the one a material was tuned for a laser may be:
power is a share of the machine's full power, so a 10 W diode's 100 % at 5 mm/s is
six times too much on a 60 W tube (charring, flare-ups), and a tube's 65 % too little
on a diode (nothing cut through)."""


def _check_laser_power(m, mat) -> None:
    """A laser material tuned for another laser's power is refused."""
    from fabkit.fab.material import key_at

    tuned = mat.laser.laser_power_w if mat.laser is not None else None
    has = m.laser.power_w if m.laser is not None else None
    if tuned is None or has is None:
        return
    if max(tuned, has) <= LASER_POWER_RATIO * min(tuned, has):
        return
    stronger = "more" if has > tuned else "less"
    fitting = _bundled_for_power(has)
    choose = (
        f"choose one tuned for it ({', '.join(fitting)})"
        if fitting
        else "choose a material tuned for this laser"
    )
    raise InvalidInputError(
        f"{key_at(mat, 'laser', 'laser_power_w')} = {tuned:g}: {mat.name}'s power and "
        f"speeds are for a {tuned:g} W laser, and {m.name} has {has:g} W, "
        f"{max(tuned, has) / min(tuned, has):.1f} times {stronger} ("
        + (
            "overburnt edges, flare-ups"
            if has > tuned
            else "cuts that do not go through"
        )
        + f"): {choose}, or a copy of this profile with its [laser] power and speeds "
        f"set for {has:g} W"
    )


def _bundled_for_power(power_w: float) -> list[str]:
    """The bundled laser materials tuned near ``power_w``."""
    from fabkit.config import bundled_dir
    from fabkit.errors import ProfileError
    from fabkit.fab.material import load_material

    names = []
    for path in sorted(bundled_dir("profiles").glob("*.toml")):
        try:
            tuned = getattr(load_material(path).laser, "laser_power_w", None)
        except ProfileError:
            continue
        if tuned is not None and max(tuned, power_w) <= LASER_POWER_RATIO * min(
            tuned, power_w
        ):
            names.append(path.stem)
    return names


def _check_reach(m, mat) -> None:
    """The material's heights and spindle speeds are within what the machine does."""
    from fabkit.fab.material import key_at

    rates = m.kinematics.max_rate_mm_min
    xy, z = min(rates[0], rates[1]), rates[2]
    section = mat.process
    if mat.router is not None:
        feeds = [("feed_mm_min", xy, "X and Y"), ("engrave_feed_mm_min", xy, "X and Y")]
        feeds += [("plunge_mm_min", z, "Z"), ("engrave_plunge_mm_min", z, "Z")]
    else:
        feeds = [
            ("cut_speed_mm_min", xy, "X and Y"),
            ("engrave_speed_mm_min", xy, "X and Y"),
        ]
    for key, most, axes in feeds:
        value = getattr(getattr(mat, section), key)
        if value > most * (1 + 1e-9):
            raise InvalidInputError(
                f"{key_at(mat, section, key)} = {value:g}: expected at most {most:g} "
                f"mm/min ({m.name}'s {axes} max rate): GRBL would run slower than "
                f"the program and its times say (mm/min, not mm/s?){_copy_hint(mat)}"
            )
    cut = mat.router
    if cut is None or m.spindle is None:
        return
    # the profile's work zero is the spoilboard's top; the stock lies on it, and
    # the programs' Z0 is the stock's top, thickness higher
    top = float(m.work_bounds[1][2])  # highest Z above the spoilboard
    bottom = float(m.work_bounds[0][2])  # lowest (below it: negative)
    named = _profile_named(m.name, m.path, "machines")
    t = mat.thickness
    if cut.breakthrough_mm > -bottom + 1e-9:
        # else every program fails its own dry run, which reads as a bug of ours
        raise InvalidInputError(
            f"{key_at(mat, 'router', 'breakthrough_mm')} = {cut.breakthrough_mm:g}: "
            f"the last pass goes that far through the stock into the spoilboard, and "
            f"{named} reaches {-bottom:g} mm below its work zero (the spoilboard's "
            "top, work_origin_mm); a smaller breakthrough_mm, a machine with more Z "
            f"travel, or its work_origin_mm Z higher{_copy_hint(mat)}"
        )
    if t >= top - 1e-9:
        # no safe height fits at all: the stock alone fills the Z travel above the
        # spoilboard (a bound "at most -1" would read as a number to set)
        raise InvalidInputError(
            f"{key_at(mat, 'material', 'thickness_mm')} = {t:g}: {named} reaches "
            f"{top:g} mm above its work zero (the spoilboard's top, work_origin_mm), "
            "no higher than the stock's top, so no tool can pass above the stock; a "
            f"machine with more Z travel, or its work_origin_mm Z lower{_copy_hint(mat)}"
        )
    for key in ("safe_z_mm", "retract_z_mm"):
        value = getattr(cut, key)
        if value + t > top + 1e-9:
            raise InvalidInputError(
                f"{key_at(mat, 'router', key)} = {value:g}: the tool goes that far "
                f"above the {t:g} mm stock, {value + t:g} mm above the spoilboard, "
                f"and {named} reaches {top:g} mm above its work zero (the "
                f"spoilboard's top); expected at most {top - t:g}{_copy_hint(mat)}"
            )
    for key in ("spindle_rpm", "engrave_spindle_rpm"):
        rpm = getattr(cut, key)
        if key == "engrave_spindle_rpm" and rpm == 0:
            continue  # 0: the engraving runs at spindle_rpm
        if not m.spindle.rpm_min <= rpm <= m.spindle.rpm_max:
            raise InvalidInputError(
                f"{key_at(mat, 'router', key)} = {rpm:g}: expected "
                f"{m.spindle.rpm_min:g} .. {m.spindle.rpm_max:g} rpm ({m.name}'s "
                f"[spindle] range){_copy_hint(mat)}"
            )


def _copy_hint(mat) -> str:
    """For a bundled material: change a copy, not the file fabkit ships."""
    from fabkit.config import is_bundled

    if not is_bundled(mat.path, "profiles"):
        return ""
    return " (a bundled profile: change a copy of it, given as --material FILE.toml)"


def stock_zero(m, mat) -> tuple[float, float, float]:
    """The machine position of the programs' work zero in a dry run on the profile.

    A router's profile puts its work zero on the spoilboard's top; the programs'
    Z0 is the stock's top, the material's thickness higher. A laser's is its bed.
    """
    x, y, z = m.work_origin_mm
    return (x, y, z + mat.thickness) if mat.router is not None else (x, y, z)


def _profile_named(name: str, path: Path | None, kind: str) -> str:
    """A profile as the user knows it: its name, and its file unless it is bundled."""
    from fabkit.config import is_bundled

    return name if is_bundled(path, kind) else f"{name} ({path})"


def _sheet_program(
    k: int,
    n_sheets: int,
    sheet_parts: list,
    mat,
    m,
    sheets_dir: Path,
    tmp: Path,
    picture: bool,
) -> SheetProgram:
    """Make, dry-run and verify sheet ``k``'s program; write it (and its preview) to ``tmp``.

    Runs in a worker process: everything it needs comes in as arguments.
    """
    from fabkit.errors import SolverError
    from fabkit.fab.cam import laser_program, router_programs
    from fabkit.gcode.simulate import simulate

    if m.is_laser:
        programs = {"": laser_program(sheet_parts, mat, m, sheet=k, sheets=n_sheets)}
    else:
        programs = router_programs(sheet_parts, mat, m, sheet=k, sheets=n_sheets)
    engraving = programs.get("-engrave")
    engrave_path, engrave_sim = None, None
    if engraving is not None:
        engrave_name = f"sheet-{k:02d}-engrave.nc"
        (tmp / engrave_name).write_text(engraving.text, encoding="ascii")
        engrave_sim = simulate(engraving.text, m, work_offset=stock_zero(m, mat))
        deepest = engrave_sim.work_extents[0][2] if engrave_sim.work_extents else 0.0
        if engrave_sim.errors or deepest < engraving.through_z_mm - 1e-6:
            raise SolverError(
                f"{engrave_name}: the engraving program fails the dry run on {m.name} "
                f"or goes below its depth ({deepest:.3f} mm); this is a bug - please "
                "report it with parts.json"
            )
        engrave_path = sheets_dir / engrave_name
    program = programs[""]
    name = f"sheet-{k:02d}.nc"
    (tmp / name).write_text(program.text, encoding="ascii")
    sim = simulate(program.text, m, work_offset=stock_zero(m, mat))
    if sim.errors:
        raise SolverError(
            f"{name}: the generated program fails the dry run on {m.name}: "
            f"{sim.errors[0]}; this is a bug - please report it with parts.json"
        )
    worst = None
    dxf = sheets_dir / f"sheet-{k:02d}.dxf"
    if dxf.is_file():
        check = verify_program(
            sim,
            dxf,
            tool_diameter_mm=program.tool_diameter_mm,
            thickness_mm=-program.through_z_mm if not m.is_laser else None,
        )
        if (
            check.problems
            or check.worst_mm is None
            or check.worst_mm > CAM_TOLERANCE_MM
        ):
            worst_text = (
                "no part cut free"
                if check.worst_mm is None
                else f"worst {check.worst_mm:.3f} mm"
            )
            raise SolverError(
                f"{name}: the simulated cut differs from {dxf.name} ("
                + "; ".join([worst_text, *check.problems[:3]])
                + "): if parts.json or the cut plans were edited by hand, run `fabkit "
                "parts` again; if not, this is a bug - please report it with parts.json"
            )
        worst = check.worst_mm
    if picture:
        from fabkit.gcode.preview import render_preview

        render_preview(
            tmp / f"sheet-{k:02d}-toolpath.png",
            sim,
            (np.zeros(3), np.array([mat.sheet_width, mat.sheet_height, 0.0])),
            title=f"{name}: {m.name}, {mat.name}",
        )
    return SheetProgram(
        path=sheets_dir / name,
        lines=program.lines,
        time_s=sim.time_s,
        cut_mm=sim.cut_mm,
        rapid_mm=sim.rapid_mm,
        travel_mm=program.travel_mm,
        plain_travel_mm=program.plain_travel_mm,
        worst_mm=worst,
        warnings=program.notes
        + tuple(str(w) for w in sim.warnings)
        + (
            tuple(f"{engrave_path.name}: {w}" for w in engrave_sim.warnings)
            if engrave_sim is not None
            else ()
        ),
        engrave_path=engrave_path,
        operator_notes=tuple(
            dict.fromkeys(
                # in the order they are run: the engraving program first
                (engrave_sim.operator_notes if engrave_sim is not None else ())
                + sim.operator_notes
            )
        ),
        engrave_lines=engraving.lines if engraving is not None else 0,
        engrave_time_s=engrave_sim.time_s if engrave_sim is not None else 0.0,
        engrave_cut_mm=engrave_sim.cut_mm if engrave_sim is not None else 0.0,
        engrave_rapid_mm=engrave_sim.rapid_mm if engrave_sim is not None else 0.0,
    )


def gcode(
    out_dir: Path,
    *,
    machine: str | Path = "generic-router-800",
    material: str | Path | None = None,
    picture: bool = True,
    jobs: int | None = None,
    progress: Progress | None = None,
) -> list[SheetProgram]:
    """G-code per sheet from ``parts.json``, each dry-run and verified.

    Writes ``DIR/sheets/sheet-NN.nc``, a toolpath picture ``sheet-NN-toolpath.png``
    of each (unless ``picture`` is False) and ``DIR/sheets/programs.json`` with each
    program's figures. Every program must pass the simulator for the machine with no
    error, and the pieces it cuts free must match the sheet's cut plan within
    ``CAM_TOLERANCE_MM``; otherwise nothing is written (old programs are removed
    first). Sheets are made in ``jobs`` processes (default: one per core).
    """
    import json

    from fabkit.export.design import read_parts
    from fabkit.fab.material import load_material
    from fabkit.files import move_in, staging, write_atomic
    from fabkit.gcode.machine import load_machine

    out_dir = Path(out_dir)
    parts_path = out_dir / "parts.json"
    sheets_dir = out_dir / "sheets"
    # every input is read and checked before the old programs go: a mistyped option
    # must not cost the programs of the last good run
    doc = read_parts(parts_path)
    m = load_machine(machine)
    made_for = doc["material"]
    mat = load_material(material) if material else nested_material(doc, parts_path)
    _check_spacing(mat, made_for, parts_path, out_dir)
    if abs(mat.thickness - made_for["thickness_mm"]) > 1e-9 or [
        mat.sheet_width,
        mat.sheet_height,
    ] != list(made_for["sheet_mm"]):
        nested = (
            f"{parts_path} was nested for {made_for['name']} "
            f"({made_for['thickness_mm']:g} mm, sheets {made_for['sheet_mm'][0]:g} x "
            f"{made_for['sheet_mm'][1]:g} mm)"
        )
        if material:
            # as the user gave it: a copy of a bundled profile keeps its name, and
            # --material NAME would take the bundled one
            raise InvalidInputError(
                f"--material {material} ({mat.thickness:g} mm, sheets "
                f"{mat.sheet_width:g} x {mat.sheet_height:g} mm): {nested}; run "
                f"`fabkit parts {out_dir} --material {material}` first"
            )
        raise InvalidInputError(
            f"{nested}, but the profile {mat.name} now says {mat.thickness:g} mm, "
            f"sheets {mat.sheet_width:g} x {mat.sheet_height:g} mm; run `fabkit parts "
            f"{out_dir}` again"
        )
    check_machine_material(m, mat, None if material else parts_path)
    _drop_downstream(out_dir, "gcode", own=True)  # old programs; not finished now
    by_sheet = sheet_parts_of(doc)
    n_sheets = len(doc["sheets"])
    with staging(out_dir, ".gcode-") as tmp:
        tasks = [
            (k, n_sheets, by_sheet.get(k, []), mat, m, sheets_dir, tmp, picture)
            for k in range(1, n_sheets + 1)
        ]
        results: dict[int, SheetProgram] = {}
        for k, made in each_in_processes(
            _sheet_program,
            tasks,
            _workers(len(tasks), jobs),
            # the system ended a worker (out of memory, most likely): what to try
            lambda k: (
                f"the worker making sheet {k}'s program was stopped by the system "
                "(out of memory?); run fabkit gcode with --jobs 1, and check the "
                "material's cut settings (a ramp or a step-down far smaller than "
                "usual makes very long programs)"
            ),
        ):
            results[k] = made
            if progress:
                progress(len(results), n_sheets)
        sheets_dir.mkdir(exist_ok=True)
        ordered = [results[k] for k in sorted(results)]
        move_in(tmp, sheets_dir)  # the programs and their pictures, together
        write_atomic(
            sheets_dir / "programs.json",
            json.dumps(
                {
                    "format": "fabkit-programs",
                    "version": 1,
                    "machine": m.name,
                    "material": mat.name,
                    # the file itself, as parts.json's: a copy may keep the name
                    "material_profile": str(Path(mat.path).resolve()),
                    "sheets": [
                        {
                            "file": r.path.name,
                            "lines": r.lines,
                            "time_s": round(r.time_s, 3),
                            "cut_mm": round(r.cut_mm, 3),
                            "rapid_mm": round(r.rapid_mm, 3),
                            "travel_mm": round(r.travel_mm, 3),
                            "plain_travel_mm": round(r.plain_travel_mm, 3),
                            "worst_deviation_mm": r.worst_mm,
                            "warnings": list(r.warnings),
                            "operator_notes": list(r.operator_notes),
                        }
                        | (
                            {
                                "engrave_file": r.engrave_path.name,
                                "engrave_lines": r.engrave_lines,
                                "engrave_time_s": round(r.engrave_time_s, 3),
                                "engrave_cut_mm": round(r.engrave_cut_mm, 3),
                                "engrave_rapid_mm": round(r.engrave_rapid_mm, 3),
                            }
                            if r.engrave_path is not None
                            else {}
                        )
                        for r in ordered
                    ],
                },
                indent=1,
            ).encode("utf-8")
            + b"\n",
        )
    return ordered


CAM_TOLERANCE_MM = 0.02
"""Largest deviation of a cut part from its design that ``fabkit gcode`` accepts."""


def designed_parts_of_dxf(path: Path, found: dict | None = None) -> dict[str, tuple]:
    """Part id -> (outline (n, 2), holes as (x, y, diameter)) of a cut-plan DXF.

    The id of a part is the IDS text that lies inside its outline; holes are the HOLES
    circles inside it. Sheet coordinates, mm. ``found`` is what
    :func:`~fabkit.export.sheets.read_dxf_parts` read from ``path``, when the caller
    has it already.
    """
    import shapely

    from fabkit.export.sheets import read_dxf_parts

    if found is None:
        found = read_dxf_parts(path)
    outlines = [shapely.Polygon(o) for o in found["outlines"]]
    tree = shapely.STRtree(outlines)
    designed: dict[str, tuple] = {}
    owner: dict[int, str] = {}
    for text, x, y in found["ids"]:
        hits = [int(k) for k in tree.query(shapely.Point(x, y), predicate="within")]
        if len(hits) != 1:
            raise InvalidInputError(
                f"{path}: part id {text} at ({x:.2f}, {y:.2f}) lies in {len(hits)} "
                "outlines; expected exactly one (is this a fabkit cut plan?)"
            )
        owner[hits[0]] = str(text)
        designed[str(text)] = (found["outlines"][hits[0]], [])
    for cx, cy, r in found["circles"]:
        hits = [int(k) for k in tree.query(shapely.Point(cx, cy), predicate="within")]
        if hits and hits[0] in owner:
            designed[owner[hits[0]]][1].append((cx, cy, 2.0 * r))
    return designed


def verify_program(
    sim,
    dxf: Path,
    *,
    tool_diameter_mm: float,
    thickness_mm: float | None,
):
    """What the simulated program cuts free, against the parts of a cut-plan DXF.

    ``sim`` is a :class:`~fabkit.gcode.simulate.Simulation`; its motions are moved
    from machine to work (sheet) coordinates first. Routers cut through where the
    tool is at or below ``-thickness_mm`` (work Z 0 is the stock top); lasers cut
    through where they fire at the program's highest power (lower powers engrave).
    """
    import shapely
    import shapely.affinity

    from fabkit.gcode.verify import compare, freed_pieces, swept_region

    if not sim.laser_mode and thickness_mm is None:
        raise InvalidInputError(
            "--verify-against: a router program needs --thickness (mm) to know which "
            "moves cut through the stock"
        )
    sx, sy, sz = sim.work_offset
    motions = sim.motion_list  # machine coordinates: the region is moved afterwards
    if sim.laser_mode:
        # a laser cuts through at the program's cutting power; lower powers engrave
        top = max((m.power for m in motions if m.spindle in (3, 4)), default=0.0)
        motions = [m for m in motions if m.power >= 0.99 * top]
    from fabkit.export.sheets import read_dxf_parts

    found = read_dxf_parts(dxf)
    designed = designed_parts_of_dxf(dxf, found)
    border = found["sheet"]
    if border:
        stock = shapely.Polygon(max(border, key=lambda b: shapely.Polygon(b).area))
    else:
        every = np.vstack([o for o, _ in designed.values()])
        stock = shapely.box(*every.min(axis=0) - 50, *every.max(axis=0) + 50)
    x0, y0, x1, y1 = stock.bounds
    if tool_diameter_mm >= min(x1 - x0, y1 - y0):
        raise InvalidInputError(
            f"--tool-diameter {tool_diameter_mm:g} mm is as wide as the sheet of {dxf} "
            f"({x1 - x0:.0f} x {y1 - y0:.0f} mm); give the bit's diameter, or the "
            "laser's kerf, in mm"
        )
    region = shapely.affinity.translate(
        swept_region(
            motions,
            tool_diameter_mm,
            sz - (thickness_mm or 0.0) + 1e-6,
            laser=sim.laser_mode or None,
            # the chords GRBL cuts, at the machine's $12
            grbl_arc_tolerance_mm=sim.arc_tolerance_mm,
        ),
        -sx,
        -sy,
    )
    return compare(freed_pieces(region, stock), designed)


def part_outlines_for_benchmark(
    mesh: Path,
    *,
    sites: int = 100,
    size_mm: float = 1000.0,
    material: str = "plywood-6mm",
    disks: bool = False,
) -> dict[str, np.ndarray]:
    """The part outlines of a model, as ``fabkit parts`` makes them.

    For ``benchmarks/nesting.py``: tessellate, beams (40 mm), joints, parts; the beams
    only, or with ``disks`` the support disks too.
    """
    from fabkit.fab.material import load_material
    from fabkit.fab.parts import make_parts
    from fabkit.geometry.beams import BeamOptions, optimize
    from fabkit.geometry.cvt import CVTOptions
    from fabkit.geometry.mesh import load_surface
    from fabkit.geometry.polymesh import build_base_mesh

    surface = load_surface(mesh, size_mm=size_mm)
    poly = build_base_mesh(surface, CVTOptions(n_sites=sites, seed=0)).mesh
    b = optimize(poly, surface, BeamOptions(height_mm=40.0))
    mat = load_material(material)
    order, s = _joints(b.v_minus, b.v_plus, b.edges, mat)
    part_list, _, _ = make_parts(s, order, mat, disks=disks)
    return {p.id: p.outline for p in part_list}
