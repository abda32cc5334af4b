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
