"""The HIL rig: the bridge core against a target, with one vocabulary for every target.

A :class:`Rig` owns a :class:`~ammr.bridge.core.BridgeCore` and something on the other side of
the bus: the emulated plant in lockstep (simulated clock: fast, deterministic, with ground
truth and fault injection) or a bus in real time (the plant in-process on python-can's
``virtual`` interface, or real boards on the bench). Suites are written once against this
class; what a target cannot do (ground truth on real boards) is skipped with a reason.

Vocabulary (cantools' ``Tester`` is the model): ``run_for``, ``wait_for(predicate)``,
``expect(frame, where=..., timeout_s=...)``, ``command(fn, ...)`` (an API call at the rig's
time), ``frames`` (everything seen on the bus, with sender and time in lockstep).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ammr.bridge.core import BridgeCore, BridgeOptions
from ammr.firmware_spec import default_spec
from ammr.firmware_spec.spec import Spec
from ammr.protocol.codec import Codec
from ammr.protocol.frame import Frame
from ammr.protocol.messages import NodeState

__all__ = ["Rig", "LockstepRig", "SeenFrame", "RigTimeout"]


class RigTimeout(AssertionError):
    """A condition the suite waited for did not happen in time (an assertion failure)."""


@dataclass(frozen=True, slots=True)
class SeenFrame:
    """A frame on the bus: ``t_s`` end of frame, ``sender`` the port (lockstep) or "?"."""

    t_s: float
    sender: str
    frame: Frame

    @property
    def arbitration_id(self) -> int:
        return self.frame.arbitration_id


class Rig:
    """Common behaviour of every target; subclasses provide the clock and the transport."""

    has_truth = False       # ground truth (plant world) available
    has_faults = False      # fault injection available
    deterministic = False

    def __init__(self, spec: Spec | None = None, *, options: BridgeOptions | None = None) -> None:
        self.spec = spec or default_spec()
        self.bridge = BridgeCore(self.spec, options=options, t0_s=0.0)
        #: The BridgeCore itself. ``bridge`` is the same object in lockstep and a thread-safe proxy
        #: in real time; ``core`` is for code that already runs on the bridge's loop (endpoints).
        self.core = self.bridge
        self.frames: list[SeenFrame] = []
        self._decoder = Codec(self.spec)   # a passive listener's codec (E2E not enforced for it)

    # -- time -----------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        raise NotImplementedError

    def run_for(self, duration_s: float) -> None:
        raise NotImplementedError

    def run_until(self, t_s: float) -> None:
        self.run_for(max(0.0, t_s - self.t_s))

    def wait_for(self, predicate: Callable[[], Any], timeout_s: float, what: str = "condition",
                 step_s: float = 0.002) -> float:
        """Run until ``predicate()`` is truthy; return the time it became so. Raises
        :class:`RigTimeout` naming ``what`` after ``timeout_s``."""
        deadline = self.t_s + timeout_s
        while True:
            if predicate():
                return self.t_s
            if self.t_s >= deadline:
                raise RigTimeout(f"{what}: not within {timeout_s} s (t = {self.t_s:.3f} s)")
            self.run_for(min(step_s, deadline - self.t_s))

    # -- commands -------------------------------------------------------------------------------
    def command(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """Call a bridge API method at the rig's current time (``t_s`` filled in)."""
        return fn(*args, t_s=self.t_s, **kwargs)

    def start(self, *, enable: bool = True, timeout_s: float = 3.0) -> None:
        """Let the boards boot, enable, and wait until every board is operational."""
        bridge = self.bridge
        self.wait_for(lambda: all(n.alive and n.state is not None and n.state != NodeState.BOOT
                                  for n in bridge.state().nodes.values()), timeout_s, "boards booted")
        if enable:
            self.command(bridge.enable)
            self.wait_for(lambda: all(n.state == NodeState.OPERATIONAL for n in bridge.state().nodes.values()),
                          timeout_s, "boards operational")

    # -- observing ------------------------------------------------------------------------------
    def on_frame_seen(self, callback: Callable[[SeenFrame], None]) -> None:
        """Call ``callback(seen)`` for every frame seen on the bus from now on (what
        :attr:`frames` collects), on the thread that sees it: the runner's in lockstep, the
        sniffer's in real time. Keep it short (e.g. a log recorder's ``record_frame``)."""
        raise NotImplementedError(f"{type(self).__name__} does not report the frames it sees")

    def decode(self, seen: SeenFrame) -> Any:
        """Decode a seen frame as a passive listener: values and CRC checked, no E2E sequence
        (a listener that replays frames out of order must not see them as repeated)."""
        dec = self._decoder
        frame = self.spec.by_id.get(seen.arbitration_id)
        if frame is not None and frame.has_e2e:
            dec.reset_e2e([frame.name])
        return dec.decode(seen.arbitration_id, seen.frame.data)

    def frames_of(self, name: str, since_s: float = -math.inf) -> list[SeenFrame]:
        """Frames of one DBC frame name or message family (e.g. "JointCommand") since ``since_s``."""
        ids = {f.frame_id for f in self.spec.frames.values() if f.name == name or f.family == name}
        if not ids:
            raise KeyError(f"no frame or family {name!r} in the spec")
        return [s for s in self.frames if s.arbitration_id in ids and s.t_s >= since_s]

    def messages_of(self, name: str, since_s: float = -math.inf) -> list[tuple[float, Any]]:
        """Decoded ``(t_s, message)`` of :meth:`frames_of` (a passive decode: no E2E state)."""
        return [(s.t_s, self.decode(s)) for s in self.frames_of(name, since_s)]

    def expect(self, name: str, where: Callable[[Any], bool] | None = None, timeout_s: float = 1.0) -> tuple[float, Any]:
        """Wait for the next frame ``name`` (frame or family) whose decoded message satisfies
        ``where``; returns ``(t_s, message)``. Raises :class:`RigTimeout`."""
        start = len(self.frames)
        ids = {f.frame_id for f in self.spec.frames.values() if f.name == name or f.family == name}
        found: list[tuple[float, Any]] = []

        def seen() -> bool:
            nonlocal start
            while start < len(self.frames):
                s = self.frames[start]
                start += 1
                if s.arbitration_id in ids:
                    msg = self.decode(s)
                    if where is None or where(msg):
                        found.append((s.t_s, msg))
                        return True
            return False

        self.wait_for(seen, timeout_s, f"a {name} frame" + (" matching the condition" if where else ""))
        return found[0]

    # -- figures --------------------------------------------------------------------------------
    def true_joint_positions(self) -> list[float]:
        """The plant's true joint angles (rad); only on targets with ground truth."""
        raise AttributeError("no ground truth on this target")

    def bus_load(self, since_s: float = 0.0) -> float:
        """Fraction of the bus busy since ``since_s``, from the frames seen (exact stuffing)."""
        from ammr.runtime.bus import frame_bits

        seen = [s for s in self.frames if s.t_s >= since_s]
        span = self.t_s - since_s
        bits = sum(frame_bits(s.arbitration_id, s.frame.data) for s in seen)
        return bits / self.spec.buses["can0"].bitrate / span if span > 0 else 0.0

    def wake_lateness_p99_s(self) -> float | None:
        """p99 lateness of the bridge loop's scheduled wakeups (real time only)."""
        return None

    def wake_lateness_max_s(self) -> float | None:
        """The latest of the bridge loop's scheduled wakeups so far (real time only)."""
        return None

    def kernel_spoiled_sets(self) -> int:
        """Joint sets the kernel's broadcast manager sent with a spoiled sync (SocketCAN,
        the arm set on the kernel: the default; the board rejects each whole)."""
        return 0

    def close(self) -> None:
        pass

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LockstepRig(Rig):
    """The bridge and the emulated plant on simulated buses, simulated clock (see
    :mod:`ammr.runtime.lockstep`). Ground truth: ``rig.plant.world``; fault
    injection: ``rig.inject(...)`` when :mod:`ammr.plant_models.faults` is present."""

    has_truth = True
    has_faults = True
    deterministic = True

    def __init__(self, spec: Spec | None = None, *, seed: int = 0, options: BridgeOptions | None = None,
                 plant_kwargs: dict[str, Any] | None = None) -> None:
        super().__init__(spec, options=options)
        from ammr.plant_models.plant import RobotPlant
        from ammr.runtime.lockstep import LockstepRunner

        self.plant = RobotPlant(self.spec, seed=seed, **(plant_kwargs or {}))
        self.runner = LockstepRunner(self.spec, [self.bridge, *self.plant.nodes], advance=self.plant.advance)
        frames = self.frames
        self.runner.taps.append(lambda sender, frame: frames.append(SeenFrame(frame.timestamp_s, sender, frame)))
        self._injector = None

    @property
    def t_s(self) -> float:
        return self.runner.t_s

    @property
    def world(self):
        return self.plant.world

    def run_for(self, duration_s: float) -> None:
        self.runner.run_for(duration_s)

    def on_frame_seen(self, callback: Callable[[SeenFrame], None]) -> None:
        self.runner.taps.append(lambda sender, frame: callback(SeenFrame(frame.timestamp_s, sender, frame)))

    def true_joint_positions(self) -> list[float]:
        return list(self.plant.arm.joints.q)

    def bus_load(self, since_s: float = 0.0) -> float:
        if since_s > 0:
            return super().bus_load(since_s)
        return self.runner.buses["can0"].stats.load(self.t_s)

    def inject(self, *faults: Any) -> Any:
        """Schedule faults (``Fault`` objects or CLI strings) on this rig; returns the injector."""
        from ammr.plant_models import faults as fm

        parsed = [fm.parse_fault(f) if isinstance(f, str) else f for f in faults]
        if self._injector is None:
            self._injector = fm.FaultInjector(self.plant, parsed)
            self._injector.attach(self.runner)
        else:
            for f in parsed:
                self._injector.add(f)
        return self._injector
