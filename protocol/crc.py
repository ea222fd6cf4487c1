"""CRC-8/SAE-J1850 (polynomial 0x1D, init 0xFF, xorout 0xFF, not reflected), as AUTOSAR E2E
profiles 1/2 use it, and the fast form the codecs use for 8-byte E2E frames.

Check value: ``crc8_j1850(b"123456789") == 0x4B``.

Why a second form: CRC is linear over GF(2), so for a fixed frame layout (16-bit data ID, then
payload bytes 1..7) the CRC is ``K[data_id] ^ T12[b1|b2<<8] ^ T34[b3|b4<<8] ^ T56[b5|b6<<8] ^ T7[b7]``
with tables built once. Four lookups instead of nine table steps; the codec's throughput
targets need it. Both forms are tested against each other.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["POLY", "INIT", "XOR_OUT", "TABLE", "crc8_j1850", "e2e_crc", "FastE2ECrc"]

POLY = 0x1D
INIT = 0xFF
XOR_OUT = 0xFF


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


TABLE = _make_table()


def _run(crc: int, data: Iterable[int]) -> int:
    for b in data:
        crc = TABLE[crc ^ b]
    return crc


def crc8_j1850(data: bytes | bytearray | Iterable[int], init: int = INIT, xor_out: int = XOR_OUT) -> int:
    """Plain CRC-8/SAE-J1850 of ``data`` (the reference form)."""
    return _run(init, data) ^ xor_out


def e2e_crc(data_id: int, payload: bytes | bytearray) -> int:
    """The E2E CRC of an 8-byte frame: over the data ID (low, high byte) then bytes 1..7."""
    return _run(_run(INIT, (data_id & 0xFF, data_id >> 8)), payload[1:8]) ^ XOR_OUT


class FastE2ECrc:
    """Table-driven E2E CRC for 8-byte frames; see the module docstring for why it is linear.

    ``K(data_id)`` is the constant part; ``T12``, ``T34``, ``T56`` (65536 entries) and ``T7`` (256)
    are the contributions of the payload's 16-bit words and last byte.
    """

    _shared: "FastE2ECrc | None" = None

    def __init__(self) -> None:
        # Contribution of byte value b at payload position p (1..7), register and other bytes 0.
        per_byte = []
        for p in range(1, 8):
            row = []
            for b in range(256):
                payload = [0] * 8
                payload[p] = b
                row.append(_run(0, payload[1:8]))
            per_byte.append(row)
        t1, t2, t3, t4, t5, t6, t7 = per_byte
        self.T12 = [t1[w & 0xFF] ^ t2[w >> 8] for w in range(65536)]
        self.T34 = [t3[w & 0xFF] ^ t4[w >> 8] for w in range(65536)]
        self.T56 = [t5[w & 0xFF] ^ t6[w >> 8] for w in range(65536)]
        self.T7 = list(t7)

    @classmethod
    def shared(cls) -> "FastE2ECrc":
        """One instance per process: the tables are immutable and take ~30 ms to build."""
        if cls._shared is None:
            cls._shared = cls()
        return cls._shared

    @staticmethod
    def K(data_id: int) -> int:
        """Register after the data ID and seven zero bytes, with the final XOR folded in."""
        return _run(_run(INIT, (data_id & 0xFF, data_id >> 8)), bytes(7)) ^ XOR_OUT

    def crc(self, data_id: int, payload: bytes | bytearray) -> int:
        return (self.K(data_id) ^ self.T12[payload[1] | payload[2] << 8] ^ self.T34[payload[3] | payload[4] << 8]
                ^ self.T56[payload[5] | payload[6] << 8] ^ self.T7[payload[7]])
