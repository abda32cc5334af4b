"""GRBL 1.1's line-level rules: G-code text -> :class:`~fabkit.gcode.program.Block` s.

:func:`parse_line` reads one line the way GRBL's protocol layer and the first pass of
its G-code parser do, and :func:`parse_program` reads a whole file. What is checked
here is what GRBL checks before it looks at its modal state (error numbers in
brackets, see :mod:`fabkit.gcode.codes`):

- ``(...)`` and ``;`` comments are dropped; a ``(MSG, text)`` comment becomes
  ``Block.message``. Spaces, control characters and ``/`` (block delete, which GRBL
  ignores) are dropped, lower-case letters are upper-cased, and at most 79 characters
  may remain (GRBL's 80-byte line buffer holds the terminator too) [11].
- A line starting with ``$`` is a system command (``$H``, ``$X``, ``$J=``...): GRBL
  would run it, fabkit refuses it in a program (no GRBL error code).
- Words are a letter and a number: an optional sign, digits and at most one point
  (``X-.5``, ``X+1.``); no exponent, so ``X1e3`` is ``X1`` followed by the
  unsupported word ``E3`` [20]. A non-letter where a word should start [1], a letter
  without a number [2]. Like GRBL, only the first 8 digits of a number count; later
  ones read as zeros.
- G- and M-codes GRBL 1.1 does not have [20] or whose fraction it does not take [23];
  two commands of one modal group [21]; two commands that both want the axis words
  [24]; a repeated word [25]; negative F, N, P, S or T [4]; T above 255 [38]; N above
  10,000,000 [27]. Letters other than F I J K L N P R S T X Y Z are unsupported [20].

Everything that depends on the modal state (feed rate defined, axis words used, arcs
...) is :mod:`fabkit.gcode.interpreter`'s. G-codes are kept as ten times their number
(G38.2 -> 382, G1 -> 10); the N word is ``Block.n``, not one of ``Block.words``.
"""

from __future__ import annotations

import gc
import math
import re

from fabkit.errors import GCodeError
from fabkit.gcode import codes
from fabkit.gcode.program import Block, g_name

__all__ = [
    "AXIS_COMMAND_CODES",
    "G_GROUPS",
    "MAX_LINE_CHARS",
    "MAX_LINE_NUMBER",
    "MAX_NUMBER_DIGITS",
    "MAX_TOOL_NUMBER",
    "M_GROUPS",
    "iter_blocks",
    "outside_comments",
    "parse_line",
    "parse_program",
    "program_lines",
]

MAX_LINE_CHARS = 79  # grbl/protocol.h: LINE_BUFFER_SIZE 80, one byte is the terminator
MAX_LINE_NUMBER = 10_000_000  # grbl/gcode.c: MAX_LINE_NUMBER
MAX_TOOL_NUMBER = 255  # grbl/gcode.c: MAX_TOOL_NUMBER (8-bit)
MAX_NUMBER_DIGITS = 8  # grbl/nuts_bolts.c: read_float keeps MAX_INT_DIGITS digits

G_GROUPS: dict[int, str] = {
    **dict.fromkeys((40, 100, 280, 281, 300, 301, 530, 920, 921), "non-modal"),
    **dict.fromkeys((0, 10, 20, 30, 382, 383, 384, 385, 800), "motion"),
    **dict.fromkeys((170, 180, 190), "plane selection"),
    **dict.fromkeys((900, 910), "distance mode"),
    911: "arc distance mode",
    **dict.fromkeys((930, 940), "feed rate mode"),
    **dict.fromkeys((200, 210), "units"),
    400: "cutter radius compensation",
    **dict.fromkeys((431, 490), "tool length offset"),
    **dict.fromkeys((540, 550, 560, 570, 580, 590), "coordinate system"),
    610: "path control",
}
"""Every G-code GRBL 1.1 takes (ten times its number) -> its modal group."""

M_GROUPS: dict[int, str] = {
    **dict.fromkeys((0, 1, 2, 30), "program flow"),
    **dict.fromkeys((3, 4, 5), "spindle"),
    **dict.fromkeys((8, 9), "coolant"),
}
"""Every M-code GRBL 1.1 takes (default build, no M7) -> its modal group."""

_MOTION_AXES, _NONMODAL_AXES, _TLO_AXES = 1, 2, 3
AXIS_COMMAND_CODES: dict[int, int] = {
    **dict.fromkeys((0, 10, 20, 30, 382, 383, 384, 385), _MOTION_AXES),
    **dict.fromkeys((100, 280, 300, 920), _NONMODAL_AXES),
    **dict.fromkeys((431, 490), _TLO_AXES),
}
"""G-codes that use the axis words -> 1 (motion), 2 (non-modal) or 3 (tool length)."""

_GROUP_BIT = {name: 1 << k for k, name in enumerate(dict.fromkeys(G_GROUPS.values()))}
_M_GROUP_BIT = {
    name: 1 << (16 + k) for k, name in enumerate(dict.fromkeys(M_GROUPS.values()))
}

_VALUE_LETTERS = frozenset("FIJKLNPRSTXYZ")
_NON_NEGATIVE = "FNPST"

# A word: a letter and GRBL's number (sign, digits, at most one point, a digit somewhere).
# A letter with no number leaves group 2 empty; anything else is group 3.
_TOKEN = re.compile(r"([A-Z])([+-]?(?:\d+\.?\d*|\.\d+))?|(.)", re.DOTALL)
# A "(...)" comment runs to ")" or the end of the line, a ";" comment to the end.
_COMMENT = re.compile(r"\(([^)]*)\)?|;.*", re.DOTALL)
_MSG = re.compile(r"\s*MSG\s*,(.*)", re.DOTALL | re.IGNORECASE)
# What GRBL's protocol layer drops (control characters, space, "/") or upper-cases.
_CLEAN = {**dict.fromkeys(range(33)), ord("/"): None}
_CLEAN.update({c: c - 32 for c in range(ord("a"), ord("z") + 1)})

_UNSUPPORTED_G = {
    5: "G5 (cubic spline) is not in GRBL 1.1; write the curve as G1 or G2/G3 moves",
    7: "G7 (lathe diameter mode) is not in GRBL 1.1; remove it",
    8: "G8 (lathe radius mode) is not in GRBL 1.1; remove it",
    41: "G41 cutter radius compensation is not in GRBL 1.1; offset the tool path in CAM",
    42: "G42 cutter radius compensation is not in GRBL 1.1; offset the tool path in CAM",
    43: "G43 (tool length from a table, H word) is not in GRBL 1.1; use G43.1 Z...",
    64: "G64 (path blending) is not in GRBL 1.1, which always blends; remove it",
    **{
        k: f"G{k} is a canned cycle, which GRBL 1.1 does not have; "
        "write the moves out as G0/G1"
        for k in (73, 76, 81, 82, 83, 84, 85, 86, 87, 88, 89)
    },
}
_UNSUPPORTED_M = {
    6: "M6 (tool change) is not in GRBL 1.1; stop with M0 and change the tool by hand",
    7: "M7 (mist coolant) is a compile-time option that GRBL 1.1 leaves off; use M8",
}


def _read_number(num: str) -> float:
    """GRBL's read_float on a matched number: digits after the 8th read as zeros."""
    whole, _, frac = num.lstrip("+-").partition(".")
    if len(whole) + len(frac) <= MAX_NUMBER_DIGITS:
        return float(num)
    sign = -1.0 if num[0] == "-" else 1.0
    if len(whole) >= MAX_NUMBER_DIGITS:
        kept = int(whole[:MAX_NUMBER_DIGITS]) * 10 ** (len(whole) - MAX_NUMBER_DIGITS)
        return sign * float(kept)
    return sign * float(f"{whole}.{frac[: MAX_NUMBER_DIGITS - len(whole)]}")


def _split_number(num: str) -> tuple[float, int, int]:
    """The value, its integer part and GRBL's "mantissa" (hundredths of the fraction)."""
    value = _read_number(num)
    whole = math.trunc(value)
    return value, whole, math.floor(100.0 * (value - whole) + 0.5)


def _g_info(num: str) -> tuple[int | None, int, int, int, str]:
    """What the number after a G means: (code x10, group bit, axis kind, error, why).

    The order of GRBL's checks matters: for a code that uses the axis words, a second
    axis command is reported (24) before a bad fraction (20/23).
    """
    value, whole, frac = _split_number(num)
    if value < 0 or whole >= 100:
        return (
            None,
            0,
            0,
            codes.UNSUPPORTED_COMMAND,
            f"G{num} is not a G-code (GRBL has G0 to G94); remove it",
        )
    code = whole * 10
    kind = 0
    error, why = 0, ""
    if whole in (28, 30, 92):
        if frac == 0:
            kind = _NONMODAL_AXES
        elif frac == 10:
            code += 1
        else:
            error = codes.UNSUPPORTED_COMMAND
            why = f"G{num} is not in GRBL 1.1 (only G{whole} and G{whole}.1)"
        frac = 0
    elif whole == 38:
        kind = _MOTION_AXES
        if frac in (20, 30, 40, 50):
            code += frac // 10
        else:
            error = codes.UNSUPPORTED_COMMAND
            why = f"G{num} is not in GRBL 1.1 (probing is G38.2 to G38.5)"
        frac = 0
    elif whole in (90, 91) and frac:
        if whole == 91 and frac == 10:
            code = 911
        else:
            error = codes.UNSUPPORTED_COMMAND
            why = f"G{num} is not in GRBL 1.1 (arc offsets are always G91.1)"
        frac = 0
    elif whole in (43, 49):
        kind = _TLO_AXES
        if whole == 43:
            if frac == 10:
                code = 431
            else:
                error = codes.UNSUPPORTED_COMMAND
                why = (
                    _UNSUPPORTED_G[43]
                    if frac == 0
                    else f"G{num} is not in GRBL 1.1; use G43.1 Z..."
                )
        frac = 0  # GRBL ignores a fraction after G49
    elif whole == 61 and frac:
        error = codes.UNSUPPORTED_COMMAND
        why = f"G{num} is not in GRBL 1.1 (only G61)"
        frac = 0
    elif code not in G_GROUPS:
        why = _UNSUPPORTED_G.get(
            whole, f"G{whole} is not a G-code GRBL 1.1 supports; remove it"
        )
        return (None, 0, 0, codes.UNSUPPORTED_COMMAND, why)
    elif not (whole == 10 and frac):  # GRBL skips the axis check for G10.x
        kind = AXIS_COMMAND_CODES.get(code, 0)
    if not error and frac:
        error = codes.COMMAND_VALUE_NOT_INTEGER
        if whole == 59:
            why = f"G{num} is not in GRBL 1.1 (no G59.1 to G59.3); use G54 to G59"
        else:
            why = f"G{num} needs a whole number (GRBL 1.1 has no G{whole}.x)"
    if error:
        return (None, 0, kind, error, why)
    return (code, _GROUP_BIT[G_GROUPS[code]], kind, 0, "")


def _m_info(num: str) -> tuple[int | None, int, int, str]:
    """What the number after an M means: (code, group bit, error, why)."""
    value, whole, frac = _split_number(num)
    if frac:
        why = f"M{num} needs a whole number (GRBL 1.1 has no M{whole}.x)"
        return (None, 0, codes.COMMAND_VALUE_NOT_INTEGER, why)
    if value < 0 or whole not in M_GROUPS:
        why = _UNSUPPORTED_M.get(
            whole,
            f"M{num} is not an M-code GRBL 1.1 supports "
            "(it has M0 M1 M2 M30, M3 M4 M5, M8 M9); remove it",
        )
        return (None, 0, codes.UNSUPPORTED_COMMAND, why)
    return (whole, _M_GROUP_BIT[M_GROUPS[whole]], 0, "")


def _spellings(code: int) -> list[str]:
    whole, tenth = divmod(code, 10)
    if tenth:
        return [f"{whole}.{tenth}", f"{whole:02d}.{tenth}"]
    return [str(whole), f"{whole:02d}", f"{whole}.0", f"{whole:02d}.0", f"{whole}."]


# The usual spellings, looked up directly; others are worked out once and remembered.
_G_INFO = {s: _g_info(s) for code in G_GROUPS for s in _spellings(code)}
_M_INFO = {s: _m_info(s) for code in M_GROUPS for s in _spellings(code * 10)}
_MEMO_LIMIT = 4096


_HINTS = {
    "%": "; '%' marks a program's start and end on other controllers: remove "
    "those lines for GRBL",
    "*": "; '*' starts a line checksum, which GRBL does not take: remove it and "
    "the number after it",
}
"""What to do about a character that other controllers' programs carry."""
_REALTIME = {"!": "feed hold", "~": "cycle start", "?": "status request"}
"""GRBL's printable real-time commands, which a program must not carry."""


_EXPONENT = re.compile(r"[0-9.][eE][-+]?[0-9]")
"""A digit right before an E word: a number written with an exponent."""


_NESTED = re.compile(r"\([^)]*\(")


def _nested(text: str) -> str:
    """A hint for a line with a comment's parentheses gone wrong, else "".

    Parentheses inside a comment, or a ')' that closes a comment opened on a line
    before it (GRBL ends every comment at its line's end).
    """
    if _NESTED.search(text):
        return (
            "; a comment in parentheses ends at the first ')' (GRBL has no nested "
            "comments): remove the inner parentheses"
        )
    close, start = text.find(")"), text.find("(")
    if close >= 0 and (start < 0 or close < start):
        return (
            "; this ')' closes no '(' on its line: GRBL ends a comment at the end of "
            "the line it opens on, so a comment cannot go on over two lines; close "
            "it on its own line and open the next line's with '(' again"
        )
    return ""


def _shown(text: str, limit: int = 40) -> str:
    """``text`` stripped, cut to ``limit`` characters for a message."""
    text = text.strip()
    return text if len(text) <= limit else text[: limit - 3] + "..."


def line_number_text(n: float) -> str:
    """An N word's value for a message: whole digits, or 8 significant ones if huge.

    >>> line_number_text(120), line_number_text(1.1111111e25)
    ('120', '1.1111111e+25')
    """
    return str(int(n)) if abs(n) < 1e12 else f"{n:.8g}"


def _fail(line: int, code: int, what: str) -> GCodeError:
    return GCodeError(f"line {line}: {what} (GRBL error {code})", line, code)


def _clean(text: str) -> tuple[str, str | None]:
    """GRBL's protocol layer: drop comments, spaces and control characters, upper-case."""
    message = None
    if "(" in text or ";" in text:
        kept = []
        start = 0
        for match in _COMMENT.finditer(text):
            kept.append(text[start : match.start()])
            start = match.end()
            inner = match.group(1)
            if inner is not None and message is None:
                msg = _MSG.match(inner)
                if msg is not None:
                    message = msg.group(1).strip()
        kept.append(text[start:])
        text = "".join(kept)
    return text.translate(_CLEAN), message


def outside_comments(text: str) -> str:
    """A line without its ``( )`` and ``;`` comments, as written otherwise.

    Examples
    --------
    >>> outside_comments("/G0 X1 (a / b) ; c/d")
    '/G0 X1  '
    """
    return _COMMENT.sub("", text) if "(" in text or ";" in text else text


def comments(text: str) -> list[str]:
    """What the ``( )`` and ``;`` comments of a line say, stripped, in order.

    A ``(MSG, ...)`` comment says what follows ``MSG,``; empty comments say nothing.

    Examples
    --------
    >>> comments("M0 (MSG, put in T2) ; then resume")
    ['put in T2', 'then resume']
    """
    if "(" not in text and ";" not in text:
        return []
    said = []
    for match in _COMMENT.finditer(text):
        inner = match.group(1) if match.group(1) is not None else match.group(0)[1:]
        if match.group(1) is not None and (msg := _MSG.match(inner)) is not None:
            inner = msg.group(1)
        if inner.strip():
            said.append(inner.strip())
    return said


def _block_factory():
    """A Block maker that sets the slots directly.

    A frozen dataclass's ``__init__`` routes every field through
    ``object.__setattr__``; setting the slots through their descriptors makes the same
    object (equal, same repr) in less time. Falls back to the plain constructor if
    Block's fields change.
    """
    names = ("line", "text", "g", "m", "words", "message", "n")
    if getattr(Block, "__slots__", None) != names:  # pragma: no cover
        return Block
    s_line, s_text, s_g, s_m, s_words, s_message, s_n = (
        Block.__dict__[name].__set__ for name in names
    )
    new = object.__new__

    def make(line, text, g, m, words, message, n):
        o = new(Block)
        s_line(o, line)
        s_text(o, text)
        s_g(o, g)
        s_m(o, m)
        s_words(o, words)
        s_message(o, message)
        s_n(o, n)
        return o

    return make


_new_block = _block_factory()

# The fast path takes valid words in their usual spellings only.
_WORD = re.compile(r"[A-Z][^A-Z]*")
_FAST_G = {
    k: (code, bit, kind, (code,))
    for k, (code, bit, kind, err, _) in _G_INFO.items()
    if not err
}
_FAST_M = {k: (code, bit) for k, (code, bit, err, _) in _M_INFO.items() if not err}
_FAST_KIND = {**dict.fromkeys("IJKLRXYZ", 0), "F": 1, "P": 1, "S": 1, "T": 2, "N": 3}


def _parse(text: str, line: int) -> Block | None:
    """The block of one line, or None for a line with nothing GRBL would execute.

    A fast path takes the common lines: ASCII, no comments, and only valid words in
    their usual spellings, with or without spaces between them. It gives up at the
    first thing it is not sure of, and :func:`_parse_exact` (GRBL's rules one by one,
    with the error messages) does the line instead; both give the same block for
    every line the fast path takes.
    """
    if text.isascii() and "(" not in text and ";" not in text:
        s = text.upper()
        # no "_" or "E": then float() reads exactly GRBL's numbers (see _fast_block)
        if "_" not in s and "E" not in s:
            tokens = s.split()
            if not tokens:
                return None
            if len(text) <= MAX_LINE_CHARS or sum(map(len, tokens)) <= MAX_LINE_CHARS:
                block = _fast_block(tokens, text, line, "N" in s)
                if block is not None:
                    return block
                joined = "".join(tokens)  # words written without spaces: G1X10Y5
                if "A" <= joined[0] <= "Z":
                    block = _fast_block(_WORD.findall(joined), text, line, "N" in s)
                    if block is not None:
                        return block
    return _parse_exact(text, line)


def _fast_block(tokens: list[str], text: str, line: int, has_n: bool) -> Block | None:
    """The block of ``tokens`` (each a letter and a number), or None if not sure.

    The caller made sure that the numbers hold no exponent ("E") and no "_", and
    a number with "N" is refused here (float() reads "INF" and "NAN"; ``has_n``
    says whether the line has any); what float() then reads is GRBL's format: an
    optional sign, digits and at most one point.
    """
    g: tuple[int, ...] = ()
    m: tuple[int, ...] = ()
    words: dict[str, float] = {}
    n = None
    groups = axes = 0
    for token in tokens:
        letter = token[0]
        num = token[1:]
        if letter == "G":
            info = _FAST_G.get(num)
            if info is None or groups & info[1] or (axes and info[2]):
                return None
            groups |= info[1]
            axes |= info[2]
            g = (*g, info[0]) if g else info[3]  # one shared tuple per lone code
        elif letter == "M":
            info = _FAST_M.get(num)
            if info is None or groups & info[1]:
                return None
            groups |= info[1]
            m += (info[0],)
        else:
            kind = _FAST_KIND.get(letter)
            if kind is None or letter in words or (has_n and "N" in num):
                return None
            try:
                value = float(num)
            except ValueError:
                return None
            if len(num) > MAX_NUMBER_DIGITS:
                value = _read_number(num)
            if kind:
                if value < 0.0 or (kind == 2 and value > MAX_TOOL_NUMBER):
                    return None
                if kind == 3:
                    if n is not None or value > MAX_LINE_NUMBER:
                        return None
                    n = int(value)
                    continue
            words[letter] = value
    return _new_block(line, text, g, m, tuple(words.items()), None, n)


def _parse_exact(text: str, line: int) -> Block | None:
    """GRBL's line rules one by one: the reference the fast path must agree with."""
    code, message = _clean(text)
    return _parse_words(code, text, line, message)


def _parse_words(s: str, text: str, line: int, message: str | None) -> Block | None:
    """GRBL's parser, pass 1, on the cleaned line ``s``: word by word, left to right."""
    if not s:
        return (
            None
            if message is None
            else _new_block(line, text, (), (), (), message, None)
        )
    if len(s) > MAX_LINE_CHARS:
        raise _fail(
            line,
            codes.LINE_OVERFLOW,
            f"the line has {len(s)} characters without spaces and comments, more than "
            f"GRBL's {MAX_LINE_CHARS}; split it into shorter lines",
        )
    if s[0] == "$":
        # GRBL itself would run it ($H homes, $X unlocks, $J= jogs); fabkit keeps
        # them out of programs, where they would run blind in the middle of a job
        raise GCodeError(
            f"line {line}: {_shown(text)!r} is a GRBL system command: fabkit does not run "
            "system commands from a program; give it at the controller before the "
            "job and remove the line",
            line,
            None,
        )
    if not s.isascii():
        # GRBL takes every byte above 127 as a real-time command as it arrives
        # (0x84 opens the safety door, 0x85 cancels a jog, 0x90-0x9f change the
        # overrides): the line it would run is not this one, and the byte acts
        bad = next(c for c in s if not c.isascii())
        raise GCodeError(
            f"line {line}: {bad!r} is not an ASCII character: GRBL takes such bytes "
            "as real-time commands (a safety door, an override) and drops them from "
            "the line; remove it, or put it in a comment",
            line,
            None,
        )
    g: tuple[int, ...] = ()
    m: tuple[int, ...] = ()
    words: dict[str, float] = {}
    n = None
    groups = 0
    axis_command = ""
    for letter, num, bad in _TOKEN.findall(s):
        if bad and bad[0] in _REALTIME:
            # GRBL takes these out of the stream as they arrive, lines ahead of the
            # tool, and runs the rest of the line: no error, but a hold or a cycle
            # start the program's author never meant at that point
            raise GCodeError(
                f"line {line}: {bad[0]!r} is GRBL's real-time {_REALTIME[bad[0]]}: "
                "it acts the moment it arrives, while the machine is still lines "
                "behind, and is taken out of the line; remove it (or put it in a "
                "comment)",
                line,
                None,
            )
        if bad:
            raise _fail(
                line,
                codes.EXPECTED_COMMAND_LETTER,
                f"{bad!r} where a word letter should be; words are a letter and "
                "a number, e.g. X10" + _HINTS.get(bad[0], "") + _nested(text),
            )
        if not num:
            raise _fail(
                line,
                codes.BAD_NUMBER_FORMAT,
                f"{letter} has no number after it (GRBL reads digits with an optional "
                "sign and one point, e.g. X-1.5; no exponent)" + _nested(text),
            )
        if letter == "G":
            info = _G_INFO.get(num)
            if info is None:
                info = _g_info(num)
                if len(_G_INFO) < _MEMO_LIMIT:
                    _G_INFO[num] = info
            code, bit, kind, error, why = info
            if kind:
                if axis_command:
                    raise _fail(
                        line,
                        codes.AXIS_COMMAND_CONFLICT,
                        f"{axis_command} and G{num} both use the axis words; "
                        "put them on separate lines",
                    )
                axis_command = f"G{num}"
            if error:
                raise _fail(line, error, why)
            if groups & bit:
                raise _fail(line, codes.MODAL_GROUP_VIOLATION, _clash(g, code))
            groups |= bit
            g += (code,)
        elif letter == "M":
            info = _M_INFO.get(num)
            if info is None:
                info = _m_info(num)
                if len(_M_INFO) < _MEMO_LIMIT:
                    _M_INFO[num] = info
            code, bit, error, why = info
            if error:
                raise _fail(line, error, why)
            if groups & bit:
                raise _fail(line, codes.MODAL_GROUP_VIOLATION, _clash_m(m, code))
            groups |= bit
            m += (code,)
        else:
            if letter not in _VALUE_LETTERS:
                if letter == "E" and _EXPONENT.search(text):
                    raise _fail(
                        line,
                        codes.UNSUPPORTED_COMMAND,
                        f"E{num}: a number with an exponent (such as 1e{num}); GRBL "
                        "reads no exponents and would take E for a word of its own: "
                        "write the number out",
                    )
                raise _fail(
                    line,
                    codes.UNSUPPORTED_COMMAND,
                    f"{letter}{num}: GRBL 1.1 has no {letter} word (its words are "
                    "G M F I J K L N P R S T X Y Z); remove it",
                )
            value = float(num) if len(num) <= MAX_NUMBER_DIGITS else _read_number(num)
            if letter == "T" and value > MAX_TOOL_NUMBER:
                raise _fail(
                    line,
                    codes.MAX_VALUE_EXCEEDED,
                    f"T{num} is above GRBL's largest tool number {MAX_TOOL_NUMBER}; "
                    "use T0 to T255",
                )
            if letter in words or (letter == "N" and n is not None):
                raise _fail(
                    line,
                    codes.WORD_REPEATED,
                    f"{letter} appears twice; give each word at most once per line",
                )
            if value < 0 and letter in _NON_NEGATIVE:
                raise _fail(
                    line,
                    codes.NEGATIVE_VALUE,
                    f"{letter}{num} is negative; {letter} must be zero or more",
                )
            if letter == "N":
                n = int(value)
            else:
                words[letter] = value
    if n is not None and n > MAX_LINE_NUMBER:
        raise _fail(
            line,
            codes.INVALID_LINE_NUMBER,
            f"N{line_number_text(n)} is above GRBL's largest line number "
            f"{MAX_LINE_NUMBER:,}; "
            "renumber the lines or drop the N words",
        )
    return _new_block(line, text, g, m, tuple(words.items()), message, n)


def _clash(g: tuple[int, ...], code: int) -> str:
    group = G_GROUPS[code]
    other = next(c for c in g if G_GROUPS[c] == group)
    return (
        f"{g_name(other)} and {g_name(code)} are both in the {group} group; "
        "give one of them per line"
    )


def _clash_m(m: tuple[int, ...], code: int) -> str:
    group = M_GROUPS[code]
    other = next(c for c in m if M_GROUPS[c] == group)
    return (
        f"M{other} and M{code} are both in the {group} group; give one of them per line"
    )


def parse_line(text: str, line: int = 0) -> Block:
    """Parse one line of G-code with GRBL 1.1's line-level rules.

    Parameters
    ----------
    text : str
        The line, without its line ending (line breaks inside count as spaces).
    line : int, optional
        Its 1-based line number in the file, used in ``Block.line`` and in errors.

    Returns
    -------
    Block
        For an empty or comment-only line, a block with no codes and no words (but
        ``message`` set for a ``(MSG, ...)`` comment).

    Raises
    ------
    GCodeError
        With GRBL's error number as ``code`` (see the module docstring).

    Examples
    --------
    >>> b = parse_line("g1 x-.5 Y+1. F300 (MSG, cut)", 7)
    >>> b.g, b.words, b.message, b.line
    ((10,), (('X', -0.5), ('Y', 1.0), ('F', 300.0)), 'cut', 7)
    >>> parse_line("G38.2 Z-5 F50").g
    (382,)
    >>> parse_line("G1 X1e3")
    Traceback (most recent call last):
    ...
    fabkit.errors.GCodeError: line 0: E3: a number with an exponent ... (GRBL error 20)
    """
    block = _parse(text, line)
    return Block(line, text) if block is None else block


def program_lines(text: str) -> list[str]:
    r"""The lines of a program as GRBL sees them: a line ends at ``\n``, ``\r\n`` or ``\r``.

    Only these end a line: a form feed, vertical tab or U+0085 (what byte 0x85 of a
    Windows-1252 comment becomes when read as Latin-1) is part of its line, as on the
    controller, whereas ``str.splitlines`` would end a line there and shift the
    numbers of all that follow. The dry run, the streamer, check mode and resume
    number lines by this one function.

    Examples
    --------
    >>> program_lines("G0 X1\r\nG1 X2 F100\x0c\rM5")
    ['G0 X1', 'G1 X2 F100\x0c', 'M5']
    """
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    lines = text.split("\n")
    if len(lines) > 1 and not lines[-1]:
        lines.pop()  # the end of the last line, not a line of its own
    return lines


def parse_program(
    text: str, *, strict: bool = True
) -> tuple[list[Block], list[GCodeError]]:
    r"""Parse a whole program, one block per line that holds something.

    Empty and comment-only lines give no block; every block keeps the line number it
    has in ``text`` (lines end at ``\n``, ``\r\n`` or ``\r``, as GRBL ends a line
    at either byte).

    Parameters
    ----------
    text : str
        The program.
    strict : bool, optional
        Raise the first error (default); otherwise skip the bad lines and return
        every error.

    Returns
    -------
    blocks : list of Block
        In file order.
    errors : list of GCodeError
        Empty when ``strict``.

    Raises
    ------
    GCodeError
        When ``strict``, for the first line GRBL would reject.

    Examples
    --------
    >>> blocks, errors = parse_program("G21\n\n; setup\nG0 X1 X2\nG1 X3", strict=False)
    >>> [b.line for b in blocks], [(e.line_number, e.code) for e in errors]
    ([1, 5], [(4, 25)])
    """
    errors: list[GCodeError] = []
    # The blocks hold no reference cycles, so the cyclic garbage collector has nothing
    # to find in them; left on, it re-scans them over and over as they accumulate,
    # which costs about a third of the time on a long program.
    collecting = gc.isenabled()
    gc.disable()
    try:
        blocks = list(iter_blocks(text, None if strict else errors))
    finally:
        if collecting:
            gc.enable()
    return blocks, errors


def iter_blocks(text: str, errors: list[GCodeError] | None = None):
    r"""The blocks of ``text`` one at a time, as :func:`parse_program` lists them.

    A consumer that needs each block only once (the dry run hands them straight to
    the interpreter) then never holds all of them: on a long program the blocks are
    most of the memory. ``errors``: a list to append each line GRBL rejects to (the
    line is skipped); None raises the first. The generator's return value (its
    ``StopIteration.value``) is the number of lines in ``text``.

    Examples
    --------
    >>> errors = []
    >>> [b.line for b in iter_blocks("G21\n\nG0 X1 X2\nG1 X3", errors)], len(errors)
    ([1, 4], 1)
    """
    lines = program_lines(text)
    parse = _parse
    for number, raw in enumerate(lines, 1):
        try:
            block = parse(raw, number)
        except GCodeError as err:
            if errors is None:
                raise
            errors.append(err)
            continue
        if block is not None:
            yield block
    return len(lines)
