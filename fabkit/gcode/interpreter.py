"""GRBL 1.1's block-level rules: blocks executed on a modal state -> motions.

:class:`Interpreter` keeps what GRBL's G-code parser keeps between lines (modal groups,
F, S, T, the machine position, the G54-G59, G92, G28/G30 and tool length data) and
turns each :class:`~fabkit.gcode.program.Block` into
:class:`~fabkit.gcode.program.Motion` s in machine millimetres, or raises
:class:`~fabkit.errors.GCodeError` with GRBL's error number; a rejected block changes
nothing, as in GRBL. :func:`interpret` runs a whole program and gives a
:class:`Program`, which :mod:`fabkit.gcode.planner` times and
:mod:`fabkit.gcode.simulate` checks.

GRBL's rules, in the order GRBL checks them (error numbers in brackets):

- Feed rate: G1/G2/G3/G38.x need a feed rate other than zero [22]; in G93 (inverse
  time) every block with a feed motion (not G0, not G80) and axis words needs its
  own F, as in GRBL 1.1f and later (1.1e and earlier asked it of G0 too) [22]. In
  G94, F is modal (mm/min, or inch/min in G20); after G93 it must be given again.
- G4 needs P (seconds) [28]; G43.1 needs Z and no other axis [37]; G10 needs axis
  words [26], P or L [28], P0-P6 [29] and L2 (without R) or L20 [20]; G92 needs axis
  words [26]; G53 works with G0/G1 only [30].
- While G80 is active, any axis word is an error, even with G10/G92/G28 [31]. G2/G3
  need axis words [26], one of them in the plane [32]; the R form a target other than
  the start [33] and a radius that reaches it [34]; the offset form an offset in the
  plane [35] and an end whose radius differs from the start's by at most 0.005 mm, or
  by at most 0.5 mm and 0.1 % of the radius [33]. G38.x needs axis words [26] and a
  target other than the start [33].
- Words no command in the block uses (R, I, J, K outside arcs, P outside G4/G10 (GRBL
  1.1 has no P on arcs), L outside G10) [36].

Positions: machine = work + the active G54-G59 offset + the G92 offset + the tool
length offset (Z). G20 converts every length (X Y Z I J K R, G10/G92/G43.1 values, and
F in G94) to millimetres. G53 targets are machine coordinates whatever G90/G91 say.
G28/G30 rapid to the intermediate point of the block (if any) and then, on the axes
given in the block (all axes if none), to the stored machine position. M2/M30 reset
what GRBL resets: G1, G17, G90, G94, G54, M5, M9 (not G20/G21, G92, G43.1, F, S, T).
M1 does nothing (GRBL ignores optional stops).

``Motion.sync_before`` is set where GRBL empties its planner first: after G4 (and on
the dwell itself), G10, G28.1/G30.1 (EEPROM writes), G92/G92.1, a change of G54-G59 or
of the tool length offset, M0/M2/M30, a coolant change, an M3/M4/M5 change (in laser
mode too), an S change while the spindle runs (in laser mode only when the block does
not move), an M3 laser switching between G1/G2/G3 and G0/G80 without a move, and on
and after a probe (G38.x).
"""

from __future__ import annotations

import gc
import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

from fabkit.errors import GCodeError, InvalidInputError
from fabkit.gcode import codes
from fabkit.gcode.parser import (
    AXIS_COMMAND_CODES,
    G_GROUPS,
    M_GROUPS,
    MAX_LINE_NUMBER,
    MAX_TOOL_NUMBER,
    line_number_text,
)
from fabkit.gcode.program import ARC, DWELL, LINEAR, PROBE, RAPID, Block, Motion, g_name

__all__ = [
    "MM_PER_INCH",
    "Interpreter",
    "InterpreterState",
    "ModalState",
    "Program",
    "interpret",
    "plane_name",
]

MM_PER_INCH = 25.4
# G54..G59, ten times: grbl/config.h N_COORDINATE_SYSTEM 6
COORDINATE_SYSTEMS = (540, 550, 560, 570, 580, 590)
ARC_TOLERANCE_MM = 0.005  # grbl/gcode.c: end radius may differ by this much ...
ARC_TOLERANCE_MAX_MM = 0.5  # ... or by up to this much ...
ARC_TOLERANCE_RATIO = 0.001  # ... if also within this fraction of the radius
ARC_FULL_CIRCLE_RAD = 5e-7  # grbl/config.h ARC_ANGULAR_TRAVEL_EPSILON
NEARLY_CLOSED_MM = 0.01
"""An I/J/K arc that ends this close to its start, but not on it, and turns the short
way is most likely a full circle whose end was rounded: GRBL runs the short arc."""

_MOTION_AXES, _NONMODAL_AXES, _TLO_AXES = 1, 2, 3
_PLANES = {170: (0, 1, 2), 180: (2, 0, 1), 190: (1, 2, 0)}
_PLANE_NAMES = {170: "XY (G17)", 180: "ZX (G18)", 190: "YZ (G19)"}


def plane_name(axes: Sequence[int]) -> str:
    """The plane of a motion's ``plane`` axes, named: (0, 1, 2) -> "XY (G17)"."""
    code = next((c for c, a in _PLANES.items() if a == tuple(axes)), None)
    return _PLANE_NAMES[code] if code is not None else str(tuple(axes))


_SPINDLE_OF_M = {3: 3, 4: 4, 5: 0}
_LETTERS = frozenset("FIJKLPRSTXYZ")
_NO_WORDS: dict[str, float] = {}
_FAST_MOTION = {(): -1, (0,): 0, (10,): 10}
_ORIGIN = (0.0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class ModalState:
    """GRBL's parser state, as ``$G`` reports it; G-codes ten times their number.

    ``feed_rate`` is what GRBL keeps: mm/min in G94 (converted from G20 input), the
    last block's F in G93 (1/min). ``spindle`` and ``coolant`` are M-codes.
    """

    motion: int = 0
    coord_system: int = 540
    plane: int = 170
    units: int = 210
    distance: int = 900
    feed_mode: int = 940
    tool_length: int = 490
    spindle: int = 5
    coolant: int = 9
    tool: int = 0
    feed_rate: float = 0.0
    spindle_speed: float = 0.0

    @classmethod
    def from_words(cls, words: Sequence[str], *, report_inches: bool = False):
        """The state a ``$G`` reply gives (``[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]``).

        GRBL reports F in inch/min when ``$13`` (report inches) is on, whatever G20 or
        G21 says; ``report_inches`` converts it back. Words GRBL 1.1 does not report
        (a fork's extras) are passed over.

        Examples
        --------
        >>> m = ModalState.from_words("G1 G55 G18 G20 G91 G94 G49 M3 M9 T2 F300 S900".split())
        >>> m.motion, m.coord_system, m.plane, m.units, m.distance, m.spindle, m.feed_rate
        (10, 550, 180, 200, 910, 3, 300.0)
        >>> power_on = "G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0"
        >>> ModalState.from_words(power_on.split()) == ModalState()
        True
        """
        groups = {
            "motion": {0, 10, 20, 30, 382, 383, 384, 385, 800},
            "coord_system": set(COORDINATE_SYSTEMS),
            "plane": {170, 180, 190},
            "units": {200, 210},
            "distance": {900, 910},
            "feed_mode": {930, 940},
            "tool_length": {431, 490},
        }
        fields: dict[str, float] = {}
        flood = False
        for word in words:
            letter, number = word[:1].upper(), word[1:]
            try:
                value = float(number)
            except ValueError:
                continue
            if letter == "G":
                code = round(value * 10)
                for name, members in groups.items():
                    if code in members:
                        fields[name] = code
            elif letter == "M" and value in (3, 4, 5):
                fields["spindle"] = int(value)
            elif letter == "M" and value in (7, 8):
                flood = flood or value == 8
            elif letter == "T" and value >= 0:
                fields["tool"] = int(value)
            elif letter == "F" and value >= 0:
                fields["feed_rate"] = value * (MM_PER_INCH if report_inches else 1.0)
            elif letter == "S" and value >= 0:
                fields["spindle_speed"] = value
        return cls(coolant=8 if flood else 9, **fields)


@dataclass(frozen=True, kw_only=True)
class InterpreterState:
    """A snapshot of everything the interpreter keeps between blocks (mm)."""

    modal: ModalState
    machine_position: tuple[float, float, float]
    work_position: tuple[float, float, float]
    work_offsets: Mapping[int, tuple[float, float, float]]
    """G54..G59 (540..590) -> machine position of that system's zero."""
    g92_offset: tuple[float, float, float]
    tool_length_offset: float
    g28_position: tuple[float, float, float]
    g30_position: tuple[float, float, float]


@dataclass(frozen=True, eq=False, kw_only=True)
class Program:
    """What :func:`interpret` gives: the motions, the errors and the final state."""

    motions: list[Motion]
    errors: list[GCodeError]
    state: InterpreterState
    notes: tuple[tuple[int, str, str], ...] = ()
    """(line, kind, message): lines GRBL may run differently (see Interpreter.notes)."""
    work_zeros: tuple[tuple[int, tuple[float, float, float]], ...] = ()
    """Where the work zero was (machine mm: the active G54-G59 zero plus G92, plus the
    tool length offset on Z), as (index of the first motion from it, zero), one entry
    at index 0 and one for each change (a program's own G10 L20, G92, G55 ...)."""


_F32_EPS = 2.0**-23
"""The relative rounding of GRBL's 32-bit floats (float is double on the AVR)."""

_F32 = struct.Struct("f")


def _f32(value: float) -> float:
    """``value`` rounded to a 32-bit float, as GRBL on an AVR keeps it."""
    return _F32.unpack(_F32.pack(value))[0]


DRIFT_WARNING_MM = 0.01
"""A G91 program whose 32-bit position drifts farther than this is warned about."""


def _motion_factory():
    """A Motion maker that sets the slots directly.

    A frozen dataclass's ``__init__`` routes every field through
    ``object.__setattr__``; setting the slots through their descriptors makes the same
    object (equal, same repr) in about half the time, which is most of what executing
    a block costs. Falls back to the plain constructor if Motion's fields change.
    """
    names = (
        "line", "kind", "start", "end", "feed_mm_min", "spindle", "power", "laser",
        "flood", "mist", "centre", "clockwise", "plane", "turns", "dwell_s",
        "sync_before",
    )  # fmt: skip
    if getattr(Motion, "__slots__", None) != names:  # pragma: no cover

        def slow(*args):
            return Motion(*args[:9], False, *args[9:])

        return slow
    (
        s_line,
        s_kind,
        s_start,
        s_end,
        s_feed,
        s_spindle,
        s_power,
        s_laser,
        s_flood,
        s_mist,
        s_centre,
        s_cw,
        s_plane,
        s_turns,
        s_dwell,
        s_sync,
    ) = (Motion.__dict__[name].__set__ for name in names)
    new = object.__new__

    def make(
        line, kind, start, end, feed, spindle, power, laser, flood, centre, cw, plane,
        turns, dwell_s, sync,
    ):  # fmt: skip
        o = new(Motion)
        s_line(o, line)
        s_kind(o, kind)
        s_start(o, start)
        s_end(o, end)
        s_feed(o, feed)
        s_spindle(o, spindle)
        s_power(o, power)
        s_laser(o, laser)
        s_flood(o, flood)
        s_mist(o, False)
        s_centre(o, centre)
        s_cw(o, cw)
        s_plane(o, plane)
        s_turns(o, turns)
        s_dwell(o, dwell_s)
        s_sync(o, sync)
        return o

    return make


_motion = _motion_factory()


def _fail(line: int, code: int, what: str) -> GCodeError:
    return GCodeError(f"line {line}: {what} (GRBL error {code})", line, code)


def _decode(g: tuple[int, ...], m: tuple[int, ...], line: int) -> tuple:
    """What a block's G- and M-codes set, checked as the parser checks them."""
    motion = plane = distance = feed_mode = units = coord = tlo = None
    spindle = coolant = flow = None
    nonmodal = kind = 0
    seen: dict[str, int] = {}
    for code in g:
        group = G_GROUPS.get(code)
        if group is None:
            raise _fail(
                line,
                codes.UNSUPPORTED_COMMAND,
                f"G-code {code / 10:g} is not one GRBL 1.1 supports",
            )
        if axes := AXIS_COMMAND_CODES.get(code, 0):
            if kind:
                raise _fail(
                    line,
                    codes.AXIS_COMMAND_CONFLICT,
                    f"two commands that use the axis words ({g_name(code)} and "
                    "another); put them on separate lines",
                )
            kind = axes
        if group in seen:
            raise _fail(
                line,
                codes.MODAL_GROUP_VIOLATION,
                f"{g_name(seen[group])} and {g_name(code)} are both in the {group} "
                "group; give one of them per line",
            )
        seen[group] = code
        if group == "motion":
            motion = code
        elif group == "non-modal":
            nonmodal = code
        elif group == "plane selection":
            plane = code
        elif group == "distance mode":
            distance = code
        elif group == "feed rate mode":
            feed_mode = code
        elif group == "units":
            units = code
        elif group == "tool length offset":
            tlo = code
        elif group == "coordinate system":
            coord = COORDINATE_SYSTEMS.index(code)
    for code in m:
        group = M_GROUPS.get(code)
        if group is None:
            raise _fail(
                line, codes.UNSUPPORTED_COMMAND, f"M{code} is not one GRBL 1.1 supports"
            )
        if group in seen:
            raise _fail(
                line,
                codes.MODAL_GROUP_VIOLATION,
                f"M{seen[group]} and M{code} are both in the {group} group; "
                "give one of them per line",
            )
        seen[group] = code
        if group == "spindle":
            spindle = _SPINDLE_OF_M[code]
        elif group == "coolant":
            coolant = code == 8
        else:
            flow = code
    return (
        motion, plane, distance, feed_mode, units, coord, tlo, nonmodal, kind,
        spindle, coolant, flow,
    )  # fmt: skip


_DECODED: dict[tuple, tuple] = {}
_MEMO_LIMIT = 4096


def _xyz(value: Sequence[float], what: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise InvalidInputError(
            f"{what} = {value!r}: must be three numbers (mm)"
        ) from err
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise InvalidInputError(f"{what} = {value!r}: must be finite")
    return (x, y, z)


def _sweep_rad(start, end, centre, a0, a1, clockwise, turns) -> float:
    """Angle an arc turns through (rad, > 0), a full circle when it closes, as GRBL."""
    rx, ry = start[a0] - centre[a0], start[a1] - centre[a1]
    tx, ty = end[a0] - centre[a0], end[a1] - centre[a1]
    angle = math.atan2(rx * ty - ry * tx, rx * tx + ry * ty)
    if clockwise:
        if angle >= -ARC_FULL_CIRCLE_RAD:
            angle -= 2 * math.pi
    elif angle <= ARC_FULL_CIRCLE_RAD:
        angle += 2 * math.pi
    return abs(angle) + 2 * math.pi * turns


class Interpreter:
    r"""GRBL 1.1's G-code interpreter: executes blocks, keeps the modal state.

    Parameters
    ----------
    laser_mode : bool, optional
        The controller's $32 (copied into every Motion; in laser mode an S change with
        a move does not stop the machine).
    work_offsets : mapping of int to (3,) float, optional
        G54..G59 (keys 540..590) -> the machine position of that system's zero, mm;
        systems not given are at machine zero.
    machine_position : (3,) float, optional
        Where the machine starts, mm.
    g28_position, g30_position : (3,) float, optional
        The stored G28 / G30 machine positions, mm (GRBL keeps them in EEPROM).
    arc_turns : bool, optional
        Accept ``P`` on G2/G3 as the number of turns (LinuxCNC); GRBL 1.1 rejects it
        (error 36), and so does the default.
    modal : ModalState, optional
        The parser state to start from, as a controller reports it (``$G``); by
        default GRBL's power-on state (G0 G54 G17 G21 G90 G94 G49 M5 M9, F0). GRBL
        keeps its modes between jobs: M2/M30 do not reset G20, nothing resets a mode
        a program left but a soft reset.

    Examples
    --------
    >>> from fabkit.gcode.parser import parse_program
    >>> blocks, _ = parse_program("G21 G90\nG10 L2 P1 X10\nG0 X5 Y5\nG91 G1 X1 F100")
    >>> it = Interpreter()
    >>> motions = [m for b in blocks for m in it.execute(b)]
    >>> it.machine_position, it.work_position
    ((16.0, 5.0, 0.0), (6.0, 5.0, 0.0))
    >>> it.modal.distance, [m.kind for m in motions]
    (910, ['rapid', 'linear'])
    """

    def __init__(
        self,
        *,
        laser_mode: bool = False,
        work_offsets: Mapping[int, Sequence[float]] | None = None,
        machine_position: Sequence[float] = _ORIGIN,
        g28_position: Sequence[float] = _ORIGIN,
        g30_position: Sequence[float] = _ORIGIN,
        arc_turns: bool = False,
        modal: ModalState | None = None,
    ) -> None:
        self._laser = bool(laser_mode)
        self._arc_turns = bool(arc_turns)
        wcs = [_ORIGIN] * len(COORDINATE_SYSTEMS)
        for key, value in (work_offsets or {}).items():
            if key not in COORDINATE_SYSTEMS:
                raise InvalidInputError(
                    f"work_offsets key {key!r}: must be one of 540, 550, ... 590 "
                    "(G54..G59 times ten)"
                )
            wcs[COORDINATE_SYSTEMS.index(key)] = _xyz(value, f"work_offsets[{key}]")
        self._wcs = wcs
        self._pos = _xyz(machine_position, "machine_position")
        self._g28 = _xyz(g28_position, "g28_position")
        self._g30 = _xyz(g30_position, "g30_position")
        self._g92 = _ORIGIN
        self._tlo = 0.0
        self._motion = 0
        self._plane = 170
        self._axes = _PLANES[170]
        self._absolute = True
        self._feed_mode = 940
        self._inch = False
        self._coord = 0
        self._tlo_mode = 490
        self._spindle = 0
        self._flood = False
        self._feed = 0.0
        self._speed = 0.0
        self._tool = 0
        self._sync = False
        self._pos32: tuple[float, float, float] | None = None  # GRBL's float position
        self._pos32_of: tuple[float, float, float] | None = None  # ... standing for
        self.drift_mm = 0.0
        """The largest gap seen between GRBL's 32-bit position and the exact one over
        incremental (G91) moves, mm; ``drift_line`` is where."""
        self.drift_line = 0
        self.notes: list[tuple[int, str, str]] = []
        """(line, kind, message) of lines GRBL may run differently than planned here:
        the dry run gives them as warnings."""
        if modal is not None:
            self._take(modal)
        self._refresh()

    def _take(self, modal: ModalState) -> None:
        """Start from ``modal`` (a controller's ``$G``) instead of GRBL's power-on state."""
        self._motion = modal.motion
        self._coord = COORDINATE_SYSTEMS.index(modal.coord_system)
        self._plane = modal.plane
        self._axes = _PLANES[modal.plane]
        self._absolute = modal.distance == 900
        self._feed_mode = modal.feed_mode
        self._inch = modal.units == 200
        self._tlo_mode = modal.tool_length
        self._spindle = _SPINDLE_OF_M[modal.spindle]
        self._flood = modal.coolant == 8
        self._feed = float(modal.feed_rate)
        self._speed = float(modal.spindle_speed)
        self._tool = int(modal.tool)

    def _refresh(self) -> None:
        """Recompute work -> machine offsets after a change of G54-G59, G92 or TLO."""
        wx, wy, wz = self._wcs[self._coord]
        gx, gy, gz = self._g92
        self._off = (wx + gx, wy + gy, wz + gz + self._tlo)
        self._plain = self._absolute and not self._inch and self._off == _ORIGIN

    def move_to(self, position: Sequence[float]) -> None:
        """Put the parser at a machine position (mm), every mode and offset kept.

        What a controller's own motion does to GRBL's parser: a ``$J=`` jog, or a
        jog cancelled where the machine stopped. A new interpreter would lose G92
        and the tool length offset.
        """
        self._pos = _xyz(position, "position")

    # ----------------------------------------------------------------- views

    @property
    def machine_position(self) -> tuple[float, float, float]:
        """Where the machine is after the last block, mm."""
        return self._pos

    @property
    def work_position(self) -> tuple[float, float, float]:
        """The machine position in the active work coordinates, mm."""
        (px, py, pz), (ox, oy, oz) = self._pos, self._off
        return (px - ox, py - oy, pz - oz)

    @property
    def modal(self) -> ModalState:
        """The modal state, F, S and T (a snapshot)."""
        return ModalState(
            motion=self._motion,
            coord_system=COORDINATE_SYSTEMS[self._coord],
            plane=self._plane,
            units=200 if self._inch else 210,
            distance=900 if self._absolute else 910,
            feed_mode=self._feed_mode,
            tool_length=self._tlo_mode,
            spindle={0: 5, 3: 3, 4: 4}[self._spindle],
            coolant=8 if self._flood else 9,
            tool=self._tool,
            feed_rate=self._feed,
            spindle_speed=self._speed,
        )

    @property
    def state(self) -> InterpreterState:
        """Everything the interpreter keeps (a snapshot)."""
        return InterpreterState(
            modal=self.modal,
            machine_position=self._pos,
            work_position=self.work_position,
            work_offsets=MappingProxyType(
                dict(zip(COORDINATE_SYSTEMS, self._wcs, strict=True))
            ),
            g92_offset=self._g92,
            tool_length_offset=self._tlo,
            g28_position=self._g28,
            g30_position=self._g30,
        )

    # ------------------------------------------------------------- execution

    def execute(self, block: Block) -> list[Motion]:
        """Execute one block.

        Parameters
        ----------
        block : Block
            As :func:`fabkit.gcode.parser.parse_line` makes it.

        Returns
        -------
        list of Motion
            In machine coordinates; empty for a block that only sets modes.

        Raises
        ------
        GCodeError
            With GRBL's error number and the block's line; the state is unchanged.
        """
        out: list[Motion] = []
        self._run(block, out)
        return out

    def _run(self, block: Block, out: list[Motion]) -> None:
        g = block.g
        fast = _FAST_MOTION.get(g)
        if (
            fast is not None
            and not block.m
            and block.n is None
            and self._feed_mode == 940
        ):
            # G0/G1 (given or modal) with only X Y Z F, in G94: most lines of a program.
            # Anything out of the ordinary, errors included, goes the general way.
            motion = self._motion if fast < 0 else fast
            x = y = z = f = None
            words = block.words
            for letter, value in words:
                if letter == "X":
                    x = value
                elif letter == "Y":
                    y = value
                elif letter == "Z":
                    z = value
                elif letter == "F" and value >= 0.0:
                    f = value
                else:
                    motion = -1  # another word: the general way
                    break
            n_axis = (x is not None) + (y is not None) + (z is not None)
            if (
                (motion == 10 or motion == 0)
                and len(words) == n_axis + (f is not None)  # no letter twice
                and (n_axis or not self._laser)
            ):
                feed = (
                    self._feed if f is None else (f * MM_PER_INCH if self._inch else f)
                )
                if not (motion and feed == 0.0 and (n_axis or fast >= 0)):
                    self._feed = feed
                    self._motion = motion
                    if n_axis:
                        start = self._pos
                        px, py, pz = start
                        if self._plain:  # G90 G21, no offsets: the words are the target
                            target = (
                                px if x is None else x,
                                py if y is None else y,
                                pz if z is None else z,
                            )
                        else:
                            scale = MM_PER_INCH if self._inch else 1.0
                            ox, oy, oz = self._off if self._absolute else start
                            target = (
                                px if x is None else x * scale + ox,
                                py if y is None else y * scale + oy,
                                pz if z is None else z * scale + oz,
                            )
                        out.append(
                            _motion(
                                block.line,
                                LINEAR if motion else RAPID,
                                start,
                                target,
                                feed if motion else math.inf,
                                self._spindle,
                                self._speed,
                                self._laser,
                                self._flood,
                                None,
                                False,
                                self._axes,
                                0,
                                0.0,
                                self._sync,
                            )
                        )
                        self._sync = False
                        if not self._absolute:
                            self._shadow(start, target, (x, y, z), scale, block.line)
                        self._pos = target
                    return
        m = block.m
        key = (g, m)
        d = _DECODED.get(key)
        line = block.line
        if d is None:
            d = _decode(g, m, line)
            if len(_DECODED) < _MEMO_LIMIT:
                _DECODED[key] = d
        (
            motion_c, plane_c, dist_c, fmode_c, units_c, coord_c, tlo_c, nonmodal,
            kind, spindle_c, coolant_c, flow_c,
        ) = d  # fmt: skip

        # ---- step 1: the words ------------------------------------------------
        words = block.words
        if words:
            w = dict(words)
            x = w.get("X")
            y = w.get("Y")
            z = w.get("Z")
            n_axis = (x is not None) + (y is not None) + (z is not None)
            rest = len(words) != n_axis
            if rest:
                self._check_words(w, words, line)
        else:
            w = _NO_WORDS
            x = y = z = None
            n_axis = 0
            rest = False
        if rest:
            f = w.get("F")
            s = w.get("S")
            p = w.get("P")
            unused = len(w) - (f is not None) - (s is not None) - ("T" in w)
        else:
            f = s = p = None
            unused = n_axis
        if block.n is not None and block.n > MAX_LINE_NUMBER:
            raise _fail(
                line,
                codes.INVALID_LINE_NUMBER,
                f"N{line_number_text(block.n)} is above GRBL's largest line number "
                f"{MAX_LINE_NUMBER:,}",
            )
        if n_axis and not kind:
            kind = _MOTION_AXES  # axis words alone: the modal motion uses them
        if kind:
            unused -= n_axis

        # ---- step 2: check everything, in GRBL's order -------------------------
        motion = self._motion if motion_c is None else motion_c
        feed_mode = self._feed_mode if fmode_c is None else fmode_c
        inch = self._inch if units_c is None else units_c == 200
        if feed_mode == 930:
            if f is None and kind == _MOTION_AXES and motion not in (0, 800):
                raise _fail(
                    line,
                    codes.UNDEFINED_FEED_RATE,
                    "in G93 (inverse time) every feed move needs its own F (G0 does "
                    "not)",
                )
            feed = 0.0 if f is None else f
        elif f is None:
            feed = self._feed if self._feed_mode == 940 else 0.0
        elif inch and self._feed_mode == 940:
            feed = f * MM_PER_INCH
        else:
            feed = f  # GRBL does not convert an F given as G94 replaces G93
        speed = self._speed if s is None else s
        if nonmodal == 40:
            if p is None:
                raise _fail(
                    line,
                    codes.VALUE_WORD_MISSING,
                    "G4 needs P, the dwell time in seconds (e.g. G4 P0.5)",
                )
            unused -= 1
        plane = self._plane if plane_c is None else plane_c
        scale = MM_PER_INCH if inch else 1.0
        if (
            kind == _TLO_AXES
            and tlo_c == 431
            and (x is not None or y is not None or z is None)
        ):
            raise _fail(
                line,
                codes.G43_DYNAMIC_AXIS_ERROR,
                "G43.1 takes the tool length offset on Z only (e.g. G43.1 Z-2.5)",
            )
        coord = self._coord if coord_c is None else coord_c
        absolute = self._absolute if dist_c is None else dist_c == 900
        target = None
        table_row = None
        if nonmodal == 100:
            table_row, table_index = self._check_g10(
                w, x, y, z, p, scale, coord, n_axis, line
            )
            unused -= ("P" in w) + ("L" in w)
        elif nonmodal == 920:
            if not n_axis:
                raise _fail(
                    line,
                    codes.NO_AXIS_WORDS,
                    "G92 needs the axis words to set (e.g. G92 X0 Y0)",
                )
            table_row = self._g92_for(x, y, z, scale, coord)
        else:
            if n_axis and kind != _TLO_AXES:
                px, py, pz = self._pos
                if nonmodal == 530:
                    ox = oy = oz = 0.0
                elif not absolute:
                    ox, oy, oz = px, py, pz
                elif coord == self._coord:
                    ox, oy, oz = self._off
                else:
                    (wx, wy, wz), (gx, gy, gz) = self._wcs[coord], self._g92
                    ox, oy, oz = wx + gx, wy + gy, wz + gz + self._tlo
                target = (
                    px if x is None else x * scale + ox,
                    py if y is None else y * scale + oy,
                    pz if z is None else z * scale + oz,
                )
            if nonmodal == 530 and motion not in (0, 10):
                raise _fail(
                    line,
                    codes.G53_INVALID_MOTION_MODE,
                    f"G53 needs G0 or G1, and {g_name(motion)} is the motion mode; "
                    "add G0 or G1 to the line",
                )
        arc = None
        arc_form = ""
        if motion == 800:
            if n_axis:
                raise _fail(
                    line,
                    codes.AXIS_WORDS_EXIST,
                    "axis words while G80 (motion off) is active; give G0 or G1 first",
                )
        elif kind == _MOTION_AXES and motion:
            if feed == 0.0:
                raise _fail(
                    line,
                    codes.UNDEFINED_FEED_RATE,
                    f"{g_name(motion)} needs a feed rate; give F (mm/min, or "
                    "inch/min in G20)"
                    + (" again after G93" if self._feed_mode == 930 else ""),
                )
            if motion in (20, 30):
                arc, arc_form, unused = self._check_arc(
                    w, x, y, z, p, motion, plane, scale, target, unused, line
                )
            elif motion != 10 and target is None:
                raise _fail(
                    line,
                    codes.NO_AXIS_WORDS,
                    f"{g_name(motion)} needs axis words for where to probe",
                )
            elif motion != 10 and target == self._pos:
                raise _fail(
                    line,
                    codes.INVALID_TARGET,
                    f"{g_name(motion)} target is where the machine already is; "
                    "give a target away from it",
                )
        if unused:
            raise self._unused(w, kind, nonmodal, arc_form, line)

        # ---- step 3: execute, in GRBL's order -----------------------------------
        sync = self._sync
        self._feed_mode = feed_mode
        self._feed = feed
        moves = n_axis and kind == _MOTION_AXES
        if speed != self._speed:
            if self._spindle and not (self._laser and moves):
                sync = True
            self._speed = speed
        elif (
            self._laser
            and self._spindle == 3
            and not moves
            and (self._motion in (10, 20, 30)) != (motion in (10, 20, 30))
        ):
            sync = True  # M3 laser: G1/G2/G3 (laser on) <-> G0/G80, with no move
        if rest and "T" in w:
            self._tool = int(w["T"])
        if spindle_c is not None and spindle_c != self._spindle:
            self._spindle = spindle_c
            sync = True
        if coolant_c is not None and coolant_c != self._flood:
            self._flood = coolant_c
            sync = True
        if nonmodal == 40:
            out.append(
                _motion(
                    line,
                    DWELL,
                    self._pos,
                    self._pos,
                    0.0,
                    self._spindle,
                    self._speed,
                    self._laser,
                    self._flood,
                    None,
                    False,
                    _PLANES[plane],
                    0,
                    p,
                    True,
                )
            )
            sync = True
        self._plane = plane
        self._axes = _PLANES[plane]
        dirty = inch != self._inch or absolute != self._absolute  # for _plain
        self._inch = inch
        if kind == _TLO_AXES:
            self._tlo_mode = tlo_c
            offset = z * scale if tlo_c == 431 else 0.0
            if offset != self._tlo:
                self._tlo = offset
                dirty = sync = True
        if coord != self._coord:
            self._coord = coord
            dirty = sync = True
        self._absolute = absolute
        if nonmodal:
            if nonmodal == 100:
                self._wcs[table_index] = table_row
                dirty = dirty or table_index == coord
                sync = True  # GRBL writes EEPROM, after emptying its buffer
            elif nonmodal == 920:
                self._g92 = table_row
                dirty = sync = True
            elif nonmodal == 921:
                self._g92 = _ORIGIN
                dirty = sync = True
            elif nonmodal == 281:
                self._g28 = self._pos
                sync = True
            elif nonmodal == 301:
                self._g30 = self._pos
                sync = True
            elif nonmodal in (280, 300):
                self._go_home(nonmodal, target, x, y, z, plane, sync, line, out)
                sync = False
        if dirty:
            self._refresh()
        self._motion = motion
        if target is not None and kind == _MOTION_AXES and motion != 800:
            start = self._pos
            axes = _PLANES[plane]
            centre = None
            turns = 0
            if motion == 0:
                mkind, rate = RAPID, math.inf
            else:
                mkind = LINEAR if motion == 10 else PROBE
                rate = feed
                if arc is not None:
                    mkind = ARC
                    centre, turns = arc
                if feed_mode == 930:
                    rate = feed * self._length(
                        start, target, centre, axes, motion, turns
                    )
            out.append(
                _motion(
                    line,
                    mkind,
                    start,
                    target,
                    rate,
                    self._spindle,
                    self._speed,
                    self._laser,
                    self._flood,
                    centre,
                    motion == 20,
                    axes,
                    turns,
                    0.0,
                    sync or mkind == PROBE,
                )
            )
            sync = mkind == PROBE  # GRBL waits for a probe cycle to end
            if not absolute and nonmodal != 530:
                self._shadow(start, target, (x, y, z), scale, line)
            self._pos = target
        if flow_c is not None and flow_c != 1:  # M1 (optional stop) is ignored by GRBL
            sync = True
            if flow_c != 0:
                self._end_program()
            else:
                self.notes.append(
                    (
                        line,
                        "pause",
                        "M0 pauses the program: GRBL holds until cycle start (fabkit "
                        "send asks you to resume or abort there)",
                    )
                )
        self._sync = sync

    def _shadow(self, start, target, given, scale: float, line: int) -> None:
        """Follow an incremental move in GRBL's 32-bit floats, to measure the drift.

        GRBL adds each G91 increment to its float position (float is 32 bits on the
        AVR), so rounding adds up over many short moves (a raster): 250,000 steps of
        0.1 mm from X300 end 1.5 mm off. The exact position is kept as it is; the
        shadow starts again from it after any other move.
        """
        base = self._pos32 if self._pos32_of == start else tuple(map(_f32, start))
        unit = _f32(scale)  # G20: GRBL multiplies by 25.4 in floats too

        def step(w: float) -> float:
            return _f32(w) if scale == 1.0 else _f32(_f32(w) * unit)

        new = tuple(
            b if w is None else _f32(step(w) + b)
            for w, b in zip(given, base, strict=True)
        )
        self._pos32, self._pos32_of = new, target
        drift = max(abs(a - b) for a, b in zip(new, target, strict=True))
        if drift > self.drift_mm:
            self.drift_mm, self.drift_line = drift, line

    def _check_words(self, w: dict, words: tuple, line: int) -> None:
        """Checks the parser makes, repeated for blocks made by hand."""
        if len(w) != len(words):
            raise _fail(line, codes.WORD_REPEATED, "a word letter appears twice")
        if not _LETTERS.issuperset(w):
            bad = sorted(set(w) - _LETTERS)
            raise _fail(
                line,
                codes.UNSUPPORTED_COMMAND,
                f"word {bad[0]!r}: GRBL 1.1 has no such word",
            )
        for letter in "FPST":
            value = w.get(letter)
            if value is not None and value < 0.0:
                raise _fail(
                    line,
                    codes.NEGATIVE_VALUE,
                    f"{letter}{value:g} must be zero or more",
                )
        if w.get("T", 0.0) > MAX_TOOL_NUMBER:
            raise _fail(
                line,
                codes.MAX_VALUE_EXCEEDED,
                f"T{w['T']:g} is above GRBL's largest tool number {MAX_TOOL_NUMBER}",
            )

    def _check_g10(self, w, x, y, z, p, scale, coord, n_axis, line):
        """G10 L2/L20: the checks, and the new row of the coordinate table."""
        if not n_axis:
            raise _fail(
                line,
                codes.NO_AXIS_WORDS,
                "G10 needs the axis words to set (e.g. G10 L2 P1 X0 Y0)",
            )
        l_word = w.get("L")
        if p is None and l_word is None:
            raise _fail(
                line,
                codes.VALUE_WORD_MISSING,
                "G10 needs L2 or L20 and P0-P6 (e.g. G10 L20 P1 X0)",
            )
        index = int(p or 0.0)
        if index > len(COORDINATE_SYSTEMS):
            raise _fail(
                line,
                codes.UNSUPPORTED_COORD_SYS,
                f"G10 P{index}: GRBL has P1-P6 (G54-G59) and P0 (the active one)",
            )
        level = int(l_word or 0.0)
        if level == 2:
            if "R" in w:
                raise _fail(
                    line,
                    codes.UNSUPPORTED_COMMAND,
                    "G10 L2 with R (rotation) is not in GRBL 1.1; remove R",
                )
        elif level != 20:
            raise _fail(
                line,
                codes.UNSUPPORTED_COMMAND,
                f"G10 L{level} is not in GRBL 1.1; use L2 (set the offset) or L20 "
                "(make the current position this value)",
            )
        index = index - 1 if index else coord
        row = list(self._wcs[index])
        for axis, value in enumerate((x, y, z)):
            if value is None:
                continue
            if level == 20:
                row[axis] = self._pos[axis] - self._g92[axis] - value * scale
                if axis == 2:
                    row[axis] -= self._tlo
            else:
                row[axis] = value * scale
        return (row[0], row[1], row[2]), index

    def _g92_for(self, x, y, z, scale, coord):
        """The G92 offset that makes the current position read (x, y, z)."""
        row = list(self._g92)
        wcs = self._wcs[coord]
        for axis, value in enumerate((x, y, z)):
            if value is not None:
                row[axis] = self._pos[axis] - wcs[axis] - value * scale
                if axis == 2:
                    row[axis] -= self._tlo
        return (row[0], row[1], row[2])

    def _check_arc(self, w, x, y, z, p, motion, plane, scale, target, unused, line):
        """G2/G3 checks; gives ((centre, turns), form, unused) or raises."""
        name = "G2" if motion == 20 else "G3"
        if target is None:
            raise _fail(
                line, codes.NO_AXIS_WORDS, f"{name} needs axis words for its end"
            )
        a0, a1, _ = _PLANES[plane]
        given = (x, y, z)
        if given[a0] is None and given[a1] is None:
            raise _fail(
                line,
                codes.NO_AXIS_WORDS_IN_PLANE,
                f"{name} needs {'XYZ'[a0]} or {'XYZ'[a1]} in the "
                f"{_PLANE_NAMES[plane]} plane",
            )
        start = self._pos
        dx = target[a0] - start[a0]
        dy = target[a1] - start[a1]
        r = w.get("R")
        if r is not None:
            form = "R"
            unused -= 1
            if target == start:
                raise _fail(
                    line,
                    codes.INVALID_TARGET,
                    f"{name} with R ends where it starts; use the I/J/K form for a "
                    "full circle",
                )
            r *= scale
            h2 = 4.0 * r * r - dx * dx - dy * dy
            # GRBL computes this in 32-bit floats from coordinates it rounded to 32
            # bits: within that rounding a half circle may go either way, unless the
            # numbers are exact in 32 bits (whole or binary fractions of mm), where
            # GRBL's own arithmetic is followed step by step
            big = max(abs(v) for v in (*start, *target, 1.0))
            noise = _F32_EPS * (
                8.0 * (4.0 * r * r + dx * dx + dy * dy)
                + 4.0 * big * (abs(dx) + abs(dy))
            )
            exact = all(
                _f32(v) == v for v in (start[a0], start[a1], target[a0], target[a1], r)
            )
            known = exact and abs(h2) <= noise
            if known:  # GRBL refuses it exactly when its h32 < 0
                x, y = _f32(target[a0] - start[a0]), _f32(target[a1] - start[a1])
                h32 = _f32(_f32(_f32(_f32(4.0 * r) * r) - _f32(x * x)) - _f32(y * y))
                noise = -math.inf if h32 < 0 else 0.0
                h2 = h2 if h32 < 0 else max(h2, 0.0)
            if h2 < -noise:
                half = 0.5 * math.hypot(dx, dy)
                raise _fail(
                    line,
                    codes.ARC_RADIUS_ERROR,
                    f"{name} R{abs(r):.4f} mm is {half - abs(r):.2g} mm less than half "
                    f"the distance to the end ({half:.5f} mm); use a larger R",
                )
            if h2 <= noise and not known:
                self.notes.append(
                    (
                        line,
                        "half-circle-r",
                        f"{name} with R is a half circle to within GRBL's 32-bit "
                        "rounding: GRBL may refuse it (error 34) or not, depending on "
                        "the last digit; write it with I and J, or try it with send "
                        "--check",
                    )
                )
            h2 = max(h2, 0.0)
            chord = math.hypot(dx, dy)
            if chord == 0.0:
                raise _fail(
                    line,
                    codes.INVALID_TARGET,
                    f"{name} with R has its end above its start (no move in the "
                    "plane); use the I/J/K form",
                )
            k = -math.sqrt(h2) / chord
            if motion == 30:
                k = -k
            if r < 0.0:
                k = -k  # negative R: the arc of more than 180 degrees
            ci = 0.5 * (dx - dy * k)
            cj = 0.5 * (dy + dx * k)
        else:
            ijk = (w.get("I"), w.get("J"), w.get("K"))
            o0, o1 = ijk[a0], ijk[a1]
            if o0 is None and o1 is None:
                raise _fail(
                    line,
                    codes.NO_OFFSETS_IN_PLANE,
                    f"{name} needs {'IJK'[a0]} or {'IJK'[a1]} (or R) in the "
                    f"{_PLANE_NAMES[plane]} plane",
                )
            form = "IJK"
            unused -= (ijk[0] is not None) + (ijk[1] is not None) + (ijk[2] is not None)
            ci = 0.0 if o0 is None else o0 * scale
            cj = 0.0 if o1 is None else o1 * scale
            r0 = math.hypot(ci, cj)
            r1 = math.hypot(dx - ci, dy - cj)
            delta = abs(r1 - r0)
            if delta > ARC_TOLERANCE_MM and (
                delta > ARC_TOLERANCE_MAX_MM or delta > ARC_TOLERANCE_RATIO * r0
            ):
                raise _fail(
                    line,
                    codes.INVALID_TARGET,
                    f"{name} end is {r1:.4f} mm from the centre but the start is "
                    f"{r0:.4f} mm; the end must lie on the circle (within 0.005 mm, "
                    "or 0.5 mm and 0.1 %)",
                )
            gap = math.hypot(dx, dy)
            if 0.0 < gap <= NEARLY_CLOSED_MM < r0:
                ends, centre = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
                ends[a0], ends[a1], centre[a0], centre[a1] = dx, dy, ci, cj
                sweep = _sweep_rad(_ORIGIN, ends, centre, a0, a1, motion == 20, 0)
                if sweep < math.pi:
                    self.notes.append(
                        (
                            line,
                            "nearly-closed-arc",
                            f"{name} ends {gap:.4f} mm from where it starts: GRBL "
                            f"runs an arc of {sweep * r0:.4f} mm, not the full circle "
                            f"of {2 * math.pi * r0:.3f} mm; for a full circle end it "
                            "exactly where it starts",
                        )
                    )
        turns = 0
        if self._arc_turns and p is not None:
            if p != int(p) or p < 1:
                raise _fail(
                    line,
                    codes.COMMAND_VALUE_NOT_INTEGER,
                    f"{name} P{p:g}: P is the number of turns, a whole number from 1",
                )
            turns = int(p) - 1
            unused -= 1
        centre = list(start)
        centre[a0] += ci
        centre[a1] += cj
        return ((centre[0], centre[1], centre[2]), turns), form, unused

    def _unused(self, w, kind, nonmodal, arc_form, line) -> GCodeError:
        used = set("FST")
        if kind:
            used |= set("XYZ")
        if nonmodal == 40 or (self._arc_turns and arc_form):
            used.add("P")
        if nonmodal == 100:
            used |= set("PL")
        if arc_form == "R":
            used.add("R")
        elif arc_form:
            used |= set("IJK")
        extra = " ".join(f"{k}{v:g}" for k, v in w.items() if k not in used)
        return _fail(
            line,
            codes.UNUSED_WORDS,
            f"{extra}: no command in the block uses "
            f"{'them' if ' ' in extra else 'it'}; remove "
            f"{'them' if ' ' in extra else 'it'}",
        )

    def _go_home(self, nonmodal, target, x, y, z, plane, sync, line, out) -> None:
        """G28/G30: rapid to the block's point (if any), then to the stored one."""
        home = self._g28 if nonmodal == 280 else self._g30
        start = self._pos
        axes = _PLANES[plane]
        common = (
            self._spindle,
            self._speed,
            self._laser,
            self._flood,
            None,
            False,
            axes,
        )
        if target is not None:
            out.append(
                _motion(line, RAPID, start, target, math.inf, *common, 0, 0.0, sync)
            )
            sync = False
            start = target
            home = (
                home[0] if x is not None else start[0],
                home[1] if y is not None else start[1],
                home[2] if z is not None else start[2],
            )
        out.append(_motion(line, RAPID, start, home, math.inf, *common, 0, 0.0, sync))
        self._pos = home
        return False

    @staticmethod
    def _length(start, end, centre, axes, motion, turns) -> float:
        """Length of a move (mm) for G93; 1 for a move of no length (GRBL drops it)."""
        if centre is None:
            length = math.dist(start, end)
        else:
            a0, a1, linear = axes
            sweep = _sweep_rad(start, end, centre, a0, a1, motion == 20, turns)
            radius = math.hypot(start[a0] - centre[a0], start[a1] - centre[a1])
            length = math.hypot(radius * sweep, end[linear] - start[linear])
        return length if length > 0.0 else 1.0

    def _end_program(self) -> None:
        """M2/M30: reset the modes GRBL resets (after LinuxCNC)."""
        self._motion = 10
        self._plane = 170
        self._axes = _PLANES[170]
        self._absolute = True
        self._feed_mode = 940
        self._spindle = 0
        self._flood = False
        self._coord = 0
        self._refresh()


def _drift_note(interpreter: Interpreter) -> tuple[tuple[int, str, str], ...]:
    if interpreter.drift_mm <= DRIFT_WARNING_MM:
        return ()
    return (
        (
            interpreter.drift_line,
            "g91-drift",
            f"after its incremental (G91) moves GRBL's 32-bit position is "
            f"{interpreter.drift_mm:.3f} mm from the exact one here (each move's "
            "rounding adds up); write the program in absolute coordinates (G90)",
        ),
    )


def interpret(
    blocks: Iterable[Block], *, strict: bool = True, **interpreter_kwargs
) -> Program:
    r"""Execute a program's blocks on a fresh :class:`Interpreter`.

    Parameters
    ----------
    blocks : iterable of Block
        As :func:`fabkit.gcode.parser.parse_program` gives them.
    strict : bool, optional
        Raise the first error (default); otherwise skip each rejected block (as GRBL
        does, it changes nothing) and collect the errors.
    **interpreter_kwargs
        Passed to :class:`Interpreter` (``laser_mode``, ``work_offsets``, ...).

    Returns
    -------
    Program
        The motions in order, the errors (empty when ``strict``) and the final state.

    Raises
    ------
    GCodeError
        When ``strict``, for the first block GRBL would reject.

    Examples
    --------
    >>> from fabkit.gcode.parser import parse_program
    >>> blocks, _ = parse_program("G0 X10\nG2 X20 I5 F300\nG1 Y5 R2")
    >>> program = interpret(blocks, strict=False)
    >>> [m.kind for m in program.motions], [e.code for e in program.errors]
    (['rapid', 'arc'], [36])
    >>> program.motions[1].centre, program.state.machine_position
    ((15.0, 0.0, 0.0), (20.0, 0.0, 0.0))
    """
    interpreter = Interpreter(**interpreter_kwargs)
    run = interpreter._run
    motions: list[Motion] = []
    errors: list[GCodeError] = []
    zeros = [(0, interpreter._off)]
    # No reference cycles are made; see parse_program for why the collector waits.
    collecting = gc.isenabled()
    gc.disable()
    try:
        for block in blocks:
            before = len(motions)
            try:
                run(block, motions)
            except GCodeError as err:
                if strict:
                    raise
                errors.append(err)
            # a block's own offset change comes before its motion (GRBL's order)
            if interpreter._off is not zeros[-1][1]:
                zeros.append((before, interpreter._off))
    finally:
        if collecting:
            gc.enable()
    return Program(
        motions=motions,
        errors=errors,
        state=interpreter.state,
        notes=tuple(interpreter.notes) + _drift_note(interpreter),
        work_zeros=tuple(zeros),
    )
