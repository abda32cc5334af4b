"""The streamer's M0 test agrees with the G-code parser on every block.

The streamer looks for the program pause with a regular expression on the cleaned
block (to keep the per-line cost of long streams down); here random blocks mixing
M words with and without leading zeros (M0, M00, M05, M01, M30, M002 ...) with other
words, in any case and spacing, must give the same verdict as ``0 in
parse_line(block).m``.
"""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from fabkit.control.protocol import clean_block
from fabkit.control.stream import _PAUSE
from fabkit.errors import FabkitError
from fabkit.gcode.parser import parse_line

m_codes = st.sampled_from([0, 1, 2, 3, 4, 5, 7, 8, 9, 30, 56, 62, 100])
zeros = st.integers(0, 2)


@st.composite
def blocks(draw):
    words = []
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["M", "G", "X", "F", "S"]))
        if kind == "M":
            words.append(
                f"{draw(st.sampled_from('Mm'))}{'0' * draw(zeros)}{draw(m_codes)}"
            )
        elif kind == "G":
            words.append(f"G{draw(st.sampled_from(['0', '1', '90', '21']))}")
        else:
            value = draw(st.floats(0, 500, allow_nan=False)).__round__(3)
            words.append(f"{kind}{value:g}")
    spacing = draw(st.sampled_from(["", " ", "  "]))
    return spacing.join(words)


@given(text=blocks())
@settings(max_examples=400, deadline=None)
def test_the_pause_test_agrees_with_the_parser(text):
    try:
        parsed = parse_line(text)
    except FabkitError:
        return  # e.g. two M words of one modal group: GRBL refuses it, nothing pauses
    block = clean_block(text)
    assert bool(_PAUSE.search(block)) == (0 in parsed.m), (text, block, parsed.m)


def test_known_blocks():
    for text, pause in [
        ("M0", True),
        ("M00", True),
        ("m000", True),
        ("G0 X10 M0", True),
        ("M05", False),
        ("M01", False),
        ("M30", False),
        ("M002", False),
        ("M100", False),
        ("X0 M3 S100", False),
    ]:
        assert bool(_PAUSE.search(clean_block(text))) is pause, text
