"""Shared helpers of the benchmarks: best-of-N timing and a seeded bus-traffic generator.

Benchmarks are programs, not tests: they print a table with a baseline measured in the same
run. The machine they run on is usually shared and noisy, so every figure is the best of
several repeats (the minimum is the least disturbed run, not an average of disturbances).
"""

from __future__ import annotations

import gc
import math
import platform
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["best_of", "machine", "Traffic", "bus_traffic", "random_value", "print_table"]


_clock = time.perf_counter


def use_cpu_time(on: bool = True) -> None:
    """Time with this process's CPU time instead of the wall clock (ignores time descheduled)."""
    global _clock
    _clock = time.process_time if on else time.perf_counter


def best_of(fn: Callable[[], Any], repeats: int = 15, min_time_s: float = 0.0) -> float:
    """Fastest time of ``fn()`` over ``repeats`` runs (GC off while timing)."""
    best = math.inf
    was = gc.isenabled()
    gc.disable()
    try:
        t_end = time.perf_counter() + min_time_s
        n = 0
        while n < repeats or time.perf_counter() < t_end:
            t0 = _clock()
            fn()
            dt = _clock() - t0
            best = min(best, dt)
            n += 1
    finally:
        if was:
            gc.enable()
    return best


def machine() -> str:
    import os

    return (f"{platform.python_implementation()} {platform.python_version()} on {platform.machine()}, "
            f"{os.cpu_count()} CPUs ({platform.processor() or platform.system()})")


def random_value(sig, rng: random.Random, enum_cls: type | None = None) -> Any:
    """A physical value of ``sig`` that is exactly representable on the wire and inside its range."""
    if sig.choices:
        return enum_cls(rng.choice(sorted(sig.choices))) if enum_cls else rng.choice(sorted(sig.choices))
    lo = max(sig.raw_min, math.ceil((sig.minimum - sig.offset) / sig.scale - 1e-9))
    hi = min(sig.raw_max, math.floor((sig.maximum - sig.offset) / sig.scale + 1e-9))
    while True:
        raw = rng.randint(lo, hi)
        if sig.is_integer:
            return raw
        v = raw * sig.scale + sig.offset
        if sig.minimum <= v <= sig.maximum:
            return v


@dataclass
class Traffic:
    """``messages``: typed messages in bus order; ``frames``: (id, data, t_s) the codec made of them."""

    messages: list[Any]
    frames: list[tuple[int, bytes, float]]
    duration_s: float

    @property
    def rate_hz(self) -> float:
        return len(self.frames) / self.duration_s


def bus_traffic(codec, duration_s: float = 16.0, seed: int = 1) -> Traffic:
    """Every periodic frame of the spec at its nominal rate for ``duration_s``, in time order.

    16 s makes every counter sequence wrap cleanly (125 Hz * 16 s = 2000 = 125 * 16 frames),
    so replaying the stream keeps the E2E alive counters continuous.
    """
    from ammr.protocol import messages as mm
    from ammr.protocol.naming import enum_name

    rng = random.Random(seed)
    events = []
    for f in codec.spec.frames.values():
        if f.period_s <= 0:
            continue
        n = round(duration_s / f.period_s)
        for k in range(n):
            events.append((k * f.period_s, f.frame_id, f))
    events.sort(key=lambda e: (e[0], e[1]))
    messages, frames = [], []
    for t, _, f in events:
        cls = getattr(mm, f.family)
        kw = {}
        if f.index_field:
            kw[f.index_field] = f.index
        for s in f.payload_signals:
            kw[s.name] = random_value(s, rng, getattr(mm, enum_name(s)) if s.choices else None)
        msg = cls(**kw)
        messages.append(msg)
        fid, data = codec.encode(msg)
        frames.append((fid, data, t))
    return Traffic(messages, frames, duration_s)


def print_table(rows: Sequence[Sequence[str]]) -> None:
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    for j, r in enumerate(rows):
        print("  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in enumerate(zip(r, widths))))
        if j == 0:
            print("  ".join("-" * w for w in widths))
