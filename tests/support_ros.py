"""A real ROS 1 graph for tests/test_ros.py: Debian's rosmaster on 127.0.0.1 with a free port,
the emulated plant (``ammr plant --serve``, with its control channel for ground truth and
faults), ``ammr ros`` on the plant's bus, Debian's robot_state_publisher fed by the node's
``/robot_description``, and a rospy client process (tests/ros_probe.py). Everything is started
as a child process and torn down by PID, each step bounded in time.

Where ROS runs: Debian ships ROS 1 for its own ``/usr/bin/python3``. The node and the probe run
in a second virtual environment made from that Python with ``--system-site-packages`` (so it sees
rospy and the message packages) holding the project (``pip install -e .``):
:func:`ros_python` finds it (``AMMR_ROS_PYTHON``, else ``<checkout>/.venv-ros``) or makes it.
"""

from __future__ import annotations

import functools
import json
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEBIAN_PACKAGES = ("python3-rospy", "python3-rosmaster", "python3-rostopic", "python3-rosservice",
                   "python3-geometry-msgs", "python3-nav-msgs", "python3-sensor-msgs", "python3-trajectory-msgs",
                   "python3-tf2-msgs", "python3-diagnostic-msgs", "python3-std-srvs", "python3-tf2-ros",
                   "ros-robot-state-publisher", "catkin", "ros-std-msgs", "ros-geometry-msgs")
SYSTEM_PYTHON = "/usr/bin/python3"
RSP = "/usr/lib/robot_state_publisher/robot_state_publisher"
_PROBE_IMPORTS = "import rospy, tf2_ros, genpy, nav_msgs.msg, sensor_msgs.msg, trajectory_msgs.msg, " \
                 "diagnostic_msgs.msg, std_srvs.srv, tf2_msgs.msg, geometry_msgs.msg"


_venv_ok = False      # missing_ros() found .venv-ros importing ROS and the project


@functools.lru_cache(maxsize=None)
def missing_ros() -> str | None:
    """Why the ROS tests cannot run here (None: they can)."""
    if not Path(SYSTEM_PYTHON).exists():
        return f"no {SYSTEM_PYTHON} (Debian's ROS 1 is built for it)"
    if shutil.which("rosmaster") is None:
        return "no rosmaster"
    if not Path(RSP).exists():
        return f"no {RSP}"
    venv_py = ROOT / ".venv-ros" / "bin" / "python"      # it sees the system's packages: one check for both
    py = os.environ.get("AMMR_ROS_PYTHON") or (str(venv_py) if venv_py.exists() else SYSTEM_PYTHON)
    global _venv_ok
    r = subprocess.run([py, "-c", _PROBE_IMPORTS + ("; import ammr.bridge.runtime, numpy, can" if py == str(venv_py)
                                                    else "")], capture_output=True, text=True, timeout=60)
    if py == str(venv_py) and r.returncode == 0:
        _venv_ok = True
        return None
    if r.returncode != 0:
        return f"{py} cannot import the ROS packages: {r.stderr.strip().splitlines()[-1:]}"
    return None


def install_hint() -> str:
    return ("apt-get update && apt-get install -y " + " ".join(DEBIAN_PACKAGES)
            + " (.ci/run does it); the ROS venv is made on first use (or: /usr/bin/python3 -m venv "
              "--system-site-packages .venv-ros && .venv-ros/bin/pip install -e .)")


@functools.lru_cache(maxsize=None)
def ros_python(timeout_s: float = 600.0) -> str:
    """The Python of the ROS venv (made if missing: one ``pip install -e .``, a minute or two)."""
    given = os.environ.get("AMMR_ROS_PYTHON")
    if given:
        return given
    venv = ROOT / ".venv-ros"
    py = venv / "bin" / "python"
    check = [str(py), "-c", _PROBE_IMPORTS + "; import ammr.bridge.runtime, numpy, can"]
    if py.exists() and (_venv_ok or subprocess.run(check, capture_output=True, timeout=120).returncode == 0):
        return str(py)
    subprocess.run([SYSTEM_PYTHON, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=120)
    subprocess.run([str(py), "-m", "pip", "install", "-q", "-e", str(ROOT)], check=True, timeout=timeout_s)
    r = subprocess.run(check, capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"the ROS venv {venv} does not import the project with rospy: {r.stderr[-1000:]}")
    return str(py)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Child:
    """A child process whose output lines are collected (and queued for :meth:`wait_for`)."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], *, stdin: bool = False) -> None:
        self.name = name
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        self.pid = self.proc.pid
        self.lines: list[str] = []
        self.q: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._threads = [threading.Thread(target=self._pump, args=(self.proc.stdout, True), daemon=True),
                         threading.Thread(target=self._pump, args=(self.proc.stderr, False), daemon=True)]
        for t in self._threads:
            t.start()

    def _pump(self, stream, is_stdout: bool) -> None:
        for line in stream:
            self.lines.append(line.rstrip("\n"))
            if is_stdout:
                self.q.put(line)

    def output(self, last: int = 40) -> str:
        return f"{self.name} (pid {self.pid}, rc {self.proc.poll()}):\n  " + "\n  ".join(self.lines[-last:])

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.05)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            m = rx.search(line)
            if m:
                return m
        raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s from {self.output()}")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Signal it (by PID), wait, kill if it does not exit in time; the exit status."""
        if self.proc.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.kill(self.pid, signal.SIGKILL)
                self.proc.wait(5)
        for t in self._threads:
            t.join(2)
        for f in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if f is not None:
                try:
                    f.close()
                except OSError:
                    pass
        return self.proc.returncode


class Probe:
    """The rospy client process (tests/ros_probe.py): ``probe.call("latest", topic="/odom")``."""

    def __init__(self, child: Child) -> None:
        self.child = child
        self.child.wait_for(r'"value": "ready"', 30)

    def call(self, op: str, timeout_s: float = 20.0, **kwargs):
        proc = self.child.proc
        proc.stdin.write(json.dumps({"op": op, **kwargs}) + "\n")
        proc.stdin.flush()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.child.q.get(timeout=0.05)
            except queue.Empty:
                if proc.poll() is not None:
                    break
                continue
            if line.startswith("{"):
                reply = json.loads(line)
                if not reply["ok"]:
                    raise AssertionError(f"probe {op}: {reply['error']}\n{reply.get('trace', '')}")
                return reply["value"]
        raise AssertionError(f"probe {op}: no reply within {timeout_s} s; {self.child.output()}")


class RosGraph:
    """Master, plant, node, robot_state_publisher and probe (see the module docstring)."""

    def __init__(self, tmp: Path, node_params: dict[str, object] | None = None) -> None:
        self.py = ros_python()
        port = free_port()
        self.master_uri = f"http://127.0.0.1:{port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "CAN_"))}
        env.update(ROS_MASTER_URI=self.master_uri, ROS_IP="127.0.0.1", ROS_HOME=str(tmp / "ros_home"),
                   ROS_LOG_DIR=str(tmp / "ros_log"), PYTHONUNBUFFERED="1")
        self.env = env
        self.children: list[Child] = []
        try:
            self.master = self._start("rosmaster", ["rosmaster", "--core", "-p", str(port), "-w", "3"])
            self.plant = self._start("plant", [sys.executable, "-m", "ammr", "plant", "--serve", "127.0.0.1:0",
                                               "--control", "127.0.0.1:0", "--status", "off", "--seed", "3"])
            self._wait_master()
            # the probe needs only the master: it starts while the plant does
            probe = self._start("probe", [self.py, str(ROOT / "tests" / "ros_probe.py")], stdin=True)
            url = self.plant_url = self.plant.wait_for(r"served on (ws://\S+/)", 30).group(1)
            control = self.plant.wait_for(r"control on (\S+)", 10).group(1)
            self.plant.wait_for(r"ammr plant: running", 10)
            from ammr.plant_models.control import RemotePlant

            self.plant_control = RemotePlant(control)
            params = [f"_{k}:={json.dumps(v) if isinstance(v, bool) else v}" for k, v in (node_params or {}).items()]
            self.node = self._start("node", [self.py, "-m", "ammr", "ros", "--interface", "remote", "--channel", url,
                                             *params])
            self.node.wait_for(r"ammr ros: node /ammr_bridge running", 40)
            self.rsp = self._start("robot_state_publisher", [RSP])
            self.probe = Probe(probe)
        except BaseException:
            self.close()
            raise

    def _start(self, name: str, cmd: list[str], stdin: bool = False) -> Child:
        child = Child(name, cmd, self.env, stdin=stdin)
        self.children.append(child)
        return child

    def _wait_master(self, timeout_s: float = 20.0) -> None:
        import xmlrpc.client

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                xmlrpc.client.ServerProxy(self.master_uri).getPid("/test")
                return
            except OSError:
                time.sleep(0.1)
        raise AssertionError(f"rosmaster did not answer within {timeout_s} s; {self.master.output()}")

    def outputs(self) -> str:
        return "\n".join(c.output() for c in self.children)

    def close(self) -> None:
        """Stop everything by PID, newest first: the probe (EOF), robot_state_publisher and the
        node (SIGINT, as roslaunch does), the plant and the master (SIGTERM)."""
        ctl = getattr(self, "plant_control", None)
        if ctl is not None:
            ctl.close()
        for child in reversed(self.children):
            if child.name == "probe" and child.proc.poll() is None:
                try:
                    child.proc.stdin.close()
                    child.proc.wait(5)
                except (OSError, subprocess.TimeoutExpired):
                    pass
            sig = signal.SIGINT if child.name in ("node", "robot_state_publisher", "probe") else signal.SIGTERM
            child.stop(sig, timeout_s=10.0)
        self.children.clear()
