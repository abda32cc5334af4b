"""Keys pressed while a job streams: fabkit.control.keys, on a real pseudo terminal."""

from __future__ import annotations

import io
import os
import queue
import termios

import pytest

from fabkit.control.keys import KeyReader, override_commands
from fabkit.control.protocol import (
    OVERRIDE_COMMANDS,
    RAPID_OVERRIDE_25,
    RAPID_OVERRIDE_50,
    RAPID_OVERRIDE_RESET,
)

DEADLINE_S = 5.0


def test_every_key_sends_overrides_only_and_r_steps_the_rapids_on():
    for key in "+=-f><.,s0":
        commands = override_commands(key, None)
        assert commands, key
        assert all(c in OVERRIDE_COMMANDS for c in commands), key
    assert [OVERRIDE_COMMANDS[c] for c in override_commands("0", None)] == [
        "feed 100 %",
        "rapids 100 %",
        "spindle 100 %",
    ]
    steps = {100: RAPID_OVERRIDE_50, 50: RAPID_OVERRIDE_25, 25: RAPID_OVERRIDE_RESET}
    for now, expected in steps.items():
        assert override_commands("r", (100, now, 100)) == (expected,)
    assert override_commands("r", None) == (RAPID_OVERRIDE_50,)  # not known: 100 %
    for key in "xq \n\x1b!~?":  # no hold, resume or reset from a stray key
        assert override_commands(key, None) == ()


@pytest.fixture
def terminal():
    """A pseudo terminal: (the program's side as a file, the keyboard's fd)."""
    keyboard, side = os.openpty()
    stream = os.fdopen(side, "r", closefd=True)
    yield stream, keyboard
    stream.close()
    os.close(keyboard)


def test_keys_are_read_one_at_a_time_and_the_terminal_is_put_back(terminal):
    stream, keyboard = terminal
    before = termios.tcgetattr(stream.fileno())
    pressed: queue.Queue[str] = queue.Queue()
    with KeyReader(pressed.put, stream) as reader:
        assert reader.active
        mode = termios.tcgetattr(stream.fileno())
        assert not mode[3] & termios.ICANON  # no Enter needed
        assert not mode[3] & termios.ECHO
        assert mode[3] & termios.ISIG  # Ctrl-C still holds the machine
        os.write(keyboard, b"++-r")
        keys = [pressed.get(timeout=DEADLINE_S) for _ in range(4)]
    assert keys == ["+", "+", "-", "r"]
    assert termios.tcgetattr(stream.fileno()) == before


def test_a_question_while_paused_gets_its_line_and_no_key_is_taken(terminal):
    stream, keyboard = terminal
    before = termios.tcgetattr(stream.fileno())
    pressed: queue.Queue[str] = queue.Queue()
    with KeyReader(pressed.put, stream) as reader:
        with reader.paused():
            assert termios.tcgetattr(stream.fileno()) == before  # line input again
            os.write(keyboard, b"r\n")
            assert stream.readline() == "r\n"  # the question's answer, whole
        os.write(keyboard, b"+")
        assert pressed.get(timeout=DEADLINE_S) == "+"
    assert pressed.empty()  # the "r" of the answer never became a key


def test_without_a_terminal_nothing_is_read():
    with KeyReader(lambda key: pytest.fail(key), io.StringIO("+++")) as reader:
        assert not reader.active
        with reader.paused():
            pass
