"""Tests for fabkit.control.protocol: GRBL 1.1 replies, formatting, clean blocks."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fabkit.control import protocol as p
from fabkit.control.protocol import MachineState as S
from fabkit.errors import MachineError
from fabkit.gcode.codes import ALARM_CODES, ERROR_CODES

ZERO = (0.0, 0.0, 0.0)

# (line as GRBL 1.1 sends it, expected message, whether format_response gives it back)
REPLIES = [
    ("ok", p.Ok(), True),
    ("error:20", p.Error(20, ERROR_CODES[20]), True),
    ("ALARM:2", p.Alarm(2, ALARM_CODES[2]), True),
    ("Grbl 1.1h ['$' for help]", p.Banner("1.1h"), True),
    ("GrblHAL 1.1f ['$' or '$HELP' for help]", p.Banner("1.1f", "grblHAL"), False),
    (
        "Grbl 3.7 [FluidNC v3.7.12 (wifi) '$' for help]",
        p.Banner("3.7", "FluidNC"),
        False,
    ),
    (
        "<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>",
        p.Status(state=S.IDLE, mpos=ZERO, feed=0.0, spindle=0.0, wco=ZERO),
        True,
    ),
    (
        "<Run|MPos:12.500,-3.250,-1.000|Bf:15,128|Ln:42|FS:600,12000|Ov:100,100,100|A:SF>",
        p.Status(
            state=S.RUN,
            mpos=(12.5, -3.25, -1.0),
            buffer_blocks=15,
            buffer_bytes=128,
            line_number=42,
            feed=600.0,
            spindle=12000.0,
            overrides=(100, 100, 100),
            accessories="SF",
        ),
        True,
    ),
    (
        "<Run|WPos:1.000,2.000,3.000|Bf:0,54|F:1500|Pn:Z|Ov:120,50,90|A:CM>",
        p.Status(
            state=S.RUN,
            wpos=(1.0, 2.0, 3.0),
            buffer_blocks=0,
            buffer_bytes=54,
            feed=1500.0,
            pins="Z",
            overrides=(120, 50, 90),
            accessories="CM",
        ),
        True,
    ),
    (
        "<Hold:0|MPos:5.000,5.000,-2.000|FS:0,8000>",
        p.Status(
            state=S.HOLD, sub_state=0, mpos=(5.0, 5.0, -2.0), feed=0.0, spindle=8000.0
        ),
        True,
    ),
    (
        "<Hold:1|WPos:5.000,5.000,-2.000|FS:340,8000|Pn:H>",
        p.Status(
            state=S.HOLD,
            sub_state=1,
            wpos=(5.0, 5.0, -2.0),
            feed=340.0,
            spindle=8000.0,
            pins="H",
        ),
        True,
    ),
    (
        "<Door:1|MPos:0.000,0.000,0.000|FS:0,0|Pn:D>",
        p.Status(state=S.DOOR, sub_state=1, mpos=ZERO, feed=0.0, spindle=0.0, pins="D"),
        True,
    ),
    (
        "<Alarm|MPos:-1.000,0.000,0.000|FS:0,0|Pn:XYZ>",
        p.Status(
            state=S.ALARM, mpos=(-1.0, 0.0, 0.0), feed=0.0, spindle=0.0, pins="XYZ"
        ),
        True,
    ),
    (
        "<Jog|WPos:0.0000,0.0000,0.0000|FS:10.5,0>",  # inches ($13=1): 4 decimals
        p.Status(state=S.JOG, wpos=ZERO, feed=10.5, spindle=0.0),
        False,
    ),
    ("<Check|MPos:0.000,0.000,0.000|FS:0,0>", None, True),
    ("<Home|MPos:0.000,0.000,0.000|FS:0,0>", None, True),
    ("<Sleep|MPos:0.000,0.000,0.000|FS:0,0>", None, True),
    ("[MSG:'$H'|'$X' to unlock]", p.Message("'$H'|'$X' to unlock"), True),
    ("[MSG:Caution: Unlocked]", p.Message("Caution: Unlocked"), True),
    (
        "[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]",
        p.ParserState(
            ("G0", "G54", "G17", "G21", "G90", "G94", "M5", "M9", "T0", "F0", "S0")
        ),
        True,
    ),
    ("[VER:1.1h.20190825:]", p.Version("1.1h.20190825", ""), True),
    ("[VER:1.1h.20190825:my router]", p.Version("1.1h.20190825", "my router"), True),
    ("[OPT:V,15,128]", p.Options("V", 15, 128), True),
    ("[OPT:VL,15,128]", p.Options("VL", 15, 128), True),
    ("$110=5000.000", p.Setting(110, 5000.0), True),
    ("$10=1", p.Setting(10, 1.0), True),
    ("$22=0", p.Setting(22, 0.0), True),
    ("$130=200.000", p.Setting(130, 200.0), True),
    ("[G54:0.000,0.000,0.000]", p.Offsets("G54", ZERO), True),
    ("[G92:-10.000,2.500,0.000]", p.Offsets("G92", (-10.0, 2.5, 0.0)), True),
    ("[TLO:0.000]", p.Offsets("TLO", (0.0,)), True),
    # grblHAL's default build: one value per axis
    ("[TLO:0.000,0.000,1.500]", p.Offsets("TLO", (0.0, 0.0, 1.5)), True),
    ("[PRB:0.000,0.000,0.000:0]", p.Offsets("PRB", ZERO, is_probe_ok=False), True),
    ("[PRB:1.000,2.000,-7.125:1]", p.Offsets("PRB", (1.0, 2.0, -7.125), True), True),
    (
        "[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]",
        p.Feedback(
            "HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x"
        ),
        True,
    ),
    ("[echo:G1X1]", p.Feedback("echo:G1X1"), True),
    ("[OPT:V,x,128]", p.Feedback("OPT:V,x,128"), True),  # malformed known kind
    (">G54:ok", p.Unknown(">G54:ok"), True),  # start-up block executed
    ("$N0=", p.Unknown("$N0="), True),
    ("<Foo|MPos:0.000,0.000,0.000>", p.Unknown("<Foo|MPos:0.000,0.000,0.000>"), True),
    ("<Idle|MPos:a,b,c>", p.Unknown("<Idle|MPos:a,b,c>"), True),
    ("<Idle|FS:0,0|F:0>", p.Unknown("<Idle|FS:0,0|F:0>"), True),
    ("<Hold:x|MPos:0,0,0>", p.Unknown("<Hold:x|MPos:0,0,0>"), True),
    ("error:", p.Unknown("error:"), True),
    ("", p.Unknown(""), True),
]


@pytest.mark.parametrize(("line", "expected", "round_trips"), REPLIES)
def test_parse_real_replies(line, expected, round_trips):
    parsed = p.parse_response(line + "\r\n")
    if expected is not None:
        assert parsed == expected
    else:
        assert isinstance(parsed, p.Status)
    if round_trips:
        assert p.format_response(parsed) == line


@pytest.mark.parametrize(
    ("line", "state"),
    [(f"<{s.value}|MPos:0.000,0.000,0.000|FS:0,0>", s) for s in S],
)
def test_every_state_is_read(line, state):
    status = p.parse_response(line)
    assert status.state is state
    assert status.sub_state is None


def test_status_keeps_only_what_was_given():
    status = p.parse_response("<Idle|WPos:1.000,2.000,3.000|FS:0,0>")
    assert status.mpos is None
    assert status.wco is None
    assert status.wpos == (1.0, 2.0, 3.0)
    assert status.buffer_blocks is None
    assert status.line_number is None
    assert status.pins is None
    assert status.overrides is None
    assert status.accessories is None


def test_status_keeps_fields_of_other_firmware():
    line = "<Idle|MPos:0.000,0.000,0.000|FS:0,0|SD:4.5,file.nc>"
    status = p.parse_response(line)
    assert status.extras == (("SD", "4.5,file.nc"),)
    assert p.format_status(status) == line


def test_error_and_alarm_meanings_come_from_codes_and_raise_machine_error():
    error, alarm = p.parse_response("error:22"), p.parse_response("ALARM:1")
    assert error.meaning == ERROR_CODES[22]
    assert alarm.meaning == ALARM_CODES[1]
    assert p.parse_response("error:99").meaning.startswith("not a GRBL 1.1 error (")
    assert isinstance(error.to_exception(), MachineError)
    assert "error:22" in str(error.to_exception())
    assert "ALARM:1" in str(alarm.to_exception())


def test_format_helpers():
    assert p.format_ok() == "ok"
    assert p.format_error(p.Error(9)) == p.format_error(9) == "error:9"
    assert p.format_alarm(p.Alarm(3)) == p.format_alarm(3) == "ALARM:3"
    assert p.format_banner(p.Banner("1.1h")) == "Grbl 1.1h ['$' for help]"
    assert p.format_message(p.Message("Pgm End")) == "[MSG:Pgm End]"
    assert p.format_version(p.Version("1.1h.20190825")) == "[VER:1.1h.20190825:]"
    assert p.format_options(p.Options("V", 15, 128)) == "[OPT:V,15,128]"
    assert p.format_parser_state(p.ParserState(("G0", "G54"))) == "[GC:G0 G54]"
    assert p.format_setting(p.Setting(110, 5000)) == "$110=5000.000"
    assert p.format_setting(p.Setting(1, 25)) == "$1=25"
    assert (
        p.format_offsets(p.Offsets("G54", (-0.0001, 0, 1))) == "[G54:0.000,0.000,1.000]"
    )
    assert p.format_offsets(p.Offsets("G28", (1, 2, 3)), decimals=4) == (
        "[G28:1.0000,2.0000,3.0000]"
    )


def test_realtime_bytes():
    assert (p.STATUS, p.HOLD, p.RESUME, p.RESET) == (b"?", b"!", b"~", b"\x18")
    assert (p.SAFETY_DOOR, p.JOG_CANCEL) == (b"\x84", b"\x85")
    assert p.FEED_OVERRIDE_RESET == b"\x90"
    assert p.SPINDLE_STOP_TOGGLE == b"\x9e"
    assert (p.COOLANT_FLOOD_TOGGLE, p.COOLANT_MIST_TOGGLE) == (b"\xa0", b"\xa1")
    assert all(len(cmd) == 1 and p.is_realtime(cmd[0]) for cmd in p.REALTIME_COMMANDS)
    assert len(p.REALTIME_COMMANDS) == 22
    assert not any(p.is_realtime(b) for b in b"G0123456789XYZ.-$=()\n\r ")


@pytest.mark.parametrize(
    ("line", "block"),
    [
        ("G1 X10 Y-2.5 F600\r\n", "G1X10Y-2.5F600"),
        ("g0 z5 (lift) ; then move\n", "G0Z5"),
        ("(header comment)", ""),
        ("; only a comment", ""),
        ("   \t\r\n", ""),
        ("G1 X1 (unclosed comment runs to the end", "G1X1"),
        ("(a;b) G4 P0.5", "G4P0.5"),
        ("$H", "$H"),
        ("$J=G91 X-5 F300", "$J=G91X-5F300"),
        ("M3 S12000 (spindle ? on!)", "M3S12000"),
        ("G1 X1 ; ~ and ? in a comment are fine", "G1X1"),
    ],
)
def test_clean_block(line, block):
    assert p.clean_block(line) == block


def test_clean_block_refuses_long_lines_and_names_the_length():
    line = "G1 " + "X1.000000000 " * 8  # 98 characters unspaced
    block_length = len(line.replace(" ", ""))
    assert block_length > p.MAX_BLOCK_CHARS
    with pytest.raises(
        MachineError, match=rf"line 7: block is {block_length} characters"
    ):
        p.clean_block(line, line_number=7)
    assert len(p.clean_block("G1" + "X1" * 38 + "Y")) == p.MAX_BLOCK_CHARS


@pytest.mark.parametrize("line", ["G1 X1 !", "G1 X1?", "~", "G1 X1\x18", "G1 X1 °"])
def test_clean_block_refuses_realtime_characters_outside_comments(line):
    with pytest.raises(MachineError, match="real-time"):
        p.clean_block(line)


# --- Properties --------------------------------------------------------------------

_GRBLISH = st.text(
    alphabet="<>[]|:,.-+0123456789 MPosWCOFSBfLnPvAIdleRunHoldDrrGCVERTLOPB$=okerrorALARM",
    max_size=60,
)
_PREFIXES = st.sampled_from(
    [
        "",
        "<Idle|",
        "<Hold:",
        "[",
        "[PRB:",
        "[OPT:",
        "[VER:",
        "[G54:",
        "$",
        "error:",
        "ALARM:",
    ]
)


@given(st.one_of(st.text(), st.builds(lambda a, b: a + b, _PREFIXES, _GRBLISH)))
def test_parse_response_never_raises(line):
    response = p.parse_response(line)
    assert isinstance(response, p.Response)
    assert isinstance(p.format_response(response), str)


_COORD = st.integers(-(10**7), 10**7).map(lambda n: n / 1000)
_AXES = st.none() | st.tuples(_COORD, _COORD, _COORD)
_RATE = st.integers(0, 60_000).map(float)


def _letters(alphabet):
    return st.none() | st.sets(st.sampled_from(alphabet), min_size=1).map(
        lambda s: "".join(c for c in alphabet if c in s)
    )


_STATUS = st.builds(
    p.Status,
    state=st.sampled_from(S),
    sub_state=st.none() | st.integers(0, 3),
    mpos=_AXES,
    wpos=_AXES,
    wco=_AXES,
    feed=st.none() | _RATE,
    spindle=st.none() | _RATE,
    buffer_blocks=st.integers(0, 35),
    buffer_bytes=st.integers(0, 128),
    line_number=st.none() | st.integers(0, 9_999_999),
    pins=_letters("XYZPDHRS"),
    overrides=st.none() | st.tuples(*[st.integers(10, 200)] * 3),
    accessories=_letters("SCFM"),
).filter(lambda s: s.feed is not None or s.spindle is None)


@given(_STATUS)
def test_format_status_round_trips(status):
    line = p.format_status(status)
    assert line.startswith("<")
    assert line.endswith(">")
    assert p.parse_response(line) == status


_WORD = st.tuples(st.sampled_from("GMXYZFSPIJKRT"), st.integers(0, 9999)).map(
    lambda t: f"{t[0]}{t[1]}"
)
_COMMENT = st.text(alphabet=st.characters(blacklist_characters="()"), max_size=10).map(
    lambda s: f"({s})"
)


@given(
    st.lists(
        st.tuples(_WORD, st.sampled_from(["", " ", "\t"]), st.booleans()), max_size=8
    ),
    st.none() | st.text(max_size=20),
    _COMMENT,
)
def test_clean_block_on_generated_lines(words, tail, comment):
    line = "".join(
        (word.lower() if lower else word) + space + (comment if i == 0 else "")
        for i, (word, space, lower) in enumerate(words)
    )
    if tail is not None:
        line += ";" + tail
    expected = "".join(word for word, _, _ in words).upper()
    if len(expected) > p.MAX_BLOCK_CHARS:
        with pytest.raises(MachineError, match=f"block is {len(expected)} characters"):
            p.clean_block(line)
    else:
        assert p.clean_block(line + "\r\n") == expected


@given(st.text(alphabet=st.characters(codec="ascii"), max_size=120))
def test_clean_block_output_is_sendable(line):
    try:
        block = p.clean_block(line)
    except MachineError:
        return
    assert len(block) <= p.MAX_BLOCK_CHARS
    assert block == block.upper()
    assert "(" not in block
    assert ";" not in block
    assert all(" " < c <= "\x7e" and not p.is_realtime(ord(c)) for c in block)
    assert p.clean_block(block) == block


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        # GRBL 0.9 and forks that say it in words: still a refusal, still an alarm
        ("error: Unsupported statement", p.Error(0, "Unsupported statement")),
        ("error:Bad number format", p.Error(0, "Bad number format")),
        ("ALARM: Hard/soft limit", p.Alarm(0, "Hard/soft limit")),
        # a noise byte on the line does not lose the reply
        ("\x00ok", p.Ok()),
        ("ok\x00\r\n", p.Ok()),
        ("\x13error:9", p.Error(9, ERROR_CODES[9])),
        # grblHAL with spindle feedback: FS carries the actual speed as well
        (
            "<Run|MPos:1.000,2.000,3.000|FS:600,12000,11980>",
            p.Status(state=S.RUN, mpos=(1.0, 2.0, 3.0), feed=600.0, spindle=12000.0),
        ),
    ],
)
def test_replies_from_other_firmware_and_noisy_lines(line, expected):
    assert p.parse_response(line) == expected


@pytest.mark.parametrize(
    "line",
    [
        "<Run|MPos:1.000,2.000|FS:0,0>",  # cut short: no Z
        "<Idle|WPos:5.000|FS:0,0>",
        "<Idle|MPos:1,2,3|WCO:0,0>",
        "<Idle|MPos:1,2,3|FS:600>",
    ],
)
def test_a_status_report_cut_short_is_not_a_position(line):
    assert isinstance(p.parse_response(line), p.Unknown)


def test_the_controllers_frames_are_said_once_over_the_lines_they_refuse():
    # each refused line repeated the 150-character frame (G-code sweep, L4)
    from types import SimpleNamespace

    from fabkit.control.stream import _dry_run_problems

    errors = [
        SimpleNamespace(line=n, code=33, message="arc end off the circle", more=0)
        for n in (3, 7, 9)
    ]
    said = _dry_run_problems(
        SimpleNamespace(errors=errors), "from the controller's frames (X): ", "again: "
    )
    assert said == [
        "from the controller's frames (X): program line 3: error:33: arc end off the "
        "circle",
        "again: program line 7: error:33: arc end off the circle",
        "again: program line 9: error:33: arc end off the circle",
    ]
    assert _dry_run_problems(SimpleNamespace(errors=errors[:1]), "p: ") == [
        "p: program line 3: error:33: arc end off the circle"
    ]
