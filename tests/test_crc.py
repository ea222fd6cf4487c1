"""CRC-8/SAE-J1850 and the E2E CRC of 8-byte frames, against published and hand-computed values.

The reference values are not produced by ``ammr.protocol.crc``: the check value and the AUTOSAR
table come from the CRC catalogue and AUTOSAR's "Specification of CRC Routines" (CRC8, SAE
J1850: polynomial 0x1D, init 0xFF, xorout 0xFF); ``_bitwise`` below is the textbook MSB-first
long division, written independently of the table-driven code under test.
"""

from __future__ import annotations

import random

import pytest

from ammr.protocol.crc import E2E_INIT, E2E_XOR_OUT, INIT, POLY, TABLE, XOR_OUT, FastE2ECrc, crc8_j1850, e2e_crc

# AUTOSAR SWS CRC Routines, CRC8 (SAE-J1850) check table.
AUTOSAR_VECTORS = [
    ("00 00 00 00", 0x59),
    ("F2 01 83", 0x37),
    ("0F AA 00 55", 0x79),
    ("00 FF 55 11", 0xB8),
    ("33 22 55 AA BB CC DD EE FF", 0xCB),
    ("92 6B 55", 0x8C),
    ("FF FF FF FF", 0x74),
]


def _bitwise(data: bytes, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """Bit-by-bit polynomial division, MSB first (no tables)."""
    crc = init
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ xor_out


def test_parameters_are_the_j1850_ones() -> None:
    assert (POLY, INIT, XOR_OUT) == (0x1D, 0xFF, 0xFF)
    assert (E2E_INIT, E2E_XOR_OUT) == (0x00, 0x00)  # E2E Profile 1: Crc_CalculateCRC8(.., 0xFF, FALSE) ^ 0xFF


def test_check_value() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(list(b"123456789")) == 0x4B  # any iterable of byte values
    assert _bitwise(b"123456789") == 0x4B


@pytest.mark.parametrize("hexdata, want", AUTOSAR_VECTORS)
def test_autosar_vectors(hexdata: str, want: int) -> None:
    data = bytes.fromhex(hexdata)
    assert crc8_j1850(data) == want
    assert _bitwise(data) == want


def test_table_entries_by_hand() -> None:
    # TABLE[b] is the register after shifting b through eight steps from 0, without init/xorout.
    assert TABLE[0] == 0x00
    assert TABLE[1] == 0x1D                       # 0x01 shifted 8 times: x^8 mod P = 0x1D
    assert TABLE[2] == 0x3A                       # 2 * 0x1D
    assert TABLE[0x80] == 0x26                    # steps: 0x1D 0x3A 0x74 0xE8 0xCD 0x87 0x13 0x26
    assert len(TABLE) == 256 and len(set(TABLE)) == 256   # a CRC table is a permutation


def test_empty_and_custom_init() -> None:
    assert crc8_j1850(b"") == 0xFF ^ 0xFF
    assert crc8_j1850(b"\x00", init=0, xor_out=0) == 0


def test_e2e_crc_covers_data_id_low_high_then_bytes_1_to_7() -> None:
    # E2E Profile 1 (DATAID_BOTH): the register from 0x00, no final XOR. Values from the
    # autosar-e2e package's e2e_p01_protect (tests/test_e2e_autosar.py sweeps it).
    # Data ID 0x0B42, payload bytes 1..7 = 75 60 E3 16 00 06 FF; byte 0 is ignored.
    payload = bytes.fromhex("00" "7560E3160006FF")
    assert e2e_crc(0x0B42, payload) == 0x2B
    assert e2e_crc(0x0B42, bytes([0xAA]) + payload[1:]) == 0x2B
    assert e2e_crc(0x0B42, payload) == _bitwise(bytes([0x42, 0x0B]) + payload[1:], init=0x00, xor_out=0x00)
    # Data ID 0x0A00: counter 0, engage 1 -> byte 1 = 0x10; estop_source 3.
    assert e2e_crc(0x0A00, bytes.fromhex("0010030000000000")) == 0x0F
    # Data ID 0x0C01.
    assert e2e_crc(0x0C01, bytes.fromhex("00293930000003FA")) == 0x00
    # The data ID matters, and its byte order too.
    assert e2e_crc(0x420B, payload) != 0x2B


def test_fast_tables_equal_the_reference() -> None:
    fast = FastE2ECrc.shared()
    assert FastE2ECrc.shared() is fast
    rng = random.Random(7)
    for _ in range(2000):
        data_id = rng.randrange(0x10000)
        payload = bytes(rng.randrange(256) for _ in range(8))
        assert fast.crc(data_id, payload) == e2e_crc(data_id, payload) == _bitwise(
            bytes([data_id & 0xFF, data_id >> 8]) + payload[1:], init=E2E_INIT, xor_out=E2E_XOR_OUT)


def test_fast_tables_are_linear_per_position() -> None:
    fast = FastE2ECrc.shared()
    rng = random.Random(8)
    for p in range(1, 8):
        table = fast.byte(p)
        assert len(table) == 256 and table[0] == 0
        for _ in range(50):
            b = rng.randrange(256)
            payload = bytearray(8)
            payload[p] = b
            assert e2e_crc(0x1234, bytes(payload)) == fast.K(0x1234) ^ table[b]
            assert table[b - 256] == table[b]    # a signed raw value indexes the same entry
    for p in range(1, 7):
        table = fast.pair(p)
        assert len(table) == 65536 and table[0] == 0
        for _ in range(50):
            w = rng.randrange(65536)
            payload = bytearray(8)
            payload[p], payload[p + 1] = w & 0xFF, w >> 8
            assert e2e_crc(0x1234, bytes(payload)) == fast.K(0x1234) ^ table[w]
            assert table[w - 65536] == table[w]
    with pytest.raises(ValueError):
        fast.pair(7)
