"""The process pools' helper: results by key, in order if asked, a killed worker in a line."""

from __future__ import annotations

import os
import signal

import pytest

from fabkit.errors import DesignError, SolverError, each_in_processes


def _square(key, value):
    return value * value


def _killed(key, value):
    if key == "dies":
        os.kill(os.getpid(), signal.SIGKILL)  # as the system's out-of-memory killer
    return value


def _refused(key, value):
    if key == "bad":
        raise DesignError(f"{key}: refused")
    return value


TASKS = [(f"t{k}", k) for k in range(12)]


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_every_task_once_and_in_order_when_asked(workers):
    got = list(each_in_processes(_square, TASKS, workers, str, ordered=True))
    assert got == [(key, value * value) for key, value in TASKS]
    unordered = dict(each_in_processes(_square, TASKS, workers, str))
    assert unordered == {key: value * value for key, value in TASKS}


def test_a_worker_the_system_ends_is_one_line_naming_the_task():
    # a broken pool fails every task not done yet: the first of those seen is named
    tasks = [("fine", 1), ("dies", 2), ("after", 3)]
    with pytest.raises(SolverError, match=r"^the worker making (dies|after) was "):
        list(
            each_in_processes(
                _killed, tasks, 2, lambda k: f"the worker making {k} was stopped"
            )
        )


@pytest.mark.parametrize("workers", [1, 2])
def test_a_task_that_raises_raises_as_it_would_here(workers):
    tasks = [("ok", 1), ("bad", 2), ("ok2", 3)]
    with pytest.raises(DesignError, match=r"^bad: refused$"):
        list(each_in_processes(_refused, tasks, workers, str, ordered=True))
