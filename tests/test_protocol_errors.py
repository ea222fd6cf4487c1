"""Bad input: every rejection is a specific exception from the one hierarchy and names its input.

Decoding (the peer's fault): unknown ID, wrong DLC, CRC mismatch, an undefined enum value ->
``RemoteProtocolError`` subclasses naming the frame ID, the field and the value. Encoding (our
fault): out of range, NaN, inf, a wrong type, an unknown family index -> ``EncodeError``
(a ``LocalProtocolError``) naming the signal, the value and the range. Nothing is clamped.
"""

from __future__ import annotations

import decimal
import fractions
import math

import pytest

from ammr.errors import (
    AmmrError,
    CrcError,
    DecodeError,
    DlcError,
    EncodeError,
    LocalProtocolError,
    ProtocolError,
    RemoteProtocolError,
    UnknownFrameError,
)
from ammr.protocol.codec import Codec
from ammr.protocol.crc import e2e_crc
from ammr.protocol.messages import (
    ArmMode,
    ArmSync,
    DriveMode,
    EStop,
    EstopSource,
    Heartbeat,
    JointCommand,
    JointState,
    ModeRequest,
    NodeState,
    RequestedMode,
    TargetNode,
    WheelCommand,
    WheelFault,
    WheelSpeeds,
    WheelStatus,
)


def speeds(**kw) -> WheelSpeeds:
    return WheelSpeeds(**({"speed_fl_rad_s": 0.0, "speed_fr_rad_s": 0.0, "speed_rr_rad_s": 0.0,
                           "speed_rl_rad_s": 0.0} | kw))


def status(**kw) -> WheelStatus:
    return WheelStatus(**({"drive_mode": DriveMode.VELOCITY, "faults": 0, "bus_voltage_v": 24.0, "temperature_c": 30,
                           "e2e_crc_errors": 0, "e2e_seq_errors": 0} | kw))


# -- decode --------------------------------------------------------------------------------------

@pytest.mark.parametrize("fid", [0x7FF, 0x001, 0x321 + 0x400, 2**29, -1])
def test_unknown_id(codec: Codec, fid: int) -> None:
    with pytest.raises(UnknownFrameError) as ei:
        codec.decode(fid, bytes(8))
    err = ei.value
    assert (err.frame_id, err.field, err.value) == (fid, "arbitration_id", fid)
    assert "unknown frame ID" in str(err) and "8 bytes" in str(err)
    assert isinstance(err, DecodeError) and isinstance(err, RemoteProtocolError) and isinstance(err, AmmrError)
    assert not codec.knows(fid)


def test_unknown_id_of_a_strange_type(codec: Codec) -> None:
    for fid in (None, "0x320", 800.5, [800]):
        with pytest.raises(UnknownFrameError):
            codec.decode(fid, bytes(8))  # type: ignore[arg-type]
    with pytest.raises(UnknownFrameError):
        codec.decoder(0x7FF)


@pytest.mark.parametrize("fid", [0x320, 0x340, 0x220, 0x600, 0x246])
@pytest.mark.parametrize("n", [0, 1, 7, 9, 64])
def test_wrong_dlc(codec: Codec, fid: int, n: int) -> None:
    with pytest.raises(DlcError) as ei:
        codec.decode(fid, bytes(n))
    err = ei.value
    assert (err.frame_id, err.field, err.value) == (fid, "dlc", n)
    assert f"0x{fid:03X}" in str(err) and f"DLC {n}, expected 8" in str(err)
    assert codec.spec.by_id[fid].name in str(err)


def test_data_that_is_not_bytes_is_our_bug_not_the_peers(codec: Codec) -> None:
    for data in ("\x00" * 8, [0] * 8, None, 12345678):
        with pytest.raises(LocalProtocolError) as ei:
            codec.decode(0x320, data)  # type: ignore[arg-type]
        assert ei.value.field == "data" and not isinstance(ei.value, RemoteProtocolError)
    # Every bytes-like object is fine.
    good = bytes.fromhex("E803000000000000")
    for data in (good, bytearray(good), memoryview(good)):
        assert codec.decode(0x320, data).speed_fl_rad_s == 1.0


def test_crc_mismatch_names_the_frame_and_the_bytes(spec) -> None:
    tx, rx = Codec(spec), Codec(spec)
    fid, data = tx.encode(ArmSync(set_id=1, joint_mask=3))
    bad = bytes([data[0] ^ 0xFF]) + data[1:]
    with pytest.raises(CrcError) as ei:
        rx.decode(fid, bad)
    err = ei.value
    assert (err.frame_id, err.field, err.value) == (0x246, "crc", bad[0])
    assert f"byte 0 = 0x{bad[0]:02X}, expected 0x{data[0]:02X}" in str(err) and "data ID 0x0BA3" in str(err)


def _with_crc(spec, name: str, data: bytes) -> bytes:
    f = spec.frames[name]
    return bytes([e2e_crc(f.e2e_data_id, data)]) + data[1:] if f.has_e2e else data


@pytest.mark.parametrize("name, data, field, raw", [
    ("WheelStatus", "09 00 00 00 00 00 00 00", "drive_mode", 9),
    ("ArmStatus", "FF 00 00 00 00 00 00 00", "arm_mode", 255),
    ("DoseRate", "00 00 00 00 03 00 00 00", "dose_range", 3),
    ("DoseRate", "00 00 00 00 00 04 00 00", "dose_status", 4),
    ("Heartbeat_Arm", "00 40 00 00 00 00 00 00", "node_state", 4),       # counter 0, node_state 4
    ("ModeRequest", "00 40 01 00 00 00 00 00", "target_node", 4),        # 4..14 are no node
    ("ModeRequest", "00 F0 02 00 00 00 00 00", "requested_mode", 2),
    ("EStop", "00 10 09 00 00 00 00 00", "estop_source", 9),
])
def test_undefined_enum_value(spec, name: str, data: str, field: str, raw: int) -> None:
    rx = Codec(spec)
    frame = spec.frames[name]
    payload = _with_crc(spec, name, bytes.fromhex(data))
    with pytest.raises(DecodeError) as ei:
        rx.decode(frame.frame_id, payload)
    err = ei.value
    assert type(err) is DecodeError
    assert (err.frame_id, err.field, err.value) == (frame.frame_id, field, raw)
    assert f"{field} = {raw} is not a defined value" in str(err) and f"0x{frame.frame_id:03X}" in str(err)
    if frame.has_e2e:  # a rejected frame does not enter the alive-counter sequence
        assert rx.checkers[name].accepted == 0 and rx.checkers[name].last_counter is None


# -- encode --------------------------------------------------------------------------------------

@pytest.mark.parametrize("value", [32.768, 32.7671, -32.7675, 40.0, 1e300, -1e300, math.inf, -math.inf, math.nan])
def test_out_of_range_and_non_finite_floats(codec: Codec, value: float) -> None:
    with pytest.raises(EncodeError) as ei:
        codec.encode(speeds(speed_rr_rad_s=value))
    err = ei.value
    assert err.field == "speed_rr_rad_s" and err.frame_id == 0x320
    assert err.value is value or (math.isnan(value) and math.isnan(err.value))
    assert f"speed_rr_rad_s = {value!r}" in str(err) and "[-32.767, 32.767] rad/s" in str(err)
    assert isinstance(err, LocalProtocolError) and isinstance(err, ValueError)
    assert not isinstance(err, RemoteProtocolError)


def test_range_edges_are_accepted_not_clamped(codec: Codec, spec) -> None:
    rx = Codec(spec)
    for v in (32.767, -32.767, 0.0, -0.0):
        assert rx.decode(*codec.encode(speeds(speed_fl_rad_s=v))).speed_fl_rad_s == pytest.approx(v, abs=1e-12)
    # A value between two wire steps is rounded to the nearest step, never moved into range.
    assert rx.decode(*codec.encode(speeds(speed_fl_rad_s=1.0004))).speed_fl_rad_s == pytest.approx(1.0)


@pytest.mark.parametrize("value", ["1.0", None, b"\x01", 1j, [1.0], decimal.Decimal("1.5"), object()])
def test_wrong_type_for_a_float_field(codec: Codec, value) -> None:
    with pytest.raises(EncodeError) as ei:
        codec.encode(speeds(speed_fr_rad_s=value))
    err = ei.value
    assert err.field == "speed_fr_rad_s" and err.frame_id == 0x320 and err.value is value
    assert "speed_fr_rad_s = " in str(err) and "[-32.767, 32.767]" in str(err)


def test_other_real_numbers_are_fine(codec: Codec) -> None:
    import numpy as np

    for v in (1, np.float64(1.0), np.float32(1.0), fractions.Fraction(1, 1), np.int16(1)):
        assert codec.encode(speeds(speed_fl_rad_s=v))[1][:2] == bytes.fromhex("E803"), repr(v)


@pytest.mark.parametrize("field, value, why", [
    ("faults", 65536, "an integer in [0, 65535]"),
    ("faults", -1, "an integer in [0, 65535]"),
    ("faults", 2.5, "is not an integer"),
    ("faults", math.nan, "is not an integer"),
    ("faults", "1", "is not an integer"),
    ("faults", None, "is not an integer"),
    ("temperature_c", 128, "an integer in [-128, 127] degC"),
    ("temperature_c", -129, "an integer in [-128, 127] degC"),
    ("e2e_crc_errors", 256, "an integer in [0, 255]"),
])
def test_bad_integer_fields(codec: Codec, field: str, value, why: str) -> None:
    with pytest.raises(EncodeError) as ei:
        codec.encode(status(**{field: value}))
    err = ei.value
    assert err.field == field and err.frame_id == 0x420
    assert f"{field} = {value!r}" in str(err) and why in str(err)


def test_integral_values_of_other_types_are_fine(codec: Codec) -> None:
    import numpy as np

    ref = codec.encode(status(faults=3))
    for v in (3.0, np.int64(3), np.float64(3.0), WheelFault.HOST_LOST | WheelFault.COMMAND_TIMEOUT):
        assert codec.encode(status(faults=v)) == ref, repr(v)


@pytest.mark.parametrize("field, value", [
    ("drive_mode", 7), ("drive_mode", ArmMode.POSITION), ("drive_mode", "velocity"), ("drive_mode", None),
    ("drive_mode", 1.5),
])
def test_bad_enum_fields(codec: Codec, field: str, value) -> None:
    with pytest.raises(EncodeError) as ei:
        codec.encode(status(**{field: value}))
    err = ei.value
    assert err.field == field and err.value is value
    assert "0 (disabled), 1 (velocity), 2 (stopping), 3 (estop)" in str(err)


def test_enum_fields_take_members_and_their_plain_values(codec: Codec) -> None:
    assert codec.encode(status(drive_mode=DriveMode.STOPPING)) == codec.encode(status(drive_mode=2))
    assert codec.encode(status(drive_mode=2.0)) == codec.encode(status(drive_mode=2))


def test_unknown_family_index(codec: Codec) -> None:
    for joint in (0, 7, -1, "1", None, 1.5, [1]):
        with pytest.raises(EncodeError) as ei:
            codec.encode(JointCommand(joint=joint, set_id=0, position_rad=0.0, velocity_ff_rad_s=0.0))
        err = ei.value
        assert err.field == "joint" and err.value == joint
        assert f"joint = {joint!r} has no frame (known: 1, 2, 3, 4, 5, 6)" in str(err)
    with pytest.raises(EncodeError, match="node = 4 has no frame"):
        codec.encode(Heartbeat(node=4, node_state=NodeState.BOOT, uptime_s=0.0, can_tx_errors=0, can_rx_errors=0))


def test_not_a_message(codec: Codec) -> None:
    for obj in (None, object(), (0x320, b""), {"speed_fl_rad_s": 0.0}):
        with pytest.raises(EncodeError, match="not a message of this spec") as ei:
            codec.encode(obj)
        assert ei.value.field == "message"


def test_a_failed_encode_does_not_consume_a_counter(codec: Codec) -> None:
    with pytest.raises(EncodeError):
        codec.encode(WheelCommand(0.0, 99.0, 0.0, 0.0))
    assert codec.encode(WheelCommand(0.0, 0.0, 0.0, 0.0))[1][1] & 0x0F == 0


def test_limits_in_the_spec_are_not_the_wire_range(codec: Codec) -> None:
    # The wire range of WheelCommand is +-32 rad/s; the board's limit (30 rad/s) is applied by
    # the board, which flags speed_clamped. The codec transports 31 unchanged.
    fid, data = codec.encode(WheelCommand(31.0, 0.0, 0.0, 0.0))
    assert Codec(codec.spec).decode(fid, data).speed_fl_rad_s == 31.0
    with pytest.raises(EncodeError, match=r"speed_fl_rad_s = 32.01 is outside its range \[-32, 32\] rad/s"):
        codec.encode(WheelCommand(32.01, 0.0, 0.0, 0.0))


def test_every_frame_reports_every_field_by_name(codec: Codec, spec) -> None:
    """For each payload signal of each frame, a NaN (or a str) in that field alone is named."""
    from ammr.protocol import messages

    for frame in spec.frames.values():
        cls = getattr(messages, frame.family)
        good = {}
        if frame.index_field:
            good[frame.index_field] = frame.index
        for s in frame.payload_signals:
            enum_cls = getattr(messages, "".join(p.capitalize() for p in s.name.split("_")), None)
            good[s.name] = enum_cls(min(s.choices)) if s.choices else (int(max(s.minimum, 0)) if s.is_integer
                                                                      else max(s.minimum, 0.0))
        codec.encode(cls(**good))
        for s in frame.payload_signals:
            for bad in (math.nan, "x"):
                with pytest.raises(EncodeError) as ei:
                    codec.encode(cls(**(good | {s.name: bad})))
                assert ei.value.field == s.name and ei.value.frame_id == frame.frame_id, (frame.name, s.name)
                assert frame.name in str(ei.value) and s.name in str(ei.value)


def test_the_hierarchy() -> None:
    assert issubclass(EncodeError, LocalProtocolError) and issubclass(LocalProtocolError, ProtocolError)
    for cls in (DecodeError, UnknownFrameError, DlcError, CrcError):
        assert issubclass(cls, RemoteProtocolError) and not issubclass(cls, LocalProtocolError)
    assert issubclass(ProtocolError, AmmrError)


def test_messages_used_here_are_the_generated_ones() -> None:
    # A guard for this module's fixtures: if the DBC changes, these names must still exist.
    for cls in (ArmMode, EStop, EstopSource, JointState, ModeRequest, RequestedMode, TargetNode):
        assert cls.__module__ == "ammr.protocol.messages"


def test_no_codec_from_a_spec_whose_ranges_the_bits_cannot_hold(tmp_path) -> None:
    """With such a range an in-range value would wrap on the wire; the codec refuses to exist."""
    from ammr.errors import SpecError
    from ammr.firmware_spec import load_spec
    from test_spec import BROKEN, apply_edits

    dbc, behaviour = apply_edits(tmp_path, [case for case in BROKEN if "range" in case[2]])
    spec = load_spec(dbc, behaviour, check=False)
    with pytest.raises(SpecError, match=r"WheelSpeeds \(0x320\): signal speed_fl_rad_s range \[-40, 40\] needs raw "
                                        r"values -40000..40000, its 16 bits hold -32768..32767"):
        Codec(spec)


def test_a_subclass_can_override_decode_and_encode(spec) -> None:
    calls = []

    class Logged(Codec):
        def decode(self, arbitration_id, data, t_s=None):
            calls.append(arbitration_id)
            return super().decode(arbitration_id, data, t_s)

    c = Logged(spec)
    fid, data = c.encode(WheelSpeeds(0.0, 0.0, 0.0, 0.0))
    c.decode(fid, data)
    assert calls == [fid]
    with pytest.raises(UnknownFrameError):
        c.decode(0x7FF, b"")
