"""The HIL rig in real time: the very :class:`~ammr.bridge.runtime.Bridge` that ``ammr bridge``
runs (its runner, transports, fan-out, GC freeze, switch interval and shutdown) over a python-can
bus.

Targets:

- ``with_plant()``: the emulated plant in this process on its own runner and its own ``virtual``
  bus instance (frames really cross python-can); ground truth is the plant object.
- ``on_bus(interface, channel)``: the bridge alone against whatever is on that bus: real boards
  on the bench (no ground truth, no faults), or -- ``plant="process"`` -- ``ammr plant`` started
  as a separate process on the same bus with its control channel
  (:mod:`ammr.plant_models.control`), through which the suites read the ground truth
  and inject faults (times shifted from the bridge's clock to the plant's: both count from their
  own start on the same CLOCK_MONOTONIC).

The suites talk to ``rig.bridge`` as in lockstep: here it is the bridge's
:class:`~ammr.bridge.runtime.CoreFacade` (BridgeCore's API, run on the loop thread); ``rig.core``
is the core itself (only for code that runs on the loop), ``rig.runtime`` the Bridge. Time is the
wall clock: ``run_for`` sleeps.
"""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import sys
import threading
import time
from typing import Any

import can

from ammr.bridge.core import BridgeOptions
from ammr.firmware_spec.spec import Spec
from ammr.hil_tests.rig import Rig, SeenFrame
from ammr.protocol.frame import Frame

__all__ = ["RealtimeRig", "LoopProxy", "PlantProcess"]

_channels = itertools.count()


class LoopProxy:
    """Attribute reads and method calls on ``target``, executed on ``runner``'s loop thread (the
    in-process plant's world: its endpoints are not thread-safe, by design)."""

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


class PlantProcess:
    """``ammr plant`` as a child process on a python-can bus, with its control channel."""

    def __init__(self, interface: str, channel: str, *, seed: int = 0, extra: tuple[str, ...] = (),
                 timeout_s: float = 30.0) -> None:
        from ammr.plant_models.control import RemotePlant

        cmd = [sys.executable, "-m", "ammr", "plant", "--interface", interface, "--channel", channel, "--seed",
               str(seed), "--control", "127.0.0.1:0", "--status", "off", *extra]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        address = None
        deadline = time.monotonic() + timeout_s
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line.rstrip())
            m = re.search(r"control on (\S+)", line)
            if m:
                address = m.group(1)
            if line.startswith("ammr plant: running"):
                break
        if address is None:
            self.close()
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise RuntimeError(f"ammr plant did not start: {' | '.join(self.lines)} {err[-2000:]}")
        self._drain = threading.Thread(target=self._drain_output, daemon=True, name="hil-plant-output")
        self._drain.start()
        self.control = RemotePlant(address)
        self.pid = self.proc.pid

    def _drain_output(self) -> None:
        for line in self.proc.stdout:   # type: ignore[union-attr]
            self.lines.append(line.rstrip())

    def close(self) -> None:
        ctl = getattr(self, "control", None)
        if ctl is not None:
            ctl.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


class RealtimeRig(Rig):
    deterministic = False

    def __init__(self, spec: Spec | None, buses: Any, *, plant: Any = None, plant_process: PlantProcess | None = None,
                 options: BridgeOptions | None = None, sniffer_bus: can.BusABC | None = None,
                 plant_runner: Any = None, **bridge_kwargs: Any) -> None:
        from ammr.bridge.runtime import Bridge

        super().__init__(spec, options=options)
        self.runtime = Bridge(buses, spec=self.spec, options=options, name="hil-bridge", **bridge_kwargs)
        self.core = self.runtime.core
        self.bridge = self.runtime.core_facade()  # type: ignore[assignment]
        self.runner = self.runtime.runner
        self.plant = plant
        self._plant_runner = plant_runner
        self._plant_process = plant_process
        self.has_truth = plant is not None or plant_process is not None
        self.has_faults = plant_process is not None
        self._sniffer = sniffer_bus
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._seen_callbacks: list[Any] = []
        self._clock_shift_s = 0.0

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def with_plant(cls, spec: Spec | None = None, *, seed: int = 0, options: BridgeOptions | None = None,
                   plant_kwargs: dict[str, Any] | None = None) -> "RealtimeRig":
        from ammr.firmware_spec import default_spec
        from ammr.plant_models.plant import RobotPlant
        from ammr.runtime.realtime import RealtimeRunner

        spec = spec or default_spec()
        name = f"ammr-hil-{next(_channels)}-{id(spec):x}"
        channel = spec.nodes["host"].buses[0]
        plant = RobotPlant(spec, seed=seed, **(plant_kwargs or {}))
        prun = RealtimeRunner(plant.nodes, {channel: lambda: can.Bus(interface="virtual", channel=name)},
                              advance=plant.advance, name="hil-plant")
        rig = cls(spec, lambda: can.Bus(interface="virtual", channel=name), plant=plant, options=options,
                  sniffer_bus=can.Bus(interface="virtual", channel=name), plant_runner=prun)
        rig._start()
        return rig

    @classmethod
    def on_bus(cls, interface: str, channel: str, spec: Spec | None = None, *, options: BridgeOptions | None = None,
               plant: str | None = None, seed: int = 0, kernel_arm_set: bool = True, **_: Any) -> "RealtimeRig":
        from ammr.runtime.canbus import resolve_bus_config
        from ammr.runtime.transports import open_can_bus

        config = resolve_bus_config(interface, channel)
        proc = PlantProcess(interface, channel, seed=seed) if plant == "process" else None
        try:
            rig = cls(spec, config, options=options, sniffer_bus=open_can_bus(config), plant_process=proc,
                      kernel_arm_set=kernel_arm_set)
        except BaseException:
            if proc is not None:
                proc.close()
            raise
        rig._start()
        return rig

    def _start(self) -> None:
        if self._plant_runner is not None:
            self._plant_runner.start()
        self.runtime.start()
        if self._plant_process is not None:
            # Both runners count from their own start on the same CLOCK_MONOTONIC (one kernel).
            t_plant, mono = self._plant_process.control.clock()
            self._clock_shift_s = t_plant - (self.runner.t_s - (time.monotonic() - mono))
        if self._sniffer is not None:
            th = threading.Thread(target=self._sniff, name="hil-sniffer", daemon=True)
            th.start()
            self._threads.append(th)

    def _sniff(self) -> None:
        from ammr.runtime.canbus import receive_burst

        bus = self._sniffer
        if receive_burst(bus, 0) is not None:
            return self._sniff_batched(bus)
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

    #: How often the SocketCAN sniffer reads what the kernel queued for it (seconds).
    SNIFF_INTERVAL_S = 0.01

    def _sniff_batched(self, bus: can.BusABC) -> None:
        """The sniffer on SocketCAN: every ``SNIFF_INTERVAL_S`` all queued frames in one ``recvmmsg``,
        each stamped with the kernel's receive time converted to the rig's clock.

        Why: a listener that wakes for every frame is a second thread taking the GIL from the
        bridge's loop ~2,200 times a second, and a thread switch per wakeup -- in the project's
        user-mode kernel (one CPU, ~0.5 ms per thread round trip) more than the CPU has. The
        kernel's stamp is the frame's time on the bus however late it is read, so the frames' times
        (what the suites assert on) are not the sniffer's latency; what a wait for a frame sees is
        at most one interval late."""
        import socket

        from ammr.runtime.canbus import receive_burst

        # Room for a second of the bus (2,200 frames/s, ~1 KiB of kernel memory each) should the
        # sniffer be held up: a frame dropped by a full queue would look like one the bus never had.
        for opt in (33, socket.SO_RCVBUF):   # SO_RCVBUFFORCE (root: past rmem_max), else what is allowed
            try:
                bus.socket.setsockopt(socket.SOL_SOCKET, opt, 4 << 20)
                break
            except OSError:
                continue
        while not self._stop.wait(self.SNIFF_INTERVAL_S):
            try:
                got = receive_burst(bus)
            except Exception:  # a bench bus that went away: the suite will fail on its own terms
                continue
            if not got:
                continue
            # CLOCK_REALTIME -> the rig's clock: bracketed reads, as the runner's own stamps (one
            # unbracketed pair, preempted in between, put whole bursts ~5 ms off in the user-mode kernel)
            shift = self.runner.realtime_shift_s()
            t_now = self.runner.t_s
            for m in got:
                if m.is_extended_id or m.is_error_frame or m.is_remote_frame:
                    continue
                t = m.timestamp + shift if m.timestamp is not None else t_now
                if t > t_now:            # arrived after that read: now is later (never a stamp from the future)
                    t_now = self.runner.t_s
                    t = min(t, t_now)
                seen = SeenFrame(t, "?", Frame(m.arbitration_id, m.data, t, "can0"))
                self.frames.append(seen)
                for cb in self._seen_callbacks:
                    cb(seen)

    # -- Rig ------------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.runner.t_s

    @property
    def world(self) -> Any:
        if self._plant_process is not None:
            return self._plant_process.control.world
        if self.plant is None:
            raise AttributeError("no ground truth: the rig runs against real boards")
        return LoopProxy(self.plant.world, self._plant_runner)

    def run_for(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s)

    def true_joint_positions(self) -> list[float]:
        if self._plant_process is not None:
            return list(self._plant_process.control.get("arm.joints.q"))
        if self.plant is None:
            raise AttributeError("no ground truth: the rig runs against real boards")
        joints = self.plant.arm.joints
        return self._plant_runner.call(lambda: list(joints.q))

    def inject(self, *faults: str) -> Any:
        """Faults (CLI strings, times on the bridge's clock) into the plant process."""
        if self._plant_process is None:
            raise AttributeError("no fault injection: the rig runs against real boards")
        return [self._plant_process.control.inject(f, self._clock_shift_s) for f in faults]

    def on_frame_seen(self, callback) -> None:
        """See :meth:`Rig.on_frame_seen`; here on the sniffer thread (no sniffer: no frames)."""
        self._seen_callbacks.append(callback)

    def wake_lateness_p99_s(self) -> float | None:
        late = self.runner.stats.wake_late_p99_s
        return None if late != late else late  # NaN before the first wakeup

    def wake_lateness_max_s(self) -> float | None:
        late = self.runner.stats.wake_late_max_s
        return None if late != late else late

    def kernel_spoiled_sets(self) -> int:
        return sum(b.kernel_spoiled_sets for b in self.runner.stats.buses.values())

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        try:
            self.runtime.stop()
        finally:
            if self._plant_runner is not None:
                self._plant_runner.stop()
            if self._plant_process is not None:
                self._plant_process.close()
            if self._sniffer is not None:
                self._sniffer.shutdown()
