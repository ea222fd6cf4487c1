"""The Bridge runtime on python-can's ``virtual`` bus against the emulated plant (its own
realtime runner in this process): the thread-safe API from other threads, state snapshots,
subscriptions off the loop thread, the shutdown order as seen on the bus, bus errors counted
and recovered from, signals, bad input.

Timing assertions are statistical with wide margins (shared, loaded CI machines): rates within
-35 % of the spec, never exact instants; the timing figures themselves are bench/bridge.py's.
Every wait is bounded; ``no_leaks`` fails a test that leaves a virtual channel or a thread.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time

import can
import numpy as np
import pytest

from ammr.bridge.runtime import Bridge, BridgeStatus, ShutdownReport
from ammr.bridge.state import BridgeState, SafetyFlag
from ammr.errors import ConfigError, InputError, KinematicsError, TransportError
from ammr.firmware_spec import default_spec
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.canbus import BusConfig, bus_factory, close_bus
from ammr.runtime.realtime import RealtimeRunner
from ammr.protocol.codec import Codec
from ammr.protocol.messages import ModeRequest, NodeState, RequestedMode

pytestmark = [pytest.mark.realtime, pytest.mark.usefixtures("no_leaks", "no_can_environment")]

SPEC = default_spec()
WHEEL_ID = SPEC.frame("WheelCommand").frame_id
MODE_ID = SPEC.frame("ModeRequest").frame_id
ESTOP_ID = SPEC.frame("EStop").frame_id
_counter = iter(range(1, 1_000_000))






def unique_channel(tag: str) -> str:
    return f"ammr-test-bridge-{tag}-{next(_counter)}"


def wait_for(pred, timeout_s: float, step_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


class Plant:
    """The emulated robot on its own realtime runner, on virtual channel ``ch``."""

    def __init__(self, ch: str, seed: int = 1) -> None:
        self.plant = RobotPlant(SPEC, seed=seed)
        self.runner = RealtimeRunner(self.plant.nodes, {"can0": bus_factory(BusConfig("virtual", ch))},
                                     advance=self.plant.advance, name="plant")

    def __enter__(self) -> "Plant":
        self.runner.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.runner.stop()


def start_and_enable(bridge: Bridge) -> None:
    assert wait_for(lambda: all(n.alive for n in bridge.state().nodes.values()), 5.0), bridge.state().nodes
    bridge.enable()
    assert wait_for(lambda: all(n.state == NodeState.OPERATIONAL for n in bridge.state().nodes.values()), 3.0), \
        bridge.state().nodes


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(m)
    return out


_listener: list[Codec] = []


def decode(msg: can.Message):
    """What a listener sees (E2E state reset per frame: values, not sequences)."""
    if not _listener:
        _listener.append(Codec(SPEC))
    codec = _listener[0]
    codec.reset_e2e()
    return codec.decode(msg.arbitration_id, bytes(msg.data))


# -- the API from other threads, state, subscriptions ---------------------------------------------------

def test_api_from_other_threads_drives_the_plant_and_errors_reach_the_caller():
    ch = unique_channel("api")
    with Plant(ch), Bridge(BusConfig("virtual", ch)) as bridge:
        loop_ident = bridge.call(lambda core, t: threading.get_ident())
        assert loop_ident != threading.get_ident()
        errors: list[BaseException] = []
        results: dict[str, object] = {}

        def operator() -> None:
            try:
                start_and_enable(bridge)
                t_end = time.monotonic() + 1.0
                while time.monotonic() < t_end:
                    bridge.set_twist(0.4, 0.1, 0.0)
                    time.sleep(0.05)
                results["state"] = bridge.state()
                for bad, exc in (((math.nan, 0, 0), InputError), ((5.0, 0, 0), InputError)):
                    try:
                        bridge.set_twist(*bad)
                    except exc as e:
                        results.setdefault("refused", []).append(e)
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        def arm() -> None:
            try:
                assert wait_for(lambda: bridge.state().joints is not None, 5.0)
                q = list(bridge.state().joints.position_rad)
                q[0] += 0.2
                bridge.set_joint_targets(q)
                results["q_target"] = q
            except BaseException as exc:  # noqa: BLE001
                errors.append(exc)

        threads = [threading.Thread(target=operator), threading.Thread(target=arm)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(15.0)
        assert not errors, errors
        st = results["state"]
        assert isinstance(st, BridgeState)
        assert st.odometry.pose.x_m > 0.1 and st.odometry.pose.y_m > 0.02
        assert st.base.twist_requested == (0.4, 0.1, 0.0)
        nan_err, limit_err = results["refused"]
        assert nan_err.field == "vx_m_s" and "finite" in str(nan_err)
        assert limit_err.field == "vx_m_s" and "limit" in str(limit_err)
        # The arm follows the joint target (within its velocity limits: 0.2 rad takes < 0.3 s).
        q_target = results["q_target"]
        assert wait_for(lambda: abs(bridge.state().joints.position_rad[0] - q_target[0]) < 0.02, 3.0)
        with pytest.raises(KinematicsError):
            far = np.eye(4)
            far[:3, 3] = (5.0, 0.0, 0.5)          # metres out of reach
            bridge.stream_pose(far)
        assert bridge.state().arm.mode == "stopped"
        assert bridge.state().flags & SafetyFlag.ARM_STREAM_STOPPED


def test_state_snapshots_are_immutable_cached_and_read_your_writes():
    ch = unique_channel("state")
    with Plant(ch), Bridge(BusConfig("virtual", ch), state_max_age_s=0.05) as bridge:
        assert wait_for(lambda: bridge.state().nodes["wheel"].alive, 5.0)
        a = bridge.state()
        b = bridge.state()
        assert b is a                                          # within max age: the same snapshot
        with pytest.raises(AttributeError):
            a.enabled = True                                   # frozen
        assert bridge.state(max_age_s=0) is not a              # fresh on request
        bridge.enable()
        assert bridge.state().enabled                          # an API call invalidates the cache
        seen: list[list[float]] = [[] for _ in range(4)]
        stop = threading.Event()

        def reader(i: int) -> None:
            while not stop.is_set():
                st = bridge.state(max_age_s=0.001)
                seen[i].append(st.t_s)
                assert st.nodes.keys() == {"wheel", "arm", "sensor"}
        readers = [threading.Thread(target=reader, args=(i,)) for i in range(4)]
        for t in readers:
            t.start()
        time.sleep(0.4)
        stop.set()
        for t in readers:
            t.join(5.0)
        for ts in seen:
            assert len(ts) > 10 and ts == sorted(ts)           # every reader sees time move forward
        status = bridge.status()
        assert isinstance(status, BridgeStatus) and status.running and status.buses_open
        assert status.switch_interval_s == bridge.switch_interval_s
    # Stopped: state() still answers (the last state of the core, no loop thread any more).
    assert bridge.state().t_s >= status.t_s - 1e-9


def test_subscriptions_run_off_the_loop_and_slow_callbacks_do_not_delay_transmission():
    ch = unique_channel("subs")
    observer = can.Bus(interface="virtual", channel=ch)
    calls: dict[str, list] = {"odometry": [], "joints": [], "event": []}
    threads: set[int] = set()

    def slow(od) -> None:                   # 30 ms per odometry sample (they come every 10 ms)
        threads.add(threading.get_ident())
        calls["odometry"].append(od)
        time.sleep(0.03)

    def failing(js) -> None:
        calls["joints"].append(js)
        raise RuntimeError("a subscriber bug (test)")

    try:
        bridge = Bridge(BusConfig("virtual", ch), fanout_max=50)
        bridge.subscribe("event", calls["event"].append)     # before start: no node_alive is missed
        with Plant(ch), bridge:
            bridge.subscribe("odometry", slow)
            sub = bridge.subscribe("joints", failing)
            loop_ident = bridge.call(lambda core, t: threading.get_ident())
            start_and_enable(bridge)
            drain(observer)
            t0 = time.monotonic()
            # 1 s at least; on a loaded machine (fewer odometry samples a second) until the slow
            # subscriber's queue has overflowed once, up to 6 s
            while (dt := time.monotonic() - t0) < 1.0 or (dt < 6.0 and bridge.status().fanout_dropped == 0):
                bridge.set_twist(0.2, 0.0, 0.0)
                time.sleep(0.05)
            msgs = drain(observer)
            status = bridge.status()
            sub.cancel()
            n_joints = len(calls["joints"])
            time.sleep(0.2)
            assert len(calls["joints"]) <= n_joints + 60        # what was queued, then nothing more
            with pytest.raises(InputError, match="topic = 'nope'"):
                bridge.subscribe("nope", print)
    finally:
        close_bus(observer)
    assert threads and loop_ident not in threads
    assert calls["odometry"] and calls["joints"]
    assert {e.kind for e in calls["event"]} >= {"enable", "node_alive"}
    assert status.callback_errors >= 1 and status.fanout_dropped > 0   # queue bounded, drops counted
    # The loop kept its WheelCommand period while the callbacks lagged far behind.
    wheel = [m.timestamp for m in msgs if m.arbitration_id == WHEEL_ID]
    span = wheel[-1] - wheel[0]
    assert span > 0.8 and len(wheel) >= 0.65 * span / SPEC.frame("WheelCommand").period_s, (len(wheel), span)


# -- shutdown ----------------------------------------------------------------------------------------

def test_shutdown_sends_zero_twist_then_disable_then_stops():
    ch = unique_channel("stop")
    observer = can.Bus(interface="virtual", channel=ch)
    try:
        with Plant(ch):
            bridge = Bridge(BusConfig("virtual", ch)).start()
            start_and_enable(bridge)
            q = list(bridge.state().joints.position_rad)
            q[1] -= 0.3
            bridge.set_joint_targets(q)                  # the arm is moving when the stop comes
            t_end = time.monotonic() + 1.2
            while time.monotonic() < t_end:
                bridge.set_twist(0.8, 0.0, 0.5)           # 0.8 s of ramp to undo at 1 m/s^2
                time.sleep(0.05)
            assert max(abs(w) for w in bridge.status().last_wheel_command_rad_s) > 5.0
            drain(observer)
            report = bridge.stop()
            assert not bridge.running
            msgs = drain(observer)
            with pytest.raises(InputError, match="the bridge is stopped"):
                bridge.set_twist(0.1, 0, 0)
            assert bridge.stop() is report                # idempotent
    finally:
        close_bus(observer)
    assert isinstance(report, ShutdownReport)
    assert report.base_was_active and report.zero_wheel_command_sent and report.disable_sent and report.arm_held
    assert report.duration_s < 3.0
    wheel = [(m.timestamp, decode(m)) for m in msgs if m.arbitration_id == WHEEL_ID]
    modes = [(m.timestamp, decode(m)) for m in msgs if m.arbitration_id == MODE_ID]
    assert wheel, "no WheelCommand during the shutdown"
    # The ramp brings the wheels down (not a jump: the acceleration limit applies) to zero ...
    speeds = [max(abs(v) for v in (w.speed_fl_rad_s, w.speed_fr_rad_s, w.speed_rr_rad_s, w.speed_rl_rad_s))
              for _, w in wheel]
    assert speeds[0] > 1.0 and speeds[-1] == 0.0
    assert all(b <= a + 1e-9 for a, b in zip(speeds, speeds[1:]))
    # ... then ModeRequest disable, after the last WheelCommand; nothing moves after it.
    disables = [t for t, m in modes if isinstance(m, ModeRequest) and m.requested_mode == RequestedMode.DISABLE]
    assert disables and disables[0] >= wheel[-1][0]
    assert report.zero_at_s is not None


def test_run_stops_cleanly_on_sigterm_and_restores_the_handlers():
    """SIGTERM while the base drives: run() returns the clean stop's report, and what the report
    says is what the bus saw (a zero WheelCommand after the ramp, then ModeRequest disable)."""
    ch = unique_channel("sig")
    old = signal.getsignal(signal.SIGTERM)
    observer = can.Bus(interface="virtual", channel=ch)
    sent_at: list[float] = []
    try:
        with Plant(ch):
            bridge = Bridge(BusConfig("virtual", ch))
            ticks = []

            def on_tick(b: Bridge) -> None:      # enable, drive, and once the wheels turn: SIGTERM
                ticks.append(time.monotonic())
                st = b.state()
                if not st.enabled:
                    if all(n.alive for n in st.nodes.values()):
                        b.enable()
                    return
                b.set_twist(0.4, 0.0, 0.3)
                last = b.status().last_wheel_command_rad_s
                if not sent_at and last and max(abs(w) for w in last) > 3.0:
                    sent_at.append(time.monotonic())
                    os.kill(os.getpid(), signal.SIGTERM)

            t0 = time.monotonic()
            report = bridge.run(15.0, on_tick=on_tick, tick_s=0.05)
            elapsed = time.monotonic() - t0
            msgs = drain(observer)
    finally:
        close_bus(observer)
    assert sent_at, "the base never drove: nothing to stop"
    assert elapsed < 12.0 and ticks and not bridge.running
    assert signal.getsignal(signal.SIGTERM) is old
    # The report against the bus.
    wheel = [(m.timestamp, decode(m)) for m in msgs if m.arbitration_id == WHEEL_ID]
    speeds = [max(abs(v) for v in (w.speed_fl_rad_s, w.speed_fr_rad_s, w.speed_rr_rad_s, w.speed_rl_rad_s))
              for _, w in wheel]
    modes = [(m.timestamp, decode(m)) for m in msgs if m.arbitration_id == MODE_ID]
    disables = [t for t, m in modes if isinstance(m, ModeRequest) and m.requested_mode == RequestedMode.DISABLE]
    assert isinstance(report, ShutdownReport) and report.base_was_active
    assert max(speeds) > 3.0 and speeds[-1] == 0.0, speeds[-5:]       # a zero WheelCommand is the last one
    assert report.zero_wheel_command_sent == (speeds[-1] == 0.0) and report.zero_at_s is not None
    assert report.disable_sent and disables and disables[0] >= wheel[-1][0]


# -- bus errors ---------------------------------------------------------------------------------------

def test_a_bus_failure_is_counted_reported_and_recovered_from():
    """The bridge's bus fails (recv and send raise: an adapter unplugged) and cannot be reopened
    for 0.8 s: counted, reported, the loop carries on, the boards are lost (safe state); then
    the bus comes back, the heartbeats resume and the boards are re-enabled."""
    ch = unique_channel("fail")
    opened: list[can.BusABC] = []
    down_until = [0.0]

    def factory() -> can.BusABC:
        if time.monotonic() < down_until[0]:
            raise TransportError("adapter not there (test)")
        bus = can.Bus(interface="virtual", channel=ch)
        opened.append(bus)
        return bus

    events = []
    with Plant(ch), Bridge(factory, backoff_s=(0.05, 0.2)) as bridge:
        bridge.subscribe("event", events.append)
        start_and_enable(bridge)
        down_until[0] = time.monotonic() + 0.8
        opened[-1].shutdown()                                # recv/send now raise CanOperationError
        assert wait_for(lambda: bridge.status().buses["can0"].state == "down", 2.0)
        assert wait_for(lambda: bridge.state().flags & SafetyFlag.WHEEL_NODE_LOST, 2.0)
        st = bridge.status()
        assert st.running and st.buses["can0"].rx_errors + st.buses["can0"].tx_errors >= 1
        assert "CanOperationError" in st.buses["can0"].last_error or st.buses["can0"].open_errors >= 1
        t_mid = st.t_s
        assert wait_for(lambda: bridge.status().reconnects >= 1, 4.0), bridge.status().buses
        assert wait_for(lambda: all(n.alive and n.state == NodeState.OPERATIONAL
                                    for n in bridge.state().nodes.values()), 4.0), bridge.state().nodes
        st = bridge.status()
    assert st.t_s > t_mid and st.buses["can0"].open_errors >= 1 and st.buses["can0"].tx_dropped >= 1
    assert not st.state.flags & (SafetyFlag.WHEEL_NODE_LOST | SafetyFlag.ARM_NODE_LOST)
    kinds = [e.kind for e in events]
    assert "bus_down" in kinds and "bus_up" in kinds and "node_lost" in kinds and "reenable" in kinds
    assert kinds.index("bus_down") < kinds.index("bus_up")


def test_estop_goes_out_before_the_call_returns():
    ch = unique_channel("estop")
    observer = can.Bus(interface="virtual", channel=ch)
    try:
        with Plant(ch), Bridge(BusConfig("virtual", ch)) as bridge:
            start_and_enable(bridge)
            drain(observer)
            bridge.estop(why="test")
            msgs = [m for m in drain(observer) if m.arbitration_id == ESTOP_ID]
            assert len(msgs) == SPEC.frame("EStop").repeat
            assert bridge.state().flags & SafetyFlag.ESTOP
            with pytest.raises(InputError, match="e-stop is latched"):
                bridge.enable()
            # Every board latched it (the fault bit in its status frame).
            assert wait_for(lambda: all("estop" in bridge.state().nodes[n].fault_names for n in ("wheel", "arm")),
                            2.0), bridge.state().nodes
    finally:
        close_bus(observer)


# -- construction and bad input -------------------------------------------------------------------------

def test_bad_configuration_is_one_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="unknown CAN interface 'nope'"):
        Bridge.from_config("nope", "x")
    with pytest.raises(ConfigError, match="no CAN interface given"):
        Bridge.from_config(None, "x")
    with pytest.raises(ConfigError, match="the host is on 1 bus .* but 2 channel"):
        Bridge.from_config("virtual", "a,b")
    with pytest.raises(ConfigError, match=r"missing can0"):
        Bridge({"can7": BusConfig("virtual", "x")})
    with pytest.raises(InputError, match="rt_priority = 0"):
        Bridge(BusConfig("virtual", "x"), rt_priority=0)
    with pytest.raises(InputError, match="fanout_max"):
        Bridge(BusConfig("virtual", "x"), fanout_max=0)
    b = Bridge(BusConfig("virtual", unique_channel("idle")))
    with pytest.raises(InputError, match="not started"):
        b.set_twist(0.1, 0.0, 0.0)
    assert b.stop().detail == "not running"


def test_environment_and_config_file_are_honoured(monkeypatch, tmp_path):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "ammr-env-channel")
    b = Bridge.from_config()
    assert b.bus_configs["can0"].interface == "virtual" and b.bus_configs["can0"].channel == "ammr-env-channel"
    assert b.bus_configs["can0"].bitrate == SPEC.buses["can0"].bitrate      # the spec's by default
    monkeypatch.delenv("CAN_INTERFACE")
    monkeypatch.delenv("CAN_CHANNEL")
    cfg = tmp_path / "can.conf"
    cfg.write_text("[default]\ninterface = virtual\nchannel = from-file\nbitrate = 500000\n")
    b = Bridge.from_config(config_file=cfg)
    assert (b.bus_configs["can0"].channel, b.bus_configs["can0"].bitrate) == ("from-file", 500000)


def test_a_bus_that_does_not_open_fails_start_and_leaves_nothing_behind():
    def factory():
        raise can.CanInitializationError("no such device (test)")

    b = Bridge(factory)
    with pytest.raises(TransportError, match="no such device"):
        b.start()
    assert not b.running
    with pytest.raises(InputError, match="runs once"):
        b.start()


def test_stop_from_a_subscriber_and_not_from_the_loop_thread():
    ch = unique_channel("self")
    bridge = Bridge(BusConfig("virtual", ch)).start()
    with pytest.raises(InputError, match="from the loop thread"):
        bridge.call(lambda core, t: bridge.stop())
    reports = []
    bridge.subscribe("event", lambda ev: reports.append(bridge.stop()) if ev.kind == "disable" and not reports
                     else None)
    bridge.call(lambda core, t: core.disable(t_s=t))        # a "disable" event -> stop() in the fan-out thread
    assert wait_for(lambda: not bridge.running, 5.0)
    assert reports and reports[0] is bridge.stop()


@pytest.mark.socketcan
def test_bridge_on_socketcan_vcan0():
    """The bridge against the plant on SocketCAN (the robot's transport); skipped without vcan0."""
    plant = RobotPlant(SPEC, seed=4)
    prun = RealtimeRunner(plant.nodes, {"can0": bus_factory(BusConfig("socketcan", "vcan0"))},
                          advance=plant.advance, name="plant")
    with prun, Bridge.from_config("socketcan", "vcan0") as bridge:
        start_and_enable(bridge)
        t_end = time.monotonic() + 10.0     # typically 0.8 s; generous for a loaded user-mode kernel
        while time.monotonic() < t_end and ((od := bridge.state().odometry) is None or od.pose.x_m <= 0.05):
            bridge.set_twist(0.3, 0.0, 0.0)
            time.sleep(0.05)
        assert bridge.state().odometry.pose.x_m > 0.05
        report = bridge.stop()
    assert report.zero_wheel_command_sent and report.disable_sent



def test_rt_priority_is_applied_or_reported():
    ch = unique_channel("rt")
    with Bridge(BusConfig("virtual", ch), rt_priority=10) as bridge:
        status = bridge.status().rt_priority
        if status.startswith("SCHED_FIFO"):
            policy = bridge.call(lambda core, t: os.sched_getscheduler(0))
            assert policy == os.SCHED_FIFO
            assert os.sched_getscheduler(0) != os.SCHED_FIFO      # only the loop thread
        else:
            assert status.startswith("not set:")


class Gcs:
    """A pymavlink ground station on 127.0.0.1 (a plain UDP socket, parse in this thread)."""

    def __init__(self, port: int, link) -> None:
        import socket

        from pymavlink.dialects.v20 import common as M

        self.M = M
        self.port = port
        self.link = link
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.02)
        self.mav = M.MAVLink(None, srcSystem=link.config.gcs_sysid, srcComponent=190)
        self.mav.robust_parsing = True
        self.got: list = []

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.port))

    def heartbeat(self) -> None:
        M = self.M
        self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def pump(self, seconds: float) -> None:
        import socket

        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            try:
                data = self.sock.recv(65535)
            except socket.timeout:
                continue
            self.got.extend(self.mav.parse_buffer(data) or [])

    def of(self, kind: str) -> list:
        return [m for m in self.got if m.get_type() == kind]

    def close(self) -> None:
        self.sock.close()


def test_ground_link_over_udp_loopback_arms_drives_and_fails_safe():
    """The MAVLink link attached to the bridge, running in its own thread: a pymavlink client on
    127.0.0.1 hears the robot, arms it (ACKed), drives it with MANUAL_CONTROL (odometry in the
    telemetry moves), then goes silent: the failsafe stops the base and flags GCS_LOST."""
    pytest.importorskip("ammr.bridge.mavlink_io")
    ch = unique_channel("mav")
    with Plant(ch):
        bridge = Bridge(BusConfig("virtual", ch))
        link = bridge.add_ground_link("udpin:127.0.0.1:0")
        gcs = Gcs(bridge.ground_transport.local_address[1], link)
        M = gcs.M
        cfg = link.config
        try:
            with bridge:
                assert wait_for(lambda: all(n.alive for n in bridge.state().nodes.values()), 5.0)
                deadline = time.monotonic() + 6.0
                while not bridge.state().enabled and time.monotonic() < deadline:
                    gcs.heartbeat()
                    gcs.send(gcs.mav.command_long_encode(cfg.sysid, cfg.compid, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                         1, 0, 0, 0, 0, 0, 0))
                    gcs.pump(0.2)
                assert bridge.state().enabled
                acks = [m for m in gcs.of("COMMAND_ACK") if m.command == M.MAV_CMD_COMPONENT_ARM_DISARM]
                assert acks and acks[-1].result == M.MAV_RESULT_ACCEPTED
                assert wait_for(lambda: bridge.state().nodes["wheel"].state == NodeState.OPERATIONAL, 3.0)
                t_end = time.monotonic() + 1.2
                next_hb = 0.0
                while time.monotonic() < t_end:          # joystick forward at 20 Hz, heartbeat at 1 Hz
                    if time.monotonic() >= next_hb:
                        gcs.heartbeat()
                        next_hb = time.monotonic() + 1.0
                    gcs.send(gcs.mav.manual_control_encode(cfg.sysid, 400, 0, 500, 0, 0))
                    gcs.pump(0.05)
                st = bridge.state()
                assert st.base.twist_requested[0] > 0.3 and st.odometry.pose.x_m > 0.05
                odo = [m for m in gcs.of("ODOMETRY")]
                assert odo and max(m.x for m in odo) > 0.02            # the telemetry shows it moving
                # The ground station goes silent: after gcs_timeout_s the base stops, flagged.
                t_silent = time.monotonic()
                assert wait_for(lambda: bridge.state().flags & SafetyFlag.GCS_LOST, cfg.gcs_timeout_s + 3.0)
                assert time.monotonic() - t_silent >= cfg.gcs_timeout_s - 0.6
                assert wait_for(lambda: bridge.state().base.twist_commanded == (0.0, 0.0, 0.0), 3.0)
                status = bridge.status()
        finally:
            gcs.close()
    assert any(m.type == M.MAV_TYPE_GROUND_ROVER for m in gcs.of("HEARTBEAT"))
    assert status.ground_link is not None and status.ground_link.commands_accepted >= 1
    assert status.ground_link.setpoints_accepted >= 10 and status.ground_link.gcs_lost == 1


# -- recording a field session -------------------------------------------------------------------------

def test_a_recorded_session_replays_stamp_for_stamp(tmp_path):
    from ammr.bridge.log_reader import LogFile, replay

    ch = unique_channel("record")
    path = tmp_path / "session.mcap"
    with Plant(ch):
        bridge = Bridge(BusConfig("virtual", ch))
        rec = bridge.record(path)
        with pytest.raises(InputError, match="already recording"):
            bridge.record(tmp_path / "other.mcap")
        with bridge:
            start_and_enable(bridge)
            # a second of driving, longer on a loaded machine: until the log has 80 odometry samples
            t0 = time.monotonic()
            while time.monotonic() < t0 + 1.0 or (rec.counts.get("/odom", 0) < 80 and time.monotonic() < t0 + 10.0):
                bridge.set_twist(0.3, 0.0, 0.2)
                time.sleep(0.05)
    assert rec.finished and rec.error is None
    assert rec.counts["/can/can0/rx"] > 500 and rec.counts["/can/can0/tx"] > 100
    assert rec.counts["/odom"] > 50 and rec.counts["/diagnostics"] >= 1
    # The log's rx topic is exactly what the core was fed, with the core's own stamps: a fresh
    # core fed the log reproduces every recorded /odom sample at the same stamp.
    with LogFile(path) as log:
        res = replay(log)
    assert res.nearest == 0 and res.compared == res.recorded > 50
    assert res.max_position_error_m < 1e-9
