"""A job folder whose files were damaged or edited: one clear line, nothing lost.

Every stage reads ``design.json`` or ``parts.json`` through a checked reader; a broken
file must give a one-line error naming the file and the field (exit 1, no traceback),
and must not cost the outputs of the last good run before the error is found. The
property test mutates ``parts.json`` at random: whatever the reader lets through, the
G-code stage can use, and the booklet uses or refuses in one line of its own (it also
checks the assembly steps against the parts).
"""

from __future__ import annotations

import copy
import json
import math
import re
import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fabkit.cli import main
from fabkit.config import find_profile
from fabkit.errors import InvalidInputError
from fabkit.export.booklet import load_job
from fabkit.export.design import read_design, read_parts
from fabkit.pipeline import sheet_parts_of


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    out = tmp_path_factory.mktemp("good-job")
    argv = ["design", "--sites", "24", "--size", "400", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--no-picture"]) == 0
    assert main(["gcode", str(out)]) == 0
    return out


@pytest.fixture
def job(good, tmp_path):
    copy_of = tmp_path / "job"
    shutil.copytree(good, copy_of)
    return copy_of


def edit(path, change):
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def one_error_line(capsys, *needles):
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("fabkit: error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _set(*keys, value):
    def change(doc):
        target = doc
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value

    return change


PARTS_DAMAGE = {
    "not an object": (lambda doc: doc.clear() or doc.update({"x": 1}), "version"),
    "no parts": (_set("parts", value="abc"), "parts"),
    "outline as text": (_set("parts", 0, "outline_mm", value="abc"), "outline_mm"),
    "outline NaN": (_set("parts", 2, "outline_mm", 1, value=[math.nan, 1.0]), "NaN"),
    "sheet out of range": (_set("parts", 1, "sheet", value=99), "sheet = 99"),
    "ragged holes": (_set("parts", 0, "holes_mm", value=[[1, 2]]), "holes_mm"),
    "no placement": (lambda doc: doc["parts"][0].pop("placement"), "placement"),
    "thickness below 0": (_set("material", "thickness_mm", value=-3), "thickness_mm"),
    "placed off its sheet": (
        _set("parts", 0, "placement", "x_mm", value=-500),
        "outside",
    ),
    "sheet without its number": (
        lambda doc: doc["sheets"][0].pop("number"),
        "sheets[0]",
    ),
    "sheet listing no part": (_set("sheets", 0, "parts", value=["X9"]), "sheets[0]"),
    "joint without a centre": (lambda doc: doc["joints"][0].pop("centre_mm"), "J1"),
    "disk of no part": (_set("joints", 0, "disk", value=[1, 2]), "disk = [1, 2]"),
    "beam without joints": (_set("beams", 0, "joints", value=None), "beam B1"),
    "step out of order": (_set("steps", 0, "step", value=7), "steps[0]"),
    "summary as text": (_set("summary", value="abc"), "summary"),
    "clash of an unknown beam": (
        _set(
            "clashes",
            value=[{"beams": ["B1", "X9"], "distance_mm": 0, "at_mm": [0, 0, 0]}],
        ),
        "clashes[0]: beams",
    ),
    "clash without a place": (
        _set("clashes", value=[{"beams": ["B1", "B2"], "distance_mm": 1.0}]),
        "clashes[0]: at_mm",
    ),
    # each of these crashed the booklet, or gave one that contradicts itself
    "no steps": (_set("steps", value=[]), "no step puts on B1"),
    "steps leaving beams out": (
        lambda doc: doc.update(steps=doc["steps"][:3]),
        "no step puts on",
    ),
    "up of zeros": (_set("up", value=[0, 0, 0]), "up = [0, 0, 0]"),
    "up as text": (_set("up", value="+Z"), "up = '+Z'"),
    "step with another beam's joints": (
        _set("steps", 4, "from", value="J1"),
        "steps[4]",
    ),
    "beam put on twice": (
        lambda doc: doc["steps"][6].update(beam=doc["steps"][2]["beam"]),
        "put on twice",
    ),
    "part on a sheet that does not list it": (
        lambda doc: (
            doc["sheets"][0]["parts"].remove(doc["parts"][0]["id"]),
            doc["sheets"][1]["parts"].append(doc["parts"][0]["id"]),
        ),
        "the part says sheet 1",
    ),
    "disk that is a beam": (_set("joints", 0, "disk", value="B5"), "not a disk part"),
    "disk side of no side": (
        _set("joints", 0, "disk_side", value="up"),
        "J1: disk_side = 'up'",
    ),
    "disk off its ends by less than 0": (
        _set("joints", 0, "disk_off_ends_mm", value=-2),
        "J1: disk_off_ends_mm = -2",
    ),
    "twisted as text": (_set("beams", 0, "twisted", value="no"), "twisted = 'no'"),
    "twice the same id": (
        lambda doc: doc["parts"].append(copy.deepcopy(doc["parts"][0])),
        "twice",
    ),
}


@pytest.mark.parametrize("stage", ["gcode", "booklet"])
@pytest.mark.parametrize("case", sorted(PARTS_DAMAGE))
def test_a_damaged_parts_file_is_one_line_naming_it(job, capsys, stage, case):
    change, needle = PARTS_DAMAGE[case]
    edit(job / "parts.json", change)
    assert main([stage, str(job)]) == 1
    one_error_line(capsys, "parts.json", needle)


def test_a_truncated_parts_file_is_one_line(job, capsys):
    text = (job / "parts.json").read_text()
    (job / "parts.json").write_text(text[: len(text) // 2])
    assert main(["gcode", str(job)]) == 1
    one_error_line(capsys, "parts.json", "not a JSON parts file")


DESIGN_DAMAGE = {
    "edges as text": (_set("beams", "edges", value="abc"), "beams.edges"),
    "edge to no vertex": (_set("beams", "edges", 0, value=[0, 10**6]), "row 0"),
    "NaN corner": (_set("beams", "v_plus_mm", 3, 1, value=math.nan), "NaN"),
    "corner beyond any model": (
        _set("beams", "v_plus_mm", 0, value=[1e308, 1e308, 1e308]),
        "beams.v_plus_mm: row 0 holds [1e+308, 1e+308, 1e+308]: beyond",
    ),
    "2-D corners": (
        lambda doc: doc["beams"].update(
            v_minus_mm=[p[:2] for p in doc["beams"]["v_minus_mm"]]
        ),
        "v_minus_mm",
    ),
    "no beams": (_set("beams", value=None), "beams section"),
}


@pytest.mark.parametrize("case", sorted(DESIGN_DAMAGE))
def test_a_damaged_design_stops_parts_before_it_removes_anything(job, capsys, case):
    change, needle = DESIGN_DAMAGE[case]
    before = (job / "parts.json").read_bytes()
    edit(job / "design.json", change)
    assert main(["parts", str(job)]) == 1
    one_error_line(capsys, "design.json", needle)
    assert (job / "parts.json").read_bytes() == before  # the last good run's parts


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (_set("polymesh", "faces", 2, value=[1, 2, 10**6]), "polymesh.faces[2]"),
        (_set("polymesh", "vertices_mm", value="abc"), "polymesh.vertices_mm"),
        (
            lambda doc: doc["source"].update(bundled=False, path="/nowhere/gone.obj"),
            "source.path /nowhere/gone.obj",
        ),
    ],
)
def test_a_damaged_design_stops_beams_before_it_removes_anything(
    job, capsys, change, needle
):
    edit(job / "design.json", change)
    assert main(["beams", str(job)]) == 1
    one_error_line(capsys, "design.json", needle)
    assert (job / "parts.json").is_file()


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (
            _set("surface", "area_mm2", value=math.nan),
            "NaN is not a number JSON allows",
        ),
        (_set("source", "up", value=5), "source.up = 5"),
    ],
)
def test_a_design_field_beams_only_passes_on_is_checked_too(
    job, capsys, change, needle
):
    before = (job / "parts.json").read_bytes()
    edit(job / "design.json", change)
    assert main(["beams", str(job)]) == 1
    one_error_line(capsys, "design.json", needle)
    assert (job / "parts.json").read_bytes() == before


def test_the_booklet_does_without_a_damaged_source_section(job, capsys):
    edit(job / "design.json", _set("source", value="abc"))  # only the title uses it
    assert main(["booklet", str(job)]) == 0
    assert (job / "assembly.pdf").is_file()


def test_options_are_checked_before_a_run_unmarks_the_job(job, capsys):
    (job / "report.md").write_text("# finished\n")
    for bad in (["--height-tol", "-1"], ["--min-length", "1e9"], ["--heights", "0"]):
        try:
            status = main(["run", "--from", "beams", "-o", str(job), *bad])
        except SystemExit as usage:  # argparse refuses some values itself
            status = usage.code
        assert status in (1, 2)
        capsys.readouterr()
        assert (job / "report.md").is_file(), bad
        assert (job / "parts.json").is_file(), bad


def test_a_least_length_as_long_as_the_model_is_refused(job, capsys):
    assert main(["beams", str(job), "--min-length", "1e9"]) == 1
    one_error_line(capsys, "--min-length 1e+09", "half as long as the model")
    assert (job / "parts.json").is_file()


def test_a_mistyped_option_keeps_the_programs_of_the_last_run(job, capsys):
    programs = sorted((job / "sheets").glob("sheet-*.nc"))
    assert programs
    assert main(["gcode", str(job), "--machine", "generic-router-8000"]) == 1
    one_error_line(capsys, "generic-router-8000")
    assert sorted((job / "sheets").glob("sheet-*.nc")) == programs
    with pytest.raises(SystemExit) as usage:  # argparse: exit 2, before any work
        main(["parts", str(job), "--nesting-effort", "0"])
    assert usage.value.code == 2
    assert (job / "parts.json").is_file()


def test_a_failed_stage_takes_the_finished_mark_with_it(job, capsys):
    (job / "report.md").write_text("# finished\n")  # as `fabkit run` leaves it
    assert main(["gcode", str(job)]) == 0
    assert not (job / "report.md").exists()  # a stage ran on its own: not `run`'s job
    (job / "report.md").write_text("# finished\n")
    edit(job / "parts.json", _set("parts", 0, "sheet", value=0))
    assert main(["booklet", str(job)]) == 1
    capsys.readouterr()
    assert not (job / "report.md").exists()
    assert not (job / "assembly.pdf").exists()


def test_an_output_folder_under_a_file_is_one_line(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    argv = ["tessellate", "--sites", "8", "-o", str(tmp_path / "afile" / "job")]
    assert main(argv) == 1
    one_error_line(capsys, "afile", "not a folder")


# --- any mutation: refused by the reader, or usable by the stages after it --------------

_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=3),
    st.lists(st.floats(-1e3, 1e3), max_size=4),
    st.lists(st.lists(st.floats(allow_nan=True), max_size=4), max_size=4),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
)
_PART_KEYS = st.sampled_from(
    [
        "id",
        "kind",
        "label",
        "outline_mm",
        "holes_mm",
        "engraving_mm",
        "to_3d",
        "sheet",
        "placement",
    ]
)


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    where=st.one_of(
        st.tuples(st.just("part"), st.integers(0, 5), _PART_KEYS),
        st.tuples(st.just("placement"), st.integers(0, 5), st.sampled_from(["x_mm"])),
        st.tuples(
            st.just("material"),
            st.just(0),
            st.sampled_from(["name", "thickness_mm", "sheet_mm"]),
        ),
        st.tuples(st.just("top"), st.just(0), st.sampled_from(["parts", "sheets"])),
    ),
    value=_VALUES,
)
def test_what_the_parts_reader_lets_through_the_stages_can_use(
    good, tmp_path_factory, where, value
):
    doc = json.loads((good / "parts.json").read_text())
    kind, n, key = where
    if kind == "part":
        doc["parts"][n][key] = value
    elif kind == "placement":
        doc["parts"][n]["placement"][key] = value
    elif kind == "material":
        doc["material"][key] = value
    else:
        doc[key] = value
    path = tmp_path_factory.mktemp("mutated") / "parts.json"
    path.write_text(json.dumps(doc))
    try:
        checked = read_parts(path)
    except InvalidInputError as err:
        message = str(err)
    else:
        message = None
    if message is not None:
        assert str(path) in message
        assert "\n" not in message
        return
    by_sheet = sheet_parts_of(checked)
    assert sum(len(v) for v in by_sheet.values()) == len(checked["parts"])
    refused = None
    try:  # the booklet checks the steps against the parts on its own: a clean line
        load_job(checked, read_design(good / "design.json"), str(path))
    except InvalidInputError as err:
        refused = str(err)
    assert refused is None or str(path) in refused


def test_a_material_the_design_cannot_be_cut_from_keeps_the_last_parts(
    job, tmp_path, capsys
):
    profile = tmp_path / "huge-holes.toml"
    text = (find_profile("plywood-6mm", "profiles")).read_text()
    assert "tie_hole_diameter_mm = " in text
    profile.write_text(
        re.sub(r"tie_hole_diameter_mm = [0-9.]+", "tie_hole_diameter_mm = 55", text)
    )
    before = (job / "parts.json").read_bytes()
    sheets = sorted(p.name for p in (job / "sheets").iterdir())
    assert main(["parts", str(job), "--material", str(profile)]) == 1
    one_error_line(
        capsys,
        "too narrow for a 55 mm tie hole",
        f"tie_hole_diameter_mm in the material profile ({profile})",
    )
    assert (job / "parts.json").read_bytes() == before
    assert sorted(p.name for p in (job / "sheets").iterdir()) == sheets
