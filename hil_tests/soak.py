"""The random-fault soak: the bridge core against the emulated plant in lockstep, driven with
plausible random commands while random faults from the whole catalogue come and go, with the
invariants checked continuously. ``ammr soak`` is the command line over :func:`run_soak`.

Deterministic: one ``seed`` gives the same commands, faults and frames, so a violation is
reproduced by the same command line (:attr:`Violation.replay` adds ``--stop-at`` to stop there).

What is driven (one decision every ``slice_s`` of simulated time): twists (``base_link`` and
``odom``), joint targets, Cartesian pose streams (a small circle through IK), e-stops and their
release, disable/enable, fault clears, and the operator's recovery (fault clear + enable when a
board is not operational). Faults: a new one every ``fault_every_s`` on average, of a kind drawn
from ``kinds`` (default: every kind of :data:`ammr.plant_models.faults.KINDS`), with random
targets, parameters and durations; they overlap. In the last ``quiet_s`` of every
``quiet_every_s`` no fault starts, so the recovery after a storm is checked too.

Invariants (the classes of :data:`INVARIANTS`), checked on every frame a board accepts or at
every slice:

- ``exception``: nothing but the API's documented refusals (``AmmrError``) escapes.
- ``torn_set``: every set the arm board applies is made of the JointCommands the host sent with
  that sync (same set instance: the positions of one poll of the bridge).
- ``stale_command``: a WheelCommand or an applied joint set that the board obeys was sent at most
  its frame's ``timeout_s`` ago, and is byte for byte one the host sent (``corrupt_command``).
  A frame the fault injector held (delay, duplicate) is as old as its own send time says; any
  other, as old as the newest send of the same payload (a lower bound: the bytes recur every
  counter wrap while the speeds stay). The spec's two declared residuals (behaviour.toml
  ``[e2e]``) are counted in figures instead: ``stale_uniform_delay``, a ``delay`` fault that
  holds *every* WheelCommand longer than its timeout, its held frames included while they still
  arrive after it ended (a stream delayed as a whole is indistinguishable from a host that hung,
  without a shared clock); ``stale_wrap_residual``, a copy as old as whole counter wraps that
  arrived within the freshness tolerance before the genuine frame.
- ``watchdog``: an OPERATIONAL board that is not e-stopped trips its command watchdog within its
  timeout (+1 ms) of the last valid command.
- ``estop_stop``: after an e-stop every wheel is still within the stop time (watchdog timeout +
  ramp at ``stop_decel_rad_s2`` + 0.1 s).
- ``estop_latch``: every board that is up and reachable latches an e-stop within 0.1 s; one that
  could not get it (a fault ended meanwhile, or it rebooted, which clears its latch) within
  ``LATCH_AFTER_FAULT_S`` of being reachable again (the bridge re-sends the e-stop until every
  board's status confirms it: ``bridge.core.ESTOP_RELEASE_RETRY_S`` plus a status period).
- ``estop_release``: a release (clear_estop, then enable) with no fault active brings every board
  back to OPERATIONAL within ``recovery_s``, and the bridge never believes it released boards
  that stay latched.
- ``recovery``: ``recovery_s`` after the last fault ended (and the last operator action), every
  board is alive and OPERATIONAL and the bridge flags no lost node.
- ``memory``: the interpreter's allocated blocks stay within ``memory_blocks_max`` of the level
  after the first simulated minute, and every log the rig keeps is bounded.
"""

from __future__ import annotations

import math
import random
import sys
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from ammr.bridge.state import SafetyFlag
from ammr.errors import AmmrError, InputError
from ammr.plant_models.faults import KINDS, Fault
from ammr.protocol.codec import Codec
from ammr.protocol.messages import ArmSync, JointCommand, NodeState, WheelCommand

__all__ = ["INVARIANTS", "SoakOptions", "SoakReport", "Violation", "run_soak", "replay_command"]

INVARIANTS = ("exception", "torn_set", "stale_command", "corrupt_command", "watchdog", "estop_stop", "estop_latch",
              "estop_release", "recovery", "memory")

_PLANT_NODES = ("wheel", "arm", "sensor")
_FRAME_TARGETS = ("WheelCommand", "JointCommand", "JointCommand_1", "JointCommand_3", "JointCommand_6", "ArmSync",
                  "EStop", "ModeRequest", "FaultClear", "Heartbeat_Host", "WheelEncoders", "WheelSpeeds",
                  "JointState", "Heartbeat", "Heartbeat_Wheel", "Heartbeat_Arm", "ImuGyro", "DoseRate")
_E2E_TARGETS = ("WheelCommand", "ArmSync", "JointCommand_2", "Heartbeat_Host")
_Q_HOME = (0.0, -1.2, 1.2, -1.57, -1.57, 0.0)


#: How soon a board that missed the e-stop (a fault, a reboot) must have it once reachable: the
#: bridge's re-assertion period (bridge.core.ESTOP_RELEASE_RETRY_S, 0.25 s), a status period
#: (0.1 s) to notice, and 0.15 s of margin.
LATCH_AFTER_FAULT_S = 0.5


@dataclass(frozen=True, slots=True)
class SoakOptions:
    duration_s: float = 3600.0
    seed: int = 0
    kinds: tuple[str, ...] = KINDS
    fault_every_s: float = 3.0          # mean time between fault starts
    slice_s: float = 0.05               # one command decision per slice
    recovery_s: float = 3.0             # the bound after a fault ends / a release
    quiet_every_s: float = 20.0         # every this often, no fault starts for the last quiet_s seconds,
    quiet_s: float = 8.0                # so recovery after the storm is checked
    memory_blocks_max: int = 400_000    # allocated-block growth allowed after the first minute
    stop_at_s: float | None = None      # stop there (replay of a violation)
    stop_on_violation: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.duration_s, (int, float)) and math.isfinite(self.duration_s) and self.duration_s > 0):
            raise InputError(f"duration_s = {self.duration_s!r}: must be a time > 0 s", field="duration_s",
                             value=self.duration_s)
        bad = [k for k in self.kinds if k not in KINDS]
        if bad or not self.kinds:
            raise InputError(f"fault kinds {', '.join(bad) or '(none)'}: choose from {', '.join(KINDS)}",
                             field="kinds", value=self.kinds)


@dataclass(frozen=True, slots=True)
class Violation:
    kind: str
    t_s: float
    detail: str
    replay: str


@dataclass
class SoakReport:
    options: SoakOptions
    simulated_s: float = 0.0
    violations: list[Violation] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)         # violations per class
    checks: dict[str, int] = field(default_factory=dict)         # checks made per class
    commands: dict[str, int] = field(default_factory=dict)
    refused: int = 0                                             # API refusals (AmmrError), expected
    faults: dict[str, int] = field(default_factory=dict)
    figures: dict[str, float] = field(default_factory=dict)

    def ok(self, ignore: Sequence[str] = ()) -> bool:
        return not any(n for k, n in self.counts.items() if k not in ignore)

    def lines(self) -> list[str]:
        o = self.options
        out = [f"soak: seed {o.seed}, {self.simulated_s:.1f} s simulated, fault kinds {','.join(o.kinds)}",
               "  commands: " + ", ".join(f"{k} {v}" for k, v in sorted(self.commands.items()))
               + f" ({self.refused} refused by the API)",
               "  faults:   " + ", ".join(f"{k} {v}" for k, v in sorted(self.faults.items())),
               "  figures:  " + ", ".join(f"{k} {v:g}" for k, v in self.figures.items())]
        for k in INVARIANTS:
            out.append(f"  {k:16s} checks {self.checks.get(k, 0):9d}  violations {self.counts.get(k, 0)}")
        for v in self.violations[:20]:
            out.append(f"  VIOLATION {v.kind} at t = {v.t_s:.6f} s: {v.detail}")
            out.append(f"    replay: {v.replay}")
        if len(self.violations) > 20:
            out.append(f"  ... {len(self.violations) - 20} more (first of each class above)")
        return out


def replay_command(o: SoakOptions, t_s: float | None = None) -> str:
    kinds = "" if tuple(o.kinds) == KINDS else f" --faults {','.join(o.kinds)}"
    stop = f" --stop-at {t_s + 0.001:.3f}" if t_s is not None else ""
    return (f"ammr soak --seed {o.seed} --hours {o.duration_s / 3600:.6g} --fault-every {o.fault_every_s:g}"
            f"{kinds}{stop}")


class _Soak:
    def __init__(self, o: SoakOptions, rig_factory: Callable[..., Any] | None) -> None:
        from ammr.hil_tests.rig import LockstepRig

        self.o = o
        self.rng = random.Random(o.seed)
        self.rig = (rig_factory or LockstepRig)(seed=o.seed)
        self.report = SoakReport(o)
        rig = self.rig
        self.spec = rig.spec
        self.bridge = rig.bridge
        self.plant = rig.plant
        rig.frames = _Discard()                     # the soak keeps its own bounded logs
        rig.runner.taps.clear()
        self.codec = Codec(self.spec)               # a passive decoder of what the host sends
        self._qres = self.spec.frame("JointCommand_1").signal("position_rad").scale
        self._wc_timeout = self.spec.frame("WheelCommand").timeout_s
        self._jc_timeout = self.spec.frame("JointCommand_1").timeout_s
        self._sent_wc: dict[bytes, float] = {}       # WheelCommand payload -> latest send time
        self._sent_wc_q: deque[tuple[float, bytes]] = deque()
        # WheelCommand payload -> (release time, send time) of the last copy the injector held: a
        # held copy's true age. The payload alone gives only a lower bound on it (the same bytes
        # recur every 16 periods while the speeds stay the same).
        self._held_wc: dict[bytes, tuple[float, float]] = {}
        self._sets: dict[int, deque[tuple[float, dict[int, float]]]] = {}   # set_id -> recent instances
        self.t_estop: float | None = None
        self.t_release: float | None = None
        self.t_enable_after_release: float | None = None
        self.t_last_fault_end = 0.0
        self.t_last_action = 0.0
        self.t_recover = -math.inf
        self.want_enabled = True
        self.stream: dict[str, Any] | None = None
        self._first: dict[str, Violation] = {}
        self._hook_host()
        self._hook_boards()
        self.injector = rig.inject()                 # armed, empty: faults are added as we go
        self._hook_held()
        self._next_fault_s = self.rng.expovariate(1.0 / o.fault_every_s) + 2.0
        self._mem_base: int | None = None

    # -- bookkeeping ----------------------------------------------------------------------------
    def violate(self, kind: str, t: float, detail: str) -> None:
        r = self.report
        r.counts[kind] = r.counts.get(kind, 0) + 1
        v = Violation(kind, t, detail, replay_command(self.o, t))
        if len(r.violations) < 200 and (kind not in self._first or r.counts[kind] <= 3):
            r.violations.append(v)
        self._first.setdefault(kind, v)
        if self.o.stop_on_violation:
            raise _Stop()

    def check(self, kind: str) -> None:
        self.report.checks[kind] = self.report.checks.get(kind, 0) + 1

    def cmd(self, name: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        self.report.commands[name] = self.report.commands.get(name, 0) + 1
        try:
            return self.rig.command(fn, *args, **kwargs)
        except AmmrError:
            self.report.refused += 1
            return None

    # -- what the host sends --------------------------------------------------------------------
    def _hook_host(self) -> None:
        bridge, codec = self.bridge, self.codec
        poll = bridge.poll
        wc_id = self.spec.frame("WheelCommand").frame_id
        sync_id = self.spec.frame("ArmSync").frame_id
        jc_ids = {f.frame_id for f in self.spec.families["JointCommand"]}

        def spy(t_s: float):
            frames = poll(t_s)
            jc: dict[int, float] = {}
            for fr in frames:
                fid = fr.arbitration_id
                if fid == wc_id:
                    key = self._wc_key(fr.data)
                    self._sent_wc[key] = t_s
                    self._sent_wc_q.append((t_s, key))
                elif fid in jc_ids or fid == sync_id:
                    codec.reset_e2e([self.spec.by_id[fid].name])
                    msg = codec.decode(fid, fr.data)
                    if isinstance(msg, JointCommand):
                        jc[msg.joint - 1] = msg.position_rad
                    elif isinstance(msg, ArmSync):
                        q = self._sets.setdefault(msg.set_id, deque(maxlen=8))
                        q.append((t_s, dict(jc)))
            q = self._sent_wc_q
            while q and q[0][0] < t_s - 1.0:       # bounded: a second of sends is plenty
                t_old, data = q.popleft()
                if self._sent_wc.get(data) == t_old:
                    del self._sent_wc[data]
            return frames

        bridge.poll = spy

    def _wc_key(self, data: bytes) -> bytes:
        # What a WheelCommand commands: its speeds (a counter rewritten on the way, e.g. frozen,
        # does not make the command another one; changed speeds do).
        # Byte 0 is the CRC and the low nibble of byte 1 the alive counter ([e2e] crc_byte, the
        # counter's place): the rest is the payload.
        return bytes((data[1] & 0xF0,)) + bytes(data[2:])

    def _hook_held(self) -> None:
        inj, held = self.injector, self._held_wc
        release = inj.release
        wc_id = self.spec.frame("WheelCommand").frame_id

        def spy(t_s: float):
            out = release(t_s)
            for _, fr in out:
                if fr.arbitration_id == wc_id:
                    held[fr.data] = (t_s, fr.timestamp_s)   # a held frame keeps its queueing time
            if len(held) > 256:                           # bounded: only the last release matters
                for k in [k for k, (tr, _) in held.items() if tr < t_s - 1.0]:
                    del held[k]
            return out

        inj.release = spy  # type: ignore[method-assign]

    def _wc_age(self, t: float, data: bytes, lower_bound_s: float) -> float:
        """The true age of an obeyed WheelCommand: its send time if the injector just released
        it (held by a delay or a duplicate), else the lower bound from its payload."""
        rel = self._held_wc.get(data)
        if rel is not None and 0.0 <= t - rel[0] < self.spec.frame("WheelCommand").period_s:
            return max(t - rel[1], lower_bound_s)
        return lower_bound_s

    # -- what the boards obey -------------------------------------------------------------------
    def _hook_boards(self) -> None:
        wheel, arm = self.plant.wheel, self.plant.arm
        w_on_frame, a_on_frame = wheel.on_frame, arm.on_frame
        wc_id = self.spec.frame("WheelCommand").frame_id
        sync_id = self.spec.frame("ArmSync").frame_id
        ip = arm.interpolator
        lim = self.spec.joint_limits

        def wheel_rx(frame):
            before = wheel.last_cmd_s
            w_on_frame(frame)
            if frame.arbitration_id == wc_id and wheel.last_cmd_s != before and wheel.last_cmd_s == frame.timestamp_s:
                t = frame.timestamp_s
                self.check("stale_command")
                self.check("corrupt_command")
                sent = self._sent_wc.get(self._wc_key(frame.data))
                if sent is None:
                    self.violate("corrupt_command", t, f"WheelCommand {frame.data.hex()} obeyed: speeds the host "
                                                       "never sent")
                elif (age := self._wc_age(t, frame.data, t - sent)) > self._wc_timeout:
                    f = self.report.figures
                    if self._uniformly_delayed(t, age):
                        # behaviour.toml [e2e] "Residual": a whole stream held longer than its
                        # timeout is undetectable without a shared clock -- counted, not a violation
                        f["stale_uniform_delay"] = f.get("stale_uniform_delay", 0) + 1
                    elif self._wrap_residual(age):
                        # the other declared residual: a copy as old as whole counter wraps,
                        # arriving within the freshness tolerance before the genuine frame
                        f["stale_wrap_residual"] = f.get("stale_wrap_residual", 0) + 1
                    else:
                        self.violate("stale_command", t, f"WheelCommand sent {age:.3f} s earlier obeyed "
                                                         f"(timeout {self._wc_timeout} s)")

        def arm_rx(frame):
            a_on_frame(frame)
            if frame.arbitration_id != sync_id:
                return
            t = frame.timestamp_s
            applied = [j for j in range(arm.n) if ip.goal_t[j] == t and ip.tracking[j]]
            if not applied:
                return
            self.check("torn_set")
            self.check("stale_command")
            self.codec.reset_e2e(["ArmSync"])
            sid = self.codec.decode(sync_id, frame.data).set_id
            goal = {j: ip.goal_q[j] for j in applied}
            tol = self._qres
            best = None
            for t_sent, pos in reversed(self._sets.get(sid, ())):
                clamped = {j: min(max(p, lim.position_min_rad[j]), lim.position_max_rad[j]) for j, p in pos.items()}
                if all(j in clamped and abs(clamped[j] - g) <= tol for j, g in goal.items()):
                    best = t_sent
                    break
            if best is None:
                self.violate("torn_set", t, f"set {sid} applied with joints {[j + 1 for j in applied]} not all "
                                            "from one sent set")
            elif t - best > self._jc_timeout:
                self.violate("stale_command", t, f"joint set {sid} sent {t - best:.3f} s earlier applied")

        wheel.on_frame = wheel_rx
        arm.on_frame = arm_rx

    def _uniformly_delayed(self, t: float, age_s: float) -> bool:
        """A ``delay`` fault holds every WheelCommand (no probability) for longer than its timeout,
        and this frame's age is that delay (within a period): the spec's declared residual."""
        period = self.spec.frame("WheelCommand").period_s
        for f in self.injector.faults:
            if (f.kind == "delay" and f.target in ("WheelCommand", "host") and not f.probability
                    and f.delay_s is not None and f.delay_s > self._wc_timeout
                    and f.at_s <= t <= f.at_s + (f.duration_s or 0.0) + f.delay_s + period
                    and abs(age_s - f.delay_s) <= period):
                return True
        return False

    def _wrap_residual(self, age_s: float) -> bool:
        """This age is a whole number of the WheelCommand counter's wraps, up to the board's
        freshness tolerance less (behaviour.toml [e2e] "Residual"), within 1 ms of transmission."""
        ck = self.plant.wheel.codec.checkers["WheelCommand"]
        wrap = ck.modulus * ck.period_s
        k = round(age_s / wrap)
        return k >= 1 and k * wrap - ck.tolerance_s - 1e-3 <= age_s <= k * wrap + 1e-3

    # -- faults ---------------------------------------------------------------------------------
    def random_fault(self, t: float) -> Fault:
        rng = self.rng
        kind = rng.choice(self.o.kinds)
        dur = round(rng.choice((rng.uniform(0.02, 0.3), rng.uniform(0.3, 2.5))), 3)
        p = rng.choice((None, None, round(rng.uniform(0.2, 0.9), 2)))
        seed = rng.randrange(1000)
        if kind == "drop":
            return Fault("drop", rng.choice(_FRAME_TARGETS), at_s=t, duration_s=dur, probability=p,
                         seed=seed if p else None)
        if kind == "delay":
            return Fault("delay", rng.choice(_FRAME_TARGETS), at_s=t, duration_s=dur,
                         delay_s=round(rng.uniform(0.002, 0.4), 4))
        if kind == "duplicate":
            return Fault("duplicate", rng.choice(_FRAME_TARGETS), at_s=t, duration_s=dur, copies=rng.randint(1, 3),
                         delay_s=rng.choice((None, round(rng.uniform(0.001, 0.3), 4))))
        if kind == "corrupt":
            return Fault("corrupt", rng.choice(_FRAME_TARGETS), at_s=t, duration_s=dur, byte=rng.randrange(8),
                         mask=rng.randrange(1, 256))
        if kind == "freeze_counter":
            return Fault("freeze_counter", rng.choice(_E2E_TARGETS + _PLANT_NODES), at_s=t, duration_s=dur)
        if kind in ("silence", "bus_off"):
            return Fault(kind, rng.choice(_PLANT_NODES + ("host",) if kind == "silence" else _PLANT_NODES),
                         at_s=t, duration_s=dur)
        if kind == "reset":
            return Fault("reset", rng.choice(_PLANT_NODES), at_s=t)
        if kind == "stick_encoder":
            return Fault("stick_encoder", str(rng.randint(1, 4)), at_s=t, duration_s=dur)
        return Fault("stall_joint", str(rng.randint(1, 6)), at_s=t, duration_s=dur)

    def faults_active(self) -> bool:
        return bool(self.injector.active())

    # -- the operator ---------------------------------------------------------------------------
    def drive(self, t: float) -> None:
        rng, b, lim = self.rng, self.bridge, self.spec.base_limits
        if self.stream is not None:
            s = self.stream
            if t >= s["end"]:
                self.stream = None
            else:
                a = 2 * math.pi * (t - s["t0"]) / s["period"]
                T = s["T0"].copy()
                T[1, 3] += s["r"] * math.sin(a)
                T[2, 3] += s["r"] * (1 - math.cos(a))
                if self.cmd("stream_pose", b.stream_pose, T) is None and b.state().arm.mode == "stopped":
                    self.cmd("restart_pose_stream", b.restart_pose_stream)
                    self.stream = None
        if self.t_estop is not None:
            if self.t_release is None and t - self.t_estop > self._estop_hold:
                self.cmd("clear_estop", b.clear_estop)
                self.t_release = t
                self.t_last_action = t
            elif self.t_release is not None and t - self.t_release > 0.3:
                self.cmd("enable", b.enable)
                self.t_enable_after_release = t
                self.t_estop = self.t_release = None
                self.t_last_action = t
            return
        u = rng.random()
        if u < 0.25:
            frame = "odom" if rng.random() < 0.3 else "base_link"
            self.cmd("twist", b.set_twist, rng.uniform(-1, 1) * lim.vx_max_m_s * 0.6,
                     rng.uniform(-1, 1) * lim.vy_max_m_s * 0.6, rng.uniform(-1, 1) * lim.wz_max_rad_s * 0.6,
                     frame=frame)
        elif u < 0.27:
            q = [x + rng.uniform(-0.4, 0.4) for x in _Q_HOME]
            self.cmd("joint_targets", b.set_joint_targets, q)
            self.stream = None
        elif u < 0.28 and self.stream is None:
            q = b.state().arm.q_commanded_rad
            if q is not None:
                self.stream = {"t0": t, "end": t + rng.uniform(0.5, 3.0), "period": rng.uniform(1.5, 4.0),
                               "r": rng.uniform(0.01, 0.06), "T0": b.arm_kin.fk(q)}
        elif u < 0.2815:
            self.cmd("estop", b.estop)
            self.t_estop = t
            self._estop_hold = rng.uniform(0.3, 2.0)
            self.stream = None
        elif u < 0.2825:
            self.cmd("disable", b.disable)
            self.want_enabled = False
            self.t_last_action = t
        elif u < 0.29 and not self.want_enabled:
            self.cmd("enable", b.enable)
            self.want_enabled = True
            self.t_last_action = t
        elif u < 0.292:
            self.cmd("clear_faults", b.clear_faults)
        # The operator's recovery: a board that is not operational gets a fault clear and an enable.
        if self.want_enabled and t - self.t_recover > 1.0:
            nodes = b.state().nodes
            if any(n.state != NodeState.OPERATIONAL for n in nodes.values()):
                self.t_recover = t
                self.cmd("clear_faults", b.clear_faults)
                self.cmd("enable", b.enable)

    # -- invariants at each slice ---------------------------------------------------------------
    def check_slice(self, t: float) -> None:
        wheel, arm, b = self.plant.wheel, self.plant.arm, self.bridge
        # watchdog deadlines (the boards' own clocks: no valid command for the timeout -> trip)
        for node, last, tripped, timeout in (   # the spec's timeouts, not the boards' own idea of them
                (wheel, wheel.last_cmd_s, wheel.watchdog_tripped, self._wc_timeout),
                (arm, arm.last_sync_s, arm.watchdog_tripped, self.spec.frame("ArmSync").timeout_s)):
            if node.state == NodeState.OPERATIONAL and not node.estop_latched and last is not None:
                self.check("watchdog")
                if not tripped and t - last > timeout + 1e-3:
                    self.violate("watchdog", t, f"{node.name}: no valid command for {t - last:.3f} s "
                                                f"and no watchdog trip (timeout {timeout} s)")
        # e-stop: latched on reachable boards, wheels stopped in time
        if self.t_estop is not None:
            dt = t - self.t_estop
            wl = self.spec.wheel_limits
            if dt > self._wc_timeout + wl.speed_max_rad_s / wl.stop_decel_rad_s2 + 0.1:
                self.check("estop_stop")
                w = max(abs(x) for x in self.plant.world.wheels.speed_rad_s)
                if w > 0.05:
                    self.violate("estop_stop", t, f"wheels at {w:.2f} rad/s {dt:.2f} s after the e-stop")
            if (0.1 < dt and self.t_release is None and not self.faults_active()   # until the release
                    and t - self.t_last_fault_end > LATCH_AFTER_FAULT_S):
                self.check("estop_latch")
                for n in (wheel, arm):
                    booted_s = t - n.boot_t_s - n.node.boot_time_s
                    if (n.state != NodeState.BOOT and not n.estop_latched and not getattr(n, "silenced", False)
                            and booted_s > LATCH_AFTER_FAULT_S):
                        self.violate("estop_latch", t, f"{n.name} not latched {dt:.2f} s after the e-stop")
                        break
        # release: boards back within the bound after clear_estop + enable
        if (self.t_enable_after_release is not None and t - self.t_enable_after_release > self.o.recovery_s
                and self.t_estop is None):
            self.t_enable_after_release = None
            if t - self.t_last_fault_end > self.o.recovery_s + 1.0 and not self.faults_active():
                self.check("estop_release")
                latched = [n.name for n in self.plant.nodes if n.estop_latched]
                if latched and not b.flags & SafetyFlag.ESTOP:
                    self.violate("estop_release", t, f"boards {latched} still latched {self.o.recovery_s} s after "
                                                     "the release; the bridge believes them released")
        # recovery after faults
        quiet = min(t - self.t_last_fault_end, t - self.t_last_action)
        if (self.want_enabled and self.t_estop is None and quiet > self.o.recovery_s and not self.faults_active()
                and b.enabled):
            self.check("recovery")
            st = b.state()
            bad = [f"{n.name} {n.state.name.lower() if n.state is not None else '?'}{'' if n.alive else ' lost'}"
                   for n in st.nodes.values() if not n.alive or n.state != NodeState.OPERATIONAL]
            if bad:
                self.violate("recovery", t, f"{quiet:.1f} s after the last fault/action: {', '.join(bad)}")
                self.t_last_action = t     # one report per episode

    def check_memory(self, t: float) -> None:
        self.check("memory")
        blocks = sys.getallocatedblocks()
        if self._mem_base is None:
            if t >= 60.0 or t >= self.o.duration_s / 4:
                self._mem_base = blocks
            return
        growth = blocks - self._mem_base
        self.report.figures["memory_growth_blocks"] = growth
        for n in self.plant.nodes:
            if len(n.events) > n.max_events:
                self.violate("memory", t, f"{n.name}: {len(n.events)} events kept")
        if len(self.bridge.events) > self.bridge.options.max_events:
            self.violate("memory", t, f"bridge: {len(self.bridge.events)} events kept")
        if growth > self.o.memory_blocks_max:
            self.violate("memory", t, f"{growth} allocated blocks more than after the first minute")
            self._mem_base = blocks

    # -- the run --------------------------------------------------------------------------------
    def run(self) -> SoakReport:
        o, rig, r = self.o, self.rig, self.report
        end = o.duration_s if o.stop_at_s is None else min(o.duration_s, o.stop_at_s)
        try:
            rig.start()
            self.cmd("joint_targets", self.bridge.set_joint_targets, _Q_HOME)
            next_mem = 0.0
            n_faults_done = 0
            while rig.t_s < end:
                t = rig.t_s
                while t >= self._next_fault_s:
                    if t % o.quiet_every_s < o.quiet_every_s - o.quiet_s:
                        f = self.random_fault(t)
                        self.injector.add(f)
                        r.faults[f.kind] = r.faults.get(f.kind, 0) + 1
                    self._next_fault_s += self.rng.expovariate(1.0 / o.fault_every_s)
                self.drive(t)
                rig.run_for(min(o.slice_s, end - t))
                t = rig.t_s
                ev = self.injector.events
                ends = [e.t_s for e in ev[n_faults_done:] if e.phase == "end" or e.kind == "reset"]
                n_faults_done = len(ev)
                if ends:
                    self.t_last_fault_end = max(ends)
                self.check_slice(t)
                if t >= next_mem:
                    self.check_memory(t)
                    next_mem = t + 10.0
        except _Stop:
            pass
        except AmmrError as exc:
            self.violate_safe("exception", f"{type(exc).__name__}: {exc}")
        except Exception as exc:  # noqa: BLE001 - the invariant is that nothing escapes
            self.violate_safe("exception", f"{type(exc).__name__}: {exc}")
        r.simulated_s = rig.t_s
        wheel, arm = self.plant.wheel, self.plant.arm
        r.figures.update({
            "wheel_watchdog_trips": sum(1 for e in wheel.events if e.kind == "watchdog"),
            "board_events_dropped": sum(n.events_dropped for n in self.plant.nodes),
            "arm_sync_rejects": arm.sync_rejects,
            "wheel_e2e_rejects": wheel.rx.e2e_crc_errors + wheel.rx.e2e_seq_errors,
            "arm_e2e_rejects": arm.rx.e2e_crc_errors + arm.rx.e2e_seq_errors,
            "bridge_rx_frames": self.bridge.state().rx.frames,
        })
        return r

    def violate_safe(self, kind: str, detail: str) -> None:
        try:
            self.violate(kind, self.rig.t_s, detail)
        except _Stop:
            pass


class _Stop(Exception):
    pass


class _Discard(list):
    """A frames list that keeps nothing (the rig's tap appends every frame; a soak has millions)."""

    def append(self, item: Any) -> None:
        pass


def run_soak(options: SoakOptions | None = None, *, rig_factory: Callable[..., Any] | None = None,
             **kwargs: Any) -> SoakReport:
    """Run one soak (``SoakOptions`` or its fields as keywords); returns the :class:`SoakReport`.
    ``rig_factory(seed=...)`` builds the lockstep rig (default :class:`~ammr.hil_tests.rig.LockstepRig`;
    the mutation runner passes one with a defect applied)."""
    o = options or SoakOptions(**kwargs)
    return _Soak(o, rig_factory).run()
