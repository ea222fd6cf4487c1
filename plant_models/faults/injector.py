"""The fault injector: a :class:`~ammr.runtime.lockstep.FrameFilter` that starts and ends the
faults of a schedule at their times and applies the frame faults to the frames endpoints send
(the runner contract is in the package docstring).

Its cost per step does not grow with the faults it has finished: a fault leaves every working
set (the agenda of starts and ends, the faults acting on frames, counting frames or watching
counters) when it ends, and the agenda is a heap, so a step costs O(log n) in the faults still
to come and O(k) in the k faults active now.
"""

from __future__ import annotations

import bisect
import heapq
import math
import random
from collections.abc import Callable, Iterable
from typing import Any

from ammr.errors import InputError
from ammr.firmware_spec.spec import Spec
from ammr.plant_models.faults.kinds import KIND_TABLE, CounterWriter, FaultKind, FreezeCounter, FrameFn, _plural
from ammr.plant_models.faults.model import Fault, FaultEvent, is_int
from ammr.plant_models.faults.parser import check_fault
from ammr.plant_models.faults.targets import default_spec, frames_of
from ammr.protocol.frame import Frame

__all__ = ["FaultInjector", "Armed"]

_PENDING, _ACTIVE, _DONE = 0, 1, 2
_END, _START = 0, 1  # agenda order at equal times: ends before starts


def _index(a: "Armed") -> int:
    return a.index


class Armed:
    """Run-time state of one fault in an injector (the kinds fill in what they act on)."""

    __slots__ = ("fault", "kind", "index", "state", "t_start", "t_end", "ids", "count_ids", "seen", "affected", "rng",
                 "node", "local", "slot", "frame_fn", "value", "last_counter", "frozen", "emulated", "sender", "why",
                 "logged_start", "logged_end")

    def __init__(self, fault: Fault, index: int) -> None:
        self.fault = fault
        self.kind: FaultKind = KIND_TABLE[fault.kind]
        self.index = index
        self.state = _PENDING
        self.t_start: float | None = fault.start_s
        self.t_end: float | None = None
        self.ids: frozenset[int] | None = None       # frame faults: matching IDs (None: all)
        self.count_ids: frozenset[int] | None = None  # start by frame count: counted IDs (None: all)
        self.seen = 0
        self.affected = 0
        self.rng = random.Random(fault.seed or 0)
        self.node: str | None = None                  # node faults: spec node name
        self.local: Any = None                        # the plant's FirmwareNode, if the node is in the plant
        self.slot = -1                                # wheel / joint index (0-based)
        self.frame_fn: FrameFn | None = None
        self.value: int | None = fault.value
        self.last_counter: dict[int, int] = {}        # freeze_counter: last counter seen per ID
        self.frozen: dict[int, int] = {}              # freeze_counter: the value per ID while active
        self.emulated = False
        self.sender: str | None = fault.sender        # frames from this endpoint only (None: any)
        self.why = ""                                 # why it starts (a frame count reached)
        self.logged_start: float | None = None
        self.logged_end: float | None = None

    @property
    def active(self) -> bool:
        return self.state == _ACTIVE

    def matches(self, sender: str, frame: Frame) -> bool:
        ids = self.ids
        if ids is not None and frame.arbitration_id not in ids:
            return False
        s = self.sender
        return s is None or s == sender

    def hit(self) -> bool:
        p = self.fault.probability
        return p is None or p >= 1.0 or self.rng.random() < p


class FaultInjector:
    """Applies ``faults`` to ``plant`` (a :class:`~ammr.plant_models.plant.RobotPlant`, or None for
    frame faults only) inside a runner. See the package docstring for the runner contract.

    ``events``: the :class:`FaultEvent` log; ``listeners``: callables that get each event as it is
    logged (a live status line, a recorder). Targets are checked at construction (and in
    :meth:`add`): an unknown frame, node, wheel or joint, or a plant without the hook the fault
    needs, raises :class:`~ammr.errors.InputError`.
    """

    def __init__(self, plant: Any = None, faults: Iterable[Fault] = (), *, spec: Spec | None = None) -> None:
        self.plant = plant
        self.spec: Spec = spec if spec is not None else (plant.spec if plant is not None else default_spec())
        self.events: list[FaultEvent] = []
        self.listeners: list[Callable[[FaultEvent], None]] = []
        self.sim_buses: dict[str, Any] = {}
        self._armed: list[Armed] = []
        self._by_fault: dict[Fault, list[Armed]] = {}
        self._nodes: dict[str, Any] = {n.name: n for n in getattr(plant, "nodes", ())} if plant is not None else {}
        self._counter_writer: CounterWriter | None = None
        self._runner: Any = None
        self._t = -math.inf
        self._t_release = -math.inf
        self._held: list[tuple[float, int, str, Frame]] = []
        self._order: dict[tuple[str, int], float] = {}  # (sender, ID) -> last release of a delayed frame
        self._seq = 0
        self._refs: dict[tuple[str, Any], int] = {}
        # Working sets: only faults that are pending or active are in them (finished ones leave).
        self._live: dict[int, Armed] = {}                 # index -> pending or active fault
        self._agenda: list[tuple[float, int, int]] = []  # (time, _END/_START, index), stale entries skipped
        self._hot: list[Armed] = []        # active faults with a frame function, by index
        self._counting: list[Armed] = []   # pending faults that start by frame count, by index
        self._watching: list[Armed] = []   # freeze_counter faults that need the last counter seen, by index
        self._busy = False
        for f in faults:
            self.add(f)

    # -- set-up ---------------------------------------------------------------------------------
    def attach(self, runner: Any) -> "FaultInjector":
        """Put the injector in ``runner.filters``; use its simulated buses (``SimBus``) for bus-off."""
        if self not in runner.filters:
            runner.filters.append(self)
        self._runner = runner
        self.sim_buses = {name: bus for name, bus in getattr(runner, "buses", {}).items()
                          if hasattr(bus, "set_bus_off")}
        return self

    def add(self, fault: Fault) -> Fault:
        """Arm one more fault (also while running: a start time in the past starts it now, for its
        whole duration)."""
        if not isinstance(fault, Fault):
            raise InputError(f"not a Fault: {fault!r}", field="fault", value=fault)
        check_fault(fault, self.spec)
        a = Armed(fault, len(self._armed))
        now = self._runner.t_s if self._runner is not None else self._t
        if a.t_start is not None and a.t_start < now:
            a.t_start = now  # armed late: it starts now, for its whole duration
        self._resolve(a)
        self._armed.append(a)
        self._by_fault.setdefault(fault, []).append(a)
        self._live[a.index] = a
        if a.t_start is not None:
            self._schedule(a.t_start, _START, a)
        elif fault.after_frames is not None:
            self._counting.append(a)  # indices grow: the list stays in index order
        if isinstance(a.kind, FreezeCounter) and a.kind.watches(a):
            self._watching.append(a)
        return fault

    def _resolve(self, a: Armed) -> None:
        f = a.fault
        if f.after_frames is not None:
            ids = frames_of(self.spec, f.count if f.count is not None else f.target, "count")
            a.count_ids = None if ids is None else frozenset(ids)
        a.kind.resolve(self, a)

    # -- what the kinds use -----------------------------------------------------------------------
    def plant_node(self, name: str) -> Any:
        """The plant's board of that spec node (None: not in the plant, e.g. the host)."""
        return self._nodes.get(name)

    def plant_node_names(self) -> list[str]:
        return list(self._nodes)

    def need_plant(self, f: Fault, hook: str) -> None:
        if self.plant is None or not callable(getattr(self.plant, hook, None)):
            raise InputError(f"{f.kind}:{f.target}: needs a plant with the fault hook {hook!r} "
                             "(FaultInjector(plant, ...) with a RobotPlant)", field="target", value=f.target)

    @property
    def counter_writer(self) -> CounterWriter:
        if self._counter_writer is None:
            self._counter_writer = CounterWriter(self.spec)
        return self._counter_writer

    def live(self) -> Iterable[Armed]:
        """The faults pending or active now, by index."""
        return self._live.values()

    def flag(self, key: tuple[str, Any], on: bool) -> bool:
        """Reference-count an on/off effect (overlapping faults of one kind); True if it is on."""
        n = self._refs.get(key, 0) + (1 if on else -1)
        self._refs[key] = max(n, 0)
        return n > 0

    def hold(self, due: float, sender: str, fr: Frame, *, ordered: bool = False) -> None:
        """Hold ``fr`` until ``due``; ``ordered``: later frames of its ID and sender wait behind it."""
        if ordered:
            key = (sender, fr.arbitration_id)
            if self._order.get(key, -math.inf) < due:
                self._order[key] = due
        self._seq += 1
        heapq.heappush(self._held, (due, self._seq, sender, fr))

    def frame_detail(self, a: Armed) -> str:
        f = a.fault
        spec = self.spec
        if a.ids is None:
            what = "every frame"
        else:
            names = [spec.by_id[i].name if i in spec.by_id else f"0x{i:03X}" for i in sorted(a.ids)]
            what = ", ".join(names) if len(names) <= 3 else f"{len(names)} frames"
        src = f" from {a.sender}" if a.sender else ""
        extra = a.kind.describe(a)
        if f.probability is not None and f.probability < 1:
            extra += f", p = {f.probability:g} (seed {f.seed or 0})"
        return f"{what}{src}{extra}"

    # -- queries --------------------------------------------------------------------------------
    @property
    def faults(self) -> list[Fault]:
        return [a.fault for a in self._armed]

    def active(self) -> list[Fault]:
        """The faults in effect now."""
        return [a.fault for a in self._live.values() if a.state == _ACTIVE]

    def affected(self, which: Fault | int) -> int:
        """How many frames a frame fault has acted on so far."""
        return sum(a.affected for a in self._select(which))

    def window(self, which: Fault | int) -> tuple[float | None, float | None]:
        """``(start, end)`` times of a fault from the log (None: not started / not ended)."""
        sel = self._select(which)
        starts = [a.logged_start for a in sel if a.logged_start is not None]
        ends = [a.logged_end for a in sel if a.logged_end is not None]
        return (min(starts) if starts else None), (min(ends) if ends else None)

    def _select(self, which: Fault | int | None) -> list[Armed]:
        if which is None:
            return list(self._armed)
        if is_int(which):
            return [self._armed[which]]  # type: ignore[index]
        return list(self._by_fault.get(which, ()))  # type: ignore[arg-type]

    # -- FrameFilter ----------------------------------------------------------------------------
    def next_wakeup_s(self) -> float:
        t = self._held[0][0] if self._held else math.inf
        nxt = self._next_transition()
        return nxt[0] if nxt is not None and nxt[0] < t else t

    def release(self, t_s: float) -> list[tuple[str, Frame]]:
        if t_s > self._t_release:
            self._t_release = t_s
        self._update(t_s)
        held = self._held
        if self._order and (not held or held[0][0] > t_s):
            # Forget the order constraints that have expired (nothing of theirs is held any more).
            self._order = {k: due for k, due in self._order.items() if due > t_s}
        if not held or held[0][0] > t_s:
            return []
        out = []
        while held and held[0][0] <= t_s:
            _, _, sender, frame = heapq.heappop(held)
            out.append((sender, frame))
        return out

    def process(self, t_s: float, sender: str, frames: list[Frame]) -> list[Frame]:
        if t_s > self._t_release:
            # A runner that calls process before release at this time (realtime: frames read from
            # the bus): apply what is due first. The lockstep runner always releases first.
            self._update(t_s)
        if not (self._hot or self._counting or self._watching or self._order):
            return frames
        out: list[Frame] = []
        for fr in frames:
            for a in self._watching:
                if a.matches(sender, fr):
                    c = self.counter_writer.counter(fr)
                    if c is not None:
                        a.last_counter[fr.arbitration_id] = c
            items = [fr]
            for a in list(self._hot):
                if a.state != _ACTIVE or not a.matches(sender, fr) or not items:
                    continue
                if not a.hit():
                    continue
                fn = a.frame_fn
                assert fn is not None
                new: list[Frame] = []
                for it in items:
                    new += fn(t_s, sender, it)
                items = new
                a.affected += 1
                if a.fault.frames is not None and a.affected >= a.fault.frames:
                    self._end(a, t_s, "after " + _plural(a.affected, "frame"))
            if self._order and items:
                items = self._keep_order(t_s, sender, items)
            out += items
            if self._counting:
                for a in list(self._counting):
                    ids = a.count_ids
                    if ids is None or fr.arbitration_id in ids:
                        a.seen += 1
                        if a.seen >= a.fault.after_frames:  # type: ignore[operator]
                            self._counting.remove(a)
                            a.t_start = t_s
                            a.why = f"{_plural(a.seen, 'frame')} of {a.fault.count or a.fault.target} seen"
                            if a.frame_fn is not None:
                                self._start(a, t_s, a.why)  # from the next frame on
                            else:
                                # A node or physics fault starts in release() at this same time:
                                # next_wakeup_s() is now t_s, so the runner comes back for it and
                                # re-reads the endpoints' timers.
                                self._schedule(t_s, _START, a)
        return out

    # -- clearing -------------------------------------------------------------------------------
    def clear(self, which: Fault | int | None = None, *, t_s: float | None = None) -> None:
        """End the active faults (all, or those equal to ``which`` / at that index) now, and cancel
        them if they have not started. ``t_s`` defaults to the runner's (or the last seen) time."""
        if t_s is None:
            t_s = self._runner.t_s if self._runner is not None else self._t
        for a in list(self._live.values()) if which is None else self._select(which):
            if a.state == _ACTIVE:
                self._end(a, t_s, "cleared")
            elif a.state == _PENDING:
                a.state = _DONE
                self._retire(a)

    # -- the schedule -----------------------------------------------------------------------------
    def _schedule(self, t: float, phase: int, a: Armed) -> None:
        heapq.heappush(self._agenda, (t, phase, a.index))

    def _next_transition(self) -> tuple[float, int, Armed] | None:
        """The agenda's first valid entry (stale ones, of faults that moved on, are dropped)."""
        agenda, armed = self._agenda, self._armed
        while agenda:
            t, phase, i = agenda[0]
            a = armed[i]
            if phase == _END:
                if a.state == _ACTIVE and a.t_end == t:
                    return t, phase, a
            elif a.state == _PENDING and a.t_start == t:
                return t, phase, a
            heapq.heappop(agenda)
        return None

    def _update(self, t_s: float) -> None:
        if t_s > self._t:
            self._t = t_s
        if self._busy:
            return
        self._busy = True
        try:
            while True:
                nxt = self._next_transition()
                if nxt is None or nxt[0] > t_s:
                    return
                heapq.heappop(self._agenda)
                _, phase, a = nxt
                if phase == _END:
                    self._end(a, t_s, f"after {a.fault.duration_s:g} s")
                else:
                    self._start(a, t_s, a.why)
        finally:
            self._busy = False

    def _start(self, a: Armed, t_s: float, why: str) -> None:
        f = a.fault
        a.state = _ACTIVE
        if a in self._watching:
            self._watching.remove(a)
        # The window is [scheduled start, + duration): a runner that comes late (realtime) does
        # not stretch it; a start by frame count is scheduled at that frame.
        scheduled = a.t_start if a.t_start is not None else t_s
        a.t_start = t_s
        if f.duration_s is not None:
            a.t_end = scheduled + f.duration_s
            self._schedule(a.t_end, _END, a)
        detail = a.kind.apply(self, a, t_s)
        if a.frame_fn is not None:
            bisect.insort(self._hot, a, key=_index)
        self._log(t_s, a, "start", "; ".join(x for x in (detail, why) if x))
        if a.kind.instantaneous:
            self._end(a, t_s, "instantaneous")

    def _end(self, a: Armed, t_s: float, why: str) -> None:
        if a.state != _ACTIVE:
            return
        a.state = _DONE
        a.kind.unapply(self, a, t_s)
        self._retire(a)
        detail = ""
        if a.frame_fn is not None and not (a.fault.frames is not None and a.affected >= a.fault.frames):
            detail = _plural(a.affected, "frame") + " affected"
        self._log(t_s, a, "end", "; ".join(x for x in (why, detail) if x))

    def _retire(self, a: Armed) -> None:
        """A finished (or cancelled) fault leaves every working set."""
        self._live.pop(a.index, None)
        for lst in (self._hot, self._counting, self._watching):
            if a in lst:
                lst.remove(a)

    def _log(self, t_s: float, a: Armed, phase: str, detail: str) -> None:
        ev = FaultEvent(t_s, a.fault.kind, a.fault.target, phase, detail, a.index)
        if phase == "start" and a.logged_start is None:
            a.logged_start = t_s
        elif phase == "end" and a.logged_end is None:
            a.logged_end = t_s
        self.events.append(ev)
        for fn in self.listeners:
            fn(ev)

    def _keep_order(self, t_s: float, sender: str, items: list[Frame]) -> list[Frame]:
        """A frame must not overtake delayed frames of its ID from its sender (CAN keeps one
        sender's frames of one ID in order): it waits behind them."""
        out = []
        for fr in items:
            key = (sender, fr.arbitration_id)
            due = self._order.get(key)
            if due is None:
                out.append(fr)
            elif due <= t_s:
                del self._order[key]
                out.append(fr)
            else:
                self.hold(due, sender, fr)
        return out
