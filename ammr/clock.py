"""Time, as every layer sees it: passed in, never read (DESIGN.md, "One clock abstraction").

Cores receive ``t_s`` (seconds on the runner's clock: simulated in lockstep, monotonic in real
time). :class:`Ticker` is the one periodic schedule they share: due times are
``phase_s + k * period_s`` with an integer ``k``, so a 10 ms stream does not drift by float
accumulation and two ticks never fall on the same instant by rounding.
"""

from __future__ import annotations

import math

__all__ = ["Ticker", "next_tick"]


def next_tick(k: int, phase_s: float, period_s: float, t_s: float) -> int:
    """The index of the first tick after ``t_s`` (at least ``k + 1``)."""
    # 1e-9 of a period absorbs the rounding of phase + k * period landing just above t_s.
    return max(k + 1, math.floor((t_s - phase_s) / period_s + 1e-9) + 1)


class Ticker:
    """Drift-free periodic due times. ``due_s`` is the next due time; ``fire(t_s)`` moves it to
    the first one after ``t_s`` (a late caller skips missed ticks instead of bursting)."""

    __slots__ = ("period_s", "phase_s", "k")

    def __init__(self, period_s: float, phase_s: float = 0.0) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s = {period_s!r} must be a positive number of seconds")
        self.period_s = period_s
        self.phase_s = phase_s
        self.k = 0

    @property
    def due_s(self) -> float:
        return self.phase_s + self.k * self.period_s

    def fire(self, t_s: float) -> None:
        self.k = next_tick(self.k, self.phase_s, self.period_s, t_s)

    def restart(self, t_s: float) -> None:
        self.phase_s = t_s
        self.k = 0
