"""Values outside a signal's DBC range are reported on receive, never passed on.

``Codec.decode`` raises :class:`~ammr.errors.OutOfRangeError` (a ``DecodeError``: the peer's
fault) naming the frame, the signal, the physical value and the raw value, before the frame
touches the alive-counter sequence. The boards reject such a frame whole and count it
(``behaviour.toml``: "Receiving"); the bridge counts it with its decode errors. The sweep
covers every payload signal of every frame: every raw value of the signals of up to 13 bits,
windows around the range's and the bits' ends, zero and random raws of the wider ones. The
reference is cantools' own reading of the DBC (its raw decode and its signal ranges).
"""

from __future__ import annotations

import math

import pytest

from ammr.errors import DecodeError, OutOfRangeError, RemoteProtocolError
from ammr.firmware_spec import default_spec
from ammr.protocol import messages
from ammr.protocol.codec import Codec
from ammr.protocol.crc import e2e_crc
from ammr.protocol.frame import Frame
from support_sweep import encode_sweep, fixed_value, raw_range, raw_sweep, with_raw

SPEC = default_spec()
FRAMES = [f.name for f in sorted(SPEC.frames.values(), key=lambda f: f.frame_id)]


def base_payload(frame) -> bytes:
    first = frame.payload_signals[0]
    return encode_sweep(Codec(SPEC), messages, frame, {first.name: [fixed_value(first)]})[0]


def cantools_in_range(frame, name: str, data: bytes) -> bool:
    """cantools' verdict: the raw value (its decoder) within its signal's range (its numbers)."""
    sig = SPEC.db.get_message_by_frame_id(frame.frame_id).get_signal_by_name(name)
    raw = SPEC.db.decode_message(frame.frame_id, data, decode_choices=False, scaling=False)[name]
    lo, hi = sorted((sig.scaled_to_raw(sig.minimum), sig.scaled_to_raw(sig.maximum)))
    return lo <= raw <= hi


@pytest.mark.parametrize("frame_name", FRAMES)
def test_every_raw_value_is_accepted_exactly_when_in_range(frame_name: str) -> None:
    frame = SPEC.frames[frame_name]
    base = base_payload(frame)
    rx = Codec(SPEC)
    decode = rx.decoder(frame.frame_id)
    rejected = accepted = 0
    for s in frame.payload_signals:
        for raw in raw_sweep(s):
            data = with_raw(frame, base, s, raw)
            if frame.has_e2e:
                rx.reset_e2e([frame.name])
                before = rx.checkers[frame.name].accepted
            in_range = cantools_in_range(frame, s.name, data) if not s.choices else \
                (raw in s.choices and s.minimum <= raw <= s.maximum)
            try:
                msg = decode(data, 0.0)
            except OutOfRangeError as err:
                rejected += 1
                assert not in_range, (frame.name, s.name, raw)
                assert (err.frame_id, err.field, err.raw) == (frame.frame_id, s.name, raw)
                assert err.value == raw * s.scale + s.offset
                assert f"{s.name} = {err.value!r}" in str(err) and frame.name in str(err)
                if frame.has_e2e:   # rejected before the alive-counter check: not in the sequence
                    chk = rx.checkers[frame.name]
                    assert chk.accepted == before and chk.last_counter is None
                continue
            except DecodeError as err:   # an undefined enum value inside the range
                assert s.choices and raw not in s.choices and s.minimum <= raw <= s.maximum, (frame.name, s.name, raw)
                assert err.field == s.name
                continue
            accepted += 1
            assert in_range, f"{frame.name}.{s.name}: raw {raw} is outside the DBC range and was accepted"
            got = getattr(msg, s.name)
            assert got == (raw if s.choices or s.is_integer else raw * s.scale + s.offset)
    assert accepted > 0
    narrow = any(not s.choices and raw_range(s) != (s.raw_min, s.raw_max) for s in frame.payload_signals)
    assert (rejected > 0) == narrow, (frame.name, rejected)


def _with_crc(hexdata: str) -> bytes:
    """The issue's payload with the CRC of the spec's data ID (it was written for the old profile)."""
    data = bytearray.fromhex(hexdata)
    data[0] = e2e_crc(SPEC.frames["WheelCommand"].e2e_data_id, data)
    return bytes(data)


def test_the_issue_example() -> None:
    """WheelCommand raw -3405 (-34.05 rad/s) with a valid CRC: the DBC says +-32."""
    rx = Codec(SPEC)
    with pytest.raises(OutOfRangeError) as ei:
        rx.decode(0x220, _with_crc("37302b0100000000"), 0.0)
    err = ei.value
    assert isinstance(err, DecodeError) and isinstance(err, RemoteProtocolError)
    assert (err.frame_id, err.field, err.raw) == (0x220, "speed_fl_rad_s", -3405)
    assert err.value == pytest.approx(-34.05)
    assert str(err) == ("WheelCommand (0x220): speed_fl_rad_s = -34.05 rad/s (raw -3405) is outside its range "
                        "[-32, 32] rad/s")
    assert rx.checkers["WheelCommand"].accepted == 0


def test_signals_that_use_their_whole_bits_never_reject() -> None:
    """JointState positions, IMU rates, counters: every raw value is in range, no check is compiled."""
    rx = Codec(SPEC)
    src = rx.source("JointState_1")
    assert "_out_of_range" not in src.split("def enc_")[0]
    assert "_out_of_range('speed_fl_rad_s'" in rx.source("WheelSpeeds")   # -32768 is outside +-32.767


def test_the_bridge_counts_an_out_of_range_feedback_frame_and_keeps_going() -> None:
    from ammr.bridge.core import BridgeCore

    core = BridgeCore(SPEC)
    tx = Codec(SPEC)
    frame = SPEC.frames["WheelSpeeds"]
    _, good = tx.encode(messages.WheelSpeeds(1.0, 1.0, 1.0, 1.0))
    bad = with_raw(frame, good, frame.signal("speed_rr_rad_s"), -32768)   # -32.768: below -32.767
    core.on_frame(Frame(frame.frame_id, bad, 0.01))
    assert core.state().rx.decode_errors == 1
    core.on_frame(Frame(frame.frame_id, good, 0.02))
    assert core.state().rx.decode_errors == 1
