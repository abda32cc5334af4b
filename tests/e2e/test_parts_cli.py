"""`fabkit parts` end to end: the cut plans read back from DXF hold what was promised."""

from __future__ import annotations

import json
import os
import shutil
from collections import deque

import ezdxf
import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from fabkit.cli import main
from tests.shapes import thin_capsule_args


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp("spot-parts")
    argv = ["design", "--sites", "60", "--size", "1000", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--material", "plywood-6mm"]) == 0
    return out


def test_dxf_read_back_has_every_part_once_inside_and_apart(job):
    doc = json.loads((job / "parts.json").read_text())
    spacing = doc["material"]["spacing_mm"]
    width, height = doc["material"]["sheet_mm"]
    margin = doc["material"]["margin_mm"]
    usable = Polygon(
        [
            (margin, margin),
            (width - margin, margin),
            (width - margin, height - margin),
            (margin, height - margin),
        ]
    ).buffer(1e-6)
    seen = []
    files = sorted((job / "sheets").glob("sheet-*.dxf"))
    assert len(files) == doc["summary"]["sheets"] == len(doc["sheets"])
    for path in files:
        dxf = ezdxf.readfile(path)
        assert dxf.header["$INSUNITS"] == 4  # mm
        msp = dxf.modelspace()
        outlines = [
            Polygon(e.get_points("xy"))
            for e in msp.query("LWPOLYLINE")
            if e.dxf.layer == "OUTLINE"
        ]
        ids = [e.dxf.text for e in msp.query("TEXT") if e.dxf.layer == "IDS"]
        circles = [e for e in msp.query("CIRCLE") if e.dxf.layer == "HOLES"]
        assert len(outlines) == len(ids)
        seen += ids
        for poly in outlines:
            assert poly.is_valid
            assert poly.within(usable)
        for a in range(len(outlines)):  # no two parts closer than the spacing
            for b in range(a + 1, len(outlines)):
                assert outlines[a].distance(outlines[b]) >= spacing - 1e-6
        n_holes = sum(len(p["holes_mm"]) for p in doc["parts"] if p["id"] in ids)
        assert len(circles) == n_holes
        for c in circles:  # every hole inside some part
            hole = Point(c.dxf.center.x, c.dxf.center.y).buffer(c.dxf.radius)
            assert any(p.buffer(1e-6).contains(hole) for p in outlines)
    assert sorted(seen) == sorted(p["id"] for p in doc["parts"])  # every part once
    assert len(set(seen)) == len(seen)


def test_assembly_order_is_breadth_first_from_the_lowest_joint(job):
    doc = json.loads((job / "parts.json").read_text())
    joints = {j["id"]: j for j in doc["joints"]}
    up = np.array(doc["up"])
    height = {k: np.dot(j["centre_mm"], up) for k, j in joints.items()}
    assert doc["joints"][0]["id"] == "J1"
    assert height["J1"] == pytest.approx(min(height.values()))
    nb = {k: [] for k in joints}
    for beam in doc["beams"]:
        a, b = beam["joints"]
        nb[a].append(b)
        nb[b].append(a)
    # an independent breadth-first search, neighbours from low to high
    seen, order, queue = {"J1"}, ["J1"], deque(["J1"])
    while queue:
        v = queue.popleft()
        for w in sorted(nb[v], key=lambda w: (height[w], *joints[w]["centre_mm"])):
            if w not in seen:
                seen.add(w)
                order.append(w)
                queue.append(w)
    assert order == [j["id"] for j in doc["joints"]]  # ids follow that order
    built = {"J1"}
    for n, step in enumerate(doc["steps"]):
        assert step["beam"] == f"B{n + 1}"
        assert step["from"] in built  # each beam touches what is built
        built.add(step["to"])
    assert len(doc["steps"]) == len(doc["beams"])


def test_labels_carry_the_ids_of_the_assembly(job):
    doc = json.loads((job / "parts.json").read_text())
    beams = {b["id"]: b for b in doc["beams"]}
    for p in doc["parts"]:
        if p["kind"] == "beam":
            words = p["label"].split()
            assert p["id"] in words
            if len(words) == 3:
                assert [words[0], words[2]] == beams[p["id"]]["joints"]
        else:
            assert p["label"] in (f"J{p['id'][1:]}", p["id"])
        assert p["engraving_mm"]
    assert doc["checks"]["parts"] == {
        "not_simple": 0,
        "holes_outside": 0,
        "labels_outside": 0,
        "off_design": 0,
        "unlabelled": 0,
        "disk_holes_blocked": 0,
        "disks_through_beams": 0,
    }


def test_parts_json_puts_every_beam_part_back_onto_its_beam_within_1e6_mm(job):
    # to_3d was written to 6 decimals: its rotation's rounding put the far end of a
    # beam 1.2e-4 mm off, where the README promises 1e-6 mm
    doc = json.loads((job / "parts.json").read_text())
    design = json.loads((job / "design.json").read_text())["beams"]
    lo, hi = np.array(design["v_minus_mm"]), np.array(design["v_plus_mm"])
    edges = np.array(design["edges"])
    worst = 0.0
    for beam in doc["beams"]:
        part = next(p for p in doc["parts"] if p["id"] == beam["id"])
        i, j = edges[beam["edge"]]
        corners = np.array([lo[i], hi[i], lo[j], hi[j]])  # one plane: the beam's quad
        centre = corners.mean(axis=0)
        normal = np.linalg.svd(corners - centre)[2][-1]
        outline = np.asarray(part["outline_mm"], float)
        h = np.column_stack([outline, np.zeros(len(outline)), np.ones(len(outline))])
        placed = (h @ np.asarray(part["to_3d"], float).T)[:, :3]
        worst = max(worst, float(np.abs((placed - centre) @ normal).max()))
    assert worst < 1e-6


def test_summary_and_sheet_files(job, capsys):
    doc = json.loads((job / "parts.json").read_text())
    s = doc["summary"]
    assert s["sheets"] >= s["lower_bound"] >= 1
    assert 0 < s["utilisation"] <= 1
    for sheet in doc["sheets"]:
        for f in sheet["files"]:
            assert (job / f).stat().st_size > 0
    assert (job / "sheets" / "sheet-01.png").read_bytes().startswith(b"\x89PNG")
    # the folder is renamed into place from a temporary one, which is made 0700:
    # others on a shared workshop computer could not open the cut files
    umask = os.umask(0)
    os.umask(umask)
    assert (job / "sheets").stat().st_mode & 0o777 == 0o777 & ~umask


def test_parts_and_cut_plans_made_in_one_process_are_the_same_files(job, tmp_path):
    # the parts (their labels) and the sheets' files are made in --jobs processes:
    # made in this one alone, the same bytes
    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    assert main(["parts", str(copy), "--material", "plywood-6mm", "--jobs", "1"]) == 0
    assert (copy / "parts.json").read_bytes() == (job / "parts.json").read_bytes()
    files = sorted(p.name for p in (job / "sheets").iterdir())
    assert sorted(p.name for p in (copy / "sheets").iterdir()) == files
    assert any(f.endswith(".dxf") for f in files)
    assert any(f.endswith(".png") for f in files)
    for name in files:
        assert (copy / "sheets" / name).read_bytes() == (
            job / "sheets" / name
        ).read_bytes(), name


def _end_midpoints(outline):
    """Mid-points of a beam outline's two trimmed ends (its two steepest edges)."""
    o = np.asarray(outline, float)
    edges = [(o[k], o[(k + 1) % len(o)]) for k in range(len(o))]
    steep = sorted(
        edges, key=lambda e: abs(e[1][0] - e[0][0]) / np.linalg.norm(e[1] - e[0])
    )
    return sorted(((a + b) / 2 for a, b in steep[:2]), key=lambda m: m[0])


def test_tie_holes_where_the_profile_says_or_listed_as_moved(job, capsys):
    from fabkit.fab.material import load_material

    doc = json.loads((job / "parts.json").read_text())
    asked = load_material("plywood-6mm").tie_hole_from_end
    holes = doc["summary"]["tie_holes"]
    assert holes["from_end_mm"] == asked
    moved = {b for b, _, _ in holes["moved"]}
    parts = {p["id"]: p for p in doc["parts"]}
    for beam in doc["beams"]:
        part = parts[beam["id"]]
        ends = _end_midpoints(part["outline_mm"])
        centres = [np.array(h[:2]) for h in part["holes_mm"]]
        # measured from the outline, not taken from what parts.json says
        inset = [min(np.linalg.norm(c - m) for c in centres) for m in ends]
        as_asked = all(abs(d - asked) <= 1.0 for d in inset)
        assert as_asked == (beam["id"] not in moved), (beam["id"], inset)
    assert holes["as_asked"] == len(doc["beams"]) - len(moved)
    assert holes["as_asked"] > 0.8 * len(doc["beams"])
    assert main(["parts", str(job), "--material", "plywood-6mm"]) == 0
    out = capsys.readouterr().out
    if moved:
        assert f"note: {len(moved)} beams of {len(doc['beams'])} are too short" in out
    else:
        assert "too short for tie holes" not in out


def test_errors_are_one_line_and_leave_no_stale_results(job, tmp_path, capsys):
    assert main(["parts", str(job), "--material", "plywod-6mm"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "did you mean 'plywood-6mm'" in err[0]
    empty = tmp_path / "nothing"
    empty.mkdir()
    assert main(["parts", str(empty)]) == 1
    assert "no design file" in capsys.readouterr().err
    # a design without beams: the parts stage says what to run first
    assert (
        main(["tessellate", "--sites", "30", "--no-picture", "-o", str(tmp_path / "t")])
        == 0
    )
    capsys.readouterr()
    assert main(["parts", str(tmp_path / "t")]) == 1
    assert "run `fabkit beams" in capsys.readouterr().err


def test_up_axis_with_a_minus_sign_and_other_policies(job, capsys):
    # the axis is the model file's: the bundled Spot stands on its +Y, so +Y is the
    # design's +Z and the order is the default one
    before = json.loads((job / "parts.json").read_text())["steps"]
    assert main(["parts", str(job), "--up", "+Y", "--no-picture"]) == 0
    doc = json.loads((job / "parts.json").read_text())
    assert doc["up"] == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
    assert doc["steps"] == before
    # `--up -Y` must not be taken for an option; building downwards starts at the top
    argv = ["parts", str(job), "--up", "-Y", "--no-picture", "--no-disks"]
    assert main([*argv, "--nesting-effort", "0.5"]) == 0
    doc = json.loads((job / "parts.json").read_text())
    assert doc["up"] == pytest.approx([0.0, 0.0, -1.0], abs=1e-9)
    top = max(j["centre_mm"][2] for j in doc["joints"])
    assert doc["joints"][0]["centre_mm"][2] == pytest.approx(top)
    assert doc["summary"]["disks"] == 0
    assert main(["parts", str(job), "--radius-policy", "global", "--no-picture"]) == 0
    doc = json.loads((job / "parts.json").read_text())
    radii = {j["radius_mm"] for j in doc["joints"]}
    assert len(radii) == 1  # one radius for every joint
    assert radii.pop() == pytest.approx(
        max(j["radius_needed_mm"] for j in doc["joints"])
    )
    out = capsys.readouterr().out
    assert "lower bound" in out


def test_keep_grain_lays_every_part_along_the_sheet(job, capsys):
    argv = [
        "parts",
        str(job),
        "--keep-grain",
        "--no-picture",
        "--nesting-effort",
        "0.5",
    ]
    assert main(argv) == 0
    doc = json.loads((job / "parts.json").read_text())
    assert doc["keep_grain"] is True
    angles = [p["placement"]["angle_deg"] for p in doc["parts"]]
    assert angles
    assert all(abs((a + 90.0) % 180.0 - 90.0) < 1e-9 for a in angles)
    # the default lays beams on their flattest side, which turns some of them
    argv.remove("--keep-grain")
    assert main(argv) == 0
    doc = json.loads((job / "parts.json").read_text())
    assert doc["keep_grain"] is False
    angles = [p["placement"]["angle_deg"] for p in doc["parts"]]
    assert any(abs((a + 90.0) % 180.0 - 90.0) > 1e-6 for a in angles)
    capsys.readouterr()


def _trimmed_samples(doc, step_mm=1.0):
    """Points on every beam part's trimmed mid-quad in 3D, by beam id (dense grid)."""
    out = {}
    for p in doc["parts"]:
        if p["kind"] != "beam":
            continue
        outline = np.asarray(p["outline_mm"], float)
        lo, hi = outline.min(axis=0), outline.max(axis=0)
        xs = np.arange(lo[0], hi[0] + step_mm, step_mm)
        ys = np.arange(lo[1], hi[1] + step_mm, step_mm)
        grid = np.array([(x, y) for x in xs for y in ys])
        poly = Polygon(outline).buffer(1e-9)
        flat = np.array([g for g in grid if poly.contains(Point(g))] + list(outline))
        h = np.column_stack([flat, np.zeros(len(flat)), np.ones(len(flat))])
        out[p["id"]] = (h @ np.asarray(p["to_3d"], float).T)[:, :3]
    return out


def _joints_of(doc):
    return {b["id"]: set(b["joints"]) for b in doc["beams"]}


def test_beams_that_pass_through_each_other_are_named(tmp_path, capsys):
    from scipy.spatial import cKDTree

    out = tmp_path / "job"
    argv = ["design", *thin_capsule_args(tmp_path), "-o", str(out)]
    assert main([*argv, "--no-picture"]) == 0
    assert main(["parts", str(out), "--no-picture"]) == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "parts.json").read_text())
    clashes = doc["clashes"]
    assert clashes
    assert doc["summary"]["clashes"] == len(clashes)
    assert f"warning: {len(clashes)} pairs of beams pass through each other" in printed
    # the beams stage, where --height is cheap to change, named the same pairs at the
    # same distances: both measure the beams trimmed at their joints
    edge_of = {b["id"]: b["edge"] for b in doc["beams"]}
    report = json.loads((out / "beams-report.json").read_text())
    early = {tuple(c["beams"]): c["distance_mm"] for c in report["clashes"]}
    late = {tuple(sorted(edge_of[b] for b in c["beams"])): c for c in clashes}
    assert early.keys() == late.keys()
    for pair, c in late.items():
        assert c["distance_mm"] == pytest.approx(early[pair], abs=5e-4)  # 0.001 mm
    samples, joints = _trimmed_samples(doc), _joints_of(doc)
    thickness = doc["material"]["thickness_mm"]
    for c in clashes[:12]:
        a, b = c["beams"]
        assert not joints[a] & joints[b]  # beams at one joint meet by design
        sampled = cKDTree(samples[b]).query(samples[a])[0].min()
        assert c["distance_mm"] <= sampled + 1e-6
        assert sampled < thickness + 1.5  # the sample's 1 mm grid, diagonally


def test_a_model_thick_enough_has_no_clashes(tmp_path):
    import trimesh
    from scipy.spatial import cKDTree

    mesh = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=3).export(mesh)
    out = tmp_path / "job"
    argv = ["design", str(mesh), "--sites", "30", "--size", "400", "-o", str(out)]
    assert main([*argv, "--no-picture"]) == 0
    assert main(["parts", str(out), "--no-picture"]) == 0
    doc = json.loads((out / "parts.json").read_text())
    assert doc["clashes"] == []
    assert doc["summary"]["clashes"] == 0
    samples, joints = _trimmed_samples(doc, step_mm=2.0), _joints_of(doc)
    trees = {k: cKDTree(v) for k, v in samples.items()}
    for a in samples:
        for b in samples:
            if a < b and not joints[a] & joints[b]:
                gap = trees[b].query(samples[a], distance_upper_bound=6.0)[0].min()
                assert gap >= 6.0 - 1e-6, (a, b, gap)


def test_no_disk_meets_another_joints_beam_or_disk(job):
    # each disk is placed clear of every part round it, not only of its own beams
    # (placed against its own beams only, 107 pairs had met on the default job)
    from fabkit.fab.part import Part

    doc = json.loads((job / "parts.json").read_text())
    assert doc["disk_clashes"] == []
    assert doc["summary"]["disk_clashes"] == 0
    summary = doc["summary"]
    assert summary["disks"] + summary["disks_left_out"] == summary["joints"]
    parts = [
        Part(p["id"], p["kind"], np.array(p["outline_mm"]), to_3d=np.array(p["to_3d"]))
        for p in doc["parts"]
    ]
    own = {b["id"]: set(b["joints"]) for b in doc["beams"]}
    joint_of = {j["disk"]: j["id"] for j in doc["joints"] if j["disk"]}
    middle = {p.id: p.in_model(p.outline).mean(axis=0) for p in parts}
    size = {
        p.id: np.linalg.norm(p.in_model(p.outline) - middle[p.id], axis=1).max()
        for p in parts
    }
    t = doc["material"]["thickness_mm"]
    tried = 0
    for disk in (p for p in parts if p.kind == "disk"):
        for other in parts:
            if other is disk or joint_of[disk.id] in own.get(other.id, ()):
                continue
            if np.linalg.norm(middle[disk.id] - middle[other.id]) > (
                size[disk.id] + size[other.id] + t
            ):
                continue
            tried += 1
            # sampled independently: the other part's slab on a grid inside it
            assert _overlap_points(disk, other, t) == 0, (disk.id, other.id)
    assert tried > 50  # disks near other joints' parts: the test shows something
    # parts.json says where each disk went, as its to_3d puts it
    by_id = {p.id: p for p in parts}
    sides = set()
    for j in (j for j in doc["joints"] if j["disk"]):
        disk = by_id[j["disk"]]
        off = (disk.to_3d[:3, 3] - np.array(j["centre_mm"])) @ np.array(j["axis"])
        assert j["disk_side"] == ("outside" if off > 0 else "inside")
        gap = abs(off) - 0.5 * j["height_mm"] - 0.5 * t
        assert j["disk_off_ends_mm"] == pytest.approx(max(gap, 0.0), abs=1e-3)
        sides.add(j["disk_side"])
    assert sides == {"inside", "outside"}


def _overlap_points(disk, other, t, step=0.5):
    from shapely import contains_xy
    from shapely.geometry import Polygon

    outline = Polygon(other.outline)
    x0, y0, x1, y1 = outline.bounds
    gx, gy = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    inside = contains_xy(outline, gx.ravel(), gy.ravel())
    flat = np.c_[gx.ravel()[inside], gy.ravel()[inside]]
    rim = Polygon(disk.outline).buffer(-0.02)
    count = 0
    for z in np.linspace(-0.5 * t, 0.5 * t, 7):
        pts = other.in_model(flat) + z * other.to_3d[:3, 2]
        rel = pts - disk.to_3d[:3, 3]
        depth = rel @ disk.to_3d[:3, 2]
        band = np.abs(depth) < 0.5 * t - 0.02
        seen = rel[band] @ disk.to_3d[:3, :2]
        count += int(contains_xy(rim, seen[:, 0], seen[:, 1]).sum())
    return count


def test_parts_glb_holds_every_part_in_place_as_a_closed_slab(job):
    # read back with trimesh: each part's corners where its to_3d puts them, moved
    # half the thickness to either side; every slab closed, its volume the outline's
    # area times the thickness
    import trimesh

    from fabkit.fab.part import Part

    doc = json.loads((job / "parts.json").read_text())
    t = doc["material"]["thickness_mm"]
    scene = trimesh.load(job / "parts.glb", force="scene", process=False)
    meshes = {}
    for name, geom in scene.geometry.items():
        # back from glTF's metres and +Y up: (x, z, -y) / 1000 -> (x, y, z) mm
        v = np.asarray(geom.vertices) * 1000.0
        v = v[:, [0, 2, 1]] * [1, -1, 1]
        meshes[name] = trimesh.Trimesh(v, geom.faces, process=False)
    for kind in ("beam", "disk"):
        parts = [
            Part(p["id"], kind, np.array(p["outline_mm"]), to_3d=np.array(p["to_3d"]))
            for p in doc["parts"]
            if p["kind"] == kind
        ]
        mesh = meshes[f"{kind}s"]
        assert len(mesh.vertices) == sum(2 * len(p.outline) for p in parts)
        first = 0
        for p in parts:
            k = len(p.outline)
            mid = p.in_model(p.outline)
            half = 0.5 * t * p.to_3d[:3, 2]
            got = mesh.vertices[first : first + 2 * k]
            assert np.allclose(got, np.vstack([mid - half, mid + half]), atol=1e-3)
            first += 2 * k
        pieces = mesh.split(only_watertight=False)
        assert len(pieces) == len(parts)
        assert all(piece.is_watertight for piece in pieces)
        area = sum(abs(p.area) for p in parts)
        assert mesh.volume == pytest.approx(area * t, rel=1e-4)


@pytest.mark.parametrize(
    ("material", "warned"), [("plywood-4mm", True), ("plywood-6mm", False)]
)
def test_parts_from_other_stock_than_the_beams_were_made_for_are_warned_of(
    job, tmp_path, capsys, material, warned
):
    # the beams were held apart by 6 mm (the design's --thickness); `fabkit run
    # --from parts` said so for 4 mm stock, `fabkit parts` did not
    import shutil

    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    capsys.readouterr()
    argv = ["parts", str(copy), "--material", material, "--no-picture"]
    assert main([*argv, "--nesting-effort", "0.2"]) == 0
    out = capsys.readouterr().out
    said = "the beams in design.json were made for 6 mm material"
    assert (said in out) is warned, out
    if warned:
        assert f"fabkit beams {copy} --thickness 4" in out


def test_a_part_with_no_room_for_its_id_is_cut_bare_and_named(job, tmp_path, capsys):
    """A part with no room for even its id at the smallest cap height is made
    without a label, and parts, parts.json and the booklet say which and where.

    It used to stop the parts stage (and `fabkit run` tried two more seeds and two
    isotropies first: fandisk at 400 cells took 6 min to refuse one 37 mm sliver).
    """
    import shutil

    from fabkit.config import bundled_dir
    from fabkit.export.booklet import _step_note, load_job

    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    profile = (bundled_dir("profiles") / "plywood-6mm.toml").read_text()
    big = tmp_path / "big-ids.toml"  # 24 mm letters: on few of the 40 mm beams
    big.write_text(
        profile.replace(
            "label_cap_height_mm = 12.0", "label_cap_height_mm = 24.0"
        ).replace("label_min_cap_height_mm = 3.0", "label_min_cap_height_mm = 24.0")
    )
    capsys.readouterr()
    argv = ["parts", str(copy), "--material", str(big), "--no-picture"]
    assert main([*argv, "--nesting-effort", "0.2"]) == 0
    out = capsys.readouterr().out
    doc = json.loads((copy / "parts.json").read_text())
    bare = [p for p in doc["parts"] if not p["label"]]
    labelled = [p for p in doc["parts"] if p["label"]]
    assert bare  # some parts, not all, have room for 24 mm letters
    assert labelled
    for p in bare:
        assert p["engraving_mm"] == []
        assert p["label_cap_mm"] == 0
        assert len(p["holes_mm"]) == 2 or p["kind"] == "disk"
    for p in labelled:
        assert p["engraving_mm"]
        assert p["label_cap_mm"] == pytest.approx(24.0)
    sheet_of = {p["id"]: p["sheet"] for p in doc["parts"]}
    assert [(b["part"], b["sheet"]) for b in doc["unlabelled"]] == [
        (p["id"], sheet_of[p["id"]]) for p in bare
    ]
    assert doc["summary"]["unlabelled"] == len(bare)
    for b in doc["unlabelled"]:  # its least width across, at most its box's sides
        assert 0 < b["narrowest_mm"] <= min(b["size_mm"]) + 1e-9
    assert doc["checks"]["parts"]["unlabelled"] == 0  # a label made of no strokes
    assert doc["material"]["label_min_cap_mm"] == 24.0
    said = f"{len(bare)} parts have no room for even their ids ("
    assert said in out
    first = bare[0]
    assert f"{first['id']} on sheet {first['sheet']}" in out
    assert "at 24 mm cap height, 1.5 mm clear of the edges and tie holes" in out
    assert "they are cut without a label; write each id on its part" in out
    # the booklet's step for a bare beam says to write its id on it
    steps = load_job(doc, json.loads((copy / "design.json").read_text()))
    step = next(s for s in steps.steps if s.beam in {p["id"] for p in bare})
    assert f"Not engraved (no room): write {step.beam} on it" in _step_note(steps, step)


def test_label_sizes_are_recorded_and_the_small_ones_counted(job, capsys):
    """``label_cap_mm`` is the height the label was engraved at (its ink is the
    text's at that height or more, and at most at the profile's largest), and
    ``fabkit parts`` counts the labels under three widths of the groove.

    Last in the file: it makes the job's parts again without pictures, which the
    tests before it read.
    """
    from fabkit.fab.labels import text_strokes
    from fabkit.fab.material import engrave_width, load_material

    m = load_material("plywood-6mm")
    assert main(["parts", str(job), "--no-picture"]) == 0
    out = capsys.readouterr().out
    doc = json.loads((job / "parts.json").read_text())

    def ink(strokes):
        return sum(
            float(np.linalg.norm(np.diff(np.asarray(st), axis=0), axis=1).sum())
            for st in strokes
        )

    for p in doc["parts"]:
        cap = p["label_cap_mm"]
        assert m.label_min_cap_height - 1e-3 <= cap <= m.label_cap_height + 1e-3
        words = p["label"].split()
        least = sum(ink(text_strokes(w, cap)) for w in words)
        most = sum(ink(text_strokes(w, m.label_cap_height)) for w in words)
        assert least - 0.05 <= ink(p["engraving_mm"]) <= most + 0.05, p["id"]
    small = [p for p in doc["parts"] if p["label_cap_mm"] < 3 * engrave_width(m)]
    counted = f"{len(small)} of {len(doc['parts'])} labels are under 9.5 mm high"
    assert (counted in out) == bool(small)
    assert ("labels are under" in out) == bool(small)
