"""fabkit gcode: every program passes the dry run and cuts the designed parts."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import shapely

from fabkit.cli import main
from fabkit.fab.material import load_material
from fabkit.gcode.interpreter import interpret
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import parse_program
from fabkit.gcode.simulate import simulate
from fabkit.pipeline import designed_parts_of_dxf, verify_program

JOBS = {
    "router": ("plywood-6mm", "generic-router-800"),
    "laser": ("plywood-3mm", "diode-laser-400"),
}


@pytest.fixture(scope="module", params=sorted(JOBS))
def job(request, tmp_path_factory):
    material, machine = JOBS[request.param]
    out = tmp_path_factory.mktemp(f"gcode-{request.param}")
    argv = ["design", "--sites", "24", "--size", "400", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--material", material, "--no-picture"]) == 0
    assert main(["gcode", str(out), "--machine", machine]) == 0
    return out, load_material(material), load_machine(machine)


def programs(out):
    doc = json.loads((out / "parts.json").read_text())
    return doc, [out / "sheets" / f"sheet-{s['number']:02d}.nc" for s in doc["sheets"]]


def test_every_sheet_passes_the_dry_run_inside_the_travel(job):
    out, material, machine = job
    _, files = programs(out)
    assert files
    assert all(f.is_file() for f in files)
    low, high = (np.asarray(b) for b in machine.machine_bounds)
    for f in files:
        text = f.read_text()
        sim = simulate(text, machine)
        assert sim.ok, [str(e) for e in sim.errors]
        lo, hi = sim.machine_extents
        assert (lo >= low - 1e-9).all()
        assert (hi <= high + 1e-9).all()
        lines = text.splitlines()
        assert max(len(line) for line in lines) < 80
        assert not re.search(r"G4[12]\b|G8[1-9]\b|M6\b", text)
        if machine.is_laser:
            assert not re.search(r"\bZ-?\d", text)  # no Z moves
            assert "M4" in text
            s_values = [float(v) for v in re.findall(r"S(\d+(?:\.\d+)?)", text)]
            assert max(s_values) <= machine.s_max
        else:
            # rapids only at the safe height (or straight up or down to it)
            z = None
            for block in parse_program(text)[0]:
                zw = block.word("Z")
                if block.g and 0 in block.g and block.word("X") is not None:
                    assert z is not None
                    assert z >= material.router.safe_z_mm - 1e-9
                if zw is not None:
                    z = zw


def test_the_cut_matches_every_designed_part_and_hole(job):
    out, material, machine = job
    _doc, files = programs(out)
    for f in files:
        sim = simulate(f.read_text(), machine)
        dxf = f.with_suffix(".dxf")
        if machine.is_laser:
            check = verify_program(
                sim, dxf, tool_diameter_mm=material.laser.kerf_mm, thickness_mm=None
            )
        else:
            cut = material.router
            tab_level = material.thickness - cut.tab_height_mm
            check = verify_program(
                sim, dxf, tool_diameter_mm=cut.tool_diameter_mm, thickness_mm=tab_level
            )
        assert not check.problems, check.problems
        assert check.worst_mm is not None
        assert check.worst_mm <= 0.02
        assert {c.part_id for c in check.parts} == set(designed_parts_of_dxf(dxf))


def test_router_tabs_hold_the_parts_in_the_sheet(job):
    out, material, machine = job
    if machine.is_laser or not material.router.tab_count:
        pytest.skip("tabs are for routers")
    _, files = programs(out)
    sim = simulate(files[0].read_text(), machine)
    check = verify_program(
        sim,
        files[0].with_suffix(".dxf"),
        tool_diameter_mm=material.router.tool_diameter_mm,
        thickness_mm=material.thickness,
    )
    assert check.not_freed  # through the full thickness only between the tabs


def test_simulate_tells_how_to_verify_a_program_with_tabs(job, capsys):
    out, material, machine = job
    if machine.is_laser or not material.router.tab_count:
        pytest.skip("tabs are for routers")
    _, files = programs(out)
    router = material.router
    common = ["simulate", str(files[0]), "--machine", machine.name]
    common += ["--verify-against", str(files[0].with_suffix(".dxf"))]
    common += ["--tool-diameter", f"{router.tool_diameter_mm:g}"]
    full = f"{material.thickness:g}"
    assert main([*common, "--thickness", full]) == 1
    err = capsys.readouterr().err
    assert f"no part came free at --thickness {full}" in err
    assert "less the tab height" in err
    above_tabs = f"{material.thickness - router.tab_height_mm:g}"
    assert main([*common, "--thickness", above_tabs]) == 0
    assert "no errors" in capsys.readouterr().out


def test_simulate_verifies_a_fabkit_program_with_the_tool_its_header_names(
    job, capsys, tmp_path
):
    # --verify-against asked for --tool-diameter (and a router's --thickness) even
    # where the program's header names them (models sweep, L1)
    out, material, machine = job
    _, files = programs(out)
    argv = ["simulate", str(files[0]), "--verify-against"]
    argv += [str(files[0].with_suffix(".dxf")), "--json"]
    status = main(argv)
    doc = json.loads(capsys.readouterr().out)
    if machine.is_laser or not material.router.tab_count:
        assert status == 0
        assert doc["verification"]["ok"]
    else:  # the stock's full thickness, which its tabs are not cut through
        assert status == 1
        problems = doc["verification"]["problems"]
        assert problems
        assert all(p.endswith(": not freed") for p in problems)
    bare = tmp_path / "no-header.nc"  # the same program without fabkit's header
    bare.write_text(
        "".join(
            line
            for line in files[0].read_text().splitlines(keepends=True)
            if not line.startswith(("(router", "(laser"))
        )
    )
    argv[1] = str(bare)
    assert main([*argv[:-1], "--machine", machine.name]) == 1
    err = capsys.readouterr().err
    assert "--verify-against needs --tool-diameter" in err
    assert "does not name it in a fabkit header" in err


def test_every_label_stroke_is_engraved_inside_its_part(job):
    out, material, machine = job
    doc, files = programs(out)
    for f in files:
        number = int(f.stem.split("-")[1])
        outlines = [
            shapely.Polygon(o)
            for o, _ in designed_parts_of_dxf(f.with_suffix(".dxf")).values()
        ]
        union = shapely.union_all(outlines)
        # a material with an engraving tool of its own engraves in a program of its own
        texts = [f.read_text()]
        if (vbit := f.with_name(f"{f.stem}-engrave.nc")).is_file():
            texts.append(vbit.read_text())
        moves = [
            m
            for text in texts
            for m in interpret(
                parse_program(text)[0], laser_mode=machine.is_laser
            ).motions
        ]
        engraved = []
        for m in moves:
            if m.kind != "linear":
                continue
            if machine.is_laser:
                is_engraving = (
                    0 < m.power < machine.s_max * material.laser.cut_power_pct / 100
                )
            else:
                is_engraving = (
                    abs(m.end[2] + material.router.engrave_depth_mm) < 1e-6
                    and abs(m.start[2] - m.end[2]) < 1e-9
                )
            if is_engraving:
                engraved.append(shapely.LineString([m.start[:2], m.end[:2]]))
        labelled = [
            p for p in doc["parts"] if p["sheet"] == number and p["engraving_mm"]
        ]
        assert engraved or not labelled
        for line in engraved:
            assert union.buffer(1e-6).contains(line)


def test_travel_is_optimised_and_reported(job, capsys):
    out, _material, machine = job
    assert main(["gcode", str(out), "--machine", machine.name]) == 0
    text = capsys.readouterr().out
    assert re.search(r"sheet-01\.nc: \d+ lines", text)
    assert "shorter than in part order" in text


def test_wrong_machine_or_material_is_one_clear_line(job, capsys):
    out, _material, machine = job
    other = "diode-laser-400" if not machine.is_laser else "generic-router-800"
    assert main(["gcode", str(out), "--machine", other]) == 1
    err = capsys.readouterr().err
    # the material came from parts.json, not from a --material never given
    assert f"{out / 'parts.json'} was nested for" in err
    assert f"--material {_material.name}" not in err
    assert "\n" not in err.strip()


def test_a_material_file_that_does_not_match_is_named_as_given(job, capsys, tmp_path):
    # a copy of a bundled profile keeps its name key: the message named that, and
    # told to run parts with --material NAME, which takes the bundled profile
    from pathlib import Path

    out, material, _machine = job
    copy = tmp_path / "my-ply.toml"  # the job's own profile, on sheets 1 mm thicker
    text = Path(material.path).read_text()
    thicker = re.sub(
        r"(?m)^thickness_mm = [\d.]+",
        f"thickness_mm = {material.thickness + 1:g}",
        text,
    )
    assert thicker != text
    copy.write_text(thicker)
    assert main(["gcode", str(out), "--material", str(copy)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"fabkit: error: --material {copy} (")
    assert f"--material {copy}` first" in err


def test_an_engraving_tool_of_its_own_gets_a_program_per_sheet_run_first(
    tmp_path, capsys
):
    from pathlib import Path

    base = Path("profiles/plywood-6mm.toml").read_text()
    assert "spin_up_s = 5.0" in base
    profile = tmp_path / "ply6-vbit.toml"
    profile.write_text(
        base.replace('name = "plywood-6mm"', 'name = "ply6-vbit"').replace(
            "spin_up_s = 5.0",
            "spin_up_s = 5.0\nengrave_tool_diameter_mm = 0.6\nengrave_spindle_rpm = 16000",
        )
    )
    out = tmp_path / "job"
    argv = ["design", "--sites", "24", "--size", "400", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--material", str(profile), "--no-picture"]) == 0
    argv = ["gcode", str(out), "--material", str(profile)]
    capsys.readouterr()
    assert main(argv) == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "sheets" / "programs.json").read_text())
    # the estimate printed counts the engraving programs too (it left them out)
    total = sum(s["time_s"] + s["engrave_time_s"] for s in doc["sheets"])
    hours, rest = divmod(round(total), 3600)
    minutes, seconds = divmod(rest, 60)
    shown = (
        f"{hours} h {minutes:02d} min {seconds:02d} s"
        if hours
        else f"{minutes} min {seconds:02d} s"
    )
    assert f"engraving programs; estimated {shown}" in printed
    machine = load_machine("generic-router-800")
    depth = load_material(profile).router.engrave_depth_mm
    for sheet in doc["sheets"]:
        engrave = out / "sheets" / sheet["engrave_file"]
        assert engrave.name == sheet["file"].replace(".nc", "-engrave.nc")
        sim = simulate(engrave.read_text(), machine)
        assert sim.errors == ()
        assert sim.work_extents[0][2] == pytest.approx(-depth)  # never deeper
        assert sheet["engrave_time_s"] == pytest.approx(sim.time_s, rel=1e-3)
        # its tool path too: report.md's totals left the engraving's out
        assert sheet["engrave_cut_mm"] == pytest.approx(sim.cut_mm, abs=1e-3)
        assert sheet["engrave_rapid_mm"] == pytest.approx(sim.rapid_mm, rel=1e-3)
        cut = (out / "sheets" / sheet["file"]).read_text()
        assert "(label" not in cut
        assert "(label" in engrave.read_text()
        assert sheet["worst_deviation_mm"] <= 0.02  # the cut still matches the plan
    # report.md's per-sheet lines: both programs, like its time and cuts (it had
    # counted the cutting program's only)
    from fabkit.job import job_summary

    rows = job_summary(out)["sheets"]
    assert len(rows) == len(doc["sheets"])
    for row, sheet in zip(rows, doc["sheets"], strict=True):
        files = [out / "sheets" / sheet[key] for key in ("file", "engrave_file")]
        assert row["lines"] == sum(len(f.read_text().splitlines()) for f in files)


def test_the_programs_use_the_profile_file_the_parts_were_nested_with(tmp_path, capsys):
    # a copy of a bundled profile, edited (a 3 mm end mill) and keeping its name:
    # the programs must be made for the copy, not for the bundled file of that name
    bundled = load_material("plywood-6mm")
    text = bundled.path.read_text()
    assert "tool_diameter_mm = 6.0" not in text  # the edit below must change it
    custom = tmp_path / "my shop" / "plywood-6mm.toml"
    custom.parent.mkdir()
    edited = re.sub(r"(?m)^tool_diameter_mm = [\d.]+", "tool_diameter_mm = 3.0", text)
    assert edited != text
    custom.write_text(edited)
    out = tmp_path / "job"
    argv = ["design", "--sites", "24", "--size", "400", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--material", str(custom), "--no-picture"]) == 0
    assert main(["gcode", str(out)]) == 0  # no --material: the nest's own profile
    sheet = (out / "sheets" / "sheet-01.nc").read_text()
    assert "tool 3 mm" in sheet, sheet[:300]
    # the file gone: said in one line, not replaced by the bundled one
    custom.unlink()
    capsys.readouterr()
    assert main(["gcode", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "is not there; put it back, or give --material" in err[0]


def test_a_tool_too_wide_for_the_nests_spacing_is_one_line(tmp_path, capsys):
    out = tmp_path / "job"
    argv = ["design", "--sites", "24", "--size", "400", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--material", "plywood-6mm", "--no-picture"]) == 0
    text = load_material("plywood-6mm").path.read_text()
    wide = tmp_path / "wide.toml"
    wide.write_text(
        re.sub(
            r"(?m)^spacing_mm = [\d.]+",
            "spacing_mm = 30.0",
            re.sub(r"(?m)^tool_diameter_mm = [\d.]+", "tool_diameter_mm = 5.0", text),
        )
    )
    capsys.readouterr()
    assert main(["gcode", str(out), "--material", str(wide)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "mm apart" in err[0]
    assert "5 mm tool needs 11 mm" in err[0]
    assert "this is a bug" not in err[0]


@pytest.mark.parametrize(
    ("origin_z", "safe_z", "needle"),
    [
        # the work zero 0.1 mm above the bottom of the Z travel: the last pass's
        # 0.3 mm into the spoilboard cannot be reached
        (-9.9, 3.0, "breakthrough_mm = 0.3: the last pass goes that far through"),
        # 7 mm of Z above the spoilboard: 4 mm above 6 mm stock is 10 mm above it
        (-7.0, 4.0, "safe_z_mm = 4: the tool goes that far above the 6 mm stock, 10"),
        # 5 mm of Z above the spoilboard: the 6 mm stock alone is higher, and no
        # safe height fits (it said "expected at most -1")
        (-5.0, 4.0, "thickness_mm = 6: shallow"),
    ],
)
def test_a_machine_too_shallow_for_the_cuts_is_a_profile_mismatch_not_a_bug(
    tmp_path, capsys, origin_z, safe_z, needle
):
    # every program failed its own dry run, and fabkit called that a bug of its own
    from pathlib import Path

    base = Path("machines/generic-router-800.toml").read_text()
    shallow = base.replace("[800.0, 800.0, 100.0]", "[800.0, 800.0, 10.0]").replace(
        "[-795.0, -795.0, -80.0]", f"[-795.0, -795.0, {origin_z}]"
    )
    assert shallow != base
    machine = tmp_path / "shallow.toml"
    machine.write_text(
        shallow.replace('name = "generic-router-800"', 'name = "shallow"')
    )
    material = tmp_path / "ply6.toml"
    material.write_text(
        Path("profiles/plywood-6mm.toml")
        .read_text()
        .replace("safe_z_mm = 10.0", f"safe_z_mm = {safe_z}")
        .replace("retract_z_mm = 2.0", "retract_z_mm = 1.0")
    )
    out = tmp_path / "job"
    argv = ["design", "--sites", "24", "--size", "400", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--material", str(material), "--no-picture"]) == 0
    capsys.readouterr()
    assert main(["gcode", str(out), "--machine", str(machine)]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert needle in err
    assert f"shallow ({machine}) reaches" in err
    assert "bug" not in err
    assert not list((out / "sheets").glob("*.nc"))


def test_the_stock_lies_on_the_spoilboard_the_profiles_work_zero(tmp_path, capsys):
    # the dry run took the stock's top for the spoilboard's: 6 mm plywood on the
    # 3018 (5 mm of Z below its bed top) was refused, and safe Z was trusted by 6 mm
    out = tmp_path / "job"
    argv = ["design", "--sites", "24", "--size", "250", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    from pathlib import Path

    desk6 = tmp_path / "desk6.toml"
    desk6.write_text(
        Path("profiles/plywood-4mm-desktop.toml")
        .read_text()
        .replace('name = "plywood-4mm-desktop"', 'name = "desk6"')
        .replace("thickness_mm = 4.0", "thickness_mm = 6.0")
    )
    assert main(["parts", str(out), "--material", str(desk6), "--no-picture"]) == 0
    assert main(["gcode", str(out), "--machine", "desktop-router-300"]) == 0
    machine = load_machine("desktop-router-300")
    origin = np.array(machine.work_origin_mm)
    for nc in sorted((out / "sheets").glob("sheet-*.nc")):
        zero = (origin[0], origin[1], origin[2] + 6.0)
        sim = simulate(nc.read_text(), machine, work_offset=zero)
        assert sim.ok, sim.errors
        lo, _ = sim.machine_extents
        assert lo[2] >= origin[2] - 0.2 - 1e-9  # at most the breakthrough into the bed


def test_what_the_operator_must_do_is_said_in_programs_json_and_by_simulate(
    job, capsys
):
    # the diode's air pump has its own switch: only a comment in the G-code said so
    out, material, machine = job
    doc = json.loads((out / "sheets" / "programs.json").read_text())
    _, files = programs(out)
    if machine.is_laser:
        hand = machine.laser.air_assist != "M8" and material.laser.air_assist
        expected = ["switch the air pump on by hand"] if hand else []
    elif not material.router.engraves_separately:  # one tool, one program
        expected = []
    else:  # a V-bit of its own: the tool to put in before each program
        cut = material.router
        expected = [  # in the order the two programs run
            f"the {cut.engrave_tool_diameter_mm:g} mm engraving tool in, Z0 on the "
            "stock top",
            f"the {cut.tool_diameter_mm:g} mm end mill in, Z0 on the stock top again",
        ]
    assert all(s["operator_notes"] == expected for s in doc["sheets"])
    assert main(["simulate", str(files[0]), "--machine", machine.name]) == 0
    out = capsys.readouterr().out
    # the cut program's own note (the engraving program's is in its own file)
    assert all(f"before it runs: {note}" in out for note in expected[-1:])
