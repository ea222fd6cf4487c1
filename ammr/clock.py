"""Time, as every layer sees it: passed in, never read (DESIGN.md, "One clock abstraction").

Cores receive ``t_s`` (seconds on the runner's clock: simulated in lockstep, monotonic in real
time). :class:`Ticker` is the one periodic schedule they all use (the bridge core's streams, the
boards' periodic tasks, the MAVLink link's telemetry streams, the scripted host): due times are
``phase_s + k * period_s`` with an integer ``k``, so a 10 ms stream does not drift by float
accumulation and two ticks never fall on the same instant by rounding.
"""

from __future__ import annotations

import math

from ammr.errors import InputError

__all__ = ["Ticker", "next_tick"]


def next_tick(k: int, phase_s: float, period_s: float, t_s: float) -> int:
    """The index of the first tick after ``t_s`` (at least ``k + 1``)."""
    # 1e-9 of a period absorbs the rounding of phase + k * period landing just above t_s.
    return max(k + 1, math.floor((t_s - phase_s) / period_s + 1e-9) + 1)


class Ticker:
    """Drift-free periodic due times. ``due_s`` is the next due time (inf while not ``enabled``);
    ``fire(t_s)`` moves it to the first one after ``t_s`` (a late caller skips missed ticks
    instead of bursting); ``restart(t_s)`` puts tick 0 at ``t_s``."""

    __slots__ = ("period_s", "phase_s", "k", "enabled")

    def __init__(self, period_s: float, phase_s: float = 0.0, *, enabled: bool = True) -> None:
        if isinstance(period_s, bool) or not isinstance(period_s, (int, float)) or not (
                period_s > 0 and math.isfinite(period_s)):
            raise InputError(f"period_s = {period_s!r} must be a positive number of seconds", field="period_s",
                             value=period_s)
        self.period_s = float(period_s)
        self.phase_s = phase_s
        self.k = 0
        self.enabled = enabled

    @classmethod
    def at_rate(cls, rate_hz: float, phase_s: float = 0.0) -> "Ticker":
        """A ticker at ``rate_hz`` (<= 0: never due)."""
        if rate_hz > 0:
            return cls(1.0 / rate_hz, phase_s)
        return cls(1.0, phase_s, enabled=False)

    @property
    def due_s(self) -> float:
        return self.phase_s + self.k * self.period_s if self.enabled else math.inf

    def is_due(self, t_s: float) -> bool:
        """``t_s`` has reached the due time, to the same 1e-9 of a period :func:`next_tick` allows
        (a caller on its own grid -- 3.3 -- meets tick 33 of 0.1 s, computed 3.3000000000000003)."""
        return self.enabled and t_s >= self.phase_s + (self.k - 1e-9) * self.period_s

    def fire(self, t_s: float) -> None:
        self.k = next_tick(self.k, self.phase_s, self.period_s, t_s)

    def restart(self, t_s: float) -> None:
        self.phase_s = t_s
        self.k = 0
