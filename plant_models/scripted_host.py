"""A minimal host for exercising the plant without the bridge: heartbeat, mode requests, and
command streams from functions of time. Tests, benchmarks and the fault scenarios use it; the
robot runs the bridge core instead.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from typing import Any

from ammr.clock import Ticker
from ammr.errors import ProtocolError
from ammr.firmware_spec.spec import Spec
from ammr.plant_models.firmware.base import signal_modulus
from ammr.protocol.codec import Codec
from ammr.protocol.frame import Frame
from ammr.protocol.messages import (
    ArmSync,
    EStop,
    EstopSource,
    FaultClear,
    Heartbeat,
    JointCommand,
    ModeRequest,
    NodeState,
    RequestedMode,
    TargetNode,
    WheelCommand,
)

__all__ = ["ScriptedHost"]

WheelFn = Callable[[float], tuple[float, float, float, float]]
JointFn = Callable[[float], tuple[float, ...]]


class ScriptedHost:
    """An :class:`~ammr.protocol.frame.Endpoint` named "host".

    ``wheels(t) -> 4 speeds`` (in ``robot.toml`` wheel_order, put on the signals that name them) and ``joints(t) -> 6 positions`` give the command streams (None:
    not sent). ``send(msg)`` queues a one-off frame (an event frame, or a hand-made one).
    ``received`` maps a message type to its last decoded message; ``rx_log`` keeps every
    ``(t_s, message)`` when ``keep_log`` is set; ``rx_errors`` counts frames that did not decode.
    """

    name = "host"

    def __init__(self, spec: Spec, *, wheels: WheelFn | None = None, joints: JointFn | None = None,
                 heartbeat: bool = True, keep_log: bool = False, t0_s: float = 0.0) -> None:
        self.spec = spec
        self.channels = spec.nodes["host"].buses
        self.codec = Codec(spec)
        self.wheels = wheels
        self._wheel_args = operator.itemgetter(*spec.wheel_positions("WheelCommand"))
        self.joints = joints
        self.heartbeat = heartbeat
        self.keep_log = keep_log
        self.received: dict[type, Any] = {}
        self.rx_log: list[tuple[float, Any]] = []
        self.rx_errors = 0
        self._outbox: list[Frame] = []
        self._hb_period = spec.frame("Heartbeat_Host").period_s
        self._wheel_period = spec.frame("WheelCommand").period_s
        self._arm_period = spec.frame("ArmSync").period_s
        self._ticks = {"hb": Ticker(self._hb_period, t0_s), "wheel": Ticker(self._wheel_period, t0_s),
                       "arm": Ticker(self._arm_period, t0_s)}
        self._set_id = 0
        sid = spec.frame("JointCommand_1").signal("set_id")
        self._set_id_modulus = signal_modulus(sid)                            # the DBC's set_id range (16)
        self._clear_mask_all = spec.frame("FaultClear").signal("clear_mask").raw_max
        self.t0_s = t0_s

    # -- one-off frames -------------------------------------------------------------------------
    def send(self, msg: Any, *, counter: int | None = None) -> None:
        if counter is None and isinstance(msg, JointCommand):
            counter = self._set_counter()
        arb, data = self.codec.encode(msg, counter=counter)
        for ch in self.channels:
            self._outbox.append(Frame(arb, data, 0.0, ch))

    def _set_counter(self) -> int:
        """The alive counter of the set being built: the next ArmSync's (behaviour.toml
        [frames.ArmSync]: the JointCommands of a set carry their sync's counter)."""
        return self.codec.tx_counters["ArmSync"][0]

    def send_raw(self, arbitration_id: int, data: bytes) -> None:
        for ch in self.channels:
            self._outbox.append(Frame(arbitration_id, bytes(data), 0.0, ch))

    def enable(self, target: TargetNode = TargetNode.ALL) -> None:
        self.send(ModeRequest(target, RequestedMode.ENABLE))

    def disable(self, target: TargetNode = TargetNode.ALL) -> None:
        self.send(ModeRequest(target, RequestedMode.DISABLE))

    def estop(self) -> None:
        self.send(EStop(1, EstopSource.HOST_API))

    def release_estop(self, target: TargetNode = TargetNode.ALL) -> None:
        self.send(FaultClear(target, 1, 0))

    def clear_faults(self, mask: int | None = None, target: TargetNode = TargetNode.ALL) -> None:
        """FaultClear of ``mask`` (default: every bit of the DBC's clear_mask)."""
        self.send(FaultClear(target, 0, self._clear_mask_all if mask is None else mask))

    # -- Endpoint -------------------------------------------------------------------------------
    def next_wakeup_s(self) -> float:
        if self._outbox:
            return -math.inf
        t = math.inf
        tk = self._ticks
        if self.heartbeat:
            t = tk["hb"].due_s
        if self.wheels is not None:
            t = min(t, tk["wheel"].due_s)
        if self.joints is not None:
            t = min(t, tk["arm"].due_s)
        return t

    def poll(self, t_s: float) -> list[Frame]:
        out = [f._replace(timestamp_s=t_s) for f in self._outbox]
        self._outbox.clear()
        tk = self._ticks
        if self.heartbeat and tk["hb"].due_s <= t_s:
            arb, data = self.codec.encode(Heartbeat(0, NodeState.OPERATIONAL, round(t_s - self.t0_s, 3), 0, 0))
            out += [Frame(arb, data, t_s, ch) for ch in self.channels]
            tk["hb"].fire(t_s)
        if self.wheels is not None and tk["wheel"].due_s <= t_s:
            arb, data = self.codec.encode(WheelCommand(*self._wheel_args(self.wheels(t_s))))
            out.append(Frame(arb, data, t_s, self._bus_of(arb)))
            tk["wheel"].fire(t_s)
        if self.joints is not None and tk["arm"].due_s <= t_s:
            q = self.joints(t_s)
            self._set_id = (self._set_id + 1) % self._set_id_modulus
            set_ctr = self._set_counter()
            for j, qj in enumerate(q, start=1):
                arb, data = self.codec.encode(JointCommand(j, self._set_id, qj, 0.0), counter=set_ctr)
                out.append(Frame(arb, data, t_s, self._bus_of(arb)))
            arb, data = self.codec.encode(ArmSync(self._set_id, (1 << len(q)) - 1))
            out.append(Frame(arb, data, t_s, self._bus_of(arb)))
            tk["arm"].fire(t_s)
        return out

    def on_frame(self, frame: Frame) -> None:
        try:
            msg = self.codec.decode(frame.arbitration_id, frame.data, frame.timestamp_s)
        except ProtocolError:
            self.rx_errors += 1
            return
        self.received[msg.__class__] = msg
        if self.keep_log:
            self.rx_log.append((frame.timestamp_s, msg))

    def _bus_of(self, arb: int) -> str:
        return self.spec.by_id[arb].bus[0]
