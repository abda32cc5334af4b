"""The ``fabkit`` command: one subcommand per stage.

This is the only module that prints and the only one that wires the stages together
(through :mod:`fabkit.pipeline`). Exit codes: 0 done, 1 a fabkit error (one line, a
traceback only with ``--debug``), 2 bad usage, 3 refused by the simulator, 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import hashlib
import logging
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from fabkit import __version__
from fabkit.errors import ConnectionLostError, FabkitError, InvalidInputError, counted
from fabkit.job import duration as _duration

__all__ = ["main"]

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_REFUSED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_TERMINATED = 143  # 128 + SIGTERM, as a shell reports it


@contextlib.contextmanager
def _progress(label: str) -> Iterator[Callable[[int, int], None] | None]:
    """A progress callback drawing a bar on stderr; None when stderr is no terminal."""
    if not sys.stderr.isatty():
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(desc=label, unit="it", leave=False, file=sys.stderr)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        bar.close()


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def _positive_int(text: str) -> int:
    value = _whole(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value} must be > 0")
    return value


def _speed(text: str) -> str | float:
    """``--speed``: realtime, instant, or a multiplier (10 or 10x)."""
    if text in ("realtime", "instant"):
        return text
    try:
        value = float(text.rstrip("x"))
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected realtime, instant or a number > 0 (10 runs ten times "
            "faster than the machine)"
        )
    return value


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number")
    return value


def _isotropy(text: str) -> float:
    value = _number(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(
            f"{value:g} must be in [0, 1] (0 the paper's metric, 1 ordinary CVT)"
        )
    return value


def _sites(text: str) -> int:
    value = _whole(text)
    if value < 4:
        raise argparse.ArgumentTypeError(
            f"{value}: expected 4 or more cells (a closed mesh has at least 4 faces)"
        )
    return value


def _seed(text: str) -> int:
    value = _whole(text)
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"{value}: expected a seed 0 .. 4294967295")
    return value


def _add_tessellate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tessellate",
        help="anisotropic CVT of a surface and its valence-3 dual polygon mesh",
        description=(
            "Tessellate a closed surface into K cells (anisotropic centroidal Voronoi "
            "tessellation, Richter & Alexa 2015, section 4) and write the dual: a closed "
            "polygon mesh with exactly K faces whose vertices all have valence 3. "
            "Writes DIR/polymesh.obj, DIR/tessellation.png and DIR/design.json."
        ),
    )
    _tessellate_options(p)
    _output_options(p, "skip tessellation.png")
    p.set_defaults(func=_cmd_tessellate)


def _output_options(p: argparse.ArgumentParser, picture_help: str) -> None:
    p.add_argument(
        "-o",
        "--output",
        type=_path,
        required=True,
        metavar="DIR",
        help="folder for the artifacts (created if missing)",
    )
    p.add_argument(
        "--no-picture", "--no-pictures", action="store_true", help=picture_help
    )


def _tessellate_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "mesh",
        nargs="?",
        type=_path,
        metavar="MESH",
        help="STL, OBJ, PLY or OFF file (default: the bundled Spot model)",
    )
    p.add_argument(
        "--sites",
        "-k",
        type=_sites,
        default=100,
        metavar="K",
        help="number of cells = faces of the polygon mesh (default 100)",
    )
    p.add_argument(
        "--isotropy",
        type=_isotropy,
        default=None,
        metavar="W",
        help="0 = the paper's anisotropic metric, 1 = ordinary CVT (default 0.1)",
    )
    p.add_argument(
        "--seed",
        type=_seed,
        default=None,
        metavar="S",
        help="seed of the initial sites; same seed, same result (default 0; fabkit "
        "run without --seed tries seeds 1 and 2, then seed 0 with --isotropy 0.6 and "
        "1, when a design's beams cannot all be cut, and seeds 1 and 2 for the "
        "fewest beams passing through each other)",
    )
    p.add_argument(
        "--size",
        type=_model_size,
        default=500.0,
        metavar="MM",
        help="longest side of the bounding box after scaling, mm (default 500)",
    )
    p.add_argument(
        "--up",
        type=_axis,
        default=None,
        metavar="AXIS",
        help="the model's up axis: +X -X +Y -Y +Z -Z (default +Z; the bundled "
        "model is +Y up)",
    )


def _cmd_tessellate(args: argparse.Namespace) -> int:
    from fabkit.pipeline import tessellate

    with _progress("Lloyd iterations") as progress:
        r = tessellate(
            args.mesh,
            args.output,
            sites=args.sites,
            isotropy=args.isotropy,
            seed=0 if args.seed is None else args.seed,
            size_mm=args.size,
            up=args.up,
            progress=progress,
            picture=not args.no_picture,
        )
    s = r.seconds
    timing = ", ".join(f"{name} {sec:.2f} s" for name, sec in s.items())
    print(
        f"{r.source}: {r.n_faces} faces, {r.n_vertices} vertices, {r.n_edges} edges "
        f"(asked for {r.n_sites} faces)"
    )
    print(
        f"  valence 3 at every vertex: {'yes' if r.valence_3 else 'NO'}; "
        f"E = 3V/2: {'yes' if 2 * r.n_edges == 3 * r.n_vertices else 'NO'}; "
        f"V - E + F = {r.euler} (surface: {r.surface_euler}, genus {r.genus})"
    )
    print(
        f"  energy {r.energy_first:.4g} -> {r.energy_last:.4g} mm^4 in {r.iterations} "
        f"Lloyd iterations ({'converged' if r.converged else 'iteration limit'}) on "
        f"{r.triangles} triangles; {r.repairs} repairs, {r.split_corners} corners split, "
        f"attempt {r.attempts}"
    )
    if r.surface_gap is not None:
        from fabkit.pipeline import gap_warning

        gap = r.surface_gap
        print(
            f"  surface to polygon mesh: 99 % within {gap['p99']:.1f} mm "
            f"({100 * gap['share']:.1f} % of the size), max {gap['max']:.1f} mm"
        )
        if (warning := gap_warning(gap)) is not None:
            print(f"  warning: {warning}")
    print(f"  time: {timing}")
    print("  wrote " + ", ".join(str(f) for f in r.files))
    return EXIT_OK


def _heights(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give heights in mm separated by commas, e.g. 30,40,50"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("give at least one height")
    bad = [v for v in values if not (math.isfinite(v) and v > 0)]
    if bad:
        raise argparse.ArgumentTypeError(
            f"{text!r}: {bad[0]:g} is not a height; every height is a finite number "
            "> 0 mm"
        )
    return values


def _axis(text: str) -> str:
    from fabkit.geometry.mesh import parse_axis

    try:
        parse_axis(text)
    except InvalidInputError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def _add_beams(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "beams",
        help="torsion-free beams on the polygon mesh of a design (every quad planar)",
        description=(
            "Optimise the offset points of the polygon mesh in DIR/design.json (paper "
            "section 5) until every beam quad is planar to machine precision, with "
            "heights within tolerance where that is feasible. Writes DIR/beams.obj, "
            "DIR/beams.glb, DIR/beams.png, DIR/beams-report.json and a beams section "
            "in DIR/design.json."
        ),
    )
    p.add_argument(
        "design", type=_path, metavar="DIR", help="folder of `fabkit tessellate`"
    )
    _beams_options(p)
    p.add_argument(
        "--no-picture", "--no-pictures", action="store_true", help="skip beams.png"
    )
    p.set_defaults(func=_cmd_beams)


def _beams_options(p: argparse.ArgumentParser, *, thickness: bool = True) -> None:
    p.add_argument(
        "--height",
        type=_positive_float,
        default=None,
        metavar="MM",
        help="target beam height, mm (default 40; not with --heights)",
    )
    p.add_argument(
        "--height-tol",
        type=_non_negative_float,
        default=2.0,
        metavar="MM",
        help="allowed deviation from --height or from a beam's stock height, mm "
        "(default 2; the smaller, the more beams may miss it: beams-report.json lists "
        "them)",
    )
    p.add_argument(
        "--heights",
        type=_heights,
        default=(),
        metavar="LIST",
        help="stock heights, mm, e.g. 30,40,50: each beam is cut from the one nearest "
        "to its mean height",
    )
    p.add_argument(
        "--min-length",
        type=_non_negative_float,
        default=35.0,
        metavar="MM",
        help="shortest offset edge, mm (default 35; shorter beams may leave too "
        "little between their joint cylinders for the two tie holes)",
    )
    p.add_argument(
        "--min-joint-angle",
        type=_joint_angle,
        default=40.0,
        metavar="DEG",
        help="smallest angle between two beams at a joint, seen along its normal "
        "edge (default 40; keeps joint cylinders small)",
    )
    p.add_argument(
        "--parallel",
        action="store_true",
        help="make both offset edges of a beam parallel to it (the summary and "
        "beams-report.json name a beam that misses it by more than 0.5 degrees)",
    )
    p.add_argument(
        "--normals",
        choices=("polygon", "surface"),
        default="polygon",
        help="where the start normals come from (default polygon, Eq. 9)",
    )
    p.add_argument(
        "--keep-clear",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="lower beams (at their joints, at most to half height) where they come "
        "closer than the sheet thickness to a beam they share no joint with (the "
        "default); --no-keep-clear keeps every height and leaves such pairs as they "
        "are",
    )
    p.add_argument(
        "--hold-apart",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="hold beams with no joint in common a sheet thickness apart, letting "
        "heights and tilts miss their bounds where they must (the default); "
        "--no-hold-apart keeps every height and lets beams pass through each other "
        "where the cells are small",
    )
    if thickness:  # `fabkit run` takes it from the material
        p.add_argument(
            "--thickness",
            type=_positive_float,
            default=6.0,
            metavar="MM",
            help="sheet thickness: of the slabs in beams.glb, and how far apart beams "
            "are held, mm (default 6)",
        )


def _beams_kwargs(args: argparse.Namespace) -> dict:
    """The options of :func:`fabkit.pipeline.beams` from the command line."""
    if args.heights and args.height is not None:
        # the beams are cut from the stock heights: --height had been dropped silently
        raise InvalidInputError(
            f"--height {args.height:g} and --heights "
            f"{','.join(f'{h:g}' for h in args.heights)}: give one of them (with "
            "--heights each beam is cut from the stock height nearest its own)"
        )
    return {
        "height_mm": 40.0 if args.height is None else args.height,
        "height_tol_mm": args.height_tol,
        "heights_mm": args.heights,
        "min_length_mm": args.min_length,
        "min_joint_angle_deg": args.min_joint_angle,
        "parallel": args.parallel,
        "normals": args.normals,
        "keep_clear": args.keep_clear,
        "hold_apart": args.hold_apart,
    }


def _cmd_beams(args: argparse.Namespace) -> int:
    from fabkit.pipeline import beams, clash_warning, clearance_line, given_up_note

    with _progress("beam iterations") as progress:
        r = beams(
            args.design,
            **_beams_kwargs(args),
            thickness_mm=args.thickness,
            progress=progress,
            picture=not args.no_picture,
        )
    rep = r.report
    unmet = rep["unmet"]
    print(
        f"{r.beams} beams: planarity max {rep['planarity_mm']['max']:.2e} mm "
        f"({rep['planarity_rel_height']['max']:.1e} of the height)"
    )
    print(
        f"  heights {rep['height_mm']['min']:.2f} .. {rep['height_mm']['max']:.2f} mm; "
        f"shortest offset edge {rep['shortest_offset_edge_mm']:.2f} mm; mid-surface "
        f"to input max {rep['surface_distance_mm']['max']:.2f} mm, rms "
        f"{rep['surface_distance_mm']['rms']:.2f} mm"
    )
    print(
        f"  {rep['solver']['shapeup_iterations']} ShapeUp iterations, "
        f"{rep['solver']['finish_steps']} finishing steps, "
        f"{rep['solver']['seconds']:.2f} s"
    )
    if rep.get("clearance"):
        print("  " + clearance_line(rep["clearance"]))
    if rep["clashes"]:
        kept = bool(rep.get("clearance"))
        print(
            "  warning: "
            # no beam ids before the parts stage: edge indices, as NOT MET gives them
            + clash_warning(
                rep["clashes"],
                kept,
                "beams-report.json",
                args.hold_apart,
                "edges {}-{}",
            )
        )
    for name, ids in unmet.items():
        if ids:
            shown = ", ".join(str(b) for b in ids[:12]) + (
                " ..." if len(ids) > 12 else ""
            )
            # joint_angle lists joints (polygon-mesh vertices), the others beams
            what, index = (
                ("joint", "vertex") if name == "joint_angle" else ("beam", "edge")
            )
            print(
                f"  NOT MET: {name} on {counted(len(ids), what)} ({index} "
                f"{'index' if len(ids) == 1 else 'indices'} {shown})"
                f"{given_up_note(rep, name)}; see beams-report.json"
            )
    print("  wrote " + ", ".join(str(f) for f in r.files))
    return EXIT_OK


def _add_parts(sub: argparse._SubParsersAction) -> None:
    from fabkit.config import list_profiles
    from fabkit.fab.material import DEFAULT_MATERIAL
    from fabkit.fab.nest import METHODS
    from fabkit.geometry.joints import RADIUS_POLICIES

    p = sub.add_parser(
        "parts",
        help="joints, assembly ids, flat parts, nesting and cut plans of a design",
        description=(
            "From the beams in DIR/design.json: joint cylinders and trimmed beams "
            "(paper section 6.1), the breadth-first assembly order and the ids it "
            "gives (J1.., B1..), flat beam and support-disk parts with cable-tie holes "
            "and engraved labels, nested onto sheets of the material. Writes "
            "DIR/parts.json and DIR/sheets/sheet-NN.dxf, .svg and .png."
        ),
    )
    p.add_argument("design", type=_path, metavar="DIR", help="folder of `fabkit beams`")
    _parts_options(
        p, list_profiles("profiles"), DEFAULT_MATERIAL, METHODS, RADIUS_POLICIES
    )
    p.add_argument(
        "--no-picture",
        "--no-pictures",
        action="store_true",
        help="skip the sheet PNGs",
    )
    _jobs_option(
        p,
        "processes packing the default nester's candidates and drawing the sheets' "
        "cut plans (the layout and the files are the same for any number)",
    )
    p.set_defaults(func=_cmd_parts)


def _parts_options(p, materials, default, methods, policies, *, job=False) -> None:
    if not job:  # `fabkit run` has its own --material and --up
        p.add_argument(
            "--material",
            default=default,
            metavar="NAME|FILE.toml",
            help=f"material profile: {', '.join(materials)} or a path to a .toml file "
            f"(default {default})",
        )
    p.add_argument(
        "--radius-policy",
        choices=policies,
        default="per-joint",
        help="joint cylinder radii: each as small as it can be (per-joint), the "
        "largest for all (global), or rounded up to the profile's stock radii "
        "(default: per-joint)",
    )
    p.add_argument(
        "--nesting",
        choices=methods,
        default="default",
        help="default: true shapes, pairs of beams; paper: the paper's guillotine "
        "heuristic on boxes; maxrects: MaxRects on boxes",
    )
    if not job:
        p.add_argument(
            "--up",
            type=_axis,
            default=None,
            metavar="AXIS",
            help="build upwards along this axis of the model file (default: the up "
            "axis the design was tessellated with)",
        )
    p.add_argument(
        "--nesting-effort",
        type=_positive_float,
        default=1.0,
        metavar="E",
        help="how hard the default nester tries: 1 = 70 candidate layouts and the gap "
        "filler's usual allowance (about 4 s for 500 parts); 2 tries twice as many. "
        "The same input and effort always give the same layout (default 1)",
    )
    p.add_argument(
        "--keep-grain",
        action="store_true",
        default=None,
        help="nest every part with its length along the sheet's width (turned by 0 or "
        "180 degrees only), as the face grain runs on most sheets; default: the "
        "material profile's keep_grain",
    )
    p.add_argument("--no-disks", action="store_true", help="no support disks")


def _cmd_parts(args: argparse.Namespace) -> int:
    from fabkit.pipeline import (
        clash_warning,
        disk_lines,
        parts,
        tie_hole_line,
        tie_holes_warn,
    )

    with _progress("sheets") as progress:
        r = parts(
            args.design,
            material=args.material,
            radius_policy=args.radius_policy,
            nesting=args.nesting,
            up=args.up,
            disks=not args.no_disks,
            nesting_effort=args.nesting_effort,
            keep_grain=args.keep_grain,
            picture=not args.no_picture,
            progress=progress,
            jobs=args.jobs,
        )
    print(
        f"{r.beams} beams and {r.disks} support disks of {r.material} on "
        f"{counted(r.sheets, 'sheet')}; utilisation {100 * r.utilisation:.1f} %; lower bound "
        f"{r.lower_bound} (part area / usable sheet area), {r.lower_bound_spacing} counting "
        "the spacing"
    )
    print("  per sheet: " + ", ".join(f"{100 * u:.0f} %" for u in r.per_sheet))
    if r.clashes:
        print(
            "  warning: "
            + clash_warning(r.clashes, r.kept_clear, held_apart=r.held_apart)
        )
    if (holes := tie_hole_line(r.tie_holes)) is not None:
        print(("  warning: " if tie_holes_warn(r.tie_holes) else "  note: ") + holes)
    for line in disk_lines(r.disks_left_out, r.disk_clashes):
        print("  warning: " + line)
    if r.thickness_note is not None:
        print("  warning: " + r.thickness_note)
    if r.unlabelled_note is not None:
        print("  warning: " + r.unlabelled_note)
    if r.legibility_note is not None:
        print("  warning: " + r.legibility_note)
    parts_json = r.files[-1]
    print(
        f"  wrote {parts_json}, {parts_json.parent / 'parts.glb'} (every part in place) "
        f"and {counted(r.sheets, 'cut plan')} "
        f"({'.dxf, .svg' if args.no_picture else '.dxf, .svg, .png'}) in "
        f"{parts_json.parent / 'sheets'}"
    )
    return EXIT_OK


def _add_booklet(sub: argparse._SubParsersAction) -> None:
    from fabkit.export.booklet import PAPERS

    p = sub.add_parser(
        "booklet",
        help="the assembly booklet (PDF) of a job",
        description=(
            "From DIR/parts.json and DIR/design.json: a PDF with a cover and bill of "
            "materials, the parts table, a map of every sheet, one drawing per "
            "assembly step in breadth-first order, and the assembly list. Writes "
            "DIR/assembly.pdf."
        ),
    )
    p.add_argument("design", type=_path, metavar="DIR", help="folder of `fabkit parts`")
    p.add_argument(
        "--paper",
        type=str.lower,  # A4 as well as a4
        choices=sorted(PAPERS),
        default=None,
        help="paper size (default: the one this job's booklet was last made on, "
        "else a4)",
    )
    p.set_defaults(func=_cmd_booklet)


def _cmd_booklet(args: argparse.Namespace) -> int:
    from fabkit.pipeline import booklet

    with _progress("pages") as progress:
        r = booklet(args.design, paper=args.paper, progress=progress)
    print(
        f"{counted(r.steps, 'assembly step')} and {counted(r.parts, 'part')} on "
        f"{counted(r.pages, f'{r.paper} page')}"
    )
    print(f"  wrote {r.path}")
    return EXIT_OK


def _machine_option(p: argparse.ArgumentParser, *, run: bool = False) -> None:
    from fabkit.gcode.machine import DEFAULT_MACHINE, list_machines

    p.add_argument(
        "--machine",
        # run: None until resolved, so --from booklet can tell it was not given
        default=None if run else DEFAULT_MACHINE,
        metavar="NAME|FILE.toml",
        help=f"{', '.join(list_machines())} or a .toml file (default: {DEFAULT_MACHINE}"
        + ("; --from booklet: the one the programs were made for)" if run else ")"),
    )


def _jobs_option(
    p: argparse.ArgumentParser, what: str = "processes making the sheets' programs"
) -> None:
    p.add_argument(
        "--jobs",
        "-j",
        type=_positive_int,
        default=None,
        metavar="N",
        help=f"{what} (default: one per core)",
    )


def _material_option(p: argparse.ArgumentParser, default: str) -> None:
    from fabkit.config import list_profiles

    p.add_argument(
        "--material",
        default=None,
        metavar="NAME|FILE.toml",
        help=f"{', '.join(list_profiles('profiles'))} or a .toml file (default: "
        f"{default})",
    )


def _programs_machine(job: Path) -> str | None:
    """The bundled machine ``job``'s programs.json names, if it names one."""
    import json

    from fabkit.gcode.machine import list_machines

    try:
        name = json.loads((job / "sheets" / "programs.json").read_text()).get("machine")
    except (OSError, ValueError, AttributeError):
        return None
    return name if isinstance(name, str) and name in list_machines() else None


def _add_gcode(sub: argparse._SubParsersAction) -> None:

    p = sub.add_parser(
        "gcode",
        help="G-code per sheet for a GRBL router or laser, dry-run and verified",
        description=(
            "From DIR/parts.json: one GRBL program per sheet (labels engraved, holes, "
            "then outlines; tool-radius or kerf compensation, depth passes, ramps and "
            "holding tabs on routers; M4 dynamic power and passes on lasers). Every "
            "program is dry-run on the machine and its cut checked against the sheet's "
            "cut plan before DIR/sheets/sheet-NN.nc is written."
        ),
    )
    p.add_argument("design", type=_path, metavar="DIR", help="folder of `fabkit parts`")
    _machine_option(p)
    _material_option(p, "the material parts.json was nested for")
    _jobs_option(p)
    p.add_argument(
        "--no-picture",
        "--no-pictures",
        action="store_true",
        help="skip the sheets' toolpath pictures (sheet-NN-toolpath.png)",
    )
    p.set_defaults(func=_cmd_gcode)


def _cmd_gcode(args: argparse.Namespace) -> int:
    from fabkit.pipeline import gcode

    with _progress("sheets") as progress:
        results = gcode(
            args.design,
            machine=args.machine,
            material=args.material,
            jobs=args.jobs,
            progress=progress,
            picture=not args.no_picture,
        )
    # the engraving programs (a tool of the material's own) run too: counted in
    total = sum(r.time_s + r.engrave_time_s for r in results)
    engraving = sum(1 for r in results if r.engrave_path is not None)
    print(
        f"{len(results)} programs for {args.machine}"
        + (f" and {engraving} engraving programs" if engraving else "")
        + f"; estimated {_duration(total)}"
    )
    for r in results:
        worst = "-" if r.worst_mm is None else f"{r.worst_mm:.3f} mm"
        saved = 100 * (1 - r.travel_mm / r.plain_travel_mm) if r.plain_travel_mm else 0
        if r.engrave_path is not None:
            print(
                f"  {r.engrave_path.name} (first, engraving tool): "
                f"{_duration(r.engrave_time_s)}"
            )
        print(
            f"  {r.path.name}: {r.lines} lines, {_duration(r.time_s)}, cut "
            f"{r.cut_mm / 1000:.2f} m, rapids {r.rapid_mm / 1000:.2f} m (travel "
            f"{saved:.0f} % shorter than in part order), worst deviation {worst}"
        )
        for w in r.warnings:
            print(f"    warning: {w}")
    for note in dict.fromkeys(n for r in results for n in r.operator_notes):
        print(f"  before you cut: {note}")
    if results:
        folder = results[0].path.parent
        names = (
            results[0].path.name
            if len(results) == 1
            else f"{results[0].path.name} .. {results[-1].path.name}"
        )
        print(f"  wrote {names} in {folder}")
    return EXIT_OK


def _add_run(sub: argparse._SubParsersAction) -> None:
    from fabkit.export.booklet import PAPERS
    from fabkit.fab.nest import METHODS
    from fabkit.geometry.joints import RADIUS_POLICIES
    from fabkit.job import DEFAULT_MATERIALS, STAGES

    p = sub.add_parser(
        "run",
        help="the whole job: mesh to checked G-code per sheet and the booklet",
        description=(
            "Run every stage into one folder: tessellate, beams, parts (joints, ids, "
            "nesting, cut plans), gcode (every sheet's program dry-run on the machine "
            "and its cut verified against the sheet's cut plan) and booklet; then "
            "write JOB/report.md. --from STAGE reuses what the earlier stages left in "
            "JOB. A job without report.md did not finish."
        ),
    )
    _tessellate_options(p)
    p.add_argument(
        "-o",
        "--output",
        type=_path,
        default=None,
        metavar="JOB",
        help="job folder (default: out/<model name>)",
    )
    _machine_option(p, run=True)
    _material_option(
        p,
        "; ".join(
            f"on a {k}: the first of {', '.join(v)} whose sheet fits the machine"
            for k, v in DEFAULT_MATERIALS.items()
        ),
    )
    p.add_argument(
        "--from",
        dest="from_stage",
        choices=STAGES,
        default=STAGES[0],
        help="first stage to run; the earlier ones are reused from JOB",
    )
    _beams_options(p, thickness=False)
    _parts_options(p, [], None, METHODS, RADIUS_POLICIES, job=True)
    p.add_argument(
        "--paper",
        type=str.lower,  # A4 as well as a4
        choices=sorted(PAPERS),
        default=None,
        help="the booklet's paper size (default: a4, or with --from, the one the "
        "job's booklet was last made on)",
    )
    # both spellings on every command: --no-picture on the stages, --no-pictures here
    p.add_argument(
        "--no-pictures", "--no-picture", action="store_true", help="skip every PNG"
    )
    _jobs_option(p, "processes for the nesting, the cut plans and the programs")
    p.set_defaults(
        func=_cmd_run,
        option_defaults={a.dest: a.default for a in p._actions},
        option_flags={  # --hold-apart/--no-hold-apart: either may have been given
            a.dest: "/".join(a.option_strings)
            if isinstance(a, argparse.BooleanOptionalAction)
            else a.option_strings[0]
            for a in p._actions
            if a.option_strings
        },
    )


_RUN_STAGE_OPTIONS = {
    "tessellate": ("sites", "isotropy", "seed", "size"),
    "beams": (
        "height",
        "height_tol",
        "heights",
        "min_length",
        "min_joint_angle",
        "parallel",
        "normals",
        "keep_clear",
        "hold_apart",
    ),
    "parts": ("radius_policy", "nesting", "no_disks", "nesting_effort", "keep_grain"),
}
"""The options of ``fabkit run`` that only the stage named changes; with ``--from`` a
later stage they would change nothing, and are refused rather than dropped."""


def _unused_run_options(args: argparse.Namespace) -> None:
    """Refuse options of stages that ``--from`` reuses: they would change nothing."""
    from fabkit.job import STAGES

    reused = STAGES[: STAGES.index(args.from_stage)]
    defaults, flags = args.option_defaults, args.option_flags
    given = [
        (stage, flags[dest])
        for stage in reused
        for dest in _RUN_STAGE_OPTIONS.get(stage, ())
        if getattr(args, dest) != defaults[dest]
    ]
    if "parts" in reused and args.up is not None:  # the assembly order's up
        given.append(("parts", "--up"))
    if given:
        first = given[0][0]
        one = len(given) == 1
        if len({stage for stage, _ in given}) == 1:
            named = ", ".join(flag for _, flag in given)
            whose = f"{'an option' if one else 'options'} of the {first} stage, which"
        else:
            named = ", ".join(f"{flag} ({stage})" for stage, flag in given)
            whose = "options of stages that"
        raise InvalidInputError(
            f"{named}: {whose} --from {args.from_stage} reuses, so "
            f"{'it' if one else 'they'} would change nothing; drop "
            f"{'it' if one else 'them'}, or run --from {first}"
        )


_STAGE_UNITS = {
    "tessellate": "Lloyd iterations",
    "beams": "beam iterations",
    "parts": "sheets",
    "gcode": "sheets",
    "booklet": "pages",
}


def _run_output(args: argparse.Namespace) -> Path:
    """The job folder of ``fabkit run``: -o, or out/<model name>."""
    if args.output is not None:
        return args.output
    return Path("out") / (args.mesh.stem if args.mesh is not None else "spot")


def _cmd_run(args: argparse.Namespace) -> int:
    import shlex

    from fabkit.gcode.machine import DEFAULT_MACHINE
    from fabkit.job import STAGES, run_job

    job = _run_output(args)
    _unused_run_options(args)
    # the tessellation reused, --up is the assembly order's (the parts stage's own)
    reuses_tessellation = args.from_stage in ("beams", "parts")
    runs = STAGES[STAGES.index(args.from_stage) :]

    def progress_for(stage: str):
        return _progress(f"{stage}: {_STAGE_UNITS[stage]}")

    def on_stage(stage: str, seconds: float) -> None:
        print(f"  {stage:<10} done in {seconds:.1f} s", flush=True)

    if args.machine is None:
        # --from booklet reuses the programs: the machine they were made for
        # (and so do --from parts and gcode: a laser job stays on its laser)
        made = (
            _programs_machine(job)
            if args.from_stage in ("parts", "gcode", "booklet")
            else None
        )
        args.machine = made or DEFAULT_MACHINE
    # a profile that does not load is said alone, before the job's first line
    from fabkit.gcode.machine import load_machine

    load_machine(args.machine)
    if args.material is not None:
        from fabkit.fab.material import load_material

        load_material(args.material)
    print(f"fabkit run: {job} ({args.machine})", flush=True)
    r = run_job(
        args.mesh,
        job,
        machine=args.machine,
        material=args.material,
        from_stage=args.from_stage,
        # only the stages that run take options (the others' were refused above)
        tessellate={
            "sites": args.sites,
            "isotropy": args.isotropy,
            "seed": args.seed,
            "size_mm": args.size,
            "up": args.up,
        }
        if "tessellate" in runs
        else None,
        beams=_beams_kwargs(args) if "beams" in runs else None,
        parts={
            "radius_policy": args.radius_policy,
            "nesting": args.nesting,
            "disks": not args.no_disks,
            "nesting_effort": args.nesting_effort,
            "keep_grain": args.keep_grain,
            **({"up": args.up} if reuses_tessellation and args.up is not None else {}),
        }
        if "parts" in runs
        else None,
        paper=args.paper,
        pictures=not args.no_pictures,
        jobs=args.jobs,
        progress_for=progress_for,
        on_stage=on_stage,
        command=shlex.join(["fabkit", *sys.argv[1:]]) if sys.argv[1:] else "",
    )
    s = r.summary
    t, mat, g = s["totals"], s["material"], s["geometry"]
    w, h = mat["sheet_mm"]
    print(
        f"{counted(t['parts'], 'part')} ({counted(t['beams'], 'beam')}, "
        f"{counted(t['disks'], 'support disk')}) on "
        f"{counted(t['sheets'], 'sheet')} of {mat['name']} ({w:g} x {h:g} mm), "
        "material use "
        f"{100 * t['utilisation']:.1f} %; planarity max {g['planarity_max_mm']:.1e} mm"
    )
    for sh in s["sheets"]:
        print(
            f"  sheet {sh['number']}: {counted(sh['parts'], 'part')}, "
            f"{100 * sh['utilisation']:.0f} %, {_duration(sh['time_s'])} on "
            f"{s['machine']} -> "
            + (
                f"{job / sh['engrave_program']} (engraving tool, first), then "
                if sh.get("engrave_program")
                else ""
            )
            + f"{job / sh['program']}"
        )
    print(
        f"  machine time {_duration(t['time_s'])} in all; worst cut deviation "
        f"{t['worst_deviation_mm']:.3f} mm; booklet {t['booklet_pages']} pages"
        if t["worst_deviation_mm"] is not None
        else f"  machine time {_duration(t['time_s'])} in all"
    )
    for note in s.get("operator_notes", []):
        print(f"  before you cut: {note}")
    for warning in s["warnings"]:
        print(f"  warning: {warning}")
    print(
        f"  wrote {job}/: design.json, polymesh.obj, beams.obj, beams.glb, parts.json, "
        "parts.glb, "
        f"sheets/ (.dxf .svg {'' if args.no_pictures else '.png '}.nc per sheet), "
        "assembly.pdf, report.md"
    )
    return EXIT_OK


def _add_send(sub: argparse._SubParsersAction) -> None:
    from fabkit.gcode.machine import DEFAULT_MACHINE

    p = sub.add_parser(
        "send",
        help="stream a G-code program to a GRBL controller",
        description=(
            "Pre-flight FILE.nc (the dry run on the machine profile and again from the "
            "controller's own work offsets ($#), the controller's settings and state, "
            "and with --check the controller's own check mode) "
            "before any motion line is sent, ask for confirmation, then stream it by "
            "character counting, showing progress; on a terminal, keys override the "
            "feed (+ - f), spindle or laser power (> < s) and rapids (r), 0 puts all "
            "back to 100 %. Ctrl-C holds the machine and asks "
            "whether to resume or abort. On error:N the machine is held and reset, "
            "the spindle switched off and the line named; on an alarm or a lost "
            "connection the last acknowledged line is named. Each stop names the line "
            "to resume from (--resume-from). Writes a JSON job log beside FILE.nc."
        ),
    )
    p.add_argument("program", type=_path, metavar="FILE.nc", help="the G-code program")
    p.add_argument(
        "--port",
        default=None,
        help="device path or pyserial URL (default: the machine profile's "
        "[connection] port)",
    )
    p.add_argument(
        "--baud",
        type=_positive_int,
        default=None,
        help="serial speed (default: the machine profile's [connection] baud_rate, "
        "115200 in the bundled ones)",
    )
    p.add_argument(
        "--machine",
        default=None,
        metavar="NAME|FILE.toml",
        help="machine profile (default: the one the program's fabkit header "
        f"names, else {DEFAULT_MACHINE})",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="also run the program through the controller's check mode ($C) first",
    )
    p.add_argument(
        "--resume-from",
        type=_positive_int,
        metavar="N",
        help="continue the program from line N, after a preamble that restores its "
        "modes, spindle and position",
    )
    p.add_argument(
        "--timeout",
        type=_positive_float,
        default=5.0,
        metavar="S",
        help="seconds of silence that count as a lost connection (default: 5)",
    )
    p.add_argument(
        "--home",
        action="store_true",
        help="home the machine ($H) before the pre-flight, asking first unless --yes: "
        "for a controller that comes up locked in Alarm (homing on, $22=1; an "
        "Arduino resets when the port is opened)",
    )
    p.add_argument(
        "--frame",
        action="store_true",
        help="after the pre-flight, trace the box of the job's feed moves once at "
        "its safe height, spindle or laser off, to check where it goes on the "
        "sheet; then ask again before the job",
    )
    p.add_argument("--yes", action="store_true", help="do not ask before motion")
    p.set_defaults(func=_cmd_send)


def _machine_of(program: Path, given: str | None, text: str | None = None) -> str:
    """``--machine`` of send and simulate: given, else the program's header's.

    fabkit's programs name the machine they were made for; a bundled one of that
    name is taken (and said), else one of the user's own of that name
    (:func:`fabkit.config.own_dir`); any other must be given as a file.
    ``text``: the program, where it is read already; else only its head is read
    (a file that cannot be read is the dry run's to report).
    """
    from fabkit.config import list_profiles
    from fabkit.gcode.machine import DEFAULT_MACHINE
    from fabkit.gcode.simulate import made_for

    if given is not None:
        return given
    if text is None:
        try:
            with program.open("rb") as f:
                text = f.read(4096).decode("utf-8", "replace").lstrip("\ufeff")
        except OSError:
            return DEFAULT_MACHINE
    made = made_for(text[:4096])
    if made is None:
        return DEFAULT_MACHINE
    line, name = made
    from fabkit.config import own_named

    named = own_named(name, "machines")
    if name in list_profiles("machines", own=False) and named:
        # the bundled profile takes the name, but one of the user's carries it too
        raise InvalidInputError(
            f"{program}: line {line}: made for {name}, the name of a bundled machine "
            f"and of your {named[0]}: give the one it was made for with --machine"
        )
    if name not in list_profiles("machines") and len(named) == 1:
        # found by the name inside the file, which the header carries, not its stem
        print(
            f"{program}: for {name}, as its header says: {named[0]} (--machine to "
            "change)",
            file=sys.stderr,
        )
        return str(named[0])
    if name not in list_profiles("machines"):
        from fabkit.config import own_dir

        raise InvalidInputError(
            f"{program}: line {line}: made for {name}, which is no bundled machine "
            f"and none of yours in {own_dir('machines')}: give its profile with "
            "--machine FILE.toml"
        )
    if name != DEFAULT_MACHINE:
        print(
            f"{program}: for {name}, as its header says (--machine to change)",
            file=sys.stderr,
        )
    return name


def _confirmed(question: str) -> bool:
    """Ask ``question [y/N]`` on the terminal; no answer (stdin closed) is no."""
    try:
        answer = input(f"{question} [y/N] ")
    except EOFError:  # no one at the terminal (stdin closed or /dev/null)
        answer = ""
        print()
    return answer.strip().lower() in ("y", "yes")


def _columns(stream) -> int:
    """The width of the terminal ``stream`` writes to; 0 where it says none."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return 0


class _StreamDisplay:
    """Live progress of a stream on stderr: a bar on a terminal, else a line per 10 %."""

    def __init__(self, *, laser: bool = False) -> None:
        self._bar = None
        self._drawn = 0.0
        self._shown = -1
        # a terminal that says it has no columns (some serial consoles, a bare pty)
        # draws an empty bar all job long: lines then, as to a file
        self._tty = sys.stderr.isatty() and _columns(sys.stderr) > 0
        self.laser = laser  # a held laser is off, whatever S the report carries

    def describe(self, p) -> str:
        text = f"{_duration(p.elapsed_s)} elapsed"
        if p.remaining_s is not None:
            text += f", {_duration(p.remaining_s)} left"
        s = p.status
        if s is not None:
            text += f", {s.state.value}" + (
                f":{s.sub_state}" if s.sub_state is not None else ""
            )
            if p.work_position is not None:
                x, y, z = p.work_position[:3]
                text += f" X{x:.2f} Y{y:.2f} Z{z:.2f}"
            elif s.mpos is not None:
                text += " MPos " + ",".join(f"{v:.2f}" for v in s.mpos)
            feed = p.feed_mm_min if p.feed_mm_min is not None else s.feed
            if feed is not None:
                text += f" F{feed:.0f}"
            if s.spindle is not None:
                text += f" S{s.spindle:g}"
                if self.laser and s.state.value in ("Hold", "Door"):
                    text += " (laser off while held)"
        overrides = getattr(p, "overrides", None)
        if overrides is not None and tuple(overrides) != (100, 100, 100):
            f, r, sp = overrides
            text += f", overrides feed {f} % rapids {r} % spindle {sp} %"
        return text

    def __call__(self, p) -> None:
        if self._tty:
            if self._bar is None:
                from tqdm import tqdm

                self._bar = tqdm(
                    total=p.total, desc="send", unit="line", file=sys.stderr
                )
            # called on every answer (hundreds a second): redraw ten times a second
            now = time.monotonic()
            if now - self._drawn >= 0.1 or p.acked == p.total:
                self._drawn = now
                self._bar.n = p.acked
                self._bar.set_postfix_str(self.describe(p), refresh=False)
                self._bar.refresh()
            return
        step = int(p.fraction * 10)
        if step > self._shown:
            self._shown = step
            print(
                f"send: {p.fraction:6.1%} ({p.acked}/{p.total} lines), "
                + self.describe(p),
                file=sys.stderr,
                flush=True,
            )

    def finish(self, p) -> None:
        """The last state, once the job is done.

        The 100 % line comes at the last answer, while the machine still runs what
        its planner holds: its position and spindle were not where the job ended.
        """
        if self._bar is not None:
            self._bar.n = p.acked
            self._bar.set_postfix_str(self.describe(p), refresh=False)
            self._bar.refresh()
        elif not self._tty:
            print(f"send: done, {self.describe(p)}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


class _Hangup:
    """SIGHUP and SIGTERM while a job streams: hold, then abort without asking.

    The terminal closed (or the process was told to end) while the machine ran, or
    sat held at the question: it was left held with the spindle on and a buffer
    full of moves. Now the hold completes and the abort resets it and switches the
    spindle or laser off, as the operator's ``a`` would.
    """

    def __init__(self) -> None:
        import threading

        self.gone = threading.Event()
        self.signum: int | None = None  # the one caught: SIGTERM ends send with 143
        self.streamer = None
        self.prompting = False
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        self.signum = signum
        self.gone.set()
        if self.streamer is not None:
            self.streamer.request_hold()
        if self.prompting:  # out of the question's readline: ask() aborts
            raise KeyboardInterrupt

    def __enter__(self) -> _Hangup:
        import signal

        for sig in (signal.SIGHUP, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


_PAUSE_COMMENT_LINES = 3
"""How many comment lines right above an M0 :func:`_pause_comments` reads."""


def _pause_comments(text: str, line: int) -> str:
    """What the comments at an M0 on ``line`` (1-based) say the pause is for.

    The M0 line's own comments, else those of the comment-only lines right above it
    (CAM posts write the tool change there: ``(T2 D=3.175 ...)``, ``(MSG, ...)``),
    joined with "; "; "" when there are none. GRBL 1.1 shows no comment, so the
    operator at the prompt learns it from here or not at all.
    """
    from fabkit.gcode.parser import comments, outside_comments, program_lines

    lines = program_lines(text)
    if not 1 <= line <= len(lines):
        return ""
    notes = comments(lines[line - 1])
    k = line - 1  # the line above, 1-based
    while not notes and k >= 1 and line - k <= _PAUSE_COMMENT_LINES:
        if outside_comments(lines[k - 1]).strip():
            break  # a line of code: the comments above it are not the M0's
        k -= 1
    for row in lines[k : line - 1]:  # none where the M0 line has its own
        notes += comments(row)
    return "; ".join(notes)


def _ask_hold(
    display: _StreamDisplay,
    keys=None,
    hangup: _Hangup | None = None,
    text: str = "",
):
    """The on_hold callback: ask the operator to resume or abort (abort on EOF, ^C).

    ``keys``: the :class:`~fabkit.control.keys.KeyReader` of the stream, paused
    while the question waits for a line. ``hangup``: once it has caught SIGHUP or
    SIGTERM, the answer is abort, unasked. ``text``: the program, whose comments
    at an M0 say what the pause is for (:func:`_pause_comments`).
    """
    import signal

    from fabkit.control.stream import ABORT, RESUME

    def question(p) -> str:
        if p.note is not None:  # asked again: the cycle start did not take
            what = p.note
        elif p.paused_at is not None:  # the program's own M0 (a tool change)
            what = f"program paused by M0 on line {p.paused_at}"
            if comment := _pause_comments(text, p.paused_at):
                what += f" ({comment})"
        else:
            what = f"machine held after line {p.line}"
        print(f"\nfabkit: {what} ({display.describe(p)})", file=sys.stderr)
        while True:
            print(
                "[r]esume or [a]bort, then Enter: ", end="", file=sys.stderr, flush=True
            )
            answer = sys.stdin.readline()
            if not answer:
                return ABORT  # no operator to answer: the safe choice
            answer = answer.strip().lower()
            if answer in ("r", "resume"):
                return RESUME
            if answer in ("a", "abort"):
                return ABORT

    def ask(p) -> str:
        if hangup is not None and hangup.gone.is_set():
            return ABORT  # nobody at the terminal any more
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        if hangup is not None:
            hangup.prompting = True
        try:
            with keys.paused() if keys is not None else contextlib.nullcontext():
                return question(p)
        except KeyboardInterrupt:
            return ABORT
        finally:
            if hangup is not None:
                hangup.prompting = False
            signal.signal(signal.SIGINT, previous)

    return ask


WARNINGS_SHOWN = 12
"""Dry-run warnings send prints before it asks; the rest are counted."""


def _warning_lines(simulation) -> list[str]:
    """The dry run's warnings, one line each, the first :data:`WARNINGS_SHOWN`."""
    found = [str(w) for w in simulation.warnings]
    shown = found[:WARNINGS_SHOWN]
    if len(found) > WARNINGS_SHOWN:
        more = len(found) - WARNINGS_SHOWN
        shown.append(f"and {counted(more, 'more warning')} (fabkit simulate lists all)")
    return shown


def _stop_hint(machine, simulation, stop, *, unit_mm: float = 1.0) -> str:
    """Where the tool stopped, from the last status report: the line to resume from.

    ``stop``: a :class:`~fabkit.control.stream.StopPoint`. GRBL answers a block when
    it takes it into its planner, so up to a planner's worth of answered lines may
    not have run; the tool's position names the move it was on
    (:func:`~fabkit.gcode.resume.line_at`), or, on none of them, the position.
    The moves around the tool are those up to the last line answered when the
    status report came (``stop.status_line``): on a dense program (0.2 mm moves at
    2500 mm/min) forty more lines may be answered between two reports, and a lost
    link ends the stream with a report that old. When it is older than
    ``stop.last_line``, the hint says where the tool was last seen (it may have
    gone on: resuming there cuts some moves again rather than skip any).
    The moves searched are those a planner of the size the controller's reports
    showed holds (``stop.planner_blocks``), or the profile's, if larger (grblHAL
    often holds 35 where GRBL holds 15).
    ``stop.refused``: the line the controller answered with an error. GRBL runs no
    part of it and goes on with the next, so the resume is never after it (unless
    the tool stopped before it), and the lines after it that ran started from
    somewhere the dry run did not. A tool seen on none of the moves searched is not
    taken to have reached it: the line is then not named.
    ``unit_mm``: the report's length unit (25.4 with ``$13=1``), for the machine
    position a report carries when no work offset came before the stop.
    """
    from fabkit.gcode.resume import line_at

    last_line, status, refused = stop.last_line, stop.status, stop.refused
    if last_line is None or status is None:
        return ""
    seen = last_line if stop.status_line is None else min(stop.status_line, last_line)
    stale = seen < last_line
    planner = max(machine.planner_blocks, int(stop.planner_blocks or 0))
    position = stop.work_position
    if position is None and status.mpos is not None:  # no WCO reported yet
        # the G54 the dry run started from: the controller's own ($#), read by the
        # pre-flight, wherever the operator zeroed it (not the profile's)
        origin = simulation.work_offset
        pairs = zip(status.mpos, origin, strict=False)
        position = tuple(m * unit_mm - o for m, o in pairs)
    stopped_at = None
    if position is not None:
        stopped_at = line_at(
            simulation.motion_list,
            position,
            work_offset_mm=simulation.work_offset,
            # and the first line not answered: GRBL answers a probe (G38.x) only
            # once it has run, and an arc once its last chord is in the planner
            last_line=seen + 1,
            # what the planner holds, the move it runs and the one being read
            window=planner + 2,
        )
    # unless the tool stopped before it came to the refused line (resume there)
    if (
        refused is not None
        and refused <= last_line
        and (stopped_at >= refused if stopped_at is not None else position is None)
    ):
        after = (
            f"; lines {refused + 1} to {last_line} were answered after it and "
            f"may have run from where line {refused} started, not from where it "
            "ends: check the work there"
            if refused < last_line
            else ""
        )
        return (
            f"; line {refused} did not run{after}; mend line {refused} and continue with "
            f"--resume-from {refused}"
        )
    if position is None:
        return ""
    if stopped_at is not None and stale:
        return (
            f"; the last status report (when line {seen} was the last answered) "
            f"had the tool on line {stopped_at}, and it may have gone on with what "
            f"the controller held, up to line {last_line}: check where it stands, "
            f"then continue with --resume-from {stopped_at} (moves it made after "
            "that are cut again)"
        )
    if stopped_at is not None:
        unrun = (
            f" (lines {stopped_at} to {last_line} were answered but had "
            "not run to their end)"
            if stopped_at < last_line
            else ""
        )
        return (
            f"; the tool stopped on line {stopped_at}{unrun}: continue with "
            f"--resume-from {stopped_at}"
        )
    where = " ".join(f"{a}{v:.3f}" for a, v in zip("XYZ", position, strict=False))
    before = (
        f" (line {refused}, which the controller refused, or one before it)"
        if refused is not None and refused <= last_line
        else ""
    )
    if refused is not None and refused < last_line:
        # off every move: most likely because the lines after the refused one ran
        # from where it started, and that is what the operator must check first
        before += (
            f"; lines {refused + 1} to {last_line} were answered after it and may "
            f"have run from where line {refused} started, not from where it ends: "
            "check the work there"
        )
    return (
        f"; the tool {'was last seen' if stale else 'stopped'} at work {where}, on "
        f"none of the last {planner + 1} moves up to line {seen}: find the line to "
        f"resume from in the program{before}"
    )


def _check_resumed_program(program: Path, log_path: Path, digest: str) -> None:
    """Refuse to resume a program that changed since its job log's last attempt.

    ``--resume-from N`` names a line of the program that stopped; the same number in
    a program written again (another nest, other cutting parameters) is another
    place. The job log's last ``start`` event records the SHA-256 of what was sent;
    a log from before the digest was recorded, or no log, is not checked.
    """
    import json

    last = None
    try:
        # line by line, and only the start events parsed: a long job's log holds two
        # events per block (a 1M-line program: 170 MB, 8 s and 490 MB read whole)
        with log_path.open("rb") as f:
            lines = [x for x in f if b'"start"' in x]
    except FileNotFoundError:
        return
    for raw in lines:
        line = raw.decode("utf-8", "replace")
        try:
            event = json.loads(line)
        except ValueError:
            continue  # a line cut short when the last attempt died
        if isinstance(event, dict) and event.get("event") == "start":
            last = event
    if last is None or not isinstance(last.get("sha256"), str):
        return
    if last["sha256"] != digest:
        when = last.get("t")
        at = (
            f" at {time.strftime('%Y-%m-%d %H:%M', time.localtime(when))}"
            if isinstance(when, int | float)
            else ""
        )
        raise InvalidInputError(
            f"{program}: --resume-from: the program is not the one its job log "
            f"{log_path.name} last sent{at} (its SHA-256 differs), so the line "
            "numbers may not match where that attempt stopped; send the program "
            "from its start, or resume the file that was sent"
        )


def _cmd_send(args: argparse.Namespace) -> int:
    import json
    import time as _time

    from fabkit.control.protocol import Alarm, Error, Ok
    from fabkit.control.stream import GrblClient, preflight_job
    from fabkit.gcode.machine import load_machine
    from fabkit.gcode.resume import resume_plan
    from fabkit.gcode.simulate import simulate, stock_work_zero
    from fabkit.gcode.source import read_program

    text = read_program(args.program)
    args.machine = _machine_of(args.program, args.machine, text)
    machine = load_machine(args.machine)
    if args.port is None:
        if not machine.port:
            raise InvalidInputError(
                f"--port: not given, and {machine.name}'s profile names no [connection] "
                "port; give --port (a device such as /dev/ttyUSB0 or COM3)"
            )
        args.port = machine.port
    if args.baud is None:
        args.baud = machine.baud_rate
    # on the profile, with a router program's Z0 on the stock its header names
    # the tool at machine zero: the pre-flight runs it again from where the
    # controller says the tool is, whenever that is elsewhere, so the start is
    # always known here (a G91 program's travel message is not to ask for --start,
    # which send does not have)
    simulation = simulate(
        text,
        machine,
        work_offset=stock_work_zero(text, machine),
        start=(0.0, 0.0, 0.0),
        spoilboard_is_error=True,  # refused unless the controller's frames differ
    )
    on_profile = simulation  # the dry run on the profile alone, for a pre-flight again
    resume = None
    if args.resume_from is not None:
        # where the work zeros are is the controller's to say: the pre-flight checks
        # the travel and the spoilboard from its frames (a program zeroed on the
        # stock, not where the profile puts G54, fails them here alone)
        errors = [e for e in simulation.errors if not e.of_frames]
        if errors:
            first = errors[0]
            raise InvalidInputError(
                f"{args.program}: line {first.line}: {first.message}; a program must "
                "pass the dry run before it is resumed"
            )
        resume = resume_plan(text, args.resume_from, machine)
    log_path = args.program.with_suffix(".log.jsonl")
    digest = hashlib.sha256(text.encode()).hexdigest()
    if args.resume_from is not None:
        _check_resumed_program(args.program, log_path, digest)
    with (
        GrblClient(args.port, args.baud, timeout_s=args.timeout) as client,
        # appended to: the record of where an earlier attempt stopped is kept
        log_path.open("a") as log_file,
    ):

        def log(event: dict) -> None:
            log_file.write(json.dumps(event) + "\n")
            log_file.flush()  # the log of a job that dies must hold its last event

        log(
            {
                "t": _time.time(),
                "event": "start",
                "program": str(args.program),
                "sha256": digest,
                "port": args.port,
                "machine": machine.name,
                "check": bool(args.check),
                "resume_from": args.resume_from,
            }
        )

        if args.home:
            question = f"Home {machine.name} now ($H moves every axis to its switch)?"
            if not args.yes and not _confirmed(question):
                print("not homed, not sent")
                return EXIT_REFUSED
            try:
                final = client.home()
            except KeyboardInterrupt:
                # the operator stops the machine: GRBL's homing cycle heeds no feed
                # hold, only a soft reset (it then says ALARM:6 and stays locked)
                client.write(b"\x18")
                log({"t": _time.time(), "event": "home", "reply": "interrupted"})
                print(
                    "fabkit: interrupted: --home: fabkit sent a soft reset, which "
                    "stops the homing cycle (the controller stays locked, ALARM:6); "
                    "not sent",
                    file=sys.stderr,
                )
                return EXIT_INTERRUPTED
            reply = (
                f"{'error' if isinstance(final, Error) else 'ALARM'}:{final.code} "
                f"({final.meaning})"
                if isinstance(final, Error | Alarm)
                else "ok"
            )
            log({"t": _time.time(), "event": "home", "reply": reply})
            if not isinstance(final, Ok):
                why = (
                    "homing is off on the controller ($22=0): home it by hand, or "
                    "unlock it with $X once you know where the tool is"
                    if isinstance(final, Error) and final.code == 5
                    else "check the limit switches and their wiring, and the homing "
                    "settings ($23-$27)"
                    if isinstance(final, Alarm)
                    else "it must be Idle or in Alarm to home"
                )
                print(
                    f"fabkit: refused: --home: $H got {reply}: {why}", file=sys.stderr
                )
                return EXIT_REFUSED
            print(f"homed {machine.name}")

        def preflighted(check: bool):
            """The job's pre-flight from where the tool stands; None (said) if refused."""
            found = preflight_job(
                client,
                machine,
                text,
                check=check,
                simulation=on_profile,
                resume_from=None if resume is None else args.resume_from,
            )
            log({"t": _time.time(), "event": "preflight", "problems": found.problems})
            for line in found.problems:
                print(f"fabkit: refused: {args.program}: {line}", file=sys.stderr)
            return None if found.problems else found

        checked = preflighted(args.check)
        if checked is None:
            return EXIT_REFUSED
        # the dry run from the controller's own offsets, tool position and modes
        simulation = checked.simulation
        if checked.resume is not None:  # made for the controller's own frames
            resume = checked.resume
        if args.check:
            print(f"{args.program}: the controller's check mode found no error")
        if resume is not None:
            log(
                {
                    "t": _time.time(),
                    "event": "resume-from",
                    "line": resume.line,
                    "preamble": list(resume.preamble),
                }
            )
            print(
                f"resuming {args.program} at line {resume.line} after: "
                + "; ".join(resume.preamble)
            )
        # what the dry run warns of (a rapid below the stock, the spindle off while
        # cutting, a laser power above $30) is the operator's to weigh before it goes
        for line in [*checked.notes, *_warning_lines(simulation)]:
            print(f"fabkit: warning: {args.program}: {line}", file=sys.stderr)
        for note in simulation.operator_notes:  # asked by the program's own header
            print(f"fabkit: before it goes: {note}", file=sys.stderr)
        if args.frame:
            code = _send_frame(client, machine, args, simulation, log)
            if code is not None:
                return code
            # the frame moved the tool: the job's pre-flight again from there
            checked = preflighted(False)
            if checked is None:
                return EXIT_REFUSED
            simulation = checked.simulation
            resume = checked.resume or resume
        if not args.yes and not _confirmed(
            f"Send {args.program} to {args.port} ({machine.name})?"
        ):
            print("not sent")
            return EXIT_REFUSED
        hangup = _Hangup()
        try:
            result = _stream_job(
                client,
                machine,
                text,
                simulation=simulation,
                report_inches=checked.report_inches,
                log=log,
                resume=resume,
                hangup=hangup,
            )
        except ConnectionLostError as err:
            # the last answered line may be up to a planner ahead of the tool (a
            # board that lost power never ran those): where the last status put it
            unit = 25.4 if checked.report_inches else 1.0
            hint = ""
            if err.stop is not None:
                hint = _stop_hint(machine, simulation, err.stop, unit_mm=unit)
            print(f"fabkit: error: {err}{hint}", file=sys.stderr)
            return EXIT_ERROR

    def stop_hint() -> str:  # where the tool stopped: worked out once it is said
        return _stop_hint(
            machine,
            simulation,
            result.stop,
            unit_mm=25.4 if checked.report_inches else 1.0,
        )

    tool = "laser" if machine.is_laser else "spindle"
    if result.error is not None:
        print(
            f"fabkit: error: {args.program}: {result.error}; the machine was held "
            f"and reset, {len(result.in_controller)} lines sent after it discarded"
            f"{f', {tool} and coolant off' if result.switched_off else ''}{stop_hint()}",
            file=sys.stderr,
        )
        return EXIT_ERROR
    last = (
        f"last acknowledged line {result.last_acked_line}"
        if result.last_acked_line is not None
        else "no program line was acknowledged"  # the resume preamble, say
    )
    if result.probe_stop is not None:
        print(
            f"fabkit: error: {args.program}: {result.probe_stop}; nothing after it "
            f"was sent, the machine is at rest where the probe stopped; {last}; "
            "put the plate where the program expects it and send the job again",
            file=sys.stderr,
        )
        return EXIT_ERROR
    if result.alarm is not None:
        print(
            f"fabkit: error: {args.program}: ALARM:{result.alarm.code} "
            f"({result.alarm.meaning}); {last}; {_alarm_way_out(result.alarm.code)}"
            f"{stop_hint()}",
            file=sys.stderr,
        )
        return EXIT_ERROR
    if result.aborted:
        if result.paused_at is not None:  # at the program's own M0
            # every line before it ran to its end, so the tool is not "on" an
            # earlier line whose end it stands at
            hint = (
                f"; the program was paused by M0 on line {result.paused_at}, every "
                f"line before it had run: continue with --resume-from "
                f"{result.paused_at}"
            )
        else:
            hint = stop_hint()
        print(
            f"fabkit: aborted: {args.program}: the controller was reset"
            f"{f' and the {tool} switched off' if result.switched_off else ''}; "
            f"{last}, {len(result.in_controller)} lines sent after it discarded{hint}",
            file=sys.stderr,
        )
        import signal

        return EXIT_TERMINATED if hangup.signum == signal.SIGTERM else EXIT_INTERRUPTED
    print(
        f"{args.program}: {result.lines_acked} of {result.lines_total} blocks "
        f"acknowledged in {result.elapsed_s:.1f} s; job log {log_path}"
    )
    return EXIT_OK


def _stream_job(
    client,
    machine,
    text: str,
    *,
    simulation,
    report_inches: bool,
    log=None,
    resume=None,
    hangup: _Hangup | None = None,
):
    """Stream ``text`` with the operator's controls; the :class:`StreamResult`.

    ``hangup``: the :class:`_Hangup` to catch SIGHUP / SIGTERM with, so that the
    caller can tell which ended the job (a new one if not given).

    The one way ``send`` streams, the job and its ``--frame`` alike: a live display,
    Ctrl-C to hold and the question to resume or abort, override keys on a terminal,
    and SIGHUP / SIGTERM to hold and abort. A job that ends well shows the state it
    ended in (the last answer comes while the planner still runs its moves).
    :class:`~fabkit.errors.ConnectionLostError` is raised with the display closed.
    """
    import signal

    from fabkit.control.keys import KEY_HELP, KeyReader, override_commands
    from fabkit.control.stream import Streamer

    display = _StreamDisplay(laser=machine.is_laser)

    def on_key(key: str) -> None:
        for command in override_commands(key, streamer.overrides):
            streamer.request_override(command)

    keys = KeyReader(on_key)
    hangup = hangup or _Hangup()
    streamer = Streamer(
        client,
        text,
        rx_buffer=machine.rx_buffer_bytes,
        log=log,
        on_progress=display,
        on_hold=_ask_hold(display, keys, hangup, text),
        on_notice=lambda text: print(f"\nfabkit: {text}", file=sys.stderr),
        simulation=simulation,
        resume=resume,
        report_inches=report_inches,
    )
    previous = signal.signal(signal.SIGINT, lambda *_: streamer.request_hold())
    hangup.streamer = streamer
    try:
        with keys, hangup:
            if keys.active:
                print(KEY_HELP, file=sys.stderr)
            result = streamer.run()
        if result.ok:  # an alarm or an abort says its own last word
            display.finish(streamer.progress())
        return result
    finally:
        signal.signal(signal.SIGINT, previous)
        display.close()


def _send_frame(client, machine, args, simulation, log) -> int | None:
    """Trace the job's box (``send --frame``); an exit status, or None to go on.

    The frame program is pre-flighted like any job, then streamed with the same
    hold and abort; any stop ends ``send`` before the job.
    """
    import time as _time

    from fabkit.control.stream import preflight_job
    from fabkit.gcode.frame import frame_program

    frame = frame_program(simulation, machine)
    height = (
        f"at machine Z{frame.z_mm:.1f} (the job's safe height)"
        if frame.z_mm is not None
        else "at the tool's height"
    )
    where = f"{frame.describe()}, {height}, spindle or laser off"
    if not args.yes and not _confirmed(f"Trace the job's outline first ({where})?"):
        print("not framed, not sent")
        return EXIT_REFUSED
    checked = preflight_job(client, machine, frame.text)
    if checked.problems:
        for line in checked.problems:
            print(f"fabkit: refused: --frame: {line}", file=sys.stderr)
        return EXIT_REFUSED
    hangup = _Hangup()
    try:
        result = _stream_job(
            client,
            machine,
            frame.text,
            simulation=checked.simulation,
            report_inches=checked.report_inches,
            hangup=hangup,
        )
    except ConnectionLostError as err:
        print(f"fabkit: error: --frame: {err}; the job was not sent", file=sys.stderr)
        return EXIT_ERROR
    log(
        {
            "t": _time.time(),
            "event": "frame",
            "low": frame.low,
            "high": frame.high,
            "z": frame.z_mm,
            "ok": result.ok,
        }
    )
    if not result.ok:
        why = (
            "aborted"
            if result.aborted
            else f"{result.error}"
            if result.error is not None
            else f"ALARM:{result.alarm.code} ({result.alarm.meaning})"
            if result.alarm is not None
            else "stopped"
        )
        print(f"fabkit: --frame: {why}; the job was not sent", file=sys.stderr)
        if not result.aborted:
            return EXIT_ERROR
        import signal

        # a SIGTERM ends send with 143 during the frame too, as the README says
        return EXIT_TERMINATED if hangup.signum == signal.SIGTERM else EXIT_INTERRUPTED
    print(f"framed {args.program}: {frame.describe()}")
    return None


def _add_virtual(sub: argparse._SubParsersAction) -> None:
    from fabkit.gcode.machine import DEFAULT_MACHINE

    p = sub.add_parser(
        "virtual-grbl",
        help="run a virtual GRBL 1.1 on a pseudo terminal",
        description=(
            "A virtual GRBL 1.1 controller on a pseudo terminal, for rehearsals and "
            "tests: connect fabkit send (or any sender) to the device path it prints. "
            "Ctrl-C stops it."
        ),
    )
    p.add_argument(
        "--machine",
        default=DEFAULT_MACHINE,
        metavar="NAME|FILE.toml",
        help=f"the machine it stands in for: its travel, rates and settings "
        f"(default: {DEFAULT_MACHINE})",
    )
    p.add_argument(
        "--speed",
        type=_speed,
        default="realtime",
        help="realtime, instant, or a multiplier such as 10 (default: realtime)",
    )
    p.add_argument(
        "--baud", type=_positive_int, default=None, help="throttle to this baud rate"
    )
    p.add_argument(
        "--homing-lock",
        action="store_true",
        help="come up locked in Alarm until $H or $X, as GRBL with homing on does "
        "after power-up (rehearses fabkit send --home)",
    )
    p.add_argument(
        "--stock",
        type=_non_negative_float,
        default=0.0,
        metavar="MM",
        help="the stock's thickness: G54's Z on its top, as you zero it for fabkit's "
        "router programs (default: 0, the profile's work origin on the spoilboard)",
    )
    p.add_argument(
        "--touch-plate",
        type=_non_negative_float,
        default=None,
        metavar="MM",
        help="a touch plate this thick on the stock's top, under the whole travel, "
        "wired to the probe input: G38.2 Z- stops on it and reports [PRB:...:1] "
        "(rehearses a touch-plate program; default: no plate, so G38.2 ends in "
        "ALARM:5)",
    )
    p.set_defaults(func=_cmd_virtual)


def _cmd_virtual(args: argparse.Namespace) -> int:
    import threading

    from fabkit.control.virtual import VirtualGrbl
    from fabkit.gcode.machine import load_machine

    machine = load_machine(args.machine)
    with VirtualGrbl(
        machine,
        speed=args.speed,
        baud=args.baud,
        homing_lock=args.homing_lock,
        stock_mm=args.stock,
        touch_plate_mm=args.touch_plate,
        rx_buffer_bytes=machine.rx_buffer_bytes,
        planner_blocks=machine.planner_blocks,
    ) as vg:
        print(
            f"virtual GRBL 1.1 ({args.machine}) on {vg.port}; Ctrl-C stops it",
            flush=True,
        )
        threading.Event().wait()
    return EXIT_OK


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    from fabkit.gcode.machine import DEFAULT_MACHINE, list_machines

    p = sub.add_parser(
        "simulate",
        help="dry-run a G-code program on a machine profile",
        description=(
            "Check FILE.nc the way GRBL 1.1 would (every line it rejects is an error "
            "with its line and GRBL's error number), time it with GRBL's motion model, "
            "check every move against the machine's travel, and warn about cuts with "
            "the spindle off, rapids below the stock surface, the laser on during G0 "
            "and feeds above the machine's rates. Exit status 1 when there are errors."
        ),
    )
    p.add_argument("program", type=_path, metavar="FILE.nc", help="the G-code program")
    p.add_argument(
        "--machine",
        default=None,
        metavar="NAME|FILE.toml",
        help=f"machine profile: {', '.join(list_machines())} or a .toml file "
        f"(default: the one the program's fabkit header names, else "
        f"{DEFAULT_MACHINE})",
    )
    p.add_argument(
        "--laser-mode",
        choices=("on", "off"),
        default=None,
        help="the controller's $32 (default: the profile's)",
    )
    p.add_argument(
        "--work-origin",
        type=_triple,
        default=None,
        metavar="X,Y,Z",
        help="machine position of G54's zero, mm (default: the profile's)",
    )
    p.add_argument(
        "--start",
        type=_triple,
        default=None,
        metavar="X,Y,Z",
        help="machine position of the tool when the program starts, mm (default: "
        "machine zero, where homing leaves it); the first move and every G91 move "
        "start from it",
    )
    p.add_argument(
        "--wcs",
        type=_wcs,
        action="append",
        default=[],
        metavar="G55=X,Y,Z",
        help="machine position of another coordinate system's zero (G55-G59), as "
        "the controller's $# reports it; repeat for each (default: machine zero, as "
        "on a controller where it was never set)",
    )
    p.add_argument("--preview", type=_path, metavar="PNG", help="write a picture")
    p.add_argument(
        "--verify-against",
        type=_path,
        metavar="SHEET.dxf",
        help="compare the pieces the program cuts free with the parts of a cut plan",
    )
    p.add_argument(
        "--tool-diameter",
        type=_positive_float,
        metavar="MM",
        help="router bit diameter, or the laser's kerf, for --verify-against (default: "
        "the one a fabkit program's header names)",
    )
    p.add_argument(
        "--thickness",
        type=_positive_float,
        metavar="MM",
        help="stock thickness (routers: moves at or below -MM cut through; default: "
        "the one a fabkit program's header names)",
    )
    p.add_argument(
        "--tolerance",
        type=_positive_float,
        default=0.05,
        metavar="MM",
        help="largest deviation --verify-against accepts (default: 0.05 mm)",
    )
    p.add_argument(
        "--json", action="store_true", help="print the result as JSON on stdout"
    )
    p.set_defaults(func=_cmd_simulate)


def _float_from(text: str, *, zero: bool) -> float:
    """An option's number: finite, > 0 (or >= 0 with ``zero``)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not ((value >= 0 if zero else value > 0) and math.isfinite(value)):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected a finite number {'>=' if zero else '>'} 0"
        )
    return value


def _path(text: str) -> Path:
    """A file or folder named on the command line; an empty name is refused.

    ``-o ""`` had written a job into the current folder without a word.
    """
    if not text.strip():
        raise argparse.ArgumentTypeError(
            "an empty path: give a name (. for the current folder)"
        )
    return Path(text)


def _positive_float(text: str) -> float:
    return _float_from(text, zero=False)


def _non_negative_float(text: str) -> float:
    return _float_from(text, zero=True)


def _joint_angle(text: str) -> float:
    value = _non_negative_float(text)
    if value >= 110:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected an angle in [0, 110) degrees (three beams share 360)"
        )
    return value


MAX_SIZE_MM = 1e6
"""The largest --size taken: a kilometre; beyond it a model's coordinates would pass
for a damaged job file's (design.json refuses them beyond 1e7 mm)."""


def _model_size(text: str) -> float:
    value = _positive_float(text)
    if value > MAX_SIZE_MM:
        raise argparse.ArgumentTypeError(
            f"{text!r}: larger than any structure fabkit makes (at most "
            f"{MAX_SIZE_MM:.0f} mm, a kilometre); give the longest side in millimetres"
        )
    return value


def _triple(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected X,Y,Z in mm, e.g. -795,-795,-80"
        )
    return values  # type: ignore[return-value]


def _mm2(value: float) -> str:
    """``value`` to 0.01 mm, never ``-0.00`` (a -1e-12 left by an arc's points).

    >>> _mm2(-1e-12), _mm2(-0.004), _mm2(-0.006), _mm2(12.345)
    ('0.00', '0.00', '-0.01', '12.35')
    """
    return f"{round(float(value), 2) + 0.0:.2f}"


def _xyz(xyz: Sequence[float]) -> str:
    return ",".join(f"{v:g}" for v in xyz)


def _wcs(text: str) -> tuple[int, tuple[float, float, float]]:
    name, _, xyz = text.partition("=")
    name = name.strip().upper()
    if name not in ("G55", "G56", "G57", "G58", "G59"):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected G55..G59=X,Y,Z in mm, e.g. G55=-400,-400,-60 (G54 "
            "is --work-origin)"
        )
    return int(name[1:]) * 10, _triple(xyz)


def _check_picture_path(path: Path, option: str) -> None:
    """A PNG to write: a .png name in a folder that is there (before any work)."""
    if path.is_dir():
        raise InvalidInputError(f"{option} {path}: is a folder; give a file name")
    if path.suffix.lower() != ".png":
        raise InvalidInputError(
            f"{option} {path}: the picture is a PNG; give a name ending in .png"
        )
    if not path.parent.is_dir():
        raise InvalidInputError(
            f"{option} {path}: the folder {path.parent} does not exist; make it first"
        )


def _cmd_simulate(args: argparse.Namespace) -> int:
    import json

    from fabkit.pipeline import simulate_program

    laser = None if args.laser_mode is None else args.laser_mode == "on"
    if args.preview is not None:
        _check_picture_path(args.preview, "--preview")
    given: dict[int, tuple[float, float, float]] = {}
    for code, xyz in args.wcs:
        if code in given and given[code] != xyz:
            raise InvalidInputError(
                f"--wcs G{code // 10} given twice, at {_xyz(given[code])} and "
                f"{_xyz(xyz)}: give each coordinate system once"
            )
        given[code] = xyz
    args.machine = _machine_of(args.program, args.machine)
    try:
        sim = simulate_program(
            args.program,
            machine=args.machine,
            laser_mode=laser,
            work_origin=args.work_origin,
            work_offsets=given,
            start=args.start,
            preview=args.preview,
        )
    except FabkitError as err:
        if args.json:  # a script reading stdout gets an answer too, not nothing
            error = {"line": None, "message": str(err), "code": None, "more": 0}
            doc = {"program": str(args.program), "ok": False, "errors": [error]}
            print(json.dumps(doc, indent=1))
        raise
    check = None
    if args.verify_against is not None:
        from fabkit.gcode.simulate import stock_of, tool_of
        from fabkit.gcode.source import read_program
        from fabkit.pipeline import verify_program

        # fabkit's programs name their tool (or kerf) and stock in the header
        head = read_program(args.program)
        tool = args.tool_diameter if args.tool_diameter is not None else tool_of(head)
        if tool is None:
            raise InvalidInputError(
                "--verify-against needs --tool-diameter (the bit, or the laser's kerf): "
                f"{args.program} does not name it in a fabkit header"
            )
        thickness = args.thickness if args.thickness is not None else stock_of(head)
        check = verify_program(
            sim,
            args.verify_against,
            tool_diameter_mm=tool,
            thickness_mm=thickness,
        )
    verified = check is None or (
        not check.problems
        and check.worst_mm is not None
        and check.worst_mm <= args.tolerance
    )
    if args.json:
        doc = {"program": str(args.program), **sim.to_json()}
        if check is not None:
            doc["verification"] = {
                "against": str(args.verify_against),
                "worst_mm": check.worst_mm,
                "worst_part": check.worst_part_id,
                "parts": {c.part_id: c.worst_mm for c in check.parts},
                "problems": list(check.problems),
                "ok": verified,
            }
        print(json.dumps(doc, indent=1))
        return EXIT_OK if sim.ok and verified else EXIT_ERROR
    print(
        f"{args.program}: {sim.lines} lines, {sim.motions} motions on {sim.machine}"
        f" ({'laser' if sim.laser_mode else 'spindle'} mode)"
    )
    waits = (
        f"; {_duration(sim.link_wait_s)} of it waiting for lines over the serial link"
        if sim.link_wait_s >= max(1.0, 0.005 * sim.time_s)
        else ""
    )
    print(f"  estimated time {_duration(sim.time_s)} (GRBL 1.1 planner model{waits})")
    print(
        f"  cut {sim.cut_mm / 1000:.2f} m, all feed moves {sim.feed_mm / 1000:.2f} m, "
        f"rapids {sim.rapid_mm / 1000:.2f} m"
    )
    if sim.work_extents is not None:
        lo, hi = sim.work_extents
        print(
            "  extents (work): "
            + ", ".join(
                f"{a} {_mm2(lo[k])} .. {_mm2(hi[k])}" for k, a in enumerate("XYZ")
            )
            + " mm"
        )
    for w in sim.warnings:
        print(f"  warning: {w}")
    for note in sim.operator_notes:
        print(f"  before it runs: {note}")
    if args.preview:
        print(f"  wrote {args.preview}")
    if check is not None:
        freed = sum(c.freed for c in check.parts)
        print(
            f"  cut verification against {args.verify_against}: {freed} of "
            f"{counted(len(check.parts), 'part')} freed; worst deviation "
            + (
                "-"
                if check.worst_mm is None
                else f"{check.worst_mm:.4f} mm ({check.worst_part_id})"
            )
        )
        for c in check.parts:
            worst = "not freed" if c.worst_mm is None else f"{c.worst_mm:.4f} mm"
            print(f"    {c.part_id:<8} {worst}")
        for line in check.problems:
            print(f"  problem: {line}")
    if sim.errors:
        for e in sim.errors:
            print(f"fabkit: error: {args.program}: {e}", file=sys.stderr)
        return EXIT_ERROR
    if not verified:
        hint = ""
        if args.thickness is not None and not any(c.freed for c in check.parts):
            hint = (
                f"; no part came free at --thickness {args.thickness:g}: where "
                "holding tabs keep the parts in the sheet, the tool goes all round "
                "only down to the tops of the tabs; give that depth (the thickness "
                "less the tab height)"
            )
        print(
            f"fabkit: error: {args.program}: the cut differs from "
            f"{args.verify_against} by more than {args.tolerance} mm or misses parts"
            f"{hint}",
            file=sys.stderr,
        )
        return EXIT_ERROR
    print("  no errors")
    return EXIT_OK


def _add_design(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "design",
        help="tessellate and beams in one call",
        description="Run `fabkit tessellate` and then `fabkit beams` on its output.",
    )
    _tessellate_options(p)
    _beams_options(p)
    _output_options(p, "skip the pictures")
    p.set_defaults(func=_cmd_design)


def _cmd_design(args: argparse.Namespace) -> int:
    from fabkit.pipeline import design_options

    # refused before anything is made
    design_options(
        args.mesh,
        sites=args.sites,
        size_mm=args.size,
        up=args.up,
        **_beams_kwargs(args),
    )
    status = _cmd_tessellate(args)
    if status != EXIT_OK:
        return status
    args.design = args.output
    return _cmd_beams(args)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fabkit",
        description="From a 3D surface to flat CNC-cut beams: tessellate, build beams, "
        "nest, cut, stream to GRBL, print the assembly booklet.",
    )
    parser.add_argument("--version", action="version", version=f"fabkit {__version__}")
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="say more (-vv: per-iteration detail)",
    )
    parser.add_argument(
        "--debug", action="store_true", help="show a traceback on errors"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_tessellate(sub)
    _add_beams(sub)
    _add_design(sub)
    _add_parts(sub)
    _add_booklet(sub)
    _add_gcode(sub)
    _add_run(sub)
    _add_simulate(sub)
    _add_send(sub)
    _add_virtual(sub)
    _add_profiles(sub)
    # and after the command too (`fabkit run --debug`): left unset there unless given,
    # so that `fabkit -v run` keeps its -v
    for command in sub.choices.values():
        command.add_argument(
            "-v",
            "--verbose",
            action="count",
            default=argparse.SUPPRESS,
            help="say more (-vv: per-iteration detail)",
        )
        command.add_argument(
            "--debug",
            action="store_true",
            default=argparse.SUPPRESS,
            help="show a traceback on errors",
        )
    return parser


def _add_profiles(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "profiles",
        help="the material and machine profiles there are, and their files",
        description=(
            "List the material profiles (--material NAME) and machine profiles "
            "(--machine NAME) that a bare name finds: the bundled ones, then your "
            "own, each with its description and file (copy one to make your own), "
            "and the folders your own go in."
        ),
    )
    p.set_defaults(func=_cmd_profiles)


def _cmd_profiles(args: argparse.Namespace) -> int:
    from fabkit.config import find_profile, list_profiles, name_in_file, own_dir
    from fabkit.errors import ProfileError
    from fabkit.fab.material import load_material
    from fabkit.gcode.machine import load_machine

    for kind, option, load in (
        ("profiles", "--material", load_material),
        ("machines", "--machine", load_machine),
    ):
        print(f"{'materials' if kind == 'profiles' else 'machines'} ({option} NAME):")
        names = list_profiles(kind)
        width = max((len(n) for n in names), default=0)
        for name in names:
            path = find_profile(name, kind)
            try:
                about = load(name).description or "(no description)"
            except ProfileError as err:  # one of the user's, broken: say how
                about = f"NOT USABLE: {err}"
            print(f"  {name:<{width}}  {about}\n  {'':<{width}}  {path}")
            inner = name_in_file(path)
            if inner is not None and inner != name and path.parent == own_dir(kind):
                print(
                    f'  {"":<{width}}  its name = "{inner}" is what programs and '
                    f"reports carry, not {name}: make the two the same"
                )
        hidden = sorted(
            n
            for n in list_profiles(kind, own=False)
            if (own_dir(kind) / f"{n}.toml").is_file()
        )
        for name in hidden:
            print(
                f"  {own_dir(kind) / name}.toml is not used: the bundled {name} takes "
                "its name (rename yours)"
            )
        print(f"  your own: NAME.toml in {own_dir(kind)}")
    print(
        "(bundled names come first; set FABKIT_CONFIG_DIR for another folder of your "
        "own, or give any profile as a path to its .toml file)"
    )
    return EXIT_OK


_TRIPLE_OPTIONS = ("--work-origin", "--start")
_NEGATIVE_TRIPLE = re.compile(r"-[0-9.][0-9.eE+-]*(,[-+]?[0-9.][0-9.eE+-]*)*")


def _join_axes(argv: Sequence[str]) -> list[str]:
    """``--up -Z`` as ``--up=-Z``, ``--start -300,-200,0`` as ``--start=-300,...``.

    argparse would take a value that starts with ``-`` for an option.
    """
    out: list[str] = []
    skip = False
    for k, arg in enumerate(argv):
        if skip:
            skip = False
            continue
        nxt = argv[k + 1] if k + 1 < len(argv) else ""
        if (arg == "--up" and nxt.upper() in ("-X", "-Y", "-Z")) or (
            arg in _TRIPLE_OPTIONS and _NEGATIVE_TRIPLE.fullmatch(nxt)
        ):
            out.append(f"{arg}={nxt}")
            skip = True
        else:
            out.append(arg)
    return out


def _os_error(err: OSError) -> str:
    """One line for a refused file operation: the path(s), the reason, a way out."""
    reason = err.strerror or str(err)
    if err.filename is None:
        return reason
    where = str(err.filename)
    if getattr(err, "filename2", None) is not None:
        where += f" -> {err.filename2}"
    hint = {
        errno.ENOENT: "check the path: a folder on it does not exist",
        errno.ENOTDIR: "check the path: part of it is a file, not a folder",
        errno.EISDIR: "give a file name, not a folder",
        errno.EACCES: "choose a place you may write to",
        errno.EPERM: "choose a place you may write to",
        errno.ENOSPC: "free some disk space",
        errno.EROFS: "choose a writable place",
    }.get(err.errno, "check the path")
    if err.errno == errno.ENOTDIR:  # name the file that stands where a folder must
        path = Path(err.filename)
        blocking = next(
            (p for p in (*reversed(path.parents), path) if p.is_file()), None
        )
        if blocking is not None:
            hint = f"{blocking} is a file, not a folder: choose another place"
    return f"{where}: {reason}; {hint}"


def _alarm_way_out(code: int) -> str:
    """What to do after GRBL's ALARM:``code`` (it answers nothing more till reset)."""
    if code == 2:  # soft limit: GRBL stopped before the move, the position is kept
        return (
            "the position is kept: reset the controller (Ctrl-X), unlock it ($X), and "
            "find why the program goes past the travel"
        )
    if code in (4, 5):  # probe
        return "check the probe and its wiring, then reset the controller and unlock"
    # a hard limit, a reset while moving, a failed homing: steps may have been lost
    return (
        "the position may be lost: reset the controller (Ctrl-X) and home it again "
        "(fabkit send --home) before the job goes again"
    )


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process stands, so that cleanups run."""


def _terminated(signum, frame) -> None:
    raise _Terminated


JOB_WRITERS = {
    "tessellate": "output",
    "design": "output",
    "run": "output",
    "beams": "design",
    "parts": "design",
    "gcode": "design",
    "booklet": "design",
}
"""The commands that write a job folder, and the argument naming it."""


@contextlib.contextmanager
def _job_lock(args: argparse.Namespace):
    """Hold a lock on the job folder while a command writes it (after checking it).

    A second fabkit on the same folder is refused in one line rather than mixing
    two runs' files (two runs at once had made a design.json of one seed's mesh and
    the other's beams, which the parts stage took).

    The lock is flock(2) on the folder itself (no lock file is left behind; it goes
    when the process ends, however it ends). A folder that does not exist yet is made
    here and locked (it was left unlocked for the command to make, and a second run
    started on the same new folder a moment later took the lock and wrote it beside
    the first); made empty and left empty (a refused command), it goes again.
    """
    name = JOB_WRITERS.get(args.command)
    job = getattr(args, name, None) if name else None
    if args.command == "run":  # its default folder is locked too
        job = _run_output(args)
    if job is not None and name == "design" and Path(job).exists():
        if not Path(job).is_dir():  # it had been told to tessellate into the file
            raise InvalidInputError(
                f"{job}: a file, not a job folder; give the folder `fabkit run -o` "
                "or `fabkit tessellate -o` made"
            )
        if not os.access(job, os.W_OK):  # before the work, not after it (25 s)
            raise InvalidInputError(
                f"{job}: the job folder is not writable; copy it to a place you may "
                "write to, or change its permissions"
            )
    made: list[Path] = []  # the folders made here, the deepest first
    if job is not None and name == "output" and not os.path.lexists(job):
        missing = Path(job).absolute()
        while not os.path.lexists(missing):
            made.append(missing)
            missing = missing.parent
        try:
            Path(job).mkdir(parents=True)
        except OSError:  # a file in the way, no permission: the command names it
            made.clear()
    if job is None or not Path(job).is_dir():
        yield
        return
    import fcntl

    fd = os.open(job, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InvalidInputError(
                f"{job}: another fabkit command is writing this job; wait for it to "
                "finish, or write to another folder (-o)"
            ) from None
        except OSError as err:  # a file system without locks (some network ones)
            logging.getLogger(__name__).info("%s: not locked (%s)", job, err)
        yield
    finally:
        os.close(fd)
        for folder in made:  # a refused command writes nothing, not even its folder
            try:
                folder.rmdir()
            except OSError:  # the command wrote in it: the job stays
                break


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(_join_axes(sys.argv[1:] if argv is None else argv))
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    # a SIGTERM (`timeout`, a service manager) ends a command as Ctrl-C does: a
    # stage's temporary files go and no half-made output is left, a homing cycle
    # gets its soft reset (it had no handler); `send` streaming has its own
    before = signal.signal(signal.SIGTERM, _terminated)
    try:
        with _job_lock(args):
            return args.func(args)
    except _Terminated:
        print("fabkit: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("fabkit: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader of our output went away (`fabkit ... | head`): not an error of
        # ours; the output files are written before the summary is printed
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK
    except FabkitError as err:
        if args.debug:
            raise
        print(f"fabkit: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as err:
        # a file or folder the system refused: the path and the reason are the
        # user's to fix (a folder under a file, no permission, a full disk)
        if args.debug:
            raise
        print(f"fabkit: error: {_os_error(err)}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        signal.signal(signal.SIGTERM, before)
