"""The HIL rig in real time: the bridge core on a :class:`RealtimeRunner` over a python-can bus.

Two targets: ``with_plant()`` runs the emulated plant in the same process on its own runner and
its own ``virtual`` bus instance (frames really cross python-can), ``on_bus(interface, channel)``
runs the bridge alone against whatever is on that bus (real boards on the bench, or ``ammr plant``
in another process through python-can-remote).

The suites talk to ``rig.bridge`` and ``rig.world`` as in lockstep; here those are proxies that
run every access on the owning runner's loop thread (the endpoints are not thread-safe, by
design), and time is the wall clock: ``run_for`` sleeps.
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

import can

from ammr.bridge.core import BridgeOptions
from ammr.firmware_spec.spec import Spec
from ammr.hil_tests.rig import Rig, SeenFrame
from ammr.protocol.frame import Frame

__all__ = ["RealtimeRig", "LoopProxy"]

_channels = itertools.count()


class LoopProxy:
    """Attribute reads and method calls on ``target``, executed on ``runner``'s loop thread."""

    __slots__ = ("_target", "_runner")

    def __init__(self, target: Any, runner: Any) -> None:
        object.__setattr__(self, "_target", target)
        object.__setattr__(self, "_runner", runner)

    def __getattr__(self, name: str) -> Any:
        target, runner = self._target, self._runner
        value = runner.call(lambda: getattr(target, name))
        if callable(value) and not isinstance(value, type):
            return lambda *a, **k: runner.call(lambda: value(*a, **k))
        return value

    def __setattr__(self, name: str, value: Any) -> None:
        target = self._target
        self._runner.call(lambda: setattr(target, name, value))


class RealtimeRig(Rig):
    deterministic = False

    def __init__(self, spec: Spec | None, bus_factory, *, plant: Any = None, options: BridgeOptions | None = None,
                 sniffer_bus: can.BusABC | None = None) -> None:
        super().__init__(spec, options=options)
        from ammr.plant_models.runners.realtime import RealtimeRunner

        channel = self.spec.nodes["host"].buses[0]
        self.runner = RealtimeRunner([self.core], {channel: bus_factory}, switch_interval_s=0.0005,
                                     name="hil-bridge")
        self.plant = plant
        self._plant_runner = None
        self.has_truth = plant is not None
        self.has_faults = False
        self._sniffer = sniffer_bus
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._seen_callbacks: list[Any] = []
        self.bridge = LoopProxy(self.core, self.runner)  # type: ignore[assignment]

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def with_plant(cls, spec: Spec | None = None, *, seed: int = 0, options: BridgeOptions | None = None,
                   plant_kwargs: dict[str, Any] | None = None) -> "RealtimeRig":
        from ammr.firmware_spec import default_spec
        from ammr.plant_models.plant import RobotPlant
        from ammr.plant_models.runners.realtime import RealtimeRunner

        spec = spec or default_spec()
        name = f"ammr-hil-{next(_channels)}-{id(spec):x}"
        channel = spec.nodes["host"].buses[0]
        plant = RobotPlant(spec, seed=seed, **(plant_kwargs or {}))
        rig = cls(spec, lambda: can.Bus(interface="virtual", channel=name), plant=plant, options=options,
                  sniffer_bus=can.Bus(interface="virtual", channel=name))
        rig._plant_runner = RealtimeRunner(plant.nodes, {channel: lambda: can.Bus(interface="virtual", channel=name)},
                                           advance=plant.advance, name="hil-plant")
        rig._start()
        return rig

    @classmethod
    def on_bus(cls, interface: str, channel: str, spec: Spec | None = None, *, options: BridgeOptions | None = None,
               **_: Any) -> "RealtimeRig":
        from ammr.plant_models.runners.canbus import bus_factory, open_bus, resolve_bus_config

        config = resolve_bus_config(interface, channel)
        rig = cls(spec, bus_factory(config), options=options, sniffer_bus=open_bus(config))
        rig._start()
        return rig

    def _start(self) -> None:
        if self._plant_runner is not None:
            self._plant_runner.start()
        self.runner.start()
        if self._sniffer is not None:
            th = threading.Thread(target=self._sniff, name="hil-sniffer", daemon=True)
            th.start()
            self._threads.append(th)

    def _sniff(self) -> None:
        bus = self._sniffer
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.05)
            except Exception:  # a bench bus that went away: the suite will fail on its own terms
                time.sleep(0.05)
                continue
            if msg is None or msg.is_extended_id or msg.is_error_frame:
                continue
            t = self.runner.t_s
            seen = SeenFrame(t, "?", Frame(msg.arbitration_id, bytes(msg.data), t, "can0"))
            self.frames.append(seen)
            for cb in self._seen_callbacks:
                cb(seen)

    # -- Rig ------------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.runner.t_s

    @property
    def world(self) -> Any:
        if self.plant is None:
            raise AttributeError("no ground truth: the rig runs against real boards")
        return LoopProxy(self.plant.world, self._plant_runner)

    def run_for(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s)

    def true_joint_positions(self) -> list[float]:
        if self.plant is None:
            raise AttributeError("no ground truth: the rig runs against real boards")
        joints = self.plant.arm.joints
        return self._plant_runner.call(lambda: list(joints.q))

    def on_frame_seen(self, callback) -> None:
        """See :meth:`Rig.on_frame_seen`; here on the sniffer thread (no sniffer: no frames)."""
        self._seen_callbacks.append(callback)

    def wake_lateness_p99_s(self) -> float | None:
        late = self.runner.stats.wake_late_p99_s
        return None if late != late else late  # NaN before the first wakeup

    def command(self, fn, *args: Any, **kwargs: Any) -> Any:
        runner = self.runner
        return runner.call(lambda: fn(*args, t_s=runner.t_s, **kwargs))

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        try:
            self.runner.call(lambda: self.core.disable(t_s=self.runner.t_s))
            time.sleep(0.05)
        except Exception:
            pass
        self.runner.stop()
        if self._plant_runner is not None:
            self._plant_runner.stop()
        if self._sniffer is not None:
            self._sniffer.shutdown()
