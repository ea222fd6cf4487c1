"""Bridge: the robot-side program -- a :class:`~ammr.bridge.core.BridgeCore` on a
:class:`~ammr.runtime.realtime.RealtimeRunner` over the spec's CAN bus(es).

Use::

    from ammr.bridge.runtime import Bridge

    with Bridge.from_config(interface="socketcan", channel="can0") as bridge:
        bridge.enable()
        bridge.subscribe("odometry", lambda od: print(od.pose))
        bridge.set_twist(0.2, 0.0, 0.0)          # refresh it faster than twist_timeout_s
        ...
    # leaving the block: zero twist until a zero WheelCommand is on the bus, arm hold, disable, stop

Threading model
---------------
- **The loop thread** (the runner's) owns the core: frames in, periodic frames out, timers.
  Nothing else touches the core while the bridge runs.
- **The API** (``set_twist``, ``stop_base``, ``set_joint_targets``, ``stream_pose``,
  ``restart_pose_stream``, ``enable``, ``disable``, ``estop``, ``clear_estop``,
  ``clear_faults``) is thread-safe: each call is marshalled onto the loop thread
  (:meth:`RealtimeRunner.call`), ``t_s`` is the runner's clock read there, and the core's error
  (an :class:`~ammr.errors.InputError` naming the field and value, a
  :class:`~ammr.errors.KinematicsError`) is re-raised in the caller's thread. The core's
  ``stop_base(t_s)`` (zero twist) is :meth:`Bridge.stop_base` here; :meth:`Bridge.stop` ends the
  bridge.
- **State**: :meth:`state` returns an immutable :class:`~ammr.bridge.state.BridgeState` built
  on the loop thread -- never torn. It is built on demand and cached for ``state_max_age_s``
  (default 5 ms; an API call invalidates it, so a caller reads its own writes): readers that
  poll at 10-50 Hz (MAVLink telemetry, a status line, ROS) cost the loop one 60 us build per
  read, and nothing when nobody reads, instead of a build after each of the ~235 polls per
  second. :meth:`status` adds the transport (per-bus state and error counters, reconnects),
  wake lateness and the fan-out counters.
- **Subscriptions** (:meth:`subscribe`): the core's callbacks only put ``(topic, value)`` on a
  queue; one fan-out thread calls the subscribers. A slow or failing callback delays other
  callbacks, never the loop (the queue is bounded for samples -- events and node changes are
  never dropped: beyond ``fanout_max`` values waiting, new
  ones are dropped and counted). Values are immutable. The fan-out thread also watches the
  buses: a bus going down or coming back is an ``event`` (``bus_down`` / ``bus_up``).
- **Ground link** (:meth:`add_ground_link`): the MAVLink link and its pump live in a thread of
  their own (datagrams, parsing, telemetry encoding); the link reaches the core through the
  thread-safe API and reads the state snapshots, so none of its work runs on the loop thread.
- **GIL**: while the bridge runs, ``sys.setswitchinterval(switch_interval_s)`` (default 0.2 ms;
  CPython's default is 5 ms) so a busy Python thread gives the GIL back to the loop within a
  fraction of a WheelCommand period; the runner spins for ``spin_s`` before each wakeup.
  ``rt_priority`` puts the loop thread in ``SCHED_FIFO`` (Linux, needs CAP_SYS_NICE or an
  rtprio limit). ``gc_freeze`` (default on): at start, ``gc.freeze()`` moves the objects that
  exist then (spec, codecs, modules) out of the cyclic collector's reach; a full collection of
  that heap holds the GIL ~10-20 ms, which every thread, the loop included, would wait out.
  ``bench/bridge.py`` measures what each buys.

Transports and failures: any python-can bus (:mod:`ammr.runtime.transports`: socketcan,
virtual, remote, slcan through pyserial, ...). A bus that fails (``recv``/``send`` raising, an
adapter unplugged) is counted and reopened by the runner with exponential backoff
(``backoff_s``); :meth:`status` reports it, the loop carries on, and the boards' heartbeats
resume when the bus is back (the core re-enables boards that dropped to pre-operational).

Shutdown (:meth:`stop`, the context manager, SIGINT/SIGTERM in :meth:`run`): motion commands are
refused from then on; the twist request goes to zero and the arm target to where the arm is
commanded now (hold); the bridge waits (bounded by the ramp time at the spec's acceleration
limits, at most ``stop_timeout_s``) until a WheelCommand with all wheel speeds zero has gone out,
then sends ModeRequest disable and waits for it to go out, and only then stops the runner.
:class:`ShutdownReport` says what happened.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can

from ammr.errors import AmmrError, ConfigError, InputError
from ammr.firmware_spec.spec import Spec
from ammr.runtime.canbus import BusConfig
from ammr.runtime.realtime import RealtimeBusStats, RealtimeRunner
from ammr.protocol.frame import Frame
from ammr.protocol.messages import EstopSource, TargetNode

from ammr.bridge.core import TOPICS as CORE_TOPICS
from ammr.bridge.core import BridgeCore, BridgeOptions
from ammr.bridge.state import BridgeEvent, BridgeState, SafetyFlag
from ammr.runtime.transports import can_bus_factory

__all__ = ["Bridge", "BridgeStatus", "CoreFacade", "ShutdownReport", "Subscription", "TOPICS",
           "DEFAULT_SWITCH_INTERVAL_S", "DEFAULT_SPIN_S"]

log = logging.getLogger(__name__)

TOPICS = CORE_TOPICS
DEFAULT_SWITCH_INTERVAL_S = 0.0002
DEFAULT_SPIN_S: float | None = None   # the runner chooses: 0.3 ms at 0.2 ms switch interval, 0 on one CPU

_STOP = object()
_freeze_lock = threading.Lock()
_freeze_users = 0          # running bridges that froze the heap (gc.unfreeze when the last one stops)
_MOTION = frozenset({"set_twist", "set_joint_targets", "stream_pose", "restart_pose_stream", "enable", "clear_estop"})


# =============================================================================================
# Kernel-timed cyclic transmission (SocketCAN)

#: The host's periodic frames the kernel's broadcast manager sends on SocketCAN: single-ID frames
#: whose every value stands alone, and the arm's joint set (JointCommand_1..6 + ArmSync: seven IDs
#: that go out in order and change together, one operation of its own: bcm.py says how).
KERNEL_CYCLIC_FRAMES = ("WheelCommand", "Heartbeat_Host")
#: The sets, on the kernel's timer by default (``Bridge(kernel_arm_set=False)``, the HIL suites'
#: ``--hil-arm-set loop``: the loop sends them). The kernel's timer is a second clock: only ever
#: late (7 x 1,143 us is 8.001 ms, plus its lateness), it sends fewer sets than the core makes,
#: and a late loop leaves it sending held sets. The core's set as it polled it, held sets after
#: it, made the wire step two or three of the core's steps at once (the kernel, 2026-12-17: q1
#: 11.7 mrad where v T was 6 mrad; the simulated manager: 2-3x the velocity limit) -- what the
#: arm board's velocity check reads. So the ring is planned (the Bridge passes its core): each set
#: is the core's step from the set the kernel sends before it, braking after it
#: (runtime.bcm.KernelCyclicSetTask._plan; tests/test_bcm_set_sim.py: every applied step within
#: the limits). What it costs against the loop's one-burst send: a set's frames are paced over its
#: period, so a set (and a refusal) reaches the board up to a period later; an update whose write
#: is slower than a frame interval may be spoiled (rejected whole, never applied torn: ~1 % of a
#: moving arm's updates in the user-mode kernel, where a write takes 1-9 ms); a late loop's
#: braking sets slow the arm. What it buys: the sets on the wire at the kernel's timer whatever
#: the loop's jitter, and a hung bridge's arm braking to the board's watchdog on its own.
#: Each set as (the family of its members, its sync): the members are the spec's frames of that
#: family in index order (one JointCommand per joint of robot.toml's arm), then the sync.
KERNEL_CYCLIC_SETS: tuple[tuple[str, str], ...] = (("JointCommand", "ArmSync"),)


def _set_members(spec: Spec, family: str, sync: str) -> list[str] | None:
    """The frame names of a set: ``family``'s frames by index, then ``sync`` (None: not in the spec)."""
    members = sorted((f for f in spec.frames.values() if f.family == family and f.index is not None),
                     key=lambda f: f.index)   # type: ignore[arg-type, return-value]
    if not members or sync not in spec.frames:
        return None
    return [f.name for f in members] + [sync]


def _dead_mans_count(f: Any) -> int:
    """Frames (sets) the kernel may send unrenewed: the receivers' timeout in periods less one,
    at least 2, so a hung loop's last frame still leaves the watchdog its whole timeout."""
    if f.timeout_s <= 0:
        raise ConfigError(f"{f.name}: the kernel's cycle is bounded by the receivers' timeout, and it has none",
                          field="timeout_s", value=f.timeout_s)
    return max(2, int(f.timeout_s / f.period_s + 1e-9) - 1)


def _kernel_cyclic_set(spec: Spec, codec: Any, names: Sequence[str], core: Any = None) -> Any:
    """The :class:`~ammr.runtime.bcm.CyclicSet` of the arm's joint set ``names`` (members, then the
    sync). With ``core`` (a BridgeCore): a planned ring, each set stepped by the core from the one
    the kernel sends before it, braking after the live one (runtime.bcm.KernelCyclicSetTask._plan)."""
    from ammr.runtime.bcm import CyclicSet
    from ammr.protocol.messages import ArmSync, JointCommand

    frames = [spec.frame(n) for n in names]
    sync = frames[-1]
    for f in frames:
        if f.period_s <= 0 or not f.has_e2e or f.period_s != sync.period_s or f.bus != sync.bus:
            raise ConfigError(f"{f.name}: a set the kernel sends needs periodic E2E frames of one period on one bus",
                              field="frame", value=f.name)
    modulus = spec.e2e.counter_modulus
    ctr_sig = sync.signal("counter")     # the E2E alive counter's place (the spec checks it is bits 8..11)
    ctr_byte, ctr_shift, ctr_mask = ctr_sig.start // 8, ctr_sig.start % 8, (1 << ctr_sig.length) - 1
    sid = frames[0].signal("set_id")
    sid_modulus = sid.raw_max - sid.raw_min + 1
    pos = frames[0].signal("position_rad")
    period_s = sync.period_s
    count = _dead_mans_count(sync)
    ids = tuple(f.frame_id for f in frames)
    names_ = [f.name for f in frames]

    def command(datas: Sequence[bytes]) -> Any:
        codec.reset_e2e(names_)          # each frame judged alone: the sequence is the ring's
        msgs = [codec.decode(i, d) for i, d in zip(ids, datas)]
        # the set without its set id (the ring numbers the sets itself)
        return tuple((m.position_rad, m.velocity_ff_rad_s) for m in msgs[:-1]) + (msgs[-1].joint_mask,)

    def counter(data: bytes) -> int:
        return data[ctr_byte] >> ctr_shift & ctr_mask

    def label(datas: Sequence[bytes]) -> tuple[int, int]:
        codec.reset_e2e([sync.name])
        return counter(datas[-1]), codec.decode(sync.frame_id, datas[-1]).set_id

    def poisoned(data: bytes) -> bytes:
        codec.reset_e2e([sync.name])
        msg = codec.decode(sync.frame_id, data)
        # half the id space away: no target of this set, nor of a set pending within its life
        return codec.encode(ArmSync((msg.set_id + sid_modulus // 2) % sid_modulus, msg.joint_mask),
                            counter=counter(data))[1]

    ff = frames[0].signal("velocity_ff_rad_s")
    amax = spec.joint_limits.acceleration_max_rad_s2

    def state(datas: Sequence[bytes]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        key = command(datas)[:-1]
        return tuple(q for q, _ in key), tuple(v for _, v in key)

    def brake(st: tuple[Sequence[float], Sequence[float]]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        # one period later at the acceleration limit toward rest: the first and second differences
        # of the stream stay within the joints' limits (the board's velocity/acceleration checks)
        q_out, v_out = [], []
        for q, v, a in zip(st[0], st[1], amax):
            v = math.copysign(max(0.0, abs(v) - a * period_s), v)
            q_out.append(min(pos.maximum, max(pos.minimum, q + v * period_s)))
            v_out.append(v)
        return tuple(q_out), tuple(v_out)

    # Encoded sets by what they carry: a write changes the live set and the braking ones after it,
    # the other slots (kept, held) are the same frames again -- encoding all 105 took ~0.5 ms of
    # the loop per write on the host, more in the user-mode kernel, and a slow write is a late one.
    encoded: dict[tuple[Any, ...], list[bytes]] = {}

    def planned_set(ctr: int, set_id: int, qs: Sequence[float], vs: Sequence[float], mask: int) -> list[bytes]:
        key = (ctr, set_id, tuple(qs), tuple(vs), mask)
        got = encoded.get(key)
        if got is None:
            if len(encoded) >= 256:
                encoded.clear()
            got = []
            for jn, (q, v) in enumerate(zip(qs, vs)):
                q = min(pos.maximum, max(pos.minimum, q))
                v = min(ff.maximum, max(ff.minimum, v))
                got.append(codec.encode(JointCommand(jn + 1, set_id, q, v), counter=ctr)[1])
            got.append(codec.encode(ArmSync(set_id, mask), counter=ctr)[1])
            encoded[key] = got
        return got

    def ring(datas: Sequence[bytes], labels: Sequence[tuple[int, int]], live: int,
             states: Sequence[Any] | None = None) -> list[bytes]:
        out: list[bytes] = []
        if states is not None:     # a planned ring: each slot as planned (of the polled set, its joint mask)
            codec.reset_e2e([sync.name])
            mask = codec.decode(sync.frame_id, datas[-1]).joint_mask
            for (ctr, set_id), (qs, vs) in zip(labels, states):
                out.extend(planned_set(ctr, set_id, qs, vs, mask))
            return out
        key = command(datas)
        for k, (ctr, set_id) in enumerate(labels):
            # After the core's set: what the arm board does itself when the syncs stop (its goal
            # extrapolated one period along the feed-forward, then still): the target one period
            # ahead, no feed-forward. So a late or hung loop's kernel never takes the arm further
            # than the loop path would (a refused stream brakes from where it was, hil_tests).
            held = k != live
            for jn, (q, v) in enumerate(key[:-1]):
                if held:
                    q, v = min(pos.maximum, max(pos.minimum, q + v * period_s)), 0.0
                out.append(codec.encode(JointCommand(jn + 1, set_id, q, v), counter=ctr)[1])
            out.append(codec.encode(ArmSync(set_id, key[-1]), counter=ctr)[1])
        return out

    from ammr.firmware_spec.spec import frame_bits_worst_case

    wire_s = max(frame_bits_worst_case(8) / spec.buses[b].bitrate for b in sync.bus)
    if core is None:
        return CyclicSet(ids, period_s, count, modulus, sid_modulus, ring, poisoned, command, label, wire_s,
                         jitter_s=sync.jitter_s)

    def step(st: Any) -> Any:
        nxt = core.arm_step_from(*st)
        return None if nxt is None else (tuple(nxt[0]), tuple(nxt[1]))

    return CyclicSet(ids, period_s, count, modulus, sid_modulus, ring, poisoned, command, label, wire_s,
                     jitter_s=sync.jitter_s, state=state, brake=brake, step=step,
                     resync=lambda st: core.arm_resync(*st))


def kernel_cyclic_frames(spec: Spec, names: Sequence[str] = KERNEL_CYCLIC_FRAMES,
                         sets: Sequence[tuple[str, str]] = KERNEL_CYCLIC_SETS,
                         core: Any = None) -> dict[str, dict[int, Any]]:
    """Bus name -> frame ID -> :class:`~ammr.runtime.bcm.CyclicFrame` for ``names`` (and
    :class:`~ammr.runtime.bcm.CyclicSet` for ``sets``, under the ID of its sync): the ring of
    counter_modulus frames (alive counter 0..14, CRC) is built with the spec's codec, and the
    kernel may send ``count`` frames unrenewed: the receivers' timeout in periods less one, at
    least 2 (see :mod:`ammr.runtime.bcm`). ``core``: the BridgeCore whose arm stream the sets
    carry (a planned ring: :func:`_kernel_cyclic_set`); None, the core's polled set as it is."""
    from ammr.runtime.bcm import CyclicFrame
    from ammr.protocol.codec import Codec

    codec = Codec(spec)
    out: dict[str, dict[int, Any]] = {}
    for family, sync_name in sets:
        members = _set_members(spec, family, sync_name)
        if members is None:
            continue            # (a spec without an arm: no set)
        cs = _kernel_cyclic_set(spec, codec, members, core)
        for bus in spec.frame(members[-1]).bus:
            out.setdefault(bus, {})[cs.frame_id] = cs
    for name in names:
        f = spec.frame(name)
        if f.period_s <= 0 or not f.has_e2e:
            raise ConfigError(f"{name}: only periodic E2E-protected frames can be sent by the kernel", field="frame",
                              value=name)
        modulus = spec.e2e.counter_modulus

        def command(data: bytes, f: Any = f) -> Any:
            codec.reset_e2e([f.name])      # each frame judged alone: the sequence is the ring's
            return codec.decode(f.frame_id, data)   # the typed message: no counter, no CRC

        def ring(data: bytes, modulus: int = modulus, command: Callable[[bytes], Any] = command) -> list[bytes]:
            msg = command(data)       # (bound now: this frame's decoder, not the loop's last)
            return [codec.encode(msg, counter=i)[1] for i in range(modulus)]

        count = _dead_mans_count(f)
        for bus in f.bus:
            out.setdefault(bus, {})[f.frame_id] = CyclicFrame(f.frame_id, f.period_s, count, ring, command)
    return out


# =============================================================================================
# Snapshots

@dataclass(frozen=True, slots=True)
class BridgeStatus:
    """What the bridge and its transport are doing (a snapshot, see :meth:`Bridge.status`)."""

    t_s: float
    running: bool
    state: BridgeState
    buses: Mapping[str, RealtimeBusStats]
    rx_frames: int                      # frames received from the buses
    tx_frames: int                      # frames sent on the buses
    bus_errors: int                     # recv + send + reopen failures, all buses
    reconnects: int                     # successful reopens, all buses
    wake_late_p50_s: float
    wake_late_p99_s: float
    wake_late_max_s: float
    last_wheel_command_rad_s: tuple[float, ...] | None   # the last WheelCommand polled (as sent)
    callbacks: int                      # subscriber callbacks run
    callback_errors: int                # ... that raised (logged)
    fanout_dropped: int                 # values not delivered: the fan-out queue was full
    switch_interval_s: float | None
    rt_priority: str                    # "off", "SCHED_FIFO <n>" or why it could not be set
    ground_link: Any = None             # LinkCounters of the MAVLink link, if any
    error: str = ""                     # why the runner stopped, if it stopped on its own

    @property
    def buses_open(self) -> bool:
        return all(b.state == "open" for b in self.buses.values())


@dataclass(frozen=True, slots=True)
class ShutdownReport:
    """How :meth:`Bridge.stop` went."""

    zero_wheel_command_sent: bool        # a WheelCommand with every speed 0 went out (or the base was inactive)
    base_was_active: bool
    zero_at_s: float | None              # runner time of that WheelCommand
    disable_sent: bool                   # ModeRequest disable went out
    arm_held: bool                       # the arm target was set to its commanded position
    duration_s: float                    # from the stop request to the runner stopped
    detail: str = ""


class Subscription:
    """A registered callback; :meth:`cancel` (or ``with``) removes it."""

    def __init__(self, bridge: "Bridge", topic: str, callback: Callable[[Any], None]) -> None:
        self.bridge, self.topic, self.callback = bridge, topic, callback

    def cancel(self) -> None:
        self.bridge._unsubscribe(self.topic, self.callback)

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc: object) -> None:
        self.cancel()


# =============================================================================================
# The core as the runner's endpoint (plus what the shutdown needs to see)

def _payload_values(frame_spec: Any, data: bytes) -> tuple[float, ...]:
    """Physical values of a frame's payload signals (E2E fields excluded), from the spec."""
    raw = int.from_bytes(data, "little")
    out = []
    for s in frame_spec.payload_signals:
        v = (raw >> s.start) & ((1 << s.length) - 1)
        if s.signed and v >> (s.length - 1):
            v -= 1 << s.length
        out.append(v * s.scale + s.offset)
    return tuple(out)


class _CorePort:
    """The endpoint the runner drives: the core's own ``on_frame``/``next_wakeup_s`` (bound
    methods, no wrapper cost on the hot path) and a ``poll`` that notes the frames the
    shutdown waits for (WheelCommand, ModeRequest)."""

    __slots__ = ("core", "name", "channels", "on_frame", "next_wakeup_s", "_wheel_id", "_mode_id", "polls",
                 "wheel_frames", "last_wheel", "mode_frames", "closing", "recording")

    def __init__(self, core: BridgeCore) -> None:
        self.core = core
        self.name = core.name
        self.channels = core.channels
        self.on_frame = core.on_frame
        self.next_wakeup_s = core.next_wakeup_s
        self._wheel_id = core.spec.frame("WheelCommand").frame_id
        self._mode_id = core.spec.frame("ModeRequest").frame_id
        self.polls = 0
        self.wheel_frames = 0
        self.last_wheel: tuple[float, bytes] | None = None
        self.mode_frames = 0
        self.closing = False
        self.recording: _Recording | None = None

    def record(self, recording: "_Recording") -> None:
        """Record every frame the core receives and sends (before the runner starts)."""
        self.recording = recording
        core_on_frame = self.core.on_frame

        def on_frame(frame: Frame) -> None:
            recording.rx(frame)
            core_on_frame(frame)
        self.on_frame = on_frame

    def poll(self, t_s: float) -> list[Frame]:
        out = self.core.poll(t_s)
        if self.recording is not None and out:
            self.recording.tx(t_s, out)
        self.polls += 1
        wid = self._wheel_id
        for fr in out:
            fid = fr.arbitration_id
            if fid == wid:
                self.wheel_frames += 1
                self.last_wheel = (t_s, fr.data)
            elif fid == self._mode_id:
                self.mode_frames += 1
        return out


# =============================================================================================
# Recording a field session (MCAP), off the loop thread

class _Recording:
    """Feeds an :class:`~ammr.bridge.recorder.McapRecorder` from its own thread.

    The loop thread only puts ``(t_s, frame, direction)`` on a queue — the very Frame handed to
    ``core.on_frame`` and the very frames ``poll`` returned, so a replay of the log reproduces
    the session stamp for stamp. Decoded topics come through the bridge's fan-out, diagnostics
    once per ``diagnostics_period_s`` from a state snapshot. Why a thread: an MCAP write costs
    ~20 us and a compressed chunk a few ms, which must never delay the periodic transmission.
    """

    def __init__(self, bridge: "Bridge", recorder: Any) -> None:
        self.bridge = bridge
        self.recorder = recorder
        self.q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.thread: threading.Thread | None = None
        self.frames = 0
        self.reported = False
        self._fail_lock = threading.Lock()

    def rx(self, frame: Frame) -> None:
        self.q.put((frame.timestamp_s, frame, "rx"))

    def tx(self, t_s: float, frames: list[Frame]) -> None:
        for fr in frames:
            self.q.put((t_s, fr, "tx"))

    def subscribe(self) -> None:
        """The decoded topics, through the bridge's fan-out (before the bridge starts)."""
        b, rec = self.bridge, self.recorder
        for topic, fn in (("odometry", rec.record_odometry), ("joints", rec.record_joints), ("imu", rec.record_imu),
                          ("dose", rec.record_dose), ("event", rec.record_event)):
            b.subscribe(topic, self._guard(fn))

    def clock(self, t_s: float, unix_ns: int) -> None:
        try:
            self.recorder.record_clock(t_s, unix_ns)
        except Exception as exc:  # noqa: BLE001 - a failing log must not stop the bridge
            self.fail(exc)

    def fail(self, exc: BaseException) -> None:
        """The recording stopped (the disk is full, say): keep the first error, and tell once --
        a ``recording_failed`` event through the fan-out (the ground link makes it a STATUSTEXT),
        an error in the log. The bridge carries on controlling the robot."""
        rec = self.recorder
        with self._fail_lock:
            if rec.error is None:
                rec.error = exc
            if self.reported:
                return
            self.reported = True
        err = rec.error
        why = getattr(err, "strerror", None) or str(err) or type(err).__name__
        where = rec.path.name if rec.path is not None else "stream"
        ev = BridgeEvent(self.bridge.t_s, "recording_failed", f"{where}: {why}")
        log.error("bridge: the session log stopped: %s (%s: %s)", ev.detail, type(err).__name__, err)
        self.bridge._fanout.q.put(("event", ev))

    def start(self, name: str) -> None:
        self.thread = threading.Thread(target=self._run, name=f"ammr-{name}-recorder", daemon=True)
        self.thread.start()

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        def cb(value: Any) -> None:
            if self.recorder.finished or self.recorder.error is not None:
                return
            try:
                fn(value)
            except Exception as exc:  # noqa: BLE001 - a failing log (disk full) must not stop the bridge
                self.fail(exc)
        return cb

    def _run(self) -> None:
        rec, q = self.recorder, self.q
        period = rec.diagnostics_period_s
        next_diag = time.monotonic()
        while True:
            try:
                item = q.get(timeout=0.1)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            if rec.error is not None or rec.finished:
                if rec.error is not None and not self.reported:
                    self.fail(rec.error)
                continue
            try:
                if item is not None:
                    t, fr, direction = item
                    rec.record_frame(t, fr, direction)
                    self.frames += 1
                else:
                    rec.flush_due(self.bridge.t_s)   # a quiet bus: the chunk still closes on time
                now = time.monotonic()
                if now >= next_diag and self.bridge.running:
                    next_diag = now + period
                    rec.record_diagnostics(self.bridge.state())
            except Exception as exc:  # noqa: BLE001 - a failing log must not stop the bridge
                self.fail(exc)

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.thread is not None:
            self.q.put(_STOP)
            self.thread.join(timeout_s)
        try:
            self.recorder.finish()
        except Exception as exc:  # noqa: BLE001 - reported through recorder.error
            self.fail(exc)


# =============================================================================================
# The fan-out

class _FanOut:
    """Calls subscribers from its own thread; also watches the buses for down/up changes."""

    def __init__(self, bridge: "Bridge", max_queued: int) -> None:
        self.bridge = bridge
        self.q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.max_queued = max_queued
        self.subs: dict[str, tuple[Callable[[Any], None], ...]] = {}
        self.dropped = 0
        self.callbacks = 0
        self.errors = 0
        self.thread: threading.Thread | None = None
        self.stopping = False
        self._bus_seen_n = 0       # bus transitions of the runner delivered so far

    def hook(self, topic: str) -> Callable[[Any], None]:
        q, subs = self.q, self.subs
        if topic in ("event", "node"):
            # Events and node changes are rare and each one matters: never dropped because a slow
            # subscriber let the samples pile up (they are what the bound is for).
            def put_always(value: Any) -> None:
                if subs.get(topic):
                    q.put((topic, value))
            return put_always

        def put(value: Any) -> None:      # on the loop thread: cheap, never blocks
            if subs.get(topic):
                if q.qsize() >= self.max_queued:
                    self.dropped += 1
                else:
                    q.put((topic, value))
        return put

    def start(self, name: str) -> None:
        self.thread = threading.Thread(target=self._run, name=f"ammr-{name}-fanout", daemon=True)
        self.thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        if self.thread is not None:
            self.stopping = True      # from now on only events are still delivered (the final ones)
            self.q.put(_STOP)
            if self.thread is threading.current_thread():
                return                # Bridge.stop() from a subscriber: the thread ends after it
            self.thread.join(timeout_s)
            if self.thread.is_alive():   # pragma: no cover - a callback that never returns
                log.warning("a subscriber callback did not return within %.1f s; its thread is left behind", timeout_s)

    def _deliver(self, topic: str, value: Any) -> None:
        for cb in self.subs.get(topic, ()):
            self.callbacks += 1
            try:
                cb(value)
            except Exception:  # noqa: BLE001 - a subscriber's bug is logged, counted, never fatal
                self.errors += 1
                if self.errors <= 10 or self.errors % 1000 == 0:
                    log.exception("subscriber %r of %s raised (%d errors so far)", cb, topic, self.errors)

    def _run(self) -> None:
        q = self.q
        while True:
            try:
                item = q.get(timeout=0.1)
            except queue.Empty:
                item = None
            if item is _STOP:
                self._watch_buses()
                return
            if item is not None:
                if self.stopping and item[0] not in ("event", "node"):
                    self.dropped += 1     # a backlog of samples is stale at shutdown
                    continue
                self._deliver(*item)
            self._watch_buses()

    def _watch_buses(self) -> None:
        # The runner logs every bus going down and coming back (from its reader threads): each
        # becomes an event, in order, none lost between two looks. The stop's own closing is not.
        b = self.bridge
        runner = b.runner
        for t, ch, kind, detail in runner.bus_transitions(self._bus_seen_n):
            self._bus_seen_n += 1
            ev = BridgeEvent(t, f"bus_{kind}", f"{ch}: {detail}".rstrip(": "))
            b._bus_events.append(ev)
            (log.warning if kind == "down" else log.info)("bridge bus %s: %s", kind, ev.detail)
            self._deliver("event", ev)


# =============================================================================================
# The core as drivers see it, from their own threads

_FLUSHED = frozenset({"enable", "disable", "estop", "clear_estop"})


class CoreFacade:
    """BridgeCore's API, safe to call from any thread: the one way drivers reach a running core.

    The MAVLink :class:`~ammr.bridge.mavlink_link.GroundLink` (in its own thread), the HIL rig
    (in the test's thread) and any other driver written against :class:`BridgeCore` use this
    object as if it were the core:

    - a method call ``facade.set_twist(vx, vy, wz, t_s=..., frame=...)`` runs on the loop thread
      through :meth:`Bridge._command` (so a motion command is refused while the bridge shuts
      down, exactly as the API's), the ``t_s`` passed is replaced by the runner's clock where the
      call runs, and the core's error is re-raised in the caller's thread; ``enable``,
      ``disable``, ``estop`` and ``clear_estop`` return once their frames are on the bus;
    - an attribute read (``facade.enabled``, ``facade.arm_kin``) is done on the loop thread;
    - ``state()`` is the bridge's immutable snapshot;
    - ``subscribe(topic, cb)``: with ``queued=False`` the callbacks run in the bridge's fan-out
      thread; with ``queued=True`` they wait until the owner calls :meth:`deliver` in its own
      thread (the ground link: the link is then only ever touched by one thread).
    """

    def __init__(self, bridge: "Bridge", *, queued: bool = False) -> None:
        self._b = bridge
        self.spec = bridge.spec
        self._queued = queued
        self._cbs: dict[str, list[Callable[[Any], None]]] = {}
        self._pending: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()

    def subscribe(self, topic: str, callback: Callable[[Any], None]) -> None:
        if not self._queued:
            self._b.subscribe(topic, callback)
            return
        if topic not in self._cbs:
            self._cbs[topic] = []
            self._b.subscribe(topic, lambda v, topic=topic: self._pending.put((topic, v)))
        self._cbs[topic].append(callback)

    def deliver(self) -> None:
        """Run the queued callbacks (``queued=True``) in the calling thread."""
        while True:
            try:
                topic, v = self._pending.get_nowait()
            except queue.Empty:
                return
            for cb in self._cbs.get(topic, ()):
                cb(v)

    def state(self, *args: Any, **kwargs: Any) -> BridgeState:
        return self._b.state()

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        b = self._b
        core = b.core
        value = b.runner.call(lambda: getattr(core, name), timeout_s=b.call_timeout_s) if b.running \
            else getattr(core, name)
        if not callable(value) or isinstance(value, type):
            return value
        flush = name in _FLUSHED

        def call(*args: Any, **kwargs: Any) -> Any:
            def job(t: float) -> Any:
                if "t_s" in kwargs:
                    kwargs["t_s"] = t
                return value(*args, **kwargs)
            return b._command(name, job, flush=flush)
        call.__name__ = name
        return call

    def __repr__(self) -> str:
        return f"CoreFacade({self._b!r})"


# =============================================================================================
# The bridge

BusSource = BusConfig | can.BusABC | Callable[[], can.BusABC]


class Bridge:
    """The bridge core on real buses, in real time (see the module docstring).

    ``buses``: the host's spec bus name -> a :class:`BusConfig` (opened and reopened through
    :func:`~ammr.runtime.transports.can_bus_factory`), an opened :class:`can.BusABC` or a
    zero-argument factory; for a one-bus spec a single source is enough. ``None``: python-can's
    configuration (``CAN_INTERFACE``/``CAN_CHANNEL``, its config file) for a one-bus spec.
    :meth:`from_config` resolves interface/channel/bitrate the way ``can.Bus()`` does.

    Tuning (defaults measured by ``bench/bridge.py``): ``switch_interval_s``, ``spin_s``,
    ``rt_priority``, ``gc_freeze`` (see the module docstring); ``inline_rx`` (None: a socketcan bus is
    read by the loop thread itself, False: by a reader thread; see :class:`RealtimeRunner`), with
    ``rx_coalesce_s`` (None: the runner's default);
    ``backoff_s`` (reopen backoff, initial and max);
    ``state_max_age_s``; ``fanout_max``; ``stop_timeout_s`` (upper bound of the controlled stop);
    ``call_timeout_s`` (an API call that has not run by then raises).

    A bridge runs once: :meth:`start` ... :meth:`stop`, or ``with Bridge(...) as b:``, or
    :meth:`run` (blocks; SIGINT/SIGTERM stop it cleanly).
    """

    def __init__(self, buses: Mapping[str, BusSource] | BusSource | None = None, *, spec: Spec | None = None,
                 options: BridgeOptions | None = None,
                 switch_interval_s: float | None = DEFAULT_SWITCH_INTERVAL_S, spin_s: float | None = DEFAULT_SPIN_S,
                 rt_priority: int | None = None, backoff_s: tuple[float, float] = (0.1, 2.0),
                 recv_timeout_s: float = 0.05, state_max_age_s: float = 0.005, fanout_max: int = 10_000,
                 stop_timeout_s: float = 5.0, call_timeout_s: float = 2.0, name: str = "bridge",
                 filters: Sequence[Any] = (), gc_freeze: bool = True, kernel_cyclic: bool = True,
                 kernel_arm_set: bool = True,
                 inline_rx: bool | None = None, rx_coalesce_s: float | None = None) -> None:
        if spec is None:
            from ammr.firmware_spec import default_spec

            spec = default_spec()
        self.spec = spec
        for key, val in (("state_max_age_s", state_max_age_s), ("stop_timeout_s", stop_timeout_s),
                         ("call_timeout_s", call_timeout_s)):
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) or val < 0:
                raise InputError(f"{key} = {val!r}: must be a finite number of seconds >= 0", field=key, value=val)
        if isinstance(fanout_max, bool) or not isinstance(fanout_max, int) or fanout_max < 1:
            raise InputError(f"fanout_max = {fanout_max!r}: must be an integer >= 1", field="fanout_max",
                             value=fanout_max)
        if rt_priority is not None and (isinstance(rt_priority, bool) or not isinstance(rt_priority, int)
                                        or not 1 <= rt_priority <= 99):
            raise InputError(f"rt_priority = {rt_priority!r}: must be a SCHED_FIFO priority 1..99 (or None)",
                             field="rt_priority", value=rt_priority)
        self.core = BridgeCore(spec, options=options, t0_s=0.0)
        self._port = _CorePort(self.core)
        self.bus_configs: dict[str, BusConfig] = {}
        sources = self._sources(buses)
        sender_of = {f.frame_id: f.sender for f in spec.frames.values()}
        # wake_window: the lateness statistics sort this many samples on each stats() call, in C,
        # holding the GIL -- 20,000 (the runner's default) cost ~3 ms, a live status line's worth
        # of delay for the loop; 2,048 (~9 s of wakeups) cost ~0.2 ms.
        # The arm's joint set on the kernel's timer (KERNEL_CYCLIC_SETS); kernel_arm_set=False: the loop sends it.
        sets = KERNEL_CYCLIC_SETS if kernel_arm_set else ()
        cyclic = ({b: fr for b, fr in kernel_cyclic_frames(spec, sets=sets, core=self.core).items() if b in sources}
                  if kernel_cyclic else None)
        self.runner = RealtimeRunner([self._port], sources, switch_interval_s=switch_interval_s, spin_s=spin_s,
                                     backoff_s=backoff_s, recv_timeout_s=recv_timeout_s, name=name, filters=filters,
                                     sender_of=lambda i: sender_of.get(i, ""), wake_window=2048,
                                     kernel_cyclic=cyclic, inline_rx=inline_rx, rx_coalesce_s=rx_coalesce_s)
        self.name = name
        self.gc_freeze = bool(gc_freeze)
        self.switch_interval_s = switch_interval_s
        self.rt_priority = rt_priority
        self._rt_status = "off"
        self.state_max_age_s = float(state_max_age_s)
        self.stop_timeout_s = float(stop_timeout_s)
        self.call_timeout_s = float(call_timeout_s)
        self._fanout = _FanOut(self, fanout_max)
        self._sub_lock = threading.Lock()
        self._hooked: set[str] = set()
        self._snap: tuple[float, BridgeState] | None = None
        self._dirty = True
        self._bus_events: list[BridgeEvent] = []
        self._lifecycle = threading.Lock()
        self._started = False
        self._stopped = False
        self._froze = False
        self._loop_ident: int | None = None
        self._report: ShutdownReport | None = None
        self._stop_requested = threading.Event()
        self._recording: _Recording | None = None
        self._ground: Any = None            # (link, pump, transport)
        self._ground_stop = threading.Event()
        self._ground_thread: threading.Thread | None = None

    # -- construction -----------------------------------------------------------------------------
    @classmethod
    def from_config(cls, interface: str | None = None, channel: str | Sequence[str] | None = None,
                    bitrate: int | None = None, *, spec: Spec | None = None, config_file: Any = None,
                    context: str | None = None, bus_options: Mapping[str, Any] | None = None,
                    **kwargs: Any) -> "Bridge":
        """Resolve the host's buses like ``can.Bus()`` (given values, then ``CAN_INTERFACE`` /
        ``CAN_CHANNEL`` / ``CAN_BITRATE``, then python-can's config file; the bitrate defaults to
        the spec's) and build the bridge. ``channel``: one per host bus ("can0" or "can0,can1").
        ``bus_options`` go to the interface (e.g. ``{"sleep_after_open": 0}`` for slcan).
        Raises :class:`~ammr.errors.ConfigError` naming a bad or unknown interface."""
        from ammr.runtime.transports import resolve_host_buses

        if spec is None:
            from ammr.firmware_spec import default_spec

            spec = default_spec()
        cfgs = resolve_host_buses(spec, interface, channel, bitrate, config_file=config_file, context=context,
                                  **dict(bus_options or {}))
        return cls(cfgs, spec=spec, **kwargs)

    def _sources(self, buses: Any) -> dict[str, Any]:
        names = list(self.core.channels)
        if buses is None:
            from ammr.runtime.transports import resolve_host_buses

            buses = resolve_host_buses(self.spec)
        if isinstance(buses, Mapping):
            extra = set(map(str, buses)) - set(names)
            missing = [n for n in names if n not in buses]
            if extra or missing:
                raise ConfigError(f"buses {sorted(buses)!r}: the host is on {', '.join(names)} "
                                  + (f"(missing {', '.join(missing)})" if missing else f"(unknown {', '.join(sorted(extra))})"),
                                  field="buses", value=sorted(map(str, buses)))
            items = {n: buses[n] for n in names}
        else:
            if len(names) != 1:
                raise ConfigError(f"the host is on {len(names)} buses ({', '.join(names)}): give a mapping bus -> "
                                  "source", field="buses", value=buses)
            items = {names[0]: buses}
        out: dict[str, Any] = {}
        for n, src in items.items():
            if isinstance(src, BusConfig):
                self.bus_configs[n] = src
                out[n] = can_bus_factory(src)
            elif isinstance(src, can.BusABC) or callable(src):
                cfg = getattr(src, "config", None)
                if isinstance(cfg, BusConfig):
                    self.bus_configs[n] = cfg
                out[n] = src
            else:
                raise ConfigError(f"bus {n}: {src!r} is neither a BusConfig, a can.BusABC nor a factory", field="buses",
                                  value=n)
        return out

    def add_ground_link(self, address: str, *, key_file: Any = None, config: Any = None) -> Any:
        """Attach the MAVLink ground-station link (``udpin:HOST:PORT``, ``udpout:HOST:PORT``,
        ``serial:DEVICE[:BAUD]``; :mod:`ammr.bridge.mavlink_io`), before or after :meth:`start`.
        The transport opens now (a bad address or a port in use is an error here). Returns the
        :class:`~ammr.bridge.mavlink_link.GroundLink`."""
        if self._stopped:
            raise InputError("add_ground_link: the bridge has stopped", field="mavlink", value=address)
        if self._ground is not None:
            raise InputError("add_ground_link: a ground link is already attached", field="mavlink", value=address)
        from ammr.bridge.mavlink_io import MavlinkPump, load_signing_key, open_transport
        from ammr.bridge.mavlink_link import GroundLink, GroundLinkConfig

        cfg = config if config is not None else GroundLinkConfig.from_spec(self.spec)
        if key_file is not None:
            from dataclasses import replace

            cfg = replace(cfg, signing_key=load_signing_key(key_file))
        transport = open_transport(address)
        proxy = CoreFacade(self, queued=True)
        running = self.runner.running
        try:
            link = GroundLink(proxy, cfg, t0_s=0.0,   # the runner's t = 0, in wall-clock time:
                              unix_time_s=(time.time() - self.runner.t_s) if cfg.signing_key is not None else None,
                              logging_health=self._logging_health)
        except BaseException:
            transport.close()
            raise
        self._ground = (link, MavlinkPump(link, transport), transport, proxy)
        if running:
            self._start_ground()
        return link

    def core_facade(self) -> CoreFacade:
        """The core's API for drivers on other threads (:class:`CoreFacade`)."""
        return CoreFacade(self)

    def _start_ground(self) -> None:
        self._ground_thread = threading.Thread(target=self._ground_loop, name=f"ammr-{self.name}-mavlink", daemon=True)
        self._ground_thread.start()

    @property
    def ground_link(self) -> Any:
        return self._ground[0] if self._ground is not None else None

    @property
    def ground_transport(self) -> Any:
        return self._ground[2] if self._ground is not None else None

    # -- lifecycle ----------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self.runner.running

    @property
    def t_s(self) -> float:
        """The bridge's clock (the runner's: seconds since start)."""
        return self.runner.t_s

    def record(self, path_or_stream: Any, **recorder_options: Any) -> Any:
        """Log the session to an MCAP file (before :meth:`start`): every CAN frame the bridge
        receives and sends, and the decoded topics (``ammr.bridge.recorder``). The file is
        finished at :meth:`stop`. Returns the :class:`~ammr.bridge.recorder.McapRecorder`."""
        from ammr.bridge.recorder import McapRecorder

        if self._started:
            raise InputError("record() must be called before start()", field="bridge", value=self.name)
        if self._recording is not None:
            raise InputError("the bridge is already recording", field="record", value=str(path_or_stream))
        rec = McapRecorder(path_or_stream, self.spec, **recorder_options)
        rec.record_bridge_options(self.core)      # at the start: a file cut short still replays
        self._recording = _Recording(self, rec)
        self._recording.subscribe()
        self._port.record(self._recording)
        return rec

    @property
    def recorder(self) -> Any:
        return self._recording.recorder if self._recording is not None else None

    def _logging_health(self) -> bool | None:
        """None: not recording; True: the log is being written; False: it failed (full disk)."""
        rec = self._recording
        return None if rec is None else rec.recorder.error is None

    def start(self) -> "Bridge":
        """Open the buses and run (background threads). Raises
        :class:`~ammr.errors.TransportError` if a bus does not open."""
        with self._lifecycle:
            if self._started:
                raise InputError("a Bridge runs once; make a new one", field="bridge", value=self.name)
            self._started = True
            if self.gc_freeze:
                # Everything allocated so far (spec, codecs, kinematics, modules) is long-lived:
                # move it out of the collector's reach, so a full collection -- which holds the
                # GIL for its whole duration, ~10-20 ms with this heap -- scans only what came after.
                # (gc.unfreeze() at stop hands it back.)
                global _freeze_users
                with _freeze_lock:
                    gc.collect()
                    gc.freeze()
                    _freeze_users += 1
                self._froze = True
            self._fanout.start(self.name)
            if self._recording is not None:
                self._recording.start(self.name)
            try:
                self.runner.start()
            except BaseException:
                if self._recording is not None:
                    self._recording.stop()
                self._fanout.stop()
                self._close_ground()
                self._stopped = True
                self._unfreeze()
                raise
            self._loop_ident = self.runner.call(threading.get_ident)
            if self._recording is not None:
                self._recording.clock(self.runner.t_s, time.time_ns())
            if self.rt_priority is not None:
                self._rt_status = self.runner.call(self._set_rt_priority)
            if self._ground is not None:
                self._start_ground()
        return self

    def _unfreeze(self) -> None:
        global _freeze_users
        if not self._froze:
            return
        self._froze = False
        with _freeze_lock:
            _freeze_users -= 1
            if _freeze_users == 0:
                gc.unfreeze()

    def _set_rt_priority(self) -> str:
        prio = self.rt_priority
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))   # this (the loop) thread only
        except (AttributeError, OSError) as exc:
            why = getattr(exc, "strerror", None) or str(exc)
            log.warning("bridge: cannot put the loop thread in SCHED_FIFO %d (%s); running at normal priority",
                        prio, why)
            return f"not set: {why}"
        return f"SCHED_FIFO {prio}"

    def _ground_loop(self) -> None:
        # The link lives in this thread (parse, commands, telemetry encoding); the core is reached
        # through its CoreFacade. A command refused because the bridge is stopping is the link's
        # business (it NACKs); anything else that escapes is logged and the link restarts.
        link, pump, transport, proxy = self._ground
        runner = self.runner

        def step(fn: Callable[[], float]) -> float:
            if not runner.running:
                self._ground_stop.set()
                return math.inf
            proxy.deliver()
            return fn()

        while not self._ground_stop.is_set():
            try:
                pump.run(lambda: runner.t_s, self._ground_stop, call=step)
            except Exception:  # noqa: BLE001 - the link is not worth the robot: logged, the bridge carries on
                if self._ground_stop.is_set() or not runner.running:
                    break
                log.exception("bridge: the MAVLink pump failed; restarting it")
                self._ground_stop.wait(0.5)

    def _close_ground(self) -> None:
        self._ground_stop.set()
        if self._ground_thread is not None:
            self._ground_thread.join(2.0)
        if self._ground is not None:
            try:
                self._ground[2].close()
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self) -> "Bridge":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def request_stop(self) -> None:
        """Ask :meth:`run` to stop (safe from a signal handler)."""
        self._stop_requested.set()

    def run(self, duration_s: float | None = None, *, handle_signals: bool = True,
            on_tick: Callable[["Bridge"], None] | None = None, tick_s: float = 0.5) -> ShutdownReport:
        """Start (if not started) and block until ``duration_s``, SIGINT/SIGTERM (when
        ``handle_signals`` and called from the main thread), :meth:`request_stop` or the runner
        stopping by itself; then the clean :meth:`stop`. ``on_tick(bridge)`` every ``tick_s``."""
        if duration_s is not None and not (isinstance(duration_s, (int, float)) and duration_s >= 0):
            raise InputError(f"duration_s = {duration_s!r}: must be a number of seconds >= 0", field="duration_s",
                             value=duration_s)
        old: dict[int, Any] = {}
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda signum, frame: self._stop_requested.set())
        try:
            if not self._started:
                self.start()
            t_end = None if duration_s is None else time.monotonic() + duration_s
            while self.runner.running:
                step = tick_s if t_end is None else min(tick_s, t_end - time.monotonic())
                if step <= 0 or self._stop_requested.wait(step):
                    break
                if on_tick is not None:
                    on_tick(self)
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
        return self.stop()

    def stop(self, timeout_s: float | None = None) -> ShutdownReport:
        """The clean shutdown (module docstring): zero twist and arm hold, a zero WheelCommand on
        the bus, disable, then the runner stops. Idempotent; returns the :class:`ShutdownReport`."""
        if self._loop_ident is not None and threading.get_ident() == self._loop_ident and self.runner.running:
            raise InputError("Bridge.stop() from the loop thread (inside call()) would wait for itself; call it from "
                             "another thread, or request_stop()", field="bridge", value=self.name)
        with self._lifecycle:
            if self._report is not None:
                return self._report
            t_start = time.monotonic()
            budget = self.stop_timeout_s if timeout_s is None else float(timeout_s)
            report = ShutdownReport(False, False, None, False, False, 0.0, "not running")
            if self.runner.running:
                try:
                    report = self._controlled_stop(t_start + budget)
                except AmmrError as exc:   # the runner died meanwhile: nothing more can be sent
                    report = ShutdownReport(False, False, None, False, False, 0.0, f"controlled stop failed: {exc}")
            self._close_ground()
            self.runner.stop()
            self._fanout.stop()
            if self._recording is not None:
                self._recording.stop()
            self._stopped = True
            self._unfreeze()
            self._report = ShutdownReport(report.zero_wheel_command_sent, report.base_was_active, report.zero_at_s,
                                          report.disable_sent, report.arm_held, time.monotonic() - t_start,
                                          report.detail)
            if self._started:
                log.info("bridge stopped: %s", self._report)
            return self._report

    def _controlled_stop(self, deadline: float) -> ShutdownReport:
        core, port, runner = self.core, self._port, self.runner
        spec = self.spec
        call = runner.call

        def begin() -> tuple[float, bool, bool, float]:
            port.closing = True
            t = runner.t_s
            st = core.state()
            wheel = st.nodes.get("wheel")
            base_active = (st.enabled and not st.flags & SafetyFlag.ESTOP and wheel is not None and wheel.alive)
            core.stop_base(t_s=t)
            held = False
            q = st.arm.q_commanded_rad if st.arm is not None else None
            if q is not None and st.arm.mode in ("joints", "pose"):
                try:
                    core.set_joint_targets(q, t_s=t)
                    held = True
                except AmmrError as exc:  # pragma: no cover - q_cmd is within limits by construction
                    log.warning("bridge: arm hold refused: %s", exc)
            # Time for the ramp to take the commanded twist to zero at the spec's limits.
            lim = spec.base_limits
            vx, vy, wz = st.base.twist_commanded if st.base is not None else (0.0, 0.0, 0.0)
            ramp = max(math.hypot(vx, vy) / lim.accel_max_m_s2, abs(wz) / lim.alpha_max_rad_s2)
            self._dirty = True
            return t, base_active, held, ramp

        t0, base_active, held, ramp = call(begin, timeout_s=self.call_timeout_s)
        period = spec.frame("WheelCommand").period_s
        wheel_spec = spec.frame("WheelCommand")
        zero_at = None
        detail = ""
        # The core ramps one step per WheelCommand (its period): a loop that polls late ramps
        # later in wall time, so the wait counts polls as well as seconds (bounded by the deadline).
        polls_needed = port.wheel_frames + math.ceil(ramp / period) + 5
        wait_until = min(deadline, time.monotonic() + ramp + 5 * period + 0.25)
        if base_active:
            while True:
                last = port.last_wheel          # (t, data): one tuple, swapped whole on the loop thread
                if last is not None and last[0] > t0 and all(abs(v) < 1e-9 for v in _payload_values(wheel_spec,
                                                                                                     last[1])):
                    zero_at = last[0]
                    break
                if not runner.running:
                    detail = "runner stopped before a zero WheelCommand went out"
                    break
                if time.monotonic() >= wait_until and (port.wheel_frames >= polls_needed
                                                       or time.monotonic() >= deadline):
                    # Still ramping (or the wheel node went away): disabling makes the boards ramp
                    # to zero themselves ([reactions] safe state), which is the next step anyway.
                    st = call(core.state, timeout_s=self.call_timeout_s)
                    wheel = st.nodes.get("wheel")
                    active = st.enabled and not st.flags & SafetyFlag.ESTOP and wheel is not None and wheel.alive
                    detail = ("no zero WheelCommand within the stop timeout; disabling" if active
                              else "the base became inactive while stopping (no WheelCommand sent)")
                    break
                time.sleep(min(0.005, period / 2))
        zero_ok = zero_at is not None or not base_active
        n_mode = port.mode_frames

        def disable() -> int:
            core.disable(t_s=runner.t_s)
            self._dirty = True
            return port.mode_frames

        n_mode = call(disable, timeout_s=self.call_timeout_s)
        disable_sent = False
        t_dis = time.monotonic() + 0.5
        while time.monotonic() < t_dis and runner.running:
            if port.mode_frames > n_mode:
                disable_sent = True
                break
            time.sleep(0.002)
        if not zero_ok and not detail:
            detail = "no zero WheelCommand"
        return ShutdownReport(zero_ok, base_active, zero_at, disable_sent, held, 0.0, detail)

    # -- the API (thread-safe) -----------------------------------------------------------------------
    def _command(self, name: str, fn: Callable[[float], Any], *, flush: bool = False) -> Any:
        runner = self.runner
        if not runner.running:
            why = "stopped" if self._started else "not started (start() it first)"
            raise InputError(f"{name}: the bridge is {why}", field="bridge", value=self.name)
        port = self._port

        def job() -> Any:
            if port.closing and name in _MOTION:
                raise InputError(f"{name}: refused, the bridge is shutting down", field="bridge", value=self.name)
            self._dirty = True
            runner.sync_kernel_sets()    # (the arm's planned sets: the core continues from what went out)
            return fn(runner.t_s)

        return runner.call(job, timeout_s=self.call_timeout_s, flush=flush)

    def set_twist(self, vx_m_s: float, vy_m_s: float, wz_rad_s: float, *, frame: str = "base_link") -> None:
        """Twist request (m/s, m/s, rad/s) in ``base_link`` or ``odom``; see
        :meth:`BridgeCore.set_twist`. Refresh it faster than ``[limits.base] twist_timeout_s``."""
        self._command("set_twist", lambda t: self.core.set_twist(vx_m_s, vy_m_s, wz_rad_s, t_s=t, frame=frame))

    def stop_base(self) -> None:
        """Zero twist now (the core's ``stop_base``; the acceleration ramp still applies)."""
        self._command("stop_base", lambda t: self.core.stop_base(t_s=t))

    def set_joint_targets(self, q_rad: Sequence[float]) -> None:
        q = tuple(q_rad) if not isinstance(q_rad, tuple) else q_rad
        self._command("set_joint_targets", lambda t: self.core.set_joint_targets(q, t_s=t))

    def stream_pose(self, T_base_tool: Any) -> Any:
        """One Cartesian stream sample (4x4 ``T_base_tool``); returns the IK SelectionResult."""
        import numpy as np

        T = np.array(T_base_tool, dtype=float, copy=True)   # the caller may reuse its array
        return self._command("stream_pose", lambda t: self.core.stream_pose(T, t_s=t))

    def restart_pose_stream(self) -> None:
        self._command("restart_pose_stream", lambda t: self.core.restart_pose_stream(t_s=t))

    def enable(self) -> None:
        self._command("enable", lambda t: self.core.enable(t_s=t), flush=True)

    def disable(self) -> None:
        self._command("disable", lambda t: self.core.disable(t_s=t), flush=True)

    def estop(self, *, source: EstopSource = EstopSource.HOST_API, why: str = "") -> None:
        """Emergency stop, latched (EStop frames go out at once, before this returns)."""
        self._command("estop", lambda t: self.core.estop(t_s=t, source=source, why=why), flush=True)

    def clear_estop(self) -> None:
        self._command("clear_estop", lambda t: self.core.clear_estop(t_s=t), flush=True)

    def clear_faults(self, *, mask: int | None = None, node: TargetNode = TargetNode.ALL) -> None:
        """Clear fault bits on the boards (``mask``: the bits; None: all the DBC's clear_mask holds)."""
        self._command("clear_faults", lambda t: self.core.clear_faults(t_s=t, mask=mask, node=node))

    def call(self, fn: Callable[[BridgeCore, float], Any]) -> Any:
        """Run ``fn(core, t_s)`` on the loop thread (for drivers that need the core itself)."""
        return self._command("call", lambda t: fn(self.core, t))

    # -- state ----------------------------------------------------------------------------------------
    def _build(self) -> BridgeState:
        st = self.core.state()
        self._snap = (time.monotonic(), st)
        self._dirty = False
        return st

    def state(self, max_age_s: float | None = None) -> BridgeState:
        """An immutable snapshot, at most ``max_age_s`` old (default ``state_max_age_s``; 0: fresh)."""
        age = self.state_max_age_s if max_age_s is None else max_age_s
        snap = self._snap
        if snap is not None and not self._dirty and time.monotonic() - snap[0] <= age and self.runner.running:
            return snap[1]
        if self.runner.running:
            try:
                return self.runner.call(self._build, timeout_s=self.call_timeout_s)
            except InputError:
                if self.runner.running:
                    raise
        return self.core.state()   # not running: no loop thread touches the core

    def status(self) -> BridgeStatus:
        """State plus transport, timing and fan-out figures."""
        runner = self.runner
        st = self.state()
        rs = runner.stats
        last = self._port.last_wheel
        wheel = _payload_values(self.spec.frame("WheelCommand"), last[1]) if last is not None else None
        link = self._ground[0] if self._ground is not None else None
        counters = link.counters() if link is not None else None   # a frozen snapshot of its counter dict
        err = runner.error
        return BridgeStatus(
            t_s=rs.t_s, running=rs.running, state=st, buses=rs.buses, rx_frames=rs.rx_frames, tx_frames=rs.tx_frames,
            bus_errors=rs.bus_errors, reconnects=sum(b.reopens for b in rs.buses.values()),
            wake_late_p50_s=rs.wake_late_p50_s, wake_late_p99_s=rs.wake_late_p99_s, wake_late_max_s=rs.wake_late_max_s,
            last_wheel_command_rad_s=wheel, callbacks=self._fanout.callbacks, callback_errors=self._fanout.errors,
            fanout_dropped=self._fanout.dropped, switch_interval_s=self.switch_interval_s,
            rt_priority=self._rt_status, ground_link=counters,
            error=f"{type(err).__name__}: {err}" if err is not None else "")

    @property
    def bus_events(self) -> list[BridgeEvent]:
        """Bus down/up events seen so far (also delivered to ``event`` subscribers)."""
        return list(self._bus_events)

    # -- subscriptions --------------------------------------------------------------------------------
    def subscribe(self, topic: str, callback: Callable[[Any], None]) -> Subscription:
        """Call ``callback(value)`` from the fan-out thread on every new value of ``topic``
        (``odometry``, ``joints``, ``imu``, ``dose``, ``node``, ``event``). Returns a
        :class:`Subscription` (``cancel()``). Works before and while the bridge runs."""
        if topic not in TOPICS:
            raise InputError(f"topic = {topic!r}: must be one of {', '.join(TOPICS)}", field="topic", value=topic)
        if not callable(callback):
            raise InputError(f"callback {callback!r} is not callable", field="callback", value=callback)
        with self._sub_lock:
            fo = self._fanout
            fo.subs[topic] = fo.subs.get(topic, ()) + (callback,)
            hook = topic not in self._hooked
            self._hooked.add(topic)
        if hook:
            put = fo.hook(topic)
            if self.runner.running:
                self.runner.call(lambda: self.core.subscribe(topic, put), timeout_s=self.call_timeout_s)
            elif not self._started:
                self.core.subscribe(topic, put)
        return Subscription(self, topic, callback)

    def _unsubscribe(self, topic: str, callback: Callable[[Any], None]) -> None:
        with self._sub_lock:
            cbs = list(self._fanout.subs.get(topic, ()))
            if callback in cbs:
                cbs.remove(callback)
            self._fanout.subs[topic] = tuple(cbs)

    def __repr__(self) -> str:
        buses = ", ".join(f"{n}={c.describe()}" for n, c in self.bus_configs.items()) or ", ".join(self.core.channels)
        return f"Bridge({buses}, running={self.running})"
