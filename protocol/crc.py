"""The E2E CRC of AUTOSAR E2E Profile 1 (data ID mode E2E_P01_DATAID_BOTH) and the table form the
compiled codecs use for 8-byte E2E frames.

The polynomial is CRC-8/SAE-J1850's (0x1D, not reflected). The catalogue CRC-8/SAE-J1850
(:func:`crc8_j1850`, init 0xFF, xorout 0xFF, check ``crc8_j1850(b"123456789") == 0x4B``) is
AUTOSAR's ``Crc_CalculateCRC8``; Profile 1 calls it with start value 0xFF and "not the first
call" and XORs the result with 0xFF, which is the bare register run from 0x00 with no final XOR
(``E2E_INIT`` = ``E2E_XOR_OUT`` = 0). The E2E CRC of a frame covers the 16-bit data ID (low
byte, then high byte) and payload bytes 1..7; byte 0 carries it. Both forms are checked against
the autosar-e2e package's ``e2e.p01`` and ``e2e.crc`` (``tests/test_e2e_autosar.py``).

CRC is linear over GF(2) (with init and xorout folded into one constant), so for that fixed
layout::

    e2e_crc(data_id, payload) == K(data_id) ^ c1(payload[1]) ^ c2(payload[2]) ^ ... ^ c7(payload[7])

where ``c_p(b)`` is the register contribution of byte value ``b`` at position ``p`` with every
other byte zero and no init/xorout. :class:`FastE2ECrc` tabulates ``c_p`` per byte
(``byte(p)``, 256 entries) and per little-endian byte pair (``pair(p)``: bytes ``p`` and
``p+1``, 65536 entries), so the codec XORs one table entry per struct field of the frame, indexed
by the field's raw value, instead of running nine table steps over re-extracted bytes. Because
the tables are Python sequences, a *signed* field's raw value indexes them directly: ``T[-1]`` is
``T[len(T) - 1]``, the entry of the same bit pattern read unsigned. Both forms are tested against
each other and against published and hand-computed values (``tests/test_crc.py``).
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["POLY", "INIT", "XOR_OUT", "E2E_INIT", "E2E_XOR_OUT", "TABLE", "crc8_j1850", "e2e_crc", "FastE2ECrc"]

POLY = 0x1D
INIT = 0xFF         # CRC-8/SAE-J1850 as catalogued (AUTOSAR Crc_CalculateCRC8)
XOR_OUT = 0xFF
E2E_INIT = 0x00     # E2E Profile 1's register start and final XOR (see the module docstring)
E2E_XOR_OUT = 0x00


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
    """The E2E Profile 1 CRC of an 8-byte frame: over the data ID (low, high byte) then bytes 1..7."""
    return _run(_run(E2E_INIT, (data_id & 0xFF, (data_id >> 8) & 0xFF)), payload[1:8]) ^ E2E_XOR_OUT


class FastE2ECrc:
    """Linear tables of the E2E CRC of 8-byte frames; see the module docstring.

    ``K(data_id)`` is the constant part (init, data ID, seven zero bytes, xorout); ``byte(p)``
    and ``pair(p)`` are the contributions of byte ``p`` (1..7) and of the little-endian word in
    bytes ``p, p+1`` (1..6). Tables are immutable (tuples, and ``bytes`` for the 65536-entry
    pair tables), built on first use and shared.
    """

    _shared: "FastE2ECrc | None" = None

    def __init__(self) -> None:
        # Contribution of byte value b at payload position p (1..7): register 0, all else 0.
        self._per_byte: dict[int, tuple[int, ...]] = {}
        for p in range(1, 8):
            self._per_byte[p] = tuple(_run(0, [b] + [0] * (7 - p)) for b in range(256))
        self._pairs: dict[int, bytes] = {}

    @classmethod
    def shared(cls) -> "FastE2ECrc":
        """One instance per process: the tables are immutable."""
        if cls._shared is None:
            cls._shared = cls()
        return cls._shared

    @staticmethod
    def K(data_id: int) -> int:
        """Register after the data ID and seven zero bytes, with the final XOR folded in."""
        return _run(_run(E2E_INIT, (data_id & 0xFF, (data_id >> 8) & 0xFF)), bytes(7)) ^ E2E_XOR_OUT

    def byte(self, p: int) -> tuple[int, ...]:
        """Contribution of payload byte ``p`` (1..7), indexed by its value (0..255, or -128..-1)."""
        return self._per_byte[p]

    def pair(self, p: int) -> bytes:
        """Contribution of the little-endian word in bytes ``p`` and ``p + 1`` (``p`` in 1..6)."""
        table = self._pairs.get(p)
        if table is None:
            if not 1 <= p <= 6:
                raise ValueError(f"no byte pair at payload position {p} (1..6)")
            lo, hi = self._per_byte[p], self._per_byte[p + 1]
            # bytes, not a tuple: 64 KiB instead of 512 KiB of pointers. The codec's hot set of
            # pair tables then stays in the CPU caches, which matters more than the tuple's
            # faster (specialised) subscript: measured 507 vs 631 ns/frame on the mixed stream.
            table = bytes(lo[w & 0xFF] ^ hi[w >> 8] for w in range(65536))
            self._pairs[p] = table
        return table

    def crc(self, data_id: int, payload: bytes | bytearray) -> int:
        """The E2E CRC of ``payload`` from the tables (equal to :func:`e2e_crc`)."""
        return (self.K(data_id) ^ self.pair(1)[payload[1] | payload[2] << 8] ^ self.pair(3)[payload[3] | payload[4] << 8]
                ^ self.pair(5)[payload[5] | payload[6] << 8] ^ self.byte(7)[payload[7]])
