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
    ("toml", ("frames.ArmSync", "e2e_data_id = 0x0BA3", ""),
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
    behaviour = section_sub(behaviour, "frames.JointCommand", "e2e_data_id = [0x0B71,", "e2e_data_id = [0x0B70,")
    behaviour = section_sub(behaviour, "frames.WheelStatus", "jitter_s = 0.010", "jitter_s = 0.200")
    p = tmp_path / "b.toml"
    p.write_text(behaviour, encoding="utf-8")
    problems = check_spec(load_spec(None, p, check=False))
    assert any("on_timeout names unknown reaction 'explode'" in x for x in problems)
    assert any("E2E data ID 0x0B70 already used by WheelCommand" in x for x in problems)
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
    ("frames.ArmSync", "e2e_data_id = 0x0BA3", 'e2e_data_id = "0x0BA3"', "frames.ArmSync.e2e_data_id", "0x0BA3",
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


# -- every bad file: one SpecError naming the file, the place and what is wrong --------------

def test_a_cp1252_dbc_is_read_as_cantools_reads_it(tmp_path: Path) -> None:
    """CANdb++ saves DBCs in cp1252: "°C" is the byte 0xB0. cantools reads that; so does the spec."""
    import cantools

    p = tmp_path / "cp1252.dbc"
    text = dbc_sub(resource_text("ammr.dbc"), 'SG_ temperature_c : 40|8@1- (1,0) [-128|127] "degC" Host',
                   'SG_ temperature_c : 40|8@1- (1,0) [-128|127] "°C" Host')
    p.write_bytes(text.encode("cp1252"))
    assert b"\xb0C" in p.read_bytes()
    spec = load_spec(p)
    assert spec.frames["WheelStatus"].signal("temperature_c").unit == "°C"
    ref = cantools.database.load_file(p, strict=False)
    assert ref.get_message_by_name("WheelStatus").get_signal_by_name("temperature_c").unit == "°C"


def test_a_utf8_dbc_reads_like_cantools_too(tmp_path: Path) -> None:
    """Not guessed: the bytes are decoded as cantools decodes a .dbc (so "°C" in UTF-8 reads as
    cantools reads it, and the generated C and Python agree with cantools' tools)."""
    import cantools

    p = tmp_path / "utf8.dbc"
    p.write_text(resource_text("ammr.dbc").replace('[-128|127] "degC" Host', '[-128|127] "°C" Host'),
                 encoding="utf-8")
    spec = load_spec(p)
    ref = cantools.database.load_file(p, strict=False)
    for name in ("WheelStatus", "ArmStatus"):
        assert spec.frames[name].signal("temperature_c").unit == \
            ref.get_message_by_name(name).get_signal_by_name("temperature_c").unit


@pytest.mark.parametrize("kind", ["behaviour", "robot"])
def test_a_toml_file_that_is_not_utf8_is_one_spec_error(tmp_path: Path, kind: str) -> None:
    name = "behaviour.toml" if kind == "behaviour" else "robot.toml"
    text = resource_text(name)
    i = text.index("\n", text.index("\n") + 1)    # the end of line 2
    p = tmp_path / name
    p.write_bytes(text[:i].encode() + " # 25 °C".encode("cp1252") + text[i:].encode())
    args = (None, p, None) if kind == "behaviour" else (None, None, p)
    with pytest.raises(SpecError) as ei:
        load_spec(*args)
    col = len(text[:i].splitlines()[-1]) + len(" # 25 ") + 1
    assert str(ei.value) == f"{p}: not UTF-8 (TOML files are UTF-8): byte 0xB0 at line 2, column {col}"


@pytest.mark.parametrize("old, new, frame, signal", [
    ("SG_ dose_rate_usv_h : 0|32@1+", "SG_ dose_rate_uSv_h : 0|32@1+", "DoseRate (0x460)", "dose_rate_usv_h"),
    ('BO_ 578 JointCommand_3: 8 Host\n SG_ crc : 0|8@1+ (1,0) [0|255] "" ArmBoard\n SG_ counter : 8|4@1+ (1,0) '
     '[0|14] "" ArmBoard\n SG_ set_id : 12|4@1+ (1,0) [0|15] "" ArmBoard\n SG_ position_rad',
     'BO_ 578 JointCommand_3: 8 Host\n SG_ crc : 0|8@1+ (1,0) [0|255] "" ArmBoard\n SG_ counter : 8|4@1+ (1,0) '
     '[0|14] "" ArmBoard\n SG_ set_id : 12|4@1+ (1,0) [0|15] "" ArmBoard\n SG_ position',
     "JointCommand_3 (0x242)", "position_rad"),
    ("SG_ count_rl : 48|16@1+", "SG_ count_rear_left : 48|16@1+", "WheelEncoders (0x321)", "count_rl"),
])
def test_a_renamed_signal_the_code_needs_is_a_problem_not_a_key_error(tmp_path: Path, old, new, frame, signal) -> None:
    p = tmp_path / "renamed.dbc"
    text = resource_text("ammr.dbc")
    assert text.count(old) == 1
    p.write_text(text.replace(old, new).replace(f"CM_ SG_ 1120 dose_rate_usv_h", "CM_ SG_ 1120 dose_rate_uSv_h"),
                 encoding="utf-8")
    problems = check_spec(load_spec(p, check=False))
    want = f"{p}: {frame} has no signal {signal}, which the code reads or writes"
    assert any(x.startswith(want) for x in problems), problems
    with pytest.raises(SpecError, match=re.escape(want)):
        load_spec(p)


def test_a_missing_frame_family_the_code_needs_is_a_problem(tmp_path: Path) -> None:
    p = tmp_path / "no_dose.dbc"
    p.write_text(resource_text("ammr.dbc").replace("BO_ 1120 DoseRate: 8 SensorBoard", "BO_ 1120 DoseRat: 8 SensorBoard"),
                 encoding="utf-8")
    problems = check_spec(load_spec(p, check=False))
    assert any(f"{p}: no DoseRate frame, which the code reads or writes" in x for x in problems), problems


@pytest.mark.parametrize("kind, old, new, want", [
    ("dbc", 'BA_DEF_ BO_ "AmmrIndex" INT 0 255;', 'BA_DEF_ BO_ "AmmrIndex" STRING ;',
     "JointCommand_1 (0x240): AmmrIndex = '1' must be an integer"),
    ("dbc", "SG_ speed_fl_rad_s : 12|13@1- (0.01,0) [-32|32]", "SG_ speed_fl_rad_s : 12|13@1- (0.01,0) [-1e400|32]",
     "WheelCommand (0x220): signal speed_fl_rad_s needs a finite scale, offset and range"),
    ("dbc", "BO_ 800 WheelSpeeds: 8 WheelBoard", "BO_ 800 WheelSpeeds: 64 WheelBoard",
     "WheelSpeeds (0x320): DLC 64; the contract uses 8-byte payloads"),
    ("dbc", "BO_ 800 WheelSpeeds: 8 WheelBoard", "BO_ 800 WheelSpeeds: 2147483648 WheelBoard",
     "line 89: a DLC of 2147483648 (CAN FD frames have 64 bytes)"),
    ("dbc", "SG_ speed_fl_rad_s : 0|16@1-", "SG_ speed_fl_rad_s : 0|1000000000@1-",
     "line 90: a length of 1000000000 (CAN FD frames have 64 bytes)"),
    ("behaviour", 'status_frame = "WheelStatus"', 'status_frame = ["WheelStatus"]',
     "nodes.wheel.status_frame = ['WheelStatus']: must be a frame name"),
    ("behaviour", "max_load = 0.60", "max_load = 1" + "0" * 400, "buses.can0.max_load = 1000"),
    ("robot", "xyz_m = [0.15, 0.0, 0.40]", "xyz_m = [1" + "0" * 400 + ", 0.0, 0.40]", "arm.mount.xyz_m = [1000"),
])
def test_malformed_values_are_spec_errors(tmp_path: Path, kind, old, new, want) -> None:
    """Values of the right syntax but the wrong kind, found by tests/test_spec_fuzz.py: each was a
    bare TypeError or OverflowError, or exhausted the memory (cantools allocates for a DLC or a
    bit position of 2**31 before it checks anything; a DLC of 10**9 bits made the masks huge)."""
    name = {"dbc": "ammr.dbc", "behaviour": "behaviour.toml", "robot": "robot.toml"}[kind]
    text = resource_text(name)
    assert text.count(old) >= 1, old
    p = tmp_path / name
    p.write_text(text.replace(old, new, 1), encoding="utf-8")
    args = {"dbc": None, "behaviour": None, "robot": None, kind: p}
    with pytest.raises(SpecError) as ei:
        load_spec(args["dbc"], args["behaviour"], args["robot"])
    assert want in str(ei.value) and str(p) in str(ei.value), str(ei.value)


def test_every_loader_failure_is_a_spec_error(tmp_path: Path) -> None:
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[frames\n", encoding="utf-8")
    bad_dbc = tmp_path / "bad.dbc"
    bad_dbc.write_text("BO_ this is not a dbc\n", encoding="utf-8")
    typo = write_behaviour(tmp_path, "buses.can0", "bitrate = 1_000_000", "bitrate = 1.5")
    for args, field in [((tmp_path / "nope.dbc",), "dbc"), ((None, tmp_path / "nope.toml"), "path"),
                        ((bad_dbc,), "dbc"), ((None, bad_toml), "path"), ((None, None, bad_toml), "path"),
                        ((None, typo), "buses.can0.bitrate"), ((None, tmp_path), "path")]:
        with pytest.raises(SpecError) as ei:
            load_spec(*args)
        assert ei.value.field == field, (args, ei.value)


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
