r"""A virtual GRBL 1.1 controller on a pseudo terminal, for tests and rehearsal.

:class:`VirtualGrbl` opens a pty pair and answers on the master side the way a GRBL 1.1
board answers on its USB serial port, so any sender (pyserial, ``fabkit stream
--port /dev/pts/N``) can talk to it. What it models, from GRBL's documentation
(``doc/markdown/interface.md``, ``commands.md``, ``settings.md``):

- The serial receive buffer of :data:`RX_BUFFER_BYTES`: bytes that arrive while it is
  full are dropped (counted in :attr:`VirtualGrbl.overflows`, logged as a warning:
  the sender broke the character-counting rule). GRBL moves bytes from that buffer
  into its line buffer whenever it is not waiting, so the buffer only fills while a
  line waits for planner room or for the planner to empty.
- Real-time bytes ``?`` ``!`` ``~`` and 0x18 are taken out of the stream at once and
  never occupy the buffer, nor do the 1.1 extended real-time bytes 0x80-0xFF: 0x84
  (safety door), 0x85 (jog cancel) and the overrides 0x90-0x9D act, the others are
  ignored.
- Overrides: feed (0x90-0x94) and spindle (0x99-0x9D) within 10-200 %, rapids
  (0x95-0x97) 100, 50 or 25 %, all back to 100 % on a soft reset. The block running
  and those after it go at the new rate from the moment the byte arrives (a feed
  move's time over the feed override, a rapid's over the rapid one; jogs, dwells
  and probe moves keep theirs, as GRBL built without
  ``ALLOW_FEED_OVERRIDE_DURING_PROBE_CYCLES`` does; acceleration is not re-planned),
  the report's feed is the nominal
  feed times the override, and its spindle speed the programmed one times the
  spindle override, at most ``$30``.
- A line ends at ``\n`` or ``\r`` (``\r\n`` is two lines, the empty one acked).
  Every G-code line is checked with :func:`fabkit.gcode.parser.parse_line` and
  :class:`fabkit.gcode.interpreter.Interpreter`; a rejected line gets ``error:N`` and
  changes nothing.
- The planner holds :data:`PLANNER_BLOCKS` blocks; a motion line is acked when all
  of its blocks are in the planner, so acks come when GRBL's would. Blocks take
  their planned time (:func:`fabkit.gcode.planner.plan`, per line) divided by the
  speed multiplier. Lines GRBL synchronises on (G4, G10, G28.1/G30.1, G92, G43.1/G49,
  a change of work coordinate system, coolant or spindle state, M0/M2/M30) wait for
  the planner to empty first; G4 is acked after its dwell (Idle
  meanwhile, as GRBL reports it). M0 then
  holds (``Hold:0``) and is acked only after cycle start (``~``), as GRBL's program
  pause does (not in check mode).
- Probing (G38.2-G38.5), with ``touch_plate_mm``: a touch plate that thick lies on
  the stock's top under the whole travel, wired to the probe input, which is on
  while the tool's tip is at or below the plate's top (machine Z of the profile's
  work origin plus ``stock_mm`` plus the plate). A probe toward it (G38.2, G38.3)
  stops where its straight move first reaches the top; one away from it (G38.4,
  G38.5) where it first leaves it. The machine and the parser are then at that
  point (GRBL's overshoot while it decelerates is not modelled), ``[PRB:x,y,z:1]``
  (machine coordinates) comes before the ``ok``, and ``$#`` reports it. A probe that
  reaches its end without the change: ALARM:5 for G38.2 and G38.4, ``[PRB:...:0]``
  and ``ok`` for G38.3 and G38.5. A probe whose input is already in the state it
  waits for (G38.2 / G38.3 with the tip on the plate, G38.4 / G38.5 off it) does not
  move: ALARM:4. Without a plate the input never comes on. Only the plate's top is
  modelled: a probe along X or Y never touches, and the stock's sides are not there.
- States Idle, Run, Jog, Hold:1 / Hold:0, Door:2 / Door:1 / Door:0 (the 0x84 safety
  door, resumed only once :meth:`VirtualGrbl.close_door` shut it), Alarm, Check.
  Soft limits, when ``$20=1``: ALARM:2 for a target outside the travel $130-$132.
  After ALARM:1 or ALARM:2 (a critical event) it says ``[MSG:Reset to continue]`` and
  answers only ``?`` until a soft reset; then it stays in Alarm until ``$X`` or ``$H``.
- Jogging: ``$J=`` with X/Y/Z and F, optionally G20/G21, G90/G91, G53 and N (any
  other word: error:16; no F: error:22), from Idle or Jog only (else error:8;
  ``$J`` without ``=``: error:3). The jog runs at F in state Jog and leaves the
  parser's modes as they were; a target outside the travel with ``$20=1`` is
  refused with error:15 instead of an alarm. G-code lines during a jog, and in
  Alarm, get error:9 before they are parsed (so a line GRBL could not parse gets
  error:9 too); only an empty line (ok) and one too long for its reader pass.
  The jog-cancel byte 0x85, a feed hold or the safety door stop a jog and drop what
  is left of it (at once: the deceleration is not modelled) and it is Idle again.
- ``$`` commands in the states GRBL takes them: ``$G``, ``$`` and ``$X`` always; ``$$``
  but not in Run or Hold; ``$#``, ``$I``, ``$N``, ``$H`` and ``$n=value`` only in Idle
  or Alarm (error:8 otherwise, in check mode too); ``$C`` on only from Idle, off
  always. ``$H`` with ``$22=0`` is error:5. ``$$`` lists GRBL 1.1's whole set, the
  machine profile's values over GRBL's defaults (:data:`DEFAULT_SETTINGS`), which
  differ from GRBL's own in three: ``$10=3`` (GRBL: 1) so reports carry Bf, and
  ``$20=1``, ``$22=1`` (GRBL: 0) since a profile with a travel is a homed machine.
  Writes are checked as GRBL checks them: an unknown number is error:3, a negative
  value error:4, ``$0`` under 3 error:6, ``$20=1`` without homing error:10, and
  ``$22=0`` turns soft limits off too; masks and switches are kept as integers.
- Status reports carry MPos (``$10`` bit 0 set) or WPos (clear), Bf (bit 1) and FS,
  WCO every tenth report and whenever the work offset changes, and Ov with the A
  field of accessories on the report after, and on the first report after an
  override changed. With ``$13=1`` positions, WCO and the ``$#`` offsets are in inches (four
  decimals) and feeds (FS, F of ``$G``) in inch/min.

Not modelled: homing itself (``$H`` puts the machine at machine zero at once; the
power-on homing lock GRBL has with ``$22=1`` only with ``homing_lock``, so that a
session starts Idle), ``$N`` and ``$I`` writes, ``$SLP``, ``$RST``, the spindle stop
and coolant toggles (0x9E-0xA1) and hard limits.

Nothing here imports :mod:`fabkit.control`'s other modules: the replies are formatted
locally. Used by ``tests/e2e`` and by rehearsals of a job without a machine.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import fcntl
import logging
import math
import os
import select
import struct
import termios
import threading
import time
import tty
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields

from fabkit.control.protocol import (
    FEED_OVERRIDE_MINUS_1,
    FEED_OVERRIDE_MINUS_10,
    FEED_OVERRIDE_PLUS_1,
    FEED_OVERRIDE_PLUS_10,
    FEED_OVERRIDE_RESET,
    OVERRIDE_COMMANDS,
    OVERRIDE_RANGE_PERCENT,
    RAPID_OVERRIDE_25,
    RAPID_OVERRIDE_50,
    RAPID_OVERRIDE_RESET,
    SPINDLE_OVERRIDE_MINUS_1,
    SPINDLE_OVERRIDE_MINUS_10,
    SPINDLE_OVERRIDE_PLUS_1,
    SPINDLE_OVERRIDE_PLUS_10,
    SPINDLE_OVERRIDE_RESET,
    MachineState,
    Offsets,
    Options,
    ParserState,
    Setting,
    Status,
    Version,
    format_offsets,
    format_options,
    format_parser_state,
    format_setting,
    format_status,
    format_version,
)
from fabkit.errors import GCodeError, InvalidInputError
from fabkit.gcode import codes
from fabkit.gcode.interpreter import Interpreter
from fabkit.gcode.machine import Machine, machine_space
from fabkit.gcode.parser import parse_line
from fabkit.gcode.planner import plan
from fabkit.gcode.program import (
    ARC,
    DWELL,
    LINEAR,
    PROBE,
    RAPID,
    Kinematics,
    Motion,
    g_name,
)
from fabkit.gcode.verify import arc_points

__all__ = [
    "BANNER",
    "DEFAULT_SETTINGS",
    "PLANNER_BLOCKS",
    "RX_BUFFER_BYTES",
    "Faults",
    "VirtualGrbl",
]

log = logging.getLogger(__name__)

RX_BUFFER_BYTES = 128  # grbl/config.h RX_BUFFER_SIZE (default build)
PLANNER_BLOCKS = 15  # grbl/planner.h BLOCK_BUFFER_SIZE 16, one kept free
BANNER = "\r\nGrbl 1.1h ['$' for help]\r\n"
VERSION = "1.1h.fabkit"
UNLOCK_HINT = "[MSG:'$H'|'$X' to unlock]"
CRITICAL_MESSAGE = "[MSG:Reset to continue]"
CRITICAL_ALARMS = frozenset({1, 2})
"""Hard and soft limit: GRBL then answers only status reports until a soft reset."""

RT_STATUS, RT_HOLD, RT_RESUME, RT_RESET = 0x3F, 0x21, 0x7E, 0x18  # ? ! ~ ctrl-x
RT_DOOR = 0x84  # safety door
RT_JOG_CANCEL = 0x85
HOLD_DECEL_S = 0.05
"""Time (before the speed multiplier) a feed hold takes to stop: Hold:1, then Hold:0."""
POLL_S = 0.02
"""The worker thread looks at the clock at least this often."""
SOFT_LIMIT_TOL_MM = 1e-6
REPORT_WCO_EVERY = 10
"""A status report carries WCO every this many reports (GRBL: 10 busy, 30 idle)."""
_FEED_STEPS = {
    FEED_OVERRIDE_PLUS_10: 10,
    FEED_OVERRIDE_MINUS_10: -10,
    FEED_OVERRIDE_PLUS_1: 1,
    FEED_OVERRIDE_MINUS_1: -1,
}
_SPINDLE_STEPS = {
    SPINDLE_OVERRIDE_PLUS_10: 10,
    SPINDLE_OVERRIDE_MINUS_10: -10,
    SPINDLE_OVERRIDE_PLUS_1: 1,
    SPINDLE_OVERRIDE_MINUS_1: -1,
}
_RAPID_LEVELS = {
    RAPID_OVERRIDE_RESET: 100,
    RAPID_OVERRIDE_50: 50,
    RAPID_OVERRIDE_25: 25,
}

ALARM_SOFT_LIMIT = 2
ALARM_RESET_IN_MOTION = 3
ALARM_PROBE_INITIAL = 4
_PROBE_TOL_MM = 1e-6
"""The tip within this of the plate's top is on it."""
ALARM_PROBE_FAIL = 5
_PROBE_TOWARD = frozenset({382, 383})
"""G38.2 and G38.3 move until the probe input comes on; G38.4 and G38.5 until it goes off."""
_PROBE_MUST = frozenset({382, 384})
"""G38.2 and G38.4 raise ALARM:5 when they reach their end without the change."""
ERROR_BAD_SYSTEM_COMMAND = 3
ERROR_SETTING_DISABLED = 5
ERROR_STEP_PULSE_MIN = 6
ERROR_NOT_IDLE = 8
ERROR_SOFT_LIMIT_SETTING = 10
ERROR_TRAVEL_EXCEEDED = 15
ERROR_INVALID_JOG = 16
MM_PER_INCH = 25.4

DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0,
    10: 3, 11: 0.010, 12: 0.002, 13: 0,
    20: 1, 21: 0, 22: 1, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0,
    30: 1000, 31: 0, 32: 0,
    100: 250.0, 101: 250.0, 102: 250.0,
    110: 500.0, 111: 500.0, 112: 500.0,
    120: 10.0, 121: 10.0, 122: 10.0,
    130: 200.0, 131: 200.0, 132: 200.0,
}  # fmt: skip
"""GRBL 1.1's settings and the values ``$$`` shows where the machine profile gives none.

GRBL's build defaults, except three: ``$10=3`` (MPos and Bf; GRBL's default 1 leaves
Bf out, and senders here count on it), ``$20=1`` and ``$22=1`` (soft limits and
homing on; GRBL ships them off, but a profile with a travel describes a homed machine,
and with them off every pre-flight would say so).
"""
_INTEGER_SETTINGS = frozenset({0, 1, 2, 3, 10, 23, 26})
"""Settings GRBL keeps as whole numbers (a written fraction is cut off)."""
_SWITCH_SETTINGS = frozenset({4, 5, 6, 13, 20, 21, 22, 32})
"""Settings GRBL keeps as an on/off flag: any non-zero whole part is 1."""
JOG_WORDS = frozenset("XYZF")
JOG_G = frozenset({200, 210, 900, 910, 530})
"""The only G-codes a jog may carry: G20/G21, G90/G91, G53."""
_SYNC_G = frozenset({40, 100, 281, 301, 920, 921, 431, 490})
_FLOW_M = frozenset({0, 2, 30})


@dataclass(frozen=True, kw_only=True)
class Faults:
    """Misbehaviour to inject, by 1-based number of the received line (None: never).

    Attributes
    ----------
    alarm_at_line : int or None
        When this line arrives, raise ``ALARM:{alarm_code}`` instead of running it
        (buffers flushed, machine locked until ``$X`` or ``$H``).
    alarm_code : int
        The alarm number for ``alarm_at_line`` (1, hard limit, by default).
    disconnect_after : int or None
        Answer this many lines; when the next one arrives, close the pty master
        without answering it (the port reports an error).
    drop_reply_at : int or None
        Run this line but send no reply to it.
    double_replies : frozenset of int
        Run these lines and send each reply twice (an ``ok`` doubled by noise).
    garble_reply_at : int or None
        Run this line but corrupt its reply (first character replaced by ``#``).
    silent_alarm_at : int or None
        As ``alarm_at_line``, but the ``ALARM:`` line is lost on the way: only the
        status reports say Alarm.
    stuck_run_after : int or None
        From this line on, report Run for ever, whatever runs (a controller that
        never settles).
    error_on_block : str or None
        Answer ``error:{error_code}`` to the first line received as this block
        (spaces dropped, upper case, as senders send it) and do not run it: a
        controller that refuses what the dry run took (a build with other limits).
        The lines after it run as GRBL's would, from wherever the tool is.
    error_code : int
        The error number for ``error_on_block`` (33, an arc's target, by default).
    door_at_line : int or None
        Once this line has run, the safety door opens (as its switch, or the 0x84
        real-time byte, would): a hold reported as ``Door:2`` while stopping, then
        ``Door:1`` until :meth:`VirtualGrbl.close_door`, then ``Door:0``; cycle start
        resumes only once the door is closed.
    check_exit_resets : bool
        Leaving check mode soft-resets the controller (GRBL 1.1, with a banner);
        False leaves it without a reset, as some forks do.
    """

    alarm_at_line: int | None = None
    alarm_code: int = 1
    disconnect_after: int | None = None
    drop_reply_at: int | None = None
    garble_reply_at: int | None = None
    double_replies: frozenset[int] = frozenset()
    silent_alarm_at: int | None = None
    stuck_run_after: int | None = None
    error_on_block: str | None = None
    error_code: int = 33
    door_at_line: int | None = None
    check_exit_resets: bool = True


@dataclass(eq=False)
class _Segment:
    """One planner block: where it goes, how long it takes (s, already scaled).

    ``motion`` is the block as a motion of its own (an arc's chord as a straight
    feed move), for planning it again when later blocks arrive.
    """

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    duration_s: float
    feed_mm_min: float
    job: _Job
    motion: Motion
    elapsed_s: float = 0.0


def _straight(motion: Motion, start, end) -> Motion:
    """``motion``'s planned block from ``start`` to ``end`` as a motion of its own."""
    if motion.kind == ARC:
        return dataclasses.replace(
            motion, kind=LINEAR, start=start, end=end, centre=None, turns=0
        )
    if motion.start == start and motion.end == end:
        return motion
    return dataclasses.replace(motion, start=start, end=end)


@dataclass(eq=False)
class _Job:
    """A received line on its way through the planner."""

    text: str
    number: int
    motions: list[Motion]
    segments: collections.deque = field(default_factory=collections.deque)
    sync_before: bool = False
    sync_after: bool = False
    pause: bool = False
    """M0: once the planner is empty, hold until cycle start, then ack."""
    probe_must_touch: bool = False
    """G38.2 / G38.4 that will reach its end without the change: ALARM:5 there."""
    probe_result: tuple[tuple[float, float, float], bool] | None = None
    """Where a probe cycle stops and whether it found the change: reported before
    the ok."""
    alarm: int | None = None
    """An alarm to raise once the planner is empty, instead of running the line."""
    failed: bool = False
    """The line ran into an alarm (a probe that reached its end): it gets no ok."""
    paused: bool = False
    queued: int = 0
    done: int = 0
    apply: Callable[[], None] | None = None
    """A callable run when the line takes effect (after its sync)."""
    jog: bool = False
    """A ``$J=`` line: the state is Jog while it moves, a jog cancel drops it."""


def _speed_multiplier(speed: str | float) -> float:
    if speed == "instant":
        return math.inf
    if speed == "realtime":
        return 1.0
    if isinstance(speed, str | bool):
        raise InvalidInputError(
            f"VirtualGrbl speed = {speed!r}: expected 'instant', 'realtime' or a "
            "number > 0 (a multiplier of real time)"
        )
    value = float(speed)
    if not value > 0:
        raise InvalidInputError(
            f"VirtualGrbl speed = {speed!r}: expected a multiplier > 0"
        )
    return value


class VirtualGrbl:
    """A GRBL 1.1 controller simulated on a pseudo terminal.

    Parameters
    ----------
    machine : Machine
        The machine profile: its ``grbl_settings()`` are the initial ``$$`` (over
        :data:`DEFAULT_SETTINGS`), its travel the soft limits, its G54 origin the
        initial work offset.
    speed : {"instant", "realtime"} or float, optional
        How fast blocks execute: at once, in their planned time, or that many
        times faster than real time (0.1 is ten times slower).
    baud : int or None, optional
        Limit the bytes taken from the port to ``baud / 10`` per second, like a
        UART; None reads as fast as the pty delivers.
    faults : Faults or mapping, optional
        Misbehaviour to inject (see :class:`Faults`).
    homing_lock : bool, optional
        Come up in Alarm when homing is on (``$22=1``), as GRBL built with its
        power-up homing lock does (an Arduino also resets when the port is opened):
        locked until ``$H`` or ``$X``.
    stock_mm : float, optional
        The stock's thickness on the spoilboard: G54's Z comes up that far above
        the profile's work origin, on the stock's top, where an operator zeroes it
        for fabkit's programs (0: on the spoilboard, the profile's own).
    touch_plate_mm : float or None, optional
        A touch plate this thick on the stock's top, under the whole travel, wired
        to the probe input (see the module docstring); None: the probe input never
        comes on, so G38.2 and G38.4 end in ALARM:5.

    Attributes
    ----------
    port : str
        The slave device (``/dev/pts/N``) to open with pyserial.
    received : list of str
        Every line received, as received (without its terminator).
    executed : list of (str, list of Motion)
        Every line whose motions finished executing, in order.
    overflows : int
        How many times bytes arrived while the receive buffer was full.
    dropped_bytes : int
        How many bytes were dropped because of that.

    Examples
    --------
    >>> from fabkit.gcode.machine import load_machine
    >>> with VirtualGrbl(load_machine("desktop-router-300")) as grbl:
    ...     grbl.port.startswith("/dev/")
    True
    """

    def __init__(
        self,
        machine: Machine,
        *,
        speed: str | float = "instant",
        baud: int | None = None,
        faults: Faults | Mapping[str, int] | None = None,
        homing_lock: bool = False,
        stock_mm: float = 0.0,
        touch_plate_mm: float | None = None,
        rx_buffer_bytes: int | None = None,
        planner_blocks: int | None = None,
    ) -> None:
        self.machine = machine
        # GRBL's 128 bytes and 15 blocks unless told otherwise (``virtual-grbl``
        # passes the profile's: a grblHAL board's 1024 and 35 would otherwise fail
        # its own pre-flight against the rehearsal)
        self.rx_bytes = int(
            RX_BUFFER_BYTES if rx_buffer_bytes is None else rx_buffer_bytes
        )
        self.planner_blocks = int(
            PLANNER_BLOCKS if planner_blocks is None else planner_blocks
        )
        self.homing_lock = bool(homing_lock)
        self.multiplier = _speed_multiplier(speed)
        if baud is not None and not (isinstance(baud, int) and baud > 0):
            raise InvalidInputError(f"VirtualGrbl baud = {baud!r}: expected an int > 0")
        self.baud = baud
        if faults is None:
            faults = Faults()
        elif not isinstance(faults, Faults):
            known = {f.name for f in fields(Faults)}
            if unknown := sorted(set(faults) - known):
                raise InvalidInputError(
                    f"VirtualGrbl faults: {unknown} are not known; expected some of "
                    f"{sorted(known)}"
                )
            faults = Faults(**faults)
        self.faults = faults
        self.settings: dict[int, float] = {
            key: float(value)
            for key, value in {**DEFAULT_SETTINGS, **machine.grbl_settings()}.items()
        }
        self.received: list[str] = []
        self.resets = 0  # soft resets (Ctrl-X) received
        self.overrides = (100, 100, 100)  # feed, rapid, spindle, percent
        self._overrides_changed = False  # the next report carries Ov
        self._door: str | None = None  # the safety door: None, "open" or "closed"
        self.executed: list[tuple[str, list[Motion]]] = []
        self.overflows = 0
        self.dropped_bytes = 0
        self.failure: BaseException | None = None

        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        fcntl.ioctl(self._master, termios.TIOCPKT, struct.pack("i", 1))
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

        self._rx = bytearray()  # GRBL's serial receive buffer
        self._line = bytearray()  # GRBL's line buffer
        self._overflowing = False
        self._pending: _Job | None = None
        self._queue: collections.deque[_Segment] = collections.deque()
        self._pos = (0.0, 0.0, 0.0)  # machine position at the end of the last block
        self._alarm = False
        self._critical = False
        self._check = False
        self._hold = False
        self._hold_done_at = 0.0
        self._fresh = True  # no line since the banner: a port flush means "connect"
        self._tick = time.monotonic()
        self._credit = 0.0
        self._credit_tick = time.monotonic()
        if not (isinstance(stock_mm, int | float) and 0 <= stock_mm < 1000):
            raise InvalidInputError(
                f"VirtualGrbl stock_mm = {stock_mm!r}: expected a thickness in mm, >= 0"
            )
        x, y, z = machine.work_origin_mm
        self._wcs = {540: (x, y, z + float(stock_mm))}
        if touch_plate_mm is not None and not (
            isinstance(touch_plate_mm, int | float)
            and not isinstance(touch_plate_mm, bool)
            and 0 <= touch_plate_mm < 1000
        ):
            raise InvalidInputError(
                f"VirtualGrbl touch_plate_mm = {touch_plate_mm!r}: expected a "
                "thickness in mm, >= 0, or None for no plate"
            )
        # machine Z of the plate's top: the probe input is on at or below it
        self._contact_z = (
            None
            if touch_plate_mm is None
            else z + float(stock_mm) + float(touch_plate_mm)
        )
        self._prb: tuple[tuple[float, float, float], bool] = ((0.0, 0.0, 0.0), False)
        self._g28 = (0.0, 0.0, 0.0)
        self._g30 = (0.0, 0.0, 0.0)
        self._reports = 0
        self._reported_wco: tuple[float, ...] | None = None
        self._new_interpreter()

    # ----------------------------------------------------------- lifecycle

    def start(self) -> VirtualGrbl:
        """Start answering on the port (writes the banner); returns ``self``."""
        if self._thread is not None:
            return self
        self._write(BANNER)
        if self.homing_lock and self.settings.get(22):
            self._alarm = True
            self._write(UNLOCK_HINT + "\r\n")
        self._thread = threading.Thread(
            target=self._run, name=f"virtual-grbl {self.port}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the worker thread and close the pty (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning(
                    "virtual GRBL on %s did not stop in %g s", self.port, timeout
                )
        self._close_master()
        if self._slave >= 0:
            with contextlib.suppress(OSError):
                os.close(self._slave)
            self._slave = -1

    def __enter__(self) -> VirtualGrbl:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def state(self) -> str:
        """The state as ``?`` reports it: Idle, Run, Hold:0, Hold:1, Alarm, Check."""
        return self._state(time.monotonic())

    @property
    def position_mm(self) -> tuple[float, float, float]:
        """The machine position now, mm (MPos)."""
        return self._position()

    # ------------------------------------------------------------- the loop

    def _run(self) -> None:
        try:
            while not self._stop.is_set() and not self._closed:
                if self.baud is not None and self._refill() < 1.0:
                    # a UART delivers a byte every 10 bit times: wait for the next
                    self._stop.wait(min(10.0 / self.baud, POLL_S))
                    ready = False
                else:
                    idle = (
                        self.baud is not None
                        and not select.select([self._master], [], [], 0)[0]
                    )
                    timeout = self._wait_s()
                    ready = bool(select.select([self._master], [], [], timeout)[0])
                    if idle:
                        # a serial line banks nothing while it is idle: bytes
                        # written now arrive at its pace from now on
                        self._credit, self._credit_tick = 0.0, time.monotonic()
                self._advance(time.monotonic())
                if ready and not self._closed:
                    self._read()
                self._process()
        except Exception as err:  # the thread must say why it died
            self.failure = err
            log.exception("virtual GRBL on %s stopped", self.port)

    def _refill(self) -> float:
        """Add the bytes the baud rate allows since the last call; the allowance."""
        now = time.monotonic()
        assert self.baud is not None
        self._credit = min(
            self._credit + (now - self._credit_tick) * self.baud / 10.0,
            float(self.rx_bytes),
        )
        self._credit_tick = now
        return self._credit

    def _wait_s(self) -> float:
        wait = POLL_S
        if self._queue and not self._hold:
            head = self._queue[0]
            left = (head.duration_s - head.elapsed_s) / self._rate(head)
            wait = min(wait, max(left, 0.0))
        return wait

    def _read(self) -> None:
        size = 4096
        if self.baud is not None:
            size = int(self._credit)
            if size < 1:
                return
        try:
            data = os.read(self._master, size + 1)
        except BlockingIOError:
            return
        except OSError:
            return  # no client on the slave side
        if not data:
            return
        if data[0] != termios.TIOCPKT_DATA:
            if data[0] & termios.TIOCPKT_FLUSHREAD and self._fresh:
                # the client flushed its input on opening the port; a real board
                # resets when the port opens (DTR), so it sees the banner anyway
                self._write(BANNER)
            return
        payload = data[1:]
        if self.baud is not None:
            self._credit -= len(payload)
        for byte in payload:
            self._byte(byte)
            self._process()

    def _byte(self, byte: int) -> None:
        if byte == RT_STATUS:
            self._write(self._status() + "\r\n")
        elif byte in (RT_HOLD, RT_RESUME) and self._critical:
            log.debug("virtual GRBL: 0x%02x ignored until a reset", byte)
        elif byte == RT_HOLD:
            self._feed_hold()
        elif byte == RT_RESUME:
            self._resume()
        elif byte == RT_RESET:
            self._soft_reset()
        elif byte == RT_DOOR:
            self._open_door()
        elif byte == RT_JOG_CANCEL:
            self._cancel_jog()
        elif bytes([byte]) in OVERRIDE_COMMANDS:
            self._override(bytes([byte]))
        elif byte >= 0x80:
            log.debug("virtual GRBL: extended real-time byte 0x%02x ignored", byte)
        elif len(self._rx) >= self.rx_bytes:
            self.dropped_bytes += 1
            if not self._overflowing:
                self._overflowing = True
                self.overflows += 1
                log.warning(
                    "virtual GRBL on %s: serial receive buffer full (%d bytes); "
                    "bytes dropped: the sender sent more than GRBL can hold",
                    self.port,
                    self.rx_bytes,
                )
        else:
            self._overflowing = False
            self._rx.append(byte)

    def _process(self) -> None:
        """Move bytes from the receive buffer into lines, as GRBL's main loop does."""
        while not self._closed and not self._critical:
            if self._pending is not None:
                if not self._feed_planner(self._pending):
                    return
                self._pending = None
            if not self._rx:
                return
            byte = self._rx.pop(0)
            if byte in (0x0A, 0x0D):
                text = self._line.decode("ascii", "replace")
                self._line.clear()
                self._line_in(text)
            else:
                self._line.append(byte)

    # ------------------------------------------------------------ execution

    def _override(self, command: bytes) -> None:
        """An override byte: the rates from now on (the time so far ran at the old)."""
        self._advance(time.monotonic())
        low, high = OVERRIDE_RANGE_PERCENT
        feed, rapid, spindle = self.overrides
        if command == FEED_OVERRIDE_RESET:
            feed = 100
        elif command in _FEED_STEPS:
            feed = min(max(feed + _FEED_STEPS[command], low), high)
        elif command in _RAPID_LEVELS:
            rapid = _RAPID_LEVELS[command]
        elif command == SPINDLE_OVERRIDE_RESET:
            spindle = 100
        elif command in _SPINDLE_STEPS:
            spindle = min(max(spindle + _SPINDLE_STEPS[command], low), high)
        if (feed, rapid, spindle) != self.overrides:
            self.overrides = (feed, rapid, spindle)
            self._overrides_changed = True

    def _rate(self, segment: _Segment) -> float:
        """How much faster than planned ``segment`` runs under the overrides."""
        kind = segment.motion.kind
        # GRBL: no override on jogs, nor (as built by default) on probe cycles
        if segment.job.jog or kind in (DWELL, PROBE):
            return 1.0
        return (self.overrides[1] if kind == RAPID else self.overrides[0]) / 100.0

    def _advance(self, now: float) -> None:
        dt = max(now - self._tick, 0.0)
        self._tick = now
        if self._hold:
            return
        while self._queue:
            head = self._queue[0]
            rate = self._rate(head)
            left = (head.duration_s - head.elapsed_s) / rate  # in real seconds
            if dt < left:
                head.elapsed_s += dt * rate
                return
            dt -= max(left, 0.0)
            self._queue.popleft()
            self._pos = head.end
            job = head.job
            job.done += 1
            if job.done == job.queued and not job.segments and job.motions:
                self.executed.append((job.text, job.motions))
                if job.probe_must_touch:  # no change: the probe reached its end
                    job.failed = True
                    self._prb = (head.end, False)  # GRBL clears it at the start
                    break
        else:
            return
        self._raise_alarm(ALARM_PROBE_FAIL)

    def _position(self) -> tuple[float, float, float]:
        try:
            head = self._queue[0]
        except IndexError:  # also read from other threads (position_mm)
            return self._pos
        f = head.elapsed_s / head.duration_s if head.duration_s > 0 else 0.0
        f = min(max(f, 0.0), 1.0)
        return tuple(a + (b - a) * f for a, b in zip(head.start, head.end, strict=True))

    def _feed_planner(self, job: _Job) -> bool:
        """Put ``job``'s blocks into the planner; True once it is acked."""
        if job.sync_before:
            if self._queue:
                return False
            job.sync_before = False
            if job.apply is not None:
                job.apply()
        if job.alarm is not None:  # a probe whose input is on (or off) already
            self._raise_alarm(job.alarm)
            return True
        while job.segments and len(self._queue) < self.planner_blocks:
            self._queue.append(job.segments.popleft())
            job.queued += 1
            self._advance(time.monotonic())
        if job.segments:
            return False
        if job.failed:  # a probe that found nothing: ALARM:5, no ok
            return True
        if job.sync_after and self._queue:
            return False
        if job.pause:  # the planner is empty (M0 syncs first): hold until resumed
            if not job.paused:
                job.paused = True
                self._hold = True
                self._hold_done_at = time.monotonic()
                return False
            if self._hold:
                return False
        if job.probe_result is not None:  # the cycle is over: GRBL reports it
            self._prb = job.probe_result
            self._write(self._prb_report() + "\r\n")
        self._reply(job.number, "ok")
        return True

    def _segments(self, job: _Job) -> None:
        """Plan ``job``'s motions after the blocks already queued, as GRBL's planner does.

        GRBL plans across lines: a block's entry speed depends on the blocks before
        it, and every block already in the planner is re-planned when one arrives.
        The queued blocks and the new motions are planned together; the queued blocks
        other than the one executing get their new times, the new ones are appended.
        (The executing block keeps its time; the plan starts it from rest, so the
        blocks just behind it are planned a little slower than GRBL would run them.)
        """
        scale = 0.0 if math.isinf(self.multiplier) else 1.0 / self.multiplier
        queued = list(self._queue) if scale else []  # "instant": no time to share
        n = len(queued)
        result = plan([q.motion for q in queued] + job.motions, self._kinematics())
        seg = result.segments
        by_motion: dict[int, list[int]] = collections.defaultdict(list)
        for k, index in enumerate(seg.motion_indices.tolist()):
            by_motion[index].append(k)
        durations = seg.durations_s.tolist()
        for i in range(1, n):
            ks = by_motion.get(i)
            seconds = sum(durations[k] for k in ks) if ks else result.durations_s[i]
            queued[i].duration_s = float(seconds) * scale
        for i, motion in enumerate(job.motions):
            ks = by_motion.get(n + i)
            if not ks:  # a dwell, or a move of no length
                job.segments.append(
                    _Segment(
                        motion.end,
                        motion.end,
                        float(result.durations_s[n + i]) * scale,
                        0.0,
                        job,
                        motion,
                    )
                )
                continue
            for k in ks:
                start = tuple(seg.starts_mm[k].tolist())
                end = tuple(seg.ends_mm[k].tolist())
                job.segments.append(
                    _Segment(
                        start,
                        end,
                        durations[k] * scale,
                        float(seg.nominal_mm_s[k]) * 60.0,
                        job,
                        _straight(motion, start, end),
                    )
                )

    # --------------------------------------------------------------- lines

    def _line_in(self, text: str) -> None:
        self.received.append(text)
        self._fresh = False
        number = len(self.received)
        faults = self.faults
        if faults.disconnect_after is not None and number > faults.disconnect_after:
            log.info("virtual GRBL on %s: disconnecting (fault)", self.port)
            self._close_master()
        elif faults.alarm_at_line == number:
            self._raise_alarm(faults.alarm_code)
        elif faults.silent_alarm_at == number:
            self._raise_alarm(faults.alarm_code, quiet=True)
        elif faults.error_on_block == "".join(text.split()).upper() and not any(
            faults.error_on_block == "".join(t.split()).upper()
            for t in self.received[:-1]
        ):
            log.info("virtual GRBL: line %d refused (fault)", number)
            self._reply(number, f"error:{faults.error_code}")
        else:
            job = self._handle(text, number)
            if job is not None and not self._feed_planner(job):
                self._pending = job
            if faults.door_at_line == number:
                self._open_door()

    def _handle(self, text: str, number: int) -> _Job | None:
        """Run one line; a job that still has to reach the planner, or None."""
        squeezed = "".join(text.split()).upper()
        if squeezed.startswith("$"):
            return self._system(squeezed, text, number)
        # GRBL locks G-code out in Alarm and while a jog runs (jogs only), before it
        # parses the line: only an overlong line (its reader) or an empty one (ok)
        # is answered otherwise
        locked = self._alarm or self._jogging()
        try:
            block = parse_line(text, number)
        except GCodeError as err:
            passed = not locked or err.code == codes.LINE_OVERFLOW
            self._reply(number, f"error:{err.code if passed else codes.SYSTEM_GC_LOCK}")
            return None
        if not (block.g or block.m or block.words):
            return _Job(text, number, [])  # empty or comment: ok, for syncing
        if locked:
            self._reply(number, f"error:{codes.SYSTEM_GC_LOCK}")
            return None
        it = self._interpreter
        before = it.modal
        try:
            motions = it.execute(block)
        except GCodeError as err:
            self._reply(number, f"error:{err.code}")
            return None
        # soft limits ($20) off: GRBL runs the move, into the end stops if need be
        for motion in motions if self.settings.get(20) else ():
            # GRBL checks every segment an arc is cut into, not only its end: an arc
            # may bulge out of the travel between two ends inside it (its chords
            # lie up to $12 inside the curve, the points here as far outside)
            slack, points = SOFT_LIMIT_TOL_MM, (motion.end,)
            if motion.kind == ARC and motion.centre is not None:
                tolerance = self._arc_tolerance_mm
                slack += tolerance
                points = arc_points(motion, tolerance)[1:]
            if self._beyond_travel(points, slack):
                log.warning(
                    "virtual GRBL: line %d %r goes to %s, outside the travel: ALARM:2",
                    number,
                    text,
                    motion.end,
                )
                self._raise_alarm(ALARM_SOFT_LIMIT)
                return None
        if self._check:
            return _Job(text, number, [])
        after = it.modal
        sync = (
            bool(_SYNC_G.intersection(block.g))
            or bool(_FLOW_M.intersection(block.m))
            or before.spindle != after.spindle
            or before.coolant != after.coolant
            or before.coord_system != after.coord_system
            or (
                not self._laser
                and after.spindle != 5
                and before.spindle_speed != after.spindle_speed
            )
            or any(m.sync_before for m in motions)
        )
        probe = [m for m in motions if m.kind == PROBE]
        result, alarm = None, None
        if probe:
            motion = probe[0]
            toward = bool(_PROBE_TOWARD.intersection(block.g))
            if self._probe_on(motion.start) == toward:
                motions, alarm = [], ALARM_PROBE_INITIAL  # it does not move
            else:
                point = self._probe_stop(motion, toward)
                if point is None:
                    result = (motion.end, False)
                else:
                    motions = [dataclasses.replace(motion, end=point)]
                    it.move_to(point)
                    result = (point, True)
        job = _Job(
            text,
            number,
            motions,
            sync_before=sync,
            # GRBL answers a dwell, and a probe, only once it has run
            sync_after=bool({40, 382, 383, 384, 385}.intersection(block.g)),
            pause=0 in block.m,
            probe_must_touch=bool(
                result and not result[1] and _PROBE_MUST.intersection(block.g)
            ),
            probe_result=result,
            alarm=alarm,
        )
        if motions:
            self._segments(job)
        return job

    def _probe_on(self, point: Sequence[float]) -> bool:
        """Whether the probe input is on with the tool's tip at ``point`` (machine)."""
        return (
            self._contact_z is not None and point[2] <= self._contact_z + _PROBE_TOL_MM
        )

    def _probe_stop(self, motion: Motion, toward: bool) -> tuple[float, ...] | None:
        """Where a probe move's input changes (onto the plate or off it), or None.

        The move is straight; the input changes where its Z first crosses the
        plate's top, going down toward it, up away from it.
        """
        top = self._contact_z
        z0, end = motion.start[2], motion.end
        if top is None or (end[2] > top if toward else end[2] <= top):
            return None
        if toward:
            t = (z0 - top) / (z0 - end[2])
        else:
            t = 0.0 if z0 >= top else (top - z0) / (end[2] - z0)
        t = min(max(t, 0.0), 1.0)
        return tuple(a + (b - a) * t for a, b in zip(motion.start, end, strict=True))

    def _system(self, cmd: str, text: str, number: int) -> _Job | None:
        """A ``$`` line (``cmd``: without spaces, upper case), as GRBL's system.c.

        Which commands a state allows is GRBL's: printing the settings takes too long
        for a running cycle, EEPROM writes and homing want the machine at rest (Idle,
        or Alarm where one may set up or home), and nothing but a jog may join a jog.
        """
        reply = self._reply
        state = self._state(time.monotonic()).partition(":")[0]
        at_rest = state in ("Idle", "Alarm")
        if cmd == "$":
            self._write(
                "[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? "
                "ctrl-x]\r\n"
            )
        elif cmd.startswith("$J"):
            if state not in ("Idle", "Jog"):
                reply(number, f"error:{ERROR_NOT_IDLE}")
                return None
            if not cmd.startswith("$J="):
                reply(number, f"error:{ERROR_BAD_SYSTEM_COMMAND}")
                return None
            return self._jog(text, number)
        elif cmd[:2] in ("$$", "$G", "$C", "$X") and len(cmd) > 2:
            reply(number, f"error:{ERROR_BAD_SYSTEM_COMMAND}")
            return None
        elif cmd == "$$":
            if state in ("Run", "Hold"):
                reply(number, f"error:{ERROR_NOT_IDLE}")
                return None
            for key in sorted(self.settings):
                self._write(format_setting(Setting(key, self.settings[key])) + "\r\n")
        elif cmd == "$G":
            self._write(self._gc_report() + "\r\n")
        elif cmd == "$X":
            if self._alarm:  # elsewhere $X does nothing, and says ok
                self._alarm = False
                self._write("[MSG:Caution: Unlocked]\r\n")
        elif cmd == "$C":
            if self._check:
                self._write("[MSG:Disabled]\r\n")
                reply(number, "ok")
                if self.faults.check_exit_resets:
                    self._soft_reset()
                else:
                    self._check = False
                return None
            if state != "Idle":  # not from Alarm either: check mode starts clean
                reply(number, f"error:{ERROR_NOT_IDLE}")
                return None
            self._check = True
            self._write("[MSG:Enabled]\r\n")
        elif not at_rest:
            reply(number, f"error:{ERROR_NOT_IDLE}")
            return None
        elif cmd == "$#":
            self._write(self._offsets_report())
        elif cmd == "$I":
            self._write(
                format_version(Version(VERSION))
                + "\r\n"
                + format_options(Options("V", self.planner_blocks, self.rx_bytes))
                + "\r\n"
            )
        elif cmd == "$N":
            self._write("$N0=\r\n$N1=\r\n")
        elif cmd == "$H":
            if not self.settings.get(22):
                reply(number, f"error:{ERROR_SETTING_DISABLED}")
                return None
            self._alarm = False
            self._pos = (0.0, 0.0, 0.0)
            self._new_interpreter()
        elif "=" in cmd and cmd[1:].split("=", 1)[0].isdigit():
            key_text, value_text = cmd[1:].split("=", 1)
            try:
                value = float(value_text)
            except ValueError:
                reply(number, f"error:{codes.BAD_NUMBER_FORMAT}")
                return None
            if not math.isfinite(value) or value < 0:
                reply(number, f"error:{codes.NEGATIVE_VALUE}")
                return None
            if (code := self._store_setting(int(key_text), value)) is not None:
                reply(number, f"error:{code}")
                return None
        else:
            reply(number, f"error:{ERROR_BAD_SYSTEM_COMMAND}")
            return None
        reply(number, "ok")
        return None

    def _store_setting(self, key: int, value: float) -> int | None:
        """Write ``$key=value`` as GRBL checks it; the error number, or None if stored."""
        if key not in DEFAULT_SETTINGS:
            return ERROR_BAD_SYSTEM_COMMAND
        whole = math.trunc(value)
        if key in _SWITCH_SETTINGS:
            value = 1.0 if whole else 0.0
        elif key in _INTEGER_SETTINGS:
            value = float(whole)
        if key == 0 and value < 3:  # GRBL's shortest step pulse, microseconds
            return ERROR_STEP_PULSE_MIN
        if key == 20 and value and not self.settings.get(22):
            # soft limits count from machine zero, which only homing finds
            return ERROR_SOFT_LIMIT_SETTING
        self.settings[key] = value
        if key == 22 and not value:
            self.settings[20] = 0.0  # GRBL turns soft limits off with homing
        elif key == 32:
            self._laser = value != 0
        elif key == 13:
            self._reported_wco = None  # GRBL sends WCO, in the new unit, at once
        return None

    def _jog(self, text: str, number: int) -> _Job | None:
        """A ``$J=`` line (the state is Idle or Jog): queue its move, or refuse it.

        GRBL runs a jog as a G1 at F from where the parser is (the end of the jogs
        queued before it), in the parser's units and distance mode unless the line
        sets its own, and keeps none of those modes afterwards.
        """
        try:
            block = parse_line(text[text.index("=") + 1 :], number)
        except GCodeError as err:
            self._reply(number, f"error:{err.code}")
            return None
        letters = [letter for letter, _ in block.words]
        if "F" not in letters:
            self._reply(number, f"error:{codes.UNDEFINED_FEED_RATE}")
            return None
        axes = {letter: value for letter, value in block.words if letter in "XYZ"}
        if (
            block.m
            or not JOG_G.issuperset(block.g)
            or not JOG_WORDS.issuperset(letters)
            or not axes
        ):
            self._reply(number, f"error:{ERROR_INVALID_JOG}")
            return None
        feed = dict(block.words)["F"]
        if feed <= 0:
            self._reply(number, f"error:{codes.UNDEFINED_FEED_RATE}")
            return None
        it = self._interpreter
        modal = it.modal
        inch = 200 in block.g or (210 not in block.g and modal.units == 200)
        absolute = 900 in block.g or (910 not in block.g and modal.distance == 900)
        scale = MM_PER_INCH if inch else 1.0
        start = it.machine_position
        offset = tuple(
            m - w for m, w in zip(start, it.work_position, strict=True)
        )  # WCO: the active system's zero plus G92 plus the tool length on Z
        target = list(start)
        for axis, letter in enumerate("XYZ"):
            if letter not in axes:
                continue
            value = axes[letter] * scale
            if 530 in block.g:  # machine coordinates, G91 or not
                target[axis] = value
            elif absolute:
                target[axis] = value + offset[axis]
            else:
                target[axis] = start[axis] + value
        end = (target[0], target[1], target[2])
        if self.settings.get(20) and self._beyond_travel((end,), SOFT_LIMIT_TOL_MM):
            # a jog past the travel is refused, not an alarm: nothing moved yet
            self._reply(number, f"error:{ERROR_TRAVEL_EXCEEDED}")
            return None
        self._interpreter.move_to(end)
        if end == start:
            return _Job(text, number, [])
        # the spindle and coolant keep running as the parser has them
        motion = Motion(
            line=number,
            kind=LINEAR,
            start=start,
            end=end,
            feed_mm_min=feed * scale,
            spindle=0 if modal.spindle == 5 else modal.spindle,
            power=modal.spindle_speed if modal.spindle != 5 else 0.0,
            laser=self._laser,
            flood=modal.coolant == 8,
        )
        job = _Job(text, number, [motion], jog=True)
        self._segments(job)
        return job

    # ------------------------------------------------------ states, reports

    def _state(self, now: float) -> str:
        if self._alarm:
            return "Alarm"
        if self._check:
            return "Check"
        if self._hold and self._door is not None:
            if self._door == "closed":
                return "Door:0"
            return "Door:1" if now >= self._hold_done_at else "Door:2"
        if self._hold:
            return "Hold:0" if now >= self._hold_done_at else "Hold:1"
        if self._jogging():
            return "Jog"
        stuck = self.faults.stuck_run_after
        if stuck is not None and len(self.received) >= stuck:
            return "Run"
        # GRBL empties its planner before a G4 and reports Idle while it dwells
        dwelling = len(self._queue) == 1 and self._queue[0].motion.kind == DWELL
        return "Run" if self._queue and not dwelling else "Idle"

    def _status(self) -> str:
        now = time.monotonic()
        self._advance(now)
        feed = 0.0
        if self._queue and not self._hold:
            feed = self._queue[0].feed_mm_min * self._rate(self._queue[0])
        # the speed the spindle runs at (GRBL's sys.spindle_speed): 0 once M5 ran
        if self._queue:
            running = self._queue[0].motion
            speed = running.power if running.spindle else 0.0
        else:
            modal = self._interpreter.modal
            speed = modal.spindle_speed if modal.spindle != 5 else 0.0
        if speed > 0:  # the spindle override, within $30
            speed = min(
                speed * self.overrides[2] / 100.0, self.settings.get(30, math.inf)
            )
        blocks = self.planner_blocks - len(self._queue)
        free = self.rx_bytes - len(self._rx)
        state, _, sub = self._state(now).partition(":")
        # GRBL adds WCO (and, between those, Ov) to every few reports, and at once
        # when the work offset changes; senders keep the last one they saw
        st = self._interpreter.state
        wco = tuple(
            m - w for m, w in zip(st.machine_position, st.work_position, strict=True)
        )
        self._reports += 1
        send_wco = wco != self._reported_wco or self._reports % REPORT_WCO_EVERY == 0
        if send_wco:
            self._reported_wco = wco
        send_ov = self._overrides_changed or (
            not send_wco and self._reports % REPORT_WCO_EVERY == 1
        )
        if send_ov:
            self._overrides_changed = False
        accessories = "".join(
            letter
            for letter, on in (
                ("S", self._interpreter.modal.spindle == 3),
                ("C", self._interpreter.modal.spindle == 4),
                ("F", self._interpreter.modal.coolant == 8),
                ("M", self._interpreter.modal.coolant == 7),
            )
            if on
        )
        # $10 bit 0: MPos (set) or WPos = MPos - WCO (clear); bit 1: buffer data
        mask = int(self.settings.get(10, 3))
        mpos = self._position()
        wpos = tuple(m - c for m, c in zip(mpos, wco, strict=True))
        unit = self._report_unit
        # $13: GRBL reports rates in inch/min to one decimal, mm/min as whole numbers
        feed = round(feed / unit, 1) if unit != 1.0 else round(feed)
        return format_status(
            Status(
                state=MachineState(state),
                sub_state=int(sub) if sub else None,
                mpos=self._in_report_units(mpos) if mask & 1 else None,
                wpos=None if mask & 1 else self._in_report_units(wpos),
                feed=feed,
                spindle=round(speed),
                buffer_blocks=blocks if mask & 2 else None,
                buffer_bytes=free if mask & 2 else None,
                wco=self._in_report_units(wco) if send_wco else None,
                overrides=self.overrides if send_ov else None,
                accessories=(accessories or None) if send_ov else None,
            ),
            decimals=self._report_decimals,
        )

    @property
    def _report_unit(self) -> float:
        """The mm in one reported unit: 25.4 with ``$13=1`` (report inches), else 1."""
        return MM_PER_INCH if self.settings.get(13) else 1.0

    @property
    def _report_decimals(self) -> int:
        """GRBL's decimals for a reported position: 4 for inches, 3 for mm."""
        return 4 if self.settings.get(13) else 3

    def _in_report_units(self, values) -> tuple[float, ...]:
        unit = self._report_unit
        return tuple(v / unit for v in values)

    def _gc_report(self) -> str:
        m = self._interpreter.modal
        words = [
            g_name(m.motion),
            g_name(m.coord_system),
            g_name(m.plane),
            g_name(m.units),
            g_name(m.distance),
            g_name(m.feed_mode),
            f"M{m.spindle}",
            f"M{m.coolant}",
            f"T{m.tool}",
            self._gc_feed(m.feed_rate),
            f"S{m.spindle_speed:g}",
        ]
        return format_parser_state(ParserState(tuple(words)))

    def _gc_feed(self, feed_mm_min: float) -> str:
        """``$G``'s F word: mm/min, or inch/min to one decimal with ``$13=1``."""
        if self.settings.get(13) and self._interpreter.modal.feed_mode == 940:
            return f"F{round(feed_mm_min / MM_PER_INCH, 1):g}"
        return f"F{feed_mm_min:g}"

    def _offsets_report(self) -> str:
        st = self._interpreter.state
        units = self._in_report_units
        found = [
            Offsets(g_name(code), units(offset))
            for code, offset in sorted(st.work_offsets.items())
        ]
        found += [
            Offsets("G28", units(st.g28_position)),
            Offsets("G30", units(st.g30_position)),
            Offsets("G92", units(st.g92_offset)),
            Offsets("TLO", units((st.tool_length_offset,))),
        ]
        decimals = self._report_decimals
        lines = [format_offsets(o, decimals) for o in found] + [self._prb_report()]
        return "".join(line + "\r\n" for line in lines)

    def _prb_report(self) -> str:
        """``[PRB:x,y,z:ok]``: where the last probe cycle stopped, machine coordinates."""
        point, touched = self._prb
        found = Offsets("PRB", self._in_report_units(point), is_probe_ok=touched)
        return format_offsets(found, self._report_decimals)

    def _reply(self, number: int, reply: str) -> None:
        if self.faults.drop_reply_at == number:
            log.info("virtual GRBL: reply %r to line %d dropped (fault)", reply, number)
            return
        if self.faults.garble_reply_at == number:
            log.info("virtual GRBL: reply %r to line %d garbled (fault)", reply, number)
            reply = "#" + reply[1:]
        self._write(reply + "\r\n")
        if number in self.faults.double_replies:
            log.info("virtual GRBL: reply %r to line %d doubled (fault)", reply, number)
            self._write(reply + "\r\n")

    # ------------------------------------------------ holds, resets, alarms

    def _feed_hold(self) -> None:
        if self._alarm or self._check or self._hold:
            return
        if self._jogging():  # GRBL: a hold during a jog cancels the jog
            self._cancel_jog()
            return
        self._advance(time.monotonic())
        self._hold = True
        moving = bool(self._queue)
        decel = 0.0 if math.isinf(self.multiplier) else HOLD_DECEL_S / self.multiplier
        self._hold_done_at = time.monotonic() + (decel if moving else 0.0)

    def _resume(self) -> None:
        if self._door == "open":  # GRBL ignores cycle start until the door closes
            return
        if self._hold and time.monotonic() >= self._hold_done_at:
            self._hold = False
            self._door = None
            self._tick = time.monotonic()

    def _open_door(self) -> None:
        if self._alarm or self._check:
            return
        self._cancel_jog()  # a jog is dropped, then the door holds as from Idle
        self._feed_hold()
        self._door = "open"

    def _beyond_travel(self, points, slack: float) -> bool:
        """Whether any of ``points`` (machine mm) lies outside the travel by > slack."""
        low, high = self._bounds()
        return any(
            not (lo - slack <= v <= hi + slack)
            for point in points
            for lo, v, hi in zip(low, point, high, strict=True)
        )

    def _jogging(self) -> bool:
        """Whether a jog is in the planner or waiting for room there."""
        if self._queue:
            return self._queue[0].job.jog
        return self._pending is not None and self._pending.jog

    def _cancel_jog(self) -> None:
        """0x85: stop a jog where it is and drop the rest of it (nothing otherwise).

        GRBL decelerates, then empties its planner; here the stop is at once. A jog
        line still waiting for planner room is acked with nothing of it run, and the
        parser's position becomes the one the machine stopped at.
        """
        if not self._jogging():
            return
        self._advance(time.monotonic())
        self._pos = self._position()
        self._queue.clear()
        if self._pending is not None and self._pending.jog:
            self._pending.segments.clear()  # _process acks it next
        self._interpreter.move_to(self._pos)

    def close_door(self) -> None:
        """The safety door closes (its switch): ``Door:0``, cycle start may resume."""
        if self._door == "open":
            self._door = "closed"

    def _flush(self) -> None:
        """Empty every buffer; the machine stays where it is now."""
        self._advance(time.monotonic())
        self._pos = self._position()
        self._queue.clear()
        self._pending = None
        self._rx.clear()
        self._line.clear()
        self._hold = False
        self._door = None
        self._new_interpreter()

    def _soft_reset(self) -> None:
        self.resets += 1
        moving = bool(self._queue) and not (
            self._hold and time.monotonic() >= self._hold_done_at
        )
        self._flush()
        if self.overrides != (100, 100, 100):  # GRBL starts every session at 100 %
            self.overrides = (100, 100, 100)
            self._overrides_changed = True
        self._check = False
        self._critical = False
        if moving:
            self._alarm = True
            self._write(f"ALARM:{ALARM_RESET_IN_MOTION}\r\n")
        self._fresh = True
        self._write(BANNER)
        if self._alarm:
            self._write(UNLOCK_HINT + "\r\n")

    def _raise_alarm(self, code: int, *, quiet: bool = False) -> None:
        self._flush()
        self._check = False
        self._alarm = True
        if not quiet:
            self._write(f"ALARM:{code}\r\n")
        if code in CRITICAL_ALARMS:
            # GRBL's critical event: nothing but status reports and a reset until reset
            self._critical = True
            self._write(CRITICAL_MESSAGE + "\r\n")

    # -------------------------------------------------------------- helpers

    def _new_interpreter(self) -> None:
        """A parser in its power-up state at the current position (offsets kept)."""
        old = getattr(self, "_interpreter", None)
        if old is not None:
            st = old.state
            self._wcs = dict(st.work_offsets)
            self._g28, self._g30 = st.g28_position, st.g30_position
        self._laser = self.settings.get(32, 0.0) != 0
        self._interpreter = Interpreter(
            laser_mode=self._laser,
            work_offsets=self._wcs,
            machine_position=self._pos,
            g28_position=self._g28,
            g30_position=self._g30,
        )

    @property
    def _arc_tolerance_mm(self) -> float:
        """$12: how far the chords GRBL cuts an arc into may stray from it."""
        return self.settings.get(12, 0.002) or 0.002

    def _kinematics(self) -> Kinematics:
        s = self.settings
        return Kinematics(
            max_rate_mm_min=(s[110], s[111], s[112]),
            acceleration_mm_s2=(s[120], s[121], s[122]),
            junction_deviation_mm=s.get(11, 0.01),
            arc_tolerance_mm=self._arc_tolerance_mm,
            planner_blocks=self.planner_blocks,
        )

    def _bounds(self):
        travel = (self.settings[130], self.settings[131], self.settings[132])
        return machine_space(travel, self.machine.machine_zero)

    def _write(self, text: str) -> None:
        if self._closed:
            return
        data = text.encode("ascii")
        try:
            while data:
                data = data[os.write(self._master, data) :]
        except BlockingIOError:
            log.warning(
                "virtual GRBL on %s: nobody reads the port; reply %r lost",
                self.port,
                text,
            )
        except OSError as err:
            log.debug("virtual GRBL on %s: write failed: %s", self.port, err)

    def _close_master(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(OSError):
                os.close(self._master)
