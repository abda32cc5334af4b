"""Material profiles: what the parts are cut from and how they are made (``profiles/``).

A profile is a TOML file with a schema version and units in the key names::

    schema = 1
    name = "plywood-6mm"
    description = "Birch plywood, 6 mm, for a CNC router"
    process = "router"                 # or "laser"

    [material]
    thickness_mm = 6.0

    [sheet]
    width_mm = 600.0
    height_mm = 400.0
    margin_mm = 10.0

    [parts]
    spacing_mm = 8.0                   # gap between parts on the sheet
    tie_hole_diameter_mm = 5.0         # cable-tie holes
    tie_hole_from_end_mm = 12.0        # from a beam's end to its hole's centre
    label_cap_height_mm = 6.0          # engraved ids
    label_min_cap_height_mm = 3.0
    label_clearance_mm = 2.0
    disk_margin_mm = 5.0               # support disk round each of its holes
    disk_shape = "hull"                # or "round": a circle round the joint axis
    stock_radii_mm = [8, 10, 12, 15, 20, 25, 30, 40]
    keep_grain = false                 # true: beams run along the sheet's width only

    [router]                           # process = "router" only: the CAM stage's
    tool_diameter_mm = 6.0             # cutting parameters (see profiles/README.md)
    spindle_rpm = 18000.0
    ...

    [laser]                            # process = "laser" only, instead of [router]
    cut_power_pct = 100.0
    ...

:func:`load_material` checks it and returns a frozen :class:`Material`, whose
``router`` (:class:`RouterCut`) or ``laser`` (:class:`LaserCut`) holds the cutting
parameters for the CAM stage that writes the G-code.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fabkit.config import (
    Key,
    Section,
    find_profile,
    line_of,
    load_profile,
    non_negative,
    positive,
    profile_name,
    toml_text,
)
from fabkit.errors import ProfileError

__all__ = [
    "DEFAULT_MATERIAL",
    "LASER_KEYS",
    "MIN_CLEARANCE_MM",
    "ROUTER_KEYS",
    "SCHEMA_VERSION",
    "LaserCut",
    "Material",
    "RouterCut",
    "load_material",
]

SCHEMA_VERSION = 1
DEFAULT_MATERIAL = "plywood-6mm"

MIN_CLEARANCE_MM = {"router": 1.0, "laser": 0.5}
"""Least material between a cut and the next part, beyond the tool diameter or kerf.

``[parts] spacing_mm`` must be at least twice ``tool_diameter_mm`` (router) or
``kerf_mm`` (laser) plus this: each part is cut outside its own outline, so between two
neighbours two cuts take their width, and this much stays standing between them (tool
deflection and runout on a router, the heat-affected zone on a laser). Closer, the cuts
of neighbouring parts meet and free the waste between them as loose scraps.
"""


def _between(
    lo: float, hi: float, *, lo_open: bool = False
) -> Callable[[Any], str | None]:
    """A check: ``lo <= value <= hi`` (``lo < value`` with ``lo_open``)."""

    def check(value: float) -> str | None:
        ok = (value > lo if lo_open else value >= lo) and value <= hi
        if ok:
            return None
        return f"a number {'>' if lo_open else '>='} {lo:g} and <= {hi:g}"

    return check


MIN_RAMP_DEG = 1.0
"""The shallowest ramp taken: a ramp is a pass's depth over tan(angle) long, 115 mm at
1 degree for 2 mm, and at 0.001 degrees the program of one sheet filled 14 GB."""


def _straight_or_ramp(value: float) -> str | None:
    """A check: 0 (a straight plunge) or MIN_RAMP_DEG .. 45 degrees."""
    if value == 0 or MIN_RAMP_DEG <= value <= 45.0:
        return None
    return (
        f"0 (a straight plunge) or {MIN_RAMP_DEG:g} .. 45 degrees (a shallower ramp "
        "runs for metres a pass)"
    )


MIN_FEED_MM_MIN = 1.0
"""The slowest feed: the programs write F as whole mm/min, and 0.4 was written F0,
which GRBL rejects (error 22)."""


def _at_least(least: float, expected: str) -> Callable[[Any], str | None]:
    """A check: ``value >= least``; ``expected`` says what is, in the message."""

    def check(value: float) -> str | None:
        return None if value >= least else expected

    return check


_feed = _at_least(
    MIN_FEED_MM_MIN,
    f"a number > 0, at least {MIN_FEED_MM_MIN:g} mm/min (the programs write F in "
    "whole mm/min)",
)


def _at_least_one(value: int) -> str | None:
    return None if value >= 1 else "a whole number >= 1"


LEGIBLE_CAP_STROKES = 3.0
"""The least cap height of an engraved id, in stroke widths: a "B" or an "8" has three
strokes across it, which run together into a blob below that (3 mm letters cut with
a 3.175 mm end mill)."""
MAX_PASSES = 40
"""The most passes through a sheet (router step-downs, laser passes): each pass is a
copy of the sheet's paths, and 0.1 mm step-downs made 63 passes, 10 h a sheet."""
MAX_TABS = 24
"""The most holding tabs per outline."""
MAX_SPIN_UP_S = 120.0
"""The longest spindle spin-up dwell: a VFD ramps up in seconds."""


def _up_to(most: float, unit: str, why: str) -> Callable[[Any], str | None]:
    """A check: ``0 <= value <= most``."""

    def check(value: float) -> str | None:
        if 0 <= value <= most:
            return None
        return f"a number >= 0 and at most {most:g}{unit} ({why})"

    return check


def _passes(value: int) -> str | None:
    if 1 <= value <= MAX_PASSES:
        return None
    return (
        f"a whole number 1 .. {MAX_PASSES} (each pass is the whole sheet's paths again)"
    )


HOLE_WOOD_MM = 0.75
"""The least wood round a tie hole, in a beam and (``disk_margin_mm``) in a support
disk: less breaks out under a cable tie (at a margin of 0 every hole of a hull disk
broke through its edge, and the parts check refused the job as a bug)."""


_disk_margin = _at_least(
    HOLE_WOOD_MM,
    f"a number >= {HOLE_WOOD_MM:g} (the wood round each tie hole of a support disk; "
    "less breaks out under a cable tie)",
)


DISK_SHAPES = ("hull", "round")
"""``[parts] disk_shape``: the default first (see :attr:`Material.disk_shape`)."""

MIN_SHEET_MM = 20.0
"""No sheet side is shorter: a 0.6 mm one is metres written as millimetres."""


MIN_THICKNESS_MM = 0.5
"""No sheet is thinner: 0.05 is metres or inches written as millimetres (and was cut
in seven passes with a breakthrough six times the sheet)."""


_thickness = _at_least(
    MIN_THICKNESS_MM,
    f"a thickness of at least {MIN_THICKNESS_MM:g} mm (sizes are in mm: metres or "
    "inches given?)",
)


MIN_TOOL_MM = 0.5
"""No cutting tool is thinner: 0.125 is a 1/8 in end mill written in inches, and the
tool offsets made for it cut 1.5 mm into every part of a 3.175 mm one."""


_tool = _at_least(
    MIN_TOOL_MM,
    f"a tool diameter of at least {MIN_TOOL_MM:g} mm (sizes are in mm: a 1/8 in end "
    "mill is 3.175; inches given?)",
)


_sheet_side = _at_least(
    MIN_SHEET_MM,
    f"a length of at least {MIN_SHEET_MM:g} mm (sizes are in mm: metres given?)",
)


ROUTER_KEYS: Mapping[str, Key] = {
    "tool_diameter_mm": Key(float, check=_tool),
    "spindle_rpm": Key(float, check=positive),
    "feed_mm_min": Key(float, check=_feed),
    "plunge_mm_min": Key(float, check=_feed),
    "step_down_mm": Key(float, check=positive),
    "breakthrough_mm": Key(float, check=_between(0.0, 2.0)),
    "safe_z_mm": Key(float, check=positive),
    "retract_z_mm": Key(float, check=positive),
    "ramp_angle_deg": Key(float, check=_straight_or_ramp),
    "tab_count": Key(int, check=_up_to(MAX_TABS, "", "per outline")),
    "tab_width_mm": Key(float, check=positive),
    "tab_height_mm": Key(float, check=positive),
    "climb": Key(bool),
    "engrave_depth_mm": Key(float, check=positive),
    "engrave_feed_mm_min": Key(float, check=_feed),
    "engrave_plunge_mm_min": Key(float, check=_feed),
    "spin_up_s": Key(
        float, check=_up_to(MAX_SPIN_UP_S, " s", "a VFD ramps up in seconds")
    ),
    "engrave_tool_diameter_mm": Key(
        float, check=non_negative, required=False, default=0.0
    ),
    "engrave_spindle_rpm": Key(float, check=non_negative, required=False, default=0.0),
}

LASER_KEYS: Mapping[str, Key] = {
    "cut_power_pct": Key(float, check=_between(0.0, 100.0, lo_open=True)),
    "cut_speed_mm_min": Key(float, check=_feed),
    "cut_passes": Key(int, check=_passes),
    "engrave_power_pct": Key(float, check=_between(0.0, 100.0, lo_open=True)),
    "engrave_speed_mm_min": Key(float, check=_feed),
    "kerf_mm": Key(float, check=_between(0.0, 1.0, lo_open=True)),
    "air_assist": Key(bool),
    "laser_power_w": Key(float, check=positive, required=False),
}

SCHEMA = {
    "": Section(
        {
            "schema": Key(int),
            "name": Key(str, check=profile_name),
            "description": Key(str, required=False, default=""),
            "process": Key(str, choices=("router", "laser")),
        }
    ),
    "material": Section({"thickness_mm": Key(float, check=_thickness)}),
    "sheet": Section(
        {
            "width_mm": Key(float, check=_sheet_side),
            "height_mm": Key(float, check=_sheet_side),
            "margin_mm": Key(float, check=non_negative),
        }
    ),
    "parts": Section(
        {
            "spacing_mm": Key(float, check=positive),
            "tie_hole_diameter_mm": Key(float, check=positive),
            "tie_hole_from_end_mm": Key(float, check=positive),
            "label_cap_height_mm": Key(float, check=positive),
            "label_min_cap_height_mm": Key(float, check=positive),
            "label_clearance_mm": Key(float, check=non_negative),
            "disk_margin_mm": Key(
                float, check=_disk_margin, required=False, default=5.0
            ),
            "disk_shape": Key(
                str, choices=DISK_SHAPES, required=False, default=DISK_SHAPES[0]
            ),
            "stock_radii_mm": Key("floats", check=positive, required=False, default=()),
            "keep_grain": Key(bool, required=False, default=False),
        }
    ),
    "router": Section(
        ROUTER_KEYS, required=False, doc='cutting parameters for process = "router"'
    ),
    "laser": Section(
        LASER_KEYS, required=False, doc='cutting parameters for process = "laser"'
    ),
}
"""Every section a material profile may have; [router] or [laser] as its process says."""


@dataclass(frozen=True, kw_only=True, slots=True)
class RouterCut:
    """How a router cuts a material: the ``[router]`` section of its profile.

    Z is 0 on the top face of the sheet and positive above it. An outline is cut in
    passes of at most ``step_down_mm`` to ``thickness_mm + breakthrough_mm`` deep,
    leaving ``tab_count`` tabs ``tab_width_mm`` long and ``tab_height_mm`` high on it.
    """

    tool_diameter_mm: float  # end mill diameter; parts are cut on its centre line + r
    spindle_rpm: float
    feed_mm_min: float  # XY feed while cutting
    plunge_mm_min: float  # Z feed into the material (a ramp's Z: at most this)
    step_down_mm: float  # deepest cut per pass; 0 < step_down_mm <= thickness
    breakthrough_mm: (
        float  # last pass goes this far below the sheet, into the spoilboard
    )
    safe_z_mm: float  # height of rapids between parts, above every clamp
    retract_z_mm: float  # height of moves between passes and nearby features
    ramp_angle_deg: float  # descent angle of a ramped entry; 0 is a straight plunge
    tab_count: int  # tabs per outline, spaced evenly; 0 for none
    tab_width_mm: float  # a tab at its narrowest; the edge keeps it + the tool diameter
    tab_height_mm: float  # material left at the bottom under a tab; < thickness
    climb: bool  # climb milling (else conventional)
    engrave_depth_mm: float  # depth of label strokes; < thickness
    engrave_feed_mm_min: float
    engrave_plunge_mm_min: float
    spin_up_s: float  # dwell after M3 before the first plunge
    engrave_tool_diameter_mm: float = 0.0
    """Width of the engraving tool's cut at ``engrave_depth_mm`` (a V-bit's at that
    depth); 0: the labels are engraved with the cutting tool, in the cutting program.
    Otherwise each sheet gets an engraving program of its own, run first."""
    engrave_spindle_rpm: float = 0.0  # the engraving tool's speed; 0: spindle_rpm

    @property
    def engraves_separately(self) -> bool:
        """Whether the labels have a tool (and a program) of their own."""
        return self.engrave_tool_diameter_mm > 0


@dataclass(frozen=True, kw_only=True, slots=True)
class LaserCut:
    """How a laser cuts a material: the ``[laser]`` section of its profile.

    Power is a percentage of the machine's full power (its ``[laser] s_max``).
    """

    cut_power_pct: float  # 0 < power <= 100
    cut_speed_mm_min: float
    cut_passes: int  # passes over each outline, >= 1
    engrave_power_pct: float  # label strokes, one pass
    engrave_speed_mm_min: float
    kerf_mm: float  # width of the cut; parts are cut on their outline + kerf / 2
    air_assist: bool  # air assist on while cutting
    laser_power_w: float | None = None  # the laser these settings are for, W


@dataclass(frozen=True, kw_only=True)
class Material:
    """A checked material profile; lengths in mm."""

    name: str
    description: str
    process: str
    path: Path
    thickness: float
    sheet_width: float
    sheet_height: float
    sheet_margin: float
    spacing: float
    tie_hole_diameter: float
    tie_hole_from_end: float
    label_cap_height: float
    label_min_cap_height: float
    label_clearance: float
    disk_margin: float
    stock_radii: tuple[float, ...]
    disk_shape: str = "hull"
    """``hull``: a support disk is the convex hull of its holes, each with the margin
    round it, and of the joint's cylinder; ``round``: the circle round the joint's
    axis through the farthest of them (the paper's Fig. 9)."""
    keep_grain: bool = False
    """Parts keep their x axis (a beam's length) along the sheet's x axis: turned by
    0° or 180° only when nested."""
    router: RouterCut | None = None
    """Cutting parameters when ``process == "router"``, else None."""
    laser: LaserCut | None = None
    """Cutting parameters when ``process == "laser"``, else None."""


def least_spacing(process: str, cut_width: float) -> float:
    """The smallest gap (mm) between parts cut ``cut_width`` wide (see MIN_CLEARANCE_MM)."""
    return 2 * cut_width + MIN_CLEARANCE_MM[process]


def legibility_note(m: Material, caps: Sequence[float] | None = None) -> str | None:
    """A warning for labels too small for their strokes, or None.

    Under :data:`LEGIBLE_CAP_STROKES` stroke widths high, a letter's strokes run
    together (3 mm letters cut with a 3.175 mm end mill are blobs). ``caps`` are the
    cap heights of the labels made (``label_cap_mm`` in parts.json), mm; without
    them the profile's smallest label height is the one judged.
    """
    stroke = engrave_width(m)
    least = LEGIBLE_CAP_STROKES * stroke - 1e-9
    if stroke <= 0:
        return None
    if caps is None:
        if m.label_min_cap_height >= least:
            return None
        which = f"labels down to {m.label_min_cap_height:g} mm high"
    else:
        small = [c for c in caps if 0 < c < least]
        if not small:
            return None
        which = (
            f"{len(small)} of {len(caps)} labels are under "
            f"{LEGIBLE_CAP_STROKES * stroke:.1f} mm high (down to {min(small):.1f} mm)"
        )
    tool = (
        "the cutting tool engraves them"
        if m.router is not None and not m.router.engraves_separately
        else "the engraving tool"
    )
    fix = (
        "a V-bit of its own ([router] engrave_tool_diameter_mm, as plywood-6mm-vbit "
        "has) makes them legible"
        if m.router is not None and not m.router.engraves_separately
        else "a finer engraving tool, or higher beams (--height), makes them legible"
    )
    return (
        f"{which} with {stroke:g} mm strokes ({tool}): under "
        f"{LEGIBLE_CAP_STROKES:g} stroke widths the strokes of a letter run together; "
        f"{fix}"
    )


def cut_width(m: Material) -> float:
    """Width (mm) of the cut: the router's end mill or the laser's kerf."""
    return m.router.tool_diameter_mm if m.router is not None else m.laser.kerf_mm


def engrave_width(m: Material) -> float:
    """Width (mm) of an engraved stroke: engraving tool, cutting tool or laser kerf."""
    if m.router is not None:
        return m.router.engrave_tool_diameter_mm or m.router.tool_diameter_mm
    if m.laser is not None:
        return m.laser.kerf_mm
    return 0.0


def key_at(mat: Material, section: str, key: str) -> str:
    """``FILE:LINE: [section] key`` of a material's profile, for messages."""
    text = Path(mat.path).read_text(encoding="utf-8-sig")
    line = line_of(text, section, key)
    return (
        f"{mat.path}:{line}: [{section}] {key}"
        if line
        else f"{mat.path}: [{section}] {key}"
    )


def load_material(name: str | Path) -> Material:
    """The material profile ``name`` (bundled name or path to a .toml file), checked.

    Raises
    ------
    ProfileError
        One line naming the file, the line, the key, the value and what is expected.
    """
    path = find_profile(str(name), "profiles")
    try:
        text = path.read_text(encoding="utf-8-sig")
        raw = tomllib.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        text, raw = "", {}  # load_profile says what is wrong with the file
    version = raw.get("schema")
    if type(version) is int and version != SCHEMA_VERSION:  # before keys it may add
        line = line_of(text, "", "schema")
        raise ProfileError(
            f"{path}{f':{line}' if line else ''}: schema = {version}: this fabkit reads "
            f"schema {SCHEMA_VERSION} material profiles; "
            + (
                "a newer fabkit reads this one"
                if version > SCHEMA_VERSION
                else f"write it as schema {SCHEMA_VERSION} (profiles/README.md)"
            )
        )
    if {"work_area", "connection"} & raw.keys() and "process" not in raw:
        raise ProfileError(
            f"{path}: a machine profile (it has [work_area] and [connection]), not a "
            "material profile: give it as --machine, and a material "
            "(profiles/README.md) as --material"
        )
    # Check every key there is first, then that the process has its own section and
    # not the other one, then (again, strictly) that the section has all its keys.
    v = load_profile(path, _lenient(SCHEMA))
    present = {k for k, table in raw.items() if isinstance(table, dict)}

    def fail(section: str, key: str | None, message: str) -> ProfileError:
        line = line_of(text, section, key)
        where = f"{path}:{line}" if line else f"{path}"
        return ProfileError(f"{where}: {f'[{section}] ' if section else ''}{message}")

    top, parts, sheet = v[""], v["parts"], v["sheet"]
    process = top["process"]
    other = "laser" if process == "router" else "router"
    if other in present:
        raise fail(
            other,
            None,
            f"not for process = {toml_text(process)}: expected a [{process}] section "
            f"instead of [{other}]",
        )
    if process not in present:
        raise fail(
            "",
            "process",
            f"process = {toml_text(process)}: expected a [{process}] section with its "
            "cutting parameters (see profiles/README.md)",
        )
    v = load_profile(path, _strict(SCHEMA, process, other))
    top, parts, sheet = v[""], v["parts"], v["sheet"]
    if parts["label_min_cap_height_mm"] > parts["label_cap_height_mm"]:
        raise fail(
            "parts",
            "label_min_cap_height_mm",
            f"label_min_cap_height_mm = {parts['label_min_cap_height_mm']:g}: "
            f"expected at most label_cap_height_mm ({parts['label_cap_height_mm']:g})",
        )
    usable = min(sheet["width_mm"], sheet["height_mm"]) - 2 * sheet["margin_mm"]
    if usable <= 0:
        raise fail(
            "sheet",
            "margin_mm",
            f"margin_mm = {sheet['margin_mm']:g}: leaves no usable "
            f"area on a {sheet['width_mm']:g} x {sheet['height_mm']:g} mm sheet",
        )
    thickness = v["material"]["thickness_mm"]
    cut = v[process]
    if process == "router":
        _check_router(cut, thickness, fail)
        width, width_key = cut["tool_diameter_mm"], "tool_diameter_mm"
    else:
        width, width_key = cut["kerf_mm"], "kerf_mm"
    clearance = MIN_CLEARANCE_MM[process]
    if sheet["margin_mm"] < width - 1e-9:
        raise fail(
            "sheet",
            "margin_mm",
            f"margin_mm = {sheet['margin_mm']:g}: expected at least [{process}] "
            f"{width_key} ({width:g} mm): the cut around a part at the margin takes "
            "that much of it, and a narrower margin cuts the sheet's edge off in "
            "loose strips (or leaves the machine's travel where the sheet's edge is "
            "the travel's)",
        )
    if parts["spacing_mm"] > usable:
        raise fail(
            "parts",
            "spacing_mm",
            f"spacing_mm = {parts['spacing_mm']:g}: expected at most the sheet's "
            f"usable side ({usable:g} mm): a gap wider than the sheet puts every "
            "part on a sheet of its own",
        )
    if parts["spacing_mm"] < least_spacing(process, width) - 1e-9:
        raise fail(
            "parts",
            "spacing_mm",
            f"spacing_mm = {parts['spacing_mm']:g}: expected at least 2 x [{process}] "
            f"{width_key} ({width:g}) + {clearance:g} mm clearance "
            f"= {least_spacing(process, width):g} mm (each neighbour's cut takes "
            f"{width:g} mm; closer, the cuts free the waste between parts as loose "
            "scraps)",
        )
    if parts["tie_hole_diameter_mm"] < width - 1e-9:
        raise fail(
            "parts",
            "tie_hole_diameter_mm",
            f"tie_hole_diameter_mm = {parts['tie_hole_diameter_mm']:g}: expected at "
            f"least [{process}] {width_key} ({width:g}): a hole narrower than the "
            f"{'end mill' if process == 'router' else 'kerf'} cannot be cut",
        )
    router = RouterCut(**cut) if process == "router" else None
    laser = LaserCut(**cut) if process == "laser" else None
    material = Material(
        name=top["name"],
        description=top["description"],
        process=top["process"],
        path=path,
        thickness=v["material"]["thickness_mm"],
        sheet_width=sheet["width_mm"],
        sheet_height=sheet["height_mm"],
        sheet_margin=sheet["margin_mm"],
        spacing=parts["spacing_mm"],
        tie_hole_diameter=parts["tie_hole_diameter_mm"],
        tie_hole_from_end=parts["tie_hole_from_end_mm"],
        label_cap_height=parts["label_cap_height_mm"],
        label_min_cap_height=parts["label_min_cap_height_mm"],
        label_clearance=parts["label_clearance_mm"],
        disk_margin=parts["disk_margin_mm"],
        disk_shape=parts["disk_shape"],
        stock_radii=tuple(sorted(parts["stock_radii_mm"])),
        keep_grain=parts["keep_grain"],
        router=router,
        laser=laser,
    )
    stroke = engrave_width(material)
    if material.label_min_cap_height < 0.5 * stroke - 1e-9:
        own = router is not None and router.engraves_separately
        stroke_key = "engrave_tool_diameter_mm" if own else width_key
        raise fail(
            "parts",
            "label_min_cap_height_mm",
            f"label_min_cap_height_mm = {material.label_min_cap_height:g}: expected "
            f"at least half the engraved stroke's width ([{process}] {stroke_key}, "
            f"{stroke:g} mm): smaller, a label is one pit"
            + (
                "; engrave with a V-bit of its own ([router] engrave_tool_diameter_mm)"
                if stroke_key == "tool_diameter_mm"
                else ""
            ),
        )
    return material


def _check_router(
    cut: Mapping[str, Any],
    thickness: float,
    fail: Callable[[str, str | None, str], ProfileError],
) -> None:
    """The [router] checks that involve two keys, or the sheet thickness."""
    t = f"[material] thickness_mm ({thickness:g})"
    if cut["step_down_mm"] > thickness:
        raise fail(
            "router",
            "step_down_mm",
            f"step_down_mm = {cut['step_down_mm']:g}: expected a number > 0 "
            f"and at most {t}",
        )
    passes = math.ceil(
        (thickness + cut["breakthrough_mm"]) / cut["step_down_mm"] - 1e-9
    )
    if passes > MAX_PASSES:
        least = (thickness + cut["breakthrough_mm"]) / MAX_PASSES
        raise fail(
            "router",
            "step_down_mm",
            f"step_down_mm = {cut['step_down_mm']:g}: {passes} passes through the "
            f"sheet; expected at least {least:.3g} mm (at most {MAX_PASSES} passes: "
            "each is the whole sheet's paths again, and 0.1 mm made a 10 h sheet)",
        )
    for key in ("tab_height_mm", "engrave_depth_mm"):
        if cut[key] >= thickness:
            raise fail(
                "router",
                key,
                f"{key} = {cut[key]:g}: expected a number > 0 and less than {t}",
            )
    if cut["safe_z_mm"] <= cut["retract_z_mm"]:
        raise fail(
            "router",
            "safe_z_mm",
            f"safe_z_mm = {cut['safe_z_mm']:g}: expected more than "
            f"retract_z_mm ({cut['retract_z_mm']:g})",
        )


def _lenient(schema: Mapping[str, Section]) -> dict[str, Section]:
    """``schema`` with every key of [router] and [laser] optional (default None)."""
    out = dict(schema)
    for name in ("router", "laser"):
        sec = schema[name]
        keys = {k: replace(spec, required=False) for k, spec in sec.keys.items()}
        out[name] = replace(sec, keys=keys)
    return out


def _strict(
    schema: Mapping[str, Section], process: str, other: str
) -> dict[str, Section]:
    """``schema`` for one process: its section required, the other one dropped."""
    out = {name: sec for name, sec in schema.items() if name != other}
    out[process] = replace(schema[process], required=True)
    return out
