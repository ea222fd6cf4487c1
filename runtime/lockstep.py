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
from ammr.runtime.bus import SimBus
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
        self._wake: list[float] = []
        self._index: dict[str, int] = {}
        self._bus_list = list(self.buses.values())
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
        self._index[ep.name] = len(self.endpoints) - 1
        self._wake = []

    def endpoint(self, name: str) -> Endpoint:
        return self._by_name[name]

    def refresh(self) -> None:
        """Re-read every endpoint's wakeup (after API calls made between steps)."""
        self._wake = [ep.next_wakeup_s() for ep in self.endpoints]

    def _next_time(self) -> float:
        t = min(self._wake) if self._wake else math.inf
        for bus in self._bus_list:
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

    def step(self, t_end_s: float = math.inf, *, refresh: bool = True) -> bool:
        """One iteration; False (and no change) if the next event is after ``t_end_s``.

        Endpoints' wakeups are cached between iterations and re-read only for the endpoints an
        iteration touched (a frame delivered, a poll); ``refresh`` re-reads all of them first
        (needed after calls into an endpoint from outside the runner).
        """
        if refresh or len(self._wake) != len(self.endpoints):
            self.refresh()
        t = self._next_time()
        if t > t_end_s:
            return False
        if t < self.t_s:
            t = self.t_s  # a wakeup in the past (e.g. set while handling a frame) runs now
        self.t_s = t
        self.iterations += 1
        if self._advance is not None:
            self._advance(t)
        wake, eps, index = self._wake, self.endpoints, self._index
        touched: set[int] = set()
        for bus in self._bus_list:
            for sender, frame in bus.deliver_due(t):
                for tap in self.taps:
                    tap(sender, frame)
                for port in bus.receivers(sender, t):
                    i = index[port]
                    eps[i].on_frame(frame)
                    touched.add(i)
        if self.filters:
            fired = False
            for flt in self.filters:
                # Due now (before release): a scheduled fault starts or ends in release(t) and
                # may change any endpoint's timers (a reset, a silenced node).
                if flt.next_wakeup_s() <= t:
                    fired = True
                for sender, frame in flt.release(t):
                    self.buses[frame.channel].submit(sender, (frame,), t)
                    fired = True
                if flt.next_wakeup_s() <= t:
                    fired = True
            if fired:  # a fault may have changed any endpoint's timers
                touched.update(range(len(eps)))
        for i in touched:
            wake[i] = eps[i].next_wakeup_s()
        for i, ep in enumerate(eps):
            if wake[i] <= t:
                frames = ep.poll(t)
                if frames:
                    self._submit(t, ep.name, frames)
                wake[i] = ep.next_wakeup_s()
        for bus in self._bus_list:
            bus.start(t)
        return True

    def run_until(self, t_end_s: float) -> None:
        """Run every event up to and including ``t_end_s``; then the clock reads ``t_end_s``."""
        if len(self._bus_list) == 1 and not self.filters:
            self._run_one_bus(t_end_s)
        else:
            step = self.step
            if step(t_end_s, refresh=True):
                while step(t_end_s, refresh=False):
                    pass
        if self._advance is not None:
            self._advance(t_end_s)
        self.t_s = max(self.t_s, t_end_s)

    def _run_one_bus(self, t_end_s: float) -> None:
        """:meth:`step` in a loop for the common case (one bus, no filters), with every lookup
        hoisted out of it: the runner's own overhead is most of a frame's cost otherwise."""
        self.refresh()
        bus = self._bus_list[0]
        name = bus.name
        wake, index, taps, advance = self._wake, self._index, self.taps, self._advance
        eps = self.endpoints
        n = len(eps)
        polls = [ep.poll for ep in eps]
        wakes = [ep.next_wakeup_s for ep in eps]
        on_frames = [ep.on_frame for ep in eps]
        names = [ep.name for ep in eps]
        deliver, receivers, start = bus.deliver_due, bus.receivers, bus.start
        next_event, submit = bus.next_event_s, bus.submit
        t_now = self.t_s
        iterations = 0
        try:
            while True:
                t = min(wake)
                te = next_event()
                if te < t:
                    t = te
                if t > t_end_s:
                    break
                if t < t_now:
                    t = t_now
                t_now = t
                iterations += 1
                if advance is not None:
                    advance(t)
                for sender, frame in deliver(t):
                    for tap in taps:
                        tap(sender, frame)
                    for port in receivers(sender, t):
                        i = index[port]
                        on_frames[i](frame)
                        wake[i] = wakes[i]()
                for i in range(n):
                    if wake[i] <= t:
                        frames = polls[i](t)
                        if frames:
                            for fr in frames:
                                if fr.channel != name:
                                    raise InputError(f"{names[i]} sent 0x{fr.arbitration_id:03X} on unknown bus "
                                                     f"{fr.channel!r}", field="channel", value=fr.channel)
                            submit(names[i], frames, t)
                        wake[i] = wakes[i]()
                start(t)
        finally:
            self.t_s = t_now
            self.iterations += iterations

    def run_for(self, duration_s: float) -> None:
        self.run_until(self.t_s + duration_s)
