"""Talking to a GRBL 1.1 controller: a serial client, pre-flight checks and the streamer.

:class:`GrblClient` opens a port (any :func:`serial.serial_for_url` string), waits for
the start-up banner and runs send-response commands (``$$``, ``$I``, ``$G``, ``$X``)
and status queries. :func:`preflight` lists what would make a job go wrong before
anything moves, :func:`check_program` runs a program through the controller's check
mode. :class:`Streamer` sends a program by character counting: it keeps the
controller's serial receive buffer full without overrunning it, polls the status,
holds, resumes or aborts on request, and stops on the first ``error:N`` or
``ALARM:N``; a job can start part-way with a :class:`~fabkit.gcode.resume.Resume`
preamble. ``fabkit send`` consumes this module; the lines themselves are read with
:mod:`fabkit.control.protocol`.
"""

from __future__ import annotations

import collections
import dataclasses
import errno
import itertools
import logging
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

from fabkit.control.protocol import (
    HOLD,
    OFFSET_NAMES,
    OVERRIDE_COMMANDS,
    RESET,
    RX_BUFFER_BYTES,
    STATUS,
    Alarm,
    Banner,
    Error,
    Feedback,
    MachineState,
    Offsets,
    Ok,
    ParserState,
    Response,
    Setting,
    Status,
    Unknown,
    clean_block,
    parse_response,
    tool_length_offset,
)
from fabkit.control.protocol import RESUME as CYCLE_START
from fabkit.errors import ConnectionLostError, MachineError, counted
from fabkit.gcode.interpreter import COORDINATE_SYSTEMS, ModalState, plane_name
from fabkit.gcode.machine import Machine
from fabkit.gcode.parser import program_lines
from fabkit.gcode.program import PROBE, Motion, g_name
from fabkit.gcode.resume import Resume, resume_plan
from fabkit.gcode.simulate import (
    Simulation,
    made_for,
    simulate,
    stock_work_zero,
    touch_span,
)

__all__ = [
    "ABORT",
    "HOMING_TIMEOUT_S",
    "RESUME",
    "STATUS_PERIOD_S",
    "GrblClient",
    "LineError",
    "Preflight",
    "Progress",
    "StopPoint",
    "StreamResult",
    "Streamer",
    "check_program",
    "preflight",
    "preflight_job",
    "stream",
]

log = logging.getLogger(__name__)

READ_SLICE_S = 0.05
"""How long one read of the port blocks; waits are made of such slices."""
RESUME_CHECK_S = 1.5
"""How long after a cycle start the machine may stay in a stopped hold before the
operator is asked again (GRBL ignores it with the safety door open)."""

FRESH_STATUS_S = 1.0
"""How long the streamer waits for the status report it asks for after an alarm."""

RATE_TOLERANCE = 0.005
"""Relative difference of a max rate ($110-$112) that preflight reports."""


class GrblClient:
    """A connection to a GRBL 1.1 controller.

    Parameters
    ----------
    port : str
        A device (``/dev/ttyUSB0``), a pty path, or any pyserial URL
        (``socket://host:23``, ``spy:///dev/ttyUSB0``, ``loop://``).
    baud : int, optional
        Baud rate (GRBL 1.1: 115200).
    timeout_s : float, optional
        How long to wait for the banner, for a reply, or for any sign of life
        while streaming, s.

    Raises
    ------
    MachineError
        If the port cannot be opened.
    ConnectionLostError
        If no GRBL banner arrives within :data:`BANNER_WAIT_S`, and no answer to a
        status query within ``timeout_s`` after that.
    """

    def __init__(
        self, port: str, baud: int = 115200, *, timeout_s: float = 5.0
    ) -> None:
        import serial  # adapter: pyserial is imported only here

        self.port = port
        self.timeout_s = float(timeout_s)
        self.banner: Banner | None = None
        self._heard: list[str] = []  # the last lines read (why a connect failed)
        self._buffer = bytearray()
        self._serial_errors: tuple[type[BaseException], ...] = (
            serial.SerialException,
            OSError,
        )
        try:  # pyserial's flush() on POSIX lets termios.error (not an OSError) out
            import termios
        except ImportError:  # Windows
            pass
        else:
            self._serial_errors += (termios.error,)
        try:
            # exclusive: a second sender on the port would take the replies meant
            # for this one (POSIX: an advisory lock, which other fabkit processes
            # and most senders honour)
            self._serial = serial.serial_for_url(
                port, baud, timeout=READ_SLICE_S, exclusive=True
            )
        except (ValueError, *self._serial_errors) as err:
            if "exclusively lock" in str(err):
                raise MachineError(
                    f"{port}: the port is busy: another program has it open (a "
                    "second fabkit send, another sender or a serial monitor); close "
                    "it first"
                ) from err
            raise MachineError(f"{port}: cannot open the port: {err}") from err
        try:
            self.banner = self.wait_for(
                Banner, "GRBL banner", within=min(BANNER_WAIT_S, self.timeout_s)
            )[-1]
        except ConnectionLostError:
            # a board that does not reset when the port opens (no DTR reset, or a
            # controller still running since the last connection) sends no banner:
            # a status query, which changes nothing, shows whether GRBL is there
            try:
                self.write(STATUS)
                # a board still in its bootloader may send its banner late instead
                last = self.wait_for((Status, Banner), "status report")[-1]
                if isinstance(last, Banner):
                    self.banner = last
            except ConnectionLostError:
                self.close()
                waited = min(BANNER_WAIT_S, self.timeout_s) + self.timeout_s
                readable = [t for t in self._heard if t.isprintable()]
                if readable:  # the port and baud are right: it is still starting
                    raise ConnectionLostError(
                        f"{port}: no GRBL banner and no status report within "
                        f"{waited:g} s, though the controller sent "
                        f"{len(readable)} readable lines (the last: "
                        f"{readable[-1][:60]!r}): it may still be starting up (an "
                        "ESP32 board joining WiFi takes longer); try again, or give a "
                        "longer --timeout"
                    ) from None
                raise ConnectionLostError(
                    f"{port}: no GRBL banner and no status report within "
                    f"{waited:g} s; expected a line like \"Grbl 1.1h ['$' "
                    'for help]" (wrong port or baud?)'
                ) from None
            if self.banner is None:
                log.info(
                    "%s: no banner (the board did not reset); it answers '?'", port
                )
        if self.banner is not None and self.banner.version.startswith("0."):
            self.close()
            raise MachineError(
                f"{port}: the controller is GRBL {self.banner.version}; fabkit speaks "
                f"GRBL 1.1 ({self.banner.version}'s status reports, settings and "
                "real-time commands differ): flash GRBL 1.1 or a 1.1-compatible "
                "firmware such as grblHAL"
            )

    # ------------------------------------------------------------ low level

    def close(self) -> None:
        """Close the port (idempotent)."""
        try:
            self._serial.close()
        except self._serial_errors as err:
            log.debug("%s: close failed: %s", self.port, err)

    def __enter__(self) -> GrblClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, data: bytes) -> None:
        """Write raw bytes (a block with its newline, or a real-time byte).

        Raises
        ------
        ConnectionLostError
            If the port fails.
        """
        try:
            self._serial.write(data)
            for _ in range(FLUSH_TRIES):
                try:
                    self._serial.flush()
                    break
                except self._serial_errors as err:
                    # a signal (Ctrl-C, which asks for a feed hold) interrupts the
                    # wait for the bytes to leave, not the write: wait again. The
                    # write itself is never repeated: that would send bytes twice
                    if _errno_of(err) != errno.EINTR:
                        raise
        except self._serial_errors as err:
            # pyserial's own message may start with the same words
            reason = str(err).removeprefix("write failed: ")
            raise ConnectionLostError(f"{self.port}: write failed: {reason}") from err

    def read_response(self, deadline: float) -> Response | None:
        """The next non-empty line from the controller, parsed; None at ``deadline``.

        Parameters
        ----------
        deadline : float
            A :func:`time.monotonic` time.

        Returns
        -------
        Response or None
            The message, or None when nothing complete arrived in time.

        Raises
        ------
        ConnectionLostError
            If the port fails or reports end of file.
        """
        while True:
            end = self._buffer.find(b"\n")
            if end >= 0:
                raw = bytes(self._buffer[:end])
                del self._buffer[: end + 1]
                text = raw.decode("ascii", "replace").strip()
                if text:
                    response = parse_response(text)
                    log.debug("%s <- %s", self.port, text)
                    if self.banner is None and len(self._heard) < 64:
                        self._heard.append(text)
                    return response
                continue
            try:
                waiting = self._serial.in_waiting
                if not waiting and time.monotonic() >= deadline:
                    return None
                chunk = self._serial.read(max(waiting, 1))
            except self._serial_errors as err:
                raise ConnectionLostError(f"{self.port}: read failed: {err}") from err
            self._buffer += chunk

    def wait_for(
        self,
        kinds: type | tuple[type, ...],
        what: str,
        *,
        within: float | None = None,
    ) -> list[Response]:
        """Read replies up to the first of ``kinds``; every reply read, that one last.

        Raises
        ------
        ConnectionLostError
            If none arrives within ``within`` seconds (default ``timeout_s``).
        """
        replies: list[Response] = []
        wait = self.timeout_s if within is None else within
        deadline = time.monotonic() + wait
        while True:
            response = self.read_response(deadline)
            if response is None:
                raise ConnectionLostError(f"{self.port}: no {what} within {wait:g} s")
            replies.append(response)
            if isinstance(response, kinds):
                return replies

    # ------------------------------------------------------------ commands

    def command(self, line: str) -> list[Response]:
        """Send one line and collect the replies up to its ``ok``/``error:N``.

        For send-response commands such as ``$$``, ``$I``, ``$G``, ``$X``. An
        ``ALARM:N`` also ends the reply (the controller dropped the line).

        Parameters
        ----------
        line : str
            The command; comments and spaces are removed first.

        Returns
        -------
        list of Response
            Every reply, the final ``Ok``, ``Error`` or ``Alarm`` last.

        Raises
        ------
        ConnectionLostError
            If no final reply arrives within ``timeout_s``.
        """
        block = clean_block(line)
        self.write(block.encode("ascii") + b"\n")
        return self.wait_for((Ok, Error, Alarm), f"reply to {block!r}")

    def home(self, within: float | None = None) -> Response:
        """Run the controller's homing cycle (``$H``); its final reply.

        ``Ok`` once homed (and unlocked), ``error:5`` with homing off (``$22=0``),
        ``ALARM:N`` (6-9) when a switch was not found. Homing takes as long as the
        slowest axis needs to reach its switch: the reply is waited for ``within``
        seconds (default :data:`HOMING_TIMEOUT_S`).
        """
        self.write(b"$H\n")
        wait = HOMING_TIMEOUT_S if within is None else within
        return self.wait_for((Ok, Error, Alarm), "reply to $H (homing)", within=wait)[
            -1
        ]

    def status(self) -> Status:
        """Ask for a status report (``?``) and return it.

        Returns
        -------
        Status
            The report; other lines that arrive first are logged and dropped.

        Raises
        ------
        ConnectionLostError
            If no report arrives within ``timeout_s``.
        """
        self.write(STATUS)
        *others, report = self.wait_for(Status, "status report")
        for response in others:
            log.info("%s: while waiting for status: %r", self.port, response)
        return report

    def answered(self, line: str) -> list[Response]:
        """:meth:`command`'s replies, raising the controller's ``error:N`` or alarm.

        Raises
        ------
        MachineError
            If the controller refuses ``line``.
        """
        replies = self.command(line)
        final = replies[-1]
        if isinstance(final, Error | Alarm):
            raise final.to_exception()
        return replies

    def settings(self) -> dict[int, float]:
        """The controller's settings (``$$``).

        Returns
        -------
        dict of int to float
            Value by $-number.

        Raises
        ------
        MachineError
            If the controller refuses ``$$``.
        """
        replies = self.answered("$$")
        return {r.number: r.value for r in replies if isinstance(r, Setting)}

    def parser_state(self) -> tuple[str, ...]:
        """The controller's modal words (``$G``), e.g. ``("G0", "G54", ..., "S0")``.

        Raises
        ------
        MachineError
            If the controller refuses ``$G`` or its reply lacks the ``[GC:...]`` line.
        """
        replies = self.answered("$G")
        words = next((r.words for r in replies if isinstance(r, ParserState)), None)
        if words is None:
            raise MachineError(
                "the controller's $G reply lacks its [GC:...] line: without its modes "
                "the job cannot be checked against what it will really do; send $G "
                "again, or check the connection"
            )
        return words

    def offsets(self) -> dict[str, Offsets]:
        """The controller's stored offsets (``$#``): G54-G59, G28, G30, G92, TLO, PRB.

        Returns
        -------
        dict of str to Offsets
            By name (``"G54"``, ``"TLO"``, ...), in the controller's report units.

        Raises
        ------
        MachineError
            If the controller refuses ``$#``.
        """
        replies = self.answered("$#")
        found = {r.name: r for r in replies if isinstance(r, Offsets)}
        missing = [name for name in OFFSETS_EXPECTED if name not in found]
        if missing:
            # a line that could be one of those missing, not one of another
            # firmware's extra systems (grblHAL's G59.1-G59.3, HOME)
            unread = [
                r.text
                for r in replies
                if isinstance(r, Feedback | Unknown)
                and any(r.text.startswith(name) for name in missing)
            ] or [r.text for r in replies if isinstance(r, Unknown)]
            raise MachineError(
                f"the controller's $# reply lacks {', '.join(missing)}"
                + (f" (unreadable: {unread[0]!r})" if unread else "")
                + ": without every stored offset the job cannot be checked against "
                "where the machine will really go; send $# again, or check the "
                "connection (noise on the USB cable garbles replies)"
            )
        return found


OFFSETS_EXPECTED = tuple(name for name in OFFSET_NAMES if name != "PRB")
"""What ``$#`` must list: the probe result (PRB) alone may be absent."""


# --------------------------------------------------------------- preflight


@dataclass(frozen=True, slots=True)
class Preflight:
    """What :func:`preflight_job` found."""

    problems: list[str]
    """One sentence per problem; empty when the job may start."""
    simulation: Simulation
    """The dry run that stands for the job: from the controller's offsets, tool
    position and modes where they differ from the profile's."""
    notes: tuple[str, ...] = ()
    """What the operator should know but does not stop the job (homing off)."""
    report_inches: bool = False
    """The controller reports positions and feeds in inches (``$13=1``): the
    :class:`Streamer` is to be told (``report_inches``)."""
    resume: Resume | None = None
    """With ``resume_from``: the preamble made for the controller's own offsets,
    G28 / G30 positions and laser mode, which the stream is to send."""


PROBE_TOUCH_TOL_MM = 0.01
"""A touch this far outside the dry run's range still counts as in it."""

FLUSH_TRIES = 5
"""How often a write's wait for its bytes to leave is begun again after a signal."""


def _errno_of(err: BaseException) -> int | None:
    """The errno of an OSError, or of a termios.error (which carries it as args[0])."""
    if isinstance(err, OSError):
        return err.errno
    args = getattr(err, "args", ())
    return args[0] if args and isinstance(args[0], int) else None


def preflight(
    client: GrblClient,
    machine: Machine,
    text: str,
    *,
    check: bool = False,
    simulation: Simulation | None = None,
) -> list[str]:
    """The problems :func:`preflight_job` finds (see there)."""
    return preflight_job(
        client, machine, text, check=check, simulation=simulation
    ).problems


def preflight_job(
    client: GrblClient,
    machine: Machine,
    text: str,
    *,
    check: bool = False,
    simulation: Simulation | None = None,
    resume_from: int | None = None,
) -> Preflight:
    """What would make ``text`` go wrong on the controller behind ``client``.

    Checks the program with :func:`~fabkit.gcode.simulate.simulate` for
    ``machine``, the controller's settings against ``machine.grbl_settings()``
    (``$32`` laser mode, ``$30``/``$31`` S range, ``$110``-``$112`` max rates,
    ``$12`` arc tolerance coarser than the profile's, ``$130``-``$132`` travel smaller
    than the profile's; ``$120``-``$122`` accelerations and ``$11`` junction deviation
    that differ are notes, since they change only the time), and that the controller
    is Idle; overrides other than 100 % in its report are a note. Where the
    controller's work offsets (``$#``), tool position or modes (``$G``) differ from
    what the dry run assumed, the dry run from the controller's state is what counts;
    leftover modes that the program does not set itself are a problem (it would run
    otherwise than checked). With ``check``, and when all that passed, runs the
    program through the controller's own check mode (:func:`check_program`) and
    reports every line it refuses; leaving check mode resets the controller, and its
    modes are checked again after it.

    Parameters
    ----------
    client : GrblClient
        An open connection.
    machine : Machine
        The profile the program was made for.
    text : str
        The whole program.
    check : bool, optional
        Also run the controller's check mode (``$C``).
    simulation : Simulation, optional
        ``simulate(text, machine)`` if the caller has it already.
    resume_from : int, optional
        The job starts at this program line (``send --resume-from``): its preamble
        is made for the controller's frames (:func:`~fabkit.gcode.resume.
        resume_plan`), and what is sent (the preamble, then the program from that
        line) is dry-run from the controller's state, tool position included.

    Returns
    -------
    Preflight
        The problems and the dry run that stands for the job.
    """
    if simulation is None:
        simulation = simulate(
            text,
            machine,
            work_offset=stock_work_zero(text, machine),
            spoilboard_is_error=True,
        )
    dry_run = _dry_run_problems(simulation)
    problems: list[str] = []  # the dry run's come first, whichever dry run counts
    made = made_for(text)
    if made is not None and made[1] != machine.name:
        problems.append(
            f"program line {made[0]}: made for {made[1]}, not {machine.name}: make it "
            f"again with fabkit gcode --machine {machine.name}, or send it with "
            f"--machine {made[1]} to that machine"
        )
    status = client.status()
    state = status.state
    if state is MachineState.ALARM:
        # after a limit alarm GRBL answers nothing but status reports until a reset,
        # so the settings are read on the next try, once it is unlocked
        problems.append(
            "controller is in Alarm: if it reported ALARM:1 or ALARM:2 (a limit), "
            "reset it first (Ctrl-X); then home it with $H (fabkit send --home does, "
            "for a board that comes up locked: homing on, and an Arduino resets when "
            "the port opens), or unlock it with $X once you know where the tool is, "
            "and check the position"
        )
        return Preflight(dry_run + problems, simulation)
    if state is not MachineState.IDLE:
        # held, running, jogging or in check mode (an earlier session or a console
        # left it so): GRBL does not list its settings in a cycle, so say it now
        problems.append(
            f"controller is in state {state.value}"
            + (f":{status.sub_state}" if status.sub_state is not None else "")
            + "; expected Idle before a job: "
            + (
                "it is held from before; resume it (~, cycle start) and let it finish, "
                "or reset it (Ctrl-X), then send again"
                if state in (MachineState.HOLD, MachineState.DOOR)
                else "wait for it to finish, or reset it (Ctrl-X), then send again"
            )
        )
        return Preflight(dry_run + problems, simulation)
    if (
        state is MachineState.IDLE
        and status.buffer_bytes is not None
        and status.buffer_bytes < machine.rx_buffer_bytes
    ):
        # an Idle controller's Bf gives its whole receive buffer as free; a smaller
        # one than the streamer counts on would drop bytes and merge lines into
        # wrong moves
        problems.append(
            f"the controller's receive buffer is {status.buffer_bytes} bytes (Bf "
            f"while Idle), smaller than the profile's rx_buffer_bytes = "
            f"{machine.rx_buffer_bytes}: set rx_buffer_bytes = {status.buffer_bytes} "
            f"in {machine.name}'s profile"
        )
    expected = machine.grbl_settings()
    actual = client.settings()
    notes: list[str] = []
    if status.buffer_bytes is None:
        # GRBL's own default ($10=1): without Bf the streamer cannot compare its
        # count of the receive buffer with the controller's (_check_count), so a
        # doubled ok goes unnoticed until the end, and two overrun the buffer
        notes.append(
            f"the controller's status reports carry no buffer state (Bf; $10="
            f"{actual.get(10, float('nan')):g}): fabkit cannot check that its count "
            "of the receive buffer agrees with the controller's (an ok doubled by "
            "noise then goes unnoticed and can overrun the buffer); set $10=3 "
            "(MPos and Bf) or $10=2 (WPos and Bf)"
        )
    firmware = client.banner.firmware if client.banner is not None else "GRBL"
    if firmware == "FluidNC":
        # FluidNC lists only the numbered settings it derives from its config.yaml:
        # for the others the profile's values stand, and the operator is told
        unread = [n for n in FLUIDNC_UNREPORTED if n not in actual and n in expected]
        actual = {**{n: expected[n] for n in unread}, **actual}
        if unread:
            notes.append(
                "FluidNC does not report "
                + ", ".join(f"${n}" for n in unread)
                + " in $$: the profile's values are taken ("
                + ", ".join(f"${n}={expected[n]:g}" for n in unread)
                + "); check its config.yaml says the same (the spindle's speed_map "
                "and laser mode, arc_tolerance_mm, junction_deviation_mm, "
                "report_inches)"
            )

    def setting(number: int) -> float | None:
        value = actual.get(number)
        if value is None:
            problems.append(f"${number}: the controller did not report it")
        return value

    if (laser := setting(32)) is not None and (laser != 0) != (expected[32] != 0):
        want = "on (1)" if expected[32] else "off (0)"
        problems.append(
            f"$32 laser mode = {laser:g} on the controller; {machine.name} expects "
            f"it {want}: set ${32}={int(expected[32])}"
        )
    for axis, name in enumerate("XYZ"):
        number = 130 + axis
        if (travel := setting(number)) is not None and travel < expected[number]:
            problems.append(
                f"${number} {name} max travel = {travel:g} mm on the controller, "
                f"less than the profile's {expected[number]:g} mm: soft limits "
                f"would stop the job; set ${number}={expected[number]:g} if the "
                f"machine reaches that far, or fix {machine.name}'s travel_mm"
            )
        number = 110 + axis
        rate = setting(number)
        want = expected[number]
        if rate is not None and abs(rate - want) > RATE_TOLERANCE * want:
            problems.append(
                f"${number} {name} max rate = {rate:g} mm/min on the controller; "
                f"the profile (and the simulated time) uses {want:g} mm/min: set "
                f"${number}={want:g}, or fix {machine.name}'s max_rate_mm_min"
            )
    scale_problems, scale_notes = _scale_problems(setting, actual, expected, machine)
    problems += scale_problems
    notes += scale_notes
    if actual.get(22) == 0:
        # without homing the machine position counts from where the machine was
        # switched on: the travel check below is only as good as that spot
        notes.append(
            "homing is off on the controller ($22=0): machine positions, and so the "
            "check that the job stays inside the travel, count from where the "
            "machine was switched on; home it ($22=1, $H) or check the job's reach "
            "by hand"
        )
    if actual.get(20) == 0:
        # GRBL then runs a move past its travel into the machine's end stops (or the
        # hard limit switches, $21, where there are any)
        notes.append(
            "soft limits are off on the controller ($20=0): nothing but fabkit's "
            "check against the travel stops a move beyond it; turn them on ($20=1, "
            "with homing) so the controller guards the travel too"
        )
    if status.overrides is not None and tuple(status.overrides) != (100, 100, 100):
        # overrides outlive a job (a board that does not reset when the port opens)
        feed, rapid, spindle = status.overrides
        notes.append(
            f"the controller's overrides stand at feed {feed} %, rapids {rapid} %, "
            f"spindle {spindle} % (left from before): the job runs at those, not at "
            "the program's feeds and speeds; press 0 once it runs to put them back "
            "to 100 %, or reset the controller first"
        )
    inch = bool(actual.get(13, 0))
    offsets = client.offsets()
    modal = ModalState.from_words(client.parser_state(), report_inches=inch)
    position = _machine_position(status, offsets, inch, modal)
    offset_problems, setup, where = _offset_check(
        offsets, machine, text, inch, position
    )
    # the frame of the dry run on the profile: a router program's Z0 on its stock
    on_profile = {"work_offset": stock_work_zero(text, machine)}
    if setup is not None:  # the dry run from the controller's state counts instead
        simulation = simulate(text, machine, **setup, spoilboard_is_error=True)
        dry_run = _dry_run_problems(
            simulation, f"from the controller's {where}: ", "from the same: "
        )
    problems = dry_run + problems + offset_problems
    problems += _mode_check(text, machine, setup or on_profile, simulation, modal)
    resume = None
    if resume_from is not None:
        frames = _controller_frames(offsets, machine, inch)
        resume = resume_plan(
            text,
            resume_from,
            machine,
            laser_mode=bool(actual.get(32, machine.is_laser)),
            work_offsets=frames["work_offsets"],
            g28=frames["g28"],
            g30=frames["g30"],
        )
        problems += _resume_problems(text, resume, machine, frames, position, modal)
    # the controller's check mode runs no probe cycle: the parser takes the probe to
    # its end, as the dry run does, and soft limits still act there, so moves that
    # fit only for a touch end check mode in ALARM:2, which wants a reset
    probed = [
        w
        for w in simulation.warnings
        if w.kind.startswith("travel-") and w.kind.endswith("-probed")
    ]
    if check and not problems and probed:
        problems.append(
            f"--check cannot run this program: the controller's check mode takes a "
            f"probe to its end without a touch, and from the zero set there line "
            f"{probed[0].line} leaves the travel, which would stop check mode with "
            "ALARM:2; send it without --check (the dry run has checked it, and send "
            "checks where the probe touches before it sends the next line)"
        )
    if check and not problems:
        result = check_program(client, text, rx_buffer=machine.rx_buffer_bytes)
        problems += [f"controller check ($C): {e}" for e in result.errors]
        if result.alarm is not None:
            # after a limit alarm (a soft limit in check mode) GRBL answers nothing,
            # not even $G, until a soft reset: the job is refused here, without
            # asking the controller anything more
            critical = result.alarm.code in (1, 2)
            problems.append(
                f"controller check ($C): ALARM:{result.alarm.code} "
                f"({result.alarm.meaning}) after line {result.last_acked_line}; "
                + (
                    "reset the controller (Ctrl-X), then unlock it with $X"
                    if critical
                    else "unlock with $X"
                )
                + " and check the position"
            )
        else:
            # the reset that ends check mode restores the power-on modes, then the
            # controller's $N startup lines: what the job meets may differ again
            after = ModalState.from_words(client.parser_state(), report_inches=inch)
            if after != modal:
                problems += _mode_check(
                    text, machine, setup or on_profile, simulation, after
                )
    return Preflight(
        problems, simulation, tuple(notes), report_inches=inch, resume=resume
    )


def _controller_frames(
    offsets: dict[str, Offsets], machine: Machine, inch: bool, *, fill_g54: bool = True
) -> dict:
    """The controller's G54-G59 zeros and G28 / G30 positions (``$#``), machine mm.

    Keys ``work_offsets`` ({540: xyz, ...}; with ``fill_g54``, G54 the profile's
    where ``$#`` lacks it), ``g28`` and ``g30`` (None where not reported).
    """
    scale = 25.4 if inch else 1.0

    def xyz(name: str) -> tuple[float, float, float] | None:
        found = offsets.get(name)
        if found is None or len(found.xyz) < 3:
            return None
        return tuple(v * scale for v in found.xyz[:3])

    systems = {
        code: found
        for n, code in enumerate(COORDINATE_SYSTEMS)
        if (found := xyz(f"G{54 + n}")) is not None
    }
    if fill_g54:
        systems.setdefault(540, tuple(machine.work_origin_mm))
    return {"work_offsets": systems, "g28": xyz("G28"), "g30": xyz("G30")}


def _resume_problems(
    text: str,
    resume: Resume,
    machine: Machine,
    frames: dict,
    position: Sequence[float] | None,
    modal: ModalState,
) -> list[str]:
    """What the resumed stream (preamble, then the program from its line) does wrong.

    Dry-run from where the tool stands, in the controller's frames and modes, as
    it will be sent: the preamble's rise and move across are checked against the
    travel like any move (the whole program's dry run never sees them).
    """
    sent = resume.sent(program_lines(text))
    resumed = simulate(
        "\n".join(line for _, line in sent),
        machine,
        work_offsets=frames["work_offsets"],
        start=position,
        g28=frames["g28"],
        g30=frames["g30"],
        modal=modal,
    )
    problems = []
    for found in resumed.errors:
        number = sent[found.line - 1][0] if 1 <= found.line <= len(sent) else None
        where = (
            f"program line {number}"
            if number is not None
            else f"the resume preamble's {sent[found.line - 1][1]!r}"
            if 1 <= found.line <= len(sent)
            else "the resumed program"
        )
        problems.append(
            f"--resume-from {resume.line}: {where}: "
            + (f"error:{found.code}: " if found.code is not None else "")
            + found.message
        )
    return problems


def _scale_problems(
    setting, actual: dict[int, float], expected: dict[int, float], machine: Machine
) -> tuple[list[str], list[str]]:
    """The controller's settings that scale the job, where they differ from the profile.

    Problems: $30/$31 (the S range: every S word would give another power or speed)
    and $12 coarser than the profile's (arcs off their circle by more than the cut
    check allowed). Notes: $120-$122 and $11, which change only how long the job
    takes. ``setting(n)`` is the controller's value, recording a problem when it
    did not report it; ``actual`` its whole ``$$`` report.
    """
    problems, notes = [], []
    what = "laser power" if machine.is_laser else "spindle speed"
    for number, name in ((30, "S max"), (31, "S min")):
        value = setting(number)
        if value is not None and abs(value - expected[number]) > 1e-6:
            # GRBL maps S linearly between $31 and $30: another range scales every
            # S word of the program
            problems.append(
                f"${number} {name} = {value:g} on the controller; {machine.name} "
                f"expects {expected[number]:g}: every S word would give another "
                f"{what}; set ${number}={expected[number]:g} or fix the profile"
            )
    value = setting(12)
    if value is not None and value > expected[12] * (1 + RATE_TOLERANCE):
        problems.append(
            f"$12 arc tolerance = {value:g} mm on the controller, coarser than the "
            f"profile's {expected[12]:g} mm that the cut check assumed: arcs would be "
            f"cut up to {value:g} mm off their circle; set $12={expected[12]:g}"
        )
    for axis, name in enumerate("XYZ"):
        number = 120 + axis
        value, want = actual.get(number), expected[number]
        if value is not None and abs(value - want) > RATE_TOLERANCE * want:
            notes.append(
                f"${number} {name} acceleration = {value:g} mm/s^2 on the controller; "
                f"the profile uses {want:g} mm/s^2, so the estimated times are off"
            )
    value = actual.get(11)
    if value is not None and abs(value - expected[11]) > RATE_TOLERANCE * expected[11]:
        notes.append(
            f"$11 junction deviation = {value:g} mm on the controller; the profile "
            f"uses {expected[11]:g} mm, so the estimated times are off"
        )
    return problems, notes


def _dry_run_problems(
    simulation: Simulation, prefix: str = "", again: str | None = None
) -> list[str]:
    """One problem per dry-run error.

    ``prefix`` goes on the first, ``again`` (default ``prefix``) on the rest: the
    controller's frames, 150 characters, are said once, not on every line.
    """
    return [
        f"{prefix if k == 0 or again is None else again}program line {f.line}: "
        + (f"error:{f.code}: " if f.code is not None else "")
        + f.message
        + (f" (and {counted(f.more, 'more line')})" if f.more else "")
        for k, f in enumerate(simulation.errors)
    ]


def _mode_check(
    text: str,
    machine: Machine,
    setup: dict,
    simulation: Simulation,
    modal: ModalState,
) -> list[str]:
    """Whether the controller's leftover modes (``$G``) change what the program does.

    GRBL keeps its modes between jobs (M30 resets motion, plane, distance, feed mode,
    coordinate system, spindle and coolant, but not the units; a job stopped early,
    or a sender's console, leaves anything). A program that does not set a mode
    before it depends on it runs in whatever is left: the dry run from power-on
    (``simulation``) is then not what happens. The program is simulated again from
    the controller's modes; where its motions or errors differ, that is a problem
    naming the modes, the first line that differs and the fix.
    """
    default = ModalState()
    if modal == default:
        return []
    errors = [(f.line, f.code) for f in simulation.errors]

    def differs(state: ModalState) -> tuple[Simulation, int | None, bool]:
        """The dry run from ``state``, its first differing motion, whether any."""
        there = simulate(text, machine, **setup, modal=state, spoilboard_is_error=True)
        moves, theirs = simulation.motion_list, there.motion_list
        first = next(
            (
                k
                for k, (a, b) in enumerate(zip(moves, theirs, strict=False))
                if not _same_motion(a, b)
            ),
            None,
        )
        if first is None and len(moves) != len(theirs):
            first = min(len(moves), len(theirs))
        their_errors = [(f.line, f.code) for f in there.errors]
        return there, first, first is not None or errors != their_errors

    there, first, changed = differs(modal)
    if not changed:
        return []  # the program sets every mode it uses
    moves, theirs = simulation.motion_list, there.motion_list
    # name only the modes that matter: each left mode on its own
    names = [f.name for f in dataclasses.fields(ModalState)]
    left_fields = [n for n in names if getattr(modal, n) != getattr(default, n)]
    culprits = [
        n
        for n in left_fields
        if len(left_fields) == 1
        or differs(replace(default, **{n: getattr(modal, n)}))[2]
    ] or left_fields
    modal = replace(default, **{n: getattr(modal, n) for n in culprits})
    left = _mode_words(modal, default) + [
        f"{letter}{mine:g}"
        for letter, mine, power_on in (
            ("F", modal.feed_rate, default.feed_rate),
            ("S", modal.spindle_speed, default.spindle_speed),
        )
        if mine != power_on
    ]
    restore = _mode_words(default, modal)
    them = "it" if len(left) == 1 else "them"
    fix = (
        f"put {' '.join(restore)} at the top of the program, or send "
        f"{' '.join(restore)} to the controller first (a soft reset, Ctrl-X, "
        f"restores {them} too unless a $N startup line sets {them})"
        if restore
        else "set F (and S) in the program before the first move that needs them"
    )
    # whichever comes first in the program: a line that fails in the left modes
    # (GRBL refuses it) shifts every move after it, which then differs too
    new_errors = [f for f in there.errors if (f.line, f.code) not in errors]
    moved_line = None
    if first is not None:
        here = moves[first] if first < len(moves) else None
        then = theirs[first] if first < len(theirs) else None
        moved_line = (then or here).line
    # a line refused from power-on that runs in the left modes (no F of its own):
    # the motion it makes is the one to name, not the next line's it is paired with
    refused_here = None
    if (
        moved_line is not None
        and then is not None
        and getattr(here, "line", 0) != then.line
    ):
        refused_here = next((f for f in simulation.errors if f.line == then.line), None)
    if new_errors and (moved_line is None or new_errors[0].line < moved_line):
        what = f"line {new_errors[0].line} would fail ({new_errors[0].message})"
    elif refused_here is not None:
        what = (
            f"line {moved_line} would run ({_motion_text(then)}), where the dry run "
            f"from power-on refuses it ({refused_here.message})"
        )
    elif moved_line is not None:
        what = (
            f"line {moved_line} would run differently ({_motion_text(then)} "
            f"instead of {_motion_text(here)})"
        )
    else:
        what = "errors of the dry run would not happen"
    return [
        f"the controller is in {' '.join(left)} (left by an earlier job or a "
        "console; GRBL keeps modes between jobs"
        + (", and M30 does not reset G20" if "G20" in left else "")
        + f"), and the program does not set {them} itself: {what}; {fix}"
    ]


def _same_motion(a: Motion, b: Motion) -> bool:
    def near(p, q) -> bool:
        if p is None or q is None:
            return p is q
        return all(abs(u - v) <= 1e-6 for u, v in zip(p, q, strict=True))

    def turning(m: Motion) -> tuple:  # the plane and sense matter to arcs only
        return (m.clockwise, tuple(m.plane)) if m.centre is not None else ()

    def power(m: Motion) -> float:  # S matters with the spindle (or laser) on
        # but not on a rapid in laser mode: GRBL never fires the laser during G0
        return m.power if m.spindle and not (m.laser and m.kind == "rapid") else 0.0

    return (
        (a.kind, a.line, a.spindle, power(a), turning(a))
        == (b.kind, b.line, b.spindle, power(b), turning(b))
        and near(a.start, b.start)
        and near(a.end, b.end)
        and near(a.centre, b.centre)
        and (a.feed_mm_min == b.feed_mm_min or near((a.feed_mm_min,), (b.feed_mm_min,)))
    )


def _motion_text(m: Motion | None) -> str:
    if m is None:
        return "no move"
    end = " ".join(f"{a}{v:.3f}" for a, v in zip("XYZ", m.end, strict=True))
    text = f"{m.kind} to machine {end}"
    if m.kind != "rapid":
        text += f" at F{m.feed_mm_min:g}"
    if m.centre is not None:
        text += f" in the {plane_name(m.plane)} plane"
    if m.spindle:
        text += f", M{m.spindle} S{m.power:g}"
    return text


def _mode_words(modal: ModalState, other: ModalState) -> list[str]:
    """The G and M words of ``modal`` where it differs from ``other`` (as ``$G``)."""
    words = []
    groups = ("motion", "coord_system", "plane", "units", "distance", "feed_mode")
    for name in (*groups, "tool_length"):
        code = getattr(modal, name)
        if code != getattr(other, name):
            words.append(g_name(code))
    if modal.spindle != other.spindle:
        words.append(f"M{modal.spindle}")
    if modal.coolant != other.coolant:
        words.append(f"M{modal.coolant}")
    return words


def _machine_position(
    status: Status, offsets: dict[str, Offsets], inch: bool, modal: ModalState
) -> tuple[float, float, float] | None:
    """Where the tool is, machine mm, from a status report; None if it cannot tell.

    GRBL reports MPos or WPos as ``$10`` asks; from WPos the machine position is
    WPos + WCO, and WCO (sent only every few reports) is the active coordinate
    system's zero (``$G``) plus G92 plus the tool length offset on Z (``$#``).
    """
    scale = 25.4 if inch else 1.0
    if status.mpos is not None and len(status.mpos) >= 3:
        return tuple(v * scale for v in status.mpos[:3])
    if status.wpos is None or len(status.wpos) < 3:
        return None
    if status.wco is not None and len(status.wco) >= 3:
        pairs = zip(status.wpos[:3], status.wco[:3], strict=True)
        return tuple((w + c) * scale for w, c in pairs)
    system = f"G{modal.coord_system // 10}"
    wco = [0.0, 0.0, 0.0]
    for name in (system, "G92"):
        if (found := offsets.get(name)) is not None:
            wco = [a + b for a, b in zip(wco, found.xyz[:3], strict=False)]
    if (tlo := offsets.get("TLO")) is not None and tlo.xyz:
        wco = [a + b for a, b in zip(wco, tool_length_offset(tlo), strict=True)]
    return tuple((w + c) * scale for w, c in zip(status.wpos[:3], wco, strict=True))


def _offset_check(
    offsets: dict[str, Offsets],
    machine: Machine,
    text: str,
    inch: bool,
    position: Sequence[float] | None = None,
) -> tuple[list[str], Simulation | None, str]:
    """The controller's own work offsets (``$#``) and tool position against the dry run's.

    The profile's ``work_origin_mm`` is where G54's zero is expected; the operator
    usually sets it on the stock, so the controller's G54-G59 are what the job will
    use. The first move starts where the tool is (``position``, machine mm), not at
    machine zero as the dry run assumes, and a G91 program depends on it throughout;
    G28 and G30 go to the positions the controller stored. When any of this differs
    from what the dry run assumed, or the program uses G55-G59, the program must be
    simulated again from the controller's state: the keywords for that, and a phrase
    naming what it starts from, are returned. A G92 or tool length offset left on
    the controller is a problem: fabkit's programs do not expect one.

    Returns
    -------
    problems : list of str
    setup : dict or None
        The keywords of :func:`simulate` for a dry run from the controller's state,
        when one is needed.
    where : str
        What the dry run started from: the offsets, the tool position.
    """
    scale = 25.4 if inch else 1.0

    def xyz(name: str) -> tuple[float, ...] | None:
        found = offsets.get(name)
        return None if found is None else tuple(v * scale for v in found.xyz)

    problems = []
    g92 = xyz("G92")
    tlo = None
    if (found_tlo := offsets.get("TLO")) is not None and found_tlo.xyz:
        tlo = tuple(v * scale for v in tool_length_offset(found_tlo))
    if g92 is not None and any(abs(v) > OFFSET_TOLERANCE_MM for v in g92):
        problems.append(
            "the controller has a G92 offset of "
            + " ".join(f"{a}{v:g}" for a, v in zip("XYZ", g92, strict=False))
            + " mm: clear it with G92.1 (the program's coordinates would be shifted)"
        )
    if tlo is not None and any(abs(v) > OFFSET_TOLERANCE_MM for v in tlo):
        shown = (
            f"{tlo[2]:g} mm"
            if max(abs(tlo[0]), abs(tlo[1])) <= OFFSET_TOLERANCE_MM
            else " ".join(f"{a}{v:g}" for a, v in zip("XYZ", tlo, strict=True)) + " mm"
        )
        problems.append(
            f"the controller has a tool length offset of {shown}: clear it "
            "with G49 (the program's Z would be shifted)"
        )
    frames = _controller_frames(offsets, machine, inch, fill_g54=False)
    systems = frames["work_offsets"]
    profile = stock_work_zero(text, machine)  # Z0 on the stock a program names
    g54 = systems.get(540, profile)
    spoilboard = machine.work_origin_mm[2]
    stock = profile[2] - spoilboard  # 0 for a laser, or a program that names none
    if stock and 540 in systems and abs(g54[2] - spoilboard) <= OFFSET_TOLERANCE_MM:
        # G54 Z still where the profile puts the spoilboard: Z was not zeroed on the
        # stock, and every through cut would go the stock's thickness deeper
        problems.append(
            f"the program's Z0 is the top of {stock:g} mm stock (its header), but the "
            f"controller's G54 Z is at machine Z {g54[2]:g}, where {machine.name}'s "
            "profile puts the spoilboard: the cuts would go "
            f"{stock:g} mm into it; zero Z on the stock's top (touch it off, then "
            "G10 L20 P1 Z0)"
        )
    differs = any(
        abs(a - b) > OFFSET_TOLERANCE_MM for a, b in zip(g54, profile, strict=False)
    )
    upper = text.upper()
    used = [n for n in range(55, 60) if f"G{n}" in upper]
    homes = {
        name: frames[name]
        for name in ("g28", "g30")
        if frames[name] is not None and name.upper() in upper
    }
    moved = position is not None and any(abs(v) > OFFSET_TOLERANCE_MM for v in position)
    away = {
        k: v for k, v in homes.items() if any(abs(c) > OFFSET_TOLERANCE_MM for c in v)
    }
    if not (differs or used or moved or away):
        return problems, None, ""

    def coords(xyz: Sequence[float]) -> str:
        return " ".join(f"{a}{v:g}" for a, v in zip("XYZ", xyz, strict=False))

    def at(name: str, xyz: Sequence[float]) -> str:
        return f"{name} at {coords(xyz)}"

    where = "work offsets ($#: " + at("G54", g54) + " (machine)"
    if differs:
        where += ", not the profile's " + coords(profile)
    for n in used:
        where += ", " + at(f"G{n}", systems.get(n * 10, (0.0, 0.0, 0.0)))
    for name, found in away.items():
        where += ", " + at(name.upper(), found)
    where += ")"
    if moved:
        where += f" and tool position (MPos {coords(position)})"
    setup = {"work_offsets": systems, "start": position if moved else None, **away}
    return problems, setup, where


OFFSET_TOLERANCE_MM = 0.001
"""Offsets closer than this to the expected ones count as the same."""


# ------------------------------------------------------------------ stream

BANNER_WAIT_S = 3.0
"""How long :class:`GrblClient` waits for the banner before it asks for a status
report instead (a board that does not reset when the port opens sends none)."""
FLUIDNC_UNREPORTED = (11, 12, 13, 30, 31, 32)
"""GRBL settings the pre-flight reads that FluidNC may leave out of ``$$`` (3.7
lists $30 and $32 but not $11, $12, $13 or $31; older releases fewer still)."""

HOMING_TIMEOUT_S = 180.0
"""How long :meth:`GrblClient.home` waits for ``$H`` to end: GRBL answers once every
axis has found its switch and pulled off, at the homing seek rate ($25) over up to
the whole travel."""

HOLD_SETTLE_S = 2.0
"""How long a stream that gives up waits for its feed hold to complete before the
soft reset (a machine's deceleration from its top rate takes up to about a second)."""

STATUS_PERIOD_S = 0.2
"""Status polling period while streaming (GRBL's docs suggest at most 5 Hz)."""
RESUME, ABORT = "resume", "abort"
"""What an ``on_hold`` callback answers."""


@dataclass(frozen=True, slots=True, kw_only=True)
class LineError:
    """A line the controller refused.

    Attributes
    ----------
    line : int or None
        1-based line number in the program; None for a line of a resume preamble.
    text : str
        The line as written (or as sent, for a preamble line).
    code : int
        GRBL's error number.
    meaning : str
        What the number means.
    """

    line: int | None
    text: str
    code: int
    meaning: str

    def __str__(self) -> str:
        where = f"line {self.line}" if self.line is not None else "resume preamble"
        return f"{where}: {self.text.strip()!r}: error:{self.code}: {self.meaning}"


@dataclass(frozen=True, slots=True, kw_only=True)
class Progress:
    """Where a stream is, for a live display.

    Attributes
    ----------
    acked, total : int
        Blocks acknowledged, and blocks to send (preamble included).
    line : int or None
        Program line of the last acknowledged block.
    elapsed_s : float
        Wall time since streaming began, s.
    remaining_s : float or None
        Estimated time left, s: the simulator's time for the blocks not yet
        acknowledged, scaled by how actual time has compared with the estimate so
        far; None without an estimate.
    status : Status or None
        The latest status report (state, position, feed, spindle or laser power).
    work_position : tuple of float or None
        The tool in work coordinates, mm: the report's WPos, or its MPos less the
        last WCO the controller sent; None before either is known.
    feed_mm_min : float or None
        The report's feed, mm/min (GRBL reports inch/min with ``$13=1``).
    overrides : tuple of int or None
        Feed, rapid and spindle override, percent, as the last report that carried
        them (``Ov``) said; None before one did.
    """

    acked: int
    total: int
    line: int | None
    elapsed_s: float
    remaining_s: float | None
    status: Status | None
    work_position: tuple[float, ...] | None = None
    paused_at: int | None = None
    """Program line of the M0 that paused the job (GRBL waits for cycle start), when
    the program paused itself rather than the operator."""
    note: str | None = None
    """Why the operator is asked again (a cycle start that did not take)."""
    feed_mm_min: float | None = None
    overrides: tuple[int, int, int] | None = None

    @property
    def fraction(self) -> float:
        """Share of the blocks acknowledged, 0..1."""
        return self.acked / self.total if self.total else 1.0


@dataclass(frozen=True, slots=True, kw_only=True)
class StopPoint:
    """Where a stream stood when it stopped: what the hint on where to resume reads.

    GRBL answers a block when it takes it into its planner, so the answered lines run
    ahead of the tool; the status report says where the tool was, and when.

    Attributes
    ----------
    last_line : int or None
        Program line of the last acknowledged block.
    status : Status or None
        The last status report.
    work_position : tuple of float or None
        The tool in work coordinates then (see :class:`Progress`).
    status_line : int or None
        The last acknowledged line when that report came (a dense program may have
        had many more answered after it); None: as new as ``last_line``.
    planner_blocks : int
        The planner size the reports showed (the most free blocks in ``Bf``), 0 if
        none was seen.
    refused : int or None
        The line the controller answered with an error, if that stopped the stream.
    """

    last_line: int | None
    status: Status | None = None
    work_position: tuple[float, ...] | None = None
    status_line: int | None = None
    planner_blocks: int = 0
    refused: int | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class StreamResult:
    """What happened to a streamed job.

    Attributes
    ----------
    lines_total : int
        Blocks to send (comment-only and blank lines excluded; a resume preamble
        included).
    lines_sent, lines_acked : int
        Blocks written to the port, and blocks the controller acknowledged
        (``ok`` or ``error:N``).
    last_acked_line : int or None
        Program line number of the last acknowledged block.
    error : LineError or None
        The line the controller refused; streaming stopped there (the machine was
        held, then reset).
    errors : tuple of LineError
        Every refused line: the ``error`` above, or all of them in a check pass.
    alarm : Alarm or None
        The alarm that stopped the job.
    aborted : bool
        The operator aborted during a hold.
    reset : bool
        After an abort or an error the controller was held, then soft-reset: its
        buffers were emptied, so nothing it held runs on.
    switched_off : bool
        After that reset, ``M5 M9`` (spindle or laser off, coolant off) was accepted.
    in_controller : tuple of int
        Program lines sent but not acknowledged when streaming stopped (after a
        reset: the lines it discarded).
    status : Status or None
        The last status report.
    status_line : int or None
        The last acknowledged program line when that report came: a dense program
        may have had many more lines answered after it.
    planner_blocks : int
        The most free planner blocks a status report showed (``Bf``, with ``$10``
        asking for it): the controller's planner size, 0 if none was seen. grblHAL
        boards often hold 35 or more where GRBL holds 15.
    work_position : tuple of float or None
        Where the tool was then, work coordinates (see :class:`Progress`).
    elapsed_s : float
        Wall time of the stream, s.
    """

    lines_total: int
    lines_sent: int
    lines_acked: int
    last_acked_line: int | None
    error: LineError | None = None
    errors: tuple[LineError, ...] = ()
    alarm: Alarm | None = None
    aborted: bool = False
    reset: bool = False
    switched_off: bool = False
    in_controller: tuple[int, ...] = ()
    status: Status | None = None
    status_line: int | None = None
    planner_blocks: int = 0
    work_position: tuple[float, ...] | None = None
    elapsed_s: float = 0.0
    probe_stop: str | None = None
    """Why streaming stopped after a probe line: it touched where the moves from the
    zero set there leave the travel, or found nothing where a zero follows; nothing
    after the probe was sent."""
    paused_at: int | None = None
    """The program line of the M0 the operator aborted at: GRBL holds there only once
    every line before it has run to its end, so the job goes on from that line."""

    @property
    def ok(self) -> bool:
        """Whether every block was sent and acknowledged without error or alarm."""
        return (
            not self.errors
            and self.alarm is None
            and not self.aborted
            and self.probe_stop is None
            and self.lines_acked == self.lines_total
        )

    @property
    def stop(self) -> StopPoint:
        """Where the stream stood at its end, for the hint on where to resume."""
        return StopPoint(
            last_line=self.last_acked_line,
            status=self.status,
            work_position=self.work_position,
            status_line=self.status_line,
            planner_blocks=self.planner_blocks,
            refused=self.error.line if self.error is not None else None,
        )


class _StoppedError(Exception):
    """The controller or the operator ended the job (never escapes :class:`Streamer`)."""


@dataclass(frozen=True, slots=True)
class _Block:
    number: int | None  # program line; None for a resume preamble line
    text: str
    block: str
    size: int  # bytes on the wire, newline included
    pause: bool = False  # M0: GRBL holds once the planner is empty and acks on resume
    dwell_s: float = 0.0  # G4: GRBL is Idle while it dwells and acks afterwards


_PAUSE = re.compile(r"M0+(?![0-9.])")
"""M0 in a cleaned block (upper case, no spaces): the program pause (M00 too)."""
_DWELL = re.compile(r"G0*4(?![0-9.])")
_DWELL_P = re.compile(r"P([0-9]*\.?[0-9]+)")
"""G4 and its P (seconds in GRBL 1.1) in a cleaned block."""


def _dwell_s(block: str) -> float:
    if "G" not in block or not _DWELL.search(block):
        return 0.0
    p = _DWELL_P.search(block)
    return float(p[1]) if p else 0.0


def _stopped_in_hold(s: Status | None) -> bool:
    """Whether the machine stands still in a hold.

    Hold:0, or a safety door's Door:1 (stopped, door ajar) or Door:0 (stopped, shut);
    cycle start resumes from either once the door is shut.
    """
    return s is not None and (
        (s.state is MachineState.HOLD and s.sub_state == 0)
        or (s.state is MachineState.DOOR and s.sub_state in (0, 1))
    )


def _fits(in_flight_bytes: int, size: int, rx_buffer: int) -> bool:
    """Whether ``size`` more bytes fit: GRBL's ring buffer holds ``rx_buffer - 1``."""
    return in_flight_bytes + size <= rx_buffer - 1


def _estimates(simulation: Simulation | None) -> dict[int, float]:
    """Simulated time of each program line's motions, s, by line number."""
    if simulation is None or simulation.plan is None:
        return {}
    out: dict[int, float] = collections.defaultdict(float)
    times = simulation.motion_times_s  # with what it waits for the serial link
    if times is None:
        times = simulation.plan.durations_s
    for motion, seconds in zip(simulation.motion_list, times.tolist(), strict=True):
        out[motion.line] += seconds
    return dict(out)


class Streamer:
    """Sends a program to the controller by character counting.

    Every block (comments and spaces removed, plus a newline) is sent as soon as it
    fits into the controller's receive buffer next to the blocks already in flight;
    each ``ok`` or ``error:N`` acknowledges the oldest block in flight. ``$`` lines are
    sent alone (send-response): GRBL stops reading while it writes its EEPROM. Push
    messages (``ALARM:N`` included) acknowledge nothing. The status is polled with
    ``?`` every :data:`STATUS_PERIOD_S`. Run :func:`preflight` first. The stream ends
    when the controller, every line answered, reports Idle: the machine has stopped.

    On ``error:N`` the streamer stops sending, holds the machine, waits for the hold
    to complete and soft-resets the controller, so that the blocks it still held do
    not run on, then switches the spindle or laser and the coolant off (``M5 M9``).

    A hold is asked for with :meth:`request_hold` (safe from a signal handler or
    another thread): the streamer sends a feed hold, stops sending, waits for the
    controller to report the hold complete (``Hold:0``), then asks ``on_hold``.
    An override (feed, rapids, spindle or laser power) is asked for with
    :meth:`request_override` (safe from another thread) and sent at once, outside
    the character count; the controller's reports say what it took
    (:attr:`overrides`).
    :data:`RESUME` sends cycle start and carries on; :data:`ABORT` stops as after an
    error: reset, then spindle or laser and coolant off.

    Parameters
    ----------
    client : GrblClient
        An open connection.
    text : str
        The whole program.
    rx_buffer : int, optional
        The controller's serial receive buffer, bytes (``Machine.rx_buffer_bytes``).
    log : callable, optional
        Receives one dict per event, for the JSON job log: ``event`` is ``sent``,
        ``ack``, ``error``, ``alarm``, ``status``, ``message``, ``hold``, ``resume``,
        ``abort``, ``reset`` or ``override``; ``t`` is a Unix time, s.
    on_progress : callable, optional
        Called with a :class:`Progress` after each acknowledgement and status report.
    on_hold : callable, optional
        Called with a :class:`Progress` once a requested hold is complete; returns
        :data:`RESUME` or :data:`ABORT`. Without it a hold aborts.
    simulation : Simulation, optional
        The program's dry run (:func:`~fabkit.gcode.simulate.simulate`), for the
        remaining-time estimate.
    resume : Resume, optional
        Start from ``resume.line`` after ``resume.preamble``
        (:func:`~fabkit.gcode.resume.resume_plan`).
    stop_on_error : bool, optional
        Hold and stop at the first ``error:N`` (a job); False goes on and collects
        every error (a check-mode pass, where nothing moves).
    report_inches : bool, optional
        The controller reports in inches (``$13=1``, :attr:`Preflight.report_inches`):
        work positions and feeds are turned into mm for :class:`Progress`, the
        result and the stop hints.

    Raises
    ------
    MachineError
        If a block is too long for the receive buffer (before anything is sent).
    """

    def __init__(
        self,
        client: GrblClient,
        text: str,
        *,
        rx_buffer: int = RX_BUFFER_BYTES,
        log: Callable[[dict], None] | None = None,
        on_progress: Callable[[Progress], None] | None = None,
        on_hold: Callable[[Progress], str] | None = None,
        on_notice: Callable[[str], None] | None = None,
        simulation: Simulation | None = None,
        resume: Resume | None = None,
        stop_on_error: bool = True,
        report_inches: bool = False,
    ) -> None:
        self.client = client
        self._unit_mm = 25.4 if report_inches else 1.0
        self.rx_buffer = rx_buffer
        self._emit = log if log is not None else (lambda event: None)
        self._on_progress = on_progress
        self._on_hold = on_hold
        self._on_notice = on_notice
        self._held_by: str | None = None  # a hold fabkit did not ask for, told once
        self._stop_on_error = stop_on_error
        self._hold_requested = False
        self._realtime: collections.deque[bytes] = collections.deque()  # overrides
        self._overrides: tuple[int, int, int] | None = None  # as last reported
        blocks: list[_Block] = []
        lines = program_lines(text)
        if resume is None:
            for number, line in enumerate(lines, start=1):
                blocks += self._block(number, line)
        else:
            for number, sent in resume.sent(lines):
                written = sent if number is None else lines[number - 1]
                blocks += self._block(number, sent, written)
        self._blocks = blocks
        # probe lines: nothing goes after one before its result is in (GRBL waits at
        # a probe anyway), so that a touch where the program does not fit stops it
        motions = simulation.motion_list if simulation is not None else ()
        self._probe_lines = {m.line for m in motions if m.kind == PROBE}
        self._touch = dict(simulation.touch_ranges) if simulation is not None else {}
        self._probe_stop: str | None = None
        estimates = _estimates(simulation)
        self._estimate = [estimates.get(b.number, 0.0) for b in blocks]
        self._estimate_total = sum(self._estimate) if estimates else None
        self._estimate_done = 0.0
        # the estimates of the last motion blocks answered, newest last: those still in
        # the controller's planner are not done yet (see _progress)
        self._answered_moves: collections.deque[float] = collections.deque(maxlen=64)
        self._planner_blocks = 0  # the most free planner blocks seen (Bf): its size
        self._in_flight: collections.deque[tuple[int, _Block]] = collections.deque()
        self._bytes = 0
        self._sent = 0
        self._acked = 0
        self._last_line: int | None = None
        self._errors: list[LineError] = []
        self._alarm: Alarm | None = None
        self._aborted = False
        self._paused_at: int | None = None  # the M0 the operator is asked about
        self._stopping = False
        self._resumed_pause: int | None = None  # the M0 block last asked about
        self._in_hold = False
        self._was_reset = False
        self._switched_off = False
        self._discarded: tuple[int, ...] = ()
        self._status: Status | None = None
        # the last answered line when that report came: the moves around the tool
        # then were the ones up to it, whatever was answered after
        self._status_line: int | None = None
        self._wco: tuple[float, ...] | None = None
        self._statuses = 0  # status reports received
        self._polls = 0  # status reports asked for
        self._expect_banner = False
        self._start = time.monotonic()
        self._heard_at = self._start
        self._idle_since: float | None = None  # Idle with blocks unanswered, since
        self._moved_at = self._start  # when the reported position last changed
        self._next_poll = self._start

    def _block(self, number: int | None, sent: str, written: str | None = None):
        block = clean_block(sent, line_number=number)
        if not block:
            return []
        size = len(block) + 1
        if not _fits(0, size, self.rx_buffer):
            where = f"line {number}" if number is not None else "resume preamble"
            raise MachineError(
                f"{where}: block of {size} bytes does not fit the controller's "
                f"receive buffer of {self.rx_buffer} bytes"
            )
        written = written if written is not None else sent
        pause = "M" in block and bool(_PAUSE.search(block))
        return [_Block(number, written, block, size, pause, _dwell_s(block))]

    @property
    def total(self) -> int:
        """Blocks this stream sends."""
        return len(self._blocks)

    def request_hold(self) -> None:
        """Ask for a feed hold at the next opportunity (signal- and thread-safe)."""
        self._hold_requested = True

    def request_override(self, command: bytes) -> None:
        """Send the override ``command`` (one of :data:`OVERRIDE_COMMANDS`) next.

        Thread-safe; the streamer writes it when it next waits for a reply (at least
        every :data:`STATUS_PERIOD_S`), and asks for a status report with it.

        Raises
        ------
        ValueError
            If ``command`` is no override.
        """
        if command not in OVERRIDE_COMMANDS:
            raise ValueError(f"{command!r} is not a GRBL 1.1 override command")
        self._realtime.append(command)

    def progress(self) -> Progress:
        """Where the stream is now (as ``on_progress`` gets it)."""
        return self._progress()

    @property
    def overrides(self) -> tuple[int, int, int] | None:
        """Feed, rapid and spindle override, percent, as last reported (``Ov``)."""
        return self._overrides

    def _send_overrides(self) -> None:
        while self._realtime:
            command = self._realtime.popleft()
            self._write(command)
            self._emit(
                {
                    "event": "override",
                    "t": time.time(),
                    "command": OVERRIDE_COMMANDS[command],
                }
            )
            self._next_poll = time.monotonic()  # GRBL reports Ov in the next report

    # ---------------------------------------------------------------- run

    def run(self) -> StreamResult:
        """Stream the program.

        Returns
        -------
        StreamResult
            Counts, and the error, alarm or abort that stopped the job.

        Raises
        ------
        ConnectionLostError
            If the port fails, the controller resets unasked, is silent for
            ``client.timeout_s``, or sits Idle while a reply never comes; the
            message names the last acknowledged line.
        """
        self._start = self._heard_at = time.monotonic()
        try:
            for index, block in enumerate(self._blocks):
                if self._hold_requested:
                    self._hold()
                self._poll_if_due()
                while self._probe_lines and any(
                    b.number in self._probe_lines for _, b in self._in_flight
                ):
                    self._step()
                if self._probe_stop is not None:
                    raise _StoppedError
                # "$" lines wait alone (EEPROM writes); so does a resume preamble's
                # line: after one it refuses (say the move to the resume point),
                # the spindle start and plunge behind it must not be in the
                # controller already
                if block.block.startswith("$") or block.number is None:
                    self._drain()
                    self._send(index, block)
                    self._drain()
                    continue
                while not _fits(self._bytes, block.size, self.rx_buffer):
                    self._step()
                self._send(index, block)
            self._drain()
            self._run_out()
            self._emit({"event": "done", "t": time.time(), "acked": self._acked})
        except _StoppedError:
            pass
        except ConnectionLostError as err:
            raise self._give_up(err) from err.__cause__
        error = self._errors[0] if self._errors and self._stop_on_error else None
        return StreamResult(
            lines_total=self.total,
            lines_sent=self._sent,
            lines_acked=self._acked,
            last_acked_line=self._last_line,
            error=error,
            errors=tuple(self._errors),
            alarm=self._alarm,
            aborted=self._aborted,
            reset=self._was_reset,
            switched_off=self._switched_off,
            in_controller=self._discarded
            or tuple(b.number for _, b in self._in_flight if b.number is not None),
            status=self._status,
            status_line=self._status_line,
            planner_blocks=self._planner_blocks,
            work_position=self._work_position(),
            elapsed_s=time.monotonic() - self._start,
            probe_stop=self._probe_stop,
            paused_at=self._paused_at if self._aborted else None,
        )

    # ------------------------------------------------------------ the loop

    def _lost(self, reason: str) -> ConnectionLostError:
        n = self._last_line
        if n is None:
            where = "no program line was acknowledged"
        else:
            text = next(b.text for b in self._blocks if b.number == n)
            where = f"last acknowledged line {n}: {text.strip()!r}"
        return ConnectionLostError(
            f"{self.client.port}: {reason} after {self._sent} of {self.total} blocks "
            f"sent; {where}"
        )

    def _give_up(self, err: ConnectionLostError) -> ConnectionLostError:
        """Stop a controller fabkit can no longer follow; the error to raise.

        Whatever the controller still holds (up to a receive buffer of program and
        a planner full of moves) would run on unattended, spindle on: while the link
        still works, a feed hold, then a soft reset, which also stops the spindle
        and coolant and throws away the rest.
        """
        message = str(err)
        if self._errors:  # the error that started the stop comes first
            first = self._errors[0]
            message = (
                f"line {first.line}: error:{first.code} ({first.meaning}); then "
                + message
            )
        try:
            self.client.write(HOLD)
            # a reset while the axes still decelerate loses the position (ALARM:3):
            # wait for the hold to complete while the controller still answers '?'
            # (from 1000 mm/min at 30 mm/s^2 it takes over half a second)
            self._settle_hold(HOLD_SETTLE_S)
            self.client.write(RESET)
            message += "; fabkit sent a feed hold and a soft reset"
            stopped = True
        except ConnectionLostError:
            message += (
                "; the port is gone, so fabkit could not stop the controller: "
                "check the machine and stop it there"
            )
            stopped = False
        self._emit(
            {
                "event": "lost",
                "t": time.time(),
                "reason": message,
                "last_acked_line": self._last_line,
                "stop_sent": stopped,
            }
        )
        stop = StopPoint(
            last_line=self._last_line,
            status=self._status,
            work_position=self._work_position(),
            status_line=self._status_line,
            planner_blocks=self._planner_blocks,
        )
        return ConnectionLostError(message, stop=stop)

    def _settle_hold(self, within: float) -> None:
        """After a feed hold, wait until a status report shows the machine stopped.

        At most ``within`` seconds (a controller that no longer answers gets the
        whole wait); replies other than status reports are dropped, the stream
        being over.
        """
        deadline = time.monotonic() + within
        ask_at = 0.0
        while (now := time.monotonic()) < deadline:
            if now >= ask_at:
                self.client.write(STATUS)
                ask_at = now + 0.1
            reply = self.client.read_response(min(deadline, ask_at))
            if isinstance(reply, Status):  # where it stopped: the hint's report
                self._status, self._status_line = reply, self._last_line
                if reply.wco is not None:
                    self._wco = reply.wco
            if isinstance(reply, Status) and (
                _stopped_in_hold(reply)
                or reply.state
                in (MachineState.IDLE, MachineState.ALARM, MachineState.CHECK)
            ):
                return

    def _write(self, data: bytes) -> None:
        try:
            self.client.write(data)
        except ConnectionLostError as err:
            raise self._lost(f"connection lost ({err})") from err

    def _poll_if_due(self) -> None:
        now = time.monotonic()
        if now >= self._next_poll:
            self._write(STATUS)
            self._polls += 1
            self._next_poll = now + STATUS_PERIOD_S

    def _send(self, index: int, block: _Block) -> None:
        self._write(block.block.encode("ascii") + b"\n")
        self._in_flight.append((index, block))
        self._bytes += block.size
        self._sent += 1
        self._emit(
            {
                "event": "sent",
                "t": time.time(),
                "line": block.number,
                "block": block.block,
                "bytes_in_flight": self._bytes,
            }
        )

    def _drain(self) -> None:
        while self._in_flight:
            self._step()

    def _run_out(self) -> None:
        """After the last answer, poll until the controller has run every block.

        GRBL answers a line when it enters the planner, so the last ~15 moves still
        run when the program is all answered: the job is done at the first status
        report read after that which says Idle (or Check, where nothing moves). A
        hold asked for meanwhile is served as during the stream.
        """
        seen = self._statuses
        done = (MachineState.IDLE, MachineState.CHECK)
        timeout = self.client.timeout_s
        self._moved_at = time.monotonic()
        while not (
            self._statuses > seen
            and self._status is not None
            and self._status.state in done
        ):
            self._step()
            status = self._status
            if (
                status is not None
                and status.state is MachineState.RUN
                and time.monotonic() - self._moved_at >= timeout
            ):
                raise self._lost(
                    f"every block is answered but the controller reports Run "
                    f"without moving for {timeout:g} s"
                )

    def _step(self) -> None:
        """Wait for one reply (or the next poll) and handle it."""
        if self._hold_requested:
            self._hold()
        self._send_overrides()
        self._poll_if_due()
        timeout = self.client.timeout_s
        try:
            response = self.client.read_response(
                min(self._next_poll, self._heard_at + timeout)
            )
        except ConnectionLostError as err:
            raise self._lost(f"connection lost ({err})") from err
        now = time.monotonic()
        if response is None:
            if now - self._heard_at >= timeout:
                raise self._lost(f"no reply for {timeout:g} s")
            return
        self._heard_at = now
        self._handle(response)
        status = self._status
        waiting = self._in_flight[0][1] if self._in_flight else None
        # Idle with blocks unanswered: a reply was lost, unless the oldest is a G4
        # being waited out (GRBL reports Idle during a dwell and acks after it)
        if (
            waiting is None
            or status is None
            or status.state
            not in (
                MachineState.IDLE,
                MachineState.CHECK,
            )
        ):
            self._idle_since = None
        elif self._idle_since is None:
            self._idle_since = now
        elif now - self._idle_since >= timeout + waiting.dwell_s:
            raise self._lost(
                f"the controller is {status.state.value} but {len(self._in_flight)} "
                "blocks have had "
                f"no reply for {now - self._idle_since:.3g} s (a reply was lost)"
            )

    def _progress(self) -> Progress:
        elapsed = time.monotonic() - self._start
        remaining = None
        if self._estimate_total is not None:
            done = self._estimate_done - self._queued_estimate()
            left = max(self._estimate_total - done, 0.0)
            ratio = 1.0
            if done > 0.05 * self._estimate_total:
                # within what a machine and a rehearsal do: a feed override of
                # 10-200 %, or the virtual GRBL at up to 100 times real time
                ratio = min(max(elapsed / done, 0.01), 10.0)
            remaining = left * ratio
        return Progress(
            acked=self._acked,
            total=self.total,
            line=self._last_line,
            elapsed_s=elapsed,
            remaining_s=remaining,
            status=self._status,
            work_position=self._work_position(),
            feed_mm_min=(
                self._status.feed * self._unit_mm
                if self._status is not None and self._status.feed is not None
                else None
            ),
            overrides=self._overrides,
        )

    def _queued_estimate(self) -> float:
        """The estimated time of the answered blocks still in the planner, s.

        GRBL answers a line when it enters the planner, so the last answered moves
        still run; the status report's free planner blocks (``Bf``, against the most
        seen, which is the planner's size) say how many. One answered move is counted
        per queued block, so where an arc fills several blocks this counts more than
        is queued. 0 without ``Bf`` or when the machine is idle.
        """
        s = self._status
        if s is None or s.buffer_blocks is None or s.state is MachineState.IDLE:
            return 0.0
        queued = max(self._planner_blocks - s.buffer_blocks, 0)
        if queued == 0:
            return 0.0
        return float(sum(itertools.islice(reversed(self._answered_moves), queued)))

    def _work_position(self) -> tuple[float, ...] | None:
        """The tool in work coordinates, mm, from the last report and the last WCO."""
        s, unit = self._status, self._unit_mm
        if s is not None and s.wpos is not None:
            return tuple(v * unit for v in s.wpos)
        if s is not None and s.mpos is not None and self._wco is not None:
            pairs = zip(s.mpos, self._wco, strict=False)
            return tuple((m - o) * unit for m, o in pairs)
        return None

    def _handle(self, response: Response) -> None:
        if isinstance(response, Ok | Error):
            self._ack(response)
        elif isinstance(response, Status):
            self._statuses += 1
            before = self._status
            if before is None or (response.mpos, response.wpos) != (
                before.mpos,
                before.wpos,
            ):
                self._moved_at = time.monotonic()
            self._status = response
            self._status_line = self._last_line
            if response.wco is not None:
                self._wco = response.wco
            if response.overrides is not None:
                self._overrides = response.overrides
            if response.buffer_blocks is not None:
                self._planner_blocks = max(self._planner_blocks, response.buffer_blocks)
            self._check_count(response)
            self._emit(
                {
                    "event": "status",
                    "t": time.time(),
                    "state": response.state.value,
                    "sub_state": response.sub_state,
                    "mpos": response.mpos,
                    "wpos": response.wpos,
                    "feed": response.feed,
                    "spindle": response.spindle,
                    "overrides": response.overrides,
                }
            )
            if self._on_progress is not None:
                self._on_progress(self._progress())
            if (
                response.state is MachineState.ALARM
                and self._alarm is None
                and not (self._expect_banner or self._stopping or self._aborted)
                and not self._was_reset
            ):
                # the ALARM:N line itself was lost or garbled; GRBL answers nothing
                # but status reports until a reset, so waiting would be forever
                self._handle(
                    Alarm(
                        0,
                        "the controller reports Alarm (its ALARM:N message did not "
                        "arrive readable)",
                    )
                )
            self._notice_hold(response)
            if (
                response.state is MachineState.HOLD
                and response.sub_state == 0
                and self._in_flight
                and self._in_flight[0][1].pause
                and self._in_flight[0][0] != self._resumed_pause
                and not (self._stopping or self._hold_requested or self._in_hold)
            ):
                self._program_pause(*self._in_flight[0])
        elif isinstance(response, Alarm):
            self._alarm = response
            self._fresh_status()  # where the alarm stopped the tool, for the hint
            self._emit(
                {
                    "event": "alarm",
                    "t": time.time(),
                    "code": response.code,
                    "meaning": response.meaning,
                    "last_acked_line": self._last_line,
                }
            )
            raise _StoppedError
        elif isinstance(response, Banner):
            if not self._expect_banner:
                raise self._lost("the controller reset (banner received)")
            self._expect_banner = False
            self._emit({"event": "reset", "t": time.time()})
        elif isinstance(response, Offsets) and response.name == "PRB":
            self._probe_result(response)
        elif (
            isinstance(response, Unknown)
            and self._in_flight
            and not (self._expect_banner or self._stopping or self._aborted)
        ):
            # a line that is no reply GRBL 1.1 sends, while blocks wait for theirs:
            # most likely an ok or error:N garbled on the way; the count is off by
            # one from here on, and a refused line would go unnoticed
            self._emit({"event": "message", "t": time.time(), "text": str(response)})
            raise self._lost(
                f"an unreadable reply ({response.text!r}) while {len(self._in_flight)} "
                "blocks wait for theirs: an ok or error:N garbled on the way (noise "
                "on the cable?), so which line it answered is not known"
            )
        else:  # [MSG:...] and the like acknowledge nothing
            self._emit({"event": "message", "t": time.time(), "text": str(response)})

    def _probe_result(self, report: Offsets) -> None:
        """Log and say where a probe cycle stopped (GRBL reports it before its ok).

        The probe line is the oldest unanswered one: GRBL runs a probe only once the
        planner is empty and answers it once the cycle is over.
        """
        point = tuple(v * self._unit_mm for v in report.xyz)
        number = self._in_flight[0][1].number if self._in_flight else None
        self._emit(
            {
                "event": "probe",
                "t": time.time(),
                "line": number,
                "touched": bool(report.is_probe_ok),
                "mpos": point,
            }
        )
        where = " ".join(f"{a}{v:.3f}" for a, v in zip("XYZ", point, strict=False))
        at = f"line {number}: " if number is not None else ""
        if report.is_probe_ok:
            text = f"{at}the probe touched at machine {where}"
        else:
            text = f"{at}the probe reached its end without a touch, machine {where}"
        if self._on_notice is not None:
            self._on_notice(text)
        fits = self._touch.get(number) if number is not None else None
        if fits is None:
            return
        first, last = fits
        if not report.is_probe_ok:
            self._probe_stop = (
                f"the probe on line {number} found nothing, and the program sets its "
                "work zero where the probe stopped: that zero would be wrong; check "
                "the plate and its clip"
            )
        elif any(
            not min(f, g) - PROBE_TOUCH_TOL_MM <= v <= max(f, g) + PROBE_TOUCH_TOL_MM
            for f, g, v in zip(first, last, point, strict=False)
        ):
            self._probe_stop = (
                f"the probe on line {number} touched at machine {where}, where the "
                "moves from the zero the program sets there leave the travel (they "
                f"fit for a touch between machine {touch_span(first, last)})"
            )
        if self._probe_stop is not None:
            self._emit(
                {"event": "probe-stop", "t": time.time(), "reason": self._probe_stop}
            )

    def _notice_hold(self, report: Status) -> None:
        """Say so, once, when the machine holds without fabkit asking for it.

        The safety door opened, or the machine's own feed-hold button was pressed.
        """
        held = report.state in (MachineState.HOLD, MachineState.DOOR)
        if not held:
            self._held_by = None
            return
        asked = self._stopping or self._hold_requested or self._in_hold
        paused = bool(self._in_flight) and self._in_flight[0][1].pause  # its own M0
        state = f"{report.state.value}:{report.sub_state}"
        if asked or paused or self._held_by == report.state.value:
            return
        self._held_by = report.state.value
        if report.state is MachineState.DOOR:
            text = (
                f"the controller holds ({state}): the safety door is open; close it, "
                "then cycle start on the machine, or Ctrl-C here to resume or abort"
            )
        else:
            text = (
                f"the controller holds ({state}), not asked by fabkit (the machine's "
                "own feed hold?): cycle start on the machine resumes, Ctrl-C here to "
                "resume or abort"
            )
        self._emit({"event": "held", "t": time.time(), "state": state})
        if self._on_notice is not None:
            self._on_notice(text)

    def _fresh_status(self) -> None:
        """Ask for a status report now and keep it (GRBL answers one in Alarm too).

        The last one may be up to a poll interval old, the tool elsewhere by then.
        """
        try:
            self.client.write(STATUS)
            deadline = time.monotonic() + FRESH_STATUS_S
            while time.monotonic() < deadline:
                reply = self.client.read_response(deadline)
                if isinstance(reply, Status):
                    self._handle(reply)  # kept, logged and shown as any report
                    return
        except ConnectionLostError:
            pass  # the hint then comes from the last report there was

    def _check_count(self, report: Status) -> None:
        """Whether the controller holds more bytes than fabkit counts unanswered.

        What waits in GRBL's receive buffer was sent and is not answered yet, so it
        is at most what fabkit counts in flight (bytes still on the wire, and
        answers not read yet, only make it less). More means an ``ok`` came twice or
        answered no block (noise): the count is wrong, and the next block could
        overrun the buffer, where GRBL drops bytes and runs two lines as one. Only
        status reports with ``Bf`` (``$10`` buffer data) tell.

        Tighter, and so at once rather than by luck: GRBL's main loop empties the
        receive buffer whenever it is free, so bytes wait there only while it is
        busy with a line it has read out of the buffer and not answered yet (its
        planner full, an arc being cut into segments, a dwell or a pause), and
        that is the oldest block fabkit counts unanswered. So the bytes held are
        at most the count less that block. An ``ok`` taken twice makes fabkit take
        the next block for that one: the count then lacks exactly the line being
        run, and the check trips on the first report with anything waiting.
        """
        if report.buffer_bytes is None or not self._in_flight:
            return
        if self._expect_banner or self._stopping or self._aborted or self._was_reset:
            return
        held = self.rx_buffer - report.buffer_bytes
        waiting = self._bytes - self._in_flight[0][1].size  # behind the line run
        if held > 0 and held > waiting:
            raise self._lost(
                f"the controller holds {held} bytes waiting where fabkit counts at "
                f"most {waiting} behind the line being run (Bf {report.buffer_bytes} "
                f"of {self.rx_buffer}): an ok came twice or answered no line (noise "
                "on the cable?), and the next line could overrun its receive buffer"
            )

    def _ack(self, response: Ok | Error) -> None:
        if not self._in_flight:
            raise self._lost(f"a reply ({response}) with no block in flight")
        self._idle_since = None
        index, block = self._in_flight.popleft()
        self._bytes -= block.size
        self._acked += 1
        estimate = self._estimate[index] if index >= 0 else 0.0
        self._estimate_done += estimate
        if estimate > 0:
            self._answered_moves.append(estimate)
        if block.number is not None:
            self._last_line = block.number
        if isinstance(response, Error):
            error = LineError(
                line=block.number,
                text=block.text,
                code=response.code,
                meaning=response.meaning,
            )
            self._errors.append(error)
            self._emit(
                {
                    "event": "error",
                    "t": time.time(),
                    "line": block.number,
                    "code": response.code,
                    "meaning": response.meaning,
                }
            )
            if self._stop_on_error and not self._stopping:
                self._stop_after_error()
                raise _StoppedError
        else:
            self._emit({"event": "ack", "t": time.time(), "line": block.number})
        if self._on_progress is not None:
            self._on_progress(self._progress())

    # --------------------------------------------------------- hold, abort

    def _await(self, done: Callable[[], bool], what: str) -> None:
        """Handle replies (polling the status) until ``done()``; at most timeout_s."""
        deadline = time.monotonic() + self.client.timeout_s
        while not done():
            if time.monotonic() >= deadline:
                raise self._lost(
                    f"the controller did not {what} within {self.client.timeout_s:g} s"
                )
            self._step()

    def _hold_complete(self) -> None:
        """Send a feed hold and wait until the controller reports it complete."""
        self._write(HOLD)
        after = self._polls  # the reports asked for before the hold do not count
        self._next_poll = time.monotonic()
        self._emit(
            {"event": "hold", "t": time.time(), "last_acked_line": self._last_line}
        )

        def held() -> bool:
            return self._statuses > after and _stopped_in_hold(self._status)

        self._await(held, "complete the feed hold (Hold:0 or a stopped Door)")

    def _program_pause(self, index: int, block: _Block) -> None:
        """The program's own M0 has held the machine: ask as after a requested hold.

        GRBL answers the M0 line only after cycle start, so nothing is sent meanwhile
        (the stream waits for that answer anyway). A report of the same pause that
        was on its way before the cycle start does not ask again.
        """
        self._resumed_pause = index
        self._emit(
            {
                "event": "pause",
                "t": time.time(),
                "line": block.number,
                "block": block.block,
            }
        )
        progress = replace(self._progress(), paused_at=block.number)
        self._paused_at = block.number
        self._decide(self._ask(progress))  # an abort does not come back
        self._paused_at = None

    def _hold(self) -> None:
        self._hold_requested = False
        self._in_hold = True  # the reports of this hold are not a program pause
        try:
            self._hold_complete()
            choice = self._ask(self._progress())
        finally:
            self._in_hold = False
        self._decide(choice)

    def _ask(self, progress: Progress) -> str:
        """The operator's choice for the held machine (:data:`ABORT` without ``on_hold``).

        The controller says nothing while held and nobody asks it, so however long
        the operator takes is no silence: the clocks of the lost-link checks start
        again when the answer comes (a hold answered after ``timeout_s`` was taken
        for a lost connection, and a resume or an abort then ended in one).
        """
        choice = self._on_hold(progress) if self._on_hold else ABORT
        now = time.monotonic()
        self._heard_at = self._moved_at = self._next_poll = now
        self._idle_since = None
        return choice

    def _decide(self, choice: str) -> None:
        """Carry out what ``on_hold`` chose for a machine in Hold:0."""
        if choice == RESUME:
            self._write(CYCLE_START)
            self._emit({"event": "resume", "t": time.time()})
            note = self._resume_refused()
            if note is None:
                return
            # GRBL ignores cycle start while the door is open: ask again, never wait
            # silently on a machine that will not move
            self._emit({"event": "resume-refused", "t": time.time(), "note": note})
            progress = replace(self._progress(), note=note)
            self._decide(self._ask(progress))
            return
        if choice != ABORT:
            raise ValueError(
                f"on_hold returned {choice!r}; expected {RESUME!r} or {ABORT!r}"
            )
        self._aborted = True
        self._emit(
            {"event": "abort", "t": time.time(), "last_acked_line": self._last_line}
        )
        self._reset()
        raise _StoppedError

    def _resume_refused(self) -> str | None:
        """Why the cycle start just sent did not take (None: the machine goes on).

        Polls for up to :data:`RESUME_CHECK_S`: the job goes on once the state is
        no longer a stopped hold (Run, Idle, or Door:3 restoring the spindle).
        """
        after, acked = self._polls, self._acked
        deadline = time.monotonic() + RESUME_CHECK_S
        while time.monotonic() < deadline:
            self._step()
            if self._acked > acked:  # a line was answered (an M0's, say): it went on
                return None
            if self._statuses > after and not _stopped_in_hold(self._status):
                return None
        s = self._status
        if s is not None and s.state is MachineState.DOOR and s.sub_state == 1:
            return "the safety door is still open (Door:1): close it, then resume"
        state = "?" if s is None else f"{s.state.value}:{s.sub_state}"
        return f"the controller did not resume ({state}); try again or abort"

    def _stop_after_error(self) -> None:
        """Hold, then reset: nothing buffered runs on, spindle and laser go off."""
        self._stopping = True
        self._hold_complete()
        self._reset()

    def _reset(self) -> None:
        """Soft-reset the held controller, forget what it held, switch the tool off."""
        self._expect_banner = True
        self._write(RESET)
        self._await(lambda: not self._expect_banner, "come back after a soft reset")
        self._discarded = tuple(
            b.number for _, b in self._in_flight if b.number is not None
        )
        self._in_flight.clear()
        self._bytes = 0
        self._was_reset = True
        # a reset stops the spindle and coolant already; say so to the controller's
        # parser too, so that a later cycle start cannot bring them back
        try:
            *others, final = self.client.command("M5 M9")
        except ConnectionLostError as err:
            raise self._lost(f"no reply to M5 M9 after the reset ({err})") from err
        for response in [*others, final] if isinstance(final, Alarm) else others:
            self._handle(response)  # status reports, messages; an alarm stops
        self._switched_off = isinstance(final, Ok)
        self._emit({"event": "switch-off", "t": time.time(), "reply": str(final)})


def stream(client: GrblClient, text: str, **options) -> StreamResult:
    """Stream ``text`` with a :class:`Streamer` (same keyword options).

    Returns
    -------
    StreamResult
    """
    return Streamer(client, text, **options).run()


def check_program(
    client: GrblClient, text: str, *, rx_buffer: int = RX_BUFFER_BYTES
) -> StreamResult:
    """Run ``text`` through the controller's check mode (``$C``): nothing moves.

    Enters check mode, streams every G-code block (``$`` lines are left out: GRBL
    refuses settings in check mode), collects every ``error:N`` by line, and leaves
    check mode again (GRBL soft-resets on leaving, which is waited for).

    Returns
    -------
    StreamResult
        ``errors`` lists every refused line; ``alarm`` is set if the controller
        alarmed (a soft limit): it is then left in Alarm.

    Raises
    ------
    MachineError
        If the controller refuses check mode (it is not Idle).
    """
    final = client.command("$C")[-1]
    if isinstance(final, Error | Alarm):
        raise MachineError(
            f"{client.port}: the controller refused check mode ($C): {final}"
        )
    lines = [
        "" if line.lstrip().startswith("$") else line for line in program_lines(text)
    ]
    streamer = Streamer(
        client, "\n".join(lines), rx_buffer=rx_buffer, stop_on_error=False
    )
    try:
        result = streamer.run()
    except BaseException:
        # leave check mode if the link still allows it, or the next job is refused
        # ("in state Check"); outside check mode (an alarm ended it) GRBL refuses
        # the $C, which changes nothing
        try:
            _leave_check_mode(client)
        except Exception:  # the first error is the one to report
            log.debug("could not leave check mode after an error", exc_info=True)
        raise
    if result.alarm is None:  # an alarm has ended check mode already
        _leave_check_mode(client)
    return result


def _leave_check_mode(client: GrblClient) -> None:
    """Toggle ``$C`` off and wait for the soft reset GRBL does on leaving it.

    GRBL 1.1 resets, and sends its banner; a controller that sends none (a fork that
    leaves check mode without a reset) is asked for its state instead: out of Check,
    it has left.
    """
    final = client.command("$C")[-1]
    if isinstance(final, Error | Alarm):
        raise MachineError(
            f"{client.port}: the controller did not leave check mode: {final}"
        )
    try:
        client.wait_for(Banner, "banner after leaving check mode", within=BANNER_WAIT_S)
    except ConnectionLostError:
        state = client.status().state
        if state is MachineState.CHECK:
            raise MachineError(
                f"{client.port}: the controller answered $C but stays in check mode; "
                "send $C again, or reset it (Ctrl-X), before the job"
            ) from None
        log.info("%s: left check mode without a reset (%s)", client.port, state.value)
