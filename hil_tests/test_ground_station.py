"""The ground-station link end to end: a real pymavlink client (``mavutil``, ``udpout`` to the
robot's ``udpin`` on 127.0.0.1, a free port) drives the emulated robot in real time.

Targets: in lockstep the simulated clock is advanced in small steps to follow the wall clock,
and the link is one more endpoint of the lockstep runner; on a realtime target the link is the
bridge's own (``Bridge.add_ground_link``), as ``ammr bridge --mavlink`` runs it. Every time
the assertions compare is the robot's (the runner's) clock, so a loaded machine that lets the
lockstep lag cannot fake a failsafe or hide one.
"""

from __future__ import annotations

import hashlib
import time

import pytest

from ammr.bridge.mavlink_io import GroundLinkEndpoint, UdpTransport, parse_link_address
from ammr.bridge.mavlink_link import GroundLink, GroundLinkConfig
from ammr.bridge.state import SafetyFlag

pytestmark = pytest.mark.realtime     # wall-clock: one lane of a parallel run (tests/conftest.py)

mavutil = pytest.importorskip("pymavlink.mavutil")

# The client heartbeats at 2 Hz, so a 1 s failsafe tolerates one lost heartbeat and the test
# stays short; the robot's default (behaviour.toml [ground_link]) is 2.5 s for 1 Hz GCSs.
GCS_HZ = 2.0
GCS_TIMEOUT_S = 1.0


class Ground:
    """The robot's side of the link on the rig, and the robot's clock.

    Lockstep: the link is one more endpoint of the lockstep runner. Real time: the link the
    bridge itself runs (``Bridge.add_ground_link``: its own thread, the core through the
    bridge's CoreFacade) -- the same wiring as ``ammr bridge --mavlink``."""

    def __init__(self, rig, config: GroundLinkConfig, unix_time_s: float | None = None) -> None:
        self.rig = rig
        runner = rig.runner
        self.lockstep = hasattr(runner, "run_until")
        if self.lockstep:
            self.transport = UdpTransport(parse_link_address("udpin:127.0.0.1:0"))
            self.core = rig.core
            self.link = GroundLink(self.core, config, t0_s=rig.t_s, unix_time_s=unix_time_s)
            runner.add(GroundLinkEndpoint(self.link, self.transport, rx_poll_s=0.002))
            self._wall0, self._sim0 = time.monotonic(), rig.t_s
        else:
            self.core = rig.bridge          # the bridge's CoreFacade: safe from this thread
            self.link = rig.runtime.add_ground_link("udpin:127.0.0.1:0", config=config)
            self.transport = rig.runtime.ground_transport
        self.port = self.transport.local_address[1]

    @property
    def t_s(self) -> float:
        return self.rig.t_s

    def tick(self) -> None:
        """Let the robot run up to the wall clock (lockstep) or just let time pass (realtime)."""
        if self.lockstep:
            self.rig.run_until(self._sim0 + time.monotonic() - self._wall0)
        time.sleep(0.002)

    def on_loop(self, fn):
        """``fn()`` where the core may be touched (the facade and the link's counters are safe to
        read from here in real time)."""
        return fn()

    def close(self) -> None:
        if self.lockstep:
            self.transport.close()


class Client:
    """A ground station: mavutil over UDP, MAVLink 2, common dialect, sysid 255."""

    def __init__(self, port: int, key: bytes | None = None, source_component: int = 190) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                               source_component=source_component, dialect="common")
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.mav = self.conn.mav
        self.msgs: list = []
        self.heartbeats = True
        self._next_hb = 0.0

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def service(self) -> None:
        """Heartbeat at GCS_HZ (while on) and read everything that has arrived."""
        now = time.monotonic()
        if self.heartbeats and now >= self._next_hb:
            self.heartbeat()
            self._next_hb = now + 1.0 / GCS_HZ
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                break
            self.msgs.append(m)

    def of_type(self, name: str, since: int = 0) -> list:
        return [m for m in self.msgs[since:] if m.get_type() == name]

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def mavlink2(monkeypatch):
    """mavutil in MAVLink 2 with the common dialect for this test; its module state restored."""
    before = (mavutil.mavlink, mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")
    yield
    mavutil.mavlink, mavutil.current_dialect = before


def run_until(ground: Ground, clients, predicate, timeout_s: float, what: str, every=None):
    """Service the client(s) and the robot until ``predicate()``; returns the robot's time."""
    deadline = time.monotonic() + timeout_s
    while True:
        for c in clients:
            c.service()
        if every is not None:
            every()
        ground.tick()
        if predicate():
            return ground.t_s
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s} s of wall time")


def wheel_speed_max(rig) -> float:
    return max(abs(w) for w in rig.world.wheels.speed_rad_s)


@pytest.mark.truth
def test_joystick_drives_the_plant_and_the_robot_stops_when_the_gcs_heartbeat_stops(rig_factory, mavlink2):
    rig = rig_factory()
    rig.start(enable=False)
    spec = rig.spec
    ground = Ground(rig, GroundLinkConfig.from_spec(spec, gcs_timeout_s=GCS_TIMEOUT_S))
    client = Client(ground.port)
    try:
        M = mavutil.mavlink
        # Connected: the robot answers the client's heartbeat with its own.
        run_until(ground, [client], lambda: client.of_type("HEARTBEAT"), 3.0, "robot heartbeat at the client")
        hb = client.of_type("HEARTBEAT")[0]
        assert hb.type == M.MAV_TYPE_GROUND_ROVER and hb.get_srcSystem() == spec.ground_link.sysid
        # Arm.
        client.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        run_until(ground, [client], lambda: client.of_type("COMMAND_ACK"), 2.0, "arm ACK")
        assert client.of_type("COMMAND_ACK")[0].result == M.MAV_RESULT_ACCEPTED
        assert ground.on_loop(lambda: ground.core.enabled)

        # Joystick half forward, streamed at 20 Hz as QGC does.
        joy = {"next": 0.0}

        def joystick():
            if time.monotonic() >= joy["next"]:
                client.mav.manual_control_send(1, 500, 0, 500, 0, 0)
                joy["next"] = time.monotonic() + 0.05

        start = len(client.msgs)
        t0 = ground.t_s
        run_until(ground, [client], lambda: ground.t_s - t0 > 1.5, 4.0, "1.5 s of driving", every=joystick)
        assert wheel_speed_max(rig) > 3.0                                   # the plant's wheels turn
        odo = client.of_type("ODOMETRY", start)
        assert len(odo) >= 10
        last = odo[-1]
        assert last.x > 0.3 and abs(last.y) < 0.02 and last.vx > 0.5       # forward in LOCAL_FRD
        assert odo[0].x < last.x and abs(last.q[0]) > 0.999                 # heading unchanged
        assert last.frame_id == M.MAV_FRAME_LOCAL_FRD

        # The heartbeat stops; the joystick does not.
        client.heartbeats = False
        settle = time.monotonic() + 0.1                                     # the last one lands
        run_until(ground, [client], lambda: time.monotonic() > settle, 1.0, "settling", every=joystick)
        t_hb = ground.on_loop(lambda: ground.link.gcs_last_heartbeat_s)
        t_stop = run_until(ground, [client], lambda: wheel_speed_max(rig) < 0.05, GCS_TIMEOUT_S + 4.0,
                           "wheels stopped after the GCS heartbeat stopped", every=joystick)
        lim = spec.base_limits
        ramp_s = 0.75 / lim.accel_max_m_s2                                  # 0.75 m/s to rest at the ramp
        assert GCS_TIMEOUT_S <= t_stop - t_hb <= GCS_TIMEOUT_S + ramp_s + 0.5, (t_hb, t_stop)
        st = ground.on_loop(lambda: ground.core.state())
        assert st.flags & SafetyFlag.GCS_LOST and st.base.twist_requested == (0.0, 0.0, 0.0)
        assert ground.on_loop(lambda: ground.link.counters().refused_link_down) > 0
        run_until(ground, [client], lambda: any(m.text.startswith("GCS lost") for m in client.of_type("STATUSTEXT")),
                  1.5, "the GCS-lost STATUSTEXT")
        # Telemetry after the stop (the STATUSTEXT above may have come before the wheels stopped,
        # and the last ODOMETRY then reports a period that ended before they did).
        after = len(client.msgs)
        run_until(ground, [client], lambda: len(client.of_type("ODOMETRY", after)) >= 2, 2.0, "ODOMETRY after the stop")
        assert abs(client.of_type("ODOMETRY")[-1].vx) < 0.05

        # The heartbeat returns: the flag clears.
        client.heartbeats = True
        run_until(ground, [client], lambda: not ground.on_loop(lambda: ground.core.flags & SafetyFlag.GCS_LOST),
                  1.5, "GCS_LOST cleared")
    finally:
        client.close()
        ground.close()


def test_signed_link_only_obeys_the_key_holder(rig_factory, mavlink2):
    rig = rig_factory()
    rig.start(enable=False)
    key = hashlib.sha256(b"hil signing test").digest()
    ground = Ground(rig, GroundLinkConfig.from_spec(rig.spec, signing_key=key), unix_time_s=time.time())
    intruder = Client(ground.port, source_component=191)
    owner = Client(ground.port, key=key)
    try:
        M = mavutil.mavlink
        intruder.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        t_end = time.monotonic() + 0.5
        run_until(ground, [intruder], lambda: time.monotonic() > t_end, 2.0, "intruder's half second")
        assert not intruder.of_type("COMMAND_ACK") and not ground.on_loop(lambda: ground.core.enabled)
        owner.service()
        owner.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        run_until(ground, [owner], lambda: owner.of_type("COMMAND_ACK"), 2.0, "the key holder's ACK")
        assert owner.of_type("COMMAND_ACK")[0].result == M.MAV_RESULT_ACCEPTED
        assert ground.on_loop(lambda: ground.core.enabled)
        assert owner.mav.signing.goodsig_count > 0                  # the robot's packets verified
        c = ground.on_loop(lambda: ground.link.counters())
        assert c.unsigned_rejected >= 2 and c.commands_accepted == 1
    finally:
        intruder.close()
        owner.close()
        ground.close()
