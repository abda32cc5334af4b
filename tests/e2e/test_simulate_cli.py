"""fabkit simulate on real cut plans: time, warnings, preview, and cut verification."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from fabkit.cli import main
from fabkit.pipeline import designed_parts_of_dxf

TOOL = 3.0  # mm
THICKNESS = 6.0  # plywood-6mm


@pytest.fixture(scope="module")
def sheet(tmp_path_factory):
    out = tmp_path_factory.mktemp("simulate")
    argv = ["design", "--sites", "30", "--size", "600", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--no-picture"]) == 0
    return out / "sheets" / "sheet-01.dxf"


def program(dxf, *, offset=TOOL / 2, skip=(), depth=THICKNESS + 1.0):
    """A reference router program cutting every part of ``dxf`` (holes first)."""
    lines = ["G21 G90 G17 G94", "G0 Z5", "M3 S18000", "G4 P3"]
    for pid, (outline, holes) in sorted(designed_parts_of_dxf(dxf).items()):
        if pid in skip:
            continue
        for hx, hy, d in holes:
            r = d / 2 - offset
            lines += [
                f"G0 X{hx + r:.4f} Y{hy:.4f}",
                f"G1 Z{-depth:.3f} F300",
                f"G2 X{hx + r:.4f} Y{hy:.4f} I{-r:.4f} J0 F800",
                "G0 Z5",
            ]
        ring = shapely.Polygon(outline).buffer(offset, quad_segs=32).exterior
        xy = np.asarray(ring.coords) if offset > 0 else np.asarray(outline)
        lines += [f"(part {pid})", f"G0 X{xy[0, 0]:.4f} Y{xy[0, 1]:.4f}"]
        lines.append(f"G1 Z{-depth:.3f} F300")
        lines += [f"G1 X{x:.4f} Y{y:.4f} F1500" for x, y in [*xy[1:], xy[0]]]
        lines.append("G0 Z5")
    lines += ["M5", "G0 X0 Y0", "M30"]
    return "\n".join(lines) + "\n"


def verify(tmp_path, dxf, text, capsys, *extra):
    nc = tmp_path / "sheet-01.nc"
    nc.write_text(text)
    argv = ["simulate", str(nc), "--verify-against", str(dxf), "--json"]
    argv += ["--tool-diameter", str(TOOL), "--thickness", str(THICKNESS), *extra]
    status = main(argv)
    return status, json.loads(capsys.readouterr().out)


def test_a_compensated_program_frees_every_part_as_designed(sheet, tmp_path, capsys):
    status, doc = verify(tmp_path, sheet, program(sheet), capsys)
    check = doc["verification"]
    assert status == 0
    assert doc["ok"]
    assert check["ok"]
    assert set(check["parts"]) == set(designed_parts_of_dxf(sheet))
    assert check["worst_mm"] < 0.01
    assert doc["time_s"] > 0
    assert doc["cut_mm"] > 0


def test_without_tool_compensation_every_part_is_a_tool_radius_small(
    sheet, tmp_path, capsys
):
    text = program(sheet, offset=0.0)
    status, doc = verify(tmp_path, sheet, text, capsys)
    assert status == 1
    assert not doc["verification"]["ok"]
    worst = [w for w in doc["verification"]["parts"].values() if w is not None]
    assert worst
    assert min(worst) >= TOOL / 2 - 0.01


def test_a_part_left_out_is_named(sheet, tmp_path, capsys):
    first = sorted(designed_parts_of_dxf(sheet))[0]
    status, doc = verify(tmp_path, sheet, program(sheet, skip={first}), capsys)
    assert status == 1
    assert f"{first}: not freed" in doc["verification"]["problems"]


def test_too_shallow_frees_nothing(sheet, tmp_path, capsys):
    status, doc = verify(tmp_path, sheet, program(sheet, depth=THICKNESS - 0.5), capsys)
    assert status == 1
    assert all(w is None for w in doc["verification"]["parts"].values())


def test_text_report_and_preview(sheet, tmp_path, capsys):
    nc = tmp_path / "p.nc"
    nc.write_text(program(sheet))
    png = tmp_path / "p.png"
    assert main(["simulate", str(nc), "--preview", str(png)]) == 0
    out = capsys.readouterr().out
    assert "estimated time" in out
    assert "no errors" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_errors_are_one_line_with_the_line_number(tmp_path, capsys):
    nc = tmp_path / "bad.nc"
    nc.write_text("G21 G90\nG0 X10\nG1 X20\n")
    assert main(["simulate", str(nc)]) == 1
    err = capsys.readouterr().err
    assert "bad.nc: line 3:" in err
    assert "22" in err
    assert main(["simulate", str(tmp_path / "missing.nc")]) == 1
    assert "missing.nc: cannot be read" in capsys.readouterr().err
    assert main(["simulate", str(nc), "--machine", "no-such-machine"]) == 1
    assert "generic-router-800" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--preview", "{tmp}/view.jpg"], "the picture is a PNG"),
        (["--preview", "{tmp}/no-folder/view.png"], "no-folder does not exist"),
        (["--preview", "{tmp}"], "is a folder; give a file name"),
        (
            [
                "--verify-against",
                "{tmp}/gone.dxf",
                "--tool-diameter",
                "3",
                "--thickness",
                "6",
            ],
            "gone.dxf: cannot read the cut plan",
        ),
        (
            [
                "--verify-against",
                "{tmp}/empty.dxf",
                "--tool-diameter",
                "3",
                "--thickness",
                "6",
            ],
            "empty.dxf: cannot read the cut plan (not a DXF file)",
        ),
    ],
)
def test_bad_output_and_plan_paths_are_one_line(tmp_path, capsys, extra, message):
    nc = tmp_path / "ok.nc"
    nc.write_text("G21 G90 G94\nG0 X10 Y10 Z5\nM5\n")
    (tmp_path / "empty.dxf").write_text("")
    extra = [a.replace("{tmp}", str(tmp_path)) for a in extra]
    assert main(["simulate", str(nc), *extra]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert message in err
    assert "Traceback" not in err
    assert not list(tmp_path.glob("*.png*"))


def test_other_coordinate_systems_are_given_with_wcs(tmp_path, capsys):
    nc = tmp_path / "g55.nc"
    nc.write_text("G21 G90 G94\nG55\nG0 X10 Y10 Z5\nG1 Z-1 F300\nG1 X60 F800\nG0 Z5\n")
    # never set, G55's zero is machine zero: X 10 is past the travel's 0
    assert main(["simulate", str(nc), "--json"]) == 1  # errors: exit 1
    capsys.readouterr()
    assert main(["simulate", str(nc), "--json", "--wcs", "g55=-400,-400,-60"]) == 0
    doc = json.loads(capsys.readouterr().out)
    # extents in the program's own coordinates (G55's), not G54's
    box = doc["work_extents_mm"]
    assert (box["min"], box["max"]) == ([10.0, 10.0, -1.0], [60.0, 10.0, 5.0])
    with pytest.raises(SystemExit) as exit_info:
        main(["simulate", str(nc), "--wcs", "G54=1,2,3"])
    assert exit_info.value.code == 2
    assert "G55..G59=X,Y,Z" in capsys.readouterr().err
    # one system given twice, at two places: refused, not the last one kept
    twice = ["--wcs", "G55=-400,-400,-60", "--wcs", "G55=-300,-400,-60"]
    assert main(["simulate", str(nc), *twice]) == 1
    err = capsys.readouterr().err
    assert "--wcs G55 given twice, at -400,-400,-60 and -300,-400,-60" in err
    assert main(["simulate", str(nc), *twice[:2], *twice[:2]]) == 0  # the same: fine


def test_the_extents_of_a_full_circle_are_its_box(tmp_path, capsys):
    # its box, X 0 .. 10 and Y -5 .. 5, to 0.01 mm (never -0.00: see cli._mm2)
    nc = tmp_path / "circle.nc"
    nc.write_text("G21 G90\nG0 X0 Y0 Z5\nG1 Z-1 F300\nG2 X0 Y0 I5 J0\nG0 Z5\nM30\n")
    assert main(["simulate", str(nc), "--machine", "generic-router-800"]) == 0
    out = capsys.readouterr().out.splitlines()
    (line,) = [x for x in out if x.startswith("  extents (work)")]
    assert "-0.00" not in line, line
    assert "X 0.00 .. 10.00, Y -5.00 .. 5.00, Z -1.00 .. 5.00 mm" in line, line


def test_a_tool_as_wide_as_the_sheet_is_refused_before_any_sweep(
    sheet, tmp_path, capsys
):
    # a diameter typed in the wrong unit (1e7 mm) would buffer every cut with
    # thousands of segments a quarter turn for minutes; the sheet bounds it
    status = main(
        [
            "simulate",
            str(_write(tmp_path, program(sheet))),
            "--verify-against",
            str(sheet),
            "--tool-diameter",
            "1e7",
            "--thickness",
            str(THICKNESS),
        ]
    )
    err = capsys.readouterr().err
    assert status == 1
    assert len(err.strip().splitlines()) == 1, err
    assert "--tool-diameter 1e+07 mm is as wide as the sheet" in err


def _write(tmp_path, text):
    nc = tmp_path / "p.nc"
    nc.write_text(text)
    return nc


RELATIVE = "G21 G91 G94\nM3 S12000\nG1 X100 F2000\nG1 Y50\nG1 X-100\nG1 Y-50\nM5\n"


def test_a_relative_job_is_dry_run_from_the_start_given(tmp_path, capsys):
    nc = _write(tmp_path, RELATIVE)
    # from machine zero, X+100 leaves the travel; the message asks for --start
    assert main(["simulate", str(nc), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["start_mm"] == [0.0, 0.0, 0.0]
    assert any("--start" in e["message"] for e in doc["errors"]), doc["errors"]
    # negative values after the option, as an operator types them
    assert main(["simulate", str(nc), "--start", "-300,-200,-10", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["start_mm"] == [-300.0, -200.0, -10.0]
    origin = [795.0, 795.0, 80.0]  # machine zero in the profile's work coordinates
    low = [s + o for s, o in zip(doc["start_mm"], origin, strict=True)]
    assert doc["work_extents_mm"]["min"][:2] == pytest.approx(low[:2])
    assert doc["work_extents_mm"]["max"][:2] == pytest.approx(
        [low[0] + 100, low[1] + 50]
    )


def test_a_start_outside_the_travel_is_one_line(tmp_path, capsys):
    nc = _write(tmp_path, RELATIVE)
    assert main(["simulate", str(nc), "--start", "300,-200,0"]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert "--start 300,-200,0: outside the travel of generic-router-800" in err
    assert "X 300 not in -800 .. 0" in err


def test_json_lists_every_error_where_the_text_lists_the_first_ones(tmp_path, capsys):
    from fabkit.gcode.simulate import MAX_LISTED

    bad = MAX_LISTED + 7
    nc = tmp_path / "many.nc"
    nc.write_text("G21 G90 G94\n" + "G41 X1\n" * bad)  # G41: error 20 on each line
    assert main(["simulate", str(nc), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert [e["line"] for e in doc["errors"]] == list(range(2, bad + 2))
    assert {e["code"] for e in doc["errors"]} == {20}
    assert all(e["more"] == 0 for e in doc["errors"])
    assert main(["simulate", str(nc)]) == 1
    err = capsys.readouterr().err
    assert f"(and {bad - MAX_LISTED} more lines)" in err


def test_without_machine_the_programs_header_names_it(tmp_path, capsys):
    # a laser program dry-run as the default router said "no errors", cut 0.00 m
    nc = tmp_path / "laser.nc"
    body = "G21 G90 G17 G94 G54\nM4 S0\nG0 X10 Y10\nG1 X50 S800 F3000\nM5\n"
    nc.write_text(
        "(fabkit sheet 1 of 1: 1 parts, plywood-3mm)\n(laser diode-laser-400: "
        "kerf 0.2 mm, 2 passes)\n" + body
    )
    assert main(["simulate", str(nc)]) == 0
    captured = capsys.readouterr()
    assert "on diode-laser-400 (laser mode)" in captured.out
    assert "as its header says" in captured.err
    assert "cut 0.04 m" in captured.out  # the 40 mm cut, burnt by the laser
    mine = tmp_path / "mine.nc"
    mine.write_text("(router my-router, tool 3.175 mm)\n" + body)
    assert main(["simulate", str(mine)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "made for my-router, which is no bundled machine" in err[0]
    assert "--machine FILE.toml" in err[0]
    plain = tmp_path / "plain.nc"
    plain.write_text(body.replace("M4", "M3"))  # no header: the default machine
    assert main(["simulate", str(plain)]) == 0
    assert "on generic-router-800" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("content", "said"), [(b"", "empty"), ("G21\n".encode("utf-16"), "UTF-16")]
)
def test_json_says_why_a_program_cannot_be_read(tmp_path, capsys, content, said):
    # `simulate --json` printed nothing on stdout for such a file: a script that
    # reads the JSON got no answer at all (G-code sweep, L1)
    nc = tmp_path / "job.nc"
    nc.write_bytes(content)
    assert main(["simulate", str(nc), "--json"]) == 1
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["ok"] is False
    assert doc["program"] == str(nc)
    assert said in doc["errors"][0]["message"]
    assert doc["errors"][0]["message"] in captured.err  # and the usual line
