"""`fabkit beams`: planar quads in beams.obj, a report that names what is not met."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import trimesh

from fabkit.cli import main
from fabkit.errors import counted
from fabkit.geometry.beams import quad_planarity_mm
from fabkit.geometry.joints import trimmed_quads
from tests.shapes import beam_height_error, read_obj, thin_capsule_args


@pytest.fixture(scope="module")
def design_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("spot")
    assert (
        main(
            [
                "tessellate",
                "--sites",
                "60",
                "--size",
                "1000",
                "--no-picture",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    return out


def _quads(path):
    vertices = [
        list(map(float, line.split()[1:]))
        for line in path.read_text().splitlines()
        if line.startswith("v ")
    ]
    faces = [
        [int(i) - 1 for i in line.split()[1:]]
        for line in path.read_text().splitlines()
        if line.startswith("f ")
    ]
    v = np.array(vertices)
    assert all(len(f) == 4 for f in faces)
    return v[np.array(faces)]


@pytest.mark.parametrize(
    ("extra", "stock", "tol"),
    [
        (["--height", "40"], (), 2.0),
        (["--heights", "30,40,50"], (30.0, 40.0, 50.0), 2.0),
        (["--heights", "30,40,50", "--height-tol", "1"], (30.0, 40.0, 50.0), 1.0),
    ],
    ids=["tolerance", "stock", "stock-1mm"],
)
def test_beams_are_planar_and_the_report_is_honest(
    design_dir, capsys, extra, stock, tol
):
    # every height as the bounds make it (keeping clear lowers some on purpose: its
    # own tests hold those to the normal edges' ratios)
    assert main(["beams", str(design_dir), *extra, "--no-keep-clear"]) == 0
    out = capsys.readouterr().out
    quads = _quads(design_dir / "beams.obj")
    design = json.loads((design_dir / "design.json").read_text())
    assert len(quads) == len(design["beams"]["edges"]) == 3 * 116 // 2
    # from the file: 9 decimals, as far as the design holds the corners
    assert quad_planarity_mm(quads).max() <= 1e-8
    report = json.loads((design_dir / "beams-report.json").read_text())
    assert report["planarity_mm"]["max"] <= 1e-6 * 40
    # the heights at both ends, recomputed here from the file, and the unmet list agree
    mid_i = quads[:, :2].mean(axis=1)
    mid_j = quads[:, 2:].mean(axis=1)
    e = (mid_j - mid_i) / np.linalg.norm(mid_j - mid_i, axis=1, keepdims=True)

    def height(d):
        return np.linalg.norm(d - np.sum(d * e, axis=1, keepdims=True) * e, axis=1)

    h = np.stack(
        [height(quads[:, 1] - quads[:, 0]), height(quads[:, 2] - quads[:, 3])], 1
    )
    assert np.allclose(h, report["heights_at_ends_mm"], atol=1e-5)
    off = beam_height_error(h, stock, 40.0, tol)
    assert (
        sorted(np.flatnonzero((off > 1e-6).any(axis=1)).tolist())
        == (report["unmet"]["height"])
    )
    if report["unmet"]["height"]:
        assert "NOT MET: height" in out
    # measured on this coarse model (cells about 130 mm across): a few of 174 beams
    # miss 40 +- 2 or stock +- 2, 44 miss stock +- 1
    assert len(report["unmet"]["height"]) <= (0.08 if tol == 2 else 0.3) * len(quads)
    print(f"{extra}: {len(report['unmet']['height'])} of {len(quads)} beams off")
    # no normal edge collapses (a collapsed one would make any quad trivially planar)
    normal_edges = np.concatenate(
        [quads[:, 1] - quads[:, 0], quads[:, 2] - quads[:, 3]]
    )
    assert np.linalg.norm(normal_edges, axis=1).min() > 0.5 * 30
    offset = np.concatenate(
        [
            np.linalg.norm(quads[:, 3] - quads[:, 0], axis=1),
            np.linalg.norm(quads[:, 2] - quads[:, 1], axis=1),
        ]
    )
    assert np.isclose(offset.min(), report["shortest_offset_edge_mm"])
    assert report["surface_distance_mm"]["rms"] <= report["surface_distance_mm"]["max"]
    import trimesh

    glb = trimesh.load(design_dir / "beams.glb", force="mesh")
    cut = len(quads) - len(report["unmet"]["simple"])  # bow ties are left out, named
    assert len(glb.faces) == 12 * cut  # a closed slab per beam
    assert (design_dir / "beams.png").read_bytes().startswith(b"\x89PNG")


def test_beams_without_a_design_is_a_clear_error(tmp_path, capsys):
    assert main(["beams", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "no design file; run `fabkit tessellate" in err[0]


def test_design_runs_tessellate_and_beams(tmp_path, capsys):
    out = tmp_path / "d"
    assert (
        main(
            [
                "design",
                "--sites",
                "30",
                "--size",
                "800",
                "--height",
                "30",
                "--height-tol",
                "3",
                "--no-picture",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "30 faces, 56 vertices" in text
    assert "84 beams: planarity max" in text
    design = json.loads((out / "design.json").read_text())
    assert {"polymesh", "tessellation", "beams"} <= design.keys()
    assert design["beams"]["options"]["height_mm"] == 30.0
    assert quad_planarity_mm(_quads(out / "beams.obj")).max() <= 1e-6 * 30


def test_beams_finds_a_mesh_given_by_a_relative_path(tmp_path, monkeypatch, meshes_dir):
    work = tmp_path / "work"
    work.mkdir()
    (work / "torus.obj").write_bytes((meshes_dir / "torus.obj").read_bytes())
    monkeypatch.chdir(work)
    assert (
        main(["tessellate", "torus.obj", "--sites", "20", "--no-picture", "-o", "out"])
        == 0
    )
    monkeypatch.chdir(tmp_path)  # a later stage, run from elsewhere
    assert main(["beams", "work/out", "--no-picture", "--min-length", "0"]) == 0
    assert (work / "out" / "beams.obj").exists()


def test_a_closed_output_pipe_is_not_an_error(design_dir):
    """`fabkit beams DIR | head -1`: the reader leaves early; no traceback, status 0."""
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "fabkit", "beams", str(design_dir), "--no-picture"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # nobody reads the summary
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0
    assert b"Traceback" not in err


@pytest.mark.parametrize("flag", [[], ["--keep-clear"]])
def test_keep_clear_is_the_default_and_is_recorded_and_reported(
    design_dir, capsys, flag
):
    argv = ["beams", str(design_dir), "--no-picture", "--thickness", "4"]
    assert main([*argv, *flag]) == 0
    out = capsys.readouterr().out
    design = json.loads((design_dir / "design.json").read_text())
    report = json.loads((design_dir / "beams-report.json").read_text())
    clear = report["clearance"]
    assert design["beams"]["options"]["clearance_mm"] == 4.0
    assert clear["clearance_mm"] == 4.0
    assert 0 <= clear["pairs_left"] <= clear["pairs_found"]
    assert f"clearance 4 mm: {clear['pairs_found'] or 'no'} pair" in out
    assert main([*argv, "--no-keep-clear"]) == 0
    design = json.loads((design_dir / "design.json").read_text())
    assert design["beams"]["options"]["clearance_mm"] == 0.0
    assert (
        json.loads((design_dir / "beams-report.json").read_text())["clearance"] is None
    )
    assert "clearance" not in capsys.readouterr().out


def test_no_picture_takes_away_the_old_designs_pictures(tmp_path):
    # an old tessellation.png / beams.png would pass for the new design's
    out = tmp_path / "d"
    argv = ["design", "--sites", "24", "--size", "400", "-o", str(out)]
    assert main(argv) == 0
    assert (out / "tessellation.png").is_file()
    assert (out / "beams.png").is_file()
    assert main(["beams", str(out), "--height", "30", "--no-picture"]) == 0
    assert not (out / "beams.png").exists()
    assert (out / "tessellation.png").is_file()  # the mesh is the same
    argv[2] = "30"
    assert main([*argv, "--no-picture"]) == 0
    assert not (out / "tessellation.png").exists()


def test_parallel_offsets_missed_are_named(design_dir, capsys, tmp_path):
    # --parallel was undone by the finishing steps without a word (offset edges up
    # to 5 degrees off their beam): they keep it now, and a beam that misses it is
    # named
    import shutil

    out = tmp_path / "par"
    shutil.copytree(design_dir, out)
    assert main(["beams", str(out), "--parallel", "--no-picture"]) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "beams-report.json").read_text())
    q = _quads(out / "beams.obj")  # v_i^-, v_i^+, v_j^+, v_j^- (twisted: crossed)
    design = json.loads((out / "design.json").read_text())
    beams = design["beams"]
    mids = np.array(beams["v_minus_mm"]) + np.array(beams["v_plus_mm"])
    edges = np.array(beams["edges"])
    along = mids[edges[:, 1]] - mids[edges[:, 0]]
    along /= np.linalg.norm(along, axis=1)[:, None]

    def sines(a, b):
        d = b - a
        d /= np.linalg.norm(d, axis=1)[:, None]
        return np.linalg.norm(np.cross(d, along), axis=1)

    worst = np.maximum(sines(q[:, 0], q[:, 3]), sines(q[:, 1], q[:, 2]))
    named = set(report["unmet"]["parallel"])
    off = set(np.flatnonzero(worst > np.sin(np.radians(0.5)) + 1e-6).tolist())
    assert named == off
    # and the finishing steps keep them parallel now: the worst was 2.7 degrees
    assert worst.max() < np.sin(np.radians(0.5))
    if named:
        assert f"NOT MET: parallel on {counted(len(named), 'beam')}" in printed
    else:
        assert "NOT MET: parallel" not in printed


def _quad_samples(quad, step_mm=1.0):
    """Points on a planar quad (corners in order) on a grid about ``step_mm`` apart."""
    a, b, c, d = quad
    n = int(np.ceil(max(np.linalg.norm(b - a), np.linalg.norm(c - b)) / step_mm)) + 1
    s, t = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    s, t = s.reshape(-1, 1), t.reshape(-1, 1)
    return (1 - s) * (1 - t) * a + s * (1 - t) * b + s * t * c + (1 - s) * t * d


def test_the_beams_stage_names_beams_that_pass_through_each_other(tmp_path, capsys):
    from scipy.spatial import cKDTree

    # the parts stage named the pairs, the beams stage (where --height is cheap)
    # said nothing
    out = tmp_path / "job"
    argv = ["tessellate", *thin_capsule_args(tmp_path), "-o", str(out)]
    assert main([*argv, "--no-picture"]) == 0
    argv = ["beams", str(out), "--no-picture", "--min-length", "0", "--no-keep-clear"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "beams-report.json").read_text())
    edges = json.loads((out / "design.json").read_text())["beams"]["edges"]
    clashes = report["clashes"]
    assert clashes
    first = clashes[0]["beams"]
    assert "pass through each other" in printed
    assert f"edges {first[0]}-{first[1]} " in printed
    # the pairs are those of the beams as the parts stage trims them (its default
    # per-joint radius policy; test_joints holds trimmed_quads to structure())
    beams = json.loads((out / "design.json").read_text())["beams"]
    v_minus, v_plus = np.array(beams["v_minus_mm"]), np.array(beams["v_plus_mm"])
    trimmed = trimmed_quads(_quads(out / "beams.obj"), v_minus, v_plus, edges, 6.0)
    samples = [_quad_samples(q) for q in trimmed]
    trees = [cKDTree(s) for s in samples]
    listed = {tuple(c["beams"]): c["distance_mm"] for c in clashes}
    assert [c["distance_mm"] for c in clashes] == sorted(listed.values())
    for a in range(len(edges)):
        for b in range(a + 1, len(edges)):
            if set(edges[a]) & set(edges[b]):
                assert (a, b) not in listed  # beams at one joint meet by design
                continue
            sampled = trees[b].query(samples[a], distance_upper_bound=7.0)[0].min()
            if (a, b) in listed:
                assert listed[a, b] <= sampled + 1e-6
                assert sampled < 6.0 + 1.5  # the grid's 1 mm, diagonally
            else:  # every pair closer than the 6 mm material is listed
                assert sampled >= 6.0 - 1e-6, (a, b, sampled)
    # each pair's polygon-mesh gap and cause, from polymesh.obj: edges sampled every
    # 0.5 mm, and the faces that hold both beams' edges
    poly_v, poly_f = read_obj(out / "polymesh.obj")
    on_face = [{frozenset((f[k], f[k - 1])) for k in range(len(f))} for f in poly_f]
    for c in clashes:
        a, b = (edges[n] for n in c["beams"])
        t = np.linspace(0, 1, 400)[:, None]
        pa = poly_v[a[0]] + t * (poly_v[a[1]] - poly_v[a[0]])
        pb = poly_v[b[0]] + t * (poly_v[b[1]] - poly_v[b[0]])
        sampled = cKDTree(pb).query(pa)[0].min()
        assert c["mesh_gap_mm"] <= sampled + 1e-6
        assert sampled - c["mesh_gap_mm"] < 0.5
        shared = any({frozenset(a), frozenset(b)} <= f for f in on_face)
        want = "cell" if shared else "thin" if sampled < 40.0 - 0.5 else "moved"
        if not shared and abs(sampled - 40.0) < 0.5:
            continue  # the sampling cannot tell
        assert c["cause"] == want, (c, sampled)
    # keeping clear (the default) the pairs left are the ones listed
    assert main(argv[:-1]) == 0
    report = json.loads((out / "beams-report.json").read_text())
    left = {tuple(c["beams"]) for c in report["clearance"]["left"]}
    assert {tuple(c["beams"]) for c in report["clashes"]} == left
    assert len(left) < len(listed)


def test_holding_apart_keeps_the_polish_from_folding_beams_into_each_other(
    tmp_path, capsys
):
    # Spot at 150 sites: 43 % of the polygon mesh's edges are shorter than the least
    # length, and without --hold-apart the polish's joint shifts fold beams into each
    # other (244 pairs of trimmed beams, 163 of them "moved": edges a beam height or
    # more apart in the polygon mesh)
    out = tmp_path / "spot"
    argv = ["tessellate", "--sites", "150", "--size", "500", "--no-picture"]
    assert main([*argv, "-o", str(out)]) == 0
    runs = {}
    for held in (False, True):
        extra = [] if held else ["--no-hold-apart"]  # held apart by default
        assert main(["beams", str(out), "--no-picture", *extra]) == 0
        printed = capsys.readouterr().out
        report = json.loads((out / "beams-report.json").read_text())
        design = json.loads((out / "design.json").read_text())
        assert design["beams"]["options"]["hold_apart"] is held
        assert report["hold_apart"]["on"] is held
        assert quad_planarity_mm(_quads(out / "beams.obj")).max() <= 1e-6 * 40
        moved = sum(c["cause"] == "moved" for c in report["clashes"])
        given = report["hold_apart"]["height_ends_given_up"]
        runs[held] = (len(report["clashes"]), moved, len(report["unmet"]["height"]))
        # holding apart is suggested against moved beams when it was turned off
        suggested = "the default --hold-apart instead of --no-hold-apart" in printed
        assert suggested is (not held and moved > 0)
        # the ends given up are named as such, and only when holding apart
        why = [r["why"] for r in report["unmet_reasons"] if "height_mm" in r]
        assert sum(w.startswith("given up to hold beams apart") for w in why) == given
        assert (given > 0) is (held and "given up to hold beams apart" in printed)
    (plain, plain_moved, _), (held, held_moved, heights) = runs[False], runs[True]
    assert plain_moved > 0.5 * plain  # the polish's folds, not the model, cause most
    assert held <= plain / 6, runs
    assert held_moved <= plain_moved / 10, runs
    assert heights <= 0.3 * 444  # the price: some ends off 38-42 mm, each one named


@pytest.mark.slow
def test_an_end_left_above_its_bound_is_held_up_by_the_least_length(
    meshes_dir, tmp_path
):
    # fertility at 80 cells, 600 mm: one end stood at 42.37 mm, all of its lowering
    # undone for 0.035 mm of offset edge, and the report blamed the joint's angles
    out = tmp_path / "job"
    mesh = str(meshes_dir / "fertility.obj")
    argv = ["design", mesh, "--sites", "80", "--size", "600", "--no-picture"]
    assert main([*argv, "-o", str(out)]) == 0
    design = json.loads((out / "design.json").read_text())["beams"]
    report = json.loads((out / "beams-report.json").read_text())
    edges = np.array(design["edges"])
    lo, hi = np.array(design["v_minus_mm"]), np.array(design["v_plus_mm"])
    twisted = np.zeros(len(edges), bool)
    twisted[np.array(design["twisted"], int)] = True  # listed by edge index
    l_min, high = 35.0, 42.0
    ends = np.array(report["heights_at_ends_mm"]).T.reshape(-1)  # i ends, then j ends
    E = len(edges)
    above = np.flatnonzero(ends > high + 1e-6)
    reasons = {(r["beam"], r["vertex"]): r["why"] for r in report["unmet_reasons"]}

    def shortest_advance(a, b):  # of the beams at a joint, along their mid-edges
        mid = 0.5 * (a + b)
        i, j = edges[:, 0], edges[:, 1]
        e = mid[j] - mid[i]
        e /= np.linalg.norm(e, axis=1)[:, None]
        top_j = np.where(twisted[:, None], a[j], b[j])
        low_j = np.where(twisted[:, None], b[j], a[j])
        return np.minimum(
            np.sum((low_j - a[i]) * e, axis=1), np.sum((top_j - b[i]) * e, axis=1)
        )

    for k in above:
        beam, v = int(k % E), int(edges[k % E, k // E])
        assert "--min-length" in reasons[(beam, v)]
        # brought down to its bound, the joint's beams would fall short
        ratio = high / ends[k]
        mid, half = 0.5 * (lo[v] + hi[v]), 0.5 * (hi[v] - lo[v]) * ratio
        a, b = lo.copy(), hi.copy()
        a[v], b[v] = mid - half, mid + half
        at_v = (edges == v).any(axis=1)
        assert shortest_advance(a, b)[at_v].min() < l_min
        assert ends[k] < high + 0.3  # lowered as far as the least length allows


def test_beams_that_cannot_be_made_planar_are_refused(tmp_path, capsys, monkeypatch):
    # beams 200 mm high on 30 cells of a 500 mm Spot: the exact finish gave up with
    # quads 0.3 mm off their planes, and `beams` said so in one NOT MET line, exit 0;
    # the parts stage, which does not check planarity, would have cut them flat.
    # Since the finish factorises afresh before giving up it makes even those
    # planar: here it is given one step only, so that it gives up
    from fabkit.geometry import beams as solver

    def one_step(x, edges):
        return solver._gauss_newton(x, edges, max_steps=1)

    monkeypatch.setattr(solver, "_exact_finish", one_step)
    out = tmp_path / "tall"
    tess = ["tessellate", "--sites", "30", "--size", "500", "--no-picture", "-o"]
    assert main([*tess, str(out)]) == 0
    capsys.readouterr()
    assert main(["beams", str(out), "--height", "200", "--no-picture"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "the beams could not be made planar" in err
    assert "--height 200 +- 2 mm" in err
    assert not (out / "beams.obj").exists()
    assert "beams" not in json.loads((out / "design.json").read_text())


def test_beams_in_line_at_a_joint_are_refused_and_missed_angles_named_as_joints(
    tmp_path, capsys, monkeypatch
):
    # on this design three joints of a three-sided cell came out at 1e-14 degrees:
    # `beams` said NOT MET and exited 0, and the parts stage refused it after its work
    out = tmp_path / "up-y"
    tess = ["tessellate", "--up", "+Y", "--sites", "80", "--no-picture", "-o"]
    assert main([*tess, str(out)]) == 0
    capsys.readouterr()
    assert main(["beams", str(out), "--no-picture"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert re.search(
        r"two beams at joint \d+ \(a polygon-mesh vertex; 3 joints in all\) "
        r"lie in line, [0-9.e-]+ degrees apart",
        err,
    ), err
    assert not (out / "beams.obj").exists()
    # let through, the joint-angle constraint lists them as joints (polygon-mesh
    # vertices): the line had called them beams with edge indices
    monkeypatch.setattr("fabkit.pipeline.IN_LINE_DEG", 0.0)
    assert main(["beams", str(out), "--no-picture"]) == 0
    printed = capsys.readouterr().out
    named = json.loads((out / "beams-report.json").read_text())["unmet"]["joint_angle"]
    assert named
    line = next(x for x in printed.splitlines() if "NOT MET: joint_angle" in x)
    assert f"on {counted(len(named), 'joint')} (vertex ind" in line
    assert ", ".join(map(str, named[:12])) in line


@pytest.mark.slow
def test_a_stale_factorisation_does_not_give_up_planarity(tmp_path):
    """A 10:1 capsule at 60 sites, seed 1: the exact finish's chord step fell short
    on a factorisation kept from an earlier step, and the design was refused 0.00029
    mm off plane on 3 beams ("lower the beams"), where a fresh factorisation reaches
    rounding in four steps."""
    mesh = tmp_path / "capsule.stl"
    trimesh.creation.capsule(height=180, radius=10, count=[32, 32]).export(mesh)
    out = tmp_path / "job"
    args = ["design", str(mesh), "--sites", "60", "--seed", "1", "--no-picture"]
    assert main([*args, "-o", str(out)]) == 0
    report = json.loads((out / "beams-report.json").read_text())
    assert report["solver"]["finish_converged"]
    assert report["planarity_mm"]["max"] <= 1e-9
    assert quad_planarity_mm(_quads(out / "beams.obj")).max() <= 1e-9
