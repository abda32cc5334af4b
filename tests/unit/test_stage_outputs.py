"""What a stage removes when it runs again: everything made from its old output."""

from __future__ import annotations

import pytest

from fabkit.pipeline import READS, STAGE_OUTPUTS, _drop_downstream, later_stages

FILES = {
    "tessellate": ["design.json", "polymesh.obj", "tessellation.png"],
    "beams": ["beams.obj", "beams.glb", "beams.png", "beams-report.json"],
    "parts": ["parts.json", "sheets/sheet-01.dxf", "sheets/sheet-01.svg"],
    "gcode": ["sheets/sheet-01.nc", "sheets/sheet-01-toolpath.png"],
    "booklet": ["assembly.pdf"],
}
ORDER = ["tessellate", "beams", "parts", "gcode", "booklet"]


def _job(tmp_path):
    for names in FILES.values():
        for name in names:
            (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / name).write_text("x")
    (tmp_path / "sheets" / "programs.json").write_text("{}")
    (tmp_path / "report.md").write_text("done")
    (tmp_path / "notes.txt").write_text("the user's own file")


def _kept(tmp_path):
    return {
        p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file()
    }


def _made_from(stage):
    """The stages that read ``stage``'s output, directly or through another."""
    out, grew = set(), True
    while grew:
        grew = False
        for name, source in READS.items():
            if name not in out and (source == stage or source in out):
                out.add(name)
                grew = True
    return out


@pytest.mark.parametrize("stage", ORDER)
@pytest.mark.parametrize("own", [False, True])
def test_a_stage_removes_what_was_made_from_it_and_the_finished_mark(
    tmp_path, stage, own
):
    _job(tmp_path)
    _drop_downstream(tmp_path, stage, own=own)
    kept = _kept(tmp_path)
    gone = _made_from(stage) | ({stage} if own and stage != "tessellate" else set())
    assert "report.md" not in kept
    assert "notes.txt" in kept
    for name, files in FILES.items():
        for f in files:
            assert (f not in kept) == (name in gone), (stage, f)
    assert ("sheets/programs.json" in kept) == (not {"parts", "gcode"} & gone)
    assert set(later_stages(stage)) == _made_from(stage)
    assert later_stages(stage) == [s for s in ORDER if s in _made_from(stage)]


def test_every_stage_but_tessellate_has_outputs_and_a_source():
    assert set(STAGE_OUTPUTS) == set(READS) == set(ORDER[1:])


def test_parts_up_is_an_axis_of_the_model_file(tmp_path):
    from fabkit.errors import InvalidInputError
    from fabkit.pipeline import model_axis

    path = tmp_path / "design.json"
    # the model stood on its +Y: file +Y is the design's +Z, file +Z its -Y
    stood = [[2, 0, 0, 5], [0, 0, -2, 0], [0, 2, 0, 0], [0, 0, 0, 1]]
    design = {"source": {"transform": stood}}
    assert model_axis(design, "+Y", path) == pytest.approx([0, 0, 1])
    assert model_axis(design, "-Z", path) == pytest.approx([0, 1, 0])
    assert model_axis({}, "-X", path) == pytest.approx([-1, 0, 0])  # none recorded
    for broken in ("x", [[0] * 4] * 4, [[1, 2]]):
        with pytest.raises(InvalidInputError, match=r"source\.transform is not"):
            model_axis({"source": {"transform": broken}}, "+Y", path)


@pytest.mark.parametrize(
    "name", [n for names in FILES.values() for n in names if n.endswith(".obj")]
)
def test_tessellate_refuses_a_mesh_that_is_a_file_of_the_job(tmp_path, name):
    # tessellate JOB/polymesh.obj -o JOB replaced the very file it read
    from fabkit.errors import InvalidInputError
    from fabkit.pipeline import tessellate

    _job(tmp_path)
    before = _kept(tmp_path)
    with pytest.raises(InvalidInputError) as err:
        tessellate(tmp_path / name, tmp_path, sites=20)
    assert f"the mesh is the job's own {name}" in str(err.value)
    assert _kept(tmp_path) == before
    assert (tmp_path / name).read_text() == "x"  # untouched


def test_a_mesh_beside_the_job_files_is_no_job_file(tmp_path):
    from fabkit.pipeline import _check_not_a_job_file

    _job(tmp_path)
    _check_not_a_job_file(tmp_path / "model.obj", tmp_path)  # the user's own file
    _check_not_a_job_file(tmp_path / "sheets" / "scan.obj", tmp_path)


def test_a_design_whose_mesh_changed_since_it_was_tessellated_is_refused(tmp_path):
    # beams read the changed mesh as the model and measured the beams against it
    from fabkit.errors import InvalidInputError
    from fabkit.geometry.mesh import mesh_digest
    from fabkit.pipeline import design_source

    mesh = tmp_path / "model.obj"
    mesh.write_text("v 0 0 0\n")
    design = {
        "source": {"path": str(mesh), "size_mm": 500, "blake2b": mesh_digest(mesh)}
    }
    assert design_source(design, tmp_path / "design.json") == (mesh, 500.0)
    mesh.write_text("v 0 0 1\n")
    with pytest.raises(InvalidInputError) as err:
        design_source(design, tmp_path / "design.json")
    assert "the mesh has changed since this design was tessellated" in str(err.value)
    del design["source"]["blake2b"]  # a design from before the digest: taken as it is
    assert design_source(design, tmp_path / "design.json") == (mesh, 500.0)


@pytest.mark.parametrize(
    ("thick", "refused"), [(0.5, True), (7.9, True), (10.0, False)]
)
def test_beams_higher_than_the_model_is_thick_are_refused_first(
    tmp_path, thick, refused
):
    # a 100 x 100 x 0.5 plate at --size 500: 193 pairs of beams through each other,
    # and run went on to cut them
    import trimesh

    from fabkit.errors import InvalidInputError
    from fabkit.pipeline import design_options

    plate = tmp_path / "plate.stl"
    trimesh.creation.box(extents=[100, 100, thick]).export(plate)
    kw = {"sites": 20, "size_mm": 500.0, "up": None, "height_mm": 40.0}
    if not refused:  # 50 mm thick at 500 mm: beams 40 mm high may stand in it
        assert design_options(plate, **kw).height_mm == 40.0
        return
    with pytest.raises(InvalidInputError) as err:
        design_options(plate, **kw)
    message = str(err.value)
    assert message.startswith("--height 40: beams higher than the model is thick")
    assert f"({thick * 5:.1f} mm at its thinnest" in message
