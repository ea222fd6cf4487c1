"""The ROS node's ROS-agnostic part (``ammr.bridge.ros_interface``), in the project's own Python
(no rospy): conversions, the arm's plans, the parameters, names and types shared with the logs,
and ``ammr ros`` refusing clearly where rospy is missing. The node itself on a real ROS master:
tests/test_ros.py.
"""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from ammr.errors import ConfigError, InputError
from ammr.firmware_spec import default_spec
from ammr.kinematics.mecanum import MecanumKinematics
from ammr.kinematics.odometry import WheelOdometry
from ammr.kinematics.urdf import arm_joint_names, wheel_joint_names

from ammr.bridge.core import BridgeCore
from ammr.bridge.recorder import TOPICS as LOG_TOPICS
from ammr.bridge.ros2_schemas import DEFINITIONS
from ammr.bridge.ros_interface import (DOSE_RATE_MSG, PUBLISHED, SUBSCRIBED, CartesianPlan, JointStateBuilder, JointTrajectoryPlan,
                                       RateGate, RosConfig, WheelAngles, _rotation, _rotvec, diagnostic_statuses,
                                       imu_variances, matrix_from_pose, quaternion_from_matrix, quaternion_from_yaw)

SPEC = default_spec()
NAMES = arm_joint_names(SPEC.robot)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return matrix_from_pose((0, 0, 0), q / np.linalg.norm(q))[:3, :3]


def test_quaternions_round_trip_through_matrices_including_half_turns():
    rng = np.random.default_rng(1)
    rots = [_random_rotation(rng) for _ in range(300)]
    # half turns about random axes (w = 0): the branches of Shepperd's method where the trace is -1
    for _ in range(50):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        rots.append(2 * np.outer(a, a) - np.eye(3))
    for R in rots:
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        q = quaternion_from_matrix(R)
        assert math.isclose(np.linalg.norm(q), 1.0, abs_tol=1e-12)
        assert np.allclose(matrix_from_pose((0.1, 0.2, 0.3), q)[:3, :3], R, atol=1e-12)
    for yaw in np.linspace(-4, 4, 41):
        T = matrix_from_pose((0, 0, 0), quaternion_from_yaw(yaw))
        assert np.allclose(T[:2, :2], [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]], atol=1e-12)


@pytest.mark.parametrize("q", [(0, 0, 0, 0), (0, 0, 0, 3), (math.nan, 0, 0, 1)])
def test_a_bad_orientation_is_refused_naming_the_field(q):
    with pytest.raises(InputError) as ei:
        matrix_from_pose((0, 0, 0), q, "arm/target_pose.pose")
    assert ei.value.field.startswith("arm/target_pose.pose")


def test_rotation_vectors_round_trip_near_zero_and_near_half_turns():
    rng = np.random.default_rng(2)
    for angle in np.concatenate([rng.uniform(0, math.pi, 200), [0.0, 1e-10, math.pi - 1e-7, math.pi]]):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = _rotation(axis * angle)
        assert np.allclose(_rotation(_rotvec(R)), R, atol=1e-9), angle


def test_a_trajectory_is_reordered_by_name_interpolated_and_ends_at_its_last_point():
    q_start = (0.0,) * 6
    goal = (0.4, -1.2, 1.4, -1.6, -1.4, 0.5)
    order = [5, 0, 3, 1, 4, 2]
    plan = JointTrajectoryPlan(SPEC, [NAMES[i] for i in order], [([goal[i] for i in order], 2.0)], q_start)
    assert plan.duration_s == 2.0 and plan.goal_rad == goal
    assert plan.sample(0.0) == q_start and plan.sample(5.0) == goal
    assert np.allclose(plan.sample(0.5), np.array(goal) * 0.25)
    # A first point at t = 0 replaces the start
    plan = JointTrajectoryPlan(SPEC, NAMES, [(goal, 0.0), (q_start, 1.0)], (1.0,) * 6)
    assert plan.sample(0.0) == goal and np.allclose(plan.sample(0.5), np.array(goal) / 2)


@pytest.mark.parametrize("names, points, field", [
    (NAMES[:5], [([0.0] * 5, 1.0)], "joint_names"),
    (list(NAMES[:5]) + ["gripper"], [([0.0] * 6, 1.0)], "joint_names"),
    (list(NAMES[:5]) + [NAMES[0]], [([0.0] * 6, 1.0)], "joint_names"),
    (NAMES, [], "points"),
    (NAMES, [([0.0] * 5, 1.0)], "points[0].positions"),
    (NAMES, [([0.0, 0.0, 7.0, 0.0, 0.0, 0.0], 1.0)], "points[0].positions"),
    (NAMES, [([0.0, 0.0, math.nan, 0.0, 0.0, 0.0], 1.0)], "points[0].positions"),
    (NAMES, [([0.0] * 6, 1.0), ([0.1] * 6, 1.0)], "points[1].time_from_start"),
    (NAMES, [([0.0] * 6, 1.0), ([0.1] * 6, 0.5)], "points[1].time_from_start"),
])
def test_a_bad_trajectory_is_refused_whole_naming_the_field(names, points, field):
    with pytest.raises(InputError) as ei:
        JointTrajectoryPlan(SPEC, names, points, (0.0,) * 6)
    assert ei.value.field == field


def test_a_cartesian_plan_runs_a_line_at_its_speeds_from_start_to_goal():
    rng = np.random.default_rng(3)
    for _ in range(100):
        T0, T1 = np.eye(4), np.eye(4)
        T0[:3, :3], T1[:3, :3] = _random_rotation(rng), _random_rotation(rng)
        T0[:3, 3], T1[:3, 3] = rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.5, 0.5, 3)
        plan = CartesianPlan(T0, T1, 0.1, 0.5)
        d = np.linalg.norm(T1[:3, 3] - T0[:3, 3])
        ang = math.acos(max(-1.0, min(1.0, (np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2)))
        assert math.isclose(plan.duration_s, max(d / 0.1, ang / 0.5), rel_tol=1e-9)
        assert np.allclose(plan.sample(0.0), T0, atol=1e-12) and np.array_equal(plan.sample(plan.duration_s), T1)
        u = rng.uniform(0, 1)
        T = plan.sample(u * plan.duration_s)
        assert np.allclose(T[:3, 3], T0[:3, 3] + u * (T1[:3, 3] - T0[:3, 3]), atol=1e-12)
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        # constant angular rate: the angle travelled so far is u times the whole
        done = math.acos(max(-1.0, min(1.0, (np.trace(T0[:3, :3].T @ T[:3, :3]) - 1) / 2)))
        assert math.isclose(done, u * ang, abs_tol=1e-6)


def test_a_rate_gate_passes_at_most_its_rate():
    gate = RateGate(50.0)
    passed = sum(gate.allow(k * 0.008) for k in range(1250))     # 10 s of samples at 125 Hz
    assert 499 <= passed <= 501
    gate = RateGate(200.0)                                         # faster than the samples: all pass
    assert all(gate.allow(k * 0.01) for k in range(100))


def test_parameters_default_convert_and_refuse_naming_the_parameter():
    cfg = RosConfig.from_params(lambda name, default: default)
    assert cfg == RosConfig() and not cfg.enable_on_start and cfg.odom_frame == "odom"
    cfg = RosConfig.from_params(lambda name, default: 20 if name == "odom_rate_hz" else default)
    assert cfg.odom_rate_hz == 20.0 and isinstance(cfg.odom_rate_hz, float)
    for name, bad in (("odom_rate_hz", 0), ("imu_rate_hz", "fast"), ("enable_on_start", "yes"), ("base_frame", ""),
                      ("cartesian_speed_m_s", math.inf)):
        with pytest.raises(ConfigError) as ei:
            RosConfig.from_params(lambda n, default: bad if n == name else default)
        assert ei.value.field == name and f"~{name}" in str(ei.value)


def test_joint_states_carry_the_arm_then_the_wheels_turned_by_the_encoders_across_the_counter_wrap():
    spec = SPEC
    enc = spec.frame("WheelEncoders")
    modulus = 1 << enc.payload_signals[0].length
    odo = WheelOdometry(MecanumKinematics(spec.robot.base), counts_per_wheel_rev=spec.robot.encoder.counts_per_wheel_rev,
                        counter_modulus=modulus)
    wheels = WheelAngles(spec)
    rng = np.random.default_rng(4)
    steps = rng.integers(-900, 900, size=(400, 4))
    counts = np.array([modulus - 1000, 5, modulus // 2, 0])     # near the wrap
    wheels.update(odo.update(0.0, [int(c) % modulus for c in counts]))
    for k, s in enumerate(steps, start=1):
        counts = counts + s
        wheels.update(odo.update(k * 0.01, [int(c) % modulus for c in counts]))
    expected = steps.sum(axis=0) * spec.robot.encoder.rad_per_count
    assert np.allclose(wheels.angle_rad, expected, atol=1e-9)
    names, q, v, e = JointStateBuilder(spec).build(None, wheels)
    assert names == tuple(NAMES) + tuple(wheel_joint_names(spec.robot))
    assert all(math.isnan(x) for x in q[:6]) and q[6:] == wheels.angle_rad and len(v) == len(e) == 10


def test_diagnostics_are_the_logs_statuses_plus_the_nodes_own():
    st = BridgeCore(SPEC).state()
    own = (1, "ammr/ros", "x", "ammr_bridge", [("k", "v")])
    out = diagnostic_statuses(st, [own])
    assert [s[1] for s in out] == ["ammr/bridge"] + [f"ammr/{n}" for n in st.nodes] + ["ammr/ros"]
    assert out[-1] == own and all(s[0] == 3 for s in out[1:-1])     # no heartbeat yet: STALE


def test_topic_names_and_types_are_the_logs():
    for topic, kind in PUBLISHED.items():
        assert LOG_TOPICS[topic].replace("/msg/", "/") == kind, topic


def test_the_ros1_dose_rate_message_has_the_logs_fields():
    def fields(text: str) -> list[tuple[str, str]]:
        out = []
        for line in text.splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                t, name = line.split()[:2]
                out.append((t.replace("std_msgs/Header", "Header"), name))
        return out

    assert fields(DOSE_RATE_MSG) == fields(DEFINITIONS["ammr_msgs/msg/DoseRate"])


def test_imu_variances_follow_robot_toml():
    gyro, accel = imu_variances(SPEC)
    imu = SPEC.robot.imu
    assert math.isclose(math.sqrt(gyro), imu.gyro_noise_density_rad_s_rthz * math.sqrt(imu.bandwidth_hz))
    assert math.isclose(math.sqrt(accel), imu.accel_noise_density_m_s2_rthz * math.sqrt(imu.bandwidth_hz))


@pytest.mark.skipif(importlib.util.find_spec("rospy") is not None, reason="this Python has rospy")
def test_ammr_ros_without_rospy_says_what_to_install(capsys):
    from ammr.tools.cli import main

    assert main(["ros", "--interface", "virtual", "--channel", "can0"]) == 1
    err = capsys.readouterr().err
    assert "ammr ros needs rospy" in err and "python3-rospy" in err and "--system-site-packages" in err


def _doc_topics(path: str) -> dict[str, str]:
    """``topic -> type`` from the topic tables of a doc (rows ``| `/topic` | type | ... |``)."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / path).read_text(encoding="utf-8")
    return {m[1]: m[2] for m in re.finditer(r"^\| `(/[^`<>]+)` \| `?([A-Za-z0-9_/]+)`? \|", text, re.M)}


def test_the_docs_name_the_topics_and_types_the_node_and_the_logs_use():
    ros_doc, log_doc = _doc_topics("docs/ros.md"), _doc_topics("docs/logging.md")
    for topic, kind in {**PUBLISHED, **SUBSCRIBED}.items():
        assert ros_doc.get(topic) == kind, (topic, ros_doc.get(topic), kind)
    for topic, kind in LOG_TOPICS.items():
        assert log_doc.get(topic) == kind, (topic, log_doc.get(topic), kind)
    # a topic both carry is documented with the same type in both (ROS 1 vs ROS 2 spelling aside)
    for topic in set(PUBLISHED) & set(LOG_TOPICS):
        assert ros_doc[topic] == log_doc[topic].replace("/msg/", "/"), topic
