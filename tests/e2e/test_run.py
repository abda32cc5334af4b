"""`fabkit run` on the bundled model with the default profiles, every output checked.

The job runs once for the module (about half a minute); each test checks one output
independently of the code that wrote it, and the last streams sheet 1 to the virtual
GRBL over a pseudo terminal.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import shapely

from fabkit import job as jobs
from fabkit.cli import main
from fabkit.control.protocol import clean_block
from fabkit.control.virtual import VirtualGrbl
from fabkit.errors import InvalidInputError, counted
from fabkit.export.sheets import read_dxf_parts
from fabkit.fab.material import load_material
from fabkit.gcode.interpreter import Interpreter
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import parse_line
from fabkit.geometry.beams import quad_planarity_mm
from fabkit.geometry.polymesh import PolyMesh, polymesh_problems
from fabkit.pipeline import CAM_TOLERANCE_MM, simulate_program, verify_program
from tests.shapes import read_obj

MACHINE = "generic-router-800"
MATERIAL = "plywood-6mm"  # the default material for a router


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "spot"
    assert main(["run", "-o", str(out)]) == 0
    return out


def test_every_file_of_the_job_is_there(job):
    for name in (
        "design.json",
        "polymesh.obj",
        "tessellation.png",
        "beams.obj",
        "beams.glb",
        "beams.png",
        "parts.json",
        "parts.glb",
        "assembly.pdf",
        "report.md",
        "sheets/programs.json",
    ):
        assert (job / name).is_file(), name
    sheets = json.loads((job / "parts.json").read_text())["sheets"]
    assert sheets
    for k in range(1, len(sheets) + 1):
        for ext in (".dxf", ".svg", ".png", ".nc", "-toolpath.png"):
            assert (job / "sheets" / f"sheet-{k:02d}{ext}").is_file()
    for png in job.rglob("*.png"):
        assert png.read_bytes().startswith(b"\x89PNG\r\n\x1a\n"), png
    assert not list(job.rglob(".*"))  # no temporary file left behind


def test_polymesh_is_a_closed_valence_3_mesh_of_the_asked_size(job):
    vertices, faces = read_obj(job / "polymesh.obj")
    mesh = PolyMesh.from_faces(vertices, faces)
    assert polymesh_problems(mesh, n_faces=100, euler=2) == []


def test_beams_are_planar_quads(job):
    vertices, faces = read_obj(job / "beams.obj")
    assert all(len(f) == 4 for f in faces)
    quads = vertices[np.array(faces)]
    assert quad_planarity_mm(quads).max() < 1e-6
    design = json.loads((job / "design.json").read_text())
    assert len(faces) == len(design["beams"]["edges"])
    assert design["beams"]["thickness_mm"] == load_material(MATERIAL).thickness


def test_cut_plans_read_back_without_overlaps_inside_the_sheet(job):
    mat = load_material(MATERIAL)
    doc = json.loads((job / "parts.json").read_text())
    seen = set()
    for sheet in doc["sheets"]:
        found = read_dxf_parts(job / "sheets" / f"sheet-{sheet['number']:02d}.dxf")
        outlines = [shapely.Polygon(o) for o in found["outlines"]]
        assert len(outlines) == len(sheet["parts"])
        assert all(o.is_valid for o in outlines)
        usable = shapely.box(
            mat.sheet_margin - 1e-6,
            mat.sheet_margin - 1e-6,
            mat.sheet_width - mat.sheet_margin + 1e-6,
            mat.sheet_height - mat.sheet_margin + 1e-6,
        )
        assert all(usable.contains(o) for o in outlines)
        tree = shapely.STRtree(outlines)
        for i, j in zip(*tree.query(outlines, predicate="intersects"), strict=True):
            if i < j:
                assert outlines[i].intersection(outlines[j]).area < 1e-6
        ids = {text for text, _, _ in found["ids"]}
        assert ids == set(sheet["parts"])
        seen |= ids
    assert seen == {p["id"] for p in doc["parts"]}


def test_every_program_passes_the_dry_run_and_cuts_its_plan(job):
    mat = load_material(MATERIAL)
    cut = mat.router
    tool = cut.tool_diameter_mm
    # parts count as cut free where only the holding tabs hold them (snapped by hand)
    through = mat.thickness - cut.tab_height_mm if cut.tab_count else mat.thickness
    programs = sorted((job / "sheets").glob("sheet-[0-9][0-9].nc"))
    n_sheets = len(json.loads((job / "parts.json").read_text())["sheets"])
    assert len(programs) == n_sheets
    # the material engraves with a V-bit of its own: a program per sheet, run first,
    # never deeper than its strokes
    engraving = sorted((job / "sheets").glob("sheet-[0-9][0-9]-engrave.nc"))
    assert len(engraving) == (n_sheets if cut.engrave_tool_diameter_mm else 0)
    for nc in engraving:
        sim = simulate_program(nc, machine=MACHINE)
        assert sim.errors == (), (nc.name, sim.errors[:3])
        lowest = sim.work_extents[0][2]
        assert lowest == pytest.approx(-cut.engrave_depth_mm)
    for nc in programs:
        sim = simulate_program(nc, machine=MACHINE)
        assert sim.errors == (), (nc.name, sim.errors[:3])
        check = verify_program(
            sim,
            nc.with_suffix(".dxf"),
            tool_diameter_mm=tool,
            thickness_mm=through,
        )
        assert not check.problems, (nc.name, check.problems[:3])
        assert check.worst_mm <= CAM_TOLERANCE_MM


def test_booklet_holds_every_id(job):
    import pypdf

    text = "\n".join(
        page.extract_text() for page in pypdf.PdfReader(job / "assembly.pdf").pages
    )
    doc = json.loads((job / "parts.json").read_text())
    words = set(re.findall(r"[A-Z]\d+", text))
    for part in doc["parts"]:
        assert part["id"] in words, part["id"]
    for k in range(1, len(doc["joints"]) + 1):
        assert f"J{k}" in words


def test_joints_without_room_for_a_disk_have_none_in_every_file(job):
    # measured on the default job: 11 of 196 joints (17 with round disks), other
    # parts within 30 mm of their ends on both sides, or across the ties' paths
    doc = json.loads((job / "parts.json").read_text())
    out = doc["disks_left_out"]
    assert out, "the default job has a disk for every joint: the test shows nothing"
    assert doc["summary"]["disks_left_out"] == len(out)
    ids = {p["id"] for p in doc["parts"]}
    joints = {j["id"]: j for j in doc["joints"]}
    for entry in out:
        assert entry["disk"] not in ids
        assert joints[entry["joint"]]["disk"] is None
        assert entry["disk"] == "D" + entry["joint"][1:]  # ids from the joint
        assert entry["in_the_way"]
        assert set(entry["in_the_way"]) <= ids
    disks = sum(1 for p in doc["parts"] if p["kind"] == "disk")
    assert disks + len(out) == len(joints)
    assert doc["summary"]["disks"] == disks
    report = (job / "report.md").read_text()
    assert f"{len(out)} joints without a support disk ({out[0]['joint']}," in report
    # no sheet program cuts a disk that is not there
    for sheet in doc["sheets"]:
        assert not {e["disk"] for e in out} & set(sheet["parts"])


def test_report_has_the_figures_of_the_files(job, tmp_path):
    report = (job / "report.md").read_text()
    doc = json.loads((job / "parts.json").read_text())
    programs = json.loads((job / "sheets" / "programs.json").read_text())
    n = len(doc["sheets"])
    assert f"{n} sheets of 600 x 400 mm" in report
    assert f"{len(doc['beams'])} beams" in report
    # how the disks were shaped, from the profile, in both files
    assert doc["material"]["disk_shape"] == "hull"
    assert doc["material"]["disk_margin_mm"] == 5.0
    disks = doc["summary"]["disks"]
    assert f"{disks} support disks (the hull of their holes, 5 mm of wood" in report
    assert "Planarity" in report
    assert "Approximation" in report
    angles = json.loads((job / "beams-report.json").read_text())["joint_angle_deg"]
    assert angles["min"] <= angles["p50"] <= angles["max"]
    # the report named the largest of the per-joint smallest angles the widest one
    assert f"narrowest angle between two beams at a joint {angles['min']:.0f} deg" in (
        report
    )
    holes = doc["summary"]["tie_holes"]
    assert (
        f"Tie holes: {holes['as_asked']} of {len(doc['beams'])} beams have them "
        f"{holes['from_end_mm']:g} mm from their trimmed ends"
    ) in report
    # beams that pass through each other are said in the table at the top, as a
    # count that parts.json's clashes bear out
    clashes = len(doc["clashes"])
    if clashes:
        assert f"| assembly | **{counted(clashes, 'pair')} of beams pass" in report
    else:
        assert "| assembly | no two beams pass through each other" in report
    # and the other case, from the same figures written again elsewhere
    from fabkit.job import job_summary, write_report

    summary = job_summary(job)
    summary["totals"]["clashes"] = 0 if clashes else 3
    other = write_report(tmp_path, summary, seconds={}).read_text()
    if clashes:
        assert "| assembly | no two beams pass through each other" in other
    else:
        assert (
            "| assembly | **3 pairs of beams pass through each other or come" in other
        )
    # the height target is the stock heights' when beams were made to them
    assert "(target 40 +- 2 mm)" in report
    summary["geometry"]["height_stock_mm"] = [35.0, 45.0]
    stocked = write_report(tmp_path, summary, seconds={}).read_text()
    assert "(stock heights 35, 45, each +- 2 mm)" in stocked
    assert "target 40" not in stocked
    rows = [line for line in report.splitlines() if re.match(r"\| \d+ \|", line)]
    assert len(rows) == n
    for row, sheet in zip(rows, programs["sheets"], strict=True):
        assert f"| {sheet['lines']} |" in row


def test_the_report_names_parts_cut_without_a_label(job, tmp_path):
    """report.md says which parts parts.json has cut bare, as `fabkit parts` does."""
    import shutil

    from fabkit.job import job_summary

    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    doc = json.loads((copy / "parts.json").read_text())
    assert doc["unlabelled"] == []  # every part of the bundled job has its id
    assert not any("cut without a label" in w for w in job_summary(copy)["warnings"])
    doc["unlabelled"] = [{"part": "B7", "sheet": 2, "size_mm": [37.4, 27.3]}]
    (copy / "parts.json").write_text(json.dumps(doc))
    said = [w for w in job_summary(copy)["warnings"] if "cut without a label" in w]
    assert len(said) == 1
    assert said[0].startswith(
        "B7 (37.4 x 27.3 mm, sheet 2) has no room for even its id at 3 mm cap height"
    )


def test_rerun_from_gcode_reuses_the_earlier_stages(job, capsys):
    design = (job / "design.json").stat().st_mtime_ns
    parts = (job / "parts.json").stat().st_mtime_ns
    before = {nc.name: nc.read_bytes() for nc in (job / "sheets").glob("*.nc")}
    argv = ["run", "-o", str(job), "--from", "gcode", "--no-pictures", "--jobs", "1"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    stages = out.split("\n", 1)[1].split("parts on")[0]
    assert not re.search(r"^\s*tessellate\b", stages, re.M)  # no such stage line
    assert (job / "design.json").stat().st_mtime_ns == design
    assert (job / "parts.json").stat().st_mtime_ns == parts
    # the same input gives the same programs, in one process as in several
    assert {nc.name: nc.read_bytes() for nc in (job / "sheets").glob("*.nc")} == before
    assert (job / "report.md").is_file()


def test_from_a_stage_with_another_material_says_which_stage_to_rerun(job, capsys):
    code = main(["run", "-o", str(job), "--from", "gcode", "--material", "plywood-4mm"])
    assert code == 1
    err = capsys.readouterr().err
    assert "--from parts" in err
    assert len(err.strip().splitlines()) == 1


def test_a_mesh_given_with_a_later_stage_must_be_the_designs(
    job, meshes_dir, tmp_path, capsys
):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(job, copy)
    other = meshes_dir / "bunny.obj"
    code = main(["run", str(other), "-o", str(copy), "--from", "booklet"])
    assert code == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert "design.json is reused" in err
    assert "the bundled model" in err  # what the design was made from
    assert "run without --from" in err
    assert (copy / "report.md").is_file()  # refused before anything changed


def test_a_later_stage_takes_the_material_the_parts_were_nested_for(
    job, tmp_path, capsys
):
    import json
    import shutil

    from fabkit.fab.material import load_material

    copy = tmp_path / "copy"
    shutil.copytree(job, copy)
    # as if nested for 4 mm plywood (run --material plywood-4mm): the booklet, run
    # again without --material, must not ask for the default 6 mm
    doc = json.loads((copy / "parts.json").read_text())
    four = load_material("plywood-4mm")
    doc["material"].update(
        name=four.name, thickness_mm=four.thickness, profile=str(four.path.resolve())
    )
    (copy / "parts.json").write_text(json.dumps(doc))
    programs = json.loads((copy / "sheets" / "programs.json").read_text())
    programs["material"] = four.name  # and its programs made for it
    (copy / "sheets" / "programs.json").write_text(json.dumps(programs))
    assert main(["run", "-o", str(copy), "--from", "booklet", "--no-pictures"]) == 0
    assert "plywood-4mm" in capsys.readouterr().out
    assert (copy / "report.md").is_file()


def test_a_failed_stage_leaves_no_report(job, monkeypatch, tmp_path, capsys):
    import shutil

    from fabkit import pipeline
    from fabkit.errors import SolverError

    copy = tmp_path / "copy"
    shutil.copytree(job, copy)

    def broken(*args, **kwargs):
        raise SolverError("booklet failed on purpose")

    monkeypatch.setattr(pipeline, "booklet", broken)
    assert main(["run", "-o", str(copy), "--from", "booklet"]) == 1
    assert "failed on purpose" in capsys.readouterr().err
    assert not (copy / "report.md").exists()


def test_sheet_1_streams_to_the_virtual_grbl_once_in_order(job, capsys):
    nc = job / "sheets" / "sheet-01.nc"
    text = nc.read_text()
    # G54 on the stock's top, as the operator zeroes it (the header names 6 mm)
    with VirtualGrbl(load_machine(MACHINE), speed="instant", stock_mm=6.0) as grbl:
        assert main(["send", str(nc), "--port", grbl.port, "--yes"]) == 0
        sent = [b for b in (clean_block(line) for line in text.splitlines()) if b]
        assert [r for r in grbl.received if not r.startswith("$")] == sent
        interpreter = Interpreter()
        moving = [b for b in sent if interpreter.execute(parse_line(b))]
        assert [line for line, _ in grbl.executed] == moving
        assert grbl.overflows == 0
    assert "blocks acknowledged" in capsys.readouterr().out


def test_a_broken_reused_file_is_one_line_naming_the_stage(job, tmp_path, capsys):
    import shutil

    copy = tmp_path / "broken"
    shutil.copytree(job, copy)
    (copy / "parts.json").write_text("{ not json")
    assert main(["run", "-o", str(copy), "--from", "gcode"]) == 1
    err = capsys.readouterr().err
    assert "parts.json" in err
    assert "--from parts" in err
    assert len(err.strip().splitlines()) == 1
    (copy / "design.json").write_text("[]")
    assert main(["run", "-o", str(copy), "--from", "parts"]) == 1
    err = capsys.readouterr().err
    assert "design.json" in err
    assert len(err.strip().splitlines()) == 1


def _seeds_tried(monkeypatch):
    from fabkit import pipeline

    seeds = []
    real = pipeline.tessellate

    def spy(*args, **kwargs):
        seeds.append(kwargs["seed"])
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "tessellate", spy)
    return seeds


def test_seeds_are_tried_for_the_fewest_beams_passing_through_each_other(job):
    # the bundled job's seed 0 has beams that clash: seeds 1 and 2 are tried too,
    # and the design kept is the one with the fewest pairs, which the parts stage
    # then finds again on the trimmed beams it cuts
    report = (job / "report.md").read_text()
    found = re.search(
        r"tessellated with (\d) seeds for the fewest pairs of beams passing through "
        r"each other \(([^)]*)\) and kept seed (\d+)",
        report,
    )
    if found is None:  # a design with none at its first seed needs no search
        assert not json.loads((job / "beams-report.json").read_text())["clashes"]
        return
    counts = dict(re.findall(r"seed (\d+): (\d+|failed)", found[2]))
    assert len(counts) == int(found[1]) <= jobs.CLASH_SEEDS
    pairs = {int(s): int(n) for s, n in counts.items() if n != "failed"}
    kept = int(found[3])
    assert pairs[kept] == min(pairs.values())
    assert kept == min(s for s, n in pairs.items() if n == pairs[kept])
    design = json.loads((job / "design.json").read_text())
    assert design["tessellation"]["seed"] == kept
    beams = json.loads((job / "beams-report.json").read_text())
    assert len(beams["clashes"]) == pairs[kept]
    parts = json.loads((job / "parts.json").read_text())
    assert len(parts["clashes"]) == pairs[kept]
    assert not [p for p in job.iterdir() if p.name.startswith(".fabkit")]


def test_a_design_that_cannot_be_cut_is_tessellated_again(
    monkeypatch, tmp_path, capsys
):
    from fabkit import pipeline
    from fabkit.errors import DesignError

    seeds = _seeds_tried(monkeypatch)
    monkeypatch.setattr(jobs, "CLASH_SEEDS", 1)  # no seeds tried for fewer clashes
    real_parts = pipeline.parts
    calls = []

    def parts_failing_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise DesignError("B7 (J3-J5): no room for two tie holes (on purpose)")
        return real_parts(*args, **kwargs)

    monkeypatch.setattr(pipeline, "parts", parts_failing_once)
    out = tmp_path / "retry"
    assert main(["run", "-o", str(out), "--sites", "30", "--no-pictures"]) == 0
    assert seeds == [0, 1]
    design = json.loads((out / "design.json").read_text())
    assert design["tessellation"]["seed"] == 1  # the design that was cut
    captured = capsys.readouterr()
    assert "seed 0 could not be made into parts" in captured.out  # summary warning
    report = (out / "report.md").read_text()
    assert "tessellated again with seed 1" in report
    assert report.count("tessellated again with seed 1") == 1
    # a later run that reuses the design says it too: the report forgot it
    assert main(["run", "-o", str(out), "--from", "gcode", "--no-pictures"]) == 0
    assert "tessellated again with seed 1" in (out / "report.md").read_text()
    # and a new tessellation is a new design, with no such past
    monkeypatch.setattr(pipeline, "parts", real_parts)
    assert main(["run", "-o", str(out), "--sites", "30", "--no-pictures"]) == 0
    assert "tessellated again" not in (out / "report.md").read_text()


def test_a_design_made_once_is_put_back_not_made_again(monkeypatch, tmp_path):
    """The clash search keeps seed 1 (made without pictures) and its parts fail.
    Seed 1 is put back from where the run kept it, its pictures drawn then; seed 0,
    which the search started from, is put back and cut; seed 2, which failed in the
    search (two beams in line at 30 cells), is not made again.

    Before, seed 1 was made twice, seed 0 was never tried again, and seed 2 was made
    again to fail again.
    """
    from fabkit import pipeline
    from fabkit.errors import DesignError

    seeds = _seeds_tried(monkeypatch)
    built, drawn_for_parts = [], []
    real_beams = pipeline.beams

    def beams_with_pairs(*args, **kwargs):  # pairs as if seeds 0 and 1 had 3 and 1
        made = real_beams(*args, **kwargs)
        seed = json.loads((out / "design.json").read_text())["tessellation"]["seed"]
        built.append((seed, kwargs.get("picture")))
        made.report["clashes"] = [{"beams": ["B1", "B2"]}] * [3, 1, 2][seed]
        return made

    def parts_failing_for_seed_1(job, **kwargs):
        seed = json.loads((job / "design.json").read_text())["tessellation"]["seed"]
        drawn_for_parts.append(
            (seed, (job / "tessellation.png").is_file(), (job / "beams.png").is_file())
        )
        if seed == 1:
            raise DesignError("B7 (J3-J5): no room for two tie holes (on purpose)")
        return "parts made"

    def stop(*args, **kwargs):  # the rest of the job is not what this is about
        raise DesignError("stopped after the parts (on purpose)")

    monkeypatch.setattr(pipeline, "beams", beams_with_pairs)
    monkeypatch.setattr(pipeline, "parts", parts_failing_for_seed_1)
    monkeypatch.setattr(pipeline, "gcode", stop)
    out = tmp_path / "again"
    assert main(["run", "-o", str(out), "--sites", "30"]) == 1
    assert seeds == [0, 1, 2]  # each made once
    assert built == [(0, True), (1, False)]  # seed 2's beams failed
    # seed 1 put back with its pictures drawn; then seed 0, made with them, which
    # the search had passed over for its 3 pairs (it was dropped once seed 1 failed)
    assert drawn_for_parts == [(1, True, True), (0, True, True)]
    design = json.loads((out / "design.json").read_text())
    assert design["tessellation"]["seed"] == 0
    assert not [p for p in out.iterdir() if p.name.startswith(".fabkit")]


def test_a_seed_kept_by_the_search_is_named_among_the_seeds_tried(
    monkeypatch, tmp_path, capsys, caplog
):
    # seed 0's beams clash and its search keeps seed 1; when no design can be cut the
    # error names the designs the parts stage was given (it named seeds 0-2 when seed
    # 0 was never made into parts: now, the kept one refused, seed 0 is put back and
    # tried before seed 2 is made)
    from fabkit import pipeline
    from fabkit.errors import DesignError

    seeds = _seeds_tried(monkeypatch)
    real_beams = pipeline.beams

    def beams_clashing_on_seed_0(*args, **kwargs):
        made = real_beams(*args, **kwargs)
        made.report["clashes"] = [{"on purpose": True}] if seeds == [0] else []
        return made

    def search(job, design, seed, isotropy, clashes, reports, pictures=True):
        design(seed + 1, isotropy, False)
        return seed + 1, f"kept seed {seed + 1} (on purpose)"

    def never(*args, **kwargs):
        raise DesignError("B7 (J3-J5): no room for two tie holes (on purpose)")

    monkeypatch.setattr(pipeline, "beams", beams_clashing_on_seed_0)
    monkeypatch.setattr(jobs, "_fewest_clashes", search)
    monkeypatch.setattr(pipeline, "parts", never)
    out = tmp_path / "never"
    argv = ["run", "-o", str(out), "--sites", "30", "--no-pictures"]
    assert main(argv) == 1
    assert seeds == [0, 1, 2, 0, 0]
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert err[-1].endswith(
        "(the tessellations of seeds 0-2, and seed 0 at isotropy 0.6 and 1 all gave "
        "such a beam)"
    )
    assert "seed 1 could not be made into parts (B7 (J3-J5): no room" in caplog.text
    assert "(on purpose)); went on with seed 0, made before" in caplog.text
    assert not (out / "report.md").exists()


def test_a_design_that_never_can_be_cut_names_the_seeds_tried(
    monkeypatch, tmp_path, capsys
):
    from fabkit import pipeline
    from fabkit.errors import DesignError

    seeds = _seeds_tried(monkeypatch)
    monkeypatch.setattr(jobs, "CLASH_SEEDS", 1)  # no seeds tried for fewer clashes

    def never(*args, **kwargs):
        raise DesignError("B7 (J3-J5): no room for two tie holes (on purpose)")

    monkeypatch.setattr(pipeline, "parts", never)
    out = tmp_path / "never"
    argv = ["run", "-o", str(out), "--sites", "30", "--no-pictures"]
    assert main(argv) == 1
    assert seeds == [0, 1, 2, 0, 0]  # then seed 0 with more even cells, twice
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith(
        "(the tessellations of seeds 0-2, and seed 0 at isotropy 0.6 and 1 all gave "
        "such a beam)"
    )
    assert not (out / "report.md").exists()
    assert not (out / "parts.json").exists()
    # a seed given on the command line is kept: one try, and the hint names --seed
    seeds.clear()
    assert main([*argv, "--seed", "5"]) == 1
    assert seeds == [5]
    assert "or tessellate with another --seed" in capsys.readouterr().err


def test_a_desktop_router_gets_a_material_whose_sheet_fits_it(tmp_path, capsys):
    # plywood-6mm's 600 x 400 sheets do not fit a 300 x 180 mm machine: the first
    # default that fits is taken, and its dense small sheets (disks in a grid at the
    # least spacing) cut cleanly: no loose scraps between parts
    out = tmp_path / "desk"
    argv = ["run", "-o", str(out), "--machine", "desktop-router-300", "--no-pictures"]
    argv += ["--sites", "30", "--size", "200", "--height", "20"]
    assert main(argv) == 0
    doc = json.loads((out / "parts.json").read_text())
    assert doc["material"]["name"] == "plywood-4mm-desktop"
    assert doc["material"]["sheet_mm"] == [290.0, 170.0]
    programs = json.loads((out / "sheets" / "programs.json").read_text())
    assert len(programs["sheets"]) == len(doc["sheets"]) >= 2
    assert all(s["worst_deviation_mm"] <= CAM_TOLERANCE_MM for s in programs["sheets"])
    assert "on desktop-router-300" in capsys.readouterr().out


def test_no_bundled_material_that_fits_is_one_line(monkeypatch, tmp_path, capsys):
    from fabkit import job

    monkeypatch.setitem(job.DEFAULT_MATERIALS, "router", ("plywood-6mm", "plywood-4mm"))
    argv = ["run", "-o", str(tmp_path / "x"), "--machine", "desktop-router-300"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "no bundled router material fits: tried plywood-6mm, plywood-4mm" in err[0]
    assert "--material" in err[0]


class _StopHereError(Exception):
    pass


@pytest.fixture
def parts_stage(job, monkeypatch, tmp_path):
    """A copy of the job whose parts stage records its options, then stops the run."""
    import shutil

    from fabkit import pipeline

    copy = tmp_path / "copy"
    shutil.copytree(job, copy)
    seen = {}

    def parts(out_dir, **kwargs):
        seen.update(kwargs)
        raise _StopHereError

    monkeypatch.setattr(pipeline, "parts", parts)
    return copy, seen


def test_run_hands_the_parts_options_to_the_parts_stage(parts_stage):
    # they were dropped on the way (a local of run_job shadowed them), so a run with
    # --no-disks cut every disk and --keep-grain turned parts across the grain
    copy, seen = parts_stage
    argv = ["run", "-o", str(copy), "--from", "parts", "--radius-policy", "stock"]
    argv += ["--nesting", "paper", "--no-disks", "--keep-grain"]
    argv += ["--nesting-effort", "3"]
    with pytest.raises(_StopHereError):
        main(argv)
    assert seen["radius_policy"] == "stock"
    assert seen["nesting"] == "paper"
    assert seen["disks"] is False
    assert seen["keep_grain"] is True
    assert seen["nesting_effort"] == 3.0


def test_run_from_a_later_stage_hands_up_on_and_refuses_what_it_would_drop(
    parts_stage, capsys
):
    # --from parts --up +X kept the old assembly order, and --sites, --seed or
    # --height with --from parts changed nothing, without a word
    copy, seen = parts_stage
    before = (copy / "report.md").read_text()
    for extra, named in (
        (
            ["--sites", "80", "--seed", "3"],
            "--sites, --seed: options of the tessellate",
        ),
        (["--height", "30"], "--height: an option of the beams stage"),
    ):
        assert main(["run", "-o", str(copy), "--from", "parts", *extra]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert named in err[0]
        assert "which --from parts reuses" in err[0]
        assert (copy / "report.md").read_text() == before  # nothing of it went
    assert main(["run", "-o", str(copy), "--from", "gcode", "--no-disks"]) == 1
    assert "--no-disks: an option of the parts stage" in capsys.readouterr().err
    with pytest.raises(_StopHereError):
        main(["run", "-o", str(copy), "--from", "parts", "--up", "+X"])
    assert seen["up"] == "+X"


def test_run_job_refuses_options_of_the_stages_it_reuses(parts_stage):
    # a library caller gets the refusal the command line gives, not options dropped
    from fabkit.job import run_job

    copy, seen = parts_stage
    before = (copy / "report.md").read_text()
    for stage, options in (("tessellate", {"sites": 80}), ("beams", {"height_mm": 30})):
        with pytest.raises(InvalidInputError, match=f"reuses the {stage} stage"):
            run_job(None, copy, from_stage="parts", **{stage: options})
    with pytest.raises(InvalidInputError, match="parts options disks"):
        run_job(None, copy, from_stage="gcode", parts={"disks": False})
    assert (copy / "report.md").read_text() == before  # refused before anything went
    # None stands for "not given"; the parts stage's own up is taken
    with pytest.raises(_StopHereError):
        run_job(
            None,
            copy,
            from_stage="parts",
            tessellate={"sites": None},
            parts={"up": "+X"},
        )
    assert seen["up"] == "+X"


def test_parts_again_from_another_thickness_says_the_beams_were_made_for_the_old(
    parts_stage, caplog
):
    # the beams were held apart by 6 mm and beams.glb drawn with 6 mm slabs: a run
    # --from parts with 4 mm plywood keeps them, and is to say so
    copy, _seen = parts_stage
    argv = ["run", "-o", str(copy), "--from", "parts", "--material", "plywood-4mm"]
    with pytest.raises(_StopHereError):
        main(argv)
    assert "the beams in design.json were made for 6 mm material" in caplog.text
    assert "cut from 4 mm plywood-4mm: run --from beams" in caplog.text
    caplog.clear()
    with pytest.raises(_StopHereError):
        main(["run", "-o", str(copy), "--from", "parts"])
    assert "were made for" not in caplog.text


@pytest.mark.slow
def test_a_booklet_again_takes_the_machine_the_programs_were_made_for(tmp_path, capsys):
    # --from booklet on a laser job refused without --machine again: "nested for a
    # laser material, but generic-router-800 is a router"
    out = tmp_path / "laser"
    argv = ["run", "-o", str(out), "--machine", "diode-laser-400", "--no-pictures"]
    assert main([*argv, "--sites", "24", "--size", "300"]) == 0
    capsys.readouterr()
    assert main(["run", "-o", str(out), "--from", "booklet"]) == 0
    assert f"fabkit run: {out} (diode-laser-400)" in capsys.readouterr().out
    assert (out / "report.md").is_file()
    # given, the machine is the one given: a router refuses the laser's material
    assert main(["run", "-o", str(out), "--from", "booklet", "--machine",
                 "generic-router-800"]) == 1  # fmt: skip
    # nested again (more effort, say), it stays the laser job it was: the router and
    # plywood-6mm had come back without a word
    nested = json.loads((out / "parts.json").read_text())["material"]["name"]
    capsys.readouterr()
    assert main(["run", "-o", str(out), "--from", "parts", "--no-pictures"]) == 0
    assert f"fabkit run: {out} (diode-laser-400)" in capsys.readouterr().out
    assert json.loads((out / "parts.json").read_text())["material"]["name"] == nested


@pytest.fixture
def copy(job, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(job, out)
    return out


def test_a_booklet_again_refuses_programs_made_for_another_material(copy, capsys):
    # `fabkit gcode --material plywood-6mm-vbit`, then `run --from booklet` with the
    # nest's plywood-6mm: report.md named plywood-6mm over the V-bit programs
    path = copy / "sheets" / "programs.json"
    doc = json.loads(path.read_text())
    doc["material"] = "plywood-6mm-vbit"
    path.write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["run", "-o", str(copy), "--from", "booklet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "made for material plywood-6mm-vbit, not plywood-6mm" in err[0]
    assert "--from gcode" in err[0]


def test_the_report_lists_no_file_of_a_killed_stages_hidden_folder(copy):
    # a killed parts stage leaves .sheets-*/ behind; report.md listed its cut plan
    left = copy / ".sheets-x1y2" / "sheet-01.dxf"
    left.parent.mkdir()
    left.write_text("0\nEOF\n")
    assert main(["run", "-o", str(copy), "--from", "booklet"]) == 0
    report = (copy / "report.md").read_text()
    assert ".sheets-x1y2" not in report
    assert "sheets/sheet-01.dxf" in report


def test_a_second_fabkit_on_the_same_job_is_refused_while_the_first_writes(
    copy, capsys
):
    # two runs at once made a design.json of one seed's mesh and the other's beams
    import fcntl
    import os

    before = (copy / "parts.json").read_bytes()
    fd = os.open(copy, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running fabkit holds it
        for argv in (
            ["parts", str(copy)],
            ["run", "-o", str(copy), "--from", "booklet"],
        ):
            capsys.readouterr()
            assert main(argv) == 1
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1, err
            assert "another fabkit command is writing this job" in err[0]
    finally:
        os.close(fd)
    assert (copy / "parts.json").read_bytes() == before
    assert main(["booklet", str(copy)]) == 0  # the lock went with its holder


def test_a_new_job_folder_is_locked_while_the_first_command_writes_it(
    monkeypatch, tmp_path, capsys
):
    # a folder that did not exist was left unlocked for the command to make: a
    # second run started on it a moment later took the lock and wrote beside the first
    import fcntl
    import os

    from fabkit import pipeline
    from fabkit.errors import InvalidInputError

    seen = []
    real = pipeline.tessellate

    def tessellate(mesh, out, **kwargs):
        if not Path(out).is_dir():  # the command makes it: nothing holds it
            seen.append("free")
        else:
            fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a second fabkit
                seen.append("free")
            except BlockingIOError:
                seen.append("locked")
            finally:
                os.close(fd)
        if kwargs.get("seed") == 99:
            raise InvalidInputError("refused (on purpose)")
        return real(mesh, out, **kwargs)

    monkeypatch.setattr(pipeline, "tessellate", tessellate)
    job = tmp_path / "new" / "job"
    assert main(["tessellate", "--sites", "30", "--no-picture", "-o", str(job)]) == 0
    assert seen == ["locked"]
    assert (job / "design.json").is_file()
    # run's default folder, out/<model>, is locked too; refused, it leaves no folder
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--sites", "30", "--seed", "99", "--no-pictures"]) == 1
    assert seen == ["locked", "locked"]
    assert "refused (on purpose)" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_interrupted_beams_stage_leaves_the_old_beams_whole(
    copy, monkeypatch, capsys
):
    # Ctrl-C while beams.png was drawn left the new 30 mm beams.obj and beams.glb
    # beside the old 40 mm report and design.json, and `run --from parts` made
    # parts of the old beams under the new files' names
    import fabkit.export.beams as beams_export

    names = ("beams.obj", "beams.glb", "beams-report.json", "design.json")
    before = {n: (copy / n).read_bytes() for n in names}

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(beams_export, "render_beams", interrupted)
    assert main(["beams", str(copy), "--height", "30"]) == 130
    assert {n: (copy / n).read_bytes() for n in names} == before
    assert not [p for p in copy.iterdir() if p.name.startswith(".")]


def test_a_rerun_removes_only_the_files_fabkit_makes(copy):
    # the stages' glob patterns took a hand-edited sheet-01-edited.nc, a photo
    # sheet-01-photo.png and a sheet-01-v2.dxf with the old programs and plans
    mine = [
        "sheets/sheet-01-edited.nc",
        "sheets/sheet-01-photo.png",
        "sheets/sheet-01-v2.dxf",
        "sheets/clamp-toolpath.png",
        "sheets/sheet-template.svg",
    ]
    for name in mine:
        (copy / name).write_text("mine")
    assert main(["gcode", str(copy), "--no-picture", "--jobs", "1"]) == 0
    assert main(["beams", str(copy), "--no-picture"]) == 0
    assert not (copy / "sheets" / "sheet-01.nc").exists()  # fabkit's own went
    assert not (copy / "parts.json").exists()
    for name in mine:
        assert (copy / name).read_text() == "mine", name


def test_a_linked_sheets_folder_is_refused_before_the_last_run_goes(
    copy, tmp_path, capsys
):
    # the new sheets/ is renamed into place, which a link refused only after the
    # last run's parts, sheets and booklet were deleted
    elsewhere = tmp_path / "elsewhere"
    (copy / "sheets").rename(elsewhere)
    (copy / "sheets").symlink_to(elsewhere)
    capsys.readouterr()
    assert main(["parts", str(copy), "--no-picture"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "a link or a file" in err[0]
    assert (copy / "parts.json").is_file()
    assert (copy / "assembly.pdf").is_file()


def test_a_terminated_run_says_so_and_leaves_no_temporary_files(tmp_path):
    # SIGTERM (`timeout`, a service manager) had no handler: no word, and the
    # stages' temporary folders stayed
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "job"
    run = subprocess.Popen(
        [sys.executable, "-m", "fabkit", "run", "-o", str(out), "--no-pictures"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not (out / "design.json").exists() and time.monotonic() < deadline:
        time.sleep(0.05)  # into the beams stage
    run.send_signal(signal.SIGTERM)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 143, err
    assert err.strip().splitlines()[-1] == "fabkit: terminated"
    assert "Traceback" not in err
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    assert not (out / "report.md").exists()


def test_programs_for_another_profile_of_the_same_stock_reuse_the_nest(copy):
    # `run --from gcode --material plywood-6mm-vbit` on parts nested for plywood-6mm
    # was refused by name, though `fabkit gcode --material` takes it (the same
    # stock); another thickness still asks for --from parts
    from fabkit.fab.material import load_material
    from fabkit.job import _check_reuse

    parts = json.loads((copy / "parts.json").read_text())
    design = json.loads((copy / "design.json").read_text())
    assert parts["material"]["name"] == "plywood-6mm"
    vbit = load_material("plywood-6mm-vbit")
    _check_reuse(copy, "gcode", vbit.name, design, parts, None, vbit)
    four = load_material("plywood-4mm")
    with pytest.raises(InvalidInputError, match="--from parts"):
        _check_reuse(copy, "gcode", four.name, design, parts, None, four)


def test_the_report_names_the_profile_the_programs_were_made_with(copy):
    # after `run --from gcode --material plywood-6mm-vbit` report.md had named the
    # nest's plywood-6mm and its note that the cutting tool engraves the labels
    before = (copy / "report.md").read_text()
    assert "| material | plywood-6mm (" in before
    assert "the cutting tool engraves them" in before
    argv = ["run", "-o", str(copy), "--from", "gcode", "--material", "plywood-6mm-vbit"]
    assert main(argv) == 0
    programs = json.loads((copy / "sheets" / "programs.json").read_text())
    assert programs["material"] == "plywood-6mm-vbit"
    assert Path(programs["material_profile"]).name == "plywood-6mm-vbit.toml"
    report = (copy / "report.md").read_text()
    assert "| material | plywood-6mm-vbit (" in report
    assert "the cutting tool engraves them" not in report  # a V-bit of its own
