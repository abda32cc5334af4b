"""Keys the operator presses while a job streams: overrides of feed, rapids and spindle.

``fabkit send`` reads single key presses from its terminal while the job runs
(:class:`KeyReader`) and turns each into GRBL 1.1's real-time override bytes
(:func:`override_commands`), which the :class:`~fabkit.control.stream.Streamer` sends
at once. The controller keeps feed and spindle within 10-200 %, so a key pressed at
the limit changes nothing; its next status report says what it took.

========  ===========================================================
key       does
========  ===========================================================
``+ =``   feed +10 %
``-``     feed -10 %
``f``     feed back to 100 %
``> .``   spindle speed (a laser's power) +10 %
``< ,``   spindle speed (a laser's power) -10 %
``s``     spindle back to 100 %
``r``     rapids 100 -> 50 -> 25 -> 100 %
``0``     feed, rapids and spindle back to 100 %
========  ===========================================================

Ctrl-C stays the feed hold: the terminal keeps its signals (cbreak mode, not raw).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import sys
import termios
import threading
import tty
from collections.abc import Callable, Iterator
from typing import IO

from fabkit.control.protocol import (
    FEED_OVERRIDE_MINUS_10,
    FEED_OVERRIDE_PLUS_10,
    FEED_OVERRIDE_RESET,
    RAPID_OVERRIDE_25,
    RAPID_OVERRIDE_50,
    RAPID_OVERRIDE_RESET,
    SPINDLE_OVERRIDE_MINUS_10,
    SPINDLE_OVERRIDE_PLUS_10,
    SPINDLE_OVERRIDE_RESET,
)

__all__ = ["KEY_HELP", "KeyReader", "override_commands"]

log = logging.getLogger(__name__)

_KEYS: dict[str, tuple[bytes, ...]] = {
    "+": (FEED_OVERRIDE_PLUS_10,),
    "=": (FEED_OVERRIDE_PLUS_10,),  # + without shift on most layouts
    "-": (FEED_OVERRIDE_MINUS_10,),
    "f": (FEED_OVERRIDE_RESET,),
    ">": (SPINDLE_OVERRIDE_PLUS_10,),
    ".": (SPINDLE_OVERRIDE_PLUS_10,),
    "<": (SPINDLE_OVERRIDE_MINUS_10,),
    ",": (SPINDLE_OVERRIDE_MINUS_10,),
    "s": (SPINDLE_OVERRIDE_RESET,),
    "0": (FEED_OVERRIDE_RESET, RAPID_OVERRIDE_RESET, SPINDLE_OVERRIDE_RESET),
}
_NEXT_RAPID = {100: RAPID_OVERRIDE_50, 50: RAPID_OVERRIDE_25, 25: RAPID_OVERRIDE_RESET}

KEY_HELP = (
    "keys while it runs: + - feed 10 % up or down, f feed 100 %; > < spindle "
    "(laser power) 10 % up or down, s spindle 100 %; r rapids 100/50/25 %; 0 all "
    "100 %; Ctrl-C holds"
)
"""One line that says what the keys do, printed before a job streams."""


def override_commands(
    key: str, overrides: tuple[int, int, int] | None
) -> tuple[bytes, ...]:
    r"""The override bytes ``key`` sends; empty for a key that does nothing.

    ``overrides`` is the controller's feed, rapid and spindle override as last
    reported (None: not known, taken as 100 %); ``r`` steps the rapid override on
    from it.

    Examples
    --------
    >>> override_commands("+", None)
    (b'\x91',)
    >>> override_commands("r", (100, 50, 100))
    (b'\x97',)
    >>> override_commands("x", None)
    ()
    """
    if key == "r":
        rapid = overrides[1] if overrides is not None else 100
        return (_NEXT_RAPID.get(rapid, RAPID_OVERRIDE_RESET),)
    return _KEYS.get(key, ())


class KeyReader:
    """Key presses on a terminal, each handed to ``on_key`` from a background thread.

    Used as a context manager: on entry the terminal goes to cbreak mode (a key is
    read when pressed, without Enter or echo; Ctrl-C still interrupts), on exit it
    is put back as it was. On anything that is not a terminal, or from a process
    in the background, it reads nothing.
    :meth:`paused` gives the terminal back to line input for a question.

    Parameters
    ----------
    on_key : callable
        Called with each key, a one-character str.
    stream : file, optional
        The terminal (default: standard input).
    """

    POLL_S = 0.1
    """How long one wait for a key lasts; :meth:`paused` waits at most this long."""

    def __init__(self, on_key: Callable[[str], None], stream: IO | None = None) -> None:
        self._on_key = on_key
        self._stream = stream if stream is not None else sys.stdin
        self._fd: int | None = None
        self._saved: list | None = None
        self._lock = threading.Lock()  # held while a key may be read
        self._paused = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def active(self) -> bool:
        """Whether keys are being read (the stream is a terminal)."""
        return self._thread is not None

    def __enter__(self) -> KeyReader:
        try:
            fd = self._stream.fileno()
        except (AttributeError, OSError, ValueError):  # pytest's captured stdin
            return self
        if not os.isatty(fd):
            return self
        # in the background (`fabkit send ... --yes &`) changing or reading the
        # terminal would stop the process (SIGTTOU, SIGTTIN): no keys then
        with contextlib.suppress(OSError):  # not our controlling terminal: no such rule
            if os.tcgetpgrp(fd) != os.getpgrp():
                return self
        self._fd = fd
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self._thread = threading.Thread(
            target=self._run, name="fabkit-keys", daemon=True
        )
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.POLL_S + 1.0)
            self._thread = None
        self._restore()

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        """The terminal as it was (line input, echo) while the block runs."""
        if self._fd is None:
            yield
            return
        with self._lock:  # no read is under way once this is held
            self._paused = True
            self._restore()
        try:
            yield
        finally:
            with self._lock:
                if not self._stop.is_set():
                    tty.setcbreak(self._fd)
                self._paused = False

    def _restore(self) -> None:
        if self._fd is not None and self._saved is not None:
            with contextlib.suppress(termios.error):
                termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)

    def _run(self) -> None:
        fd = self._fd
        while not self._stop.is_set():
            key = None
            with self._lock:
                if not self._paused:
                    ready, _, _ = select.select([fd], [], [], self.POLL_S)
                    if ready:
                        data = os.read(fd, 1)
                        if not data:  # the terminal is gone
                            return
                        key = data.decode("latin-1")
            if key is not None:
                try:
                    self._on_key(key)
                except Exception:  # a key must never end the reading, nor the job
                    log.exception("fabkit: key %r", key)
            elif self._paused:
                self._stop.wait(self.POLL_S)
