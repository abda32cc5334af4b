"""Machine profiles: what a GRBL router or laser can do (``machines/*.toml``).

A profile is a TOML file with a schema version and units in the key names::

    schema = 1
    name = "generic-router-800"
    description = "GRBL gantry router, 800 x 800 x 100 mm"
    kind = "router"                    # or "laser"
    controller = "grbl"

    [work_area]
    travel_mm = [800, 800, 100]        # $130-$132
    machine_zero = "max"               # homed end of each axis: space -travel .. 0
    work_origin_mm = [-795, -795, -80] # machine position of G54's zero

    [motion]
    max_rate_mm_min = [5000, 5000, 1500]   # $110-$112
    acceleration_mm_s2 = [250, 250, 100]   # $120-$122
    junction_deviation_mm = 0.01           # $11
    arc_tolerance_mm = 0.002               # $12

    [spindle]                          # routers; a laser has [laser] instead
    rpm_min = 0
    rpm_max = 24000
    s_min = 0                          # $31
    s_max = 24000                      # $30
    spin_up_s = 5

    [connection]                       # optional; these are the defaults
    port = ""
    baud_rate = 115200
    rx_buffer_bytes = 128
    planner_blocks = 15

A laser's ``[laser]`` has ``s_min`` ($31), ``s_max`` ($30), ``laser_mode`` ($32, must be
true) and ``air_assist`` ("M8" or "none"). :func:`load_machine` checks a profile and
returns a frozen :class:`Machine`; the simulator (:mod:`fabkit.gcode.simulate`) reads its
bounds and :attr:`Machine.kinematics`, the streamer's pre-flight compares
:meth:`Machine.grbl_settings` with the controller's ``$$``. ``machines/README.md``
describes every key.
"""

from __future__ import annotations

import logging
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fabkit.config import (
    Key,
    Section,
    find_profile,
    line_of,  # the line finder of load_profile, so both report lines alike
    list_profiles,
    load_profile,
    non_negative,
    positive,
    profile_name,
    toml_text,
)
from fabkit.errors import InvalidInputError, ProfileError
from fabkit.gcode.program import Kinematics

__all__ = [
    "DEFAULT_MACHINE",
    "SCHEMA_VERSION",
    "Laser",
    "Machine",
    "Spindle",
    "list_machines",
    "load_machine",
    "machine_space",
    "zero_ends",
]

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DEFAULT_MACHINE = "generic-router-800"

_AXES = "XYZ"
Triple = tuple[float, float, float]


def _line_fits(value: int) -> str | None:
    """A check: a receive buffer that holds GRBL's longest line (80 characters + LF)."""
    return (
        None
        if value >= 81
        else "a whole number >= 81 (GRBL's longest line and its end)"
    )


def _junction(value: float) -> str | None:
    """A check: GRBL's $11, a corner's allowed deviation from the path."""
    if 0 < value <= 1.0:
        return None
    return "a number > 0 and at most 1 mm (GRBL's default is 0.01)"


def _baud(value: int) -> str | None:
    """A check: a serial speed a USB-serial bridge runs (GRBL: 115200)."""
    if 1200 <= value <= 4_000_000:
        return None
    return "a whole number 1200 .. 4000000 (GRBL 1.1 talks at 115200)"


def _planner(value: int) -> str | None:
    """A check: a planner size as firmware builds have it (GRBL 15, grblHAL 35+)."""
    if 1 <= value <= 1024:
        return None
    return "a whole number 1 .. 1024 (GRBL's planner holds 15 blocks, grblHAL's 35 or more)"


MAX_ARC_TOLERANCE_MM = 0.02
"""The coarsest $12 a profile may give: GRBL cuts each arc as chords up to $12 inside
it, and fabkit's cuts are checked to 0.05 mm."""


def _arc_tolerance(value: float) -> str | None:
    """A check: GRBL's $12, fine enough for fabkit's tie holes."""
    if 0 < value <= MAX_ARC_TOLERANCE_MM:
        return None
    return (
        f"a number > 0 and at most {MAX_ARC_TOLERANCE_MM:g} mm (GRBL's default is "
        "0.002): GRBL cuts every arc as chords up to this far inside it, and at 0.5 "
        "a 2.3 mm tie hole comes out a rounded triangle"
    )


_TOP = Section(
    {
        "schema": Key(int),
        "name": Key(str, check=profile_name),
        "description": Key(str, required=False, default=""),
        "kind": Key(str, choices=("router", "laser")),
        "controller": Key(str, choices=("grbl",)),
    }
)
_WORK_AREA = Section(
    {
        "travel_mm": Key("floats", check=positive),
        "machine_zero": Key("ends", required=False, default="max"),
        "work_origin_mm": Key("floats"),
    },
    doc="travel_mm, machine_zero and work_origin_mm",
)
_MOTION = Section(
    {
        "max_rate_mm_min": Key("floats", check=positive),
        "acceleration_mm_s2": Key("floats", check=positive),
        "junction_deviation_mm": Key(
            float, check=_junction, required=False, default=0.01
        ),
        "arc_tolerance_mm": Key(
            float, check=_arc_tolerance, required=False, default=0.002
        ),
    },
    doc="max_rate_mm_min and acceleration_mm_s2 per axis",
)
_SPINDLE = Section(
    {
        "rpm_min": Key(float, check=non_negative),
        "rpm_max": Key(float, check=positive),
        "s_min": Key(float, check=non_negative),
        "s_max": Key(float, check=positive),
        "spin_up_s": Key(float, check=non_negative),
    },
    doc="a router needs its spindle's rpm and S range",
)
_LASER = Section(
    {
        "s_min": Key(float, check=non_negative),
        "s_max": Key(float, check=positive),
        "laser_mode": Key(bool),
        "air_assist": Key(str, required=False, default="none", choices=("M8", "none")),
        "power_w": Key(float, check=positive, required=False),
    },
    doc="a laser needs its S range and laser_mode = true",
)
_CONNECTION = Section(
    {
        "port": Key(str, required=False, default=""),
        "baud_rate": Key(int, check=_baud, required=False, default=115200),
        "rx_buffer_bytes": Key(int, check=_line_fits, required=False, default=128),
        "planner_blocks": Key(int, check=_planner, required=False, default=15),
    },
    required=False,
)


def _schema(kind: str | None) -> dict[str, Section]:
    """The schema of a ``kind`` profile; both tool sections when the kind is unknown.

    With an unknown or missing kind, :func:`load_profile` stops at the top level's
    ``kind`` before it reaches the tool sections, so making both optional is safe.
    """
    tool: dict[str, Section]
    if kind == "router":
        tool = {"spindle": _SPINDLE}
    elif kind == "laser":
        tool = {"laser": _LASER}
    else:
        tool = {
            "spindle": Section(_SPINDLE.keys, required=False),
            "laser": Section(_LASER.keys, required=False),
        }
    return {
        "": _TOP,
        "work_area": _WORK_AREA,
        "motion": _MOTION,
        **tool,
        "connection": _CONNECTION,
    }


SCHEMA = {"router": _schema("router"), "laser": _schema("laser")}
"""The schema of each kind of machine profile, for :func:`fabkit.config.load_profile`."""


_PER_AXIS = ("travel_mm", "work_origin_mm", "max_rate_mm_min", "acceleration_mm_s2")


def _triple(values: Any, name: str) -> Triple:
    """``values`` as an (X, Y, Z) tuple of floats."""
    out = tuple(float(v) for v in values)
    if len(out) != 3:
        raise ProfileError(f"{name} must be 3 numbers (X, Y, Z), got {values!r}")
    x, y, z = out
    return (x, y, z)


def _minus(a: Triple, b: Triple) -> Triple:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def zero_ends(machine_zero: str | Sequence[str]) -> tuple[str, str, str]:
    """Which end ("max" or "min") of X, Y and Z is machine zero."""
    if isinstance(machine_zero, str):
        return (machine_zero, machine_zero, machine_zero)
    x, y, z = machine_zero
    return (x, y, z)


def machine_space(
    travel: Triple, machine_zero: str | Sequence[str]
) -> tuple[Triple, Triple]:
    """(low, high) machine coordinates of the travel, given which end is zero."""
    ends = zero_ends(machine_zero)
    low = tuple(0.0 if e == "min" else -t for e, t in zip(ends, travel, strict=True))
    high = tuple(t if e == "min" else 0.0 for e, t in zip(ends, travel, strict=True))
    return low, high


@dataclass(frozen=True, kw_only=True)
class Spindle:
    """A router's spindle: S ``s_min`` .. ``s_max`` drives ``rpm_min`` .. ``rpm_max``.

    ``s_max`` and ``s_min`` are GRBL's $30 and $31; GRBL maps S linearly onto its PWM
    output between them, and the drive maps that linearly onto the rpm range.
    ``spin_up_s`` is how long the spindle needs from M3 to full speed.
    """

    rpm_min: float
    rpm_max: float
    s_min: float
    s_max: float
    spin_up_s: float

    def s_for_rpm(self, rpm: float) -> float:
        """The S word that makes the spindle turn at ``rpm``.

        Parameters
        ----------
        rpm : float
            Spindle speed, revolutions per minute, in ``rpm_min`` .. ``rpm_max``.

        Returns
        -------
        float
            S value, in ``s_min`` .. ``s_max``.

        Raises
        ------
        InvalidInputError
            When ``rpm`` is outside the spindle's range.

        Examples
        --------
        >>> Spindle(rpm_min=0, rpm_max=10000, s_min=0, s_max=1000, spin_up_s=1).s_for_rpm(8000)
        800.0
        """
        if not self.rpm_min <= rpm <= self.rpm_max:
            raise InvalidInputError(
                f"spindle speed {rpm:g} rpm: expected {self.rpm_min:g} .. "
                f"{self.rpm_max:g} rpm (the machine profile's [spindle] range)"
            )
        fraction = (rpm - self.rpm_min) / (self.rpm_max - self.rpm_min)
        return self.s_min + fraction * (self.s_max - self.s_min)


@dataclass(frozen=True, kw_only=True)
class Laser:
    """A laser's power control: S ``s_min`` .. ``s_max`` ($31, $30) is 0 .. full power.

    A laser always runs in GRBL's laser mode ($32=1, the profile's ``laser_mode``):
    G0 never fires, power changes need no stop, and M4 scales the power with the actual
    speed. ``air_assist`` is the M-code that switches the air on ("M8"), or "none".
    ``power_w``: the laser's optical power, W, when the profile gives it; a material
    tuned for another power is refused (:func:`fabkit.pipeline.check_machine_material`).
    """

    s_min: float
    s_max: float
    air_assist: str = "none"
    power_w: float | None = None

    def s_for_power(self, fraction: float) -> float:
        """The S word for ``fraction`` of full power.

        Parameters
        ----------
        fraction : float
            0 (off) .. 1 (full power).

        Returns
        -------
        float
            S value, in ``s_min`` .. ``s_max``.

        Raises
        ------
        InvalidInputError
            When ``fraction`` is outside 0 .. 1.

        Examples
        --------
        >>> Laser(s_min=0, s_max=1000).s_for_power(0.25)
        250.0
        """
        if not 0.0 <= fraction <= 1.0:
            raise InvalidInputError(
                f"laser power {fraction:g}: expected a fraction of full power, 0 .. 1"
            )
        return self.s_min + fraction * (self.s_max - self.s_min)


@dataclass(frozen=True, kw_only=True)
class Machine:
    """A checked machine profile; lengths in mm, rates in mm/min, per-axis (X, Y, Z).

    Build one with :func:`load_machine`, which checks every value; the constructor only
    casts the per-axis values to tuples of three floats.

    Attributes
    ----------
    travel_mm : (3,) float
        Travel of each axis, mm ($130-$132).
    machine_zero : str or (3,) str
        "max": GRBL's default, machine zero is the homed maximum end of each axis and
        the machine space is -travel .. 0; "min": zero at the minimum end, space
        0 .. travel; or one per axis (X and Y homed to the front-left corner with
        ``HOMING_FORCE_SET_ORIGIN``, Z up: ``("min", "min", "max")``).
    work_origin_mm : (3,) float
        Machine position of the usual G54 work zero, mm.
    max_rate_mm_min, acceleration_mm_s2 : (3,) float
        Per-axis maximum rate, mm/min ($110-$112), and acceleration, mm/s^2
        ($120-$122).
    spindle, laser : Spindle or Laser or None
        The tool: a router has a spindle, a laser a laser.
    port, baud_rate, rx_buffer_bytes, planner_blocks
        How the streamer talks to the controller: the default serial port ("" for
        none), bits per second, GRBL's serial receive buffer in bytes and its usable
        planner blocks.
    """

    name: str
    kind: str
    travel_mm: Triple
    work_origin_mm: Triple
    max_rate_mm_min: Triple
    acceleration_mm_s2: Triple
    description: str = ""
    controller: str = "grbl"
    path: Path | None = None
    machine_zero: str | tuple[str, str, str] = "max"
    junction_deviation_mm: float = 0.01
    arc_tolerance_mm: float = 0.002
    spindle: Spindle | None = None
    laser: Laser | None = None
    port: str = ""
    baud_rate: int = 115200
    rx_buffer_bytes: int = 128
    planner_blocks: int = 15

    def __post_init__(self) -> None:
        for name in _PER_AXIS:
            object.__setattr__(self, name, _triple(getattr(self, name), name))

    @property
    def is_laser(self) -> bool:
        """True for a laser (``kind = "laser"``), False for a router."""
        return self.kind == "laser"

    @property
    def s_min(self) -> float:
        """The S value of the lowest speed or power ($31)."""
        tool = self.laser if self.is_laser else self.spindle
        return tool.s_min if tool is not None else 0.0

    @property
    def s_max(self) -> float:
        """The S value of full speed or power ($30)."""
        tool = self.laser if self.is_laser else self.spindle
        return tool.s_max if tool is not None else 1000.0

    @property
    def kinematics(self) -> Kinematics:
        """What GRBL's planner needs: rates, accelerations, junction deviation, blocks."""
        return Kinematics(
            max_rate_mm_min=self.max_rate_mm_min,
            acceleration_mm_s2=self.acceleration_mm_s2,
            junction_deviation_mm=self.junction_deviation_mm,
            arc_tolerance_mm=self.arc_tolerance_mm,
            planner_blocks=self.planner_blocks,
        )

    @property
    def machine_bounds(self) -> tuple[Triple, Triple]:
        """The space the tool can reach, in machine coordinates (MPos).

        Returns
        -------
        tuple of (3,) float
            ``(low, high)``, mm: ``-travel .. 0`` per axis for ``machine_zero = "max"``,
            ``0 .. travel`` for ``"min"``.

        Examples
        --------
        >>> load_machine("desktop-router-300").machine_bounds
        ((-300.0, -180.0, -45.0), (0.0, 0.0, 0.0))
        """
        return machine_space(self.travel_mm, self.machine_zero)

    @property
    def work_bounds(self) -> tuple[Triple, Triple]:
        """The space the tool can reach, in G54 work coordinates (WPos).

        Returns
        -------
        tuple of (3,) float
            ``(low, high)``, mm: :attr:`machine_bounds` shifted by the profile's G54
            origin ``work_origin_mm``.

        Examples
        --------
        >>> load_machine("generic-router-800").work_bounds
        ((-5.0, -5.0, -20.0), (795.0, 795.0, 80.0))
        """
        low, high = self.machine_bounds
        return _minus(low, self.work_origin_mm), _minus(high, self.work_origin_mm)

    def grbl_settings(self) -> dict[int, float]:
        """The GRBL settings this profile assumes, by $-number.

        Returns
        -------
        dict of int to float
            $11 junction deviation (mm), $12 arc tolerance (mm), $30 S max, $31 S min,
            $32 laser mode (1.0 or 0.0), $110-$112 max rates (mm/min), $120-$122
            accelerations (mm/s^2), $130-$132 max travel (mm). The streamer compares
            them with the controller's ``$$`` report.

        Examples
        --------
        >>> s = load_machine("diode-laser-400").grbl_settings()
        >>> s[32], s[30], s[130]
        (1.0, 1000.0, 400.0)
        """
        settings = {
            11: self.junction_deviation_mm,
            12: self.arc_tolerance_mm,
            30: self.s_max,
            31: self.s_min,
            32: 1.0 if self.is_laser else 0.0,
        }
        for base, values in (
            (110, self.max_rate_mm_min),
            (120, self.acceleration_mm_s2),
            (130, self.travel_mm),
        ):
            for axis, value in enumerate(values):
                settings[base + axis] = float(value)
        return settings


def list_machines() -> list[str]:
    """The names of the machine profiles that ship with fabkit, sorted.

    Returns
    -------
    list of str
        File stems of ``machines/*.toml``, e.g. ``"generic-router-800"``.

    Examples
    --------
    >>> "generic-router-800" in list_machines()
    True
    """
    return list_profiles("machines")


def _read(path: Path) -> tuple[str, dict[str, Any]]:
    """The text and the raw document; ("", {}) when the file cannot be read.

    :func:`load_profile` reports unreadable files and bad TOML itself.
    """
    try:
        text = path.read_text(encoding="utf-8-sig")
        return text, tomllib.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return "", {}


class _Checker:
    """Raises :class:`ProfileError` in load_profile's one-line form for one file."""

    def __init__(self, path: Path, text: str) -> None:
        self.path, self.text = path, text

    def error(self, section: str, key: str | None, message: str) -> ProfileError:
        line = line_of(self.text, section, key)
        where = f"{self.path}:{line}" if line else f"{self.path}"
        name = f"[{section}] " if section else ""
        return ProfileError(f"{where}: {name}{message}")

    def value(self, section: str, key: str, value: Any, expected: str) -> ProfileError:
        return self.error(
            section, key, f"{key} = {toml_text(value, short=True)}: expected {expected}"
        )


def _check_triples(v: Mapping[str, dict], check: _Checker) -> None:
    for section, key in (
        ("work_area", "travel_mm"),
        ("work_area", "work_origin_mm"),
        ("motion", "max_rate_mm_min"),
        ("motion", "acceleration_mm_s2"),
    ):
        value = v[section][key]
        if len(value) != 3:
            raise check.value(
                section, key, value, f"3 numbers (X, Y, Z), got {len(value)}"
            )


def _check_origin(area: Mapping[str, Any], check: _Checker) -> None:
    origin, zero = area["work_origin_mm"], area["machine_zero"]
    lows, highs = machine_space(area["travel_mm"], zero)
    for axis, (low, o, high) in enumerate(zip(lows, origin, highs, strict=True)):
        if not low <= o <= high:
            raise check.value(
                "work_area",
                "work_origin_mm",
                origin,
                f"a machine position inside the travel; {_AXES[axis]} = {o:g} is "
                f"outside {low:g} .. {high:g} (machine_zero = {toml_text(zero)})",
            )


def _check_range(
    section: str, table: Mapping[str, Any], low: str, high: str, check: _Checker
) -> None:
    if table[low] >= table[high]:
        raise check.value(
            section, low, table[low], f"less than {high} ({table[high]:g})"
        )


def load_machine(name_or_path: str | Path = DEFAULT_MACHINE) -> Machine:
    """The machine profile ``name_or_path`` (bundled name or path to a .toml), checked.

    Parameters
    ----------
    name_or_path : str or Path
        A bundled profile's name (see :func:`list_machines`), or a path to a .toml file.

    Returns
    -------
    Machine

    Raises
    ------
    ProfileError
        One line naming the file, the line, the key, the value and what is expected
        (``file:line: [section] key = value: expected ...``); for an unknown name, the
        bundled names and the closest one.

    Examples
    --------
    >>> m = load_machine("co2-laser-600")
    >>> m.is_laser, m.laser.air_assist, m.kinematics.max_rate_mm_min[0]
    (True, 'M8', 18000.0)
    """
    path = find_profile(str(name_or_path), "machines")
    text, doc = _read(path)
    check = _Checker(path, text)
    if "process" in doc and ({"router", "laser", "sheet"} & doc.keys()):
        raise ProfileError(
            f"{path}: a material profile (process = {doc['process']!r}, with its "
            "sheet and cutting sections), not a machine profile: give it as "
            "--material, and a machine (machines/README.md) as --machine"
        )
    version = doc.get("schema")
    if type(version) is int and version != SCHEMA_VERSION:  # before keys it may add
        raise check.value(
            "",
            "schema",
            version,
            f"{SCHEMA_VERSION} (this fabkit reads schema {SCHEMA_VERSION} "
            "machine profiles)",
        )
    kind = doc.get("kind") if doc.get("kind") in SCHEMA else None
    other = {"router": "laser", "laser": "spindle"}.get(kind or "")
    if other and isinstance(doc.get(other), dict):
        own = "spindle" if kind == "router" else "laser"
        raise check.error(
            other,
            None,
            f"a {kind} (kind = {kind!r}) has no [{other}] section; expected [{own}]",
        )
    v = load_profile(path, _schema(kind))
    top, area = v[""], v["work_area"]
    _check_triples(v, check)
    _check_origin(area, check)
    spindle = laser = None
    if top["kind"] == "router":
        table = v["spindle"]
        _check_range("spindle", table, "rpm_min", "rpm_max", check)
        _check_range("spindle", table, "s_min", "s_max", check)
        spindle = Spindle(**table)
    else:
        table = v["laser"]
        if not table["laser_mode"]:
            raise check.value(
                "laser",
                "laser_mode",
                False,
                "true: fabkit drives a laser only in GRBL's laser mode ($32=1), "
                "where G0 never fires the beam",
            )
        _check_range("laser", table, "s_min", "s_max", check)
        laser = Laser(
            s_min=table["s_min"],
            s_max=table["s_max"],
            air_assist=table["air_assist"],
            power_w=table["power_w"],
        )
    motion, conn = v["motion"], v["connection"]
    log.info("machine profile %s", path)
    return Machine(
        name=top["name"],
        description=top["description"],
        kind=top["kind"],
        controller=top["controller"],
        path=path,
        travel_mm=area["travel_mm"],
        machine_zero=area["machine_zero"],
        work_origin_mm=area["work_origin_mm"],
        max_rate_mm_min=motion["max_rate_mm_min"],
        acceleration_mm_s2=motion["acceleration_mm_s2"],
        junction_deviation_mm=motion["junction_deviation_mm"],
        arc_tolerance_mm=motion["arc_tolerance_mm"],
        spindle=spindle,
        laser=laser,
        port=conn["port"],
        baud_rate=conn["baud_rate"],
        rx_buffer_bytes=conn["rx_buffer_bytes"],
        planner_blocks=conn["planner_blocks"],
    )
