"""The bridge as a ROS 1 node (rospy): the topic, service and parameter wiring over
:mod:`ammr.bridge.ros_interface` (which has the conversions, the arm's plans and the services'
semantics, and no rospy).

This module imports rospy and the ROS message packages at import time: only ``ammr ros``
(:mod:`ammr.tools.ros_cmd`) imports it, lazily, in a Python that has them (Debian's
``python3-rospy`` & co. for ``/usr/bin/python3``; README "ROS").

The node is one more command source and state sink of the one real-time
:class:`~ammr.bridge.runtime.Bridge`: ``/cmd_vel`` goes to ``Bridge.set_twist`` (the core's twist
timeout zeroes a silent ``/cmd_vel``), a JointTrajectory to ``set_joint_targets`` sample by sample
and a PoseStamped to the IK stream (``stream_pose``) along a line, from a motion thread; the
bridge's subscriptions (its fan-out thread) publish ``/odom``, ``/tf``, ``/joint_states``,
``/imu`` and ``/dose_rate``; ``/diagnostics`` comes from state snapshots. SIGINT/SIGTERM (what
roslaunch sends) and a ROS shutdown request run the bridge's controlled stop (zero twist until a
zero WheelCommand is on the bus, then disable) before the node exits.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

import genpy.dynamic
import rosgraph
import rospy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseStamped, TransformStamped, Twist
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Header
from std_srvs.srv import SetBool, SetBoolResponse, Trigger, TriggerResponse
from tf2_msgs.msg import TFMessage
from trajectory_msgs.msg import JointTrajectory

from ammr.errors import AmmrError
from ammr.protocol.messages import NodeState

from ammr.bridge.ros_interface import (DOSE_RATE_MSG, SERVICES, JointStateBuilder, MotionExecutor, RateGate,
                                       RosConfig, WheelAngles, call_service, diagnostic_statuses, imu_variances,
                                       matrix_from_pose, quaternion_from_yaw, robot_description)

__all__ = ["Ros1Node", "dose_rate_class", "run_node"]

log = logging.getLogger(__name__)

NODE_NAME = "ammr_bridge"
_SEP = "=" * 80
_EVENT_LEVEL = {"estop": "error", "node_lost": "warn", "node_rebooted": "warn", "arm_stream_stopped": "warn",
                "arm_held": "warn", "twist_timeout": "warn", "gcs_lost": "warn", "bus_down": "warn"}


def dose_rate_class() -> type:
    """The ``ammr_msgs/DoseRate`` message class, generated from its text (as rosbag does for a
    type that was not built), with ROS 1's Header and Point as dependencies."""
    text = (DOSE_RATE_MSG + f"{_SEP}\nMSG: std_msgs/Header\n{Header._full_text}\n"
            f"{_SEP}\nMSG: geometry_msgs/Point\n{Point._full_text}\n")
    return genpy.dynamic.generate_dynamic("ammr_msgs/DoseRate", text)["ammr_msgs/DoseRate"]


class Ros1Node:
    """Publishers, subscribers and services of the node on ``bridge`` (call before
    ``bridge.start()``; :meth:`started` once it runs)."""

    def __init__(self, bridge: Any, config: RosConfig) -> None:
        self.bridge = bridge
        self.cfg = config
        self.spec = spec = bridge.spec
        self.t0_ros_s = 0.0                          # ROS time at the bridge's t = 0
        self.joint_builder = JointStateBuilder(spec)
        self.wheels = WheelAngles(spec)
        self._wheels_lock = threading.Lock()
        self._gyro_var, self._accel_var = imu_variances(spec)
        self._gates = {"odom": RateGate(config.odom_rate_hz), "joints": RateGate(config.joint_state_rate_hz),
                       "imu": RateGate(config.imu_rate_hz)}
        self._diag_gate = RateGate(config.diagnostics_rate_hz)
        self._diag_lock = threading.Lock()
        self.counters = {"cmd_vel": 0, "cmd_vel_refused": 0, "trajectories": 0, "poses": 0, "motions_refused": 0}
        self.last_refusal = ""
        self.DoseRate = dose_rate_class()

        self.urdf = robot_description(spec)
        rospy.set_param("robot_description", self.urdf)

        self.pub_odom = rospy.Publisher("odom", Odometry, queue_size=20)
        self.pub_tf = rospy.Publisher("/tf", TFMessage, queue_size=50)
        self.pub_joints = rospy.Publisher("joint_states", JointState, queue_size=20)
        self.pub_imu = rospy.Publisher("imu", Imu, queue_size=50)
        self.pub_dose = rospy.Publisher("dose_rate", self.DoseRate, queue_size=10)
        self.pub_diag = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=10)

        self.motion = MotionExecutor(bridge, spec, config.stream_rate_hz, on_result=self._motion_result)
        self._subs = [rospy.Subscriber("cmd_vel", Twist, self._on_cmd_vel, queue_size=1),
                      rospy.Subscriber("arm/joint_trajectory", JointTrajectory, self._on_trajectory, queue_size=1),
                      rospy.Subscriber("arm/target_pose", PoseStamped, self._on_target_pose, queue_size=1)]
        self._services = []
        for name, (kind, _what) in SERVICES.items():
            if kind == "std_srvs/SetBool":
                self._services.append(rospy.Service(f"~{name}", SetBool, self._set_bool_handler(name)))
            else:
                self._services.append(rospy.Service(f"~{name}", Trigger, self._trigger_handler(name)))

        bridge.subscribe("odometry", self._on_odometry)
        bridge.subscribe("joints", self._on_joints)
        bridge.subscribe("imu", self._on_imu)
        bridge.subscribe("dose", self._on_dose)
        bridge.subscribe("event", self._on_event)
        bridge.subscribe("node", lambda _name: self.publish_diagnostics())

    # -- lifecycle --------------------------------------------------------------------------------
    def started(self) -> None:
        """The bridge runs: map its clock onto ROS time, start the motion thread."""
        self.t0_ros_s = rospy.get_time() - self.bridge.t_s
        self.motion.start()

    def close(self) -> None:
        """Stop taking commands (subscribers, services, the motion thread)."""
        for s in self._subs:
            s.unregister()
        for s in self._services:
            s.shutdown("ammr bridge stopping")
        self.motion.stop()

    def stamp(self, t_s: float) -> rospy.Time:
        return rospy.Time.from_sec(self.t0_ros_s + t_s)

    # -- commands in --------------------------------------------------------------------------------
    def _on_cmd_vel(self, msg: Twist) -> None:
        self.counters["cmd_vel"] += 1
        try:
            # REP 103: body frame (base_link), m/s and rad/s; a mecanum base has no z, roll or pitch
            self.bridge.set_twist(msg.linear.x, msg.linear.y, msg.angular.z)
        except AmmrError as exc:
            self.counters["cmd_vel_refused"] += 1
            self.last_refusal = f"/cmd_vel: {exc}"
            try:
                self.bridge.stop_base()      # a refused twist stops the base rather than keep the last one
            except AmmrError:
                pass
            rospy.logwarn_throttle(1.0, f"/cmd_vel refused: {exc}")

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        self.counters["trajectories"] += 1
        points = [(tuple(p.positions), p.time_from_start.to_sec()) for p in msg.points]
        try:
            what = self.motion.start_trajectory(list(msg.joint_names), points)
        except AmmrError as exc:
            self._refuse_motion(f"arm/joint_trajectory refused: {exc}")
            return
        rospy.loginfo(f"arm/joint_trajectory: {what}")

    def _on_target_pose(self, msg: PoseStamped) -> None:
        self.counters["poses"] += 1
        frame = msg.header.frame_id.lstrip("/")
        if frame not in ("", self.cfg.base_frame):
            self._refuse_motion(f"arm/target_pose refused: frame_id {msg.header.frame_id!r}; the arm's targets are "
                                f"in {self.cfg.base_frame}")
            return
        p, o = msg.pose.position, msg.pose.orientation
        try:
            T = matrix_from_pose((p.x, p.y, p.z), (o.x, o.y, o.z, o.w), "arm/target_pose.pose")
            what = self.motion.start_pose(T, self.cfg.cartesian_speed_m_s, self.cfg.cartesian_speed_rad_s)
        except AmmrError as exc:
            self._refuse_motion(f"arm/target_pose refused: {exc}")
            return
        rospy.loginfo(f"arm/target_pose: {what}")

    def _refuse_motion(self, why: str) -> None:
        self.counters["motions_refused"] += 1
        self.last_refusal = why
        self.motion.status = (1, why)
        rospy.logerr(why)
        self.publish_diagnostics()

    def _motion_result(self, ok: bool, message: str) -> None:
        (rospy.loginfo if ok else rospy.logwarn)(f"arm: {message}")
        self.publish_diagnostics()

    def _trigger_handler(self, name: str) -> Callable[[Any], TriggerResponse]:
        def handle(_req: Any) -> TriggerResponse:
            ok, message = call_service(self.bridge, name)
            (rospy.loginfo if ok else rospy.logwarn)(f"~{name}: {message}")
            return TriggerResponse(success=ok, message=message)
        return handle

    def _set_bool_handler(self, name: str) -> Callable[[Any], SetBoolResponse]:
        def handle(req: Any) -> SetBoolResponse:
            ok, message = call_service(self.bridge, name, bool(req.data))
            (rospy.loginfo if ok else rospy.logwarn)(f"~{name}({bool(req.data)}): {message}")
            return SetBoolResponse(success=ok, message=message)
        return handle

    # -- state out (the bridge's fan-out thread) ------------------------------------------------------
    def _on_odometry(self, od: Any) -> None:
        with self._wheels_lock:
            self.wheels.update(od)
        if not self._gates["odom"].allow(od.time_s):
            return
        cfg = self.cfg
        stamp = self.stamp(od.time_s)
        qx, qy, qz, qw = quaternion_from_yaw(od.pose.yaw_rad)
        msg = Odometry()
        msg.header.stamp = stamp
        msg.header.frame_id = cfg.odom_frame
        msg.child_frame_id = cfg.base_frame
        pose = msg.pose.pose
        pose.position.x, pose.position.y = od.pose.x_m, od.pose.y_m
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = qx, qy, qz, qw
        tw = msg.twist.twist       # the body twist, in child_frame_id (nav_msgs/Odometry)
        tw.linear.x, tw.linear.y, tw.angular.z = od.twist.vx_m_s, od.twist.vy_m_s, od.twist.wz_rad_s
        self.pub_odom.publish(msg)
        if cfg.publish_tf:
            tf = TransformStamped()
            tf.header.stamp = stamp
            tf.header.frame_id = cfg.odom_frame
            tf.child_frame_id = cfg.base_frame
            tf.transform.translation.x, tf.transform.translation.y = od.pose.x_m, od.pose.y_m
            r = tf.transform.rotation
            r.x, r.y, r.z, r.w = qx, qy, qz, qw
            self.pub_tf.publish(TFMessage([tf]))

    def _on_joints(self, js: Any) -> None:
        if not self._gates["joints"].allow(js.t_s):
            return
        with self._wheels_lock:
            names, q, v, e = self.joint_builder.build(js, self.wheels)
        msg = JointState()
        msg.header.stamp = self.stamp(js.t_s)
        msg.name, msg.position, msg.velocity, msg.effort = list(names), q, v, e
        self.pub_joints.publish(msg)

    def _on_imu(self, imu: Any) -> None:
        if not self._gates["imu"].allow(imu.t_s):
            return
        msg = Imu()
        msg.header.stamp = self.stamp(imu.t_s)
        msg.header.frame_id = self.cfg.imu_frame
        msg.orientation_covariance[0] = -1.0     # no orientation estimate (sensor_msgs/Imu)
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = imu.gyro_rad_s
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = imu.accel_m_s2
        for i in (0, 4, 8):
            msg.angular_velocity_covariance[i] = self._gyro_var
            msg.linear_acceleration_covariance[i] = self._accel_var
        self.pub_imu.publish(msg)

    def _on_dose(self, d: Any) -> None:
        msg = self.DoseRate()
        msg.header.stamp = self.stamp(d.t_s)
        msg.header.frame_id = self.cfg.dose_frame
        msg.dose_rate_usv_h = d.dose_rate_usv_h
        msg.range = int(d.dose_range)
        msg.status = int(d.dose_status)
        msg.integration_time_s = d.integration_time_s
        msg.position.x, msg.position.y = d.position_odom_m
        self.pub_dose.publish(msg)

    def _on_event(self, ev: Any) -> None:
        level = _EVENT_LEVEL.get(ev.kind, "info")
        text = f"bridge: {ev.kind}" + (f": {ev.detail}" if ev.detail else "")
        {"error": rospy.logerr, "warn": rospy.logwarn}.get(level, rospy.loginfo)(text)
        self.publish_diagnostics()

    def own_status(self) -> tuple[int, str, str, str, list[tuple[str, str]]]:
        level, message = self.motion.status
        values = [(k, str(v)) for k, v in self.counters.items()] + [("last_refusal", self.last_refusal),
                                                                    ("arm_motion", message)]
        return level, "ammr/ros", message, NODE_NAME, values

    def publish_diagnostics(self, t_s: float | None = None) -> None:
        with self._diag_lock:
            try:
                st = self.bridge.state()
            except AmmrError:
                return
            msg = DiagnosticArray()
            msg.header.stamp = self.stamp(st.t_s)
            for level, name, message, hw, values in diagnostic_statuses(st, [self.own_status()]):
                msg.status.append(DiagnosticStatus(level=level, name=name, message=message, hardware_id=hw,
                                                   values=[KeyValue(k, v) for k, v in values]))
            self.pub_diag.publish(msg)

    def tick(self) -> None:
        """From the main loop: periodic diagnostics."""
        if self._diag_gate.allow(self.bridge.t_s):
            self.publish_diagnostics()


def init(argv: Sequence[str], name: str = NODE_NAME) -> list[str]:
    """``rospy.init_node`` with the ROS arguments (``name:=value`` remappings, ``__name:=``...);
    rospy's own signal handlers are off: the bridge's controlled stop handles SIGINT/SIGTERM.
    Returns the arguments that are not ROS's."""
    rospy.init_node(name, argv=["ammr", *argv], disable_signals=True)
    return rospy.myargv(["ammr", *argv])[1:]


def run_node(make_bridge: Callable[[Callable[[str, Any], Any]], Any], *, out: Any = sys.stdout) -> int:
    """Run the node (after :func:`init`): ``make_bridge(get_param)`` builds the
    :class:`~ammr.bridge.runtime.Bridge` (``get_param(name, default)`` reads ``~name``). Blocks
    until SIGINT/SIGTERM or a ROS shutdown request; returns 0 after the controlled stop."""
    def get_param(name: str, default: Any) -> Any:
        return rospy.get_param(f"~{name}", default)

    cfg = RosConfig.from_params(get_param)
    bridge = make_bridge(get_param)
    node = Ros1Node(bridge, cfg)
    rospy.on_shutdown(bridge.request_stop)     # `rosnode kill`, the master's shutdown request
    want_enable = cfg.enable_on_start
    t_enable_deadline = math.inf

    def on_tick(b: Any) -> None:
        nonlocal want_enable, t_enable_deadline
        node.tick()
        if want_enable:
            nodes = b.state().nodes.values()
            if nodes and all(n.alive and n.state in (NodeState.PRE_OPERATIONAL, NodeState.OPERATIONAL)
                             for n in nodes):
                ok, message = call_service(b, "enable")
                (rospy.loginfo if ok else rospy.logerr)(f"~enable_on_start: {message}")
                want_enable = False
            elif b.t_s > t_enable_deadline:
                missing = ", ".join(n.name for n in nodes if not n.alive) or "none"
                rospy.logerr(f"~enable_on_start: the boards did not all come up within {cfg.enable_timeout_s:g} s "
                             f"(no heartbeat from: {missing}); not enabled")
                want_enable = False

    try:
        bridge.start()
        node.started()
        t_enable_deadline = bridge.t_s + cfg.enable_timeout_s
        for bus, bc in bridge.bus_configs.items():
            print(f"ammr ros: bus {bus} on {bc.describe()}", file=out, flush=True)
        print(f"ammr ros: node {rospy.get_name()} running on {rosgraph.get_master_uri()}; "
              + ("enabling when the boards are up" if cfg.enable_on_start else "not enabled (call ~enable)"),
              file=out, flush=True)
        bridge.run(on_tick=on_tick, tick_s=0.05)
    finally:
        report = bridge.stop()
        node.close()
    how = ("zero WheelCommand sent" if report.base_was_active else "base not active") \
        if report.zero_wheel_command_sent else f"NO zero WheelCommand ({report.detail})"
    print(f"ammr ros: stopped after {bridge.t_s:.1f} s ({how}, disable {'sent' if report.disable_sent else 'NOT sent'})",
          file=out, flush=True)
    node.publish_diagnostics()
    rospy.signal_shutdown("ammr bridge stopped")
    if bridge.runner.error is not None:
        raise bridge.runner.error
    return 0
