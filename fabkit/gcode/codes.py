"""GRBL 1.1's error and alarm numbers, with short descriptions in fabkit's own words.

The numbers are GRBL's (``error:N`` and ``ALARM:N`` in its replies, listed in its
``doc/csv/error_codes_en_US.csv`` and ``alarm_codes_en_US.csv``); the wording here is
ours. :mod:`fabkit.gcode.parser` and :mod:`fabkit.gcode.interpreter` raise
:class:`~fabkit.errors.GCodeError` with these numbers as ``code``; the controller side
uses the same tables to explain what a machine answered.

Examples
--------
>>> ERROR_CODES[22]
'feed rate undefined: no F given yet, or none in this block in G93'
>>> describe_error(99)
"not a GRBL 1.1 error (grblHAL and FluidNC add their own: $EE lists grblHAL's)"
"""

from __future__ import annotations

__all__ = [
    "ALARM_CODES",
    "ARC_RADIUS_ERROR",
    "AXIS_COMMAND_CONFLICT",
    "AXIS_WORDS_EXIST",
    "BAD_NUMBER_FORMAT",
    "COMMAND_VALUE_NOT_INTEGER",
    "ERROR_CODES",
    "EXPECTED_COMMAND_LETTER",
    "G43_DYNAMIC_AXIS_ERROR",
    "G53_INVALID_MOTION_MODE",
    "INVALID_LINE_NUMBER",
    "INVALID_STATEMENT",
    "INVALID_TARGET",
    "LINE_OVERFLOW",
    "MAX_VALUE_EXCEEDED",
    "MODAL_GROUP_VIOLATION",
    "NEGATIVE_VALUE",
    "NO_AXIS_WORDS",
    "NO_AXIS_WORDS_IN_PLANE",
    "NO_OFFSETS_IN_PLANE",
    "SYSTEM_GC_LOCK",
    "UNDEFINED_FEED_RATE",
    "UNSUPPORTED_COMMAND",
    "UNSUPPORTED_COORD_SYS",
    "UNUSED_WORDS",
    "VALUE_WORD_MISSING",
    "WORD_REPEATED",
    "describe_alarm",
    "describe_error",
]

# The numbers the parser and the interpreter raise (names after GRBL's report.h).
EXPECTED_COMMAND_LETTER = 1
BAD_NUMBER_FORMAT = 2
INVALID_STATEMENT = 3
NEGATIVE_VALUE = 4
SYSTEM_GC_LOCK = 9
LINE_OVERFLOW = 11
UNSUPPORTED_COMMAND = 20
MODAL_GROUP_VIOLATION = 21
UNDEFINED_FEED_RATE = 22
COMMAND_VALUE_NOT_INTEGER = 23
AXIS_COMMAND_CONFLICT = 24
WORD_REPEATED = 25
NO_AXIS_WORDS = 26
INVALID_LINE_NUMBER = 27
VALUE_WORD_MISSING = 28
UNSUPPORTED_COORD_SYS = 29
G53_INVALID_MOTION_MODE = 30
AXIS_WORDS_EXIST = 31
NO_AXIS_WORDS_IN_PLANE = 32
INVALID_TARGET = 33
ARC_RADIUS_ERROR = 34
NO_OFFSETS_IN_PLANE = 35
UNUSED_WORDS = 36
G43_DYNAMIC_AXIS_ERROR = 37
MAX_VALUE_EXCEEDED = 38

ERROR_CODES: dict[int, str] = {
    1: "a word must start with a letter, and none was found",
    2: "a letter has no number after it, or the number is malformed",
    3: "a '$' system command that GRBL does not know or cannot take here",
    4: "a value that must be zero or more is negative",
    5: "homing was asked for but is switched off in the settings ($22)",
    6: "the step pulse time must be at least 3 microseconds",
    7: "settings could not be read from EEPROM; defaults were restored",
    8: "this '$' command needs the machine to be idle",
    9: "G-code is refused while the machine is in alarm or jogging",
    10: "soft limits need homing to be switched on",
    11: "the line is too long for GRBL's line buffer",
    12: "the setting would make the step rate exceed what GRBL can do",
    13: "the safety door was found open",
    14: "the startup line or build info is too long to store",
    15: "the jog target lies outside the machine's travel",
    16: "the jog command is malformed or holds words a jog cannot take",
    17: "laser mode needs the PWM spindle output",
    # 18 and 19 are not used by GRBL 1.1.
    20: "a G-code, M-code or word that GRBL does not support",
    21: "two commands of the same modal group in one block",
    22: "feed rate undefined: no F given yet, or none in this block in G93",
    23: "the command needs an integer number",
    24: "two commands in one block both want the axis words",
    25: "the same word letter appears twice in the block",
    26: "the command needs axis words and the block has none",
    27: "the line number (N) is out of range",
    28: "the command is missing a value word it needs (P, L ...)",
    29: "the coordinate system asked for does not exist (G59.1-G59.3 and P > 6)",
    30: "G53 works only with G0 or G1",
    31: "axis words with nothing in the block or the modal state to use them",
    32: "a G2/G3 arc needs at least one axis word in the selected plane",
    33: "the motion target is invalid (arc end not on the circle, or no move)",
    34: "the arc radius cannot reach the end point",
    35: "a G2/G3 arc needs at least one centre offset in the selected plane",
    36: "value words that no command in the block uses",
    37: "G43.1 must be given the tool length axis (Z) and nothing else",
    38: "the tool number is above GRBL's maximum",
}
"""GRBL 1.1 error number -> what it means (fabkit's wording)."""

ALARM_CODES: dict[int, str] = {
    1: "hard limit switch hit; position is probably lost, home again",
    2: "soft limit: the target lies outside the travel; position is kept",
    3: "reset while moving; position is probably lost, home again",
    4: "probe already in the triggered (or, for G38.4/5, untriggered) state at start",
    5: "probe made no contact within the programmed travel",
    6: "homing cycle was reset",
    7: "safety door opened during homing",
    8: "homing pull-off did not clear the limit switch",
    9: "homing could not find the limit switch within the search distance",
}
"""GRBL 1.1 alarm number -> what it means (fabkit's wording)."""


def describe_error(code: int) -> str:
    """What GRBL's ``error:code`` means, or a note that the number is unknown.

    Parameters
    ----------
    code : int
        GRBL 1.1 error number.

    Returns
    -------
    str
        A short description in fabkit's words.

    Examples
    --------
    >>> describe_error(25)
    'the same word letter appears twice in the block'
    """
    return ERROR_CODES.get(
        code,
        "not a GRBL 1.1 error (grblHAL and FluidNC add their own: $EE lists grblHAL's)",
    )


def describe_alarm(code: int) -> str:
    """What GRBL's ``ALARM:code`` means, or a note that the number is unknown.

    Parameters
    ----------
    code : int
        GRBL 1.1 alarm number.

    Returns
    -------
    str
        A short description in fabkit's words.

    Examples
    --------
    >>> describe_alarm(5)
    'probe made no contact within the programmed travel'
    """
    return ALARM_CODES.get(code, f"unknown GRBL alarm {code}")
