"""Reading a G-code file: one reader for ``fabkit simulate`` and ``fabkit send``.

G-code is ASCII. Files from other tools sometimes carry a UTF-8 byte order mark, or
UTF-8 (or Latin-1) letters in comments (``(Fräser 3 mm)``); both are kept readable:
the mark is dropped and comments never reach the controller (the streamer strips them), while a
non-ASCII character outside a comment is a parse error that names its line. What
cannot be G-code at all (UTF-16, binary data, an empty file) is a
one-line :class:`~fabkit.errors.InvalidInputError` naming the file and, where it
helps, the line.
"""

from __future__ import annotations

import codecs
import re
from pathlib import Path

from fabkit.errors import InvalidInputError

__all__ = ["read_program"]


_COMMENTS = re.compile(r"\([^)\n]*\)?|;[^\n]*")
"""Comments as GRBL reads them: in parentheses (to the line end if unclosed) or after ;."""

_CONTROL = re.compile(rb"[\x00-\x08\x0e-\x1f]")
"""Control characters no text file holds (tab, line ends, form and line feeds may)."""


def read_program(path: Path | str) -> str:
    r"""The text of the G-code file ``path``.

    Raises
    ------
    InvalidInputError
        If the file cannot be read, is empty, is UTF-16 or holds control characters
        (other than a DOS end-of-file mark, 0x1a, at its end).

    Examples
    --------
    >>> import tempfile, os
    >>> with tempfile.NamedTemporaryFile("wb", suffix=".nc", delete=False) as f:
    ...     _ = f.write(codecs.BOM_UTF8 + "G0 X1 (Fräser)\r\n".encode())
    >>> read_program(f.name)
    'G0 X1 (Fräser)\r\n'
    >>> os.unlink(f.name)
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot be read ({exc.strerror})") from None
    if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)) or (
        len(data) > 1 and data.count(0) > len(data) // 4
    ):
        raise InvalidInputError(
            f"{path}: UTF-16 text (or binary data), not G-code: save it as plain "
            "ASCII (or UTF-8) text"
        )
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8) :]
    # a DOS end-of-file mark (Ctrl-Z), which some older CAM tools still write; GRBL
    # drops it like every byte below a space
    data = data.rstrip(b"\x1a")
    found = _CONTROL.search(data)
    if found is not None:
        control = found.start()
        line = data.count(b"\n", 0, control) + 1
        raise InvalidInputError(
            f"{path}: line {line}: byte 0x{data[control]:02x} is a control character: "
            "a binary file, not G-code (which is plain text)"
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        # another 8-bit encoding, usually in a comment; outside one, the parser names
        # the line. Windows-1252 first: read as Latin-1, its "…" (0x85) would be
        # the control character U+0085
        try:
            text = data.decode("cp1252")
        except UnicodeDecodeError:  # one of the five bytes Windows-1252 leaves out
            text = data.decode("latin-1")
    if not text.strip():
        raise InvalidInputError(f"{path}: empty: no G-code lines in it")
    if not _COMMENTS.sub("", text).strip("% \t\r\n"):
        raise InvalidInputError(
            f"{path}: only comments, no G-code lines in it: nothing to run"
        )
    return text
