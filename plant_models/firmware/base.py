"""What every emulated STM32 board does: node state machine, heartbeat, E2E-checked reception of
host frames, host-heartbeat monitoring, e-stop latch, fault bits and periodic transmission.

A :class:`FirmwareNode` is a sans-IO :class:`~ammr.protocol.frame.Endpoint`. Board models
(wheel, arm, sensor) subclass it and add their commands, physics and feedback frames. Every
number comes from the spec; comments cite the entry (``behaviour.toml [nodes.wheel]`` ...).

The node state machine is a table (as in h11): an event not allowed in the current state is a
*remote* error — the host asked for something the firmware refuses — so it is counted in
``ignored_requests`` and changes nothing, exactly as a board would do.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ammr.clock import Ticker
from ammr.errors import CrcError, E2EError, ProtocolError
from ammr.firmware_spec.spec import FrameSpec, SignalSpec, Spec
from ammr.protocol.codec import Codec
from ammr.protocol.frame import Frame
from ammr.protocol.messages import EStop, FaultClear, Heartbeat, ModeRequest, NodeState, RequestedMode, TargetNode

__all__ = ["NodeState", "TRANSITIONS", "PeriodicTask", "FirmwareNode", "NodeEvent", "BoardRxCounters", "signal_modulus"]

S = NodeState
# (state, event) -> new state. Events: booted, enable, disable, host_lost, fatal, fault_clear.
# "reset" (brown-out) goes to BOOT from anywhere and is handled outside the table.
TRANSITIONS: dict[tuple[NodeState, str], NodeState] = {
    (S.BOOT, "booted"): S.PRE_OPERATIONAL,
    (S.PRE_OPERATIONAL, "enable"): S.OPERATIONAL,
    (S.OPERATIONAL, "enable"): S.OPERATIONAL,
    (S.OPERATIONAL, "disable"): S.PRE_OPERATIONAL,
    (S.PRE_OPERATIONAL, "disable"): S.PRE_OPERATIONAL,
    (S.OPERATIONAL, "host_lost"): S.PRE_OPERATIONAL,
    (S.PRE_OPERATIONAL, "host_lost"): S.PRE_OPERATIONAL,
    (S.PRE_OPERATIONAL, "fatal"): S.FAULT,
    (S.OPERATIONAL, "fatal"): S.FAULT,
    (S.FAULT, "fatal"): S.FAULT,
    (S.FAULT, "fault_clear"): S.PRE_OPERATIONAL,
    (S.FAULT, "disable"): S.FAULT,
}


def signal_modulus(sig: SignalSpec) -> int:
    """How many raw values a signal has: a wrapping counter in it wraps there (8 bits: 256)."""
    return sig.raw_max - sig.raw_min + 1


class PeriodicTask(Ticker):
    """A periodic job on the shared schedule (:class:`~ammr.clock.Ticker`: due at
    ``phase_s + k * period_s``, no drift), run by :meth:`FirmwareNode.poll`."""

    __slots__ = ("name", "run")

    def __init__(self, name: str, period_s: float, run: Callable[[float], list[Frame]], phase_s: float = 0.0) -> None:
        super().__init__(period_s, phase_s)
        self.name = name
        self.run = run


@dataclass(frozen=True, slots=True)
class NodeEvent:
    """Something a node did that tests and the live status want to see (state changes, faults,
    rejected commands). ``t_s`` is the node's time."""

    t_s: float
    node: str
    kind: str
    detail: str = ""


@dataclass
class BoardRxCounters:
    """What a board counted on reception (the bridge's own counters are :class:`ammr.bridge.state.RxCounters`)."""

    frames: int = 0
    e2e_crc_errors: int = 0
    e2e_seq_errors: int = 0
    decode_errors: int = 0
    ignored_requests: int = 0


class FirmwareNode:
    """Base of the emulated boards. ``name`` is the spec node key ("wheel", "arm", "sensor")."""

    #: How many events a node keeps (newest); see ``events`` / ``events_dropped``.
    max_events = 4096

    def __init__(self, spec: Spec, name: str, *, t0_s: float = 0.0) -> None:
        self.spec = spec
        self.name = name
        self.node = spec.nodes[name]
        self.channels = self.node.buses
        self.rx = BoardRxCounters()
        # A ring: the newest max_events (a board's log, like its fixed RAM buffer); older ones are
        # counted in events_dropped. Unbounded, a soak grew by 16-25 MB per simulated hour.
        self.events: deque[NodeEvent] = deque(maxlen=self.max_events)
        self.events_dropped = 0
        self.faults = 0
        self.estop_latched = False
        self.can_tx_errors = 0
        self.can_rx_errors = 0
        self._err_counter_max = spec.frame(self.node.heartbeat).signal("can_tx_errors").raw_max
        # Fault-injection state, set through the fault hooks below (plant_models.faults).
        self.silenced = False
        self.frozen_counter: int | None = None
        self.deaf = False
        self._wake: float | None = None
        self._heartbeat_frame = spec.frame(self.node.heartbeat)
        up = self._heartbeat_frame.signal("uptime_s")
        self._uptime_wrap_s = (up.raw_max + 1) * up.scale
        self._host_heartbeat = spec.frame(spec.nodes["host"].heartbeat)
        self._accepts = frozenset(f.frame_id for f in spec.frames.values() if name in f.receivers)
        self._tasks: list[PeriodicTask] = []
        self._boot(t0_s)

    # -- lifecycle ----------------------------------------------------------------------------
    def _boot(self, t_s: float) -> None:
        self._wake = None
        self.state = S.BOOT
        self.boot_t_s = t_s
        self.faults = 0
        self.estop_latched = False
        self._host_seen_s: float | None = None
        self._host_lost = False
        self._last_refusal = ""
        self.codec = Codec(self.spec)  # counters restart, as after a real reset
        self._tasks = []
        hb = self._heartbeat_frame
        # behaviour.toml [frames.Heartbeat]: every node sends its heartbeat, also while booting.
        self.add_task(PeriodicTask("heartbeat", hb.period_s, self._send_heartbeat), t_s)
        self.on_boot(t_s)

    def reset(self, t_s: float) -> None:
        """Brown-out: the board reboots; state, faults, counters and E2E sequences restart."""
        self.log(t_s, "reset")
        self._boot(t_s)

    # -- fault hooks (the explicit interface plant_models.faults drives) -----------------------
    def set_silenced(self, silenced: bool) -> None:
        """The board runs but sends nothing (its transmitter is cut off)."""
        self.silenced = bool(silenced)

    def set_frozen_counter(self, counter: int | None) -> None:
        """The heartbeat's alive counter stays at ``counter`` (None: it counts again)."""
        self.frozen_counter = counter

    def set_deaf(self, deaf: bool) -> None:
        """The board ignores every frame it receives (an emulated bus-off controller)."""
        self.deaf = bool(deaf)

    def add_task(self, task: PeriodicTask, t_s: float) -> PeriodicTask:
        task.restart(t_s)
        self._tasks.append(task)
        self._wake = None
        return task

    def add_periodic_frame(self, frame: FrameSpec | str, build: Callable[[float], list[Any] | Any], t_s: float,
                           offset_s: float = 0.0) -> PeriodicTask:
        """A periodic task that encodes what ``build(t_s)`` returns (a message or a list)."""
        fs = self.spec.frame(frame) if isinstance(frame, str) else frame

        def run(t: float) -> list[Frame]:
            out = build(t)
            msgs = out if isinstance(out, list) else [out]
            return [self.frame(m, t) for m in msgs]

        return self.add_task(PeriodicTask(fs.name, fs.period_s, run), t_s + offset_s)

    # -- Endpoint API ------------------------------------------------------------------------
    def next_wakeup_s(self) -> float:
        # Cached: it only changes when the node runs (poll, an accepted frame, a reset); the
        # runner asks after every frame on the bus, most of which this board filters out.
        w = self._wake
        if w is None:
            due = math.inf
            for task in self._tasks:
                if task.enabled:
                    d = task.phase_s + task.k * task.period_s
                    if d < due:
                        due = d
            w = self._wake = min(due, self.next_timer_s())
        return w

    def invalidate_wakeup(self) -> None:
        """Forget the cached wakeup (call after changing the node's timers from outside)."""
        self._wake = None

    def poll(self, t_s: float) -> list[Frame]:
        self._wake = None
        self.on_time(t_s)
        out: list[Frame] = []
        for task in self._tasks:
            if not task.enabled:
                continue
            if task.due_s <= t_s:
                frames = task.run(t_s)
                task.fire(t_s)  # catch up without bursts: the next due time is the first one after t_s
                if not self.silenced:
                    out.extend(frames)
        return out

    def on_frame(self, frame: Frame) -> None:
        fid = frame.arbitration_id
        if fid not in self._accepts or self.deaf:  # the acceptance filter: not for this board
            return
        t = frame.timestamp_s
        self._wake = None
        self.on_time(t)
        self.rx.frames += 1
        try:
            msg = self.codec.decode(fid, frame.data, t)
        except E2EError as exc:
            if isinstance(exc, CrcError):
                self.rx.e2e_crc_errors += 1
            else:
                self.rx.e2e_seq_errors += 1
            self.log(t, "e2e_reject", str(exc))
            return
        except ProtocolError as exc:  # DLC, enum value, DBC range (behaviour.toml "Receiving")
            self.rx.decode_errors += 1
            self.log(t, "decode_error", str(exc))
            return
        self.handle(msg, t)

    # -- common host frames -------------------------------------------------------------------
    def handle(self, msg: Any, t_s: float) -> None:
        """Dispatch a decoded, E2E-accepted frame. Subclasses handle their commands first."""
        cls = msg.__class__
        if cls is Heartbeat:
            if msg.node == self.spec.nodes["host"].node_id:
                self._host_seen_s = t_s
                if self._host_lost:
                    self._host_lost = False
                    self.log(t_s, "host_back")
        elif cls is ModeRequest:
            if self._addressed(msg.target_node):
                self.on_mode_request(msg.requested_mode, t_s)
        elif cls is FaultClear:
            if self._addressed(msg.target_node):
                self.on_fault_clear(msg.clear_estop, msg.clear_mask, t_s)
        elif cls is EStop:
            if msg.engage:
                self.engage_estop(t_s, f"source {msg.estop_source.name.lower()}")

    def _addressed(self, target: int) -> bool:
        return int(target) in (self.node.node_id, int(TargetNode.ALL))

    def on_mode_request(self, mode: RequestedMode, t_s: float) -> None:
        if mode == RequestedMode.ENABLE:
            # behaviour.toml [estop] latched: no enable while the e-stop is latched.
            if self.estop_latched:
                self.refuse(t_s, "enable refused: e-stop latched")
                return
            self.transition("enable", t_s)
        else:
            self.transition("disable", t_s)

    def on_fault_clear(self, clear_estop: int, mask: int, t_s: float) -> None:
        if clear_estop and self.estop_latched:
            # behaviour.toml [estop] release_requires_disabled / after_release.
            if self.spec.estop.release_requires_disabled and self.state == S.OPERATIONAL:
                self.refuse(t_s, "e-stop release refused: node not disabled")
            else:
                self.estop_latched = False
                self.clear_fault_bits(self.fault_mask("estop"), t_s)
                self.log(t_s, "estop_released")
                self.on_estop_released(t_s)
        if mask:
            self.clear_fault_bits(mask & ~self.fault_mask("estop") & ~self.active_fault_mask(t_s), t_s)
            if self.state == S.FAULT and not (self.faults & self.fatal_mask()):
                self.transition("fault_clear", t_s)

    def engage_estop(self, t_s: float, why: str) -> None:
        if not self.estop_latched:
            self.estop_latched = True
            self.set_fault("estop", t_s)
            self.log(t_s, "estop", why)
            self.on_estop(t_s)

    # -- state machine and faults ---------------------------------------------------------------
    def transition(self, event: str, t_s: float) -> bool:
        new = TRANSITIONS.get((self.state, event))
        if new is None:
            self.refuse(t_s, f"{event} not allowed in state {self.state.name.lower()}")
            return False
        old, self.state = self.state, new
        if old != new:
            self.log(t_s, "state", f"{old.name.lower()} -> {new.name.lower()} ({event})")
            self.on_state_change(old, new, t_s)
        return True

    def refuse(self, t_s: float, why: str) -> None:
        self.rx.ignored_requests += 1
        if why != self._last_refusal:  # a stream of refused commands is logged once, counted always
            self._last_refusal = why
            self.log(t_s, "refused", why)

    def fault_group(self) -> str:
        return self.name

    def fault_mask(self, name: str) -> int:
        bits = self.spec.faults.get(self.fault_group(), {})
        return 1 << bits[name] if name in bits else 0

    def fatal_mask(self) -> int:
        """Faults that put the node in FAULT (subclasses name theirs)."""
        return 0

    def active_fault_mask(self, t_s: float) -> int:
        """Faults whose cause is still present: a fault clear cannot clear them."""
        return 0

    def set_fault(self, name: str, t_s: float) -> None:
        mask = self.fault_mask(name)
        if mask and not self.faults & mask:
            self.faults |= mask
            self.log(t_s, "fault", name)
            if mask & self.fatal_mask():
                self.transition("fatal", t_s)

    def clear_fault(self, name: str, t_s: float) -> None:
        self.clear_fault_bits(self.fault_mask(name), t_s)

    def clear_fault_bits(self, mask: int, t_s: float) -> None:
        if self.faults & mask:
            names = [n for n, b in self.spec.faults.get(self.fault_group(), {}).items() if mask & self.faults & (1 << b)]
            self.faults &= ~mask
            self.log(t_s, "fault_cleared", ",".join(names))

    def log(self, t_s: float, kind: str, detail: str = "") -> None:
        ev = self.events
        if len(ev) == ev.maxlen:
            self.events_dropped += 1
        ev.append(NodeEvent(t_s, self.name, kind, detail))

    # -- time -------------------------------------------------------------------------------
    def on_time(self, t_s: float) -> None:
        """Advance the node's own timers (boot, host-heartbeat monitor, watchdogs) to ``t_s``."""
        # Compare with the same sum next_timer_s() wakes at: t - boot >= boot_time can be False at
        # t == boot + boot_time in floating point, and the runner would poll that time forever.
        if self.state == S.BOOT and t_s >= self.boot_t_s + self.node.boot_time_s:
            # behaviour.toml [nodes.<name>] boot_time_s, auto_enable.
            self.transition("booted", self.boot_t_s + self.node.boot_time_s)
            if self.node.auto_enable:
                self.transition("enable", t_s)
        hb_timeout = self._host_heartbeat.timeout_s
        if (self._host_seen_s is not None and not self._host_lost and hb_timeout
                and t_s - self._host_seen_s > hb_timeout):
            # behaviour.toml [reactions.heartbeat_lost]: safe state, fault host_lost, re-enable needed.
            self._host_lost = True
            # behaviour.toml [frames] event frames: the host may have sent any number meanwhile,
            # so their sequences start afresh (the next one is INITIAL, never a stale-window reject).
            self.codec.reset_e2e([f.name for f in self.spec.frames.values()
                                  if f.has_e2e and f.period_s == 0 and f.frame_id in self._accepts])
            self.set_fault("host_lost", t_s)
            self.log(t_s, "host_lost", f"no host heartbeat for {t_s - self._host_seen_s:.3f} s")
            self.transition("host_lost", t_s)
            self.on_host_lost(t_s)

    def next_timer_s(self) -> float:
        """The next time :meth:`on_time` must run even if no frame arrives."""
        t = math.inf
        if self.state == S.BOOT:
            t = self.boot_t_s + self.node.boot_time_s
        if self._host_seen_s is not None and not self._host_lost and self._host_heartbeat.timeout_s:
            t = min(t, self._host_seen_s + self._host_heartbeat.timeout_s + 1e-9)
        return t

    def uptime_s(self, t_s: float) -> float:
        # The uptime wraps as the board's counter does: the signal's range (2^32 ms in the DBC).
        return (t_s - self.boot_t_s) % self._uptime_wrap_s

    # -- frames -----------------------------------------------------------------------------
    def frame(self, msg: Any, t_s: float) -> Frame:
        arb, data = self.codec.encode(msg)
        return Frame(arb, data, t_s, self.channels[0])

    def _send_heartbeat(self, t_s: float) -> list[Frame]:
        cap = self._err_counter_max        # the heartbeat's error counters saturate at their DBC maximum
        msg = Heartbeat(self.node.node_id, self.state, round(self.uptime_s(t_s), 3), min(self.can_tx_errors, cap),
                        min(self.can_rx_errors, cap))
        # Fault injection "freeze alive counter": the board keeps sending one counter value.
        arb, data = self.codec.encode(msg, counter=self.frozen_counter)
        return [Frame(arb, data, t_s, ch) for ch in self.channels]

    # -- hooks for the boards ------------------------------------------------------------------
    def on_boot(self, t_s: float) -> None:
        """Register the board's periodic frames (called at boot and after every reset)."""

    def on_state_change(self, old: NodeState, new: NodeState, t_s: float) -> None:
        pass

    def on_host_lost(self, t_s: float) -> None:
        pass

    def on_estop(self, t_s: float) -> None:
        pass

    def on_estop_released(self, t_s: float) -> None:
        pass
