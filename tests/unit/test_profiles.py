"""Material profiles: the bundled ones load; mistakes get one line naming file:line."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from fabkit.config import find_profile, list_profiles
from fabkit.errors import InvalidInputError, ProfileError
from fabkit.fab.material import (
    LASER_KEYS,
    MIN_CLEARANCE_MM,
    ROUTER_KEYS,
    LaserCut,
    RouterCut,
    legibility_note,
    load_material,
)
from fabkit.gcode.machine import load_machine

GOOD = """\
schema = 1
name = "test"
process = "router"

[material]
thickness_mm = 6

[sheet]
width_mm = 600
height_mm = 400
margin_mm = 10

[parts]
spacing_mm = 8
tie_hole_diameter_mm = 5
tie_hole_from_end_mm = 12
label_cap_height_mm = 6
label_min_cap_height_mm = 3
label_clearance_mm = 1.5
stock_radii_mm = [10, 8, 20]

[router]
tool_diameter_mm = 3.175
spindle_rpm = 18000
feed_mm_min = 1500
plunge_mm_min = 300
step_down_mm = 2
breakthrough_mm = 0.3
safe_z_mm = 10
retract_z_mm = 2
ramp_angle_deg = 5
tab_count = 4
tab_width_mm = 6
tab_height_mm = 1.5
climb = false
engrave_depth_mm = 0.5
engrave_feed_mm_min = 1000
engrave_plunge_mm_min = 300
spin_up_s = 3
engrave_tool_diameter_mm = 0.7
"""

LASER = """\
[laser]
cut_power_pct = 100
cut_speed_mm_min = 300
cut_passes = 2
engrave_power_pct = 30
engrave_speed_mm_min = 3000
kerf_mm = 0.2
air_assist = true
"""

GOOD_LASER = (
    GOOD.replace('process = "router"', 'process = "laser"')
    .replace("thickness_mm = 6", "thickness_mm = 3")
    .split("[router]")[0]
    + LASER
)


def test_a_laser_material_tuned_for_another_power_is_refused_naming_the_fitting():
    import dataclasses

    from fabkit.job import default_material
    from fabkit.pipeline import check_machine_material

    co2, diode = load_machine("co2-laser-600"), load_machine("diode-laser-400")
    with pytest.raises(InvalidInputError) as err:
        check_machine_material(co2, load_material("plywood-3mm"))
    message = str(err.value)
    assert "plywood-3mm.toml:" in message  # the file and line of laser_power_w
    assert "for a 10 W laser, and co2-laser-600 has 60 W, 6.0 times more" in message
    assert "plywood-3mm-co2" in message  # the bundled one that fits
    with pytest.raises(InvalidInputError, match=r"6\.0 times less"):
        check_machine_material(diode, load_material("plywood-3mm-co2"))
    # a machine that does not say its power is not checked
    unknown = dataclasses.replace(
        co2, laser=dataclasses.replace(co2.laser, power_w=None)
    )
    check_machine_material(unknown, load_material("plywood-3mm"))
    # without --material each laser gets the plywood tuned for it
    assert default_material(co2).name == "plywood-3mm-co2"
    assert default_material(diode).name == "plywood-3mm"
    for name in list_profiles("profiles"):
        mat = load_material(name)
        if mat.laser is not None:  # every bundled laser material says its laser
            assert mat.laser.laser_power_w is not None, name


def test_the_bundled_materials_load():
    names = list_profiles("profiles")
    assert {
        "plywood-6mm",
        "plywood-6mm-vbit",
        "plywood-4mm",
        "plywood-4mm-desktop",
        "plywood-3mm",
        "plywood-3mm-co2",
        "acrylic-3mm",
    } <= set(names)
    for name in names:
        m = load_material(name)
        assert m.thickness > 0
        assert m.process in ("router", "laser")
        assert m.sheet_width > 2 * m.sheet_margin
        assert list(m.stock_radii) == sorted(m.stock_radii)
    assert load_material("plywood-6mm").thickness == 6.0
    assert load_material("acrylic-3mm").process == "laser"


@pytest.mark.parametrize("name", list_profiles("profiles"))
def test_every_bundled_material_has_its_cutting_section(name):
    m = load_material(name)
    if m.process == "router":
        assert isinstance(m.router, RouterCut)
        assert m.laser is None
        r = m.router
        assert m.spacing >= 2 * r.tool_diameter_mm + MIN_CLEARANCE_MM["router"]
        assert 0 < r.step_down_mm <= m.thickness
        assert 0 <= r.breakthrough_mm <= 2
        assert 0 < r.tab_height_mm < m.thickness
        assert r.safe_z_mm > r.retract_z_mm > 0
        assert isinstance(r.tab_count, int)
        assert isinstance(r.climb, bool)
    else:
        assert isinstance(m.laser, LaserCut)
        assert m.router is None
        c = m.laser
        assert m.spacing >= 2 * c.kerf_mm + MIN_CLEARANCE_MM["laser"]
        assert 0 < c.cut_power_pct <= 100
        assert 0 < c.engrave_power_pct <= 100
        assert isinstance(c.cut_passes, int)
        assert c.cut_passes >= 1
        assert 0 < c.kerf_mm <= 1
        assert isinstance(c.air_assist, bool)


@pytest.mark.parametrize("name", list_profiles("profiles"))
def test_the_bundled_tools_can_cut_the_parts_they_make(name):
    m = load_material(name)
    width = m.router.tool_diameter_mm if m.router else m.laser.kerf_mm
    assert width < m.tie_hole_diameter  # the cable-tie holes can be cut
    # two neighbours' cuts leave material standing between them: no loose scraps
    assert m.spacing > 2 * width
    if m.router:
        passes = math.ceil(
            (m.thickness + m.router.breakthrough_mm) / m.router.step_down_mm
        )
        assert passes <= 8


def test_the_dataclasses_match_the_schema():
    assert set(RouterCut.__dataclass_fields__) == set(ROUTER_KEYS)
    assert set(LaserCut.__dataclass_fields__) == set(LASER_KEYS)


def test_a_profile_by_path(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(GOOD)
    m = load_material(path)
    assert m.name == "test"
    assert m.stock_radii == (8.0, 10.0, 20.0)
    assert m.disk_margin == 5.0  # the default of an optional key
    assert m.router.tool_diameter_mm == 3.175
    assert m.router.tab_count == 4
    assert m.router.climb is False
    assert m.laser is None
    assert m.keep_grain is False  # optional, off unless the profile says so
    assert m.router.engrave_tool_diameter_mm == 0.7
    assert m.router.engraves_separately
    assert legibility_note(m) is None  # 3 mm letters of 0.7 mm strokes
    # optional: without it the cutting tool engraves, and 3 mm letters of 3.175 mm
    # strokes run together: said, not refused (the bundled plywood-6mm does so)
    text = GOOD.replace("engrave_tool_diameter_mm = 0.7\n", "")
    path.write_text(text)
    m = load_material(path)
    assert m.router.engrave_tool_diameter_mm == 0.0
    assert not m.router.engraves_separately
    note = legibility_note(m)
    assert note is not None
    assert "3 mm high with 3.175 mm strokes" in note
    assert "engrave_tool_diameter_mm" in note
    # under half a stroke a label is one pit: refused
    path.write_text(
        text.replace("label_min_cap_height_mm = 3", "label_min_cap_height_mm = 1")
    )
    with pytest.raises(
        ProfileError, match=r"at least half the engraved stroke's width"
    ):
        load_material(path)
    path.write_text(
        GOOD.replace("spacing_mm = 8\n", "spacing_mm = 8\nkeep_grain = true\n")
    )
    assert load_material(path).keep_grain is True


def test_the_legibility_warning_counts_the_labels_made():
    """Given the labels' cap heights, the warning counts those under three strokes."""
    m = load_material("plywood-6mm")  # the 3.175 mm cutting tool engraves
    least = 3 * 3.175
    assert legibility_note(m, [least, 12.0, 20.0]) is None
    note = legibility_note(m, [3.0, 5.25, least - 0.01, 10.0, 12.0])
    assert note.startswith("3 of 5 labels are under 9.5 mm high (down to 3.0 mm)")
    assert "3.175 mm strokes (the cutting tool engraves them)" in note
    assert "plywood-6mm-vbit" in note
    # a V-bit of 0.7 mm: 3 mm letters read
    assert legibility_note(load_material("plywood-6mm-vbit"), [3.0, 6.0]) is None
    assert legibility_note(m, []) is None


def test_a_laser_profile_by_path(tmp_path):
    path = tmp_path / "laser.toml"
    path.write_text(GOOD_LASER)
    m = load_material(path)
    assert m.router is None
    assert m.laser == LaserCut(
        cut_power_pct=100.0,
        cut_speed_mm_min=300.0,
        cut_passes=2,
        engrave_power_pct=30.0,
        engrave_speed_mm_min=3000.0,
        kerf_mm=0.2,
        air_assist=True,
    )


def _line_of(text, fragment):
    """The 1-based line of ``fragment`` in ``text``."""
    return text[: text.index(fragment)].count("\n") + 1


# A range or consistency error in the cutting sections: (profile, old, new, key, message).
# The error must name the file and the line where ``key`` is set, in one line.
CUTTING_MISTAKES = [
    (
        "router",
        "feed_mm_min = 1500",
        "feed_mm_min = 0",
        "feed_mm_min",
        r"expected a number > 0",
    ),
    ("router", "plunge_mm_min = 300", "plunge_mm_min = -5", "plunge_mm_min", r"> 0"),
    (
        "router",
        "spindle_rpm = 18000",
        'spindle_rpm = "fast"',
        "spindle_rpm",
        "expected a number",
    ),
    (
        "router",
        "tool_diameter_mm = 3.175",
        "tool_diameter_mm = 0",
        "tool_diameter_mm",
        "at least 0.5 mm",
    ),
    ("router", "step_down_mm = 2", "step_down_mm = 0", "step_down_mm", "> 0"),
    (
        "router",
        "step_down_mm = 2",
        "step_down_mm = 6.5",
        "step_down_mm",
        r"step_down_mm = 6.5: expected a number > 0 "
        r"and at most \[material\] thickness_mm \(6\)",
    ),
    (
        "router",
        "breakthrough_mm = 0.3",
        "breakthrough_mm = 2.5",
        "breakthrough_mm",
        r">= 0 and <= 2",
    ),
    (
        "router",
        "breakthrough_mm = 0.3",
        "breakthrough_mm = -0.1",
        "breakthrough_mm",
        r">= 0 and <= 2",
    ),
    (
        "router",
        "tab_height_mm = 1.5",
        "tab_height_mm = 6",
        "tab_height_mm",
        r"less than \[material\] thickness_mm",
    ),
    ("router", "tab_height_mm = 1.5", "tab_height_mm = 0", "tab_height_mm", "> 0"),
    (
        "router",
        "tab_count = 4",
        "tab_count = 2.5",
        "tab_count",
        "expected a whole number",
    ),
    ("router", "tab_count = 4", "tab_count = -1", "tab_count", ">= 0"),
    (
        "router",
        "engrave_depth_mm = 0.5",
        "engrave_depth_mm = 7",
        "engrave_depth_mm",
        "less than",
    ),
    (
        "router",
        "safe_z_mm = 10",
        "safe_z_mm = 2",
        "safe_z_mm",
        r"expected more than retract_z_mm \(2\)",
    ),
    ("router", "retract_z_mm = 2", "retract_z_mm = 0", "retract_z_mm", "> 0"),
    (
        "router",
        "ramp_angle_deg = 5",
        "ramp_angle_deg = 60",
        "ramp_angle_deg",
        r"0 \(a straight plunge\) or 1 \.\. 45 degrees",
    ),
    (  # a ramp of metres a pass: one sheet's program filled 14 GB at 0.001
        "router",
        "ramp_angle_deg = 5",
        "ramp_angle_deg = 0.001",
        "ramp_angle_deg",
        r"0 \(a straight plunge\) or 1 \.\. 45 degrees",
    ),
    ("router", "climb = false", "climb = 0", "climb", "expected true or false"),
    ("router", "spin_up_s = 3", "spin_up_s = -1", "spin_up_s", ">= 0"),
    (
        "router",
        "tie_hole_diameter_mm = 5",
        "tie_hole_diameter_mm = 2",
        "tie_hole_diameter_mm",
        r"expected at least \[router\] tool_diameter_mm \(3.175\): a hole narrower "
        "than the end mill cannot be cut",
    ),
    (
        "laser",
        "tie_hole_diameter_mm = 5",
        "tie_hole_diameter_mm = 0.1",
        "tie_hole_diameter_mm",
        r"expected at least \[laser\] kerf_mm \(0.2\)",
    ),
    (
        "router",
        "engrave_feed_mm_min = 1000",
        "engrave_feed_mm_min = 0",
        "engrave_feed_mm_min",
        "> 0",
    ),
    (
        "router",
        "feed_mm_min = 1500",
        "feed_mm_mn = 1500",
        "feed_mm_mn",
        "did you mean 'feed_mm_min'",
    ),
    (
        "router",
        "tool_diameter_mm = 3.175",
        "tool_diameter_mm = 7.5",
        "spacing_mm",
        r"\[parts\] spacing_mm = 8: expected at least 2 x \[router\] tool_diameter_mm "
        r"\(7.5\) \+ 1 mm clearance = 16 mm",
    ),
    (
        "laser",
        "cut_power_pct = 100",
        "cut_power_pct = 120",
        "cut_power_pct",
        r"> 0 and <= 100",
    ),
    (
        "laser",
        "cut_power_pct = 100",
        "cut_power_pct = 0",
        "cut_power_pct",
        r"> 0 and <= 100",
    ),
    (
        "laser",
        "engrave_power_pct = 30",
        "engrave_power_pct = -3",
        "engrave_power_pct",
        r"<= 100",
    ),
    (
        "laser",
        "cut_passes = 2",
        "cut_passes = 0",
        "cut_passes",
        "a whole number 1 .. 40",
    ),
    ("laser", "cut_passes = 2", "cut_passes = 1000000", "cut_passes", "1 .. 40"),
    ("router", "tab_count = 4", "tab_count = 10000", "tab_count", "at most 24"),
    ("router", "spin_up_s = 3", "spin_up_s = 1e9", "spin_up_s", "at most 120 s"),
    (
        "router",
        "step_down_mm = 2",
        "step_down_mm = 0.1",
        "step_down_mm",
        r"63 passes through the sheet; expected at least 0\.158 mm",
    ),
    (
        "laser",
        "cut_passes = 2",
        "cut_passes = 1.5",
        "cut_passes",
        "expected a whole number",
    ),
    ("laser", "kerf_mm = 0.2", "kerf_mm = 0", "kerf_mm", r"> 0 and <= 1"),
    ("laser", "kerf_mm = 0.2", "kerf_mm = 1.5", "kerf_mm", r"> 0 and <= 1"),
    (
        "laser",
        "cut_speed_mm_min = 300",
        "cut_speed_mm_min = 0",
        "cut_speed_mm_min",
        "> 0",
    ),
    ("laser", "air_assist = true", 'air_assist = "yes"', "air_assist", "true or false"),
    (
        "laser",
        "spacing_mm = 8",
        "spacing_mm = 0.6",
        "spacing_mm",
        r"expected at least 2 x \[laser\] kerf_mm \(0.2\) \+ 0.5 mm clearance = 0.9 mm",
    ),
]


@pytest.mark.parametrize(("profile", "old", "new", "key", "message"), CUTTING_MISTAKES)
def test_cutting_mistakes_are_one_line_naming_file_line_and_key(
    tmp_path, profile, old, new, key, message
):
    good = GOOD if profile == "router" else GOOD_LASER
    assert old in good
    text = good.replace(old, new)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ProfileError, match=message) as err:
        load_material(path)
    shown = str(err.value)
    assert "\n" not in shown
    line = _line_of(text, f"\n{key} =") + 1
    assert shown.startswith(f"{path}:{line}: ")
    assert key in shown


def test_a_router_profile_with_a_laser_section_is_refused(tmp_path):
    text = GOOD + "\n" + LASER
    path = tmp_path / "both.toml"
    path.write_text(text)
    with pytest.raises(ProfileError) as err:
        load_material(path)
    line = _line_of(text, "[laser]")
    assert str(err.value) == (
        f'{path}:{line}: [laser] not for process = "router": expected a [router] '
        "section instead of [laser]"
    )


def test_a_laser_profile_with_a_router_section_is_refused(tmp_path):
    router = GOOD[GOOD.index("[router]") :]
    text = GOOD_LASER + "\n" + router
    path = tmp_path / "both.toml"
    path.write_text(text)
    with pytest.raises(
        ProfileError, match=r'\[router\] not for process = "laser"'
    ) as e:
        load_material(path)
    assert str(e.value).startswith(f"{path}:{_line_of(text, '[router]')}: ")


def test_a_laser_section_in_a_router_profile_without_a_router_section(tmp_path):
    text = GOOD.split("[router]")[0] + LASER
    path = tmp_path / "swapped.toml"
    path.write_text(text)
    with pytest.raises(ProfileError, match=r'\[laser\] not for process = "router"'):
        load_material(path)


@pytest.mark.parametrize(("good", "process"), [(GOOD, "router"), (GOOD_LASER, "laser")])
def test_the_cutting_section_is_required(tmp_path, good, process):
    text = good.split(f"[{process}]")[0]
    path = tmp_path / "bare.toml"
    path.write_text(text)
    with pytest.raises(ProfileError) as err:
        load_material(path)
    assert str(err.value) == (
        f'{path}:{_line_of(text, "process =")}: process = "{process}": expected a '
        f"[{process}] section with its cutting parameters (see profiles/README.md)"
    )


@pytest.mark.parametrize("key", [k for k, v in ROUTER_KEYS.items() if v.required])
def test_every_router_key_is_required(tmp_path, key):
    lines = [ln for ln in GOOD.splitlines() if not ln.startswith(f"{key} =")]
    text = "\n".join(lines) + "\n"
    path = tmp_path / "short.toml"
    path.write_text(text)
    with pytest.raises(ProfileError, match=rf"\[router\] missing key '{key}'") as err:
        load_material(path)
    assert str(err.value).startswith(f"{path}:{_line_of(text, '[router]')}: ")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "thickness_mm = 6",
            "thicknes_mm = 6",
            r":6: \[material\] unknown key "
            r"'thicknes_mm'; did you mean 'thickness_mm'\?",
        ),
        (
            "thickness_mm = 6",
            'thickness_mm = "6"',
            r":6: \[material\] thickness_mm "
            r'= "6": expected a number',
        ),
        (
            "margin_mm = 10",
            "margin_mm = -1",
            r":11: \[sheet\] margin_mm = -1: "
            r"expected a number >= 0",
        ),
        (
            # the cut around a part at the margin went off the sheet: loose strips
            # of its edge, or a laser outside its travel
            "margin_mm = 10",
            "margin_mm = 3",
            r":11: \[sheet\] margin_mm = 3: expected at least \[router\] "
            r"tool_diameter_mm \(3.175 mm\)",
        ),
        (
            "spacing_mm = 8",
            "spacing_mm = 1e9",
            r":\d+: \[parts\] spacing_mm = 1e\+09: expected at most the sheet's "
            r"usable side",
        ),
        (
            # a key of another section, or in capitals: "did you mean" missed both
            "spacing_mm = 8",
            "spacing_mm = 8\nmargin_mm = 10",
            r":\d+: \[parts\] unknown key 'margin_mm'; it belongs in \[sheet\]",
        ),
        (
            "spindle_rpm = 18000",
            "SPINDLE_RPM = 18000",
            r":\d+: \[router\] unknown key 'SPINDLE_RPM'; did you mean 'spindle_rpm'\? "
            r"\(keys are lower case\)",
        ),
        (
            'name = "test"',
            'name = "test"\nname = "again"',
            r":3:\d+: not valid TOML: Cannot overwrite a value \(a key or a \[section\] "
            r"given twice",
        ),
        (
            'name = "test"',
            'name = ""',
            r':2: name = "": expected a name of 1 to 64 characters',
        ),
        (
            # the programs' header (router NAME, ...) would end the name at the space
            'name = "test"',
            'name = "my birch (shop)"',
            r":2: name = \"my birch \(shop\)\": expected a name .* without spaces",
        ),
        (
            'process = "router"',
            'process = "plasma"',
            r':3: process = "plasma": '
            r'expected one of "router", "laser"',
        ),
        (
            "[sheet]",
            "[sheets]",
            r":8: unknown section \[sheets\]; did you mean \[sheet\]",
        ),
        (
            "stock_radii_mm = [10, 8, 20]",
            "stock_radii_mm = [10, 0]",
            r":20: \[parts\] "
            r"stock_radii_mm = \[10, 0\]: expected a number > 0",
        ),
        ("spacing_mm = 8\n", "", r"\[parts\].*missing key 'spacing_mm'"),
        ("schema = 1", "schema = 2", r":1: schema = 2: this fabkit reads schema 1"),
        (  # a key a newer schema may add: the version is what to say
            'schema = 1\nname = "test"\nprocess = "router"\n\n[material]\nthickness_mm = 6',
            'schema = 2\nname = "test"\nprocess = "router"\n\n[material]\nthickness_mm = 6'
            "\ndensity_kg_m3 = 600",
            r"bad.toml:1: schema = 2: this fabkit reads schema 1",
        ),
        (
            "label_min_cap_height_mm = 3",
            "label_min_cap_height_mm = 9",
            "expected at most label_cap_height_mm",
        ),
        ("width_mm = 600", "width_mm = 600 mm", "not valid TOML"),
        (
            "spacing_mm = 8\n",
            'spacing_mm = 8\nkeep_grain = "yes"\n',
            r'\[parts\] keep_grain = "yes"',
        ),
        (  # metres written as millimetres
            "width_mm = 600",
            "width_mm = 0.6",
            r":9: \[sheet\] width_mm = 0.6: expected a length of at least 20 mm",
        ),
        (  # a quarter inch, or metres: it was taken, and cut in seven passes
            "thickness_mm = 6",
            "thickness_mm = 0.25",
            r":6: \[material\] thickness_mm = 0.25: expected a thickness of at least "
            r"0.5 mm \(sizes are in mm: metres or inches given\?\)",
        ),
        # TOML has inf and nan; no length of a sheet or a part is either
        ("width_mm = 600", "width_mm = inf", r":9: \[sheet\] width_mm = inf: .*finite"),
        ("thickness_mm = 6", "thickness_mm = nan", r":6: .*expected a finite number"),
        (
            "stock_radii_mm = [10, 8, 20]",
            "stock_radii_mm = [10, inf]",
            r":20: .*a list of finite numbers",
        ),
        ("[sheet]", "[[sheet]]", r":8: \[\[sheet\]\] is an array of tables; write"),
    ],
)
def test_mistakes_are_one_clear_line(tmp_path, old, new, message):
    assert old in GOOD
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace(old, new))
    with pytest.raises(ProfileError, match=message) as err:
        load_material(path)
    text = str(err.value)
    assert "\n" not in text
    assert str(path) in text


def test_unknown_profile_name_suggests_the_closest():
    with pytest.raises(ProfileError, match="did you mean 'plywood-6mm'") as err:
        find_profile("plywod-6mm", "profiles")
    assert "bundled:" in str(err.value)
    with pytest.raises(ProfileError, match="no such profile file"):
        find_profile("nowhere.toml", "profiles")


def test_a_name_with_a_folder_is_a_path_never_a_bundled_profile(tmp_path, monkeypatch):
    # ``../profiles/plywood-6mm`` from inside the bundled folder's sibling would name
    # the bundled file by accident when looked up as a name
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").mkdir()
    with pytest.raises(ProfileError, match="no such profile file") as err:
        find_profile("../profiles/plywood-6mm", "profiles")
    assert "bundled" not in str(err.value)
    (tmp_path / "mine" / "birch.toml").write_text(GOOD)
    with pytest.raises(ProfileError, match=r"did you mean mine/birch\.toml\?"):
        find_profile("mine/birch", "profiles")
    with pytest.raises(ProfileError, match="a folder, not a profile file"):
        find_profile("mine/", "profiles")
    assert find_profile("mine/birch.toml", "profiles") == Path("mine/birch.toml")
    assert find_profile("plywood-6mm", "profiles").name == "plywood-6mm.toml"


def test_a_file_named_like_a_bundled_profile_does_not_replace_it(tmp_path, monkeypatch):
    # a note or a copy being edited in the current folder, named desktop-router-300,
    # silently became that machine (800 mm of travel), or made the name unusable
    monkeypatch.chdir(tmp_path)
    (tmp_path / "plywood-6mm").write_text("notes\n")
    found = find_profile("plywood-6mm", "profiles")
    assert found.parent.name == "profiles"
    assert found.read_text().startswith("schema")
    assert load_material("plywood-6mm").thickness == 6.0
    assert find_profile("./plywood-6mm", "profiles") == Path("plywood-6mm")  # asked for
    (tmp_path / "birch").write_text(GOOD)  # no bundled one of the name: the file
    assert find_profile("birch", "profiles") == Path("birch")


@pytest.mark.parametrize(
    "encode",
    [lambda t: t.encode("utf-16"), lambda t: b"\x89PNG\r\n\x1a\n" + t.encode()],
    ids=["utf-16", "binary"],
)
def test_a_profile_that_is_not_utf8_text_is_one_line(tmp_path, encode):
    path = tmp_path / "saved-wrong.toml"
    path.write_bytes(encode(GOOD))
    with pytest.raises(ProfileError, match="not a UTF-8 text file") as err:
        load_material(path)
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_a_profile_saved_with_a_byte_order_mark_loads(tmp_path):
    path = tmp_path / "notepad.toml"
    path.write_bytes(b"\xef\xbb\xbf" + GOOD.replace("\n", "\r\n").encode())
    assert load_material(path).name == "test"


@pytest.mark.parametrize(
    ("old", "new", "key", "expected"),
    [
        ("safe_z_mm = 10", "safe_z_mm = 500", "safe_z_mm", "expected at most 74"),
        (
            "spindle_rpm = 18000",
            "spindle_rpm = 90000",
            "spindle_rpm",
            r"expected 0 .. 24000 rpm \(generic-router-800's \[spindle\] range\)",
        ),
        (
            "feed_mm_min = 1500",
            "feed_mm_min = 1e9",
            "feed_mm_min",
            r"expected at most 5000 mm/min \(generic-router-800's X and Y max rate\)",
        ),
        (
            "plunge_mm_min = 300",
            "plunge_mm_min = 2000",
            "plunge_mm_min",
            r"expected at most 1500 mm/min \(generic-router-800's Z max rate\)",
        ),
    ],
)
def test_heights_and_speeds_beyond_the_machine_name_the_profile_line(
    tmp_path, old, new, key, expected
):
    from fabkit.errors import InvalidInputError
    from fabkit.gcode.machine import load_machine
    from fabkit.pipeline import check_machine_material

    text = GOOD.replace(old, new)
    path = tmp_path / "high.toml"
    path.write_text(text)
    with pytest.raises(InvalidInputError, match=expected) as err:
        check_machine_material(load_machine("generic-router-800"), load_material(path))
    assert f"{path}:{_line_of(text, new)}: [router] {key} = " in str(err.value)


def test_a_machine_and_a_material_profile_swapped_say_which_is_which():
    from fabkit.gcode.machine import load_machine

    material = load_material("plywood-6mm").path
    with pytest.raises(
        ProfileError, match=r"a material profile .* give it as --material"
    ):
        load_machine(material)
    machine = load_machine("generic-router-800").path
    with pytest.raises(
        ProfileError, match=r"a machine profile .* give it as --machine"
    ):
        load_material(machine)


def test_ones_own_profiles_are_found_by_name_and_listed(tmp_path, monkeypatch, capsys):
    # from a wheel the bundled folder is in site-packages: a profile of one's own had
    # to be given by its path every time
    from fabkit.cli import main
    from fabkit.config import is_bundled, own_dir

    monkeypatch.setenv("FABKIT_CONFIG_DIR", str(tmp_path / "cfg"))
    assert own_dir("profiles") == tmp_path / "cfg" / "profiles"
    with pytest.raises(ProfileError, match=r"or put my-ply\.toml in .*cfg/profiles\)"):
        load_material("my-ply")
    own_dir("profiles").mkdir(parents=True)
    (own_dir("profiles") / "my-ply.toml").write_text(GOOD)
    mine = load_material("my-ply")
    assert mine.name == "test"
    assert mine.path == own_dir("profiles") / "my-ply.toml"
    assert not is_bundled(mine.path, "profiles")
    assert "my-ply" in list_profiles("profiles")
    assert "my-ply" not in list_profiles("profiles", own=False)
    # a misspelt one of one's own gets its "did you mean" too, and the list
    with pytest.raises(ProfileError, match=r"did you mean 'my-ply'.*yours in .*my-ply"):
        load_material("my-plt")
    # a bare name is always the bundled profile of that name: one's own is shadowed,
    # and `fabkit profiles` says so
    (own_dir("profiles") / "plywood-6mm.toml").write_text(GOOD)
    assert load_material("plywood-6mm").name == "plywood-6mm"
    assert main(["profiles"]) == 0
    out = capsys.readouterr().out
    assert "my-ply" in out
    assert str(own_dir("profiles") / "my-ply.toml") in out
    assert "plywood-6mm.toml is not used: the bundled plywood-6mm takes its name" in out
    assert f"your own: NAME.toml in {own_dir('machines')}" in out
    for name in list_profiles("machines"):
        assert str(find_profile(name, "machines")) in out
    # a broken one of one's own is listed, not fatal
    (own_dir("profiles") / "broken.toml").write_text("schema = 1\nname = 3\n")
    assert main(["profiles"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert "NOT USABLE: " in next(x for x in listed if x.startswith("  broken "))


def test_a_program_made_for_ones_own_machine_finds_it_by_name(
    tmp_path, monkeypatch, capsys
):
    from fabkit.cli import main
    from fabkit.config import own_dir

    monkeypatch.setenv("FABKIT_CONFIG_DIR", str(tmp_path / "cfg"))
    nc = tmp_path / "job.nc"
    nc.write_text("(router my-router, tool 3.175 mm)\nG21 G90\nG0 X10 Y10\nM30\n")
    assert main(["simulate", str(nc)]) == 1
    assert "none of yours in" in capsys.readouterr().err
    own_dir("machines").mkdir(parents=True)
    bundled = find_profile("generic-router-800", "machines").read_text()
    (own_dir("machines") / "my-router.toml").write_text(bundled)
    assert main(["simulate", str(nc)]) == 0, capsys.readouterr().err


def test_a_program_made_for_a_copy_that_kept_the_bundled_name_asks_which(
    tmp_path, monkeypatch, capsys
):
    # a copy of the bundled file keeps name = "generic-router-800" inside: its
    # programs then silently got the bundled profile's travel and work origin
    from fabkit.cli import main
    from fabkit.config import own_dir

    monkeypatch.setenv("FABKIT_CONFIG_DIR", str(tmp_path / "cfg"))
    own_dir("machines").mkdir(parents=True)
    bundled = find_profile("generic-router-800", "machines").read_text()
    (own_dir("machines") / "shop.toml").write_text(bundled)
    nc = tmp_path / "job.nc"
    nc.write_text("(router generic-router-800, tool 3.175 mm)\nG21 G90\nG0 X10\nM30\n")
    assert main(["simulate", str(nc)]) == 1
    err = capsys.readouterr().err
    assert "the name of a bundled machine and of your" in err
    assert "shop.toml" in err
    assert main(["simulate", str(nc), "--machine", "generic-router-800"]) == 0
    # renamed inside, it is found by that name, which the programs carry
    (own_dir("machines") / "shop.toml").write_text(
        bundled.replace('name = "generic-router-800"', 'name = "my-shop"')
    )
    nc.write_text("(router my-shop, tool 3.175 mm)\nG21 G90\nG0 X10\nM30\n")
    assert main(["simulate", str(nc)]) == 0, capsys.readouterr().err
    assert "shop.toml" in capsys.readouterr().err


def test_a_disk_shape_is_hull_by_default_and_round_when_asked(tmp_path):
    assert load_material("plywood-6mm").disk_shape == "hull"
    path = tmp_path / "m.toml"
    path.write_text(GOOD.replace("[parts]\n", '[parts]\ndisk_shape = "round"\n', 1))
    assert load_material(path).disk_shape == "round"


@pytest.mark.parametrize(
    ("line", "named"),
    [
        ('disk_shape = "oval"', ("disk_shape", '"hull"', '"round"')),
        # at 0 every hole of a hull disk broke through its edge, and the parts check
        # stopped the job as a bug
        ("disk_margin_mm = 0", ("disk_margin_mm", "0.75")),
    ],
)
def test_a_support_disk_setting_out_of_range_is_refused_in_one_line(
    tmp_path, line, named
):
    path = tmp_path / "m.toml"
    path.write_text(GOOD.replace("[parts]\n", f"[parts]\n{line}\n", 1))
    with pytest.raises(ProfileError) as info:
        load_material(path)
    message = str(info.value)
    assert "\n" not in message
    for text in named:
        assert text in message


@pytest.mark.parametrize(
    ("key", "value"),
    [("engrave_speed_mm_min", "0.001"), ("cut_speed_mm_min", "0.4")],
)
def test_a_feed_below_one_mm_min_is_refused_not_written_as_f0(tmp_path, key, value):
    """G-code writes feeds as whole mm/min: 0.4 became F0, which GRBL rejects."""
    import re

    from fabkit.config import bundled_dir
    from fabkit.errors import ProfileError
    from fabkit.fab.material import load_material

    text = (bundled_dir("profiles") / "plywood-3mm.toml").read_text()
    own = tmp_path / "slow.toml"
    own.write_text(re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", text))
    with pytest.raises(ProfileError, match=rf"{key} = {value}: expected"):
        load_material(str(own))


@pytest.mark.parametrize("value", ["0.125", "0.25"])
def test_a_tool_diameter_in_inches_is_refused(tmp_path, value):
    """1/8 in written as 0.125 mm passed, and every offset cut was made for it."""
    import re

    from fabkit.config import bundled_dir
    from fabkit.errors import ProfileError
    from fabkit.fab.material import load_material

    text = (bundled_dir("profiles") / "plywood-6mm.toml").read_text()
    own = tmp_path / "inch.toml"
    own.write_text(
        re.sub(r"(?m)^tool_diameter_mm = .*$", f"tool_diameter_mm = {value}", text)
    )
    with pytest.raises(
        ProfileError, match=rf"tool_diameter_mm = {value}: expected"
    ) as e:
        load_material(str(own))
    message = str(e.value)
    assert "inches given?" in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("sheet", "turned"), [((170.0, 290.0), True), ((290.0, 190.0), False)]
)
def test_a_sheet_that_fits_only_turned_says_to_swap_its_sides(sheet, turned):
    import dataclasses

    from fabkit.pipeline import check_machine_material

    desk = load_machine("desktop-router-300")  # 297 x 177 mm from its origin
    mat = dataclasses.replace(
        load_material("plywood-4mm-desktop"),
        sheet_width=sheet[0],
        sheet_height=sheet[1],
    )
    with pytest.raises(InvalidInputError, match="does not fit its work area") as err:
        check_machine_material(desk, mat)
    message = str(err.value)
    assert ("swap [sheet] width_mm and height_mm" in message) is turned, message
    assert ("use a smaller sheet" in message) is not turned, message
