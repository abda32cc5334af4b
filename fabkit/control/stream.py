"""Talking to a GRBL 1.1 controller: a serial client, pre-flight checks and the streamer.

:class:`GrblClient` opens a port (any :func:`serial.serial_for_url` string), waits for
the start-up banner and runs send-response commands (``$$``, ``$I``, ``$G``, ``$X``)
and status queries. :func:`preflight` lists what would make a job go wrong before
anything moves. :func:`stream` sends a program by character counting: it keeps the
controller's serial receive buffer full without overrunning it, and stops on the
first ``error:N`` or ``ALARM:N``. The command-line ``stream`` stage consumes this
module; the lines themselves are read with :mod:`fabkit.control.protocol`.
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from fabkit.control.protocol import (
    HOLD,
    RX_BUFFER_BYTES,
    STATUS,
    Alarm,
    Banner,
    Error,
    MachineState,
    Ok,
    Response,
    Setting,
    Status,
    clean_block,
    parse_response,
)
from fabkit.errors import ConnectionLostError, MachineError
from fabkit.gcode.machine import Machine
from fabkit.gcode.simulate import simulate

__all__ = [
    "GrblClient",
    "LineError",
    "StreamResult",
    "preflight",
    "stream",
]

log = logging.getLogger(__name__)

READ_SLICE_S = 0.05
"""How long one read of the port blocks; waits are made of such slices."""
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
        If no GRBL banner arrives within ``timeout_s``.
    """

    def __init__(
        self, port: str, baud: int = 115200, *, timeout_s: float = 5.0
    ) -> None:
        import serial  # adapter: pyserial is imported only here

        self.port = port
        self.timeout_s = float(timeout_s)
        self.banner: Banner | None = None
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
            self._serial = serial.serial_for_url(port, baud, timeout=READ_SLICE_S)
        except (ValueError, *self._serial_errors) as err:
            raise MachineError(f"{port}: cannot open the port: {err}") from err
        deadline = time.monotonic() + self.timeout_s
        while self.banner is None:
            response = self.read_response(deadline)
            if response is None:
                self.close()
                raise ConnectionLostError(
                    f"{port}: no GRBL banner within {self.timeout_s:g} s; expected "
                    "a line like \"Grbl 1.1h ['$' for help]\" (wrong port or baud?)"
                )
            if isinstance(response, Banner):
                self.banner = response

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
            self._serial.flush()
        except self._serial_errors as err:
            raise ConnectionLostError(f"{self.port}: write failed: {err}") from err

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
                    return response
                continue
            if time.monotonic() >= deadline:
                return None
            try:
                waiting = self._serial.in_waiting
                chunk = self._serial.read(max(waiting, 1))
            except self._serial_errors as err:
                raise ConnectionLostError(f"{self.port}: read failed: {err}") from err
            self._buffer += chunk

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
        replies: list[Response] = []
        deadline = time.monotonic() + self.timeout_s
        while True:
            response = self.read_response(deadline)
            if response is None:
                raise ConnectionLostError(
                    f"{self.port}: no reply to {block!r} within {self.timeout_s:g} s"
                )
            replies.append(response)
            if isinstance(response, Ok | Error | Alarm):
                return replies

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
        deadline = time.monotonic() + self.timeout_s
        while True:
            response = self.read_response(deadline)
            if response is None:
                raise ConnectionLostError(
                    f"{self.port}: no status report within {self.timeout_s:g} s"
                )
            if isinstance(response, Status):
                return response
            log.info("%s: while waiting for status: %r", self.port, response)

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
        replies = self.command("$$")
        final = replies[-1]
        if isinstance(final, Error | Alarm):
            raise final.to_exception()
        return {r.number: r.value for r in replies if isinstance(r, Setting)}


# --------------------------------------------------------------- preflight


def preflight(client: GrblClient, machine: Machine, text: str) -> list[str]:
    """What would make ``text`` go wrong on the controller behind ``client``.

    Checks the program with :func:`~fabkit.gcode.simulate.simulate` for
    ``machine``, the controller's settings against ``machine.grbl_settings()``
    (``$32`` laser mode, ``$110``-``$112`` max rates, ``$130``-``$132`` travel
    smaller than the profile's), and that the controller is Idle.

    Parameters
    ----------
    client : GrblClient
        An open connection.
    machine : Machine
        The profile the program was made for.
    text : str
        The whole program.

    Returns
    -------
    list of str
        One sentence per problem; empty when the job may start.
    """
    problems = [
        f"program line {f.line}: "
        + (f"error:{f.code}: " if f.code is not None else "")
        + f.message
        + (f" (and {f.more} more lines)" if f.more else "")
        for f in simulate(text, machine).errors
    ]
    expected = machine.grbl_settings()
    actual = client.settings()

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
                "would stop the job"
            )
        number = 110 + axis
        rate = setting(number)
        want = expected[number]
        if rate is not None and abs(rate - want) > RATE_TOLERANCE * want:
            problems.append(
                f"${number} {name} max rate = {rate:g} mm/min on the controller; "
                f"the profile (and the simulated time) uses {want:g} mm/min"
            )
    state = client.status().state
    if state is MachineState.ALARM:
        problems.append(
            "controller is in Alarm: home it with $H (or unlock it with $X once "
            "you know where the tool is), then check the position"
        )
    elif state is not MachineState.IDLE:
        problems.append(
            f"controller is in state {state.value}; expected Idle before a job"
        )
    return problems


# ------------------------------------------------------------------ stream


@dataclass(frozen=True, slots=True, kw_only=True)
class LineError:
    """The program line the controller refused.

    Attributes
    ----------
    line : int
        1-based line number in the program.
    text : str
        The line as written in the program.
    code : int
        GRBL's error number.
    meaning : str
        What the number means.
    """

    line: int
    text: str
    code: int
    meaning: str

    def __str__(self) -> str:
        return f"line {self.line}: {self.text.strip()!r}: error:{self.code}: {self.meaning}"


@dataclass(frozen=True, slots=True, kw_only=True)
class StreamResult:
    """What happened to a streamed job.

    Attributes
    ----------
    lines_total : int
        Blocks the program holds (comment-only and blank lines excluded).
    lines_sent, lines_acked : int
        Blocks written to the port, and blocks the controller acknowledged
        (``ok`` or ``error:N``).
    last_acked_line : int or None
        Program line number of the last acknowledged block.
    error : LineError or None
        The line the controller refused; streaming stopped there (feed hold sent).
    alarm : Alarm or None
        The alarm that stopped the job.
    in_controller : tuple of int
        Program line numbers sent but not acknowledged when streaming stopped.
    elapsed_s : float
        Wall time of the stream, s.
    """

    lines_total: int
    lines_sent: int
    lines_acked: int
    last_acked_line: int | None
    error: LineError | None = None
    alarm: Alarm | None = None
    in_controller: tuple[int, ...] = ()
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        """Whether every block was sent and acknowledged without error or alarm."""
        return (
            self.error is None
            and self.alarm is None
            and self.lines_acked == self.lines_total
        )


class _StoppedError(Exception):
    """The controller ended the job (internal; never escapes :func:`stream`)."""


def _fits(in_flight_bytes: int, size: int, rx_buffer: int) -> bool:
    """Whether ``size`` more bytes fit: GRBL's ring buffer holds ``rx_buffer - 1``."""
    return in_flight_bytes + size <= rx_buffer - 1


def stream(
    client: GrblClient,
    text: str,
    *,
    rx_buffer: int = RX_BUFFER_BYTES,
    log: Callable[[dict], None] | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> StreamResult:
    """Send a program to the controller by character counting.

    Every block (comments and spaces removed, plus a newline) is sent as soon as it
    fits into the controller's receive buffer next to the blocks already in
    flight; each ``ok`` or ``error:N`` acknowledges the oldest block in flight.
    ``$`` lines are sent alone (send-response): GRBL stops reading while it
    writes its EEPROM. Push messages (``[MSG:]``, status reports) acknowledge
    nothing. Run :func:`preflight` first: blocks already in the controller
    still execute after an error.

    Parameters
    ----------
    client : GrblClient
        An open connection.
    text : str
        The whole program.
    rx_buffer : int, optional
        The controller's serial receive buffer, bytes (``Machine.rx_buffer_bytes``).
    log : callable, optional
        Receives one dict per event (``event`` is ``sent``, ``ack``, ``error`` or
        ``alarm``; ``t`` is a Unix time, s), for the JSON job log.
    on_progress : callable, optional
        Called as ``on_progress(acked, total)`` after each acknowledgement.

    Returns
    -------
    StreamResult
        Counts, and the error or alarm that stopped the job.

    Raises
    ------
    MachineError
        If a block is too long or holds a real-time character (before anything
        is sent).
    ConnectionLostError
        If the port fails, or the controller is silent for ``client.timeout_s``;
        the message names the last acknowledged line.
    """
    emit = log if log is not None else (lambda event: None)
    blocks = [
        (number, line, block)
        for number, line in enumerate(text.splitlines(), start=1)
        if (block := clean_block(line, line_number=number))
    ]
    total = len(blocks)
    line_text = {number: line for number, line, _ in blocks}
    in_flight: collections.deque[tuple[int, str, int]] = collections.deque()
    counts = {"sent": 0, "acked": 0, "bytes": 0}
    last_acked: list[int | None] = [None]
    stopped: dict[str, object] = {}
    start = time.monotonic()
    poll_s = min(1.0, client.timeout_s / 4)

    def lost(reason: str) -> ConnectionLostError:
        if last_acked[0] is None:
            where = "no line was acknowledged"
        else:
            n = last_acked[0]
            where = f"last acknowledged line {n}: {line_text[n].strip()!r}"
        return ConnectionLostError(
            f"{client.port}: {reason} after {counts['sent']} of {total} blocks sent; "
            f"{where}"
        )

    def wait_one() -> None:
        """Handle replies until one acknowledges the oldest block in flight."""
        silent_since = time.monotonic()
        while True:
            now = time.monotonic()
            if now - silent_since >= client.timeout_s:
                raise lost(f"no reply for {client.timeout_s:g} s")
            try:
                response = client.read_response(
                    min(now + poll_s, silent_since + client.timeout_s)
                )
                if response is None:
                    client.write(STATUS)  # a long move acks nothing; ask for life
                    continue
            except ConnectionLostError as err:
                raise lost(f"connection lost ({err})") from err
            silent_since = time.monotonic()
            if isinstance(response, Ok | Error):
                number, line, size = in_flight.popleft()
                counts["bytes"] -= size
                counts["acked"] += 1
                last_acked[0] = number
                if isinstance(response, Error):
                    client.write(HOLD)
                    error = LineError(
                        line=number,
                        text=line,
                        code=response.code,
                        meaning=response.meaning,
                    )
                    emit(
                        {
                            "event": "error",
                            "t": time.time(),
                            "line": number,
                            "code": response.code,
                            "meaning": response.meaning,
                        }
                    )
                    stopped["error"] = error
                    raise _StoppedError
                emit({"event": "ack", "t": time.time(), "line": number})
                if on_progress is not None:
                    on_progress(counts["acked"], total)
                return
            if isinstance(response, Alarm):
                emit(
                    {
                        "event": "alarm",
                        "t": time.time(),
                        "code": response.code,
                        "meaning": response.meaning,
                        "last_acked_line": last_acked[0],
                    }
                )
                stopped["alarm"] = response
                raise _StoppedError
            if isinstance(response, Banner):
                raise lost("the controller reset (banner received)")
            # status reports, [MSG:...] and the like acknowledge nothing

    def send(number: int, block: str) -> None:
        data = block.encode("ascii") + b"\n"
        try:
            client.write(data)
        except ConnectionLostError as err:
            raise lost(f"connection lost ({err})") from err
        in_flight.append((number, line_text[number], len(data)))
        counts["bytes"] += len(data)
        counts["sent"] += 1
        emit(
            {
                "event": "sent",
                "t": time.time(),
                "line": number,
                "block": block,
                "bytes_in_flight": counts["bytes"],
            }
        )

    try:
        for number, _, block in blocks:
            size = len(block) + 1
            if not _fits(0, size, rx_buffer):
                raise MachineError(
                    f"line {number}: block of {size} bytes does not fit the "
                    f"controller's receive buffer of {rx_buffer} bytes"
                )
            if block.startswith("$"):
                while in_flight:
                    wait_one()
                send(number, block)
                while in_flight:
                    wait_one()
                continue
            while not _fits(counts["bytes"], size, rx_buffer):
                wait_one()
            send(number, block)
        while in_flight:
            wait_one()
    except _StoppedError:
        pass
    error = stopped.get("error")
    alarm = stopped.get("alarm")
    return StreamResult(
        lines_total=total,
        lines_sent=counts["sent"],
        lines_acked=counts["acked"],
        last_acked_line=last_acked[0],
        error=error if isinstance(error, LineError) else None,
        alarm=alarm if isinstance(alarm, Alarm) else None,
        in_controller=tuple(number for number, _, _ in in_flight),
        elapsed_s=time.monotonic() - start,
    )
