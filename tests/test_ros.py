"""``ammr ros`` against a real ROS 1 master (tests/support_ros.py): the node on the emulated
plant, Debian's robot_state_publisher fed by the node's /robot_description, and a rospy client
in its own process checking what a ROS user sees.

Wall-clock checks here have wide margins on purpose (the processes share two loaded cores): the
stop after a silent /cmd_vel is allowed the spec's twist timeout, the ramp and the drives' lag,
plus 0.5 s.
Without Debian's ROS packages these tests skip and say how to install them; in CI they fail.
"""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

from ammr.firmware_spec import default_spec
from ammr.kinematics.arm import ArmKinematics
from ammr.kinematics.planar import wrap_angle
from ammr.kinematics.urdf import TOOL_FRAME, arm_joint_names, spec_urdf, wheel_joint_names

from ammr.bridge.ros_interface import PUBLISHED, SERVICES, SUBSCRIBED, matrix_from_pose, quaternion_from_matrix
from support_ros import RosGraph, install_hint, missing_ros

pytestmark = pytest.mark.realtime     # wall-clock: one lane of a parallel run (tests/conftest.py)

SPEC = default_spec()
KIN = ArmKinematics.from_spec(SPEC.robot.arm)
NAMES = arm_joint_names(SPEC.robot)
SRV = "/ammr_bridge/"


@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    why = missing_ros()
    if why is not None:
        msg = f"ROS 1 tests: {why}; install: {install_hint()}"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    graph = RosGraph(tmp_path_factory.mktemp("ros"), {"diagnostics_rate_hz": 4.0})
    try:
        yield graph
    finally:
        graph.close()


def _yaw(xyzw) -> float:
    x, y, z, w = xyzw
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wait_still(ros, timeout_s: float = 6.0) -> None:
    """Until the plant's base and arm are at rest (ground truth)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        base = ros.plant_control.get("world.base")
        qd = ros.plant_control.get("arm.joints.qd")
        if abs(base.vx_m_s) + abs(base.vy_m_s) + abs(base.wz_rad_s) < 1e-4 and max(map(abs, qd)) < 1e-4:
            return
        time.sleep(0.05)
    raise AssertionError("the plant did not come to rest")


def _ensure_enabled(ros, timeout_s: float = 8.0) -> None:
    """The precondition of a motion test: enabled, every board operational (a heartbeat lost on a
    loaded machine puts a board in its safe state; the bridge re-enables it when it is back)."""
    r = ros.probe.call("service", name=SRV + "enable")
    assert r["success"], r
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(ros.plant_control.get(f"{b}.state") == 2 for b in ("wheel", "arm")):     # OPERATIONAL
            return
        time.sleep(0.05)
    raise AssertionError(f"the boards are not operational {timeout_s} s after enable\n{ros.node.output()}")


def _true_q(ros) -> np.ndarray:
    return np.array(ros.plant_control.get("arm.joints.q"))


def test_graph_names_types_and_robot_description(ros):
    p = ros.probe
    assert p.call("get_param", name="/robot_description") == spec_urdf(SPEC)
    p.call("latest", topic="/odom")
    p.call("latest", topic="/joint_states")
    topics = p.call("topics")
    for topic, kind in {**PUBLISHED, **SUBSCRIBED}.items():
        assert topics.get(topic) == kind, (topic, topics.get(topic))
    assert "/ammr_bridge" in p.call("publishers", topic="/odom")
    js = p.call("latest", topic="/joint_states")["msg"]
    assert js["name"] == list(NAMES) + list(wheel_joint_names(SPEC.robot))
    imu = p.call("latest", topic="/imu")["msg"]
    assert imu["header"]["frame_id"] == "imu_link" and imu["orientation_covariance"][0] == -1.0
    assert 9.0 < imu["linear_acceleration"]["z"] < 10.6          # at rest: +g (specific force)
    dose = p.call("latest", topic="/dose_rate", timeout_s=5)["msg"]
    assert dose["header"]["frame_id"] == "odom" and dose["dose_rate_usv_h"] >= 0
    assert 20 < p.call("rate", topic="/odom", window_s=1.0) < 80      # ~odom_rate_hz = 50 (the encoders: 100 Hz)


def test_services_work_and_refuse_with_reasons(ros):
    p = ros.probe
    r = p.call("service", name=SRV + "estop")
    assert r["success"] and "latched" in r["message"]
    r = p.call("service", name=SRV + "enable")
    assert not r["success"] and "e-stop is latched" in r["message"] and "release_estop" in r["message"]
    r = p.call("service", name=SRV + "set_enabled", kind="SetBool", data=True)
    assert not r["success"] and "e-stop" in r["message"]
    p.call("wait_diag", name="ammr/bridge", min_level=2, contains="estop")
    r = p.call("service", name=SRV + "release_estop")
    assert r["success"] and "enable again" in r["message"]
    r = p.call("service", name=SRV + "clear_faults")
    assert r["success"]
    r = p.call("service", name=SRV + "set_enabled", kind="SetBool", data=False)
    assert r["success"] and r["message"] == "disabled"
    r = p.call("service", name=SRV + "enable")
    assert r["success"] and r["message"].startswith("enabled")
    deadline = time.monotonic() + 3
    while ros.plant_control.get("wheel.state") != 2 and time.monotonic() < deadline:   # OPERATIONAL
        time.sleep(0.05)
    assert ros.plant_control.get("wheel.state") == 2 and ros.plant_control.get("arm.state") == 2
    assert set(SERVICES) == {"enable", "disable", "estop", "release_estop", "clear_faults", "set_enabled"}


def test_cmd_vel_moves_the_robot_odom_follows_ground_truth_and_a_silent_cmd_vel_stops_it(ros):
    p = ros.probe
    _ensure_enabled(ros)
    p.call("wait_connected", topics=["/cmd_vel"])
    start = ros.plant_control.get("world.base")
    x0, y0 = start.x_m, start.y_m
    t_last = p.call("twist", vx=0.3, vy=0.1, wz=0.25, rate_hz=20, duration_s=2.0, timeout_s=10)
    # Silent /cmd_vel: the bridge zeroes the twist after twist_timeout_s; the base ramps down.
    lim = SPEC.base_limits
    # the timeout, the bridge's ramp at its limits, the drives' first-order lag down to 1e-3 of the
    # speed (7 time constants), and 0.5 s for three processes sharing two loaded cores
    allowed = (lim.twist_timeout_s + max(math.hypot(0.3, 0.1) / lim.accel_max_m_s2, 0.25 / lim.alpha_max_rad_s2)
               + 7 * SPEC.robot.drive.time_constant_s + 0.5)
    while True:
        base = ros.plant_control.get("world.base")
        if abs(base.vx_m_s) + abs(base.vy_m_s) + abs(base.wz_rad_s) < 1e-3:
            break
        assert p.call("now") - t_last < allowed, f"still moving {p.call('now') - t_last:.2f} s after the last /cmd_vel"
        time.sleep(0.02)
    _wait_still(ros)
    truth = ros.plant_control.get("world.base")
    assert math.hypot(truth.x_m - x0, truth.y_m - y0) > 0.4          # it moved
    n = p.call("count", topic="/odom")
    odom = p.call("latest", topic="/odom", after=n)["msg"]           # published after it stopped
    pose = odom["pose"]["pose"]
    o = pose["orientation"]
    err_m = math.hypot(pose["position"]["x"] - truth.x_m, pose["position"]["y"] - truth.y_m)
    err_yaw = abs(wrap_angle(_yaw((o["x"], o["y"], o["z"], o["w"])) - truth.yaw_rad))
    assert err_m < 2e-3 and err_yaw < math.radians(0.1), (err_m, math.degrees(err_yaw))
    tf = p.call("tf", target="base_link", source="odom")
    assert math.hypot(tf["xyz"][0] - truth.x_m, tf["xyz"][1] - truth.y_m) < 2e-3
    p.call("wait_diag", name="ammr/bridge", contains="twist_timeout", since=t_last)


def test_joint_trajectory_is_executed_and_robot_state_publisher_tf_matches_the_fk_of_the_true_joints(ros):
    p = ros.probe
    _ensure_enabled(ros)
    p.call("wait_connected", topics=["/arm/joint_trajectory"])
    goal = [0.4, -1.2, 1.4, -1.6, -1.4, 0.5]
    mid = [0.2, -0.6, 0.7, -0.8, -0.7, 0.25]
    order = [5, 0, 3, 1, 4, 2]            # any joint order: the node reorders by name
    p.call("trajectory", names=[NAMES[i] for i in order],
           points=[([mid[i] for i in order], 0.8), ([goal[i] for i in order], 1.6)])
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and np.max(np.abs(_true_q(ros) - goal)) > 1e-3:
        time.sleep(0.05)
    assert np.max(np.abs(_true_q(ros) - goal)) < 1e-3, (_true_q(ros), ros.node.output())
    p.call("wait_diag", name="ammr/ros", contains="trajectory done")
    _wait_still(ros)
    time.sleep(0.3)                   # robot_state_publisher has published the resting joints
    q_true = _true_q(ros)
    tf = p.call("tf", target=TOOL_FRAME, source="base_link")
    T_rsp = matrix_from_pose(tf["xyz"], tf["xyzw"])
    T_fk = KIN.fk(q_true)
    assert np.max(np.abs(T_rsp[:3, 3] - T_fk[:3, 3])) < 1e-4      # JointState carries 1e-6 rad
    assert np.max(np.abs(T_rsp[:3, :3] - T_fk[:3, :3])) < 1e-4
    # A point outside the joint limits: the whole trajectory is refused, with the reason.
    t0 = p.call("now")
    bad = list(goal)
    bad[2] = 7.0
    p.call("trajectory", names=list(NAMES), points=[(bad, 1.0)])
    st = p.call("wait_diag", name="ammr/ros", min_level=1, contains="outside the joint limits", since=t0)
    assert "elbow_joint" in st["message"]
    assert np.max(np.abs(_true_q(ros) - goal)) < 1e-3                # the arm did not move


def test_pose_stamped_is_executed_through_the_ik_stream(ros):
    p = ros.probe
    _ensure_enabled(ros)
    p.call("wait_connected", topics=["/arm/target_pose"])
    _wait_still(ros)
    T0 = KIN.fk(_true_q(ros))
    c, s = math.cos(0.2), math.sin(0.2)
    T_goal = T0.copy()
    T_goal[:3, 3] += (0.05, -0.04, 0.03)
    T_goal[:3, :3] = T0[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    p.call("pose", frame_id="base_link", xyz=T_goal[:3, 3].tolist(), xyzw=list(quaternion_from_matrix(T_goal)))
    deadline = time.monotonic() + 15
    err = math.inf
    while time.monotonic() < deadline:
        T = KIN.fk(_true_q(ros))
        err = max(np.max(np.abs(T[:3, 3] - T_goal[:3, 3])), np.max(np.abs(T[:3, :3] - T_goal[:3, :3])))
        if err < 1e-3:
            break
        time.sleep(0.05)
    assert err < 1e-3
    p.call("wait_diag", name="ammr/ros", contains="pose done")
    t0 = p.call("now")
    p.call("pose", frame_id="odom", xyz=T_goal[:3, 3].tolist(), xyzw=list(quaternion_from_matrix(T_goal)))
    st = p.call("wait_diag", name="ammr/ros", min_level=1, contains="frame_id 'odom'", since=t0)
    assert "base_link" in st["message"]
    t0 = p.call("now")
    p.call("pose", frame_id="base_link", xyz=[3.0, 0.0, 0.5], xyzw=[0.0, 0.0, 0.0, 1.0])   # out of reach
    p.call("wait_diag", name="ammr/ros", min_level=1, contains="refused", since=t0)


def test_an_injected_fault_shows_on_diagnostics(ros):
    p = ros.probe
    t_plant, _ = ros.plant_control.clock()
    t0 = p.call("now")
    ros.plant_control.inject(f"silence:sensor@{t_plant + 0.2:.3f}+1.5")
    st = p.call("wait_diag", name="ammr/sensor", min_level=2, contains="heartbeat lost", since=t0, timeout_s=5)
    assert st["values"] and {kv["key"]: kv["value"] for kv in st["values"]}["alive"] == "false"
    p.call("wait_diag", name="ammr/bridge", min_level=1, contains="sensor_node_lost", since=t0)
    back = p.call("wait_diag", name="ammr/sensor", max_level=0, since=t0, timeout_s=8)   # back and OK
    assert back["message"] == "operational"


def test_sigint_sends_the_zero_twist_and_disable_before_the_node_exits(ros):
    """Watched on the bus itself (a python-can-remote client of the plant's bus): after SIGINT the
    node's WheelCommands ramp to all-zero, then a ModeRequest disable, then the node exits 0."""
    import threading

    import can

    from ammr.protocol.codec import Codec
    from ammr.protocol.messages import ModeRequest, RequestedMode, WheelCommand

    p = ros.probe
    _ensure_enabled(ros)
    codec = Codec(SPEC)
    wheel_id, mode_id = SPEC.frame("WheelCommand").frame_id, SPEC.frame("ModeRequest").frame_id
    seen: list[tuple[float, object]] = []
    stop = threading.Event()
    bus = can.Bus(interface="remote", channel=ros.plant_url)

    def sniff() -> None:
        while not stop.is_set():
            fr = bus.recv(0.05)
            if fr is not None and fr.arbitration_id in (wheel_id, mode_id):
                codec.reset_e2e()                  # each frame judged alone: we joined mid-stream
                seen.append((time.monotonic(), codec.decode(fr.arbitration_id, bytes(fr.data))))

    sniffer = threading.Thread(target=sniff, daemon=True)
    sniffer.start()
    try:
        p.call("twist", vx=0.4, rate_hz=20, duration_s=6.0, background=True)
        deadline = time.monotonic() + 6
        while ros.plant_control.get("world.base").vx_m_s < 0.2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert ros.plant_control.get("world.base").vx_m_s >= 0.2, ros.node.output()
        t_sig = time.monotonic()
        os.kill(ros.node.pid, signal.SIGINT)       # what roslaunch sends
        rc = ros.node.proc.wait(15)
        t_exit = time.monotonic()
        time.sleep(0.2)
    finally:
        stop.set()
        sniffer.join(2)
        bus.shutdown()
        p.call("stop_twist")
    assert rc == 0, ros.node.output()
    assert any("stopped after" in line and "(zero WheelCommand sent, disable sent)" in line for line in ros.node.lines), \
        ros.node.output()
    after = [(t, m) for t, m in seen if t > t_sig]
    wheel_after = [m for t, m in after if isinstance(m, WheelCommand)]
    assert any(abs(m.speed_fl_rad_s) > 1.0 for t, m in seen if t < t_sig and isinstance(m, WheelCommand))
    disables = [i for i, (t, m) in enumerate(after) if isinstance(m, ModeRequest)
                and m.requested_mode == RequestedMode.DISABLE]
    assert disables, "no ModeRequest disable on the bus after SIGINT"
    before_disable = [m for t, m in after[:disables[0]] if isinstance(m, WheelCommand)]
    assert before_disable, "no WheelCommand between SIGINT and the disable"
    last = before_disable[-1]
    assert (last.speed_fl_rad_s, last.speed_fr_rad_s, last.speed_rr_rad_s, last.speed_rl_rad_s) == (0.0, 0.0, 0.0, 0.0)
    assert after[disables[0]][0] < t_exit
    speeds = [(m.speed_fl_rad_s, m.speed_fr_rad_s, m.speed_rr_rad_s, m.speed_rl_rad_s) for m in wheel_after]
    assert all(v == (0.0,) * 4 for v in speeds[len(before_disable):]), "a moving WheelCommand after the stop"
    assert ros.plant_control.get("wheel.state") == 1 and ros.plant_control.get("arm.state") == 1   # PRE_OPERATIONAL


def test_the_ammr_msgs_catkin_package_builds_and_matches_the_nodes_dose_rate_type(tmp_path):
    """docs/ros/ammr_msgs (for `rostopic echo /dose_rate` and C++ users) builds with catkin, and the
    built type is the one the node publishes (same text, same md5sum)."""
    import shutil
    import subprocess

    from ammr.bridge.ros_interface import DOSE_RATE_MSG
    from support_ros import ROOT, SYSTEM_PYTHON, ros_python

    pkg = ROOT / "docs" / "ros" / "ammr_msgs"
    assert (pkg / "msg" / "DoseRate.msg").read_text(encoding="utf-8") == DOSE_RATE_MSG
    missing = [what for what, ok in (("catkin_make", shutil.which("catkin_make")),
                                     ("ros-std-msgs", os.path.exists("/usr/share/std_msgs/msg/Header.msg")),
                                     ("ros-geometry-msgs", os.path.exists("/usr/share/geometry_msgs/msg/Point.msg")))
               if not ok]
    if missing or missing_ros():
        msg = f"catkin build of ammr_msgs: needs {', '.join(missing) or missing_ros()} ({install_hint()})"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    shutil.copytree(pkg, tmp_path / "src" / "ammr_msgs")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROS_") and k != "PWD"}
    env.update(PATH="/usr/bin:/bin", ROS_LANG_DISABLE="gencpp:genlisp:geneus:gennodejs")
    r = subprocess.run(["catkin_make", "-C", str(tmp_path), f"-DPYTHON_EXECUTABLE={SYSTEM_PYTHON}", "-DCATKIN_ENABLE_TESTING=0"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    check = ("from ammr_msgs.msg import DoseRate; from ammr.bridge.ros1_node import dose_rate_class; "
             "D = dose_rate_class(); print(DoseRate._md5sum, D._md5sum, DoseRate._type == D._type)")
    r = subprocess.run([ros_python(), "-c", check], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(tmp_path / "devel" / "lib" / "python3" / "dist-packages")})
    built, node, same_type = r.stdout.split()
    assert built == node and same_type == "True", r.stdout + r.stderr
