"""A rospy client for tests/test_ros.py, run as its own process in a Python with rospy: it
subscribes to what the node publishes, looks up TF (tf2_ros, fed by robot_state_publisher and
the node), publishes commands and calls services, as a ROS user's program would.

Protocol: one JSON request per line on stdin, one JSON reply per line on stdout
(``{"ok": true, "value": ...}`` or ``{"ok": false, "error": "..."}``). EOF on stdin: exit.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
import traceback

import genpy
import rosgraph
import rospy
import tf2_ros
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Imu, JointState
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint


def to_plain(msg):
    """A genpy message as JSON-able dicts/lists (times as float seconds)."""
    if isinstance(msg, (genpy.Time, genpy.Duration)):
        return msg.to_sec()
    if hasattr(msg, "__slots__") and hasattr(msg, "_slot_types"):
        return {name: to_plain(getattr(msg, name)) for name in msg.__slots__}
    if isinstance(msg, (list, tuple)):
        return [to_plain(v) for v in msg]
    if isinstance(msg, bytes):
        return list(msg)
    if isinstance(msg, float) and not math.isfinite(msg):
        return repr(msg)
    return msg


class Probe:
    def __init__(self) -> None:
        rospy.init_node("ammr_test_probe", anonymous=True, disable_signals=True)
        self.lock = threading.Lock()
        self.latest: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.diagnostics: list[dict] = []        # every status seen, newest last
        from ammr.bridge.ros1_node import dose_rate_class

        for topic, cls in (("/odom", Odometry), ("/joint_states", JointState), ("/imu", Imu),
                           ("/dose_rate", dose_rate_class()), ("/diagnostics", DiagnosticArray)):
            rospy.Subscriber(topic, cls, self._keep(topic), queue_size=50)
        self.tf_buffer = tf2_ros.Buffer(cache_time=rospy.Duration(30))
        self.tf_listener = tf2_ros.TransformListener(self.tf_buffer)
        self.pubs = {"/cmd_vel": rospy.Publisher("/cmd_vel", Twist, queue_size=10),
                     "/arm/joint_trajectory": rospy.Publisher("/arm/joint_trajectory", JointTrajectory, queue_size=1),
                     "/arm/target_pose": rospy.Publisher("/arm/target_pose", PoseStamped, queue_size=1)}
        self._twist_thread: threading.Thread | None = None
        self._twist_stop = threading.Event()

    def _keep(self, topic: str):
        def cb(msg) -> None:
            plain = to_plain(msg)
            with self.lock:
                self.latest[topic] = plain
                self.counts[topic] = self.counts.get(topic, 0) + 1
                if topic == "/diagnostics":
                    for st in plain["status"]:
                        self.diagnostics.append({"stamp": plain["header"]["stamp"], "received": time.monotonic(),
                                                 **st})
                    del self.diagnostics[:-500]
        return cb

    # -- requests -----------------------------------------------------------------------------
    def op_wait_connected(self, topics, timeout_s=10.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(p.get_num_connections() > 0 for t, p in self.pubs.items() if t in topics):
                return True
            time.sleep(0.05)
        raise TimeoutError(f"no subscriber on {topics} within {timeout_s} s")

    def op_latest(self, topic, timeout_s=5.0, after=0):
        """The newest message on ``topic`` once more than ``after`` have arrived."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.counts.get(topic, 0) > after:
                    return {"count": self.counts[topic], "msg": self.latest[topic]}
            time.sleep(0.02)
        raise TimeoutError(f"nothing (more than {after}) on {topic} within {timeout_s} s")

    def op_count(self, topic):
        with self.lock:
            return self.counts.get(topic, 0)

    def op_rate(self, topic, window_s=1.0):
        n0 = self.op_count(topic)
        time.sleep(window_s)
        return (self.op_count(topic) - n0) / window_s

    def op_topics(self):
        master = rosgraph.Master("/ammr_test_probe")
        return {t: ty for t, ty in master.getTopicTypes()}

    def op_publishers(self, topic):
        master = rosgraph.Master("/ammr_test_probe")
        pubs, _subs, _srvs = master.getSystemState()
        return sorted(n for t, nodes in pubs for n in nodes if t == topic)

    def op_get_param(self, name):
        return rospy.get_param(name)

    def op_tf(self, target, source, timeout_s=2.0):
        tr = self.tf_buffer.lookup_transform(source, target, rospy.Time(0), rospy.Duration(timeout_s))
        t, r = tr.transform.translation, tr.transform.rotation
        return {"xyz": [t.x, t.y, t.z], "xyzw": [r.x, r.y, r.z, r.w], "stamp": tr.header.stamp.to_sec()}

    def op_service(self, name, kind="Trigger", data=None, timeout_s=5.0):
        rospy.wait_for_service(name, timeout_s)
        if kind == "SetBool":
            res = rospy.ServiceProxy(name, SetBool)(bool(data))
        else:
            res = rospy.ServiceProxy(name, Trigger)()
        return {"success": bool(res.success), "message": res.message}

    def op_twist(self, vx=0.0, vy=0.0, wz=0.0, rate_hz=20.0, duration_s=1.0, background=False):
        """Publish a Twist at ``rate_hz`` for ``duration_s``; returns the monotonic time of the last one."""
        if background:
            self._twist_stop.clear()
            self._twist_thread = threading.Thread(target=self.op_twist, args=(vx, vy, wz, rate_hz, duration_s),
                                                  daemon=True)
            self._twist_thread.start()
            return None
        msg = Twist()
        msg.linear.x, msg.linear.y, msg.angular.z = vx, vy, wz
        t_end = time.monotonic() + duration_s
        last = None
        while time.monotonic() < t_end and not self._twist_stop.is_set():
            self.pubs["/cmd_vel"].publish(msg)
            last = time.monotonic()
            time.sleep(1.0 / rate_hz)
        return last

    def op_stop_twist(self):
        self._twist_stop.set()
        if self._twist_thread is not None:
            self._twist_thread.join(5)
        return True

    def op_trajectory(self, names, points):
        msg = JointTrajectory()
        msg.joint_names = list(names)
        for positions, t in points:
            p = JointTrajectoryPoint()
            p.positions = list(positions)
            p.time_from_start = rospy.Duration.from_sec(t)
            msg.points.append(p)
        self.pubs["/arm/joint_trajectory"].publish(msg)
        return True

    def op_pose(self, frame_id, xyz, xyzw):
        msg = PoseStamped()
        msg.header.frame_id = frame_id
        msg.header.stamp = rospy.Time.now()
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = xyz
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = xyzw
        self.pubs["/arm/target_pose"].publish(msg)
        return True

    def op_wait_diag(self, name, min_level=None, contains="", timeout_s=5.0, since=None, max_level=None):
        """The first status called ``name`` (received after monotonic ``since``) with
        ``min_level <= level <= max_level`` (None: no bound) whose message contains ``contains``."""
        deadline = time.monotonic() + timeout_s
        since = since if since is not None else -math.inf
        while time.monotonic() < deadline:
            with self.lock:
                for st in self.diagnostics:
                    if st["name"] == name and st["received"] > since and contains in st["message"] \
                            and (min_level is None or st["level"] >= min_level) \
                            and (max_level is None or st["level"] <= max_level):
                        return st
            time.sleep(0.02)
        with self.lock:
            seen = [(s["level"], s["message"]) for s in self.diagnostics if s["name"] == name][-5:]
        raise TimeoutError(f"no {name} status (level >= {min_level}, containing {contains!r}) within {timeout_s} s; "
                           f"last seen: {seen}")

    def op_now(self):
        return time.monotonic()


def main() -> int:
    probe = Probe()
    print(json.dumps({"ok": True, "value": "ready"}), flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        op = req.pop("op")
        try:
            value = getattr(probe, f"op_{op}")(**req)
            reply = {"ok": True, "value": value}
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the test
            reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc()[-1500:]}
        print(json.dumps(reply), flush=True)
    rospy.signal_shutdown("probe done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
