"""Sweeps over the wire grid of every signal, shared by the rounding and range tests.

Independent of the codec: raw bounds come from the DBC numbers with exact decimal arithmetic,
half-step values from their decimal text (what a person writes: ``0.125`` for
``WheelCommand.speed_fl_rad_s``), raw values are read back from the payload bits with numpy,
and the reference rounding (half away from zero, C99 ``round()``) is computed with
``trunc`` and the exact fraction, not with the codec's formula.

Signals whose raw span is at most ``FULL_SPAN`` are swept whole; wider ones (the 32-bit
positions, dose rate and uptime) in windows of ``WINDOW`` raw steps at both ends of the range
and around zero, plus ``WINDOW`` seeded random steps. Signals that repeat a definition already
swept (same length, sign, scale, offset and range: the other joints, WheelCurrents after
WheelSpeeds, ...) get windows of a quarter of that (:func:`sweep_plan`).
"""

from __future__ import annotations

import math
import random
from decimal import Decimal

import numpy as np

FULL_SPAN = 1 << 17
WINDOW = 1 << 12


def scaled_signals(frame):
    """The payload signals of ``frame`` that are scaled on the wire (not counts, not enums)."""
    return [s for s in frame.payload_signals if not s.choices and not s.is_integer]


def raw_range(s) -> tuple[int, int]:
    """The raw values whose physical value lies in the DBC range [min, max] (scale > 0)."""
    scale, off = Decimal(repr(s.scale)), Decimal(repr(s.offset))
    lo = (Decimal(repr(s.minimum)) - off) / scale
    hi = (Decimal(repr(s.maximum)) - off) / scale
    return int(lo.to_integral_value(rounding="ROUND_CEILING")), int(hi.to_integral_value(rounding="ROUND_FLOOR"))


def sweep_ks(lo: int, hi: int, seed: str, full_span: int = FULL_SPAN, window: int = WINDOW) -> np.ndarray:
    """Every integer in [lo, hi], or windows of it when the span is wider than ``full_span``."""
    if hi - lo <= max(full_span, 4 * window):
        return np.arange(lo, hi + 1, dtype=np.int64)
    rng = random.Random(seed)
    ks = set(range(lo, lo + window)) | set(range(hi - window + 1, hi + 1))
    ks |= set(range(max(lo, -window // 2), min(hi, window // 2) + 1))
    ks |= {rng.randint(lo, hi) for _ in range(window)}
    return np.array(sorted(ks), dtype=np.int64)


def definition(s) -> tuple:
    """What the encoder and the C helpers of a signal are generated from."""
    return (s.length, s.signed, s.scale, s.offset, s.minimum, s.maximum)


def sweep_plan(spec) -> dict[tuple[str, str], bool]:
    """(frame, signal) -> whether to sweep it whole, for every scaled signal of every frame: the
    first signal of each definition (frames in ID order) whole, the others (the same code with
    other names: JointState_2..6, WheelCurrents ...) in windows of 1024 steps."""
    plan, seen = {}, set()
    for f in sorted(spec.frames.values(), key=lambda f: f.frame_id):
        for s in scaled_signals(f):
            plan[(f.name, s.name)] = definition(s) not in seen
            seen.add(definition(s))
    return plan


def half_step_values(s, seed: str = "half-steps", *, full: bool = True) -> list[float]:
    """The decimal half steps ``(k + 1/2) * scale + offset`` strictly inside the range, as the
    nearest doubles (what ``float("0.125")`` gives)."""
    lo, hi = raw_range(s)
    ks = sweep_ks(lo, hi - 1, f"{seed}:{s.name}", *(() if full else (0, WINDOW // 4)))
    sign, digits, exp = Decimal(repr(s.scale)).as_tuple()
    m = int("".join(map(str, digits))) * (-1 if sign else 1)
    if s.offset == 0 and abs(m) * (2 * max(abs(lo), abs(hi)) + 1) < 2**53 and -22 <= exp <= 0:
        # (2k + 1) * m / (2 * 10**-exp): numerator and denominator are exact doubles, so the IEEE
        # quotient is the correctly rounded decimal value (float("0.125") for k = 12, 0.01).
        return ((2 * ks + 1).astype(np.float64) * m / float(2 * 10**-exp)).tolist()
    scale, off = Decimal(repr(s.scale)), Decimal(repr(s.offset))
    return [float((2 * int(k) + 1) * scale / 2 + off) for k in ks]


def quotient(s, values: np.ndarray) -> np.ndarray:
    """(value - offset) / scale in IEEE double, as both encoders compute it."""
    return (values - s.offset) / s.scale if s.offset else values / s.scale


def round_half_away(q: np.ndarray) -> np.ndarray:
    """The reference rule, exact for |q| < 2**52: truncate, then step away from zero on a
    fraction of at least one half."""
    t = np.trunc(q)
    return (t + np.where(np.abs(q - t) >= 0.5, np.sign(q), 0.0)).astype(np.int64)


def raw_of(s, payloads: list[bytes]) -> np.ndarray:
    """The raw value of signal ``s`` in each 8-byte payload (little-endian, two's complement)."""
    words = np.frombuffer(b"".join(payloads), dtype="<u8")
    raw = ((words >> np.uint64(s.start)) & np.uint64((1 << s.length) - 1)).astype(np.int64)
    if s.signed:
        raw = np.where(raw >= 1 << (s.length - 1), raw - (1 << s.length), raw)
    return raw


def fixed_value(s):
    """A valid value for a signal that a sweep does not vary."""
    if s.choices:
        return min(s.choices)
    if s.is_integer:
        return min(max(0, math.ceil(s.minimum)), math.floor(s.maximum))
    return min(max(0.0, s.minimum), s.maximum)


def encode_sweep(codec, messages, frame, values: dict[str, list[float]]) -> list[bytes]:
    """Encode ``frame``'s message once per index i, signal ``name`` = ``values[name][i % len]``
    (the other payload signals fixed); returns the payloads, n = the longest list.

    One message instance is built and its fields are re-set between encodes with
    ``object.__setattr__`` (a frozen dataclass's own constructor would triple the sweep's time;
    the encoder only reads the fields)."""
    cls = getattr(messages, frame.family)
    enum = {s.name: getattr(messages, _enum_name(s)) for s in frame.payload_signals if s.choices}
    base = ([frame.index] if frame.index_field else []) + [
        enum[s.name](fixed_value(s)) if s.choices else fixed_value(s) for s in frame.payload_signals]
    m = cls(*base)
    n = max(len(v) for v in values.values())
    cols = [(name, vs, len(vs)) for name, vs in values.items()]
    out = []
    enc, put = codec.encode, object.__setattr__
    for i in range(n):
        for name, vs, k in cols:
            put(m, name, vs[i % k])
        out.append(enc(m)[1])
    return out


def _enum_name(s) -> str:
    from ammr.protocol.naming import enum_name

    return enum_name(s)


def with_raw(frame, payload: bytes, s, raw: int) -> bytes:
    """``payload`` with signal ``s`` set to ``raw`` (and, for an E2E frame, the CRC redone so
    the frame is rejected, if at all, for its value)."""
    from ammr.protocol.crc import e2e_crc

    word = int.from_bytes(payload, "little")
    mask = ((1 << s.length) - 1) << s.start
    word = (word & ~mask) | ((raw << s.start) & mask)
    data = bytearray(word.to_bytes(len(payload), "little"))
    if frame.has_e2e:
        data[0] = e2e_crc(frame.e2e_data_id, data)
    return bytes(data)


def raw_sweep(s, seed: str = "raw-sweep") -> list[int]:
    """Raw values of ``s`` to try on receive: every one for signals of up to 13 bits; else
    windows of 256 around both ends of the DBC range and of the bits' range, around zero, and
    256 seeded random ones."""
    lo_bits, hi_bits = s.raw_min, s.raw_max
    if s.length <= 13:
        return list(range(lo_bits, hi_bits + 1))
    lo, hi = raw_range(s)
    rng = random.Random(f"{seed}:{s.name}")
    ks = {rng.randint(lo_bits, hi_bits) for _ in range(256)}
    for c in (lo, hi, lo_bits, hi_bits, 0):
        ks |= set(range(max(lo_bits, c - 128), min(hi_bits, c + 128) + 1))
    return sorted(ks)
