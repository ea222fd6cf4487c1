"""BridgeCore: the robot-side bridge as a pure state machine (time + frames/commands in ->
frames/state out). The same code runs on the robot (realtime runner on SocketCAN) and in the HIL
suites (lockstep runner against the emulated plant).

Commands in (the API below; every call takes the time ``t_s`` of the request on the runner's
clock): body twist in ``base_link`` or ``odom``, joint targets, a Cartesian pose stream (IK +
solution selection), enable/disable, e-stop and its release, fault clear.

Frames out (``poll``), at the spec rates, E2E counters and CRCs filled by the codec: the host
heartbeat; WheelCommand from the twist through the mecanum IK; JointCommand_1..6 plus ArmSync
with one ``set_id`` per set; event frames (EStop repeated ``[frames.EStop] repeat`` times,
ModeRequest, FaultClear) as soon as they are asked for.

Safety, all numbers from the spec: an input timeout on the twist (``[limits.base]
twist_timeout_s`` -> zero twist; a later fresh twist resumes — no NaN ever enters, so no NaN can
lock the output); twist limits (the API refuses a twist beyond them) and acceleration ramps;
wheel speeds scaled down together if one would exceed ``[limits.wheels] speed_max_rad_s``; joint
targets rate-limited to the joint velocity/acceleration limits; an IK stream that would flip a
branch or leave the workspace stops the arm stream (the arm holds the last good target) and says
why; a node whose heartbeat is lost puts its subsystem in its safe state, and when it returns the
bridge re-enables it (``[reactions.heartbeat_lost] resume = on_enable``); an e-stop from any source
is latched until :meth:`clear_estop`.

Bad input from the bus never stops the loop: unknown, malformed, stale or corrupt frames are
counted (``state().rx``) and skipped. Valid feedback that no command can follow is not an error
either: a measured joint angle outside the command's range (JointState carries +-2147 rad, a
JointCommand the joint limits) holds the arm (no arm commands, ``SafetyFlag.ARM_FEEDBACK_OUT_OF_RANGE``
and an ``arm_held`` event) while everything else goes on. Bad input through the API raises one clear
:class:`~ammr.errors.InputError` naming the field and value.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ammr.clock import Ticker
from ammr.errors import (
    CrcError,
    DecodeError,
    DlcError,
    E2EError,
    InputError,
    KinematicsError,
    ProtocolError,
)
from ammr.firmware_spec.spec import Spec
from ammr.kinematics.arm import ArmKinematics
from ammr.kinematics.mecanum import MecanumKinematics
from ammr.kinematics.odometry import OdometryFlag, SampleClock, WheelOdometry
from ammr.kinematics.planar import IntegrationMethod, Twist2D, twist_world_to_body
from ammr.kinematics.selection import IKStream, SelectionResult
from ammr.protocol.codec import Codec
from ammr.protocol.frame import Frame
from ammr.protocol.messages import (
    ArmStatus,
    ArmSync,
    DoseRate,
    EStop,
    EstopSource,
    FaultClear,
    Heartbeat,
    ImuAccel,
    ImuGyro,
    JointCommand,
    JointState,
    ModeRequest,
    NodeState,
    RequestedMode,
    TargetNode,
    WheelCommand,
    WheelEncoders,
    WheelStatus,
)

from ammr.bridge.state import (
    ArmStreamStatus,
    BaseStatus,
    BridgeEvent,
    BridgeState,
    DoseSample,
    ImuSample,
    JointStates,
    NodeHealth,
    RxCounters,
    SafetyFlag,
)

__all__ = ["BridgeCore", "BridgeOptions", "TOPICS"]

TOPICS = ("odometry", "joints", "imu", "dose", "node", "event")
_STREAM_JITTER = 1.5   # tolerance of the pose stream's step check for a caller's timing jitter
_MAX_PERIODS_FROM_COUNTS = 8   # after a longer silence the frame is either the time's count or 1..8 late ones


@dataclass(frozen=True, slots=True)
class BridgeOptions:
    """Choices that are the bridge's, not the firmware's (the spec has the firmware's)."""

    odometry_method: IntegrationMethod = "exact"
    ik_k1: float = 0.5                       # eqs 10-11: weight of the previous solution (k2 = 1 - k1)
    auto_reenable: bool = True               # re-enable a node that returns after a loss
    max_events: int = 10_000                 # the event log keeps the newest this many


class _Node:
    """Host-side bookkeeping for one board."""

    __slots__ = ("name", "node_id", "state", "last_hb_s", "uptime_s", "heartbeats", "alive", "lost_count",
                 "faults", "mode", "board_crc", "board_seq", "tx_err", "rx_err", "hb_frame", "last_reenable_s",
                 "status_t_s")

    def __init__(self, name: str, node_id: int, hb_frame: str) -> None:
        self.name, self.node_id, self.hb_frame = name, node_id, hb_frame
        self.state: NodeState | None = None
        self.last_hb_s = -math.inf
        self.uptime_s = 0.0
        self.heartbeats = 0
        self.alive = False
        self.lost_count = 0
        self.faults = 0
        self.mode: int | None = None
        self.board_crc = self.board_seq = self.tx_err = self.rx_err = 0
        self.last_reenable_s = -math.inf
        self.status_t_s = -math.inf   # time of its last status frame (WheelStatus / ArmStatus)


#: An e-stop release is re-sent this often until every board with a status frame reports its
#: e-stop released (two status periods, [frames.WheelStatus] / [frames.ArmStatus] 0.1 s, plus
#: margin), at most this many times; then the bridge gives up with an event naming the boards.
ESTOP_RELEASE_RETRY_S = 0.25
ESTOP_RELEASE_TRIES = 8


class BridgeCore:
    """The bridge (an :class:`~ammr.protocol.frame.Endpoint` named "host")."""

    name = "host"

    def __init__(self, spec: Spec | None = None, *, options: BridgeOptions | None = None, t0_s: float = 0.0) -> None:
        if spec is None:
            from ammr.firmware_spec import default_spec

            spec = default_spec()
        self.spec = spec
        self.options = options or BridgeOptions()
        self.channels = spec.nodes["host"].buses
        self.codec = Codec(spec)
        robot = spec.robot
        self.mecanum = MecanumKinematics(robot.base)
        self.arm_kin = ArmKinematics.from_spec(robot.arm)
        # Wheels by name (spec.wheel_fields): the kinematics number them in robot.toml wheel_order,
        # the DBC names them (speed_fl_rad_s, count_rl, ...); these map one onto the other.
        self._wheel_cmd_args = operator.itemgetter(*spec.wheel_positions("WheelCommand"))
        self._encoder_counts = operator.attrgetter(*spec.wheel_fields("WheelEncoders"))
        enc = spec.frame("WheelEncoders")
        self.odometry = WheelOdometry(self.mecanum, counts_per_wheel_rev=robot.encoder.counts_per_wheel_rev,
                                      counter_modulus=1 << enc.payload_signals[0].length,
                                      method=self.options.odometry_method, nominal_period_s=enc.period_s,
                                      max_wheel_speed_rad_s=2 * spec.wheel_limits.speed_max_rad_s,
                                      # the board slews its drives at this: bounds a wheel's travel over a gap
                                      max_wheel_accel_rad_s2=spec.wheel_limits.accel_max_rad_s2)
        self._bus = {name: spec.frame(name).bus[0] for name in spec.frames}
        self._hb_timeout_s = spec.frame(spec.nodes["host"].heartbeat).timeout_s
        # a status that arrives half a status period after an e-stop frame was sent was made
        # after the board had it (behaviour.toml [frames.WheelStatus] / [frames.ArmStatus] period_s)
        self._status_grace_s = 0.5 * min(spec.frame(f).period_s for f in ("WheelStatus", "ArmStatus"))
        self._hb_period_s = spec.frame(spec.nodes["host"].heartbeat).period_s
        up = spec.frame(spec.nodes["host"].heartbeat).signal("uptime_s")
        self._uptime_wrap_s = (up.raw_max + 1) * up.scale   # the uptime signal's range
        self._periods = {
            "heartbeat": spec.frame(spec.nodes["host"].heartbeat).period_s,
            "wheel": spec.frame("WheelCommand").period_s,
            "arm": spec.frame("ArmSync").period_s,
        }
        self._ticks = {k: Ticker(p, t0_s) for k, p in self._periods.items()}
        self.t0_s = t0_s
        self.t_s = t0_s
        self._outbox: list[tuple[Any, str | None]] = []   # event messages (msg, bus or None = all)
        self._nodes = {n.name: _Node(n.name, n.node_id, n.heartbeat)
                       for n in spec.nodes.values() if n.name != "host"}
        self._node_by_id = {n.node_id: n for n in self._nodes.values()}
        self._subs: dict[str, list[Callable[[Any], None]]] = {t: [] for t in TOPICS}
        self.events: list[BridgeEvent] = []
        self._rx = {"frames": 0, "unknown_id": 0, "bad_dlc": 0, "decode_errors": 0, "e2e_crc_errors": 0,
                    "e2e_seq_errors": 0, "not_for_host": 0}
        self.tx_frames = 0
        self._host_rx = frozenset(f.frame_id for f in spec.frames.values() if "host" in f.receivers)
        # Commands and safety state.
        self.enabled = False
        self.estop_latched = False
        self._release: dict[str, Any] | None = None   # an e-stop release awaiting the boards' confirmation
        self._engage: dict[str, Any] | None = None    # an e-stop in force: when it was last sent, to whom again
        # Boards that were off the bus around the last release (they missed it): it is sent to
        # each again, addressed to it, when it is back -- also to a board that reports no
        # e-stop state (the sensor), which the status-based confirmation cannot see.
        self._missed_release: set[str] = set()
        self._t_release = -math.inf
        self._flags = SafetyFlag.DISABLED
        self._twist_req = (0.0, 0.0, 0.0)          # body frame, validated
        self._twist_req_t = -math.inf
        self._twist_cmd = (0.0, 0.0, 0.0)
        self._wheel_cmd = (0.0, 0.0, 0.0, 0.0)
        self._arm_mode = "idle"
        self._arm_reason = ""
        self._q_target: tuple[float, ...] | None = None   # where the arm should go (API)
        self._q_cmd: list[float] | None = None            # what was last commanded (rate limited)
        self._v_cmd: list[float] = [0.0] * robot.arm.n_joints
        self._ik: IKStream | None = None
        self._stream_t = -math.inf                        # time of the last accepted pose
        self._set_id = 0
        sid = spec.frame("ArmSync").signal("set_id")
        self._set_id_modulus = sid.raw_max - sid.raw_min + 1     # the DBC's set_id width (4 bits: 16)
        self._clear_mask_all = spec.frame("FaultClear").signal("clear_mask").raw_max
        # Latest feedback.
        self._joint_pos = [math.nan] * robot.arm.n_joints
        self._joint_vel = [0.0] * robot.arm.n_joints
        self._joint_cur = [0.0] * robot.arm.n_joints
        self._joint_stat = [0] * robot.arm.n_joints
        self._joint_seen = 0
        self._joints: JointStates | None = None
        self._gyro: tuple[float, float, float, int] | None = None
        self._imu: ImuSample | None = None
        self._dose: DoseSample | None = None
        self._bus_voltage: float | None = None
        # The wheel board samples its encoders on its own timer: the velocity is the increments
        # over that period (SampleClock), not over the jittered time between two receptions.
        self._enc_clock = SampleClock(enc.period_s)
        self._enc_period_s = enc.period_s
        self._fault_names = {g: {b: n for n, b in bits.items()} for g, bits in spec.faults.items()}
        # The velocity feed-forward is saturated to its signal's range (the DBC's, not a number here).
        self._vff_max = spec.frame("JointCommand_1").signal("velocity_ff_rad_s").maximum
        # The angles a JointCommand can hold: the joint limits (robot.toml) inside the command
        # signal's range (the DBC). JointState reports a wider range (+-2147 rad on the wire).
        jl = spec.joint_limits
        self._q_cmd_range: tuple[tuple[float, float], ...] = tuple(
            (max(jl.position_min_rad[j], spec.frame(f"JointCommand_{j + 1}").signal("position_rad").minimum),
             min(jl.position_max_rad[j], spec.frame(f"JointCommand_{j + 1}").signal("position_rad").maximum))
            for j in range(robot.arm.n_joints))
        self._arm_hold_why = ""                           # why the arm is held (feedback out of range)

    # =========================================================================================
    # API: commands
    def set_twist(self, vx_m_s: float, vy_m_s: float, wz_rad_s: float, *, t_s: float, frame: str = "base_link") -> None:
        """Request a twist (m/s, m/s, rad/s) of ``base_link``, its components along ``frame``
        ("base_link" or "odom"). Refused (InputError) if not finite or if a component is beyond
        its ``[limits.base]`` limit in the frame it is given in.

        The limits are the base's, per axis of ``base_link`` (behaviour.toml ``[limits.base]``).
        An odom-frame twist is checked against them as given (what the caller can know), then
        turned into ``base_link`` at the current heading; where that exceeds an axis limit (e.g.
        (1.2, 1.2) m/s at 45 deg is 1.70 m/s along x) its linear part is scaled down to fit,
        keeping the direction of travel, and ``SafetyFlag.TWIST_LIMITED`` says so. Refusing it
        instead would make a valid request fail or pass with the robot's heading."""
        values = (vx_m_s, vy_m_s, wz_rad_s)
        names = ("vx_m_s", "vy_m_s", "wz_rad_s")
        for name, v in zip(names, values):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"twist {name} = {v!r}: must be a finite number", field=name, value=v)
        if frame not in ("odom", "base_link"):
            raise InputError(f"twist frame = {frame!r}: must be 'base_link' or 'odom'", field="frame", value=frame)
        lim = self.spec.base_limits
        vmaxes = (lim.vx_max_m_s, lim.vy_max_m_s, lim.wz_max_rad_s)
        for name, v, vmax in zip(names, values, vmaxes):
            if abs(v) > vmax + 1e-12:
                raise InputError(f"twist {name} = {v!r} ({frame}) is beyond its limit +-{vmax} ([limits.base] in "
                                 "the spec)", field=name, value=v)
        t = self._time(t_s)
        limited = False
        if frame == "odom":
            body = twist_world_to_body(Twist2D(*values), self.odometry.pose.yaw_rad)
            vx, vy = body.vx_m_s, body.vy_m_s
            k = min(1.0, lim.vx_max_m_s / abs(vx) if vx else 1.0, lim.vy_max_m_s / abs(vy) if vy else 1.0)
            if k < 1.0:
                vx, vy, limited = vx * k, vy * k, True
            values = (vx, vy, body.wz_rad_s)
        if limited and not self._flags & SafetyFlag.TWIST_LIMITED:
            self._event(t, "twist_limited", f"odom twist ({values[0]:.3f}, {values[1]:.3f}) m/s in base_link "
                                            "after scaling to [limits.base]")
        self._flags = self._flags | SafetyFlag.TWIST_LIMITED if limited else self._flags & ~SafetyFlag.TWIST_LIMITED
        self._twist_req = (float(values[0]), float(values[1]), float(values[2]))
        self._twist_req_t = t

    def stop_base(self, *, t_s: float) -> None:
        """Zero twist now (the ramp still applies). (:meth:`Bridge.stop` is another thing: it ends
        the bridge's runtime.)"""
        self._flags &= ~SafetyFlag.TWIST_LIMITED
        self._twist_req = (0.0, 0.0, 0.0)
        self._twist_req_t = self._time(t_s)

    def set_joint_targets(self, q_rad: Sequence[float], *, t_s: float) -> None:
        """Move the arm to ``q_rad`` (6 angles, rad, within robot.toml's limits). The command
        stream approaches it within the joint velocity and acceleration limits."""
        q = self._check_q(q_rad, "q_rad")
        self._time(t_s)
        self._q_target = q
        self._arm_mode = "joints"
        self._arm_reason = ""
        self._ik = None
        self._flags &= ~SafetyFlag.ARM_STREAM_STOPPED

    def stream_pose(self, T_base_tool: Any, *, t_s: float) -> SelectionResult:
        """One sample of a Cartesian stream: ``T_base_tool`` (4x4, in ``base_link``) -> IK,
        solution selection, then the joint command. A branch flip, an unreachable pose or a step
        beyond the joint limits stops the arm stream (the arm holds) and raises the reason;
        :meth:`set_joint_targets` or :meth:`restart_pose_stream` starts again."""
        t = self._time(t_s)
        if self._arm_mode == "stopped":
            raise KinematicsError(f"the arm stream is stopped ({self._arm_reason}); restart it first",
                                  field="arm_stream", value=self._arm_reason)
        if self._ik is None:
            q0 = self._q_cmd if self._q_cmd is not None else self._measured_q()
            if q0 is None:
                raise InputError("no joint state from the arm yet: cannot start a pose stream", field="arm_stream",
                                 value=None)
            bad = self._out_of_command_range(q0)
            if bad is not None:
                raise InputError(f"cannot start a pose stream from the measured joints: {bad}", field="arm_stream",
                                 value=tuple(q0))
            # A timed stream: the prediction is a velocity times the actual step (paper eq. 10,
            # corrected), so an irregular pose stream is predicted right too.
            self._ik = IKStream(self.arm_kin, q0, k1=self.options.ik_k1,
                                max_step_rad=self.spec.joint_limits.stream_max_step_rad, on_flip="raise",
                                time_s=t - self._periods["arm"])
        try:
            res = self._ik.update(T_base_tool, time_s=t)
        except KinematicsError as exc:
            self._stop_arm_stream(t, f"{type(exc).__name__}: {exc}")
            raise
        # A step faster than the joint's velocity limit would be clamped by the firmware and
        # leave the arm behind the stream, so it stops the stream instead. The step is judged over
        # the time since the previous pose (at least one command period, the stream's own rate),
        # with _STREAM_JITTER for a caller whose timing wobbles by up to half a period.
        dt = max(self._periods["arm"], t - self._stream_t) if self._arm_mode == "pose" else math.inf
        vmax = self.spec.joint_limits.velocity_max_rad_s
        ref = self._q_target if self._q_target is not None else self._ik.q_rad
        for j, (a, b) in enumerate(zip(res.q_rad, ref)):
            if abs(a - b) > vmax[j] * dt * _STREAM_JITTER:
                self._stop_arm_stream(t, f"q{j + 1} would step {abs(a - b):.4f} rad in {dt:.4f} s "
                                         f"(limit {vmax[j] * dt:.4f})")
                raise KinematicsError(f"pose stream too fast: q{j + 1} steps {abs(a - b):.4f} rad in {dt:.4f} s",
                                      field="T_base_tool", value=j + 1)
        self._stream_t = t
        self._q_target = tuple(res.q_rad)
        self._arm_mode = "pose"
        return res

    def restart_pose_stream(self, *, t_s: float) -> None:
        """Leave the stopped state; the next :meth:`stream_pose` starts from the commanded joints."""
        self._time(t_s)
        self._ik = None
        self._arm_mode = "joints" if self._q_target is not None else "idle"
        self._arm_reason = ""
        self._flags &= ~SafetyFlag.ARM_STREAM_STOPPED

    def enable(self, *, t_s: float) -> None:
        """Enable every board (ModeRequest enable). Refused while the e-stop is latched."""
        t = self._time(t_s)
        if self.estop_latched:
            raise InputError("enable refused: the e-stop is latched; clear_estop() first", field="estop", value=True)
        self.enabled = True
        self._flags &= ~SafetyFlag.DISABLED
        self._twist_req, self._twist_req_t = (0.0, 0.0, 0.0), t
        for n in self._nodes.values():
            n.last_reenable_s = t  # give the boards one heartbeat timeout to follow this request
        self._queue(ModeRequest(TargetNode.ALL, RequestedMode.ENABLE))
        self._event(t, "enable")

    def disable(self, *, t_s: float) -> None:
        t = self._time(t_s)
        self.enabled = False
        self._flags |= SafetyFlag.DISABLED
        self._twist_req = self._twist_cmd = (0.0, 0.0, 0.0)
        self._queue(ModeRequest(TargetNode.ALL, RequestedMode.DISABLE))
        self._event(t, "disable")

    def estop(self, *, t_s: float, source: EstopSource = EstopSource.HOST_API, why: str = "") -> None:
        """Emergency stop from any source: latched here and on every board."""
        t = self._time(t_s)
        if not self.estop_latched:
            self._event(t, "estop", f"{EstopSource(source).name.lower()} {why}".strip())
        self.estop_latched = True
        self._missed_release.clear()
        self._flags |= SafetyFlag.ESTOP
        self._twist_req = self._twist_cmd = (0.0, 0.0, 0.0)
        self._send_estop(EstopSource(source))
        self._engage = {"t0": t, "sent": t, "next": t + ESTOP_RELEASE_RETRY_S, "source": EstopSource(source),
                        "reasserts": 0, "why": ""}

    def _send_estop(self, source: EstopSource) -> None:
        # [frames.EStop] repeat: the event frame goes out this many times (new counter each time).
        for _ in range(self.spec.frame("EStop").repeat):
            self._queue(EStop(1, source))

    def _reassert_estop(self, t: float, why: str) -> None:
        """Send the e-stop again: a board reports it unlatched (rebooted, or every copy lost)."""
        eng = self._engage
        assert eng is not None
        self._send_estop(eng["source"])
        eng["sent"], eng["next"] = t, t + ESTOP_RELEASE_RETRY_S
        eng["reasserts"] += 1
        self._flags |= SafetyFlag.ESTOP_MISMATCH
        if why != eng["why"]:      # a board that stays unlatched is reported once, retried always
            eng["why"] = why
            self._event(t, "estop_reassert", why)

    def _check_engaged(self, t: float) -> None:
        """While the e-stop is in force, every board must report it latched in a status received
        after the last e-stop frame went out. One that reports otherwise (it rebooted, which clears
        its latch) or reports nothing (every copy was lost, or its status is) gets the e-stop
        again, every ESTOP_RELEASE_RETRY_S until it agrees; ESTOP_MISMATCH says so meanwhile. A
        board off the bus is retried too: the frames cost nothing, and it latches when it is back."""
        eng = self._engage
        if eng is None or not self.estop_latched:
            return
        grace = self._status_grace_s
        unlatched = [name for name in ("wheel", "arm")
                     if (n := self._nodes.get(name)) is not None
                     and (n.status_t_s <= eng["sent"] + grace or not n.faults & (1 << self.spec.faults[name]["estop"]))]
        if not unlatched:
            if eng["why"] and self._release is None:
                self._flags &= ~SafetyFlag.ESTOP_MISMATCH
                self._event(t, "estop_confirmed", f"after {eng['reasserts']} re-assertion(s)")
                eng["why"] = ""
            return
        if t >= eng["next"]:
            self._reassert_estop(t, f"{', '.join(unlatched)} not confirmed latched")

    def clear_estop(self, *, t_s: float) -> None:
        """Release the e-stop: disable first ([estop] release_requires_disabled), then FaultClear
        with clear_estop. The boards come back pre-operational; :meth:`enable` again."""
        t = self._time(t_s)
        self.disable(t_s=t)
        self._queue(FaultClear(TargetNode.ALL, 1, 0))
        self.estop_latched = False
        self._engage = None
        self._t_release = t
        self._missed_release = {n.name for n in self._nodes.values() if not n.alive}
        self._flags &= ~SafetyFlag.ESTOP
        self._event(t, "estop_cleared")
        # Confirmed by the boards' own status (their e-stop fault bit), retried until then: a
        # lost disable or FaultClear must not leave a board latched while the bridge is not.
        self._release = {"t0": t, "next": t + ESTOP_RELEASE_RETRY_S, "tries": 1}

    def _boards_latched(self, since_s: float) -> list[str]:
        """Boards whose latest status (received after ``since_s``) reports the e-stop latched,
        and boards with no status since then (not yet confirmed) -- a lost one included: a board
        that was off the bus (bus-off, unplugged) when the release went out missed it, and is
        still latched when it comes back."""
        out = []
        for name in ("wheel", "arm"):
            n = self._nodes.get(name)
            if n is None:
                continue
            if (not n.alive or n.status_t_s <= since_s
                    or n.faults & (1 << self.spec.faults[name]["estop"])):
                out.append(name)
        return out

    def _check_release(self, t: float) -> None:
        rel = self._release
        if rel is None or self.estop_latched:
            return
        latched = self._boards_latched(rel["t0"])
        if not latched:
            self._release = None
            if self._flags & SafetyFlag.ESTOP_MISMATCH:
                self._flags &= ~SafetyFlag.ESTOP_MISMATCH
            self._event(t, "estop_release_confirmed", f"after {rel['tries']} attempt(s)")
            return
        if t < rel["next"]:
            return
        self._flags |= SafetyFlag.ESTOP_MISMATCH
        if not any(self._nodes[name].alive for name in latched):
            rel["next"] = t + ESTOP_RELEASE_RETRY_S   # off the bus: retried when one is back (no try counted)
            return
        if rel["tries"] >= ESTOP_RELEASE_TRIES:
            if not rel.get("gave_up"):
                rel["gave_up"] = True
                self._event(t, "estop_release_failed", f"{', '.join(latched)} not confirmed released after "
                            f"{rel['tries']} attempts over {t - rel['t0']:.2f} s")
            rel["next"] = t + ESTOP_RELEASE_RETRY_S   # keep watching: the flag clears when they agree
            return
        rel["tries"] += 1
        rel["next"] = t + ESTOP_RELEASE_RETRY_S
        self._queue(ModeRequest(TargetNode.ALL, RequestedMode.DISABLE))
        self._queue(FaultClear(TargetNode.ALL, 1, 0))
        self._event(t, "estop_release_retry", f"attempt {rel['tries']}: {', '.join(latched)} not confirmed released")

    def clear_faults(self, *, t_s: float, mask: int | None = None, node: TargetNode = TargetNode.ALL) -> None:
        t = self._time(t_s)
        full = self._clear_mask_all       # every bit of the DBC's clear_mask
        if mask is None:
            mask = full
        if isinstance(mask, bool) or not (isinstance(mask, int) and 0 <= mask <= full):
            raise InputError(f"fault mask = {mask!r}: must be an integer 0..0x{full:X}", field="mask", value=mask)
        self._queue(FaultClear(node, 0, mask))
        self._event(t, "fault_clear", f"mask 0x{mask:04X}")

    #: Flags owned by drivers outside the core (set_external_flag); today the MAVLink link's.
    EXTERNAL_FLAGS = SafetyFlag.GCS_LOST

    def set_external_flag(self, flag: SafetyFlag, on: bool, *, t_s: float, why: str = "") -> None:
        """Set or clear a flag a driver owns (``EXTERNAL_FLAGS``: GCS_LOST, by the MAVLink link).
        Only reported here (state().flags, an event on each change: ``gcs_lost`` /
        ``gcs_lost_cleared``); the driver takes its own action (the link stops the base)."""
        if not isinstance(flag, SafetyFlag) or not flag or flag & ~self.EXTERNAL_FLAGS:
            raise InputError(f"flag = {flag!r}: only {self.EXTERNAL_FLAGS!r} can be set from outside the core",
                             field="flag", value=flag)
        t = self._time(t_s)
        was = bool(self._flags & flag)
        if on:
            self._flags |= flag
        else:
            self._flags &= ~flag
        if was != bool(on):
            name = (flag.name or str(int(flag))).lower()
            self._event(t, name if on else f"{name}_cleared", why)

    def subscribe(self, topic: str, callback: Callable[[Any], None]) -> None:
        """Call ``callback(value)`` on every new value of ``topic`` (one of TOPICS), from the
        thread that drives the core. Keep it short; the runtime offers a threaded fan-out."""
        if topic not in self._subs:
            raise InputError(f"topic = {topic!r}: must be one of {', '.join(TOPICS)}", field="topic", value=topic)
        self._subs[topic].append(callback)

    # =========================================================================================
    # API: state
    def state(self) -> BridgeState:
        t = self.t_s
        nodes = {}
        for n in self._nodes.values():
            chk = self.codec.checkers.get(n.hb_frame)
            group = self._fault_names.get(n.name, {})
            nodes[n.name] = NodeHealth(
                n.name, n.node_id, n.state, n.alive, t - n.last_hb_s if n.heartbeats else math.inf, n.uptime_s,
                n.heartbeats, chk.repeated if chk else 0, chk.wrong_sequence if chk else 0,
                chk.crc_errors if chk else 0, n.tx_err, n.rx_err, n.faults,
                tuple(group[b] for b in sorted(group) if n.faults & (1 << b)), n.mode, n.board_crc, n.board_seq,
                n.lost_count)
        return BridgeState(
            t_s=t, enabled=self.enabled, flags=self._flags, odometry=self.odometry.state, joints=self._joints,
            imu=self._imu, dose=self._dose, nodes=nodes,
            base=BaseStatus(self._twist_req, self._twist_cmd, self._wheel_cmd),
            arm=ArmStreamStatus(self._arm_mode, tuple(self._q_cmd) if self._q_cmd is not None else None,
                                self._arm_reason or self._arm_hold_why),
            rx=RxCounters(**self._rx), tx_frames=self.tx_frames, bus_voltage_v=self._bus_voltage)

    @property
    def flags(self) -> SafetyFlag:
        return self._flags

    # =========================================================================================
    # Endpoint
    def next_wakeup_s(self) -> float:
        if self._outbox:
            return -math.inf
        tk = self._ticks
        t = tk["heartbeat"].due_s
        w, a = tk["wheel"].due_s, tk["arm"].due_s
        if w < t:
            t = w
        if a < t:
            t = a
        for n in self._nodes.values():
            if n.alive and n.last_hb_s + self._hb_timeout_s < t:
                t = n.last_hb_s + self._hb_timeout_s + 1e-9
        return t

    def poll(self, t_s: float) -> list[Frame]:
        self.t_s = t_s
        out: list[Frame] = []
        self._check_nodes(t_s)
        self._check_release(t_s)
        self._check_engaged(t_s)
        for msg, bus in self._outbox:
            out.extend(self._frames(msg, t_s, bus))
        self._outbox.clear()
        tk = self._ticks
        if tk["heartbeat"].due_s <= t_s:
            up = t_s - self.t0_s
            out.extend(self._frames(Heartbeat(0, NodeState.OPERATIONAL if self.enabled else NodeState.PRE_OPERATIONAL,
                                              round(up % self._uptime_wrap_s, 3), 0, 0), t_s, None))
            tk["heartbeat"].fire(t_s)
        if tk["wheel"].due_s <= t_s:
            dt = self._periods["wheel"]
            tk["wheel"].fire(t_s)
            if self._base_active():
                out.extend(self._frames(self._wheel_command(t_s, dt), t_s, self._bus["WheelCommand"]))
            else:
                self._twist_cmd, self._wheel_cmd = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)
        if tk["arm"].due_s <= t_s:
            dt = self._periods["arm"]
            tk["arm"].fire(t_s)
            if self._arm_active():
                out.extend(self._arm_commands(t_s, dt))
        self.tx_frames += len(out)
        return out

    def on_frame(self, frame: Frame) -> None:
        rx = self._rx
        rx["frames"] += 1
        fid = frame.arbitration_id
        t = frame.timestamp_s
        if t > self.t_s:
            self.t_s = t
        if fid not in self._host_rx:
            if self.codec.knows(fid):
                rx["not_for_host"] += 1   # another node's traffic (e.g. our own commands echoed)
            else:
                rx["unknown_id"] += 1
            return
        try:
            msg = self.codec.decode(fid, frame.data, t)
        except CrcError:
            rx["e2e_crc_errors"] += 1
            return
        except E2EError:
            rx["e2e_seq_errors"] += 1
            return
        except DlcError:
            rx["bad_dlc"] += 1
            return
        except (DecodeError, ProtocolError):
            rx["decode_errors"] += 1
            return
        handler = self._handlers.get(msg.__class__)
        if handler is not None:
            handler(self, msg, t)

    # =========================================================================================
    # Feedback handlers
    def _on_heartbeat(self, msg: Heartbeat, t: float) -> None:
        n = self._node_by_id.get(msg.node)
        if n is None:
            return
        rebooted = n.heartbeats and msg.uptime_s + 1e-3 < n.uptime_s
        n.state, n.uptime_s, n.last_hb_s = msg.node_state, msg.uptime_s, t
        n.tx_err, n.rx_err = msg.can_tx_errors, msg.can_rx_errors
        n.heartbeats += 1
        if not n.alive:
            n.alive = True
            self._flags &= ~self._lost_flag(n.name)
            self._event(t, "node_alive", f"{n.name} {msg.node_state.name.lower()}")
            self._emit("node", n.name)
            if n.name in self._missed_release:
                self._missed_release.discard(n.name)
                if not self.estop_latched:   # the operator's release, to the board that missed it
                    self._queue(ModeRequest(TargetNode(n.node_id), RequestedMode.DISABLE))
                    self._queue(FaultClear(TargetNode(n.node_id), 1, 0))
                    self._event(t, "estop_release_resent", n.name)
        if rebooted:
            self._event(t, "node_rebooted", n.name)
            if self.estop_latched and self._engage is not None:
                # a reboot clears a board's latch ([estop]): the e-stop in force goes to it again now
                self._reassert_estop(t, f"{n.name} rebooted during the e-stop")
            if n.name == "wheel":
                self.odometry.reset(self.odometry.pose)  # its counters restarted: keep the pose, new reference
                self._enc_clock.reset()                  # and its sample timer
        if (self.options.auto_reenable and self.enabled and not self.estop_latched
                and msg.node_state == NodeState.PRE_OPERATIONAL and t - n.last_reenable_s >= self._hb_timeout_s):
            # [reactions.heartbeat_lost] resume = on_enable: a board that came back (or dropped to
            # pre-operational after losing us) is enabled again; its commands restart from zero.
            n.last_reenable_s = t
            self._queue(ModeRequest(TargetNode(n.node_id), RequestedMode.ENABLE))
            self._event(t, "reenable", n.name)

    def _on_encoders(self, msg: WheelEncoders, t: float) -> None:
        # Each frame is the board's next sample (or a later one after a loss): stamped with its
        # sample time and integrated over whole sample periods, so a frame received late, or
        # two handed over together, still gives the velocity the counts say.
        counts = self._encoder_counts(msg)
        try:
            n = self._enc_clock.periods(t)
            if n >= 2:
                n = self._encoder_periods(counts, n)
            t_sample, periods = self._enc_clock.update(t, periods=n or None)
            st = self.odometry.update(t_sample, counts, dt_s=periods * self._enc_period_s if periods else None)
        except InputError:
            self._rx["decode_errors"] += 1
            return
        if st.flags & (OdometryFlag.ALIAS_CORRECTED | OdometryFlag.ALIAS_AMBIGUOUS):
            # Say so: a gap of lost encoder frames long enough for the 16-bit counters to wrap.
            how = "ambiguous" if st.flags & OdometryFlag.ALIAS_AMBIGUOUS else "corrected"
            self._event(t, "odometry_alias", f"{how}: {st.dt_s:.3f} s without encoder samples, "
                                             f"increments {st.delta_counts}")
        self._emit("odometry", st)

    def _encoder_periods(self, counts: tuple[int, int, int, int], n_time: int) -> int:
        """How many sample periods a frame that arrived ``n_time`` (>= 2) periods after the previous
        one covers. By time alone the next sample delivered late (a loop that woke late: the
        next frame then comes right behind it) and a later one after a lost frame look the same;
        the increments do not: the count k in 1..n_time whose per-period increments are nearest
        the previous step's. A tie (standing still) keeps what the time says. Over a long gap the
        counters may have wrapped (383 mm of travel on the default robot), so each candidate k is
        judged on the increments unwrapped toward the previous rate times k (as the odometry
        integrates them): a frame held back 0.45 s is one period, not 46 wrapped ones."""
        prev = self.odometry.state
        d = self.odometry.increments(counts)
        if prev is None or d is None or prev.dt_s <= 0.0:
            return n_time
        k_prev = prev.dt_s / self._enc_period_s
        rate = [x / k_prev for x in prev.delta_counts]
        m = self.odometry.counter_modulus

        def misfit(k: int) -> float:
            return max(abs((di + m * round((ri * k - di) / m)) / k - ri) for di, ri in zip(d, rate))

        # The time's count, or a frame that is late by up to _MAX_PERIODS_FROM_COUNTS periods'
        # worth of catching up (a longer silence is a loss, or one frame held back); min keeps
        # the first of equals: the largest k.
        candidates = (n_time, *range(min(n_time - 1, _MAX_PERIODS_FROM_COUNTS), 0, -1))
        return min(candidates, key=misfit)

    def _on_joint_state(self, msg: JointState, t: float) -> None:
        j = msg.joint - 1
        self._joint_pos[j] = msg.position_rad
        self._joint_vel[j] = msg.velocity_rad_s
        self._joint_cur[j] = msg.current_a
        self._joint_stat[j] = msg.joint_status
        self._joint_seen |= 1 << j
        if j == len(self._joint_pos) - 1:
            complete = self._joint_seen == (1 << len(self._joint_pos)) - 1
            self._joint_seen = 0
            self._joints = JointStates(t, tuple(self._joint_pos), tuple(self._joint_vel), tuple(self._joint_cur),
                                       tuple(self._joint_stat), complete)
            self._emit("joints", self._joints)

    def _on_gyro(self, msg: ImuGyro, t: float) -> None:
        self._gyro = (msg.gyro_x_rad_s, msg.gyro_y_rad_s, msg.gyro_z_rad_s, msg.sample_counter)

    def _on_accel(self, msg: ImuAccel, t: float) -> None:
        g = self._gyro
        if g is None or g[3] != msg.sample_counter:
            return  # pair gyro and accel of the same sample only
        self._imu = ImuSample(t, g[:3], (msg.accel_x_m_s2, msg.accel_y_m_s2, msg.accel_z_m_s2), msg.sample_counter)
        self._emit("imu", self._imu)

    def _on_dose(self, msg: DoseRate, t: float) -> None:
        p = self.odometry.pose
        self._dose = DoseSample(t, msg.dose_rate_usv_h, int(msg.dose_range), int(msg.dose_status),
                                msg.integration_time_s, (p.x_m, p.y_m))
        self._emit("dose", self._dose)

    def _on_wheel_status(self, msg: WheelStatus, t: float) -> None:
        n = self._nodes["wheel"]
        n.faults, n.mode, n.status_t_s = msg.faults, int(msg.drive_mode), t
        n.board_crc, n.board_seq = msg.e2e_crc_errors, msg.e2e_seq_errors
        self._bus_voltage = msg.bus_voltage_v

    def _on_arm_status(self, msg: ArmStatus, t: float) -> None:
        n = self._nodes["arm"]
        n.faults, n.mode, n.status_t_s = msg.faults, int(msg.arm_mode), t
        n.board_crc, n.board_seq = msg.e2e_crc_errors, msg.e2e_seq_errors

    _handlers: dict[type, Callable[["BridgeCore", Any, float], None]] = {
        Heartbeat: _on_heartbeat, WheelEncoders: _on_encoders, JointState: _on_joint_state, ImuGyro: _on_gyro,
        ImuAccel: _on_accel, DoseRate: _on_dose, WheelStatus: _on_wheel_status, ArmStatus: _on_arm_status,
    }

    # =========================================================================================
    # Command generation
    def _base_active(self) -> bool:
        n = self._nodes.get("wheel")
        return self.enabled and not self.estop_latched and n is not None and n.alive

    def _arm_step(self, q: Sequence[float], v: Sequence[float], dt: float) -> tuple[list[float], list[float], bool]:
        """One command period of the arm stream from the commanded state (``q``, ``v``) toward the
        target (none: hold at ``q_cmd``), every joint within its velocity and acceleration limits."""
        target = self._q_target if self._q_target is not None else tuple(self._q_cmd or q)
        jl = self.spec.joint_limits
        q_out, v_out, limited = [], [], False
        for j in range(len(q)):
            q_new, v_new, lim = _limited_step(q[j], v[j], target[j], jl.velocity_max_rad_s[j],
                                              jl.acceleration_max_rad_s2[j], dt)
            q_out.append(q_new)
            v_out.append(v_new)
            limited |= lim
        return q_out, v_out, limited

    def arm_step_from(self, q: Sequence[float], v: Sequence[float]) -> tuple[list[float], list[float]] | None:
        """The arm command one period after the commanded state (``q``, ``v``) -- what :meth:`poll`
        would send next had it sent that state last. Changes nothing. None while the core sends no
        arm command (disabled, e-stopped, the arm board lost, nothing known of the arm yet).

        Why: a sender with a clock of its own (the kernel's broadcast manager, runtime/bcm.py)
        decides which set goes out before the next; stepping from *that* set keeps every step on
        the wire within the joints' limits whatever the two clocks do."""
        if self._q_cmd is None or not self._arm_active() or self._arm_hold_why:
            return None
        q_new, v_new, _ = self._arm_step(q, v, self._periods["arm"])
        return q_new, v_new

    def arm_resync(self, q: Sequence[float], v: Sequence[float]) -> None:
        """The arm was last commanded (``q``, ``v``) (the set a sender with its own clock put where
        the core's would go, :meth:`arm_step_from`): the stream continues from there."""
        if self._q_cmd is not None and len(q) == len(self._q_cmd) == len(v):
            self._q_cmd[:] = [float(x) for x in q]
            self._v_cmd[:] = [float(x) for x in v]

    def _arm_active(self) -> bool:
        n = self._nodes.get("arm")
        return self.enabled and not self.estop_latched and n is not None and n.alive

    def _wheel_command(self, t: float, dt: float) -> WheelCommand:
        lim = self.spec.base_limits
        req = self._twist_req
        flags = self._flags & ~(SafetyFlag.TWIST_TIMEOUT | SafetyFlag.TWIST_ACCEL_LIMITED | SafetyFlag.WHEEL_LIMITED)
        if t - self._twist_req_t > lim.twist_timeout_s:
            # Input-side timeout: zero twist; the stored request is replaced, so nothing stale
            # (and never a NaN) is sent when commands resume.
            if req != (0.0, 0.0, 0.0):
                self._event(t, "twist_timeout", f"no twist for {t - self._twist_req_t:.3f} s")
            req = self._twist_req = (0.0, 0.0, 0.0)
            flags = (flags | SafetyFlag.TWIST_TIMEOUT) & ~SafetyFlag.TWIST_LIMITED
        # Wheel limit first, on the request: scale the whole twist (not single wheels) so the
        # robot keeps its direction of travel. The feasible twists form a convex set, so the
        # ramp below (a step toward a feasible target from a feasible command) stays feasible.
        limit = self.spec.wheel_limits.speed_max_rad_s
        w_req = self.mecanum.wheel_matrix @ np.array(req)
        wmax = float(np.max(np.abs(w_req)))
        if wmax > limit:
            k = limit / wmax
            req = (req[0] * k, req[1] * k, req[2] * k)
            flags |= SafetyFlag.WHEEL_LIMITED
        # Acceleration ramp: linear (vector) and angular.
        vx0, vy0, wz0 = self._twist_cmd
        dvx, dvy, dwz = req[0] - vx0, req[1] - vy0, req[2] - wz0
        dv = math.hypot(dvx, dvy)
        dv_max = lim.accel_max_m_s2 * dt
        if dv > dv_max:
            dvx, dvy = dvx * dv_max / dv, dvy * dv_max / dv
            flags |= SafetyFlag.TWIST_ACCEL_LIMITED
        dw_max = lim.alpha_max_rad_s2 * dt
        if abs(dwz) > dw_max:
            dwz = math.copysign(dw_max, dwz)
            flags |= SafetyFlag.TWIST_ACCEL_LIMITED
        cmd = (vx0 + dvx, vy0 + dvy, wz0 + dwz)
        w = self.mecanum.wheel_matrix @ np.array(cmd)
        if float(np.max(np.abs(w))) > limit:  # rounding at the boundary only
            w = np.clip(w, -limit, limit)
        self._flags = flags
        self._twist_cmd = cmd
        self._wheel_cmd = tuple(float(x) for x in w)  # type: ignore[assignment]
        return WheelCommand(*self._wheel_cmd_args(self._wheel_cmd))

    def _arm_commands(self, t: float, dt: float) -> list[Frame]:
        if self._q_cmd is None:
            q0 = self._measured_q()
            if q0 is None:
                return []  # nothing known yet: nothing to hold
            bad = self._out_of_command_range(q0)
            if bad is not None:
                # The command stream starts where the arm is, and this angle has no JointCommand
                # (7.0 rad is valid JointState but beyond the joint limits and the +-6.3 rad of
                # the command). Not wrapped: the board's positions are multi-turn (limits +-2 pi,
                # robot.toml), so 7.0 - 2 pi is a different place, a full turn away; not clamped:
                # that commands a move to the limit nobody asked for. So no arm command at all:
                # the board's own watchdog holds the joints ([reactions.arm_watchdog]
                # hold_position), the flag and an event say why, and the stream starts once the
                # measured joints are back in range. Wheels, heartbeat and events go on.
                self._arm_hold_why = bad
                if not self._flags & SafetyFlag.ARM_FEEDBACK_OUT_OF_RANGE:   # one event per hold, not per tick
                    self._flags |= SafetyFlag.ARM_FEEDBACK_OUT_OF_RANGE
                    self._event(t, "arm_held", f"{bad}: no arm command, the board holds the joints")
                return []
            if self._flags & SafetyFlag.ARM_FEEDBACK_OUT_OF_RANGE:
                self._flags &= ~SafetyFlag.ARM_FEEDBACK_OUT_OF_RANGE
                self._arm_hold_why = ""
                self._event(t, "arm_hold_released", "measured joints within the command range again")
            self._q_cmd = list(q0)
            self._v_cmd = [0.0] * len(q0)
        q_new, v_new, limited = self._arm_step(self._q_cmd, self._v_cmd, dt)
        self._q_cmd[:], self._v_cmd[:] = q_new, v_new
        q = self._q_cmd
        v = self._v_cmd
        if limited:
            self._flags |= SafetyFlag.JOINT_LIMITED
        else:
            self._flags &= ~SafetyFlag.JOINT_LIMITED
        self._set_id = (self._set_id + 1) % self._set_id_modulus
        out: list[Frame] = []
        sid = self._set_id
        cap = self._vff_max
        # One alive counter for the whole set (behaviour.toml [frames.ArmSync]): the ArmSync's
        # next counter, written into every JointCommand of the set too, so the board can tell a
        # target sent for this set from one sent 16 sets (one set_id wrap) earlier.
        set_ctr = self.codec.tx_counters["ArmSync"][0]
        for j in range(len(q)):
            out.extend(self._frames(JointCommand(j + 1, sid, q[j], max(-cap, min(cap, v[j]))), t,
                                    self._bus[f"JointCommand_{j + 1}"], counter=set_ctr))
        out.extend(self._frames(ArmSync(sid, (1 << len(q)) - 1), t, self._bus["ArmSync"]))
        return out

    # =========================================================================================
    # Node monitoring
    def _check_nodes(self, t: float) -> None:
        for n in self._nodes.values():
            if n.alive and t - n.last_hb_s > self._hb_timeout_s:
                n.alive = False
                n.lost_count += 1
                self._flags |= self._lost_flag(n.name)
                self._event(t, "node_lost", f"{n.name}: no valid heartbeat for {t - n.last_hb_s:.3f} s")
                # (lost up to a heartbeat timeout, plus one heartbeat, before the bridge noticed)
                if not self.estop_latched and t - self._t_release <= self._hb_timeout_s + self._hb_period_s:
                    self._missed_release.add(n.name)   # it may have been off the bus when the release went out
                if n.name == "arm":
                    self._ik = None
                    self._q_cmd = None   # re-synchronise to the measured joints when it returns
                if n.name == "wheel":
                    self._twist_req = self._twist_cmd = (0.0, 0.0, 0.0)
                self._emit("node", n.name)

    @staticmethod
    def _lost_flag(name: str) -> SafetyFlag:
        return {"wheel": SafetyFlag.WHEEL_NODE_LOST, "arm": SafetyFlag.ARM_NODE_LOST,
                "sensor": SafetyFlag.SENSOR_NODE_LOST}.get(name, SafetyFlag.NONE)

    # =========================================================================================
    # helpers
    def _frames(self, msg: Any, t: float, bus: str | None, counter: int | None = None) -> list[Frame]:
        arb, data = self.codec.encode(msg, counter=counter)
        if bus is None:
            return [Frame(arb, data, t, ch) for ch in self.channels]
        return [Frame(arb, data, t, bus)]

    def _queue(self, msg: Any) -> None:
        frame = self.codec.frame_of(msg)
        node_bus = frame.bus[0] if len(frame.bus) == 1 else None
        self._outbox.append((msg, node_bus))

    def _stop_arm_stream(self, t: float, why: str) -> None:
        self._arm_mode = "stopped"
        self._arm_reason = why
        self._q_target = tuple(self._q_cmd) if self._q_cmd is not None else self._q_target
        self._flags |= SafetyFlag.ARM_STREAM_STOPPED
        self._event(t, "arm_stream_stopped", why)

    def _out_of_command_range(self, q: Sequence[float]) -> str | None:
        """None if a JointCommand can hold every angle of ``q``, else the first one that it cannot."""
        for j, (x, (lo, hi)) in enumerate(zip(q, self._q_cmd_range)):
            if not lo <= x <= hi:
                return f"measured q{j + 1} = {x:.6f} rad is outside the command range [{lo:.6f}, {hi:.6f}] rad"
        return None

    def _measured_q(self) -> tuple[float, ...] | None:
        if self._joints is None or any(math.isnan(x) for x in self._joints.position_rad):
            return None
        return self._joints.position_rad

    def _check_q(self, q_rad: Sequence[float], field: str) -> tuple[float, ...]:
        n = self.spec.robot.arm.n_joints
        try:
            q = tuple(float(x) for x in q_rad)
        except (TypeError, ValueError):
            raise InputError(f"{field} = {q_rad!r}: must be {n} numbers (rad)", field=field, value=q_rad) from None
        if len(q) != n:
            raise InputError(f"{field} has {len(q)} values: must be {n}", field=field, value=q)
        jl = self.spec.joint_limits
        for j, x in enumerate(q):
            if not math.isfinite(x):
                raise InputError(f"{field}[{j}] (q{j + 1}) = {x!r}: must be finite", field=f"{field}[{j}]", value=x)
            if not jl.position_min_rad[j] <= x <= jl.position_max_rad[j]:
                raise InputError(f"{field}[{j}] (q{j + 1}) = {x!r} is outside the joint limits "
                                 f"[{jl.position_min_rad[j]}, {jl.position_max_rad[j]}] rad", field=f"{field}[{j}]",
                                 value=x)
        return q

    def _time(self, t_s: float) -> float:
        if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            raise InputError(f"t_s = {t_s!r}: must be a finite time in seconds", field="t_s", value=t_s)
        return float(t_s)

    def _event(self, t: float, kind: str, detail: str = "") -> None:
        ev = BridgeEvent(t, kind, detail)
        self.events.append(ev)
        if len(self.events) > self.options.max_events:
            del self.events[: len(self.events) - self.options.max_events]
        self._emit("event", ev)

    def _emit(self, topic: str, value: Any) -> None:
        for cb in self._subs[topic]:
            cb(value)


def _limited_step(q: float, v: float, target: float, vmax: float, amax: float, dt: float) -> tuple[float, float, bool]:
    """One command-period step toward ``target`` with |v| <= vmax and |dv| <= amax dt per step,
    braking on the discrete stopping curve so it lands on a still target exactly. Returns
    (q, v, limited); the step is ``q_new - q = v_new dt`` always, so the command stream's first and
    second differences (what the arm board checks, [faults.arm] velocity/acceleration_clamped) are
    ``v`` and ``dv``, both within the limits whatever the targets do (a target that jumps, or two
    stream poses in one period: it overshoots and comes back rather than stopping dead).

    The curve (as the board's interpolator): braking from ``v1`` in steps of ``a dt`` covers
    ``dt ((n+1) v1 - a dt n (n+1) / 2)``, so the largest ``v1`` that stops within ``d`` is
    ``u(d) = d / ((n+1) dt) + a dt n / 2``, ``n = floor(sqrt(1/4 + 2 d / (a dt^2)) - 1/2)``. (The
    continuous ``sqrt(2 a d)`` and "land, v = 0" it replaces needed up to 2x the limit.)"""
    e = target - q
    a_dt = amax * dt
    if e == 0.0 and v == 0.0:
        return q, 0.0, False
    d = abs(e)
    if d <= a_dt * dt:
        vd, land = e / dt, True          # on the target in this step, if the velocity allows it
    else:
        n = math.floor(math.sqrt(0.25 + 2.0 * d / (a_dt * dt)) - 0.5)
        vd, land = math.copysign(d / ((n + 1) * dt) + a_dt * n * 0.5, e), False
    limited = False
    if vd > vmax:
        vd, land, limited = vmax, False, True
    elif vd < -vmax:
        vd, land, limited = -vmax, False, True
    dv = vd - v
    if dv > a_dt:
        v += a_dt
        limited = True
    elif dv < -a_dt:
        v -= a_dt
        limited = True
    else:
        v = vd
        if land:
            return target, v, limited and d > 1e-9
    return q + v * dt, v, limited and d > 1e-9
