"""Job files are written whole or not at all, and a refused write names its file."""

from __future__ import annotations

import errno
import os

import pytest

from fabkit.cli import _os_error
from fabkit.files import write_atomic, write_atomically


def test_a_new_file_gets_the_usual_mode_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "parts.json"
    write_atomic(path, b"{}\n")
    umask = os.umask(0)
    os.umask(umask)
    assert path.read_bytes() == b"{}\n"
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["parts.json"]


def test_a_full_disk_names_the_file_and_keeps_the_old_one(tmp_path):
    # written through a file object, the OSError named no file: a full disk said
    # only "fabkit: error: No space left on device"
    path = tmp_path / "assembly.pdf"
    path.write_bytes(b"old")

    def full(temporary):
        temporary.write_bytes(b"%PDF-1.4 half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OSError, match="No space left") as caught:
        write_atomically(path, full)
    assert caught.value.filename == str(path)
    assert caught.value.errno == errno.ENOSPC
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["assembly.pdf"]
    line = _os_error(caught.value)
    assert line.startswith(f"{path}: No space left on device")
    assert "free some disk space" in line


def test_an_error_that_names_its_file_is_left_as_it_is(tmp_path):
    def refused(temporary):
        raise PermissionError(errno.EACCES, "Permission denied", "/elsewhere/x")

    with pytest.raises(PermissionError) as caught:
        write_atomically(tmp_path / "x", refused)
    assert caught.value.filename == "/elsewhere/x"
