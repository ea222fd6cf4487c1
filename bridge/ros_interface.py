"""What the ROS node does, without ROS: configuration, conversions, the arm's motion plans, the
services' semantics. :mod:`ammr.bridge.ros1_node` wires this to rospy (topics, services,
parameters); an rclpy node would be the same wiring over the same functions.

Nothing here imports rospy: it runs (and is tested) in the project's own environment. The node
is one more command source and state sink of the one real-time :class:`~ammr.bridge.runtime.Bridge`
(same core, transports and safety as ``ammr bridge``): commands go through the bridge's
thread-safe API, state comes from its subscriptions and snapshots.

Topics and types (ROS 1 names; the MCAP logs carry the same topics with the ROS 2 forms of the
same types): see :data:`PUBLISHED` and :data:`SUBSCRIBED`.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from ammr.errors import AmmrError, ConfigError, InputError
from ammr.firmware_spec.spec import Spec
from ammr.kinematics.arm import ArmKinematics
from ammr.kinematics.odometry import OdometryState
from ammr.kinematics.urdf import (BASE_LINK, DOSE_FRAME, IMU_FRAME, ODOM_FRAME, arm_joint_names, spec_urdf,
                                  wheel_joint_names)

from ammr.bridge.diagnostics import bridge_status, node_status
from ammr.bridge.state import BridgeState, JointStates, SafetyFlag

__all__ = ["PUBLISHED", "SUBSCRIBED", "SERVICES", "RosConfig", "RateGate", "WheelAngles", "JointStateBuilder",
           "quaternion_from_yaw", "matrix_from_pose", "imu_variances", "diagnostic_statuses", "JointTrajectoryPlan",
           "CartesianPlan", "MotionExecutor", "quaternion_from_matrix", "call_service", "DOSE_RATE_MSG", "robot_description"]

#: topic -> ROS 1 type the node publishes.
PUBLISHED: dict[str, str] = {
    "/odom": "nav_msgs/Odometry",
    "/tf": "tf2_msgs/TFMessage",
    "/joint_states": "sensor_msgs/JointState",
    "/imu": "sensor_msgs/Imu",
    "/dose_rate": "ammr_msgs/DoseRate",
    "/diagnostics": "diagnostic_msgs/DiagnosticArray",
}
#: topic -> ROS 1 type the node subscribes to.
SUBSCRIBED: dict[str, str] = {
    "/cmd_vel": "geometry_msgs/Twist",
    "/arm/joint_trajectory": "trajectory_msgs/JointTrajectory",
    "/arm/target_pose": "geometry_msgs/PoseStamped",
}
#: service (under the node's name) -> (ROS type, what it does).
SERVICES: dict[str, tuple[str, str]] = {
    "enable": ("std_srvs/Trigger", "enable every board (refused while the e-stop is latched)"),
    "disable": ("std_srvs/Trigger", "disable every board (zero twist, ModeRequest disable)"),
    "estop": ("std_srvs/Trigger", "emergency stop, latched until release_estop"),
    "release_estop": ("std_srvs/Trigger", "release the e-stop (disables first; enable again after)"),
    "clear_faults": ("std_srvs/Trigger", "FaultClear of every fault bit on every board"),
    "set_enabled": ("std_srvs/SetBool", "true: enable, false: disable"),
}

#: ``ammr_msgs/DoseRate`` in ROS 1 form (the MCAP logs' ``ammr_msgs/msg/DoseRate``, with ROS 1's
#: Header): no standard message carries a dose rate with its detector range and status. The node
#: builds the class at run time (genpy, as rosbag does for types it has not built), and the
#: md5sum is the one a catkin build of the same text gives (``bridge/ros1/ammr_msgs``).
DOSE_RATE_MSG = """\
# One reading of the dose-rate sensor (DBC frame DoseRate) and where the base was when it
# arrived. header.stamp: reception time; header.frame_id: the frame of position (odom).
uint8 RANGE_LOW=0
uint8 RANGE_MEDIUM=1
uint8 RANGE_HIGH=2
uint8 STATUS_OK=0
uint8 STATUS_OVERRANGE=1
uint8 STATUS_WARMING_UP=2
uint8 STATUS_FAULT=3
Header header
float64 dose_rate_usv_h
uint8 range
uint8 status
float64 integration_time_s
geometry_msgs/Point position
"""


def robot_description(spec: Spec) -> str:
    """The URDF the node sets as ``/robot_description`` (:func:`ammr.kinematics.urdf.spec_urdf`)."""
    return spec_urdf(spec)


# =============================================================================================
# Configuration (ROS private parameters)

@dataclass(frozen=True, slots=True)
class RosConfig:
    """The node's parameters (``~name`` on ROS, same names), checked by :meth:`checked`."""

    odom_frame: str = ODOM_FRAME
    base_frame: str = BASE_LINK
    imu_frame: str = IMU_FRAME
    dose_frame: str = ODOM_FRAME          # /dose_rate carries the reading's position in odom
    publish_tf: bool = True               # odom -> base_link on /tf
    odom_rate_hz: float = 50.0            # at most this often (the odometry runs at the encoder rate, 100 Hz)
    joint_state_rate_hz: float = 50.0     # (the arm reports at 125 Hz)
    imu_rate_hz: float = 100.0
    diagnostics_rate_hz: float = 1.0      # and at once on a node found/lost and on a bridge event
    stream_rate_hz: float = 50.0          # JointTrajectory / PoseStamped execution: targets per second
    cartesian_speed_m_s: float = 0.10     # a PoseStamped target is approached along a line at this speed
    cartesian_speed_rad_s: float = 0.50   # ... and turned at this angular speed (the slower one sets the time)
    enable_on_start: bool = False         # enable once every board is up (default: never by itself)
    enable_timeout_s: float = 10.0        # enable_on_start gives up after this (an error in the log)

    def checked(self) -> "RosConfig":
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(f.default, str):
                if not isinstance(v, str) or not v.strip("/ "):
                    raise ConfigError(f"~{f.name} = {v!r}: must be a frame id", field=f.name, value=v)
            elif isinstance(f.default, bool):
                if not isinstance(v, bool):
                    raise ConfigError(f"~{f.name} = {v!r}: must be true or false", field=f.name, value=v)
            else:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                    raise ConfigError(f"~{f.name} = {v!r}: must be a number > 0", field=f.name, value=v)
        return self

    @classmethod
    def from_params(cls, get: Callable[[str, Any], Any]) -> "RosConfig":
        """From a parameter getter ``get(name, default)`` (rospy.get_param("~" + name, default))."""
        kw = {}
        for f in fields(cls):
            v = get(f.name, f.default)
            if isinstance(f.default, float) and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            kw[f.name] = v
        return cls(**kw).checked()


class RateGate:
    """At most ``rate_hz`` passes per second of the caller's clock (drops the rest)."""

    __slots__ = ("period_s", "next_s")

    def __init__(self, rate_hz: float) -> None:
        self.period_s = 1.0 / rate_hz
        self.next_s = -math.inf

    def allow(self, t_s: float) -> bool:
        if t_s < self.next_s:
            return False
        # keep the grid (no drift), but never schedule into the past after a gap
        self.next_s = max(self.next_s + self.period_s, t_s + 0.5 * self.period_s) if self.next_s > -math.inf \
            else t_s + self.period_s
        return True


# =============================================================================================
# Conversions

def quaternion_from_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a rotation by ``yaw_rad`` about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw_rad), math.cos(0.5 * yaw_rad)


def matrix_from_pose(position_m: Sequence[float], quaternion_xyzw: Sequence[float], field: str = "pose") -> np.ndarray:
    """A 4x4 transform from a position and a quaternion (x, y, z, w); the quaternion is
    normalised, one of (near) zero length or anything not finite is refused."""
    p = np.asarray(position_m, dtype=float)
    q = np.asarray(quaternion_xyzw, dtype=float)
    if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise InputError(f"{field}: position {p.tolist()} and orientation {q.tolist()} must be finite",
                         field=field, value=(p.tolist(), q.tolist()))
    n = float(np.linalg.norm(q))
    if not 0.5 < n < 1.5:
        raise InputError(f"{field}.orientation = {q.tolist()}: not a unit quaternion (norm {n:.3g})",
                         field=f"{field}.orientation", value=q.tolist())
    x, y, z, w = q / n
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = p
    return T


def quaternion_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a rotation matrix (Shepperd's method: the largest diagonal term)."""
    m = np.asarray(R, dtype=float)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2]]))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = 0.25 * s
    q[j] = (m[j, i] + m[i, j]) / s
    q[k] = (m[k, i] + m[i, k]) / s
    q[3] = (m[k, j] - m[j, k]) / s
    return q[0], q[1], q[2], q[3]


class WheelAngles:
    """Each wheel's angle (rad, robot.toml wheel_order), accumulated from the odometry's decoded
    encoder increments, so ``/joint_states`` turns the wheels the way the encoders did."""

    def __init__(self, spec: Spec) -> None:
        self.rad_per_count = spec.robot.encoder.rad_per_count
        self.angle_rad = [0.0, 0.0, 0.0, 0.0]
        self.speed_rad_s: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)

    def update(self, od: OdometryState) -> None:
        k = self.rad_per_count
        self.angle_rad = [a + d * k for a, d in zip(self.angle_rad, od.delta_counts)]
        self.speed_rad_s = tuple(od.wheel_speeds_rad_s)


class JointStateBuilder:
    """``/joint_states``: the arm's joints (the logs' names) then the four wheels; effort is the
    arm's motor current in A (as in the logs; the boards report no torque), NaN for the wheels."""

    def __init__(self, spec: Spec) -> None:
        self.names = tuple(arm_joint_names(spec.robot)) + tuple(wheel_joint_names(spec.robot))
        self.n_arm = spec.robot.arm.n_joints

    def build(self, joints: JointStates | None, wheels: WheelAngles) -> tuple[tuple[str, ...], list[float],
                                                                              list[float], list[float]]:
        if joints is None:
            q = [math.nan] * self.n_arm
            v = [math.nan] * self.n_arm
            e = [math.nan] * self.n_arm
        else:
            q, v, e = list(joints.position_rad), list(joints.velocity_rad_s), list(joints.current_a)
        return (self.names, q + list(wheels.angle_rad), v + list(wheels.speed_rad_s), e + [math.nan] * 4)


def imu_variances(spec: Spec) -> tuple[float, float]:
    """Per-axis variance of the gyro ((rad/s)^2) and the accelerometer ((m/s^2)^2) samples from
    robot.toml's noise densities and bandwidth (white noise; the turn-on bias is not in it)."""
    imu = spec.robot.imu
    bw = math.sqrt(imu.bandwidth_hz)
    return (imu.gyro_noise_density_rad_s_rthz * bw) ** 2, (imu.accel_noise_density_m_s2_rthz * bw) ** 2


def diagnostic_statuses(state: BridgeState, extra: Sequence[tuple[int, str, str, str, list[tuple[str, str]]]] = ()
                        ) -> list[tuple[int, str, str, str, list[tuple[str, str]]]]:
    """``(level, name, message, hardware_id, [(key, value)])`` per status: the bridge's and each
    board's, exactly what the MCAP logs' ``/diagnostics`` carries, plus ``extra`` (the node's own)."""
    return [bridge_status(state)] + [node_status(h) for h in state.nodes.values()] + list(extra)


# =============================================================================================
# The arm's motions

class JointTrajectoryPlan:
    """A trajectory_msgs/JointTrajectory as a function of time: joint positions interpolated
    linearly between the points (``time_from_start``), starting from where the arm is commanded
    now. The bridge then rate-limits each target to the joint velocity and acceleration limits and
    sends it as one synchronised set; the plan itself is refused whole if a point leaves the joint
    limits, names unknown or missing joints, or goes back in time.

    ``names``: the message's joint names (any order, all of the arm's); ``points``: ``(positions,
    time_from_start_s)``; ``q_start_rad``: the arm's commanded (or measured) joints.
    """

    def __init__(self, spec: Spec, names: Sequence[str], points: Sequence[tuple[Sequence[float], float]],
                 q_start_rad: Sequence[float]) -> None:
        arm_names = arm_joint_names(spec.robot)
        n = len(arm_names)
        names = list(names)
        unknown = [j for j in names if j not in arm_names]
        missing = [j for j in arm_names if j not in names]
        if unknown or missing or len(set(names)) != len(names):
            raise InputError(f"joint_names {names}: must name each of {', '.join(arm_names)} once"
                             + (f" (unknown: {', '.join(unknown)})" if unknown else "")
                             + (f" (missing: {', '.join(missing)})" if missing else ""),
                             field="joint_names", value=names)
        if not points:
            raise InputError("points: the trajectory has no points", field="points", value=[])
        order = [names.index(j) for j in arm_names]
        lim = spec.joint_limits
        times = [0.0]
        qs = [tuple(float(v) for v in q_start_rad)]
        for k, (pos, t) in enumerate(points):
            if len(pos) != len(names):
                raise InputError(f"points[{k}].positions has {len(pos)} values for {len(names)} joints",
                                 field=f"points[{k}].positions", value=list(pos))
            q = tuple(float(pos[i]) for i in order)
            for j, v in enumerate(q):
                if not math.isfinite(v) or not lim.position_min_rad[j] <= v <= lim.position_max_rad[j]:
                    raise InputError(f"points[{k}] {arm_names[j]} = {v!r} rad: outside the joint limits "
                                     f"[{lim.position_min_rad[j]:.4f}, {lim.position_max_rad[j]:.4f}]",
                                     field=f"points[{k}].positions", value=v)
            t = float(t)
            if not math.isfinite(t) or t < times[-1] or (t == times[-1] and k > 0):
                raise InputError(f"points[{k}].time_from_start = {t!r} s: must increase (previous {times[-1]} s)",
                                 field=f"points[{k}].time_from_start", value=t)
            if k == 0 and t == 0.0:
                qs[0] = q              # a first point at t = 0 replaces the start
                continue
            times.append(t)
            qs.append(q)
        if len(times) == 1:
            times.append(0.0)
            qs.append(qs[0])
        self.times_s = np.array(times)
        self.q_rad = np.array(qs)
        self.n = n

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    @property
    def goal_rad(self) -> tuple[float, ...]:
        return tuple(float(v) for v in self.q_rad[-1])

    def sample(self, t_s: float) -> tuple[float, ...]:
        """Joint targets at ``t_s`` since the start (the last point after the end)."""
        ts = self.times_s
        if t_s >= ts[-1]:
            return self.goal_rad
        if t_s <= 0:
            return tuple(float(v) for v in self.q_rad[0])
        k = int(np.searchsorted(ts, t_s, side="right")) - 1
        span = ts[k + 1] - ts[k]
        u = (t_s - ts[k]) / span if span > 0 else 1.0
        return tuple(float(v) for v in self.q_rad[k] + u * (self.q_rad[k + 1] - self.q_rad[k]))


def _rotvec(R: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle) of a rotation matrix, robust near 0 and pi."""
    c = max(-1.0, min(1.0, 0.5 * (np.trace(R) - 1.0)))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:      # near pi: the axis from the symmetric part
        B = 0.5 * (R + np.eye(3))
        i = int(np.argmax(np.diag(B)))
        axis = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
        if axis @ w < 0:
            axis = -axis
        return axis * angle
    return w * (angle / (2.0 * math.sin(angle)))


def _rotation(rv: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.eye(3)
    k = rv / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


class CartesianPlan:
    """A geometry_msgs/PoseStamped target approached along a straight line (and the shortest
    rotation, at constant rates) from the tool's commanded pose; each sample goes to the bridge's
    IK stream (solution selection and flip guard). The duration is the longer of distance /
    ``speed_m_s`` and angle / ``speed_rad_s`` (at least one sample period)."""

    def __init__(self, T_start: np.ndarray, T_goal: np.ndarray, speed_m_s: float, speed_rad_s: float,
                 min_duration_s: float = 0.0) -> None:
        self.T_start = np.array(T_start, dtype=float)
        self.T_goal = np.array(T_goal, dtype=float)
        self._dp = self.T_goal[:3, 3] - self.T_start[:3, 3]
        self._rv = _rotvec(self.T_start[:3, :3].T @ self.T_goal[:3, :3])
        self.distance_m = float(np.linalg.norm(self._dp))
        self.angle_rad = float(np.linalg.norm(self._rv))
        self.duration_s = max(self.distance_m / speed_m_s, self.angle_rad / speed_rad_s, min_duration_s)

    def sample(self, t_s: float) -> np.ndarray:
        u = 1.0 if self.duration_s <= 0 else min(max(t_s / self.duration_s, 0.0), 1.0)
        if u >= 1.0:
            return self.T_goal.copy()
        T = np.eye(4)
        T[:3, :3] = self.T_start[:3, :3] @ _rotation(u * self._rv)
        T[:3, 3] = self.T_start[:3, 3] + u * self._dp
        return T


class MotionExecutor:
    """Runs the arm's current plan (a :class:`JointTrajectoryPlan` or a :class:`CartesianPlan`) at
    ``rate_hz`` in its own thread, through the bridge's API (``set_joint_targets`` /
    ``stream_pose``). A new plan replaces the running one. A refusal (the IK stream's flip guard,
    an unreachable pose, the bridge stopping) ends the plan and is kept in :attr:`status`
    ``(level, message)`` for ``/diagnostics``; ``on_result(ok, message)`` is told too."""

    def __init__(self, bridge: Any, spec: Spec, rate_hz: float, *,
                 on_result: Callable[[bool, str], None] | None = None, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self.bridge = bridge
        self.spec = spec
        self.period_s = 1.0 / rate_hz
        self.kin = ArmKinematics.from_spec(spec.robot.arm)
        self.on_result = on_result
        self.clock = clock
        self._lock = threading.Lock()
        self._plan: tuple[str, Any, float] | None = None      # (kind, plan, start time)
        self.status: tuple[int, str] = (0, "idle")
        self.completed = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- what the arm is commanded to now
    def q_now(self) -> tuple[float, ...]:
        st = self.bridge.state()
        if st.arm is not None and st.arm.q_commanded_rad is not None:
            return tuple(st.arm.q_commanded_rad)
        if st.joints is not None and all(math.isfinite(v) for v in st.joints.position_rad):
            return tuple(st.joints.position_rad)
        raise InputError("no joint state from the arm yet", field="arm", value=None)

    def start_trajectory(self, names: Sequence[str], points: Sequence[tuple[Sequence[float], float]]) -> str:
        plan = JointTrajectoryPlan(self.spec, names, points, self.q_now())
        self._set("trajectory", plan)
        return f"trajectory of {len(points)} points over {plan.duration_s:.2f} s"

    def start_pose(self, T_base_tool: np.ndarray, speed_m_s: float, speed_rad_s: float) -> str:
        T_start = self.kin.fk(self.q_now())
        self.kin.ik(T_base_tool)     # unreachable targets are refused now, not halfway there
        st = self.bridge.state()
        if st.arm is not None and st.arm.mode == "stopped":
            self.bridge.restart_pose_stream()
        plan = CartesianPlan(T_start, T_base_tool, speed_m_s, speed_rad_s, min_duration_s=self.period_s)
        self._set("pose", plan)
        return f"pose target {plan.distance_m:.3f} m / {math.degrees(plan.angle_rad):.1f} deg in {plan.duration_s:.2f} s"

    def _set(self, kind: str, plan: Any) -> None:
        with self._lock:
            self._plan = (kind, plan, self.clock())
            self.status = (0, f"{kind} running")

    def cancel(self, why: str) -> None:
        with self._lock:
            if self._plan is not None:
                self._plan = None
                self.status = (1, f"cancelled: {why}")

    def step(self) -> None:
        """One sample of the running plan (the thread calls it every period)."""
        with self._lock:
            current = self._plan
        if current is None:
            return
        kind, plan, t0 = current
        t = self.clock() - t0
        try:
            if kind == "trajectory":
                self.bridge.set_joint_targets(plan.sample(t))
            else:
                self.bridge.stream_pose(plan.sample(t))
        except AmmrError as exc:
            self._finish(current, False, f"{kind} stopped: {exc}")
            return
        if t >= plan.duration_s:
            self._finish(current, True, f"{kind} done ({plan.duration_s:.2f} s)")

    def _finish(self, current: Any, ok: bool, message: str) -> None:
        with self._lock:
            if self._plan is not current:
                return            # replaced meanwhile
            self._plan = None
            self.status = (0 if ok else 1, message)
            if ok:
                self.completed += 1
        if self.on_result is not None:
            self.on_result(ok, message)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="ammr-ros-motion", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        nxt = self.clock()
        while not self._stop.is_set():
            self.step()
            nxt += self.period_s
            delay = nxt - self.clock()
            if delay < -self.period_s:      # fell behind (a slow call): restart the grid
                nxt = self.clock()
                delay = 0.0
            self._stop.wait(max(delay, 0.0))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)


# =============================================================================================
# Services

def _enable_detail(bridge: Any) -> str:
    st = bridge.state()
    down = [n.name for n in st.nodes.values() if not n.alive]
    return "enabled" + (f" (no heartbeat from {', '.join(down)}: it is enabled when it comes up)" if down else "")


_SERVICE_CALLS: Mapping[str, tuple[Callable[[Any], None], Callable[[Any], str]]] = {
    "enable": (lambda b: b.enable(), _enable_detail),
    "disable": (lambda b: b.disable(), lambda b: "disabled"),
    "estop": (lambda b: b.estop(why="ROS service"), lambda b: "e-stop latched (release_estop, then enable)"),
    "release_estop": (lambda b: b.clear_estop(), lambda b: "e-stop released; the boards are disabled: enable again"),
    "clear_faults": (lambda b: b.clear_faults(), lambda b: "fault clear sent to every board"),
}


def call_service(bridge: Any, name: str, value: bool | None = None) -> tuple[bool, str]:
    """Run service ``name`` (:data:`SERVICES`) on the bridge: ``(success, message)``, the message
    being the refusal's reason (the bridge's error text) when it fails."""
    if name == "set_enabled":
        name = "enable" if value else "disable"
    if name not in _SERVICE_CALLS:
        return False, f"unknown service {name!r}"
    do, detail = _SERVICE_CALLS[name]
    if name == "enable" and bridge.state().flags & SafetyFlag.ESTOP:
        return False, "enable refused: the e-stop is latched; call release_estop first"
    try:
        do(bridge)
    except AmmrError as exc:
        return False, f"{name} refused: {exc}"
    return True, detail(bridge)

