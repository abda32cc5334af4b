"""One job from a mesh to machine-ready sheets: every stage in order, and its report.

:func:`run_job` runs the stages of :mod:`fabkit.pipeline` in order (tessellate,
beams, parts, gcode - which dry-runs every program and verifies its cut against the
sheet's cut plan - and booklet) into one folder, then writes ``report.md`` with the
figures that matter. Starting at a later stage (``from_stage``) reuses what the earlier
ones left in the folder, after checking it is there and fits. Each stage writes its
own outputs atomically and removes what later stages made from its old ones; the
report is removed first and written last, so a job without ``report.md`` is not
finished.

The machine and the material are checked against each other before any stage runs.
Without a material the machine's kind picks one (:data:`DEFAULT_MATERIALS`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fabkit import __version__, pipeline
from fabkit.errors import (
    DesignError,
    FabkitError,
    InvalidInputError,
    SolverError,
    counted,
)

__all__ = [
    "DEFAULT_MATERIALS",
    "STAGES",
    "JobReport",
    "default_material",
    "duration",
    "job_summary",
    "run_job",
    "write_report",
]

STAGES = ("tessellate", "beams", "parts", "gcode", "booklet")
"""The stages in the order they run; ``from_stage`` is one of these."""
DESIGN_SEEDS = 3
"""Tessellation seeds ``run_job`` tries, from the first, when a design's beams cannot
all be made into parts (:class:`~fabkit.errors.DesignError`) and no seed was given."""
BEAMS_OFF_MODEL = 0.15
"""The report warns when the beams' mid-surface lies farther than this share of the
model's diagonal from it (Spot at the defaults: 6 %; at 100 mm and 16 sites: 56 %)."""
CLASH_SEEDS = 3
"""Tessellation seeds ``run_job`` tries, from the first, while the beams of a design
pass through each other (and no seed was given): it keeps the design with the fewest
such pairs (bunny at the defaults: 11, 4 and 7 pairs for seeds 0-2)."""
MORE_EVEN = (0.6, 1.0)
"""Isotropies ``run`` tries, from the first seed, once its seeds failed (unless the
isotropy was given): more even cells, less of the paper's curvature alignment."""
log = logging.getLogger(__name__)

DEFAULT_MATERIALS = {
    "router": ("plywood-6mm", "plywood-4mm-desktop"),
    "laser": ("plywood-3mm", "plywood-3mm-co2", "acrylic-3mm"),
}
"""The materials tried, in order, for a machine of each kind when none is given: the
first that fits the machine is used (its sheet in the work area, its laser power
near the machine's)."""

ProgressFor = Callable[[str], contextlib.AbstractContextManager]
"""``progress_for(stage)``: a context giving that stage's progress callback or None."""


@dataclass(frozen=True, kw_only=True)
class JobReport:
    """What :func:`run_job` did.

    Attributes
    ----------
    job : Path
        The job folder.
    ran : tuple of str
        The stages that ran (the others were reused).
    seconds : dict of str to float
        Wall time of each stage that ran, s.
    tessellation, beams, parts : stage reports or None
        The reports of the stages that ran.
    programs : list of SheetProgram
        The sheets' programs, dry-run and verified.
    booklet : BookletReport
    report : Path
        ``report.md``.
    summary : dict
        The figures of the report (see :func:`write_report`).
    """

    job: Path
    ran: tuple[str, ...]
    seconds: dict[str, float]
    tessellation: Any = None
    beams: Any = None
    parts: Any = None
    programs: list = field(default_factory=list)
    booklet: Any = None
    report: Path | None = None
    summary: dict = field(default_factory=dict)


@contextlib.contextmanager
def _no_progress(_stage: str) -> Iterator[None]:
    yield None


def _need(path: Path, what: str, stage: str) -> None:
    if not path.exists():
        raise InvalidInputError(
            f"{path}: not found, so {what} cannot be reused; run with --from {stage} "
            "or earlier"
        )


def _check_same_mesh(mesh: Path, design: dict, path: Path, start: str) -> None:
    """A mesh given with ``--from`` a later stage is the one the design was made from.

    Only the tessellation reads the mesh; from a later stage the design in the job
    (``design``, read from ``path``) is reused, so another mesh would be ignored
    without a word.
    """
    source, _ = pipeline.design_source(design, path)
    if source is not None and source.resolve() == mesh.resolve():
        return
    made_from = "the bundled model" if source is None else str(source)
    raise InvalidInputError(
        f"{mesh}: with --from {start} the design in {path} is reused, and it was made "
        f"from {made_from}; leave the mesh out to go on with it, or run without --from "
        f"to tessellate {mesh.name}"
    )


def _check_reuse(
    job: Path,
    start: str,
    material_name: str,
    design: dict | None,
    parts: dict | None,
    machine_name: str | None = None,
    mat=None,
) -> None:
    """The outputs of the stages before ``start`` are there and fit this job.

    ``design`` and ``parts`` are the read ``design.json`` and ``parts.json`` where
    those stages are reused.
    """
    before = STAGES[: STAGES.index(start)]
    if "beams" in before and "beams" not in design:
        raise InvalidInputError(
            f"{job / 'design.json'}: has no beams section, so the beams cannot be "
            "reused; run with --from beams or earlier"
        )
    nested = parts["material"] if parts is not None else None
    same_stock = (
        nested is not None
        and mat is not None
        and abs(float(nested.get("thickness_mm", -1)) - mat.thickness) < 1e-9
        and list(nested.get("sheet_mm", [])) == [mat.sheet_width, mat.sheet_height]
    )
    # another profile for the same stock (plywood-6mm-vbit for plywood-6mm parts)
    # makes programs from these parts, as `fabkit gcode --material` does; the gcode
    # stage refuses one whose tool or kerf needs more room than they were nested with
    if nested is not None and nested["name"] != material_name and not same_stock:
        raise InvalidInputError(
            f"{job / 'parts.json'} was nested for {parts['material']['name']}, "
            f"not {material_name}; run with --from parts to nest for it"
        )
    if "beams" in before:  # the report reads it; an interrupted tessellate took it
        beams = design["beams"] if isinstance(design["beams"], dict) else {}
        report_file = str(beams.get("report_file") or "beams-report.json")
        _need(job / report_file, "the beams", "beams")
    if "gcode" in before:
        _need(job / "sheets" / "programs.json", "the G-code", "gcode")
        # the programs of another material or machine (`fabkit gcode --material
        # plywood-6mm-vbit`) would be reported as this run's
        programs = _read(job / "sheets" / "programs.json", "gcode")
        for what, made, asked in (
            ("material", programs.get("material"), material_name),
            ("machine", programs.get("machine"), machine_name),
        ):
            if made is not None and made != asked:
                raise InvalidInputError(
                    f"{job / 'sheets' / 'programs.json'}: the programs were made for "
                    f"{what} {made}, not {asked}; run with --from gcode to make them "
                    "for it"
                )


def run_job(
    mesh: Path | None,
    job: Path,
    *,
    machine: str | Path = "generic-router-800",
    material: str | Path | None = None,
    from_stage: str = "tessellate",
    tessellate: Mapping[str, Any] | None = None,
    beams: Mapping[str, Any] | None = None,
    parts: Mapping[str, Any] | None = None,
    paper: str | None = None,
    pictures: bool = True,
    jobs: int | None = None,
    progress_for: ProgressFor | None = None,
    on_stage: Callable[[str, float], None] | None = None,
    command: str = "",
) -> JobReport:
    """Run the stages from ``from_stage`` on into ``job``, then write ``report.md``.

    Parameters
    ----------
    mesh : Path or None
        The surface (None: the bundled model); used by the tessellate stage only.
    job : Path
        The job folder (created if missing).
    machine : str or Path, optional
        Machine profile name or file.
    material : str or Path, optional
        Material profile name or file; by default :data:`DEFAULT_MATERIALS` for the
        machine's kind.
    from_stage : str, optional
        The first stage to run, one of :data:`STAGES`; earlier ones are reused.
    tessellate, beams, parts : mapping, optional
        Keyword options of :func:`fabkit.pipeline.tessellate`, ``beams`` and
        ``parts`` (the material's thickness is the beams' slab thickness). Options
        of a stage ``from_stage`` reuses are refused (None values aside): they
        would change nothing. The parts stage's ``up`` turns the assembly order.
    paper : str, optional
        The booklet's paper size (default: the one its booklet was last made on, kept
        in design.json, else A4).
    pictures : bool, optional
        Draw the PNG pictures of every stage.
    jobs : int, optional
        Processes for the parts stage's nesting and the gcode stage (default: one
        per core).
    progress_for : callable, optional
        ``progress_for(stage)`` gives a context manager yielding that stage's progress
        callback (or None).
    on_stage : callable, optional
        Called as ``on_stage(stage, seconds)`` after each stage.
    command : str, optional
        The command line, for the report.

    Returns
    -------
    JobReport

    Raises
    ------
    InvalidInputError
        If ``from_stage`` is unknown, options are given for a stage it reuses, the
        machine and material do not fit each other, or a reused stage's output is
        missing or was made for another material.
    """
    from fabkit.fab.material import load_material
    from fabkit.gcode.machine import load_machine

    if from_stage not in STAGES:
        raise InvalidInputError(
            f"--from {from_stage}: expected one of {', '.join(STAGES)}"
        )
    m = load_machine(machine)
    job = Path(job)
    if job.exists() and not job.is_dir():
        raise InvalidInputError(f"-o {job}: exists and is not a folder")
    reused = STAGES[: STAGES.index(from_stage)]
    for name, options in (
        ("tessellate", tessellate),
        ("beams", beams),
        ("parts", parts),
    ):
        given = sorted(k for k, v in (options or {}).items() if v is not None)
        if name in reused and given:
            raise InvalidInputError(
                f"{name} options {', '.join(given)}: from_stage={from_stage!r} reuses "
                f"the {name} stage, so they would change nothing; drop them, or start "
                f"from_stage={name!r}"
            )
    # each read once, where the stage that made it is reused (not ``parts``: the
    # parts stage's options)
    design, parts_doc = None, None
    if "tessellate" in reused:
        from fabkit.export.design import read_design

        _need(job / "design.json", "the tessellation", "tessellate")
        design = read_design(job / "design.json")
    if "parts" in reused:
        from fabkit.export.design import read_parts

        _need(job / "parts.json", "the parts", "parts")
        parts_doc = read_parts(
            job / "parts.json", "run with --from parts or earlier to make it again"
        )
    if material:
        mat = load_material(material)
        pipeline.check_machine_material(m, mat)
    elif parts_doc is not None:  # the material is the one the parts were nested for
        mat = pipeline.nested_material(parts_doc, job / "parts.json")
        pipeline.check_machine_material(m, mat, job / "parts.json")
    elif from_stage == "parts" and (job / "parts.json").is_file():
        # nested again: for the material it was nested for, as gcode and booklet go on
        # with it (a laser job re-nested with more effort stays acrylic on the laser)
        from fabkit.export.design import read_parts

        try:
            mat = pipeline.nested_material(
                read_parts(job / "parts.json", "run with --material"),
                job / "parts.json",
            )
            pipeline.check_machine_material(m, mat, job / "parts.json")
        except FabkitError:
            mat = default_material(m)
    else:
        mat = default_material(m)  # checked against the machine there
    if mesh is not None and "tessellate" in reused:
        _check_same_mesh(Path(mesh), design, job / "design.json", from_stage)
    _check_reuse(job, from_stage, mat.name, design, parts_doc, m.name, mat)
    # every option is checked before anything of the last run goes (report.md first)
    todo = STAGES[STAGES.index(from_stage) :]
    if from_stage == "tessellate":
        from fabkit.geometry.cvt import CVTOptions

        given = {"n_sites": int((tessellate or {}).get("sites", 100))}
        if (tessellate or {}).get("isotropy") is not None:
            given["isotropy"] = tessellate["isotropy"]
        CVTOptions(**given)
        size = float((tessellate or {}).get("size_mm", 500.0))
    elif "beams" in todo:
        size = pipeline.design_source(design, job / "design.json")[1]
    if "beams" in todo and from_stage == "tessellate":
        pipeline.design_options(
            mesh,
            sites=given["n_sites"],
            size_mm=size,
            up=(tessellate or {}).get("up"),
            **dict(beams or {}),
        )
    elif "beams" in todo:
        pipeline.beam_options(size, **dict(beams or {}))
    progress_for = progress_for or _no_progress
    (job / "report.md").unlink(missing_ok=True)
    seconds: dict[str, float] = {}
    reports: dict[str, Any] = {}

    def stage(name: str, work: Callable[[Any], Any]) -> None:
        if name not in todo:
            return
        start = time.perf_counter()
        try:
            with progress_for(name) as progress:
                reports[name] = work(progress)
        finally:  # a design tried again counts its failed attempts too
            seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - start
        if on_stage is not None:
            on_stage(name, time.perf_counter() - start)

    # A design whose beams cannot all be made into parts is tessellated again from
    # the next seed, unless the seed was given (or the tessellation is reused); then,
    # unless the isotropy was given, with more even cells (on a cylinder the
    # anisotropic cells stretch along the axis until two beams of a joint lie in
    # line: a capsule failed on every seed at 0.1 and builds at 0.6)
    tess = dict(tessellate or {})
    fixed_seed = tess.get("seed") is not None or from_stage != "tessellate"
    first_seed = int(tess.pop("seed", None) or 0)
    attempts = [(first_seed + k, tess.get("isotropy")) for k in range(DESIGN_SEEDS)]
    if tess.get("isotropy") is None:
        attempts += [(first_seed, iso) for iso in MORE_EVEN]
    if fixed_seed:
        attempts = attempts[:1]
    tess.pop("isotropy", None)
    notes: list[str] = []
    retries: list[str] = []  # the designs tried first, in design.json once one is made
    other = pipeline.thickness_note(
        design or {}, mat, "run --from beams to make the beams for it"
    )
    if "beams" in reused and other is not None:
        # the beams were held apart (and beams.glb drawn) for another material
        notes.append(other)
        log.warning(notes[-1])

    def design(seed: int, isotropy: float | None, drawn: bool = True) -> int:
        """Tessellate and build the beams; the pairs of beams that clash.

        A design made before in this run is put back instead (:class:`_Designs`).
        """
        if made_before.put_back((seed, isotropy), reports, pictures and drawn):
            return len(reports["beams"].report.get("clashes") or ())
        with made_before.failing((seed, isotropy)):
            made_now(seed, isotropy, drawn)
        made = reports.get("beams") if "beams" in todo else None
        if made is not None:
            made_before.keep((seed, isotropy), reports)
        return len(made.report.get("clashes") or ()) if made is not None else 0

    def made_now(seed: int, isotropy: float | None, drawn: bool) -> None:
        stage(
            "tessellate",
            lambda p: pipeline.tessellate(
                mesh,
                job,
                progress=p,
                picture=pictures and drawn,
                seed=seed,
                isotropy=isotropy,
                **tess,
            ),
        )
        stage(
            "beams",
            lambda p: pipeline.beams(
                job,
                thickness_mm=mat.thickness,
                progress=p,
                picture=pictures and drawn,
                **dict(beams or {}),
            ),
        )

    searched = False  # seeds tried for fewer clashes: once, from the first design
    failed: list[tuple[int, float | None]] = []  # the designs the parts stage refused
    made_before = _Designs(job if "tessellate" in todo else None)
    with made_before:
        for attempt, (seed, isotropy) in enumerate(attempts):
            try:
                clashes = design(seed, isotropy)  # each stage only if in todo
                if clashes and not fixed_seed and not searched and CLASH_SEEDS > 1:
                    searched = True
                    seed, note = _fewest_clashes(
                        job, design, seed, isotropy, clashes, reports, pictures
                    )
                    retries.append(note)
                    # should the kept design fail the parts stage: the others the
                    # search made, fewest pairs first (put back, not made again),
                    # then the designs not made yet
                    others = made_before.by_fewest_clashes(but=(seed, isotropy))
                    attempts[attempt + 1 :] = others + [
                        a
                        for a in attempts[attempt + 1 :]
                        if a != (seed, isotropy) and a not in others
                    ]
                stage(
                    "parts",
                    lambda p: pipeline.parts(
                        job,
                        material=str(material or mat.name),
                        progress=p,
                        picture=pictures,
                        jobs=jobs,
                        **dict(parts or {}),
                    ),
                )
                if retries:  # kept with the design: a later --from run reports them too
                    _keep_retries(job, retries)
                break
            except DesignError as err:
                if fixed_seed:
                    raise DesignError(
                        f"{err}; or tessellate with another --seed"
                        if "tessellate" in todo
                        else f"{err}; or run again with --from tessellate and another "
                        "--seed"
                    ) from None
                failed.append((seed, isotropy))  # the seed kept by the search, if any
                if attempt == len(attempts) - 1:
                    raise DesignError(
                        f"{err} (the tessellations of {_designs_named(failed)} all "
                        "gave such a beam)"
                    ) from None
                again, evener = attempts[attempt + 1]
                went_on = (
                    f"went on with seed {again}, made before"
                    if made_before.has(attempts[attempt + 1])
                    else f"tessellated again with seed {again}"
                )
                note = (
                    f"the design of seed {seed}"
                    + (f" at isotropy {isotropy:g}" if isotropy is not None else "")
                    + f" could not be made into parts ({err}); {went_on}"
                    + (
                        f" and more even cells (isotropy {evener:g})"
                        if evener != isotropy
                        else ""
                    )
                )
                log.warning(note)
                retries.append(note)
    stage(
        "gcode",
        lambda p: pipeline.gcode(
            job,
            machine=machine,
            # unless given, the one the parts were nested with (parts.json names it)
            material=str(material) if material else None,
            picture=pictures,
            jobs=jobs,
            progress=p,
        ),
    )
    stage("booklet", lambda p: pipeline.booklet(job, paper=paper, progress=p))
    booklet = reports["booklet"]
    summary = job_summary(job, booklet_pages=booklet.pages)
    summary["warnings"] = notes + summary["warnings"]
    report = write_report(job, summary, seconds=seconds, command=command)
    programs = reports.get("gcode") or []
    return JobReport(
        job=job,
        ran=tuple(todo),
        seconds=seconds,
        tessellation=reports.get("tessellate"),
        beams=reports.get("beams"),
        parts=reports.get("parts"),
        programs=programs,
        booklet=booklet,
        report=report,
        summary=summary,
    )


_DESIGN_FILES = (*pipeline.TESSELLATE_OUTPUTS, *pipeline.STAGE_OUTPUTS["beams"])
"""What the tessellate and beams stages leave in a job folder (exact names)."""


def _put_back(held: Path, job: Path) -> None:
    """The design files kept in ``held`` back in ``job``, design.json the last."""
    import shutil

    from fabkit.files import staging

    with staging(job, ".fabkit-put-back-") as staged:
        for name in _DESIGN_FILES:
            if (held / name).is_file():
                shutil.copy2(held / name, staged / name)
            else:  # a picture the kept design has none of: no other design's
                (job / name).unlink(missing_ok=True)
        for made in sorted(staged.iterdir(), key=lambda f: f.name == "design.json"):
            made.replace(job / made.name)


class _Designs:
    """The designs a run has made, kept aside in the job folder until it ends.

    ``fabkit run`` comes back to a design it made: the clash search's best, made
    there without its pictures, and a seed the search made, once the design kept
    fails the parts stage. Each is put back from here rather than made again
    (fandisk at 400 cells made 7 designs, 2 of them twice: 2 of its 7 minutes), and
    its pictures are drawn then if they are wanted and it has none. ``job`` None (a
    run that reuses the design): nothing is kept.
    """

    def __init__(self, job: Path | None):
        self.job = job
        self._folder = None  # made with the first design kept: the job's folder is
        self._made: dict[tuple, tuple[Path, dict[str, Any]]] = {}  # there by then
        self._failed: dict[tuple, FabkitError] = {}

    def __enter__(self) -> _Designs:
        return self

    def __exit__(self, *exc) -> None:
        if self._folder is not None:
            self._folder.cleanup()
            self._folder = None
        self._made.clear()
        self._failed.clear()

    def keep(self, key: tuple, reports: Mapping[str, Any]) -> None:
        """Keep the design now in the job folder, made as ``key`` (seed, isotropy)."""
        import shutil
        import tempfile

        if self.job is None:
            return
        if self._folder is None:
            self._folder = tempfile.TemporaryDirectory(
                dir=self.job, prefix=".fabkit-designs-"
            )
        folder = Path(self._folder.name) / str(len(self._made))
        folder.mkdir()
        for name in _DESIGN_FILES:
            if (self.job / name).is_file():
                shutil.copy2(self.job / name, folder / name)
        self._made[key] = folder, {k: reports.get(k) for k in ("tessellate", "beams")}

    def has(self, key: tuple) -> bool:
        """Whether the design ``key`` was made (or failed) in this run."""
        return key in self._made or key in self._failed

    def by_fewest_clashes(self, but: tuple) -> list[tuple]:
        """The designs made, but ``but``, fewest pairs of clashing beams first."""

        def pairs(key: tuple) -> int:
            return len(self._made[key][1]["beams"].report.get("clashes") or ())

        return sorted((k for k in self._made if k != but), key=pairs)

    @contextlib.contextmanager
    def failing(self, key: tuple) -> Iterator[None]:
        """Remember a design that cannot be made, to say so again when asked again."""
        try:
            yield
        except (DesignError, SolverError) as err:
            self._failed[key] = err
            raise

    def put_back(self, key: tuple, reports: dict[str, Any], drawn: bool) -> bool:
        """Put the design made as ``key`` back in the job folder; False if none was.

        Its entries in ``reports`` too; ``drawn``: with its pictures.
        """
        if key in self._failed:
            raise self._failed[key]  # as deterministic as the making: not again
        if key not in self._made:
            return False
        import shutil

        from fabkit.files import move_in, staging

        folder, made = self._made[key]
        _put_back(folder, self.job)
        reports.update(made)
        names = ("tessellation.png", "beams.png")
        if drawn and not all((folder / n).is_file() for n in names):
            with staging(self.job, ".fabkit-pictures-") as staged:
                for name, stage in zip(names, ("tessellate", "beams"), strict=True):
                    made[stage].draw(staged / name)
                for name in names:  # for another time it is put back
                    shutil.copy2(staged / name, folder / name)
                move_in(staged, self.job)
        log.info("design of seed %s put back, not made again", key[0])
        return True


def _designs_named(designs: list[tuple[int, float | None]]) -> str:
    """The designs the parts stage refused, named as "seeds 0-2, and seed 0 at ...".

    The seeds at the first isotropy, then the more even ones; named from the designs
    the parts stage was given, not from the attempts planned: a seed kept by the
    search for fewer clashes takes the place of the one it was searched from (seeds
    1-2 where seed 0's search kept seed 1).
    """
    first = designs[0][1]
    plain = sorted(s for s, iso in designs if iso == first)
    if len(plain) > 1 and plain == list(range(plain[0], plain[0] + len(plain))):
        named = f"seeds {plain[0]}-{plain[-1]}"
    elif len(plain) > 1:
        named = "seeds " + ", ".join(map(str, plain[:-1])) + f" and {plain[-1]}"
    else:
        named = f"seed {plain[0]}"
    evener: dict[int, list[str]] = {}
    for s, iso in designs:
        if iso != first:
            evener.setdefault(s, []).append(f"{iso:g}")
    for s, isos in evener.items():
        named += f", and seed {s} at isotropy " + " and ".join(isos)
    return named


def _fewest_clashes(
    job: Path,
    design: Callable[[int, float | None, bool], int],
    seed: int,
    isotropy: float | None,
    clashes: int,
    reports: dict[str, Any],
    pictures: bool = True,
) -> tuple[int, str]:
    """Try the next seeds while beams pass through each other; keep the fewest.

    The design of ``seed`` (``clashes`` pairs) is in ``job``. ``design(seed,
    isotropy, pictures)`` makes another there and returns its pairs. Up to
    :data:`CLASH_SEEDS` seeds in all are tried, without pictures, stopping at one
    with none. The first design's files wait in a folder of their own inside
    ``job`` (removed on the way out, whatever happens) and are put back, with its
    entries in ``reports``, when it stays the best; a later seed that is the best
    is asked of ``design`` again, with its pictures (unless ``pictures`` is off and
    its files are the ones in ``job``): run_job's puts it back and draws them
    (:class:`_Designs`). A seed whose design fails (beams in line, a solver that
    gives up) is passed over. Returns the seed kept and the note for the report.
    """
    import shutil
    import tempfile

    found: dict[int, int | None] = {seed: clashes}  # None: the seed's design failed
    best, last = seed, seed  # the best so far; the seed whose files are in job
    seeds = range(seed + 1, seed + CLASH_SEEDS)
    log.warning(
        "the beams of seed %d: %s through each other; tessellating with seed%s %s "
        "too, to keep the design with the fewest",
        seed,
        counted(clashes, "pair passes", "pairs pass"),
        "s" if len(seeds) > 1 else "",
        " and ".join(str(s) for s in seeds),
    )
    with tempfile.TemporaryDirectory(dir=job, prefix=".fabkit-design-") as held:
        kept = Path(held)
        made = {k: reports.get(k) for k in ("tessellate", "beams")}
        for name in _DESIGN_FILES:
            if (job / name).is_file():
                shutil.copy2(job / name, kept / name)
        for other in seeds:
            try:
                found[other] = design(other, isotropy, False)
            except (DesignError, SolverError) as err:
                found[other] = None
                log.warning("seed %d passed over: %s", other, err)
                last = None  # the folder may hold a part of its design
                continue
            last = other
            if found[other] < found[best]:
                best = other
                if not found[other]:
                    break
        if best == seed:  # the first design's files back in place (a later one's go)
            _put_back(kept, job)
            reports.update(made)
    if best != seed and (pictures or last != best):
        # put back with its pictures (run_job's design keeps what it made)
        found[best] = design(best, isotropy, pictures)
    told = ", ".join(
        f"seed {s}: {'failed' if n is None else n}" for s, n in found.items()
    )
    at = f" at isotropy {isotropy:g}" if isotropy is not None else ""
    return best, (
        f"tessellated{at} with {len(found)} seeds for the fewest pairs of beams "
        f"passing through each other ({told}) and kept seed {best} (--seed N makes "
        "that one design only)"
    )


def _keep_retries(job: Path, retries: list[str]) -> None:
    """Note in design.json's tessellation the designs tried before this one."""
    from fabkit.export.design import read_design, write_design

    path = job / "design.json"
    tessellation = dict(read_design(path).get("tessellation") or {})
    tessellation["tried_before"] = list(retries)
    write_design(path, {"tessellation": tessellation})


def default_material(machine):
    """The first of :data:`DEFAULT_MATERIALS` for ``machine``'s kind that fits it.

    Raises
    ------
    InvalidInputError
        If none fits: the first one's reason, with the names tried.
    """
    from fabkit.fab.material import load_material

    names = DEFAULT_MATERIALS[machine.kind]
    first = None
    for name in names:
        mat = load_material(name)
        try:
            pipeline.check_machine_material(machine, mat)
        except InvalidInputError as err:
            first = first or err
            continue
        return mat
    raise InvalidInputError(
        f"{first} (no bundled {machine.kind} material fits: tried {', '.join(names)}); "
        "give one with --material"
    )


# ------------------------------------------------------------------- report


def _read(path: Path, stage: str = "tessellate") -> dict:
    """A JSON file a stage wrote; a broken one says which stage to run again."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InvalidInputError(
            f"{path}: cannot be read as JSON ({err}); run with --from {stage} or "
            "earlier to make it again"
        ) from None
    if not isinstance(doc, dict):
        raise InvalidInputError(
            f"{path}: not what fabkit writes; run with --from {stage} or earlier"
        )
    return doc


def job_summary(job: Path, *, booklet_pages: int | None = None) -> dict:
    """The figures of a finished job, read back from its files.

    Returns
    -------
    dict
        ``model``, ``geometry``, ``material``, ``machine``, ``sheets`` (one dict per
        sheet), ``totals``, ``warnings`` and ``files``; every length in mm, time in s.
    """
    job = Path(job)
    design = _read(job / "design.json")
    beams_report = _read(job / design["beams"]["report_file"], "beams")
    parts_doc = _read(job / "parts.json", "parts")
    programs = _read(job / "sheets" / "programs.json", "gcode")
    s = parts_doc["summary"]
    mat = parts_doc["material"]
    by_file = {p["file"]: p for p in programs["sheets"]}
    sheets = []
    for sheet in parts_doc["sheets"]:
        n = sheet["number"]
        program = by_file[f"sheet-{n:02d}.nc"]
        sheets.append(
            {
                "number": n,
                "parts": len(sheet["parts"]),
                "utilisation": sheet["utilisation"],
                "program": f"sheets/{program['file']}",
                "engrave_program": (
                    f"sheets/{program['engrave_file']}"
                    if "engrave_file" in program
                    else None
                ),
                # both programs of a sheet with an engraving tool of its own
                "lines": program["lines"] + program.get("engrave_lines", 0),
                "time_s": program["time_s"] + program.get("engrave_time_s", 0.0),
                "cut_mm": program["cut_mm"] + program.get("engrave_cut_mm", 0.0),
                "rapid_mm": program["rapid_mm"] + program.get("engrave_rapid_mm", 0.0),
                "worst_deviation_mm": program["worst_deviation_mm"],
                "warnings": program["warnings"],
            }
        )
    # the designs run tried before this one (kept in design.json, so a --from run
    # that reuses the design says them too)
    tried = (design.get("tessellation") or {}).get("tried_before") or []
    warnings = [str(note) for note in tried if isinstance(note, str)]
    warnings += [f"sheet {sh['number']}: {w}" for sh in sheets for w in sh["warnings"]]
    for name, ids in beams_report["unmet"].items():
        # pairs too close: the trimmed beams' clash check below says it for the parts
        if ids and name != "clearance":
            warnings.append(
                f"{counted(len(ids), 'joint' if name == 'joint_angle' else 'beam')} "
                f"{'does' if len(ids) == 1 else 'do'} not meet the {name} constraint"
                f"{pipeline.given_up_note(beams_report, name)} (beams-report.json "
                "lists them)"
            )
    off = beams_report["surface_distance_mm"]
    if off["max_rel_diagonal"] > BEAMS_OFF_MODEL:
        warnings.append(
            f"the beams' mid-surface lies up to {off['max']:.0f} mm "
            f"({100 * off['max_rel_diagonal']:.0f} % of the model's diagonal) from the "
            "model: the structure does not follow it; use more --sites or a larger "
            "--size"
        )
    clear = beams_report.get("clearance")
    if clear and clear["joints_lowered"]:
        warnings.append(pipeline.clearance_line(clear))
    if (bare := pipeline.unlabelled_line(parts_doc)) is not None:
        warnings.append(bare)
    cut_with = None  # the profile the programs were made with
    with contextlib.suppress(FabkitError):  # a profile gone: nothing to say
        from fabkit.fab.material import legibility_note

        cut_with = _programs_material(programs, parts_doc, job)
        caps = [
            p.get("label_cap_mm") for p in parts_doc.get("parts", []) if p.get("label")
        ]
        known = all(isinstance(c, int | float) for c in caps)  # older parts.json: none
        if (note := legibility_note(cut_with, caps if known else None)) is not None:
            warnings.append(note)
    gap = design.get("polymesh", {}).get("surface_gap_mm")
    if isinstance(gap, dict) and (warning := pipeline.gap_warning(gap)) is not None:
        warnings.append(warning)
    if parts_doc.get("clashes"):
        warnings.append(
            pipeline.clash_warning(
                parts_doc["clashes"],
                pipeline.kept_clear(design),
                held_apart=pipeline.held_apart(design),
            )
        )
    warnings += pipeline.disk_lines(
        parts_doc.get("disks_left_out", []), parts_doc.get("disk_clashes", [])
    )
    holes = s.get("tie_holes")
    if holes and pipeline.tie_holes_warn(holes):
        warnings.append(pipeline.tie_hole_line(holes))
    if s["sheets"] > s["lower_bound_with_spacing"] + 1:
        warnings.append(
            f"{counted(s['sheets'], 'sheet')} where the area allows "
            f"{s['lower_bound_with_spacing']} "
            "(counting the spacing): the parts nest poorly; a higher "
            "--nesting-effort may save a sheet"
        )
    source = design["source"]
    poly = design["polymesh"]
    files = sorted(
        str(p.relative_to(job))
        for p in job.rglob("*")
        # nor what is in a hidden folder: a killed stage's .sheets-* or .gcode-*
        if p.is_file()
        and not any(part.startswith(".") for part in p.relative_to(job).parts)
    )
    return {
        "model": {
            "file": source["file"],
            "bundled": source.get("bundled", False),
            "size_mm": source["size_mm"],
            "faces": poly["checks"]["faces"],
            "valence_3": poly["checks"]["valence_3"],
            "closed": poly["checks"]["closed"],
            "cells_asked": design["tessellation"]["n_sites"],
        },
        "geometry": {
            "beams": beams_report["beams"],
            "joints": s["joints"],
            "planarity_max_mm": beams_report["planarity_mm"]["max"],
            "planarity_max_rel_height": beams_report["planarity_rel_height"]["max"],
            "height_min_mm": beams_report["height_mm"]["min"],
            "height_max_mm": beams_report["height_mm"]["max"],
            "height_target_mm": beams_report["height_mm"]["target"],
            "height_tolerance_mm": beams_report["height_mm"]["tolerance"],
            "height_stock_mm": list(beams_report["height_mm"].get("stock") or []),
            "shortest_offset_edge_mm": beams_report["shortest_offset_edge_mm"],
            "surface_distance_max_mm": beams_report["surface_distance_mm"]["max"],
            "surface_distance_rms_mm": beams_report["surface_distance_mm"]["rms"],
            "surface_distance_max_rel_diagonal": beams_report["surface_distance_mm"][
                "max_rel_diagonal"
            ],
            "joint_angle_min_deg": beams_report["joint_angle_deg"].get("min"),
            "joint_radius_mm": s["radius_mm"],
            "tie_holes": s.get("tie_holes"),
        },
        "material": {
            # the programs' (another profile of the same stock may cut the parts)
            "name": programs.get("material", mat["name"]),
            "process": cut_with.process if cut_with else mat["process"],
            "thickness_mm": mat["thickness_mm"],
            "sheet_mm": mat["sheet_mm"],
        },
        "machine": programs["machine"],
        "sheets": sheets,
        "totals": {
            "sheets": s["sheets"],
            "lower_bound": s["lower_bound"],
            "lower_bound_with_spacing": s["lower_bound_with_spacing"],
            "utilisation": s["utilisation"],
            "parts": len(parts_doc["parts"]),
            "beams": s["beams"],
            "disks": s["disks"],
            # (parts.json of before 2026-12-25 says nothing: its disks were round)
            "disk_shape": parts_doc["material"].get("disk_shape", "round"),
            "disk_margin_mm": parts_doc["material"].get("disk_margin_mm"),
            "cable_ties": s["cable_ties"],
            "time_s": sum(sh["time_s"] for sh in sheets),
            "cut_mm": sum(sh["cut_mm"] for sh in sheets),
            "worst_deviation_mm": max(
                (
                    sh["worst_deviation_mm"]
                    for sh in sheets
                    if sh["worst_deviation_mm"] is not None
                ),
                default=None,
            ),
            "booklet_pages": booklet_pages,
            "steps": len(parts_doc["steps"]),
            "clashes": len(parts_doc.get("clashes", [])),
        },
        "warnings": warnings,
        # what the programs ask of the operator (air on by hand), each said once
        "operator_notes": list(
            dict.fromkeys(
                note for p in programs["sheets"] for note in p.get("operator_notes", [])
            )
        ),
        "files": files,
    }


def _programs_material(programs: Mapping, parts_doc: dict, job: Path):
    """The material profile the job's programs were made with.

    The file programs.json names where it is there; else the profile of its name, or
    the one the parts were nested for where that is the name (an older programs.json
    names no file). ProfileError where none of these loads.
    """
    from fabkit.fab.material import load_material

    profile = programs.get("material_profile")
    if isinstance(profile, str) and profile and Path(profile).is_file():
        return load_material(Path(profile))
    name = programs.get("material")
    if not isinstance(name, str) or name == parts_doc["material"]["name"]:
        return pipeline.nested_material(parts_doc, job / "parts.json")
    return load_material(name)


def _tie_hole_bullet(holes: Mapping | None) -> list[str]:
    """The report's line on where the tie holes went (none for an older parts.json)."""
    if not holes:
        return []
    text = (
        f"- Tie holes: {holes['as_asked']} of {holes['beams']} beams have them "
        f"{holes['from_end_mm']:g} mm from their trimmed ends (the profile's "
        "tie_hole_from_end_mm)"
    )
    line = pipeline.tie_hole_line(holes)
    return [text + ("; " + line if line else "") + "."]


def duration(seconds: float) -> str:
    """A machine time as ``2 h 05 min 09 s`` or ``4 min 05 s``."""
    minutes, s = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return (
        f"{hours} h {minutes:02d} min {s:02d} s"
        if hours
        else f"{minutes} min {s:02d} s"
    )


def write_report(
    job: Path, summary: dict, *, seconds: Mapping[str, float], command: str = ""
) -> Path:
    """Write ``job/report.md`` from :func:`job_summary`'s figures; returns its path."""
    from fabkit.files import write_atomic

    g, t, mat, model = (
        summary["geometry"],
        summary["totals"],
        summary["material"],
        summary["model"],
    )
    w, h = mat["sheet_mm"]
    lines = [
        f"# fabkit job: {model['file']}",
        "",
        f"Made by fabkit {__version__}"
        + (f" with `{command}`" if command else "")
        + f" on {time.strftime('%Y-%m-%d %H:%M')}.",
        "",
        "| | |",
        "|---|---|",
        f"| model | {model['file']}{' (bundled)' if model['bundled'] else ''}, "
        f"scaled to {model['size_mm']:g} mm |",
        f"| polygon mesh | {model['faces']} faces (asked for {model['cells_asked']}), "
        f"every vertex valence 3: {'yes' if model['valence_3'] else 'NO'}, closed: "
        f"{'yes' if model['closed'] else 'NO'} |",
        f"| structure | {g['beams']} beams, {g['joints']} joints, {t['disks']} support "
        f"disks ({_disk_kind(t)}), {t['cable_ties']} cable ties, {t['steps']} "
        "assembly steps |",
        f"| material | {mat['name']} ({mat['process']}, {mat['thickness_mm']:g} mm), "
        f"{counted(t['sheets'], 'sheet')} of {w:g} x {h:g} mm |",
        f"| material use | {100 * t['utilisation']:.1f} % of the sheets inside their "
        "margins; lower bound "
        f"{counted(t['lower_bound'], 'sheet')} (area), "
        f"{t['lower_bound_with_spacing']} counting "
        "the spacing |",
        f"| machine | {summary['machine']}, {duration(t['time_s'])} estimated in all, "
        f"{t['cut_mm'] / 1000:.1f} m of tool path in the stock (every pass) |",
        *(
            [f"| before you cut | {'; '.join(summary['operator_notes'])} |"]
            if summary.get("operator_notes")
            else []
        ),
        f"| cut check | every program passes the dry run; worst deviation of a cut part "
        f"from its design {_mm(t['worst_deviation_mm'])} |",
        f"| booklet | assembly.pdf, {t['booklet_pages']} pages |",
        # said at the top as well as in the warnings: such a structure cannot be
        # put together where they meet, whatever else the job gets right
        "| assembly | "
        + (
            f"**{counted(t['clashes'], 'pair')} of beams "
            f"{'passes' if t['clashes'] == 1 else 'pass'} through each other or "
            f"{'comes' if t['clashes'] == 1 else 'come'} closer than the material's "
            "thickness**: the structure cannot be put together as designed there "
            "(see Warnings) |"
            if t.get("clashes")
            else "no two beams pass through each other away from their joints |"
        ),
        "",
        "## Geometry",
        "",
        f"- Planarity of the beam quads: max {g['planarity_max_mm']:.1e} mm "
        f"({g['planarity_max_rel_height']:.1e} of the beam height).",
        f"- Beam heights {g['height_min_mm']:.2f} .. {g['height_max_mm']:.2f} mm ("
        + (
            "stock heights "
            + ", ".join(f"{h:g}" for h in g["height_stock_mm"])
            + f", each +- {g['height_tolerance_mm']:g} mm"
            if g.get("height_stock_mm")
            else f"target {g['height_target_mm']:g} +- {g['height_tolerance_mm']:g} mm"
        )
        + f"); shortest offset edge {g['shortest_offset_edge_mm']:.1f} mm.",
        f"- Approximation: the beams' mid-surface (at the joints, along the beams "
        f"and at the cells' centres) is at most "
        f"{g['surface_distance_max_mm']:.2f} mm from the input surface "
        f"({100 * g['surface_distance_max_rel_diagonal']:.2f} % of its bounding-box "
        f"diagonal), {g['surface_distance_rms_mm']:.2f} mm rms.",
        f"- Joint cylinder radii {g['joint_radius_mm'][0]:.1f} .. "
        f"{g['joint_radius_mm'][1]:.1f} mm"
        + (
            f"; narrowest angle between two beams at a joint "
            f"{g['joint_angle_min_deg']:.0f} deg (it sets the largest cylinder)."
            if g.get("joint_angle_min_deg") is not None
            else "."
        ),
        *_tie_hole_bullet(g.get("tie_holes")),
        "",
        "## Sheets",
        "",
        "| sheet | parts | material use | machine time | lines | cuts | worst deviation "
        "| files |",
        "|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for sh in summary["sheets"]:
        n = sh["number"]
        lines.append(
            f"| {n} | {sh['parts']} | {100 * sh['utilisation']:.0f} % | "
            f"{duration(sh['time_s'])} | {sh['lines']} | {sh['cut_mm'] / 1000:.1f} m | "
            f"{_mm(sh['worst_deviation_mm'])} | "
            + (
                f"{sh['engrave_program']} (first), "
                if sh.get("engrave_program")
                else ""
            )
            + f"sheets/sheet-{n:02d}.nc, .dxf, .svg"
            + (", .png" if (job / "sheets" / f"sheet-{n:02d}.png").is_file() else "")
            + " |"
        )
    lines += ["", "## Warnings", ""]
    lines += [f"- {x}" for x in summary["warnings"]] or ["None."]
    lines += ["", "## Stage times", ""]
    lines += [f"- {name}: {sec:.1f} s" for name, sec in seconds.items()] or [
        "- (every stage reused)"
    ]
    lines += ["", "## Files", ""]
    lines += [f"- `{f}`" for f in summary["files"] if f != "report.md"]
    lines.append("")
    path = Path(job) / "report.md"
    write_atomic(path, "\n".join(lines).encode("utf-8"))
    return path


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} mm"


def _disk_kind(totals: dict) -> str:
    """How report.md names the support disks' shape: "hull, 5 mm round each hole"."""
    margin = totals.get("disk_margin_mm")
    shape = (
        "the hull of their holes"
        if totals.get("disk_shape") == "hull"
        else "round, the paper's"
    )
    return shape + (f", {margin:g} mm of wood round each hole" if margin else "")
