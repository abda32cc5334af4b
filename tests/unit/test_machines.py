"""Machine profiles: the bundled ones load with sane values; mistakes get one line."""

from __future__ import annotations

import dataclasses
import re

import pytest

from fabkit.config import bundled_dir
from fabkit.errors import InvalidInputError, ProfileError
from fabkit.gcode.machine import (
    DEFAULT_MACHINE,
    Laser,
    Machine,
    Spindle,
    list_machines,
    load_machine,
)
from fabkit.gcode.program import Kinematics

BUNDLED = {
    "generic-router-800",
    "desktop-router-300",
    "diode-laser-400",
    "co2-laser-600",
}

ROUTER = """\
schema = 1
name = "test-router"
kind = "router"
controller = "grbl"

[work_area]
travel_mm = [800, 600, 100]
machine_zero = "max"
work_origin_mm = [-790, -590, -80]

[motion]
max_rate_mm_min = [5000, 5000, 1500]
acceleration_mm_s2 = [250, 250, 100]
junction_deviation_mm = 0.01
arc_tolerance_mm = 0.002

[spindle]
rpm_min = 0
rpm_max = 24000
s_min = 0
s_max = 24000
spin_up_s = 4

[connection]
port = "/dev/ttyACM0"
baud_rate = 115200
rx_buffer_bytes = 128
planner_blocks = 15
"""

LASER = """\
schema = 1
name = "test-laser"
kind = "laser"
controller = "grbl"

[work_area]
travel_mm = [400, 300, 1]
machine_zero = "min"
work_origin_mm = [10, 20, 0]

[motion]
max_rate_mm_min = [6000, 6000, 600]
acceleration_mm_s2 = [1500, 1200, 50]

[laser]
s_min = 0
s_max = 1000
laser_mode = true
air_assist = "M8"
"""


def _write(tmp_path, text, name="bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _line(text: str, needle: str) -> int:
    """The 1-based line of ``text`` that contains ``needle``."""
    return next(n for n, line in enumerate(text.splitlines(), 1) if needle in line)


# -- the bundled profiles -----------------------------------------------------------


def test_the_bundled_machines_are_listed():
    assert set(list_machines()) >= BUNDLED
    assert list_machines() == sorted(list_machines())
    assert DEFAULT_MACHINE in list_machines()
    assert load_machine().name == DEFAULT_MACHINE


@pytest.mark.parametrize("name", sorted(list_machines()))
def test_every_bundled_machine_loads_with_sane_values(name):
    m = load_machine(name)
    assert m.name == name  # the name inside matches the file name
    assert m.path == bundled_dir("machines") / f"{name}.toml"
    assert m.controller == "grbl"
    assert m.kind in ("router", "laser")
    assert m.is_laser == (m.kind == "laser")
    assert (m.spindle is None) == m.is_laser
    assert (m.laser is None) != m.is_laser
    for values in (m.travel_mm, m.work_origin_mm, m.max_rate_mm_min):
        assert isinstance(values, tuple)
        assert len(values) == 3
        assert all(isinstance(v, float) for v in values)
    assert all(t > 0 for t in m.travel_mm)
    assert all(r > 0 for r in m.max_rate_mm_min)
    assert all(a > 0 for a in m.acceleration_mm_s2)
    assert 0 < m.junction_deviation_mm < 0.2
    assert 0 < m.arc_tolerance_mm < 0.05
    assert 0 <= m.s_min < m.s_max
    assert (m.baud_rate, m.rx_buffer_bytes, m.planner_blocks) == (115200, 128, 15)

    low, high = m.machine_bounds
    for axis in range(3):
        assert high[axis] - low[axis] == pytest.approx(m.travel_mm[axis])
        assert 0.0 in (low[axis], high[axis])  # machine zero is one end of the travel
        assert low[axis] <= m.work_origin_mm[axis] <= high[axis]
    work_low, work_high = m.work_bounds
    for axis in range(3):
        assert work_low[axis] == pytest.approx(low[axis] - m.work_origin_mm[axis])
        assert work_high[axis] == pytest.approx(high[axis] - m.work_origin_mm[axis])
        assert work_low[axis] <= 0.0 <= work_high[axis]  # G54's zero is reachable
    # the bed is in front of and right of work zero, and at least 280 x 170 mm
    assert work_high[0] > 280
    assert work_high[1] > 170

    k = m.kinematics
    assert isinstance(k, Kinematics)
    assert k.max_rate_mm_min == m.max_rate_mm_min
    assert k.acceleration_mm_s2 == m.acceleration_mm_s2
    assert k.junction_deviation_mm == m.junction_deviation_mm
    assert k.arc_tolerance_mm == m.arc_tolerance_mm
    assert k.planner_blocks == m.planner_blocks


@pytest.mark.parametrize("name", sorted(list_machines()))
def test_the_grbl_settings_use_grbls_numbers(name):
    m = load_machine(name)
    s = m.grbl_settings()
    assert set(s) == {11, 12, 30, 31, 32, 110, 111, 112, 120, 121, 122, 130, 131, 132}
    assert all(isinstance(v, float) for v in s.values())
    assert s[11] == m.junction_deviation_mm
    assert s[12] == m.arc_tolerance_mm
    assert (s[30], s[31]) == (m.s_max, m.s_min)
    assert s[32] == (1.0 if m.is_laser else 0.0)
    assert (s[110], s[111], s[112]) == m.max_rate_mm_min
    assert (s[120], s[121], s[122]) == m.acceleration_mm_s2
    assert (s[130], s[131], s[132]) == m.travel_mm


def test_the_bundled_values():
    router = load_machine("generic-router-800")
    assert not router.is_laser
    assert router.travel_mm == (800.0, 800.0, 100.0)
    assert router.machine_bounds == ((-800.0, -800.0, -100.0), (0.0, 0.0, 0.0))
    assert router.spindle == Spindle(
        rpm_min=0.0, rpm_max=24000.0, s_min=0.0, s_max=24000.0, spin_up_s=5.0
    )
    assert router.spindle.s_for_rpm(18000) == 18000.0

    desk = load_machine("desktop-router-300")
    assert desk.travel_mm == (300.0, 180.0, 45.0)
    assert desk.spindle.s_for_rpm(5000) == 500.0
    # a 3018 is the slowest of them all
    others = [load_machine(n) for n in BUNDLED - {desk.name}]
    assert all(desk.max_rate_mm_min[0] < o.max_rate_mm_min[0] for o in others)
    assert all(desk.acceleration_mm_s2[0] < o.acceleration_mm_s2[0] for o in others)

    diode = load_machine("diode-laser-400")
    assert diode.is_laser
    assert diode.machine_zero == "min"
    assert diode.machine_bounds == ((0.0, 0.0, 0.0), (400.0, 400.0, 1.0))
    assert diode.laser == Laser(
        s_min=0.0, s_max=1000.0, air_assist="none", power_w=10.0
    )
    assert diode.grbl_settings()[30] == 1000.0

    co2 = load_machine("co2-laser-600")
    assert (co2.laser.air_assist, co2.laser.power_w) == ("M8", 60.0)
    assert co2.work_bounds == ((0.0, 0.0, -1.0), (600.0, 400.0, 0.0))
    assert co2.max_rate_mm_min[0] > diode.max_rate_mm_min[0]


def test_s_words_for_speed_and_power():
    spindle = Spindle(rpm_min=6000, rpm_max=24000, s_min=100, s_max=1000, spin_up_s=3)
    assert spindle.s_for_rpm(6000) == 100.0
    assert spindle.s_for_rpm(24000) == 1000.0
    assert spindle.s_for_rpm(15000) == pytest.approx(550.0)
    with pytest.raises(InvalidInputError, match=r"30000 rpm: expected 6000 \.\. 24000"):
        spindle.s_for_rpm(30000)
    laser = Laser(s_min=0, s_max=255)
    assert laser.s_for_power(1.0) == 255.0
    assert laser.s_for_power(0.0) == 0.0
    with pytest.raises(InvalidInputError, match=r"0 \.\. 1"):
        laser.s_for_power(1.5)


def test_a_machine_is_frozen_and_casts_per_axis_values():
    m = Machine(
        name="m",
        kind="laser",
        travel_mm=[100, 100, 1],
        work_origin_mm=(0, 0, 0),
        max_rate_mm_min=(1000, 1000, 100),
        acceleration_mm_s2=(10, 10, 10),
    )
    assert m.travel_mm == (100.0, 100.0, 1.0)
    assert isinstance(m.travel_mm, tuple)
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.name = "other"  # type: ignore[misc]
    with pytest.raises(ProfileError, match=r"travel_mm must be 3 numbers"):
        dataclasses.replace(m, travel_mm=(1.0, 2.0))
    assert hash(m) == hash(dataclasses.replace(m))


# -- profiles by path ---------------------------------------------------------------


def test_profiles_by_path(tmp_path):
    router = load_machine(_write(tmp_path, ROUTER, "router.toml"))
    assert router.name == "test-router"
    assert router.description == ""  # optional
    assert router.work_bounds == ((-10.0, -10.0, -20.0), (790.0, 590.0, 80.0))
    assert router.port == "/dev/ttyACM0"

    laser = load_machine(str(_write(tmp_path, LASER, "laser.toml")))
    assert laser.is_laser
    assert laser.machine_bounds == ((0.0, 0.0, 0.0), (400.0, 300.0, 1.0))
    assert laser.work_bounds == ((-10.0, -20.0, 0.0), (390.0, 280.0, 1.0))
    # the defaults of optional keys, and of the optional [connection]
    assert (laser.junction_deviation_mm, laser.arc_tolerance_mm) == (0.01, 0.002)
    assert (laser.port, laser.baud_rate) == ("", 115200)
    assert (laser.rx_buffer_bytes, laser.planner_blocks) == (128, 15)


def test_machine_zero_per_axis_describes_xy_homed_low_and_z_homed_up(tmp_path):
    # GRBL with HOMING_FORCE_SET_ORIGIN homing X and Y to the front-left corner and Z
    # up: X, Y run 0 .. travel and Z -travel .. 0, which neither "min" nor "max" said
    text = ROUTER.replace(
        'machine_zero = "max"', 'machine_zero = ["min", "min", "max"]'
    )
    text = text.replace(
        "work_origin_mm = [-790, -590, -80]", "work_origin_mm = [5, 5, -80]"
    )
    path = _write(tmp_path, text)
    m = load_machine(path)
    assert m.machine_zero == ("min", "min", "max")
    assert m.machine_bounds == ((0.0, 0.0, -100.0), (800.0, 600.0, 0.0))
    bad = _write(
        tmp_path, ROUTER.replace('machine_zero = "max"', 'machine_zero = ["min"]')
    )
    with pytest.raises(ProfileError, match="one per axis"):
        load_machine(bad)


def test_machine_zero_defaults_to_grbls_negative_space(tmp_path):
    text = ROUTER.replace('machine_zero = "max"\n', "")
    m = load_machine(_write(tmp_path, text))
    assert m.machine_zero == "max"
    assert m.machine_bounds == ((-800.0, -600.0, -100.0), (0.0, 0.0, 0.0))


# -- mistakes -----------------------------------------------------------------------

MISTAKES = [
    # (profile, old, new, the line's needle or None, the message after "file:line: ")
    (
        ROUTER,
        "travel_mm = [800, 600, 100]",
        "travel_mn = [800, 600, 100]",
        "travel_mn",
        r"\[work_area\] unknown key 'travel_mn'; did you mean 'travel_mm'\?",
    ),
    (
        ROUTER,
        "acceleration_mm_s2 = [250, 250, 100]",
        "acceleration_mm_s = [250, 250, 100]",
        "acceleration_mm_s =",
        r"\[motion\] unknown key 'acceleration_mm_s'; "
        r"did you mean 'acceleration_mm_s2'\?",
    ),
    (
        ROUTER,
        "spin_up_s = 4",
        "spinup_s = 4",
        "spinup_s",
        r"\[spindle\] unknown key 'spinup_s'; did you mean 'spin_up_s'\?",
    ),
    (
        ROUTER,
        "rx_buffer_bytes = 128",
        "rx_buffer_bytes = 1",
        "rx_buffer_bytes = 1",
        r"\[connection\] rx_buffer_bytes = 1: expected a whole number >= 81",
    ),
    (
        ROUTER,
        "[motion]",
        "[motoin]",
        "[motoin]",  # the line of the section's header
        r"unknown section \[motoin\]; did you mean \[motion\]\?",
    ),
    (
        ROUTER,
        "max_rate_mm_min = [5000, 5000, 1500]",
        "max_rate_mm_min = [5000, -5000, 1500]",
        "max_rate_mm_min",
        r"\[motion\] max_rate_mm_min = \[5000, -5000, 1500\]: expected a number > 0",
    ),
    (
        ROUTER,
        "max_rate_mm_min = [5000, 5000, 1500]",
        "max_rate_mm_min = [5000, 5000]",
        "max_rate_mm_min",
        r"\[motion\] max_rate_mm_min = \[5000, 5000\]: expected 3 numbers "
        r"\(X, Y, Z\), got 2",
    ),
    (
        ROUTER,
        "junction_deviation_mm = 0.01",
        'junction_deviation_mm = "0.01"',
        "junction_deviation_mm",
        r'\[motion\] junction_deviation_mm = "0.01": expected a number',
    ),
    (
        ROUTER,
        "travel_mm = [800, 600, 100]",
        "travel_mm = 800",
        "travel_mm",
        r"\[work_area\] travel_mm = 800: expected a list of finite numbers",
    ),
    (
        ROUTER,
        'machine_zero = "max"',
        'machine_zero = "top"',
        "machine_zero",
        r'\[work_area\] machine_zero = "top": expected "max", "min", or one per axis',
    ),
    (
        ROUTER,
        "work_origin_mm = [-790, -590, -80]",
        "work_origin_mm = [-790, 10, -80]",
        "work_origin_mm",
        r"\[work_area\] work_origin_mm = \[-790, 10, -80\]: expected a machine "
        r"position inside the travel; Y = 10 is outside -600 \.\. 0 "
        r'\(machine_zero = "max"\)',
    ),
    (
        LASER,
        "work_origin_mm = [10, 20, 0]",
        "work_origin_mm = [10, -20, 0]",
        "work_origin_mm",
        r"\[work_area\] work_origin_mm = \[10, -20, 0\]: expected a machine "
        r"position inside the travel; Y = -20 is outside 0 \.\. 300 "
        r'\(machine_zero = "min"\)',
    ),
    (
        ROUTER,
        'kind = "router"',
        'kind = "plasma"',
        "kind",
        r'kind = "plasma": expected one of "router", "laser"',
    ),
    (
        ROUTER,
        'controller = "grbl"',
        'controller = "marlin"',
        "controller",
        r'controller = "marlin": expected one of "grbl"',
    ),
    (ROUTER, "schema = 1", "schema = 2", "schema", r"schema = 2: expected 1 \(this"),
    (
        ROUTER,
        'kind = "router"\n',
        "",
        None,
        r'missing key \'kind\' \(one of "router", "laser"\)',
    ),
    (
        ROUTER,
        "[spindle]",
        "[spindle_]",
        "[spindle_]",  # the line of the section's header
        r"unknown section \[spindle_\]; did you mean \[spindle\]\?",
    ),
    # a router without [spindle], a laser without [laser]: missing sections
    (
        ROUTER,
        ROUTER[ROUTER.index("[spindle]") : ROUTER.index("[connection]")],
        "",
        None,
        r"missing section \[spindle\] \(a router needs its spindle's rpm and S range\)",
    ),
    (
        LASER,
        LASER[LASER.index("[laser]") :],
        "",
        None,
        r"missing section \[laser\] \(a laser needs its S range and laser_mode = true\)",
    ),
    (
        ROUTER,
        ROUTER[ROUTER.index("[motion]") : ROUTER.index("[spindle]")],
        "",
        None,
        r"missing section \[motion\]",
    ),
    (
        ROUTER,
        "rpm_max = 24000\n",
        "",
        "[spindle]",
        # the section once: it was "[spindle] missing key 'rpm_max' in [spindle]"
        r"\[spindle\] missing key 'rpm_max' \(a number\)",
    ),
    # the wrong tool section for the kind
    (
        LASER,
        "[laser]",
        "[spindle]",
        "[spindle]",
        r"\[spindle\] a laser \(kind = 'laser'\) has no \[spindle\] section; "
        r"expected \[laser\]",
    ),
    (
        ROUTER.replace("[spindle]", "[laser]"),
        "[laser]",
        "[laser]",
        "[laser]",
        r"\[laser\] a router \(kind = 'router'\) has no \[laser\] section; "
        r"expected \[spindle\]",
    ),
    # checks beyond the schema
    (
        LASER,
        "laser_mode = true",
        "laser_mode = false",
        "laser_mode",
        r"\[laser\] laser_mode = false: expected true: fabkit drives a laser only in "
        r"GRBL's laser mode \(\$32=1\)",
    ),
    (
        LASER,
        "s_min = 0",
        "s_min = 1000",
        "s_min",
        r"\[laser\] s_min = 1000: expected less than s_max \(1000\)",
    ),
    (
        ROUTER,
        "s_min = 0",
        "s_min = 30000",
        "s_min",
        r"\[spindle\] s_min = 30000: expected less than s_max \(24000\)",
    ),
    (
        ROUTER,
        "rpm_min = 0",
        "rpm_min = 24000",
        "rpm_min",
        r"\[spindle\] rpm_min = 24000: expected less than rpm_max \(24000\)",
    ),
    (
        LASER,
        'air_assist = "M8"',
        'air_assist = "M9"',
        "air_assist",
        r'\[laser\] air_assist = "M9": expected one of "M8", "none"',
    ),
    (
        ROUTER,
        "planner_blocks = 15",
        "planner_blocks = 0",
        "planner_blocks",
        r"\[connection\] planner_blocks = 0: expected a whole number 1 \.\. 1024",
    ),
    (
        ROUTER,
        "arc_tolerance_mm = 0.002",
        "arc_tolerance_mm = 0.5",  # GRBL would cut a tie hole as a triangle
        "arc_tolerance_mm",
        r"\[motion\] arc_tolerance_mm = 0.5: expected a number > 0 and at most 0.02 mm",
    ),
    (
        ROUTER,
        "baud_rate = 115200",
        "baud_rate = 3",
        "baud_rate",
        r"\[connection\] baud_rate = 3: expected a whole number 1200 \.\. 4000000",
    ),
    (
        ROUTER,
        "junction_deviation_mm = 0.01",
        "junction_deviation_mm = 1e6",
        "junction_deviation_mm",
        r"\[motion\] junction_deviation_mm = 1000000.0: expected a number > 0 and at "
        r"most 1 mm",
    ),
    (
        ROUTER,
        "baud_rate = 115200",
        "baud_rate = 115200.0",
        "baud_rate",
        r"\[connection\] baud_rate = 115200.0: expected a whole number",
    ),
]


@pytest.mark.parametrize(
    ("profile", "old", "new", "needle", "message"),
    MISTAKES,
    ids=[f"{i}-{m[3] or m[1][:12]}" for i, m in enumerate(MISTAKES)],
)
def test_mistakes_are_one_clear_line(tmp_path, profile, old, new, needle, message):
    assert old in profile
    text = profile.replace(old, new)
    path = _write(tmp_path, text)
    with pytest.raises(ProfileError) as err:
        load_machine(path)
    got = str(err.value)
    assert "\n" not in got
    where = re.escape(str(path)) + (f":{_line(text, needle)}" if needle else "")
    assert re.match(where + ": " + message, got), got


def test_bad_toml_names_the_file(tmp_path):
    path = _write(
        tmp_path, ROUTER.replace("baud_rate = 115200", "baud_rate = 115200 bps")
    )
    with pytest.raises(ProfileError, match="not valid TOML") as err:
        load_machine(path)
    line = path.read_text().splitlines().index("baud_rate = 115200 bps") + 1
    assert str(err.value).startswith(f"{path}:{line}:")  # file:line:column, as others
    assert "a key, an =, a value per line" in str(err.value)


def test_unknown_machine_name_lists_the_bundled_ones():
    with pytest.raises(ProfileError) as err:
        load_machine("generic-router-80")
    text = str(err.value)
    assert "no machine profile 'generic-router-80'" in text
    assert "did you mean 'generic-router-800'?" in text
    for name in BUNDLED:
        assert name in text
    with pytest.raises(ProfileError, match="no such profile file"):
        load_machine("nowhere.toml")
