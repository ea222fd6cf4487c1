"""The firmware spec: the shipped files are sound, a broken copy fails listing every problem,
and bad config input raises one ConfigError naming the file, the key and the value.

Broken copies are the shipped files with text substitutions, written into ``tmp_path``; each
substitution asserts that its target text exists, so a change to the shipped files shows up
here as a clear failure rather than as a silently unbroken copy.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ammr.errors import AmmrError, ConfigError, SpecError
from ammr.firmware_spec import check_spec, default_spec, load_spec, resource_text
from ammr.firmware_spec.spec import frame_bits_nominal, frame_bits_worst_case


def section_sub(text: str, section: str, old: str, new: str) -> str:
    """Replace ``old`` by ``new`` inside the TOML table ``[section]`` only."""
    start = text.index(f"[{section}]\n")
    end = text.find("\n[", start + 1)
    end = len(text) if end < 0 else end
    block = text[start:end]
    assert old in block, f"[{section}] of the shipped file has no {old!r}: update this test"
    return text[:start] + block.replace(old, new, 1) + text[end:]


def dbc_sub(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, f"the shipped DBC has {text.count(old)} x {old!r}: update this test"
    return text.replace(old, new)


# The five consistency problems of the broken copy: (file, edit, what check_spec reports).
BROKEN = [
    ("dbc", ("BO_ 801 WheelEncoders: 8 WheelBoard", "BO_ 800 WheelEncoders: 8 WheelBoard"),
     "duplicate frame ID 0x320: WheelSpeeds and WheelEncoders"),
    ("toml", ("frames.ImuGyro", "timeout_s = 0.050", "timeout_s = 0.005"),
     "ImuGyro (0x360): period 0.01 s is not shorter than its timeout 0.005 s"),
    ("toml", ("frames.ArmSync", "e2e_data_id = 0x0B46", ""),
     "ArmSync (0x246): command frame sent by 'host' without E2E protection"),
    ("dbc", ("SG_ speed_fl_rad_s : 0|16@1- (0.001,0) [-32.767|32.767]",
             "SG_ speed_fl_rad_s : 0|16@1- (0.001,0) [-40|40]"),
     "WheelSpeeds (0x320): signal speed_fl_rad_s range [-40.0, 40.0] rad/s needs raw values -40000..40000, "
     "but 16 signed bits hold -32768..32767"),
    ("toml", ("buses.can0", "max_load = 0.60", "max_load = 0.20"),
     "bus can0: worst-case load 29.7% at nominal rates exceeds its budget 20%"),
]
EXPECTED_PROBLEMS = [want for _, _, want in BROKEN]


def apply_edits(tmp_path: Path, cases) -> tuple[Path, Path]:
    dbc = resource_text("ammr.dbc")
    behaviour = resource_text("behaviour.toml")
    for kind, edit, _ in cases:
        if kind == "dbc":
            dbc = dbc_sub(dbc, *edit)
        else:
            behaviour = section_sub(behaviour, *edit)
    (tmp_path / "broken.dbc").write_text(dbc, encoding="utf-8")
    (tmp_path / "broken.toml").write_text(behaviour, encoding="utf-8")
    return tmp_path / "broken.dbc", tmp_path / "broken.toml"


def write_broken_copy(tmp_path: Path) -> tuple[Path, Path]:
    return apply_edits(tmp_path, BROKEN)


@pytest.fixture
def broken(tmp_path: Path) -> tuple[Path, Path]:
    return write_broken_copy(tmp_path)


def write_behaviour(tmp_path: Path, section: str, old: str, new: str) -> Path:
    p = tmp_path / "behaviour.toml"
    p.write_text(section_sub(resource_text("behaviour.toml"), section, old, new), encoding="utf-8")
    return p


# -- the shipped spec ------------------------------------------------------------------------

def test_shipped_spec_passes_check_spec() -> None:
    spec = load_spec(check=False)
    assert check_spec(spec) == []
    assert spec.problems == ()
    assert default_spec() is default_spec()


def test_shipped_spec_contents(spec) -> None:
    assert len(spec.frames) == len(spec.by_id) == 29
    # Priority follows urgency: e-stop < commands < feedback < status < heartbeats.
    assert spec.frames["EStop"].frame_id == 0
    assert max(f.frame_id for f in spec.frames.values() if f.sender == "host" and f.family != "Heartbeat") < \
        min(f.frame_id for f in spec.frames.values() if f.sender != "host")
    # Every command frame is E2E protected, with distinct data IDs.
    commands = [f for f in spec.frames.values() if f.sender == "host"]
    assert all(f.has_e2e for f in commands)
    ids = [f.e2e_data_id for f in spec.frames.values() if f.has_e2e]
    assert len(ids) == len(set(ids))
    assert [f.index for f in spec.family("JointCommand")] == [1, 2, 3, 4, 5, 6]
    nominal, worst = spec.bus_load("can0")
    assert worst <= spec.buses["can0"].max_load and nominal < worst


def test_frame_bit_counts() -> None:
    # 8-byte standard frame: 44 + 64 bits + 3 IFS = 111 without stuffing; worst case + 24 stuff bits.
    assert frame_bits_nominal(8) == 111
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_nominal(0) == 47


# -- a broken copy: every problem at once ----------------------------------------------------

def test_broken_copy_lists_every_problem(broken: tuple[Path, Path]) -> None:
    dbc, behaviour = broken
    spec = load_spec(dbc, behaviour, check=False)
    problems = check_spec(spec)
    for want in EXPECTED_PROBLEMS:
        assert any(want in p for p in problems), f"missing problem {want!r} in {problems}"
    assert len(problems) >= len(EXPECTED_PROBLEMS)


def test_load_spec_raises_one_spec_error_with_all_problems(broken: tuple[Path, Path]) -> None:
    dbc, behaviour = broken
    with pytest.raises(SpecError) as ei:
        load_spec(dbc, behaviour)
    err = ei.value
    assert isinstance(err, ConfigError) and isinstance(err, AmmrError)
    assert len(err.problems) >= len(EXPECTED_PROBLEMS)
    text = str(err)
    assert text.startswith(f"{len(err.problems)} problems in the firmware spec:")
    for want in EXPECTED_PROBLEMS:
        assert want in text


@pytest.mark.parametrize("case", BROKEN, ids=["duplicate_id", "period_timeout", "no_e2e", "range_bits", "budget"])
def test_each_problem_alone_is_found(tmp_path: Path, case) -> None:
    """One edit at a time: each check fires on its own problem (not by accident of another)."""
    dbc, behaviour = apply_edits(tmp_path, [case])
    problems = check_spec(load_spec(dbc, behaviour, check=False))
    assert any(case[2] in p for p in problems), problems


def test_more_consistency_problems(tmp_path: Path) -> None:
    behaviour = resource_text("behaviour.toml")
    behaviour = section_sub(behaviour, "frames.WheelSpeeds", 'on_timeout = "stale"', 'on_timeout = "explode"')
    behaviour = section_sub(behaviour, "frames.JointCommand", "e2e_data_id = 0x0B40", "e2e_data_id = 0x0B20")
    behaviour = section_sub(behaviour, "frames.WheelStatus", "jitter_s = 0.010", "jitter_s = 0.200")
    p = tmp_path / "b.toml"
    p.write_text(behaviour, encoding="utf-8")
    problems = check_spec(load_spec(None, p, check=False))
    assert any("on_timeout names unknown reaction 'explode'" in x for x in problems)
    assert any("E2E data ID 0x0B20 already used by WheelCommand" in x for x in problems)
    assert any("WheelStatus (0x420): jitter 0.2 s is not smaller than the period 0.1 s" in x for x in problems)


@pytest.mark.parametrize("old, new, want", [
    ('SG_ dose_range : 32|8@1+ (1,0) [0|255] "" Host', 'SG_ dose_range : 32|8@1+ (1,0) [0|1] "" Host',
     "DoseRate (0x460): signal dose_range has values [2] outside its range [0.0, 1.0]"),
    ("SG_ speed_fl_rad_s : 12|13@1- (0.01,0) [-32|32]", "SG_ speed_fl_rad_s : 12|13@1- (0.01,0) [-32|32.005]",
     "WheelCommand (0x220): signal speed_fl_rad_s range end 32.005 is exactly half-way between raw steps "
     "3200 and 3201"),
])
def test_ranges_the_two_sides_would_read_differently(tmp_path: Path, old: str, new: str, want: str) -> None:
    """An enum value outside its range, or a range end on an exact half step (the host rounds it
    away from zero, cantools' C range check to even): refused, not left to disagree."""
    p = tmp_path / "x.dbc"
    p.write_text(dbc_sub(resource_text("ammr.dbc"), old, new), encoding="utf-8")
    problems = check_spec(load_spec(p, check=False))
    assert any(want in x for x in problems), problems


# -- bad input: one ConfigError naming file, key and value -----------------------------------

@pytest.mark.parametrize("section, old, new, key, value, why", [
    ("frames.WheelSpeeds", "period_s = 0.010", "period_s = 0.010\nperod_s = 0.01",
     "frames.WheelSpeeds.perod_s", 0.01, "unknown key (known: sender, period_s,"),
    ("buses.can0", "max_load = 0.60", "max_load = 0.60\nbaud = 500", "buses.can0.baud", 500, "unknown key"),
    ("frames.WheelSpeeds", "period_s = 0.010", 'period_s = "fast"', "frames.WheelSpeeds.period_s", "fast",
     "must be a number"),
    ("buses.can0", "bitrate = 1_000_000", "bitrate = 1.5", "buses.can0.bitrate", 1.5, "must be an integer"),
    ("buses.can0", 'nodes = ["host", "wheel", "arm", "sensor"]', 'nodes = "host"', "buses.can0.nodes", "host",
     "must be an array of strings"),
    ("frames.ArmSync", "e2e_data_id = 0x0B46", 'e2e_data_id = "0x0B46"', "frames.ArmSync.e2e_data_id", "0x0B46",
     "must be an integer 0..0xFFFF"),
    ("frames.WheelSpeeds", "timeout_s = 0.050", "timeout_s = -1.0", "frames.WheelSpeeds.timeout_s", -1.0,
     "must be >= 0.0"),
    ("e2e", 'crc = "CRC-8/SAE-J1850"', 'crc = "CRC-16"', "e2e.crc", "CRC-16", "must be one of CRC-8/SAE-J1850"),
    ("nodes.arm", "id = 2", "id = 9", "nodes.arm.id", 9, "must be <= 7"),
    ("estop", "latched = true", 'latched = "yes"', "estop.latched", "yes", "must be true or false"),
])
def test_config_errors_name_file_key_and_value(tmp_path: Path, section, old, new, key, value, why) -> None:
    path = write_behaviour(tmp_path, section, old, new)
    with pytest.raises(ConfigError) as ei:
        load_spec(None, path, check=False)
    err = ei.value
    assert err.field == key and err.value == value
    assert str(err).startswith(f"{path}: {key} = {value!r}: ") and why in str(err)


def test_unreadable_and_invalid_files(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=f"cannot read {re.escape(str(missing))}") as ei:
        load_spec(None, missing)
    assert ei.value.value == str(missing)
    bad = tmp_path / "bad.toml"
    bad.write_text("[frames\nx = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=f"{re.escape(str(bad))}: not valid TOML"):
        load_spec(None, bad)
    bad_dbc = tmp_path / "bad.dbc"
    bad_dbc.write_text("BO_ this is not a dbc\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=f"{re.escape(str(bad_dbc))}: not a valid DBC") as ei:
        load_spec(bad_dbc, None)
    assert ei.value.field == "dbc"
    with pytest.raises(ConfigError, match="cannot read"):
        load_spec(tmp_path / "nope.dbc")


def test_schema_version_is_checked(tmp_path: Path) -> None:
    p = tmp_path / "b.toml"
    p.write_text(resource_text("behaviour.toml").replace('schema = "ammr-behaviour/1"', 'schema = "ammr-behaviour/9"'),
                 encoding="utf-8")
    with pytest.raises(ConfigError, match="schema = 'ammr-behaviour/9'"):
        load_spec(None, p)


def test_spec_lookups_name_the_missing_thing(spec) -> None:
    with pytest.raises(ConfigError, match="no frame named 'Nope'") as ei:
        spec.frame("Nope")
    assert (ei.value.field, ei.value.value) == ("frame", "Nope")
    with pytest.raises(ConfigError, match="no message family"):
        spec.family("Nope")
    with pytest.raises(ConfigError, match="no node with id 7"):
        spec.node_by_id(7)
    with pytest.raises(ConfigError, match="no fault 'nope'"):
        spec.fault_bit("wheel", "nope")
    assert spec.fault_bit("wheel", "estop") == 1 << 2


def test_unknown_top_level_keys_are_rejected(tmp_path: Path) -> None:
    p = tmp_path / "b.toml"
    p.write_text(resource_text("behaviour.toml") + "\n[frobnicate]\nx = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="frobnicate"):
        load_spec(None, p)
