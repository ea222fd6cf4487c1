"""Golden byte vectors written by hand from the DBC layout, and a cross-check against cantools.

Each vector below was worked out on paper from ``firmware_spec/ammr.dbc`` (little-endian,
``start`` = LSB position, two's complement for signed signals) and the E2E CRC definition in
``behaviour.toml [e2e]`` (AUTOSAR E2E Profile 1, data ID mode BOTH: the CRC-8/SAE-J1850
polynomial from 0x00 without final XOR over data ID low byte, high byte, then payload bytes
1..7; byte 0 carries it). The CRCs were computed with the autosar-e2e package's
``e2e_p01_protect`` (and agree with the bit-by-bit long division of ``tests/test_crc.py``); none
of them comes from the codec. So the codec is not only tested against itself.
"""

from __future__ import annotations

import math
import random

import pytest

from ammr.protocol.codec import Codec
from ammr.protocol.messages import (
    ArmSync,
    DoseRange,
    DoseRate,
    DoseStatus,
    DriveMode,
    EStop,
    EstopSource,
    Heartbeat,
    JointCommand,
    JointState,
    NodeState,
    WheelCommand,
    WheelEncoders,
    WheelSpeeds,
    WheelStatus,
)

# (message, counter or None, arbitration ID, payload hex, how it was derived)
GOLDEN = [
    (WheelSpeeds(speed_fl_rad_s=1.0, speed_fr_rad_s=-1.0, speed_rr_rad_s=32.767, speed_rl_rad_s=-0.001), None,
     0x320, "E8 03 18 FC FF 7F FF FF",
     "16-bit signed, 0.001 rad/s: 1000=0x03E8, -1000=0xFC18, 32767=0x7FFF, -1=0xFFFF"),
    (WheelEncoders(count_fl=0x1234, count_fr=0, count_rr=65535, count_rl=0xABCD), None,
     0x321, "34 12 00 00 FF FF CD AB", "16-bit unsigned counts, little-endian"),
    (JointState(joint=4, position_rad=-1.0, velocity_rad_s=0.5, current_a=-0.1, joint_status=0x09), None,
     0x343, "C0 BD F0 FF F4 01 FF 09",
     "JointState_4: -1000000=0xFFF0BDC0 (32-bit), 500=0x01F4, current -1 (0.1 A) = 0xFF, status 9"),
    (WheelStatus(drive_mode=DriveMode.VELOCITY, faults=0x0102, bus_voltage_v=24.0, temperature_c=-5,
                 e2e_crc_errors=7, e2e_seq_errors=255), None,
     0x420, "01 02 01 60 09 FB 07 FF", "mode 1; faults 0x0102; 2400=0x0960 (0.01 V); -5=0xFB; 7; 255"),
    (DoseRate(dose_rate_usv_h=1.5, dose_range=DoseRange.HIGH, dose_status=DoseStatus.WARMING_UP,
              integration_time_s=0.5), None,
     0x460, "DC 05 00 00 02 02 F4 01", "1500=0x05DC (0.001 uSv/h), range 2, status 2, 500=0x01F4 ms"),
    (JointCommand(joint=3, set_id=7, position_rad=1.5, velocity_ff_rad_s=-0.25), 5,
     0x242, "6C 75 60 E3 16 00 06 FF",
     "byte1 = counter 5 | set_id 7 << 4 = 0x75; 1500000=0x0016E360; -250=0xFF06; "
     "CRC over 73 0B 75 60 E3 16 00 06 FF (data ID 0x0B73, joint 3) = 0x6C"),
    (Heartbeat(node=1, node_state=NodeState.OPERATIONAL, uptime_s=12.345, can_tx_errors=3, can_rx_errors=250), 9,
     0x620, "86 29 39 30 00 00 03 FA",
     "Heartbeat_Wheel: byte1 = 9 | 2 << 4 = 0x29; 12345=0x3039; 3; 250=0xFA; CRC over 0D 0C 29 39 30 00 00 03 FA = 0x86"),
    (EStop(engage=1, estop_source=EstopSource.BUTTON), 0,
     0x000, "33 10 03 00 00 00 00 00",
     "byte1 = counter 0 | engage 1 << 4 = 0x10; source 3; CRC over 20 0A 10 03 00 00 00 00 00 = 0x33"),
    (ArmSync(set_id=7, joint_mask=0x3F), 14,
     0x246, "B0 7E 3F 00 00 00 00 00",
     "byte1 = 14 (the largest Profile 1 counter) | 7 << 4 = 0x7E; mask 0x3F; CRC over A3 0B 7E 3F 00 00 00 00 00 = 0xB0"),
    (WheelCommand(speed_fl_rad_s=1.0, speed_fr_rad_s=-1.0, speed_rr_rad_s=0.0, speed_rl_rad_s=32.0), 1,
     0x220, "CC 41 06 38 3F 00 00 64",
     "13-bit signed 0.01 rad/s at bits 12/25/38/51: 100, -100 = 0x1F9C, 0, 3200 = 0xC80; counter 1 at bits 8..11: "
     "byte1 = 1 | (100 & 0xF) << 4 = 0x41, byte2 = 100 >> 4 = 6, byte3 = (0x1F9C & 0x7F) << 1 = 0x38, "
     "byte4 = 0x1F9C >> 7 = 0x3F, byte7 = 0xC80 >> 5 = 0x64; CRC over 70 0B 41 06 38 3F 00 00 64 = 0xCC"),
]


@pytest.mark.parametrize("msg, counter, fid, payload, how", GOLDEN, ids=[g[0].__class__.__name__ for g in GOLDEN])
def test_encode_gives_the_hand_computed_bytes(codec: Codec, msg, counter, fid, payload, how) -> None:
    kw = {"counter": counter} if counter is not None else {}
    assert codec.encode(msg, **kw) == (fid, bytes.fromhex(payload)), how


@pytest.mark.parametrize("msg, counter, fid, payload, how", GOLDEN, ids=[g[0].__class__.__name__ for g in GOLDEN])
def test_decode_of_the_hand_computed_bytes(codec: Codec, msg, counter, fid, payload, how) -> None:
    out = codec.decode(fid, bytes.fromhex(payload), 0.0)
    assert out == msg, how
    assert type(out) is type(msg)
    for name in msg.__dataclass_fields__:       # equal *and* of the same types (enums stay enums)
        assert type(getattr(out, name)) is type(getattr(msg, name)), name


@pytest.mark.parametrize("msg, counter, fid, payload, how", GOLDEN, ids=[g[0].__class__.__name__ for g in GOLDEN])
def test_cantools_agrees_with_the_hand_vectors(spec, msg, counter, fid, payload, how) -> None:
    decoded = spec.db.decode_message(fid, bytes.fromhex(payload), decode_choices=False)
    if counter is not None:
        assert decoded["counter"] == counter
    for name in spec.by_id[fid].payload_signals:
        assert decoded[name.name] == pytest.approx(float(getattr(msg, name.name)), abs=1e-9), name.name


def test_codec_equals_cantools_on_random_frames(spec) -> None:
    """Random payloads of every frame: decode and the re-encode agree with cantools.

    Payloads are random bytes (E2E frames get a valid CRC and a counter the receiver accepts);
    frames whose raw value of an enum signal is undefined are skipped here (the error tests
    cover them), as are raw values outside a signal's [min, max].
    """
    from ammr.protocol.crc import e2e_crc

    rng = random.Random(2024)
    db = spec.db
    rx = Codec(spec)
    checked = 0
    for frame in sorted(spec.frames.values(), key=lambda f: f.frame_id):
        for _ in range(300):
            data = bytearray(rng.randrange(256) for _ in range(frame.dlc))
            if frame.has_e2e:
                rx.reset_e2e([frame.name])
                data[1] = (data[1] & 0xF0) | (data[1] & 0x0F) % spec.e2e.counter_modulus  # Profile 1: 0..14
                data[0] = e2e_crc(frame.e2e_data_id, data)
            ref = db.decode_message(frame.frame_id, bytes(data), decode_choices=False)
            if any(s.choices and ref[s.name] not in s.choices for s in frame.payload_signals):
                continue
            if any(not s.minimum <= ref[s.name] <= s.maximum for s in frame.payload_signals):
                continue
            msg = rx.decode(frame.frame_id, bytes(data))
            for s in frame.payload_signals:
                got = getattr(msg, s.name)
                assert got == ref[s.name], (frame.name, s.name)     # exactly: both are raw * scale + offset
                assert isinstance(got, int) if (s.is_integer or s.choices) else isinstance(got, float)
            if frame.index_field:
                assert getattr(msg, frame.index_field) == frame.index
            # Re-encoding gives the same bytes, up to bits no signal covers (the codec writes 0 there).
            counter = ref["counter"] if frame.has_e2e else None
            _, again = rx.encode(msg, counter=counter)
            ref_again = db.encode_message(frame.frame_id, ref, strict=True)
            if frame.has_e2e:
                ref_again = bytes([e2e_crc(frame.e2e_data_id, ref_again)]) + ref_again[1:]
            assert again == ref_again, frame.name
            checked += 1
    assert checked > 20 * len(spec.frames)


def test_choice_signals_decode_like_cantools_names(spec, codec: Codec) -> None:
    _, data = codec.encode(Heartbeat(node=2, node_state=NodeState.FAULT, uptime_s=1.0, can_tx_errors=0,
                                     can_rx_errors=0), counter=3)
    named = spec.db.decode_message(0x640, data)
    assert str(named["node_state"]) == "fault"
    msg = Codec(spec).decode(0x640, data)
    assert msg.node_state is NodeState.FAULT and msg.node_state.name.lower() == str(named["node_state"])


def test_extreme_values_round_trip_exactly(codec: Codec, spec) -> None:
    rx = Codec(spec)
    for m in (JointState(joint=6, position_rad=-2147.483648, velocity_rad_s=-32.768, current_a=-12.8, joint_status=255),
              JointState(joint=1, position_rad=2147.483647, velocity_rad_s=32.767, current_a=12.7, joint_status=0),
              DoseRate(dose_rate_usv_h=4294967.295, dose_range=DoseRange.LOW, dose_status=DoseStatus.OK,
                       integration_time_s=65.535)):
        fid, data = codec.encode(m)
        out = rx.decode(fid, data)
        for name in m.__dataclass_fields__:
            assert math.isclose(getattr(out, name), getattr(m, name), rel_tol=0, abs_tol=1e-9), name
