"""A simulated classic CAN bus: exact frame length with bit stuffing, arbitration, load, latency.

Pure and deterministic: the runner calls :meth:`SimBus.submit`, :meth:`SimBus.deliver_due` and
:meth:`SimBus.next_event_s` with its simulated time. Each attached port is one CAN controller
with a transmit queue served lowest ID first (a controller's mailboxes pick by priority; equal
IDs keep their order). Whenever the bus is idle and frames are pending, the lowest ID among all
ports wins arbitration and occupies the bus for its exact number of bits; at the end of the
frame every other port receives it. Bus-off ports neither send nor receive.

Frame length (:func:`frame_bits`): a standard data frame has 47 + 8*DLC bits including the 3-bit
interframe space; SOF through the CRC sequence (34 + 8*DLC bits) is bit-stuffed: after five equal
bits the transmitter inserts a complement bit. The stuff count depends on the ID, the data and the
CRC-15 of both, so it is computed exactly. Why by table: a bit-by-bit loop costs ~20 us per frame
in Python; the stuffing automaton has 8 states, so bytes are stuffed by lookup (and the CRC-15
by the usual byte table), ~1 us per frame.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from ammr.errors import InputError
from ammr.protocol.frame import Frame

__all__ = ["frame_bits", "frame_bits_bitwise", "SimBus", "BusStats", "PortStats"]

CRC15_POLY = 0x4599


# -- exact frame length -----------------------------------------------------------------------

def _crc15_bits(crc: int, value: int, nbits: int) -> int:
    for i in range(nbits - 1, -1, -1):
        bit = (value >> i) & 1
        nxt = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _crc15_reg_byte(top: int) -> int:
    # Byte-wise CRC-15 table: the register's top byte XOR the input byte, shifted through 8 steps.
    crc = top << 7
    for _ in range(8):
        crc = ((crc << 1) ^ CRC15_POLY) & 0x7FFF if crc & 0x4000 else (crc << 1) & 0x7FFF
    return crc


_CRC15_TABLE = [_crc15_reg_byte(i) for i in range(256)]


# Stuffing automaton: state = last_bit * 4 + (run_length - 1), run_length 1..4 (a run of 5 is
# resolved at once by the stuff bit, which starts a new run of 1).


def _stuff_bits(state: int, value: int, nbits: int) -> tuple[int, int]:
    v, n = state >> 2, (state & 3) + 1
    stuffed = 0
    for i in range(nbits - 1, -1, -1):
        b = (value >> i) & 1
        if b == v:
            n += 1
        else:
            v, n = b, 1
        if n == 5:
            stuffed += 1
            v, n = 1 - v, 1
    return v * 4 + n - 1, stuffed


_STUFF8 = [[_stuff_bits(s, byte, 8) for byte in range(256)] for s in range(8)]
_STUFF7 = [[_stuff_bits(s, value, 7) for value in range(128)] for s in range(8)]
_header_cache: dict[tuple[int, int], tuple[int, int, int]] = {}


def _header(arbitration_id: int, dlc: int) -> tuple[int, int, int]:
    """(crc15, stuff state, stuff bits) after SOF, ID, RTR, IDE, r0 and DLC (19 bits)."""
    key = (arbitration_id, dlc)
    hit = _header_cache.get(key)
    if hit is None:
        bits = (arbitration_id << 7) | dlc  # SOF=0, ID, RTR=0, IDE=0, r0=0, DLC: 19 bits
        crc = _crc15_bits(0, bits, 19)
        # SOF is the first bit after a recessive idle bus: start as "after a 1" with run 1.
        state, stuffed = _stuff_bits(1 * 4 + 0, bits, 19)
        hit = (crc, state, stuffed)
        _header_cache[key] = hit
    return hit


def frame_bits(arbitration_id: int, data: bytes) -> int:
    """Exact bits on the wire of a classic standard data frame, stuffing and 3-bit IFS included."""
    dlc = len(data)
    crc, state, stuffed = _header(arbitration_id, dlc)
    table = _CRC15_TABLE
    stuff8 = _STUFF8
    for byte in data:
        crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ byte) & 0xFF]
        state, s = stuff8[state][byte]
        stuffed += s
    state, s = stuff8[state][crc >> 7]
    stuffed += s
    state, s = _STUFF7[state][crc & 0x7F]
    return 47 + 8 * dlc + stuffed + s


def frame_bits_bitwise(arbitration_id: int, data: bytes) -> int:
    """Reference implementation of :func:`frame_bits`: the frame's bits built and stuffed one by one."""
    bits = [0]
    bits += [(arbitration_id >> i) & 1 for i in range(10, -1, -1)]
    bits += [0, 0, 0]
    bits += [(len(data) >> i) & 1 for i in range(3, -1, -1)]
    for byte in data:
        bits += [(byte >> i) & 1 for i in range(7, -1, -1)]
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    bits += [(crc >> i) & 1 for i in range(14, -1, -1)]
    stuffed, last, run = 0, None, 0
    for b in bits:
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            stuffed += 1
            last, run = 1 - b, 1
    return len(bits) + stuffed + 13


# -- the bus ----------------------------------------------------------------------------------

@dataclass
class PortStats:
    sent: int = 0
    received: int = 0
    dropped_bus_off: int = 0
    latency_sum_s: float = 0.0
    latency_max_s: float = 0.0


@dataclass
class BusStats:
    frames: int = 0
    bits: int = 0
    busy_s: float = 0.0
    stuff_bits: int = 0
    per_port: dict[str, PortStats] = field(default_factory=dict)
    per_id_latency_max_s: dict[int, float] = field(default_factory=dict)

    def load(self, elapsed_s: float) -> float:
        return self.busy_s / elapsed_s if elapsed_s > 0 else 0.0


class SimBus:
    """One simulated CAN bus (see the module docstring). Times are seconds of simulated time."""

    def __init__(self, name: str = "can0", bitrate: int = 1_000_000) -> None:
        if not isinstance(bitrate, int) or bitrate <= 0:
            raise InputError(f"bitrate = {bitrate!r} must be a positive integer (bit/s)", field="bitrate", value=bitrate)
        self.name = name
        self.bitrate = bitrate
        self.bit_time_s = 1.0 / bitrate
        self._ports: list[str] = []
        # One heap of everything pending: (id, seq, port, frame). Arbitration picks the lowest
        # ID over all controllers, and a controller serves its own queue by priority too, so a
        # single priority queue is exactly the set of contenders (seq keeps equal IDs in order).
        self._heap: list[tuple[int, int, str, Frame]] = []
        self._bus_off_until: dict[str, float] = {}
        self._seq = 0
        self._busy_until = -math.inf
        self._in_flight: tuple[str, Frame, float] | None = None  # (sender, frame, end time)
        self._receivers: dict[str, tuple[str, ...]] = {}          # sender -> ports (none bus-off)
        self.stats = BusStats()

    # ports
    def attach(self, port: str) -> None:
        if port in self.stats.per_port:
            raise InputError(f"port {port!r} is already attached to bus {self.name}", field="port", value=port)
        self._ports.append(port)
        self.stats.per_port[port] = PortStats()
        self._receivers.clear()

    @property
    def ports(self) -> tuple[str, ...]:
        return tuple(self._ports)

    def set_bus_off(self, port: str, until_s: float) -> None:
        """The port's controller is bus-off until ``until_s``: it sends and receives nothing; its
        queue is flushed (a controller that goes bus-off aborts its pending transmissions)."""
        self._bus_off_until[port] = until_s
        kept = [e for e in self._heap if e[2] != port]
        self.stats.per_port[port].dropped_bus_off += len(self._heap) - len(kept)
        heapq.heapify(kept)
        self._heap = kept
        self._receivers.clear()

    def is_bus_off(self, port: str, t_s: float) -> bool:
        until = self._bus_off_until.get(port)
        if until is None:
            return False
        if t_s < until:
            return True
        del self._bus_off_until[port]   # recovered
        self._receivers.clear()
        return False

    # traffic
    def submit(self, port: str, frames: Iterable[Frame], t_s: float) -> None:
        """Queue frames for transmission from ``port`` at time ``t_s``."""
        if self._bus_off_until and self.is_bus_off(port, t_s):
            n = len(frames) if isinstance(frames, (list, tuple)) else sum(1 for _ in frames)
            self.stats.per_port[port].dropped_bus_off += n
            return
        heap = self._heap
        for f in frames:
            self._seq += 1
            heapq.heappush(heap, (f.arbitration_id, self._seq, port, Frame(f.arbitration_id, f.data, t_s, f.channel)))

    def next_event_s(self) -> float:
        """When the bus next needs the runner: the end of the frame on the wire, else inf
        (pending frames start when :meth:`start` is called at the current time)."""
        fl = self._in_flight
        return fl[2] if fl is not None else math.inf

    def has_pending(self) -> bool:
        return bool(self._heap)

    def start(self, t_s: float) -> None:
        """If the bus is idle at ``t_s`` and frames are pending, arbitrate and start the winner."""
        if self._in_flight is not None or not self._heap or t_s < self._busy_until:
            return
        _, _, port, frame = heapq.heappop(self._heap)
        bits = frame_bits(frame.arbitration_id, frame.data)
        dur = bits * self.bit_time_s
        end = t_s + dur
        self._in_flight = (port, frame, end)
        self._busy_until = end
        st = self.stats
        st.frames += 1
        st.bits += bits
        st.stuff_bits += bits - (47 + 8 * len(frame.data))
        st.busy_s += dur

    def deliver_due(self, t_s: float) -> list[tuple[str, Frame]]:
        """Complete the frame on the wire if it ends at or before ``t_s``.

        Returns ``(sender, frame)`` with ``frame.timestamp_s`` = end-of-frame time; the runner
        hands it to every other attached, not bus-off port (see :meth:`receivers`).
        """
        fl = self._in_flight
        if fl is None or fl[2] > t_s:
            return []
        sender, frame, end = fl
        self._in_flight = None
        latency = end - frame.timestamp_s
        ps = self.stats.per_port[sender]
        ps.sent += 1
        ps.latency_sum_s += latency
        if latency > ps.latency_max_s:
            ps.latency_max_s = latency
        lm = self.stats.per_id_latency_max_s
        if latency > lm.get(frame.arbitration_id, 0.0):
            lm[frame.arbitration_id] = latency
        return [(sender, Frame(frame.arbitration_id, frame.data, end, self.name))]

    def receivers(self, sender: str, t_s: float) -> tuple[str, ...]:
        """The ports that receive a frame from ``sender`` at ``t_s`` (all others not bus-off)."""
        if self._bus_off_until:
            for p in list(self._bus_off_until):
                self.is_bus_off(p, t_s)   # expire recovered ports
        out = self._receivers.get(sender)
        if out is None:
            out = self._receivers[sender] = tuple(p for p in self._ports
                                                  if p != sender and p not in self._bus_off_until)
        per = self.stats.per_port
        for p in out:
            per[p].received += 1
        return out
