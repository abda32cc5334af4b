"""The assembly booklet of a real job: every id where the steps say, pages that render."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess

import numpy as np
import pypdf
import pytest
import shapely

from fabkit.cli import main

STEP_LINE = re.compile(
    r"Step (\d+) of (\d+): beam (B\d+) joins (J\d+) to (J\d+) - "
    r"(no cable ties yet|1 cable tie|2 cable ties)"
)


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp("booklet")
    argv = ["design", "--sites", "40", "--size", "800", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    assert main(["parts", str(out), "--no-picture"]) == 0
    assert main(["booklet", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def doc(job):
    return json.loads((job / "parts.json").read_text())


@pytest.fixture(scope="module")
def pages(job):
    reader = pypdf.PdfReader(job / "assembly.pdf")
    return [page.extract_text() for page in reader.pages]


def titled(pages, prefix):
    return [n for n, text in enumerate(pages) if text.startswith(prefix)]


def words(text):
    return set(re.findall(r"\b[BJD]\d+\b", text))


def test_steps_are_the_assembly_order_with_every_id_on_its_page(doc, pages):
    steps = doc["steps"]
    seen = []
    for n, text in enumerate(pages):
        for m in STEP_LINE.finditer(text):
            seen.append((n, int(m[1]), int(m[2]), m[3], m[4], m[5]))
    assert [s[1] for s in seen] == list(range(1, len(steps) + 1))
    assert all(s[2] == len(steps) for s in seen)
    assert [(s[3], s[4], s[5]) for s in seen] == [
        (s["beam"], s["from"], s["to"]) for s in steps
    ]
    # breadth-first: each step starts from a joint that is already built
    built = {steps[0]["from"]}
    for s in steps:
        assert s["from"] in built
        built.add(s["to"])
    # the joint tags drawn at both ends of each step's beam are on that step's page
    for page, _, _, beam, a, b in seen:
        assert {beam, a, b} <= words(pages[page])
    # six steps per page, in order, with nothing else on those pages
    step_pages = sorted({s[0] for s in seen})
    assert step_pages == list(range(step_pages[0], step_pages[-1] + 1))
    per_page = [sum(1 for s in seen if s[0] == p) for p in step_pages]
    assert all(k == per_page[0] for k in per_page[:-1])
    assert per_page[-1] <= per_page[0]


def test_every_part_and_joint_id_is_in_the_parts_table(doc, pages):
    table = titled(pages, "Parts")
    found = set().union(*(words(pages[n]) for n in table))
    assert {p["id"] for p in doc["parts"]} <= found
    assert {j["id"] for j in doc["joints"]} <= found
    for p in doc["parts"]:  # the engraved text is printed as it is engraved
        if p["kind"] == "beam":
            assert any(p["label"] in pages[n] for n in table), p["id"]


def test_parts_table_gives_each_part_the_box_a_ruler_finds(doc, pages):
    """A beam's size is along its edge by its height; a disk's is its smallest box.

    The smallest box is found here by turning the outline through half a turn in
    0.25 degree steps, not by the booklet's own means.
    """
    text = "\n".join(pages[n] for n in titled(pages, "Parts"))
    printed = {
        m[1]: (float(m[2]), float(m[3]))
        for m in re.finditer(r"^([BD]\d+) .*?(\d+\.\d) x (\d+\.\d) ", text, re.M)
    }
    assert set(printed) == {p["id"] for p in doc["parts"]}
    turns = np.radians(np.arange(0.0, 180.0, 0.25))
    rotations = np.stack([np.cos(turns), np.sin(turns)], axis=1)
    disks = 0
    for p in doc["parts"]:
        outline = np.asarray(p["outline_mm"], float)
        if p["kind"] == "beam":
            expected = tuple(np.ptp(outline, axis=0))
        else:
            disks += 1
            along = outline @ rotations.T  # (points, turns)
            across = outline @ np.stack([-rotations[:, 1], rotations[:, 0]], 1).T
            a, b = np.ptp(along, axis=0), np.ptp(across, axis=0)
            best = int(np.argmin(a * b))
            expected = (max(a[best], b[best]), min(a[best], b[best]))
        assert printed[p["id"]] == pytest.approx(expected, abs=0.15), p["id"]
    assert disks > 0


def test_each_sheet_map_names_the_parts_on_its_sheet(doc, pages):
    # by what the assembler finds engraved on them: a beam its id, a disk its joint's
    # (the list under the map named disks by their part ids, the map by their joints)
    engraved = {
        p["id"]: p["id"] if p["kind"] == "beam" or not p["label"] else p["label"]
        for p in doc["parts"]
    }
    assert any(engraved[k] != k for k in engraved)  # disks engraved J.., not D..
    maps = titled(pages, "Sheet ")
    assert len(maps) == len(doc["sheets"])
    for n, sheet in zip(maps, doc["sheets"], strict=True):
        assert pages[n].startswith(f"Sheet {sheet['number']} of {len(doc['sheets'])}")
        listed = pages[n].split("engraved", 1)[1]  # the list under the map
        named = [engraved[p] for p in sheet["parts"]]
        assert sorted(set(named)) == sorted(set(named) & words(listed))
        assert not {p for p in sheet["parts"] if engraved[p] != p} & words(listed)


def table_pages_hold(pages, prefix, count_rows):
    """Pages of a table; every page but the last holds the same number of rows."""
    numbers = titled(pages, prefix)
    rows = [count_rows(pages[n]) for n in numbers]
    assert all(r == rows[0] for r in rows[:-1])
    assert 0 < rows[-1] <= rows[0]
    return numbers, rows[0], sum(rows)


def test_page_count_is_cover_tables_sheet_maps_and_steps(doc, pages):
    n_parts, n_steps = len(doc["parts"]), len(doc["steps"])
    parts_pages, per_page, total = table_pages_hold(
        pages, "Parts", lambda t: len(re.findall(r"^[BD]\d+ ", t, re.M))
    )
    assert total == n_parts
    assert len(parts_pages) == math.ceil(n_parts / per_page)
    list_pages, per_page_l, total_l = table_pages_hold(
        pages,
        "Assembly list",
        lambda t: len(re.findall(r"^\d+ B\d+ J\d+ J\d+ ", t, re.M)),
    )
    assert total_l == n_steps
    assert len(list_pages) == math.ceil(n_steps / per_page_l)
    # each new disk with the sheet it is cut from
    listed = " ".join(" ".join(pages[n].split()) for n in list_pages)
    sheet_of = {p["id"]: p["sheet"] for p in doc["parts"]}
    for j in doc["joints"]:
        if j["disk"]:
            assert f"{j['id']} ({j['disk']}, sheet {sheet_of[j['disk']]})" in listed
    step_pages = titled(pages, "Steps ")
    assert len(step_pages) == math.ceil(n_steps / 6)
    assert pages[0].startswith("Assembly booklet")
    expected = (
        1 + len(parts_pages) + len(doc["sheets"]) + len(step_pages) + len(list_pages)
    )
    assert len(pages) == expected
    # in that order, numbered
    order = [0, *parts_pages, *titled(pages, "Sheet "), *step_pages, *list_pages]
    assert order == list(range(len(pages)))
    for n, text in enumerate(pages, 1):
        assert f"page {n} of {len(pages)}" in text


def test_cover_bill_of_materials_matches_the_parts(doc, pages):
    cover = pages[0]
    summary = doc["summary"]

    def value(name):
        m = re.search(rf"^{re.escape(name)}\s*(.+)$", cover, re.M)
        assert m, name
        return m[1].strip()

    assert value("Beams") == str(summary["beams"])
    assert value("Joints") == str(summary["joints"])
    assert value("Support disks") == str(summary["disks"])
    # one tie from each beam end to its joint's disk; one through all the beams of a
    # joint without a disk
    beams_at = {}
    for b in doc["beams"]:
        for j in b["joints"]:
            beams_at[j] = beams_at.get(j, 0) + 1
    ties = sum(
        n if j["disk"] else 1 for j in doc["joints"] for n in [beams_at[j["id"]]]
    )
    assert value("Cable ties") == str(ties)
    width, height = doc["material"]["sheet_mm"]
    assert value("Sheets") == f"{summary['sheets']} of {width:g} x {height:g} mm"
    cut = sum(
        shapely.Polygon(p["outline_mm"]).exterior.length
        + sum(math.pi * d for _, _, d in p["holes_mm"])
        for p in doc["parts"]
    )
    assert value("Cut length (outlines and holes)") == f"{cut / 1000:.2f} m"
    # the finished size: the extent of the parts in space (the support disks too:
    # on a torus they reach 22 mm below the beams), largest side within 1 mm
    corners = np.vstack(
        [
            (
                np.c_[
                    p["outline_mm"],
                    np.zeros(len(p["outline_mm"])),
                    np.ones(len(p["outline_mm"])),
                ]
                @ np.array(p["to_3d"]).T
            )[:, :3]
            for p in doc["parts"]
        ]
    )
    sides = [
        float(v)
        for v in re.findall(r"\d+", value("Finished size (width x depth x height)"))
    ]
    up = np.array(doc["up"])
    assert abs(sides[2] - np.ptp(corners @ up)) <= 1.0
    assert max(sides) <= np.linalg.norm(np.ptp(corners, axis=0)) + 1.0
    # width and depth: no narrower than the footprint in any direction across up,
    # and their product no larger than the footprint's axis-aligned box
    flat = corners - np.outer(corners @ up, up)
    hull = shapely.MultiPoint(flat[:, :2] if abs(up[2]) > 0.9 else flat).convex_hull
    widths = []
    for a in np.radians(np.arange(0, 180, 1.0)):
        d = np.array([np.cos(a), np.sin(a)])
        widths.append(np.ptp(np.array(hull.exterior.coords) @ d))
    assert sides[1] >= min(widths) - 1.0
    assert sides[0] * sides[1] <= np.ptp(flat[:, 0]) * np.ptp(flat[:, 1]) + 2 * sum(
        sides
    )


def test_same_input_gives_the_same_bytes_and_letter_is_letter(job, tmp_path):
    first = (job / "assembly.pdf").read_bytes()
    assert main(["booklet", str(job)]) == 0
    assert (job / "assembly.pdf").read_bytes() == first
    copy = tmp_path / "letter"
    shutil.copytree(job, copy)
    assert main(["booklet", str(copy), "--paper", "letter"]) == 0
    reader = pypdf.PdfReader(copy / "assembly.pdf")
    sizes = {tuple(round(float(v)) for v in p.mediabox[2:]) for p in reader.pages}
    assert sizes <= {(612, 792), (792, 612)}
    assert (612, 792) in sizes
    a4 = pypdf.PdfReader(job / "assembly.pdf")
    assert {tuple(round(float(v)) for v in p.mediabox[2:]) for p in a4.pages} <= {
        (595, 842),
        (842, 595),
    }


def page_sizes(pdf):
    return {
        tuple(round(float(v)) for v in p.mediabox[2:])
        for p in pypdf.PdfReader(pdf).pages
    }


def test_the_paper_is_remembered_until_another_is_asked_for(job, tmp_path):
    # `fabkit run --from gcode` after a letter booklet had made it on A4 again
    copy = tmp_path / "remembered"
    shutil.copytree(job, copy)
    assert main(["booklet", str(copy), "--paper", "letter"]) == 0
    assert main(["booklet", str(copy)]) == 0  # no --paper: the last one
    assert page_sizes(copy / "assembly.pdf") <= {(612, 792), (792, 612)}
    assert json.loads((copy / "design.json").read_text())["booklet"] == {
        "paper": "letter"
    }
    assert main(["booklet", str(copy), "--paper", "A4"]) == 0  # as it is written
    assert main(["booklet", str(copy)]) == 0
    assert page_sizes(copy / "assembly.pdf") <= {(595, 842), (842, 595)}


def test_every_font_is_embedded(job):
    # a print shop's RIP substitutes fonts that are not embedded (and PDF/X refuses
    # them); the booklet had used the base fonts Helvetica and Helvetica-Bold
    reader = pypdf.PdfReader(job / "assembly.pdf")
    fonts = {}
    for page in reader.pages:
        for font in page["/Resources"]["/Font"].values():
            font = font.get_object()
            fonts[font["/BaseFont"]] = font
    assert len(fonts) == 2, sorted(fonts)  # DejaVu Sans and DejaVu Sans Bold
    for name, font in fonts.items():
        descriptor = font["/FontDescriptor"].get_object()
        assert "/FontFile2" in descriptor, f"{name} is not embedded"
        assert "DejaVuSans" in name


def test_every_page_renders(job, tmp_path):
    tool = shutil.which("pdftoppm")
    if tool is None:
        if os.environ.get("FABKIT_REQUIRE_SHARED"):
            pytest.fail(
                "pdftoppm (Debian's poppler-utils) is missing; .ci/run installs it"
            )
        pytest.skip("pdftoppm (poppler-utils) is not installed")
    n_pages = len(pypdf.PdfReader(job / "assembly.pdf").pages)
    run = subprocess.run(
        [tool, "-r", "12", "-gray", str(job / "assembly.pdf"), str(tmp_path / "p")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert "Error" not in run.stderr
    images = sorted(tmp_path.glob("p-*.pgm"))
    assert len(images) == n_pages
    for image in images:  # every page has ink on it
        data = image.read_bytes()
        pixels = np.frombuffer(data.split(b"\n", 3)[3], np.uint8)
        assert pixels.min() < 128, image.name


def test_missing_or_broken_parts_file_is_one_clear_line(tmp_path, capsys):
    assert main(["booklet", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert "parts.json: not found; run `fabkit parts" in err
    assert "\n" not in err
    (tmp_path / "parts.json").write_text('{"format": "fabkit-parts", "version": 1}')
    (tmp_path / "design.json").write_text('{"format": "fabkit-design", "version": 1}')
    (tmp_path / "assembly.pdf").write_bytes(b"old")
    assert main(["booklet", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert "parts.json: the material section is missing" in err
    assert "\n" not in err
    assert not (tmp_path / "assembly.pdf").exists()  # no stale booklet is left


def test_a_new_parts_run_drops_the_old_booklet(job, tmp_path):
    copy = tmp_path / "again"
    shutil.copytree(job, copy)
    assert (copy / "assembly.pdf").exists()
    assert main(["parts", str(copy), "--no-picture", "--nesting", "paper"]) == 0
    assert not (copy / "assembly.pdf").exists()


def ppm_pixels(path):
    """(h, w, 3) uint8 of a binary PPM written by pdftoppm."""
    data = path.read_bytes()
    _, size, _, pixels = data.split(b"\n", 3)
    w, h = (int(v) for v in size.split())
    return np.frombuffer(pixels, np.uint8)[: w * h * 3].reshape(h, w, 3)


def test_large_structures_are_drawn_around_the_new_beam(job, tmp_path, monkeypatch):
    import fabkit.export.booklet as booklet

    tool = shutil.which("pdftoppm")
    if tool is None:
        pytest.skip("pdftoppm (poppler-utils) is not installed")
    copy = tmp_path / "zoom"
    shutil.copytree(job, copy)
    monkeypatch.setattr(booklet, "FULL_VIEW_MAX", 20)
    monkeypatch.setattr(booklet, "CONTEXT_BEAMS", 30)
    assert main(["booklet", str(copy)]) == 0
    reader = pypdf.PdfReader(copy / "assembly.pdf")
    texts = [p.extract_text() for p in reader.pages]
    steps = titled(texts, "Steps ")
    found = [int(m[1]) for n in steps for m in STEP_LINE.finditer(texts[n])]
    doc = json.loads((copy / "parts.json").read_text())
    assert found == list(range(1, len(doc["steps"]) + 1))
    # every step page, zoomed or not, shows the highlighted (orange) new beam
    for variant, folder in (("whole", job), ("zoomed", copy)):
        for n in (steps[0], steps[len(steps) // 2], steps[-1]):
            stem = tmp_path / f"{variant}-{n}"
            pdf = folder / "assembly.pdf"
            args = [tool, "-r", "30", "-f", str(n + 1), "-l", str(n + 1)]
            subprocess.run([*args, "-singlefile", str(pdf), str(stem)], check=True)
            rgb = ppm_pixels(stem.with_suffix(".ppm")).astype(int)
            orange = (
                (abs(rgb[..., 0] - 0xF0) < 40)
                & (abs(rgb[..., 1] - 0x8C) < 40)
                & (rgb[..., 2] < 60)
            )
            assert orange.sum() >= 6, (variant, n)


def test_earlier_stages_drop_what_was_made_from_their_old_output(job, tmp_path):
    copy = tmp_path / "rerun"
    shutil.copytree(job, copy)
    assert main(["beams", str(copy), "--no-picture"]) == 0
    for name in ("parts.json", "sheets", "assembly.pdf"):
        assert not (copy / name).exists(), name
    assert (copy / "beams.obj").exists()
    assert main(["booklet", str(copy)]) == 1  # nothing stale to make a booklet from


def test_step_texts_fit_their_cells(job, tmp_path, monkeypatch):
    # a twisted beam's note with new disks ran 15-46 pt past its cell into the next
    import fabkit.export.booklet as booklet

    long_note = (
        'Engraved "J123 B190 J124"; twisted: the thick edge faces out at J123. '
        "New disk D186 at J186, D187 at J187."
    )
    monkeypatch.setattr(booklet, "_step_note", lambda job, step, named=None: long_note)
    drawn = []
    real = booklet.Canvas.drawString

    def record(self, x, y, text, *args, **kwargs):
        drawn.append((x, y, text, self._fontname, self._fontsize, self.getPageNumber()))
        return real(self, x, y, text, *args, **kwargs)

    monkeypatch.setattr(booklet.Canvas, "drawString", record)
    copy = tmp_path / "notes"
    shutil.copytree(job, copy)
    assert main(["booklet", str(copy)]) == 0
    notes = [d for d in drawn if d[2] and d[2].split()[0] in long_note.split()]
    caps = [d for d in drawn if STEP_LINE.fullmatch(d[2] or "")]
    assert caps
    assert notes
    # the cells' left edges are where the captions start; a cell is as wide as the
    # step between them, and its text keeps 8 pt from each side
    lefts = sorted({round(x, 3) for x, *_ in caps})
    assert len(lefts) == booklet.GRID[0]
    cell = lefts[1] - lefts[0]
    measure = booklet.Canvas(str(tmp_path / "measure.pdf"))
    for x, _, text, font, size, _ in notes + caps:
        width = measure.stringWidth(text, font, size)
        assert x + width <= x + cell - 16 + 0.01, (text, width - (cell - 16))
    # under each caption, the note's lines hold every word of it, in order
    for x, y, *_, page in caps:
        under = [d[2] for d in notes if (d[0], d[5]) == (x, page) and y - 20 < d[1] < y]
        assert len(under) == 2
        assert " ".join(under).split() == long_note.split()


def test_later_beams_are_outlines_under_the_placed_ones(job, monkeypatch):
    # filled, the later beams nearer the eye hid what was built behind them: on
    # fandisk at 150 cells 94 % of the placed beams in steps 2-10
    import io

    from reportlab.pdfgen.canvas import Canvas

    from fabkit.export import booklet
    from fabkit.export.design import read_design, read_parts

    parts = read_parts(job / "parts.json")
    structure = booklet._Structure(
        booklet.load_job(parts, read_design(job / "design.json"))
    )
    drawn = []
    canvas = Canvas(io.BytesIO())
    monkeypatch.setattr(canvas, "addLiteral", drawn.append)
    placed = 5
    structure.draw(canvas, (0, 0, 300, 300), placed)
    ops = drawn[0].splitlines()
    fills = [k for k, op in enumerate(ops) if op.endswith(" h B")]
    strokes = [k for k, op in enumerate(ops) if op.endswith(" h S")]
    # the placed beams and the new one are filled, and the disks put on so far
    disks = [d for d, step in structure.disks.items() if step <= placed]
    assert disks  # the first steps reach joints with disks
    assert len(fills) == placed + len(disks)
    assert len(strokes) == len(structure.ids) - placed  # the later beams are not
    assert max(strokes) < min(fills)  # and lie under every one of them


def test_a_stage_run_again_keeps_what_fabkit_did_not_make(job, tmp_path, capsys):
    # the parts stage replaced the whole sheets/ folder: fabkit send's job logs
    # (sheet-NN.log.jsonl) and an operator's notes went with it
    copy = tmp_path / "keep"
    shutil.copytree(job, copy)
    log = copy / "sheets" / "sheet-01.log.jsonl"
    log.write_text('{"event": "start"}\n')
    notes = copy / "sheets" / "notes.txt"
    notes.write_text("sheet 1 cut on Monday\n")
    assert main(["parts", str(copy), "--no-picture"]) == 0
    assert log.read_text() == '{"event": "start"}\n'
    assert notes.is_file()
    assert sorted((copy / "sheets").glob("sheet-*.dxf"))  # the new sheets are there
    assert main(["beams", str(copy), "--no-picture"]) == 0
    assert log.is_file()
    assert notes.is_file()
    assert not list((copy / "sheets").glob("sheet-*.dxf"))
    # a folder where a file of the job goes is refused, not deleted with its contents
    capsys.readouterr()
    assert main(["parts", str(copy), "--no-picture"]) == 0
    (copy / "assembly.pdf").mkdir()
    (copy / "assembly.pdf" / "mine.txt").write_text("x")
    assert main(["booklet", str(copy)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "fabkit deletes no folder" in err[0]
    assert (copy / "assembly.pdf" / "mine.txt").is_file()


def test_a_step_whose_beam_passes_through_an_earlier_one_says_so(job, tmp_path):
    # report.md named the pairs; at the step itself the booklet said nothing, and
    # the worker found out with the beam in hand
    copy = tmp_path / "clash"
    shutil.copytree(job, copy)
    doc = json.loads((copy / "parts.json").read_text())
    first, later = doc["steps"][1]["beam"], doc["steps"][4]["beam"]
    clash = {"beams": [later, first], "distance_mm": 0.0, "at_mm": [0.0, 0.0, 0.0]}
    doc["clashes"] = [clash]
    (copy / "parts.json").write_text(json.dumps(doc))
    assert main(["booklet", str(copy)]) == 0
    reader = pypdf.PdfReader(copy / "assembly.pdf")
    text = " ".join(" ".join(p.extract_text().split()) for p in reader.pages)
    assert f"It passes through or comes within a sheet thickness of {first} as" in text
    assert text.count("It passes through") == 1  # at the later beam's step only
    at = text.index(f"Step 5 of {len(doc['steps'])}")
    assert (
        at
        < text.index("It passes through")
        < text.index(f"Step 6 of {len(doc['steps'])}")
    )


def test_a_step_that_starts_a_joint_without_a_disk_says_so(job, tmp_path):
    # a joint with no room for its disk (parts.json: disks_left_out) has none
    copy = tmp_path / "bare"
    shutil.copytree(job, copy)
    doc = json.loads((copy / "parts.json").read_text())
    step = next(s for s in doc["steps"][1:] if s["to"] != doc["steps"][0]["from"])
    joint = next(j for j in doc["joints"] if j["id"] == step["to"])
    disk, joint["disk"] = joint["disk"], None
    doc["parts"] = [p for p in doc["parts"] if p["id"] != disk]
    for sheet in doc["sheets"]:
        sheet["parts"] = [p for p in sheet["parts"] if p != disk]
    doc["disks_left_out"] = [{"disk": disk, "joint": joint["id"], "in_the_way": []}]
    (copy / "parts.json").write_text(json.dumps(doc))
    assert main(["booklet", str(copy)]) == 0
    reader = pypdf.PdfReader(copy / "assembly.pdf")
    text = " ".join(" ".join(p.extract_text().split()) for p in reader.pages)
    beams_at = {}
    for b in doc["beams"]:
        for j in b["joints"]:
            beams_at.setdefault(j, []).append(b["id"])
    jid = joint["id"]
    # said at each of its beams' steps: the last ties them all, the others wait
    assert text.count(f"{jid}: no disk (no room for one);") == len(beams_at[jid])
    assert text.count("no disk (no room") == len(beams_at[jid])  # the others have one
    assert text.count("one cable tie through the tie holes of") == 1
    # and where none had room: every joint is tied once, when its last beam comes
    for j in doc["joints"]:
        j["disk"] = None
    doc["parts"] = [p for p in doc["parts"] if p["kind"] != "disk"]
    for sheet in doc["sheets"]:
        sheet["parts"] = [p for p in sheet["parts"] if p[0] != "D"]
    doc["summary"]["disks_left_out"] = len(doc["joints"])
    (copy / "parts.json").write_text(json.dumps(doc))
    assert main(["booklet", str(copy)]) == 0
    reader = pypdf.PdfReader(copy / "assembly.pdf")
    text = " ".join(" ".join(p.extract_text().split()) for p in reader.pages)
    assert text.count("one cable tie through the tie holes of") == len(doc["joints"])
    waits = sum(len(b) - 1 for b in beams_at.values())
    assert text.count("its beams are tied together at step") == waits
    cover = reader.pages[0].extract_text()
    assert re.search(rf"Cable ties\s*{len(doc['joints'])}\b", cover)


def test_each_new_disk_is_said_where_it_goes(doc, pages):
    # a disk goes on the inner or the outer ends, some of them off the ends
    text = " ".join(" ".join(p.split()) for p in pages)
    parts = {p["id"]: p for p in doc["parts"]}
    beams_at = {}
    for b in doc["beams"]:
        for jid in b["joints"]:
            beams_at.setdefault(jid, []).append(b["id"])
    for j in (j for j in doc["joints"] if j["disk"]):
        side = {"inside": "inner", "outside": "outer"}[j["disk_side"]]
        off = j["disk_off_ends_mm"]
        where = (
            f"on the {side} ends"
            if off < 1
            else f"{int(off + 0.5)} mm off the {side} ends"
        )
        assert re.search(rf'"{j["id"]}" \({j["disk"]}\),? {where}', text), j["id"]
        # the engraved face is the disk's +z: away from its beams where they lie on
        # its -z side (their tie holes at this joint, put back in the model)
        disk = parts[j["disk"]]
        to_3d = np.asarray(disk["to_3d"])
        centre = np.asarray(j["centre_mm"])
        lean = [
            to_3d[:3, 2] @ (_hole_near(parts[b], centre) - to_3d[:3, 3])
            for b in beams_at[j["id"]]
        ]
        assert all(v < 0 for v in lean) or all(v > 0 for v in lean), j["id"]
        face = "away from" if lean[0] < 0 else "towards"
        # said after its own place, or once after all the step's new disks
        said = (
            rf'"{j["id"]}" \({j["disk"]}\),? {where}( \(engraving {face} the beams\)'
            rf"|[^.]*; engraving {face} the beams\.)"
        )
        assert re.search(said, text), j["id"]


def _hole_near(part, point):
    """The part's tie hole nearest ``point``, in the model (mm)."""
    holes = [
        (np.asarray(part["to_3d"]) @ [x, y, 0.0, 1.0])[:3]
        for x, y, _ in part["holes_mm"]
    ]
    return min(holes, key=lambda h: np.linalg.norm(h - point))


def test_a_step_through_many_earlier_beams_names_some_and_counts_the_rest(
    job, tmp_path
):
    # a beam through six earlier ones had its note shrunk to 4.5 pt, 1 mm in print
    import io

    from reportlab.pdfgen.canvas import Canvas

    from fabkit.export import booklet
    from fabkit.export.design import read_design, read_parts

    doc = json.loads((job / "parts.json").read_text())
    later = doc["steps"][40]["beam"]
    earlier = [s["beam"] for s in doc["steps"][:40]]
    doc["clashes"] = [
        {"beams": [later, b], "distance_mm": 0.0, "at_mm": [0.0, 0.0, 0.0]}
        for b in earlier
    ]
    path = tmp_path / "parts.json"
    path.write_text(json.dumps(doc))
    made = booklet.load_job(
        read_parts(path), read_design(job / "design.json"), str(path)
    )
    booklet.register_fonts()
    c = Canvas(io.BytesIO())
    width = (booklet.A4[0] - 2 * booklet.MARGIN) / booklet.GRID[0] - 16  # a step cell
    size, lines = booklet._step_note_fitted(c, made, made.steps[40], width)
    assert size >= booklet._NOTE_PT[1]
    assert len(lines) <= 3  # a third line where it names beams
    assert all(c.stringWidth(line, booklet.SANS, size) <= width for line in lines)
    text = " ".join(lines)
    more = re.search(r"and (\d+) more put on before it", text)
    assert more is not None, text
    named = re.findall(r"\bB\d+\b", text.split("sheet thickness of")[1])
    assert named == earlier[: len(named)]  # the first ones put on, in step order
    assert len(named) + int(more[1]) == len(earlier)


def test_joint_tags_cover_neither_their_beam_nor_each_other(job, monkeypatch):
    # pushed a fixed 9 pt from their joints, the tags hid short beams whole (127
    # steps of a 2094-beam job), covered each other and crossed into the next cell
    import io

    from reportlab.pdfgen.canvas import Canvas

    from fabkit.export import booklet
    from fabkit.export.design import read_design, read_parts

    parts = read_parts(job / "parts.json")
    structure = booklet._Structure(
        booklet.load_job(parts, read_design(job / "design.json"))
    )
    canvas = Canvas(io.BytesIO())
    drawn = []
    monkeypatch.setattr(canvas, "addLiteral", lambda ops: None)
    monkeypatch.setattr(
        canvas, "roundRect", lambda x, y, w, h, r, **kw: drawn.append((x, y, w, h))
    )
    box = (0.0, 0.0, 170.0, 120.0)  # a step's cell on A4, about
    cell = shapely.box(0, 0, 170, 120)
    covered = 0
    steps = structure.job.steps
    for step in steps:
        frame = structure.draw(canvas, box, step.number)
        drawn.clear()
        structure.joint_tags(canvas, frame, step, box)
        a, b = (shapely.box(x, y, x + w, y + h) for x, y, w, h in drawn)
        # the view the step is drawn from (a turned one where the fixed one shows
        # the beam edge-on)
        seen = structure.projection(structure.azimuth_for(step.beam))
        beam = shapely.Polygon(frame(seen.flat[step.beam]))
        assert cell.contains(a), step.number
        assert cell.contains(b), step.number
        if a.intersects(b) or a.intersects(beam) or b.intersects(beam):
            covered += 1
    assert covered <= 0.02 * len(steps), covered


def test_the_outline_leads_to_every_part_of_the_booklet(job, doc, pages):
    # a 506-page booklet had no bookmarks: the 300th step was a long scroll away
    reader = pypdf.PdfReader(job / "assembly.pdf")
    top, steps = [], []
    for entry in reader.outline:
        if isinstance(entry, list):  # the children of the entry before
            steps += [(e.title, reader.get_destination_page_number(e)) for e in entry]
        else:
            top.append((entry.title, reader.get_destination_page_number(entry)))
    names = [t for t, _ in top]
    sheets = [f"Sheet {k}" for k in range(1, len(doc["sheets"]) + 1)]
    assert names == ["Cover", "Parts", *sheets, "Steps", "Assembly list"]
    for title, page in top:
        start = {"Cover": "Assembly booklet", "Steps": "Steps 1-"}.get(title, title)
        assert pages[page].startswith(start), (title, pages[page][:40])
    assert steps[0][0].startswith("Steps 1-")
    for title, page in steps:  # each page of steps, by its span
        assert pages[page].startswith(title), (title, pages[page][:40])
    last = int(steps[-1][0].rsplit("-", 1)[1])
    assert last == len(doc["steps"])
