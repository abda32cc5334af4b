"""The values that pass between the G-code modules (shared interface).

:mod:`fabkit.gcode.parser` turns text into :class:`Block` s (one per line, GRBL's
line-level rules), :mod:`fabkit.gcode.interpreter` executes blocks on a modal state and
gives :class:`Motion` s in machine coordinates (mm, mm/min), which
:mod:`fabkit.gcode.planner` times with GRBL's motion model,
:mod:`fabkit.gcode.simulate` checks against a machine profile, and
:mod:`fabkit.gcode.verify` sweeps with the tool to find what is cut.

G-code numbers are kept as integers ten times the number, so that ``G38.2`` is 382,
``G1`` is 10 and ``G59`` is 590: exact, hashable and fast to compare.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ARC",
    "DWELL",
    "LINEAR",
    "PROBE",
    "RAPID",
    "Block",
    "Kinematics",
    "Motion",
    "g_name",
]

RAPID = "rapid"
"""G0, and the moves of G28/G30 and G53 G0."""
LINEAR = "linear"
"""G1 (and G53 G1)."""
ARC = "arc"
"""G2 / G3: ``centre``, ``clockwise``, ``plane`` and ``turns`` are set."""
DWELL = "dwell"
"""G4: ``dwell_s`` is set, start == end."""
PROBE = "probe"
"""G38.2-G38.5, simulated as a move to the target without contact."""


def g_name(code: int) -> str:
    """The G-code written out from its number times ten: 10 -> "G1", 382 -> "G38.2"."""
    return f"G{code // 10}" if code % 10 == 0 else f"G{code // 10}.{code % 10}"


@dataclass(frozen=True, slots=True)
class Block:
    """One parsed line.

    ``g`` and ``m`` hold the G- and M-codes in the order they appear (G-codes times
    ten: G38.2 -> 382); ``words`` the value words (letter -> number as written, for
    example ``{"X": 10.0, "F": 300.0}``), each letter at most once; ``message`` the text
    of a ``(MSG, ...)`` comment. ``line`` is the 1-based line number in the file,
    ``text`` the line as read (without the line ending). ``n`` is the N word, if any.
    """

    line: int
    text: str
    g: tuple[int, ...] = ()
    m: tuple[int, ...] = ()
    words: tuple[tuple[str, float], ...] = ()
    message: str | None = None
    n: int | None = None

    def word(self, letter: str) -> float | None:
        """The value of ``letter``, or None."""
        for k, v in self.words:
            if k == letter:
                return v
        return None


@dataclass(frozen=True, slots=True)
class Motion:
    """One executed motion, in machine coordinates (mm) after every offset and G20.

    ``feed_mm_min`` is the programmed feed (G93 already turned into mm/min for the
    block); ``math.inf`` for rapids (the planner uses the machine's rates). Spindle
    ``spindle`` is 0 (M5), 3 (M3) or 4 (M4) with power ``power`` (S); ``laser`` says
    whether the controller is in laser mode ($32=1), where G0 never fires the laser
    and M4 scales power with speed. Arcs: ``centre`` (machine mm), ``clockwise``,
    ``plane`` (the two in-plane axis indices and the linear one, e.g. (0, 1, 2) for
    G17) and ``turns`` (extra full turns from P, 0 by default).
    """

    line: int
    kind: str
    start: tuple[float, float, float]
    end: tuple[float, float, float]
    feed_mm_min: float
    spindle: int = 0
    power: float = 0.0
    laser: bool = False
    flood: bool = False
    mist: bool = False
    centre: tuple[float, float, float] | None = None
    clockwise: bool = False
    plane: tuple[int, int, int] = (0, 1, 2)
    turns: int = 0
    dwell_s: float = 0.0
    sync_before: bool = False
    """GRBL empties its planner before this motion (the machine stops first): after a
    G4, G10, G28.1/G30.1, G92/G92.1, a change of G54-G59 or of the tool length offset,
    M0, a coolant change, a probe, or an M3/M4/M5 change (in laser mode too; there an
    S change alone syncs only in a block without motion)."""


@dataclass(frozen=True, slots=True)
class Kinematics:
    """What GRBL's planner needs of a machine (the $-settings in brackets).

    Per-axis arrays are (X, Y, Z).
    """

    max_rate_mm_min: tuple[float, float, float]  # $110-$112
    acceleration_mm_s2: tuple[float, float, float]  # $120-$122
    junction_deviation_mm: float = 0.01  # $11
    arc_tolerance_mm: float = 0.002  # $12
    planner_blocks: int = 15  # usable planner buffer (GRBL's 16 minus one)
    minimum_feed_mm_min: float = 1.0  # GRBL never plans slower than this
