"""GRBL 1.1's serial protocol: the lines a controller sends, and the bytes a sender sends.

:func:`parse_response` turns one line from the controller into a typed, frozen message
(:data:`Response`); the ``format_*`` functions write the same messages back in GRBL's
form, for the virtual controller and for round-trip tests. :func:`clean_block` makes a
program line ready to send, and the real-time command bytes are constants here. The
streamer and the virtual controller of :mod:`fabkit.control` consume this module.

GRBL reports positions in mm, or in inches when ``$13=1``; feed in mm/min (inch/min)
and spindle speed in rpm. The records below keep the numbers as GRBL sent them.
Error and alarm descriptions come from :mod:`fabkit.gcode.codes`.

Examples
--------
>>> status = parse_response("<Hold:0|MPos:1.000,2.000,-3.000|FS:0,0>")
>>> status.state is MachineState.HOLD, status.sub_state, status.mpos
(True, 0, (1.0, 2.0, -3.0))
>>> parse_response("error:22").code
22
>>> format_status(status)
'<Hold:0|MPos:1.000,2.000,-3.000|FS:0,0>'
>>> clean_block("g1 x10.5 (to the edge) f600 ; cut")
'G1X10.5F600'
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass, field
from typing import TypeAlias

from fabkit.errors import MachineError
from fabkit.gcode.codes import describe_alarm, describe_error

__all__ = [
    "COOLANT_FLOOD_TOGGLE",
    "COOLANT_MIST_TOGGLE",
    "FEED_OVERRIDE_MINUS_1",
    "FEED_OVERRIDE_MINUS_10",
    "FEED_OVERRIDE_PLUS_1",
    "FEED_OVERRIDE_PLUS_10",
    "FEED_OVERRIDE_RESET",
    "HOLD",
    "JOG_CANCEL",
    "MAX_BLOCK_CHARS",
    "OFFSET_NAMES",
    "OVERRIDE_COMMANDS",
    "OVERRIDE_RANGE_PERCENT",
    "RAPID_OVERRIDE_25",
    "RAPID_OVERRIDE_50",
    "RAPID_OVERRIDE_RESET",
    "REALTIME_COMMANDS",
    "RESET",
    "RESUME",
    "RX_BUFFER_BYTES",
    "SAFETY_DOOR",
    "SPINDLE_OVERRIDE_MINUS_1",
    "SPINDLE_OVERRIDE_MINUS_10",
    "SPINDLE_OVERRIDE_PLUS_1",
    "SPINDLE_OVERRIDE_PLUS_10",
    "SPINDLE_OVERRIDE_RESET",
    "SPINDLE_STOP_TOGGLE",
    "STATUS",
    "Alarm",
    "Banner",
    "Error",
    "Feedback",
    "MachineState",
    "Message",
    "Offsets",
    "Ok",
    "Options",
    "ParserState",
    "Response",
    "Setting",
    "Status",
    "Unknown",
    "Version",
    "clean_block",
    "format_alarm",
    "format_banner",
    "format_error",
    "format_message",
    "format_offsets",
    "format_ok",
    "format_options",
    "format_parser_state",
    "format_response",
    "format_setting",
    "format_status",
    "format_version",
    "is_realtime",
    "parse_response",
    "tool_length_offset",
]

# --- Buffers -------------------------------------------------------------------------

RX_BUFFER_BYTES = (
    128  # grbl/serial.h RX_BUFFER_SIZE; a sender keeps at most 127 in flight
)
MAX_BLOCK_CHARS = (
    79  # grbl/protocol.h LINE_BUFFER_SIZE 80, less one; longer is error:11
)

# --- Real-time commands (grbl/config.h); GRBL acts on them at once, outside the lines ---

STATUS = b"?"  # ask for one status report
HOLD = b"!"  # feed hold
RESUME = b"~"  # cycle start / resume
RESET = b"\x18"  # soft reset (Ctrl-X)
SAFETY_DOOR = b"\x84"
JOG_CANCEL = b"\x85"
FEED_OVERRIDE_RESET = b"\x90"  # feed back to 100 %
FEED_OVERRIDE_PLUS_10 = b"\x91"
FEED_OVERRIDE_MINUS_10 = b"\x92"
FEED_OVERRIDE_PLUS_1 = b"\x93"
FEED_OVERRIDE_MINUS_1 = b"\x94"
RAPID_OVERRIDE_RESET = b"\x95"  # rapids at 100 %
RAPID_OVERRIDE_50 = b"\x96"
RAPID_OVERRIDE_25 = b"\x97"
# 0x98 is reserved (no "extra low" rapid override in GRBL 1.1).
SPINDLE_OVERRIDE_RESET = b"\x99"  # spindle back to 100 %
SPINDLE_OVERRIDE_PLUS_10 = b"\x9a"
SPINDLE_OVERRIDE_MINUS_10 = b"\x9b"
SPINDLE_OVERRIDE_PLUS_1 = b"\x9c"
SPINDLE_OVERRIDE_MINUS_1 = b"\x9d"
SPINDLE_STOP_TOGGLE = b"\x9e"  # only while in Hold
# 0x9F is not assigned in GRBL 1.1.
COOLANT_FLOOD_TOGGLE = b"\xa0"
COOLANT_MIST_TOGGLE = b"\xa1"

REALTIME_COMMANDS: frozenset[bytes] = frozenset(
    {
        STATUS,
        HOLD,
        RESUME,
        RESET,
        SAFETY_DOOR,
        JOG_CANCEL,
        FEED_OVERRIDE_RESET,
        FEED_OVERRIDE_PLUS_10,
        FEED_OVERRIDE_MINUS_10,
        FEED_OVERRIDE_PLUS_1,
        FEED_OVERRIDE_MINUS_1,
        RAPID_OVERRIDE_RESET,
        RAPID_OVERRIDE_50,
        RAPID_OVERRIDE_25,
        SPINDLE_OVERRIDE_RESET,
        SPINDLE_OVERRIDE_PLUS_10,
        SPINDLE_OVERRIDE_MINUS_10,
        SPINDLE_OVERRIDE_PLUS_1,
        SPINDLE_OVERRIDE_MINUS_1,
        SPINDLE_STOP_TOGGLE,
        COOLANT_FLOOD_TOGGLE,
        COOLANT_MIST_TOGGLE,
    }
)
"""Every real-time command byte GRBL 1.1 acts on, each as a one-byte ``bytes``."""

OVERRIDE_COMMANDS: dict[bytes, str] = {
    FEED_OVERRIDE_RESET: "feed 100 %",
    FEED_OVERRIDE_PLUS_10: "feed +10 %",
    FEED_OVERRIDE_MINUS_10: "feed -10 %",
    FEED_OVERRIDE_PLUS_1: "feed +1 %",
    FEED_OVERRIDE_MINUS_1: "feed -1 %",
    RAPID_OVERRIDE_RESET: "rapids 100 %",
    RAPID_OVERRIDE_50: "rapids 50 %",
    RAPID_OVERRIDE_25: "rapids 25 %",
    SPINDLE_OVERRIDE_RESET: "spindle 100 %",
    SPINDLE_OVERRIDE_PLUS_10: "spindle +10 %",
    SPINDLE_OVERRIDE_MINUS_10: "spindle -10 %",
    SPINDLE_OVERRIDE_PLUS_1: "spindle +1 %",
    SPINDLE_OVERRIDE_MINUS_1: "spindle -1 %",
}
"""The override commands, each with what it does. GRBL 1.1 keeps the feed and spindle
overrides within 10-200 % (the spindle one scales a laser's power too), sets rapids to
100, 50 or 25 %, and puts all three back to 100 % on a reset."""

OVERRIDE_RANGE_PERCENT = (10, 200)
"""The feed and spindle overrides GRBL 1.1 allows (config.h MIN/MAX_..._OVERRIDE)."""

_PRINTABLE_REALTIME = frozenset(b"?!~\x18")


def is_realtime(byte: int) -> bool:
    """Whether GRBL takes ``byte`` out of the stream as a real-time command.

    GRBL picks ``?``, ``!``, ``~``, Ctrl-X and every byte above 0x7F out of the
    incoming data before it reaches the line buffer (unassigned high bytes are
    dropped), so such bytes never count towards a line.

    Parameters
    ----------
    byte : int
        One received byte, 0..255.

    Returns
    -------
    bool
        True for a real-time byte.

    Examples
    --------
    >>> is_realtime(ord("?")), is_realtime(0x98), is_realtime(ord("G"))
    (True, True, False)
    """
    return byte in _PRINTABLE_REALTIME or byte > 0x7F


# --- Messages --------------------------------------------------------------------------


class MachineState(enum.Enum):
    """The machine state GRBL names first in a status report; the value is its spelling."""

    IDLE = "Idle"
    RUN = "Run"
    HOLD = "Hold"  # sub-state 0: hold complete, 1: decelerating to a stop
    JOG = "Jog"
    ALARM = "Alarm"
    DOOR = "Door"  # 0 closed, ready; 1 stopped, ajar; 2 opened, stopping; 3 restoring
    CHECK = "Check"  # $C: G-code check mode
    HOME = "Home"
    SLEEP = "Sleep"


_STATES = {state.value: state for state in MachineState}


@dataclass(frozen=True, slots=True)
class Ok:
    """``ok``: the controller accepted one line."""


@dataclass(frozen=True, slots=True)
class Error:
    """``error:N``: the controller refused one line; ``meaning`` defaults to fabkit's text."""

    code: int
    meaning: str = ""

    def __post_init__(self) -> None:
        if not self.meaning:
            object.__setattr__(self, "meaning", describe_error(self.code))

    def to_exception(self) -> MachineError:
        """A :class:`~fabkit.errors.MachineError` that says what the controller refused.

        Returns
        -------
        MachineError
            For the caller to raise.
        """
        return MachineError(f"GRBL error:{self.code}: {self.meaning}")


@dataclass(frozen=True, slots=True)
class Alarm:
    """``ALARM:N``: the controller stopped and locked; ``meaning`` defaults to fabkit's text."""

    code: int
    meaning: str = ""

    def __post_init__(self) -> None:
        if not self.meaning:
            object.__setattr__(self, "meaning", describe_alarm(self.code))

    def to_exception(self) -> MachineError:
        """A :class:`~fabkit.errors.MachineError` that says why the controller stopped.

        Returns
        -------
        MachineError
            For the caller to raise.
        """
        return MachineError(f"GRBL ALARM:{self.code}: {self.meaning}")


@dataclass(frozen=True, slots=True, kw_only=True)
class Status:
    """A ``<...>`` status report; each field is None when the report did not carry it.

    GRBL sends ``MPos`` or ``WPos`` as ``$10`` asks, ``WCO`` only every few reports (and
    whenever it changes), ``Ov`` in the other reports, ``Pn`` and ``A`` only when
    something is active. Nothing is derived: a field not in the line stays None.

    Attributes
    ----------
    state : MachineState
        The machine state.
    sub_state : int or None
        ``Hold:0`` hold complete, ``Hold:1`` decelerating; ``Door:0`` .. ``Door:3``.
    mpos, wpos, wco : tuple of float or None
        Machine position, work position, work coordinate offset (wpos = mpos - wco),
        one value per axis, mm (inch with ``$13=1``).
    feed : float or None
        Current feed rate, mm/min (inch/min with ``$13=1``).
    spindle : float or None
        Spindle speed, rpm; None when GRBL sent ``F:`` instead of ``FS:``.
    buffer_blocks, buffer_bytes : int or None
        Free planner blocks and free serial receive bytes (``Bf:``).
    line_number : int or None
        The N number of the block being executed (``Ln:``).
    pins : str or None
        Active input pins, letters among ``XYZPDHRS`` (``Pn:``).
    overrides : tuple of int or None
        Feed, rapid and spindle override, percent (``Ov:``).
    accessories : str or None
        Active outputs, letters among ``SCFM`` (``A:``).
    extras : tuple of (str, str)
        Fields GRBL 1.1 does not define (other firmware), as (name, text), in order.
    """

    state: MachineState
    sub_state: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed: float | None = None
    spindle: float | None = None
    buffer_blocks: int | None = None
    buffer_bytes: int | None = None
    line_number: int | None = None
    pins: str | None = None
    overrides: tuple[int, int, int] | None = None
    accessories: str | None = None
    extras: tuple[tuple[str, str], ...] = field(default=())


@dataclass(frozen=True, slots=True)
class Message:
    """``[MSG:text]``: a note from the controller."""

    text: str


@dataclass(frozen=True, slots=True)
class ParserState:
    """``[GC:...]``: the active modal words, for example ``("G0", "G54", ..., "S0")``."""

    words: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Version:
    """``[VER:version:build]``: firmware version and the user's build string (``$I``)."""

    version: str
    build: str = ""


@dataclass(frozen=True, slots=True)
class Options:
    """``[OPT:codes,blocks,rx_bytes]``: compile options, planner blocks, serial RX bytes."""

    codes: str
    blocks: int
    rx_bytes: int


@dataclass(frozen=True, slots=True)
class Setting:
    """``$number=value``: one stored setting; integer and mask settings come as floats."""

    number: int
    value: float


OFFSET_NAMES = (
    "G54",
    "G55",
    "G56",
    "G57",
    "G58",
    "G59",
    "G28",
    "G30",
    "G92",
    "TLO",
    "PRB",
)
"""The names GRBL prints in ``$#`` replies, in its order."""


@dataclass(frozen=True, slots=True)
class Offsets:
    """``[G54:x,y,z]`` .. ``[TLO:z]``, ``[PRB:x,y,z:ok]``: stored offsets or probe result.

    Attributes
    ----------
    name : str
        One of :data:`OFFSET_NAMES`.
    xyz : tuple of float
        One value per axis, mm (inch with ``$13=1``). ``TLO`` has one value, along Z,
        on GRBL and one per axis on grblHAL (:func:`tool_length_offset` reads both).
    is_probe_ok : bool or None
        For ``PRB``, whether the last probe touched; None for the others.
    """

    name: str
    xyz: tuple[float, ...]
    is_probe_ok: bool | None = None


@dataclass(frozen=True, slots=True)
class Banner:
    """``Grbl 1.1h ['$' for help]``: the controller (re)started and lost its state.

    ``firmware`` is ``"GRBL"``, or ``"grblHAL"`` (``GrblHAL 1.1f ...``) or
    ``"FluidNC"`` (``Grbl 3.7 [FluidNC v3.7.12 ...]``), which speak GRBL 1.1's
    protocol with differences of their own.
    """

    version: str
    firmware: str = "GRBL"


@dataclass(frozen=True, slots=True)
class Feedback:
    """Any other ``[...]`` line (``[HLP:...]``, ``[echo:...]``); ``text`` is the inside."""

    text: str


@dataclass(frozen=True, slots=True)
class Unknown:
    """A line this module cannot read, kept as received (without its line end)."""

    text: str


Response: TypeAlias = (
    Ok
    | Error
    | Alarm
    | Status
    | Message
    | ParserState
    | Version
    | Options
    | Setting
    | Offsets
    | Banner
    | Feedback
    | Unknown
)
"""Everything :func:`parse_response` returns."""


# --- Parsing ---------------------------------------------------------------------------

_FLOAT_RE = re.compile(r"[-+]?(?:\d{1,20}(?:\.\d{0,20})?|\.\d{1,20})", re.ASCII)
_INT_RE = re.compile(r"\d{1,9}", re.ASCII)
_LETTERS_RE = re.compile(r"[A-Za-z]*", re.ASCII)
_ERROR_RE = re.compile(r"error:(\d{1,9})", re.ASCII)
_WORDED_RE = re.compile(r"(error|ALARM):\s*(\D.*)", re.ASCII | re.IGNORECASE)
_CONTROL_RE = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")
_ALARM_RE = re.compile(r"ALARM:(\d{1,9})", re.ASCII)
_SETTING_RE = re.compile(rf"\$(\d{{1,9}})=({_FLOAT_RE.pattern})", re.ASCII)
_BANNER_RE = re.compile(r"Grbl(HAL)? (\S+)(?: \[(.*)\])?", re.ASCII)


class _MalformedError(Exception):
    """A field does not have the form GRBL gives it (internal; never escapes)."""


def _float(text: str) -> float:
    if not _FLOAT_RE.fullmatch(text):
        raise _MalformedError(text)
    return float(text)


def _int(text: str) -> int:
    if not _INT_RE.fullmatch(text):
        raise _MalformedError(text)
    return int(text)


def _floats(text: str, n: int | None = None) -> tuple[float, ...]:
    values = tuple(_float(part) for part in text.split(","))
    if n is not None and len(values) != n:
        raise _MalformedError(text)
    return values


def _ints(text: str, n: int) -> tuple[int, ...]:
    values = tuple(_int(part) for part in text.split(","))
    if len(values) != n:
        raise _MalformedError(text)
    return values


def _overrides(text: str) -> tuple[int, int, int]:
    feed, rapid, spindle = _ints(text, 3)
    return feed, rapid, spindle


def _letters(text: str) -> str:
    if not _LETTERS_RE.fullmatch(text):
        raise _MalformedError(text)
    return text


def _parse_status(inner: str) -> Status:
    head, *fields = inner.split("|")
    name, has_sub, sub = head.partition(":")
    if name not in _STATES:
        raise _MalformedError(head)
    values: dict[str, str] = {}
    for item in fields:
        key, has_value, value = item.partition(":")
        if not has_value or not key or key in values:
            raise _MalformedError(item)
        values[key] = value

    def take(key: str) -> str | None:
        return values.pop(key, None)

    fs, f = take("FS"), take("F")
    if fs is not None and f is not None:
        raise _MalformedError("both FS and F")
    feed = spindle = None
    if fs is not None:  # grblHAL with spindle feedback adds the actual speed
        rates = _floats(fs)
        if len(rates) < 2:
            raise _MalformedError(fs)
        feed, spindle = rates[:2]
    elif f is not None:
        feed = _float(f)
    bf = take("Bf")
    blocks, rx = _ints(bf, 2) if bf is not None else (None, None)
    mpos, wpos, wco, ln, pn, ov, acc = (
        take(k) for k in ("MPos", "WPos", "WCO", "Ln", "Pn", "Ov", "A")
    )
    return Status(
        state=_STATES[name],
        sub_state=_int(sub) if has_sub else None,
        mpos=_axes(mpos),
        wpos=_axes(wpos),
        wco=_axes(wco),
        feed=feed,
        spindle=spindle,
        buffer_blocks=blocks,
        buffer_bytes=rx,
        line_number=_int(ln) if ln is not None else None,
        pins=_letters(pn) if pn is not None else None,
        overrides=_overrides(ov) if ov is not None else None,
        accessories=_letters(acc) if acc is not None else None,
        extras=tuple(values.items()),
    )


def _axes(text: str | None) -> tuple[float, ...] | None:
    """A position of at least X, Y and Z (a report cut short is not one)."""
    if text is None:
        return None
    values = _floats(text)
    if len(values) < 3:
        raise _MalformedError(text)
    return values


def tool_length_offset(tlo: Offsets) -> tuple[float, float, float]:
    """The tool length offset along X, Y, Z from a ``[TLO:...]`` report.

    GRBL 1.1 reports the Z value alone (``[TLO:0.000]``); grblHAL, unless built for
    one axis, one value per axis (``[TLO:0.000,0.000,0.000]``).

    >>> tool_length_offset(Offsets("TLO", (1.5,)))
    (0.0, 0.0, 1.5)
    >>> tool_length_offset(Offsets("TLO", (0.0, 0.0, 2.0, 0.0)))
    (0.0, 0.0, 2.0)
    """
    if len(tlo.xyz) == 1:
        return (0.0, 0.0, tlo.xyz[0])
    x, y, z = (*tlo.xyz[:3], 0.0, 0.0, 0.0)[:3]
    return (x, y, z)


def _parse_bracket(inner: str) -> Response:
    key, _, rest = inner.partition(":")
    if key == "MSG":
        return Message(rest)
    if key == "GC":
        return ParserState(tuple(rest.split()))
    if key == "VER":
        version, _, build = rest.partition(":")
        return Version(version, build)
    if key == "OPT":
        parts = rest.split(",")
        if len(parts) < 3:  # later firmware appends more fields; they are ignored
            raise _MalformedError(rest)
        return Options(_letters(parts[0]), _int(parts[1]), _int(parts[2]))
    if key == "PRB":
        xyz, _, flag = rest.rpartition(":")
        if flag not in ("0", "1"):
            raise _MalformedError(rest)
        return Offsets(key, _floats(xyz), is_probe_ok=flag == "1")
    if key == "TLO":  # GRBL: Z only; grblHAL's default build: one value per axis
        return Offsets(key, _floats(rest))
    if key in OFFSET_NAMES:
        return Offsets(key, _floats(rest))
    return Feedback(inner)


def parse_response(line: str) -> Response:
    r"""Read one line a GRBL 1.1 controller sent.

    Never raises: a line this module cannot read becomes :class:`Unknown`, and a
    ``[...]`` line that is not one of the known kinds (or is malformed) becomes
    :class:`Feedback`.

    Parameters
    ----------
    line : str
        One line, with or without its ``\r\n``.

    Returns
    -------
    Response
        The typed message.

    Examples
    --------
    >>> parse_response("ok")
    Ok()
    >>> parse_response("[MSG:Caution: Unlocked]")
    Message(text='Caution: Unlocked')
    >>> parse_response("$110=5000.000")
    Setting(number=110, value=5000.0)
    >>> parse_response("garbage")
    Unknown(text='garbage')
    """
    text = _CONTROL_RE.sub("", line).strip()  # a NUL or other noise byte
    if text == "ok":
        return Ok()
    if match := _ERROR_RE.fullmatch(text):
        return Error(int(match[1]))
    if match := _ALARM_RE.fullmatch(text):
        return Alarm(int(match[1]))
    # GRBL 0.9 and some forks say it in words ("error: Unsupported statement",
    # "ALARM: Hard limit"): still a refused line, still an alarm
    if match := _WORDED_RE.fullmatch(text):
        kind, words = match[1], match[2].strip() or text
        return Error(0, words) if kind.lower() == "error" else Alarm(0, words)
    if text.startswith("<") and text.endswith(">") and len(text) > 1:
        try:
            return _parse_status(text[1:-1])
        except _MalformedError:
            return Unknown(text)
    if text.startswith("[") and text.endswith("]") and len(text) > 1:
        try:
            return _parse_bracket(text[1:-1])
        except _MalformedError:
            return Feedback(text[1:-1])
    if match := _SETTING_RE.fullmatch(text):
        return Setting(int(match[1]), float(match[2]))
    if match := _BANNER_RE.fullmatch(text):
        firmware = (
            "grblHAL"
            if match[1]
            else "FluidNC"
            if "FluidNC" in (match[3] or "")
            else "GRBL"
        )
        return Banner(match[2], firmware)
    return Unknown(text)


# --- Formatting ------------------------------------------------------------------------


def _format_number(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}"
    return text[1:] if text.lstrip("-0.") == "" and text.startswith("-") else text


def _format_axes(values: tuple[float, ...], decimals: int) -> str:
    return ",".join(_format_number(v, decimals) for v in values)


def _format_rate(value: float) -> str:
    # GRBL prints rates as whole numbers; fractions (inch/min) keep what they need.
    text = _format_number(value, 3)
    return text.rstrip("0").rstrip(".") if "." in text else text


def format_status(status: Status, decimals: int = 3) -> str:
    """Write a status report as GRBL 1.1 does, for example ``<Idle|MPos:0.000,...>``.

    Fields that are None are left out; the order is GRBL's (position, ``Bf``, ``Ln``,
    ``FS`` or ``F``, ``Pn``, ``WCO``, ``Ov``, ``A``), then :attr:`Status.extras`.

    Parameters
    ----------
    status : Status
        The report to write.
    decimals : int, optional
        Decimals for positions: 3 for mm (GRBL's default), 4 for inches.

    Returns
    -------
    str
        The report, without a line end.

    Examples
    --------
    >>> format_status(Status(state=MachineState.RUN, wpos=(1, 2, 3), feed=500, spindle=0))
    '<Run|WPos:1.000,2.000,3.000|FS:500,0>'
    """
    head = status.state.value
    if status.sub_state is not None:
        head += f":{status.sub_state}"
    parts = [head]
    if status.mpos is not None:
        parts.append("MPos:" + _format_axes(status.mpos, decimals))
    if status.wpos is not None:
        parts.append("WPos:" + _format_axes(status.wpos, decimals))
    if status.buffer_blocks is not None and status.buffer_bytes is not None:
        parts.append(f"Bf:{status.buffer_blocks},{status.buffer_bytes}")
    if status.line_number is not None:
        parts.append(f"Ln:{status.line_number}")
    if status.feed is not None:
        if status.spindle is None:
            parts.append(f"F:{_format_rate(status.feed)}")
        else:
            parts.append(
                f"FS:{_format_rate(status.feed)},{_format_rate(status.spindle)}"
            )
    if status.pins is not None:
        parts.append(f"Pn:{status.pins}")
    if status.wco is not None:
        parts.append("WCO:" + _format_axes(status.wco, decimals))
    if status.overrides is not None:
        parts.append("Ov:" + ",".join(str(v) for v in status.overrides))
    if status.accessories is not None:
        parts.append(f"A:{status.accessories}")
    parts.extend(f"{key}:{value}" for key, value in status.extras)
    return "<" + "|".join(parts) + ">"


def format_ok(_: Ok | None = None) -> str:
    """``ok``.

    Returns
    -------
    str
        The acknowledgement line, without a line end.
    """
    return "ok"


def format_error(error: Error | int) -> str:
    """``error:N``, from an :class:`Error` or its number.

    Returns
    -------
    str
        The line, without a line end.

    Examples
    --------
    >>> format_error(20)
    'error:20'
    """
    return f"error:{error.code if isinstance(error, Error) else error}"


def format_alarm(alarm: Alarm | int) -> str:
    """``ALARM:N``, from an :class:`Alarm` or its number.

    Returns
    -------
    str
        The line, without a line end.
    """
    return f"ALARM:{alarm.code if isinstance(alarm, Alarm) else alarm}"


# Settings GRBL 1.1 prints without decimals (integers, masks, booleans, rpm).
_WHOLE_SETTINGS = frozenset(
    {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32}
)


def format_setting(setting: Setting) -> str:
    """``$n=value`` as ``$$`` prints it: whole numbers for integer settings, else 3 decimals.

    Returns
    -------
    str
        The line, without a line end.

    Examples
    --------
    >>> format_setting(Setting(110, 5000)), format_setting(Setting(10, 1))
    ('$110=5000.000', '$10=1')
    """
    decimals = 0 if setting.number in _WHOLE_SETTINGS else 3
    return f"${setting.number}={_format_number(setting.value, decimals)}"


def format_banner(banner: Banner) -> str:
    """The start-up line, ``Grbl 1.1h ['$' for help]``.

    Returns
    -------
    str
        The line, without a line end.
    """
    return f"Grbl {banner.version} ['$' for help]"


def format_message(message: Message) -> str:
    """``[MSG:text]``.

    Returns
    -------
    str
        The line, without a line end.
    """
    return f"[MSG:{message.text}]"


def format_version(version: Version) -> str:
    """``[VER:version:build]``.

    Returns
    -------
    str
        The line, without a line end.
    """
    return f"[VER:{version.version}:{version.build}]"


def format_options(options: Options) -> str:
    """``[OPT:codes,blocks,rx_bytes]``.

    Returns
    -------
    str
        The line, without a line end.
    """
    return f"[OPT:{options.codes},{options.blocks},{options.rx_bytes}]"


def format_parser_state(state: ParserState) -> str:
    """``[GC:G0 G54 ...]``.

    Returns
    -------
    str
        The line, without a line end.
    """
    return "[GC:" + " ".join(state.words) + "]"


def format_offsets(offsets: Offsets, decimals: int = 3) -> str:
    """``[G54:x,y,z]``, ``[TLO:z]`` or ``[PRB:x,y,z:1]``.

    Parameters
    ----------
    offsets : Offsets
        The offsets to write; ``is_probe_ok`` adds the ``:0``/``:1`` flag.
    decimals : int, optional
        3 for mm, 4 for inches.

    Returns
    -------
    str
        The line, without a line end.

    Examples
    --------
    >>> format_offsets(Offsets("PRB", (0, 0, -1.5), is_probe_ok=True))
    '[PRB:0.000,0.000,-1.500:1]'
    """
    text = f"[{offsets.name}:{_format_axes(offsets.xyz, decimals)}"
    if offsets.is_probe_ok is not None:
        text += f":{int(offsets.is_probe_ok)}"
    return text + "]"


def format_response(response: Response) -> str:
    """Any :data:`Response` as the line GRBL would send (``parse_response``'s inverse).

    Parameters
    ----------
    response : Response
        The message.

    Returns
    -------
    str
        The line, without a line end.

    Examples
    --------
    >>> format_response(Alarm(2))
    'ALARM:2'
    """
    match response:
        case Ok():
            return format_ok()
        case Error():
            return format_error(response)
        case Alarm():
            return format_alarm(response)
        case Status():
            return format_status(response)
        case Message():
            return format_message(response)
        case ParserState():
            return format_parser_state(response)
        case Version():
            return format_version(response)
        case Options():
            return format_options(response)
        case Setting():
            return format_setting(response)
        case Offsets():
            return format_offsets(response)
        case Banner():
            return format_banner(response)
        case Feedback():
            return f"[{response.text}]"
        case Unknown():
            return response.text
    raise TypeError(f"format_response: not a GRBL response: {response!r}")


# --- Sending ---------------------------------------------------------------------------


def clean_block(line: str, *, line_number: int | None = None) -> str:
    r"""What a sender sends for one program line: no comments, no spaces, upper case.

    ``(...)`` comments and everything after ``;`` go, as do spaces, tabs, line ends,
    other control characters and DEL (GRBL would drop or refuse them, and they would
    count in its receive buffer). The result has no line end; a comment-only or blank line gives
    ``""``, which a sender should skip rather than send.

    Parameters
    ----------
    line : str
        One line of a program.
    line_number : int, optional
        1-based, only to name the line in an error.

    Returns
    -------
    str
        The block, at most :data:`MAX_BLOCK_CHARS` characters.

    Raises
    ------
    MachineError
        If the block is longer than :data:`MAX_BLOCK_CHARS` (GRBL would answer
        ``error:11``), or holds a character GRBL would take as a real-time command
        (``? ! ~``, Ctrl-X, or any non-ASCII character) outside a comment.

    Examples
    --------
    >>> clean_block("(only a comment)")
    ''
    >>> clean_block("$j = g91 x-5 f300\r\n")
    '$J=G91X-5F300'
    """
    where = f"line {line_number}: " if line_number is not None else ""
    kept: list[str] = []
    in_comment = False
    for column, char in enumerate(line, start=1):
        if in_comment:
            in_comment = char != ")"
        elif char == "(":
            in_comment = True
        elif char == ";":
            break
        elif ord(char) > 0x7F or ord(char) in _PRINTABLE_REALTIME:
            raise MachineError(
                f"{where}{char!r} at column {column} would reach GRBL as a real-time "
                f"command; expected only ASCII G-code outside comments: {line.strip()!r}"
            )
        elif " " < char < "\x7f":  # spaces, control characters and DEL are dropped
            kept.append(char)
    block = "".join(kept).upper()
    if len(block) > MAX_BLOCK_CHARS:
        raise MachineError(
            f"{where}block is {len(block)} characters long after removing comments and "
            f"spaces; GRBL 1.1 takes at most {MAX_BLOCK_CHARS} (else error:11): "
            f"{block[:30]}..."
        )
    return block
