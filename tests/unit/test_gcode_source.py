"""Reading G-code files written by other tools: encodings, marks, binary data."""

from __future__ import annotations

import codecs

import pytest

from fabkit.errors import InvalidInputError
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import program_lines
from fabkit.gcode.simulate import simulate
from fabkit.gcode.source import read_program

JOB = "G21 G90\nG0 Z5\nG1 Z-1 F300 (Fräser Ø3)\nG1 X20 F800\nG0 Z5\n"


def _file(tmp_path, data: bytes):
    path = tmp_path / "job.nc"
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    "data",
    [
        JOB.encode("utf-8"),
        codecs.BOM_UTF8 + JOB.encode("utf-8"),
        JOB.replace("Ø", "O").encode("latin-1"),
        JOB.replace("\n", "\r\n").encode("utf-8"),
    ],
    ids=["utf-8", "utf-8 with a BOM", "latin-1", "crlf"],
)
def test_text_files_read_the_same_and_simulate_cleanly(tmp_path, data):
    text = read_program(_file(tmp_path, data))
    assert not text.startswith("\ufeff")
    assert text.splitlines()[2].startswith("G1 Z-1 F300 (Fr")
    sim = simulate(text, load_machine("generic-router-800"))
    assert sim.errors == ()
    assert sim.motions == 4


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "empty: no G-code lines"),
        (b"\n  \n\t\n", "empty: no G-code lines"),
        (codecs.BOM_UTF16_LE + JOB.encode("utf-16-le"), "UTF-16 text"),
        (JOB.encode("utf-16-be"), "UTF-16 text"),
        (b"G0 X1\nG0 Y1\n\x89PNG\x1a\x00\x00", "line 3: byte 0x1a is a control char"),
        (b"%\n(header)\n; G0 X1\n(open to the end\n%\n", "only comments"),
    ],
    ids=["empty", "blank", "utf-16 le", "utf-16 be no bom", "binary", "comments only"],
)
def test_what_is_not_gcode_is_one_line_naming_the_file(tmp_path, data, message):
    path = _file(tmp_path, data)
    with pytest.raises(InvalidInputError, match=message) as err:
        read_program(path)
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_a_letter_outside_a_comment_is_an_error_on_its_line(tmp_path):
    text = read_program(_file(tmp_path, "G21\nG0 X1\nG1 Xé F100\n".encode()))
    sim = simulate(text, load_machine("generic-router-800"))
    assert [f.line for f in sim.errors] == [3]


def test_a_missing_file_is_one_line(tmp_path):
    with pytest.raises(InvalidInputError, match="cannot be read"):
        read_program(tmp_path / "nothing.nc")


def test_a_windows_1252_ellipsis_in_a_comment_is_text_not_a_line_end(tmp_path):
    # 0x85 is "…" in Windows-1252, and U+0085 (a line end to str.splitlines) in
    # Latin-1; GRBL ends lines only at \n and \r
    data = (
        b"G21 G90\n(Tasche 3 mm tief\x85 Werkzeug \x96 Fr\xe4ser)\nG0 X1\nG1 X2 F100\n"
    )
    text = read_program(_file(tmp_path, data))
    assert "…" in text
    assert program_lines(text)[2] == "G0 X1"
    sim = simulate(text, load_machine("generic-router-800"))
    assert sim.errors == ()
    assert sim.lines == 4


def test_a_dos_end_of_file_mark_is_dropped_but_not_in_the_middle(tmp_path):
    text = read_program(_file(tmp_path, JOB.encode() + b"\x1a"))
    assert text == JOB
    with pytest.raises(InvalidInputError, match="line 2: byte 0x1a"):
        read_program(_file(tmp_path, b"G0 X1\n\x1aG0 Y1\n"))


def test_a_form_feed_belongs_to_its_line(tmp_path):
    text = read_program(_file(tmp_path, b"G21 G90\nG0 X1\x0c\nG0 X2\rG0 X3\r\n"))
    assert program_lines(text) == ["G21 G90", "G0 X1\x0c", "G0 X2", "G0 X3"]
    sim = simulate(text, load_machine("generic-router-800"))
    assert sim.errors == ()
    assert sim.lines == 4
    assert sim.motions == 3
