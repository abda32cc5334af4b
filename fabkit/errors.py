"""The exception types of fabkit.

Every error a user can cause derives from :class:`FabkitError`; the command-line interface
prints such an error as one line and exits with status 1. The builtin mixins keep
``except ValueError`` and ``except RuntimeError`` working for library callers.
Messages name where the problem is, then what is wrong, then what was expected.
And the process pools' own: a worker that Ctrl-C or the system ends says so in one
line (:func:`quiet_worker`, :func:`each_in_processes`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = [
    "ConnectionLostError",
    "FabkitError",
    "GCodeError",
    "InvalidInputError",
    "MachineError",
    "NestingError",
    "ProfileError",
    "SolverError",
    "TopologyError",
    "counted",
    "each_in_processes",
    "quiet_worker",
]


class FabkitError(Exception):
    """Base class of every error fabkit raises on purpose."""


class InvalidInputError(FabkitError, ValueError):
    """An input file or argument cannot be used as it is."""


class TopologyError(InvalidInputError):
    """A mesh has the wrong topology: open, non-manifold, several parts, or invalid cells."""


class DesignError(InvalidInputError):
    """A beam design cannot be made into parts.

    A beam that its joint cylinders leave nothing of, or with no room for its tie
    holes. Another tessellation (``--seed``), longer beams or fewer sites may give a
    design that can.
    """


class ProfileError(FabkitError, ValueError):
    """A machine or material profile is missing, malformed or out of range."""


class SolverError(FabkitError, RuntimeError):
    """An algorithm could not reach a result that meets its guarantees."""


class NestingError(FabkitError, RuntimeError):
    """Parts could not be placed on the sheets; ``part_ids`` names them."""

    def __init__(self, message: str, part_ids: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.part_ids = tuple(part_ids)


class GCodeError(FabkitError, ValueError):
    """A G-code line is not accepted; ``line_number`` is 1-based, ``code`` GRBL's error."""

    def __init__(
        self, message: str, line_number: int | None = None, code: int | None = None
    ):
        super().__init__(message)
        self.line_number = line_number
        self.code = code


class MachineError(FabkitError, RuntimeError):
    """The controller answered with an error or an alarm, or cannot be used."""


class ConnectionLostError(MachineError):
    """The connection to the controller was lost.

    ``stop``: where a stream stood when it was lost, for the hint on where to resume
    (a :class:`fabkit.control.stream.StopPoint`, which this module, below every
    other, does not import), or None.
    """

    def __init__(self, message: str, *, stop: object | None = None) -> None:
        super().__init__(message)
        self.stop = stop


def counted(n: int, singular: str, plural: str | None = None) -> str:
    """``n`` and the noun in the number it takes, for messages.

    Examples
    --------
    >>> counted(1, "hole"), counted(3, "hole"), counted(1, "vertex", "vertices")
    ('1 hole', '3 holes', '1 vertex')
    """
    return f"{n} {singular if n == 1 else (plural or singular + 's')}"


def quiet_worker() -> None:
    """A process pool's initializer: Ctrl-C ends the worker without a traceback.

    Ctrl-C reaches every process of the terminal's group; a worker waiting for its
    next task printed the KeyboardInterrupt's traceback from the multiprocessing
    machinery. The main process says "interrupted" and exits 130 itself.
    """
    import os
    import signal

    signal.signal(signal.SIGINT, lambda *_: os._exit(130))
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the CLI's handler, forked


def each_in_processes(
    work: Callable,
    tasks: Sequence[tuple],
    workers: int,
    stopped: Callable[[Any], str],
    *,
    ordered: bool = False,
) -> Iterator[tuple[Any, Any]]:
    """``(key, work(*task))`` for every task, in ``workers`` processes (1: here).

    A task's first item is its key. Results come as they are done, or, ``ordered``,
    in the order of ``tasks`` (then the first task that raises raises, as it would
    one after another here). A worker the system ends (out of memory, most likely)
    is a :class:`SolverError` saying ``stopped(key)``, without a traceback.
    """
    if workers <= 1:
        for task in tasks:
            yield task[0], work(*task)
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(workers, initializer=quiet_worker) as pool:
        futures = {pool.submit(work, *task): task[0] for task in tasks}
        for future in futures if ordered else as_completed(futures):
            try:
                result = future.result()
            except BrokenProcessPool:
                raise SolverError(stopped(futures[future])) from None
            yield futures[future], result
