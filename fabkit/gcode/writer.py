"""Blocks -> canonical G-code text that GRBL 1.1 accepts.

:func:`format_block` writes a :class:`~fabkit.gcode.program.Block` back as one line:
the N word, the G-codes, the M-codes and the value words in the block's order, then a
``(MSG,...)`` comment, separated by single spaces. Numbers are written by
:func:`format_number` as the shortest decimal that reads back as the same float (so
``parse_line(format_block(b))`` gives ``b`` back), which is never longer than what GRBL
reads: its parser keeps 8 digits (see :mod:`fabkit.gcode.parser`), and a value read
from G-code has no more. Other values are rounded to the 8 digits GRBL would keep.
"""

from __future__ import annotations

import math
from decimal import Decimal

from fabkit.errors import GCodeError
from fabkit.gcode import codes
from fabkit.gcode.parser import MAX_LINE_CHARS, MAX_NUMBER_DIGITS
from fabkit.gcode.program import Block, g_name

__all__ = ["format_block", "format_number"]


def _digits(value: float) -> tuple[str, str]:
    """The shortest round-trip digits of ``value``, before and after the point."""
    text = repr(value)
    if "e" in text:
        text = format(Decimal(text), "f")  # '1e-05' -> '0.00001'
    whole, _, frac = text.lstrip("-").partition(".")
    return ("" if whole == "0" else whole), ("" if frac == "0" else frac)


def format_number(value: float) -> str:
    """The shortest text GRBL reads as ``value``: no exponent, no needless zeros.

    Parameters
    ----------
    value : float
        Finite.

    Returns
    -------
    str
        For example ``'-.5'``, ``'12'``, ``'0'`` (also for -0.0), ``'.00001'``. A value
        with more than the 8 digits GRBL keeps is rounded to 8.

    Raises
    ------
    GCodeError
        For infinity or NaN, which G-code cannot express.

    Examples
    --------
    >>> [format_number(v) for v in (0.5, -0.5, 12.0, -0.0, 1e-5, 123.456789)]
    ['.5', '-.5', '12', '0', '.00001', '123.45679']
    """
    if not math.isfinite(value):
        raise GCodeError(f"{value} cannot be written in G-code; give a finite number")
    whole, frac = _digits(value)
    if len(whole) + len(frac) > MAX_NUMBER_DIGITS:
        # more digits than GRBL reads: round to the ones it keeps
        value = round(value, MAX_NUMBER_DIGITS - len(whole))
        whole, frac = _digits(value)
    if value == 0.0:
        return "0"
    sign = "-" if value < 0.0 else ""
    return f"{sign}{whole}.{frac}" if frac else f"{sign}{whole}"


def format_block(block: Block) -> str:
    """Write ``block`` as one canonical line of G-code.

    Parameters
    ----------
    block : Block
        Typically from :func:`fabkit.gcode.parser.parse_line`; for such a block,
        ``parse_line(format_block(block))`` has the same ``g``, ``m``, ``words``,
        ``message`` and ``n``.

    Returns
    -------
    str
        Words separated by single spaces, no line ending; an empty string for a block
        with nothing in it.

    Raises
    ------
    GCodeError
        If the line would be longer than GRBL takes (error 11), or the message holds
        ``)`` or a line break, which a comment cannot.

    Examples
    --------
    >>> from fabkit.gcode.parser import parse_line
    >>> format_block(parse_line("n10 g01 x+001.500 y-.25 f1200. (MSG, go)"))
    'N10 G1 X1.5 Y-.25 F1200 (MSG,go)'
    >>> format_block(parse_line("G38.2 Z-5 F50"))
    'G38.2 Z-5 F50'
    """
    parts = [] if block.n is None else [f"N{block.n}"]
    parts.extend(g_name(code) for code in block.g)
    parts.extend(f"M{code}" for code in block.m)
    parts.extend(f"{letter}{format_number(value)}" for letter, value in block.words)
    length = sum(map(len, parts))
    if length > MAX_LINE_CHARS:
        raise GCodeError(
            f"line {block.line}: the block needs {length} characters, more than "
            f"GRBL's {MAX_LINE_CHARS}; split it (GRBL error {codes.LINE_OVERFLOW})",
            block.line,
            codes.LINE_OVERFLOW,
        )
    if block.message is not None:
        message = block.message
        if ")" in message or "\n" in message or "\r" in message:
            raise GCodeError(
                f"line {block.line}: message {message!r} holds ')' or a line break, "
                "which a G-code comment cannot; remove them",
                block.line,
            )
        parts.append(f"(MSG,{message})")
    return " ".join(parts)
