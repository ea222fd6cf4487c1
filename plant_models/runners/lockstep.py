"""The lockstep runner: a simulated clock and simulated CAN buses, deterministic, as fast as the
CPU allows.

It owns time. Each iteration jumps to the earliest of: an endpoint's wakeup, the end of a frame
on a bus, a frame filter's release (delayed frames). At that time it advances the physics, hands
finished frames to every other port on their bus (``on_frame``), polls the endpoints that are
due (``poll``), passes their frames through the filters (fault injection) onto the buses, and
lets idle buses arbitrate. Nothing reads a clock; the same inputs give the same frames, byte for
byte (taps see every frame with its sender and end-of-frame time).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Protocol

from ammr.errors import InputError
from ammr.firmware_spec.spec import Spec
from ammr.plant_models.bus import SimBus
from ammr.protocol.frame import Endpoint, Frame

__all__ = ["LockstepRunner", "FrameFilter", "Tap"]

Tap = Callable[[str, Frame], None]


class FrameFilter(Protocol):
    """Sits between the endpoints and the buses (fault injection).

    ``process(t_s, sender, frames)`` returns the frames to put on the bus now;
    ``release(t_s)`` returns held frames ``(sender, frame)`` that are due; ``next_wakeup_s()``.
    """

    def process(self, t_s: float, sender: str, frames: list[Frame]) -> list[Frame]: ...

    def release(self, t_s: float) -> list[tuple[str, Frame]]: ...

    def next_wakeup_s(self) -> float: ...


class LockstepRunner:
    """Drive ``endpoints`` on simulated buses built from ``spec.buses``.

    ``advance(t_s)`` is called before anything happens at ``t_s`` (the plant's physics).
    ``taps`` see every frame delivered on any bus: ``tap(sender, frame)``.
    """

    def __init__(self, spec: Spec, endpoints: Iterable[Endpoint], *, advance: Callable[[float], None] | None = None,
                 t0_s: float = 0.0, filters: Iterable[FrameFilter] = ()) -> None:
        self.spec = spec
        self.t_s = t0_s
        self.buses: dict[str, SimBus] = {name: SimBus(name, b.bitrate) for name, b in spec.buses.items()}
        self.endpoints: list[Endpoint] = []
        self._by_name: dict[str, Endpoint] = {}
        self._advance = advance
        self.filters: list[FrameFilter] = list(filters)
        self.taps: list[Tap] = []
        self.iterations = 0
        for ep in endpoints:
            self.add(ep)

    def add(self, ep: Endpoint) -> None:
        if ep.name in self._by_name:
            raise InputError(f"endpoint {ep.name!r} is already on the runner", field="endpoint", value=ep.name)
        for ch in ep.channels:
            if ch not in self.buses:
                raise InputError(f"endpoint {ep.name!r} wants bus {ch!r}, the spec has {', '.join(self.buses)}",
                                 field="channels", value=ch)
            self.buses[ch].attach(ep.name)
        self.endpoints.append(ep)
        self._by_name[ep.name] = ep

    def endpoint(self, name: str) -> Endpoint:
        return self._by_name[name]

    def _next_time(self) -> float:
        t = math.inf
        for ep in self.endpoints:
            w = ep.next_wakeup_s()
            if w < t:
                t = w
        for bus in self.buses.values():
            w = bus.next_event_s()
            if w < t:
                t = w
        for f in self.filters:
            w = f.next_wakeup_s()
            if w < t:
                t = w
        return t

    def _submit(self, t: float, sender: str, frames: list[Frame]) -> None:
        for flt in self.filters:
            frames = flt.process(t, sender, frames)
        for fr in frames:
            bus = self.buses.get(fr.channel)
            if bus is None:
                raise InputError(f"{sender} sent 0x{fr.arbitration_id:03X} on unknown bus {fr.channel!r}",
                                 field="channel", value=fr.channel)
            bus.submit(sender, (fr,), t)

    def step(self, t_end_s: float = math.inf) -> bool:
        """One iteration; False (and no change) if the next event is after ``t_end_s``."""
        t = self._next_time()
        if t > t_end_s:
            return False
        if t < self.t_s:
            t = self.t_s  # a wakeup in the past (e.g. set while handling a frame) runs now
        self.t_s = t
        self.iterations += 1
        if self._advance is not None:
            self._advance(t)
        by_name = self._by_name
        for bus in self.buses.values():
            for sender, frame in bus.deliver_due(t):
                for tap in self.taps:
                    tap(sender, frame)
                for port in bus.receivers(sender, t):
                    by_name[port].on_frame(frame)
        for flt in self.filters:
            for sender, frame in flt.release(t):
                bus = self.buses[frame.channel]
                bus.submit(sender, (frame,), t)
        for ep in self.endpoints:
            if ep.next_wakeup_s() <= t:
                frames = ep.poll(t)
                if frames:
                    self._submit(t, ep.name, frames)
        for bus in self.buses.values():
            bus.start(t)
        return True

    def run_until(self, t_end_s: float) -> None:
        """Run every event up to and including ``t_end_s``; then the clock reads ``t_end_s``."""
        step = self.step
        while step(t_end_s):
            pass
        if self._advance is not None:
            self._advance(t_end_s)
        self.t_s = max(self.t_s, t_end_s)

    def run_for(self, duration_s: float) -> None:
        self.run_until(self.t_s + duration_s)
