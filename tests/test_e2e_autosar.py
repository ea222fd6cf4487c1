"""The E2E protection is AUTOSAR E2E Profile 1 (E2E_P01_DATAID_BOTH), byte for byte.

The reference is the autosar-e2e package (``import e2e``, a C implementation of the AUTOSAR
E2E library by a python-can maintainer): ``e2e.p01.e2e_p01_protect`` / ``e2e_p01_check`` with
CRCOffset 0, CounterOffset 8, as an STM32 E2E library would be configured for our frames, and
``e2e.crc.calculate_crc8`` (AUTOSAR ``Crc_CalculateCRC8``). For every protected frame and every
data ID of the spec, over seeded random payloads and every counter value:

- what our codec encodes, the library accepts, and the library's protect writes the same CRC
  (and, from counter c, the next counter our sender writes);
- what the library protects, our codec decodes (sequence reset per frame: each is INITIAL);
- the CRC equals AUTOSAR's Crc_CalculateCRC8(.., 0xFF, FALSE) ^ 0xFF over data ID low, high,
  bytes 1..7 (the Profile 1 recipe);
- no constant-byte payload (all zeros, all ones, any b repeated) is accepted by our codec or
  by the library on any protected frame: the data IDs are chosen for it (behaviour.toml [e2e]).
"""

from __future__ import annotations

import random

import pytest
from e2e.crc import calculate_crc8
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

from ammr.errors import ProtocolError
from ammr.firmware_spec import default_spec
from ammr.protocol.codec import Codec
from ammr.protocol.crc import FastE2ECrc, e2e_crc

SPEC = default_spec()
PROTECTED = sorted((f for f in SPEC.frames.values() if f.has_e2e), key=lambda f: f.frame_id)


def _lib_check(data: bytes, data_id: int) -> bool:
    return e2e_p01_check(bytearray(data), data_id, data_id_mode=E2E_P01_DATAID_BOTH)


def test_the_spec_names_profile_1() -> None:
    assert (SPEC.e2e.init, SPEC.e2e.xor_out, SPEC.e2e.counter_modulus, SPEC.e2e.crc_byte) == (0x00, 0x00, 15, 0)
    assert len(PROTECTED) == 15 and len({f.e2e_data_id for f in PROTECTED}) == len(PROTECTED)


@pytest.mark.parametrize("frame", PROTECTED, ids=[f.name for f in PROTECTED])
def test_codec_frames_are_profile_1_frames(frame) -> None:
    """Every frame our codec sends passes the library's check; the library writes the same CRC."""
    rng = random.Random(f"p01:{frame.name}")
    tx, rx = Codec(SPEC), Codec(SPEC)
    fast = FastE2ECrc.shared()
    payload_signals = frame.payload_signals
    for i in range(600):
        # A random valid message: random raw bytes decoded after the library protected them.
        data = bytearray(rng.randrange(256) for _ in range(8))
        counter = i % SPEC.e2e.counter_modulus
        data[1] = (data[1] & 0xF0) | counter
        e2e_p01_protect(data, frame.e2e_data_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        assert data[1] & 0x0F == counter
        assert data[0] == e2e_crc(frame.e2e_data_id, data) == fast.crc(frame.e2e_data_id, data)
        d = frame.e2e_data_id
        assert data[0] == calculate_crc8(bytes([d & 0xFF, d >> 8]) + bytes(data[1:]), 0xFF, False) ^ 0xFF
        rx.reset_e2e([frame.name])
        try:
            msg = rx.decode(frame.frame_id, bytes(data), 0.0)
        except ProtocolError as exc:
            # Only the DBC's value checks may refuse a Profile 1-valid frame, never the E2E layer.
            assert exc.field in {s.name for s in payload_signals}, exc
            continue
        fid, ours = tx.encode(msg, counter=counter)
        assert fid == frame.frame_id and _lib_check(ours, frame.e2e_data_id), (frame.name, ours.hex())
        ref = bytearray(ours)
        e2e_p01_protect(ref, frame.e2e_data_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        assert bytes(ref) == ours
        # The sender's counter sequence is Profile 1's: the library's increment gives our next counter.
        e2e_p01_protect(ref, frame.e2e_data_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=True)
        assert ref[1] & 0x0F == (counter + 1) % 15


@pytest.mark.parametrize("frame", PROTECTED, ids=[f.name for f in PROTECTED])
def test_our_sender_counts_like_profile_1(frame) -> None:
    tx = Codec(SPEC)
    rx = Codec(SPEC)
    # A valid message of the frame (the first constant-payload body the DBC accepts), then the
    # codec's own counter: 0, 1, ..., 14, 0, ...
    msg = None
    for b in range(256):
        data = bytearray([0, 0, b, b, b, b, b, b])
        e2e_p01_protect(data, frame.e2e_data_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        rx.reset_e2e([frame.name])
        try:
            msg = rx.decode(frame.frame_id, bytes(data), 0.0)
            break
        except ProtocolError:
            continue
    assert msg is not None, frame.name
    seen = [tx.encode(msg)[1][1] & 0x0F for _ in range(31)]
    assert seen == [i % 15 for i in range(31)]


@pytest.mark.parametrize("frame", PROTECTED, ids=[f.name for f in PROTECTED])
def test_no_constant_payload_is_valid(frame) -> None:
    """All zeros (Codec().decode(0x000, bytes(8)) was a valid EStop), all ones, any b * 8."""
    rx = Codec(SPEC)
    for b in range(256):
        data = bytes([b]) * 8
        assert not _lib_check(data, frame.e2e_data_id), (frame.name, hex(b))
        rx.reset_e2e([frame.name])
        with pytest.raises(ProtocolError):
            rx.decode(frame.frame_id, data, 0.0)
    # And the CRC alone already rejects all zeros and all ones.
    assert e2e_crc(frame.e2e_data_id, bytes(8)) != 0x00
    assert e2e_crc(frame.e2e_data_id, bytes([0xFF]) * 8) != 0xFF


def test_counter_15_is_rejected_like_the_library_does() -> None:
    rx = Codec(SPEC)
    for frame in PROTECTED:
        data = bytearray(8)
        data[1] = 0x0F
        data[0] = e2e_crc(frame.e2e_data_id, data)
        assert not _lib_check(bytes(data), frame.e2e_data_id)
        with pytest.raises(ProtocolError) as ei:
            rx.decode(frame.frame_id, bytes(data), 0.0)
        assert ei.value.field == "counter"
