"""GroundLink without sockets: bytes from a real pymavlink encoder in, packets out decoded by a
pymavlink parser. The robot behind the link is a BridgeCore, alone (fed frames by hand) or
against the emulated plant in lockstep.

Expected MAVLink values are derived here independently of bridge/mavlink_link.py: rotation
matrices and a matrix-to-quaternion conversion for the frames, hashlib for the key format."""

from __future__ import annotations

import hashlib
import math
import random
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from ammr.bridge.core import BridgeCore
from ammr.bridge.mavlink_link import (
    SENSOR_BITS,
    GroundLink,
    GroundLinkConfig,
    manual_control_to_twist,
    passphrase_to_key,
    signing_key_from_bytes,
)
from ammr.bridge.state import BridgeState, NodeHealth, SafetyFlag
from ammr.errors import ConfigError, InputError
from ammr.protocol.frame import Frame
from ammr.protocol.messages import DoseRange, DoseRate, DoseStatus, EstopSource, NodeState

GCS_SYS, GCS_COMP = 255, 190
KEY = hashlib.sha256(b"test key for the ammr robot").digest()
UNIX0 = 1_700_000_000.0          # the wall clock at t = 0 in these tests (signing timestamps)

VEL_MASK = (M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
            | M.POSITION_TARGET_TYPEMASK_Z_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE)   # 0x5E7


class Gcs:
    """A ground station's encoder and the decoder of what the robot sends."""

    def __init__(self, sysid: int = GCS_SYS, key: bytes | None = None, rx_key: bytes | None = None) -> None:
        self.enc = M.MAVLink(None, srcSystem=sysid, srcComponent=GCS_COMP)
        if key is not None:
            self.enc.signing.secret_key = key
            self.enc.signing.sign_outgoing = True
            self.enc.signing.link_id = 7
            self.enc.signing.timestamp = int((UNIX0 - 1420070400) * 1e5)
        self.dec = M.MAVLink(None)
        self.dec.robust_parsing = True
        if rx_key is not None:
            self.dec.signing.secret_key = rx_key
            self.dec.signing.allow_unsigned_callback = lambda *_: False

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        return buf

    def heartbeat(self) -> bytes:
        return self.pack(self.enc.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))

    def command(self, cmd: int, p1: float = 0.0, p2: float = 0.0, target=(1, 1)) -> bytes:
        return self.pack(self.enc.command_long_encode(target[0], target[1], cmd, 0, p1, p2, 0, 0, 0, 0, 0))

    def manual(self, x: int, y: int = 0, z: int = 500, r: int = 0, target: int = 1) -> bytes:
        return self.pack(self.enc.manual_control_encode(target, x, y, z, r, 0))

    def velocity(self, frame: int, vx: float, vy: float, yaw_rate: float, mask: int = VEL_MASK, target=(1, 1)) -> bytes:
        return self.pack(self.enc.set_position_target_local_ned_encode(
            0, target[0], target[1], frame, mask, 0, 0, 0, vx, vy, 0.0, 0, 0, 0, 0, yaw_rate))

    def decode(self, packets: list[bytes]) -> list:
        out = []
        for p in packets:
            out.extend(m for m in (self.dec.parse_buffer(p) or []))
        return out


class Robot:
    """A core (with the plant in lockstep, or alone) and its GroundLink, stepped by hand."""

    def __init__(self, spec, *, plant: bool = True, config: GroundLinkConfig | None = None, unix_time_s: float = UNIX0,
                 **overrides) -> None:
        self.spec = spec
        self.core = BridgeCore(spec)
        self.runner = None
        if plant:
            from ammr.plant_models.plant import RobotPlant
            from ammr.runtime.lockstep import LockstepRunner

            self.plant = RobotPlant(spec)
            self.runner = LockstepRunner(spec, [self.core, *self.plant.nodes], advance=self.plant.advance)
        cfg = config or GroundLinkConfig.from_spec(spec, **overrides)
        self.link = GroundLink(self.core, cfg, unix_time_s=unix_time_s)
        self.t = 0.0
        self.out: list[tuple[float, bytes]] = []

    def at(self, t: float, *packets: bytes) -> list[bytes]:
        """Run to ``t``, hand the link ``packets``, poll it; returns the packets of this poll."""
        if self.runner is not None:
            self.runner.run_until(t)
        else:
            self.core.poll(t)
        self.t = t
        for p in packets:
            self.link.receive(t, p)
        got = self.link.poll(t)
        self.out.extend((t, p) for p in got)
        return got

    def run(self, t_end: float, dt: float = 0.01, every=None) -> None:
        """Poll every ``dt`` until ``t_end``; ``every(t)`` gives packets to send at each step."""
        t = self.t
        while t < t_end - 1e-9:
            t = round(t + dt, 9)
            self.at(t, *(every(t) if every else ()))

    def since(self, t0: float) -> list[bytes]:
        return [p for t, p in self.out if t >= t0]


def of_type(msgs, name):
    return [m for m in msgs if m.get_type() == name]


def acks(msgs, cmd=None):
    return [m for m in of_type(msgs, "COMMAND_ACK") if cmd is None or m.command == cmd]


def texts(msgs):
    return [m.text for m in of_type(msgs, "STATUSTEXT")]


@pytest.fixture
def robot(spec):
    r = Robot(spec)
    r.at(0.5)      # boards booted (pre-operational)
    return r


@pytest.fixture
def bare(spec):
    """The core alone (no boards): enough for the command paths."""
    r = Robot(spec, plant=False)
    r.at(0.5)
    return r


def connect(robot, gcs, t=None):
    t = robot.t + 0.01 if t is None else t
    return gcs.decode(robot.at(t, gcs.heartbeat()))


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def matrix_to_quaternion_wxyz(R):
    """Shepperd's method (w largest branch is enough for a rotation about z)."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


# =============================================================================================
# Configuration


def test_config_comes_from_the_spec_and_bad_values_name_the_field(spec):
    cfg = GroundLinkConfig.from_spec(spec)
    gl = spec.ground_link
    assert (cfg.sysid, cfg.compid, cfg.gcs_sysid, cfg.gcs_timeout_s) == (gl.sysid, gl.compid, gl.gcs_sysid,
                                                                        gl.gcs_timeout_s)
    assert (gl.sysid, gl.compid, gl.gcs_sysid) == (1, M.MAV_COMP_ID_AUTOPILOT1, 255)
    assert cfg.odometry_hz == gl.odometry_hz == 10.0 and cfg.heartbeat_hz == 1.0
    with pytest.raises(ConfigError, match="sysid = 0"):
        GroundLinkConfig.from_spec(spec, sysid=0)
    with pytest.raises(ConfigError, match="odometry_hz = -1"):
        GroundLinkConfig.from_spec(spec, odometry_hz=-1)
    with pytest.raises(ConfigError, match="signing_key must be 32 bytes"):
        GroundLinkConfig.from_spec(spec, signing_key=b"short")
    with pytest.raises(ConfigError, match="'odometry_rate'"):
        GroundLinkConfig.from_spec(spec, odometry_rate=5)
    with pytest.raises(ConfigError, match="unix_time_s"):
        GroundLink(BridgeCore(spec), replace(cfg, signing_key=KEY))


def test_ground_link_table_errors_name_file_key_and_value(tmp_path):
    from ammr.firmware_spec import load_spec, resource_text

    text = resource_text("behaviour.toml")
    bad = tmp_path / "behaviour.toml"
    bad.write_text(text.replace("gcs_sysid = 255", "gcs_sysid = 1"))
    with pytest.raises(ConfigError, match=r"behaviour.toml: ground_link.gcs_sysid = 1: must differ"):
        load_spec(behaviour=bad)
    bad.write_text(text.replace("gcs_timeout_s = 2.5", "gcs_timeout_s = -2"))
    with pytest.raises(ConfigError, match=r"ground_link.gcs_timeout_s = -2.0: must be > 0"):
        load_spec(behaviour=bad)
    bad.write_text(text.replace("dose_hz = 2.0", "dose_hz = 2.0\ndose_rate = 1"))
    with pytest.raises(ConfigError, match=r"ground_link.dose_rate = 1: unknown key"):
        load_spec(behaviour=bad)
    bad.write_text(text.replace("heartbeat_hz = 1.0", "heartbeat_hz = 0"))
    with pytest.raises(ConfigError, match=r"ground_link.heartbeat_hz = 0.0: must be > 0"):
        load_spec(behaviour=bad)


# =============================================================================================
# Heartbeat and telemetry


def test_heartbeat_identity_armed_flag_and_mavlink2(spec, robot):
    gcs = Gcs()
    pkts = robot.at(0.6)
    assert all(p[0] == 0xFD for p in pkts)                   # MAVLink 2 only
    hb = of_type(gcs.decode(robot.since(0.0)), "HEARTBEAT")[0]
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_GENERIC)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, M.MAV_COMP_ID_AUTOPILOT1)
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED and hb.system_status == M.MAV_STATE_STANDBY
    connect(robot, gcs)
    robot.at(0.7, gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    robot.run(2.0)
    hb = of_type(gcs.decode(robot.since(1.5)), "HEARTBEAT")[-1]
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == M.MAV_STATE_ACTIVE
    robot.at(2.1, gcs.command(M.MAV_CMD_DO_FLIGHTTERMINATION, 1))
    robot.run(3.05)
    hb = of_type(gcs.decode(robot.since(2.5)), "HEARTBEAT")[-1]
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == M.MAV_STATE_EMERGENCY


def test_telemetry_rates_follow_the_config(spec):
    r = Robot(spec, local_position_hz=5.0)
    r.run(4.0, dt=0.01)
    gcs = Gcs()
    msgs = gcs.decode(r.since(0.0))
    counts = {n: len(of_type(msgs, n)) for n in ("HEARTBEAT", "SYS_STATUS", "ODOMETRY", "LOCAL_POSITION_NED",
                                                 "ATTITUDE", "NAMED_VALUE_FLOAT")}
    cfg = r.link.config
    assert abs(counts["HEARTBEAT"] - 4 * cfg.heartbeat_hz) <= 1
    assert abs(counts["SYS_STATUS"] - 4 * cfg.sys_status_hz) <= 1
    assert abs(counts["ODOMETRY"] - 4 * cfg.odometry_hz) <= 1           # from the first encoder sample on
    assert abs(counts["LOCAL_POSITION_NED"] - 20) <= 1 and counts["ATTITUDE"] == counts["LOCAL_POSITION_NED"]
    assert abs(counts["NAMED_VALUE_FLOAT"] - 4 * cfg.dose_hz) <= 2       # the sensor's readings since boot
    hb_t = [t for t, p in r.out for m in gcs.decode([p]) if m.get_type() == "HEARTBEAT"]
    assert all(abs(b - a - 1.0) < 0.011 for a, b in zip(hb_t, hb_t[1:]))
    # A rate of 0 switches a stream off.
    quiet = Robot(spec, odometry_hz=0.0, dose_hz=0.0)
    quiet.run(1.5, dt=0.01)
    msgs = gcs.decode(quiet.since(0.0))
    assert not of_type(msgs, "ODOMETRY") and not of_type(msgs, "NAMED_VALUE_FLOAT") and of_type(msgs, "HEARTBEAT")


def test_odometry_in_local_frd_and_body_frd_derived_from_rotations(spec, robot):
    gcs = Gcs()
    connect(robot, gcs)
    robot.core.enable(t_s=robot.t)
    # Forward, left and counter-clockwise at once, through the core API (the link only reports).
    robot.run(3.0, every=lambda t: robot.core.set_twist(0.4, 0.2, 0.5, t_s=t) or ())
    robot.run(3.3, every=lambda t: robot.core.set_twist(0.4, 0.2, 0.5, t_s=t) or ())
    od = robot.core.state().odometry
    got = of_type(gcs.decode(robot.since(3.2)), "ODOMETRY")[-1]
    assert (got.frame_id, got.child_frame_id) == (M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD)
    assert got.estimator_type == M.MAV_ESTIMATOR_TYPE_NAIVE and got.quality == 100
    assert math.isnan(got.pose_covariance[0]) and math.isnan(got.velocity_covariance[0])
    # The odometry in the state may be one encoder sample newer than the one sent: compare with
    # the sample the message carries (time_usec).
    assert abs(got.time_usec / 1e6 - od.time_s) <= 0.1
    F = np.diag([1.0, -1.0, -1.0])                 # FLU <-> FRD: same x, y and z flipped
    yaw = od.pose.yaw_rad
    tol_p = 0.5 * 0.1 + 1e-3                        # up to one odometry period of travel apart
    p_expected = F @ np.array([od.pose.x_m, od.pose.y_m, 0.0])
    assert np.allclose([got.x, got.y, got.z], p_expected, atol=tol_p)
    R_frd = F @ rot_z(yaw) @ F                     # base_link FRD in local FRD
    q = matrix_to_quaternion_wxyz(R_frd)
    q_got = np.array(got.q)
    assert min(np.abs(q_got - q).max(), np.abs(q_got + q).max()) < 0.05 * 0.5 + 1e-3
    v_expected = F @ np.array([od.twist.vx_m_s, od.twist.vy_m_s, 0.0])
    assert np.allclose([got.vx, got.vy, got.vz], v_expected, atol=0.02)
    assert got.vx > 0.3 and got.vy < -0.1          # moving left is -y in FRD
    w_expected = F @ np.array([0.0, 0.0, od.twist.wz_rad_s])
    assert np.allclose([got.rollspeed, got.pitchspeed, got.yawspeed], w_expected, atol=0.02)
    assert got.yawspeed < -0.4                     # counter-clockwise from above is negative about down
    # After 3 s at 0.5 rad/s counter-clockwise the heading is ~1.4 rad to the left, -1.4 in FRD.
    assert -1.6 < 2 * math.atan2(q_got[3], q_got[0]) < -1.2


def _encoder_frames(spec, core, per_period_counts, latency_s, *, phase_s=0.0037, t0_s=0.5):
    """The wheel board's WheelEncoders frames: sample k (on the board's timer, every period) adds
    ``per_period_counts(k)`` (4 ints) to the counters; frame k is received ``latency_s(k)`` late."""
    from ammr.protocol.codec import Codec
    from ammr.protocol.messages import WheelEncoders

    enc = spec.frame("WheelEncoders")
    mod = 1 << enc.payload_signals[0].length
    tx = Codec(spec)
    counts = [100, 20000, 40000, 60000]
    k = 0
    while True:
        ts = t0_s + phase_s + k * enc.period_s
        counts = [(c + d) % mod for c, d in zip(counts, per_period_counts(k))]
        arb, data = tx.encode(WheelEncoders(*counts))
        yield Frame(arb, data, ts + latency_s(k), spec.nodes["host"].buses[0])
        k += 1


def _twist_counts(spec, core, twist):
    """Counts per period of a constant ``twist`` (floats: the caller accumulates the fractions)."""
    rpc = 2 * math.pi / spec.robot.encoder.counts_per_wheel_rev
    return [w * spec.frame("WheelEncoders").period_s / rpc for w in core.mecanum.wheel_matrix @ np.array(twist)]


def _drive_link(r, frames, t_end):
    """Hand the core its encoder frames in time order and poll the link every millisecond."""
    pending = next(frames)
    t = r.t
    while t < t_end - 1e-12:
        t = round(t + 0.001, 9)
        while pending.timestamp_s <= t:
            r.core.on_frame(pending)
            pending = next(frames)
        r.t = t
        r.out.extend((t, p) for p in r.link.poll(t))


@pytest.mark.parametrize("latency", ["none", "alternating", "uniform"])
@pytest.mark.parametrize("twist", [(0.3, 0.0, 0.4), (0.0, 0.5, 0.0), (1.0, -0.4, -1.2)], ids=["vx+wz", "vy", "all"])
def test_odometry_stream_velocity_is_the_twist_whatever_the_arrival_jitter(spec, twist, latency):
    """Counts of a constant twist, received with the jitter of a real-time receiver: every
    ODOMETRY message reads the twist within 0.5 % (before: one phase of a +-5 % ripple)."""
    import random

    rng = random.Random(7)
    lat = {"none": lambda k: 0.0002, "alternating": lambda k: 0.0002 + (0.0005 if k % 2 else 0.0),
           "uniform": lambda k: rng.uniform(0.0, 0.003)}[latency]
    r = Robot(spec, plant=False)
    per = _twist_counts(spec, r.core, twist)
    acc = [0.0] * 4
    emitted = [0] * 4

    def counts(k):
        out = []
        for i in range(4):
            acc[i] += per[i]
            n = math.floor(acc[i]) - emitted[i]
            emitted[i] += n
            out.append(n)
        return out

    _drive_link(r, _encoder_frames(spec, r.core, counts, lat), 3.0)
    got = [m for m in of_type(Gcs().decode(r.since(1.0)), "ODOMETRY")]
    assert len(got) >= 19
    vmag = math.hypot(twist[0], twist[1])
    for m in got:      # FRD: vy and the yaw rate flip sign
        assert abs(m.vx - twist[0]) <= 0.005 * vmag + 1e-4, (m.time_usec, m.vx)
        assert abs(-m.vy - twist[1]) <= 0.005 * vmag + 1e-4, (m.time_usec, m.vy)
        assert abs(-m.yawspeed - twist[2]) <= 0.005 * abs(twist[2]) + 1e-3, (m.time_usec, m.yawspeed)


def test_odometry_stream_velocity_is_the_mean_over_its_period(spec):
    """A real ripple (alternate samples 480 and 540 counts per wheel: a motor's cogging, say) is
    what the odometry reports sample by sample; the 10 Hz ODOMETRY reports its mean over the
    message period, not whichever phase it happens to land on."""
    r = Robot(spec, plant=False)
    _drive_link(r, _encoder_frames(spec, r.core, lambda k: [540 if k % 2 else 480] * 4, lambda k: 0.0003), 3.0)
    rpc = 2 * math.pi / spec.robot.encoder.counts_per_wheel_rev
    r_w = spec.robot.base.wheel_radius_m
    period = spec.frame("WheelEncoders").period_s
    v_mean = r_w * 510 * rpc / period            # forward: every wheel turns alike
    samples = {round(s, 4) for s in (r_w * 480 * rpc / period, r_w * 540 * rpc / period)}
    assert {round(r.core.state().odometry.twist.vx_m_s, 4)} <= samples   # the odometry itself: per sample
    got = of_type(Gcs().decode(r.since(1.0)), "ODOMETRY")
    assert len(got) >= 19
    for m in got:
        assert m.vx == pytest.approx(v_mean, rel=1e-6), (m.time_usec, m.vx)
        assert abs(m.vy) < 1e-9 and abs(m.yawspeed) < 1e-9


def test_odometry_stream_reads_a_steady_twist_within_half_a_percent_in_lockstep(spec):
    r = Robot(spec)
    r.at(0.5)
    r.core.enable(t_s=r.t)
    twist = (0.3, 0.0, 0.4)
    r.run(4.0, every=lambda t: r.core.set_twist(*twist, t_s=t) or ())      # ramp up and settle
    got = of_type(Gcs().decode(r.since(2.0)), "ODOMETRY")
    assert len(got) >= 19
    for m in got:
        assert m.vx == pytest.approx(twist[0], rel=0.005), m.time_usec
        assert abs(m.vy) <= 0.005 * twist[0]
        assert -m.yawspeed == pytest.approx(twist[2], rel=0.005), m.time_usec


def test_local_position_ned_and_attitude_use_odom_x_as_north(spec):
    r = Robot(spec, local_position_hz=10.0)
    r.at(0.5)
    r.core.enable(t_s=r.t)
    r.run(1.5, every=lambda t: r.core.set_twist(0.0, 0.0, 1.0, t_s=t) or ())    # turn left ~1 rad
    r.run(3.5, every=lambda t: r.core.set_twist(0.5, 0.0, 0.0, t_s=t) or ())    # then drive forward
    gcs = Gcs()
    od = r.core.state().odometry
    lp = of_type(gcs.decode(r.since(3.35)), "LOCAL_POSITION_NED")[-1]
    att = of_type(gcs.decode(r.since(3.35)), "ATTITUDE")[-1]
    yaw = od.pose.yaw_rad
    assert 0.7 < yaw < 1.3
    v_odom = rot_z(yaw) @ np.array([od.twist.vx_m_s, od.twist.vy_m_s, 0.0])
    v_ned = np.diag([1.0, -1.0, -1.0]) @ v_odom      # north = odom x, east = -odom y, down = -z
    assert np.allclose([lp.vx, lp.vy, lp.vz], v_ned, atol=0.03)
    assert lp.vx > 0.1 and lp.vy < -0.2              # heading north-west-ish: east component negative
    assert abs(lp.x - od.pose.x_m) < 0.06 and abs(lp.y + od.pose.y_m) < 0.06
    assert abs(att.yaw + yaw) < 0.02 and att.roll == att.pitch == 0.0


def test_sys_status_battery_sensor_bits_and_errors(spec, robot):
    gcs = Gcs()
    connect(robot, gcs)
    robot.run(2.05)
    st = robot.core.state()
    ss = of_type(gcs.decode(robot.since(1.5)), "SYS_STATUS")[-1]
    assert abs(ss.voltage_battery - st.bus_voltage_v * 1000) <= 500     # a 10 Hz status, sent at 1 Hz
    assert ss.current_battery == -1 and ss.battery_remaining == -1
    for name in ("wheel", "battery", "arm", "sensor", "gcs", "prearm"):
        assert ss.onboard_control_sensors_present & SENSOR_BITS[name], name
    assert SENSOR_BITS["wheel"] == M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert SENSOR_BITS["sensor"] == M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    # Disarmed: drives present and healthy, not enabled; the battery and the link healthy.
    assert not ss.onboard_control_sensors_enabled & SENSOR_BITS["wheel"]
    assert ss.onboard_control_sensors_health & (SENSOR_BITS["wheel"] | SENSOR_BITS["battery"] | SENSOR_BITS["gcs"]
                                                | SENSOR_BITS["prearm"] | SENSOR_BITS["arm"])
    assert (ss.errors_comm, ss.drop_rate_comm) == (0, 0)
    # Corrupt CAN frames (bad CRC on a heartbeat) show up as errors and a drop rate.
    hb = spec.frame("Heartbeat_Wheel")
    for k in range(5):
        robot.core.on_frame(Frame(hb.frame_id, bytes(8), robot.t + 0.001 * k, "can0"))
    robot.run(3.05)
    ss = of_type(gcs.decode(robot.since(2.5)), "SYS_STATUS")[-1]
    assert ss.errors_comm == 5 and ss.errors_count3 == 5 and ss.drop_rate_comm > 0


def test_system_status_and_sensor_health_from_hand_made_states(spec):
    link = GroundLink(BridgeCore(spec))

    def node(name, alive=True, faults=(), hb=10):
        return NodeHealth(name, 1, NodeState.OPERATIONAL, alive, 0.0, 1.0, hb, 0, 0, 0, 0, 0, 0, tuple(faults), 0, 0,
                          0, 0)

    def state(nodes, flags=SafetyFlag.NONE, enabled=False, v=None):
        return BridgeState(1.0, enabled, flags, None, None, None, None, {n.name: n for n in nodes},
                           bus_voltage_v=v)

    ok = [node("wheel"), node("arm"), node("sensor")]
    assert GroundLink.system_status(state([node(n.name, hb=0, alive=False) for n in ok])) == M.MAV_STATE_BOOT
    assert GroundLink.system_status(state(ok)) == M.MAV_STATE_STANDBY
    assert GroundLink.system_status(state(ok, enabled=True)) == M.MAV_STATE_ACTIVE
    assert GroundLink.system_status(state(ok, SafetyFlag.ESTOP, True)) == M.MAV_STATE_EMERGENCY
    lost = [node("wheel", alive=False), node("arm"), node("sensor")]
    assert GroundLink.system_status(state(lost, enabled=True)) == M.MAV_STATE_CRITICAL
    assert GroundLink.system_status(state(ok, SafetyFlag.GCS_LOST, True)) == M.MAV_STATE_CRITICAL
    hot = [node("wheel", faults=("overtemperature",)), node("arm"), node("sensor")]
    assert GroundLink.system_status(state(hot)) == M.MAV_STATE_CRITICAL
    benign = [node("wheel", faults=("command_timeout",)), node("arm", faults=("estop",)), node("sensor")]
    assert GroundLink.system_status(state(benign)) == M.MAV_STATE_STANDBY
    _, _, health = link.sensor_bits(state(hot, v=48.0), 1.0)
    assert not health & SENSOR_BITS["wheel"] and health & SENSOR_BITS["battery"] and health & SENSOR_BITS["arm"]
    _, _, health = link.sensor_bits(state([node("wheel", faults=("undervoltage",))], v=30.0), 1.0)
    assert not health & SENSOR_BITS["battery"]
    _, enabled, health = link.sensor_bits(state(ok, enabled=True, v=48.0), 1.0)
    assert enabled & SENSOR_BITS["wheel"] and enabled & SENSOR_BITS["arm"]
    assert health & SENSOR_BITS["prearm"]          # "always healthy when armed"
    assert not health & SENSOR_BITS["gcs"] and not health & SENSOR_BITS["sensor"]   # no GCS, no IMU sample


def test_dose_rate_as_named_value_float(spec, codec):
    r = Robot(spec, plant=False)
    arb, data = codec.encode(DoseRate(123.5, DoseRange.MEDIUM, DoseStatus.OK, 0.5))
    r.core.on_frame(Frame(arb, data, 0.2, "can0"))
    r.run(1.0, dt=0.05)
    nv = of_type(Gcs().decode(r.since(0.0)), "NAMED_VALUE_FLOAT")
    assert nv and all(m.name == "DOSE_USVH" and m.value == pytest.approx(123.5) for m in nv)
    assert nv[0].time_boot_ms == 200
    # A reading older than the DoseRate timeout is not repeated.
    r.run(0.2 + spec.frame("DoseRate").timeout_s + 1.0, dt=0.05)
    late = of_type(Gcs().decode(r.since(0.2 + spec.frame("DoseRate").timeout_s + 0.5)), "NAMED_VALUE_FLOAT")
    assert not late


# =============================================================================================
# STATUSTEXT


def _mavproxy_reassemble(msgs):
    """MAVProxy's STATUSTEXT reassembly (MAVProxy 1.8.75, MAVProxy/modules/mavproxy_link.py,
    ``PendingText``): chunks of one ``id`` keyed by ``chunk_seq``; a chunk whose text is not 50
    characters long (or any text with id 0) is the last; the message is complete when every
    chunk up to it has arrived. Returns the completed texts in order."""
    pending: dict[int, dict] = {}
    done = []
    for m in msgs:
        p = pending.setdefault(m.id, {"chunks": {}, "expected": None})
        p["chunks"][m.chunk_seq if m.id else 0] = m.text
        if len(m.text) != 50 or m.id == 0:
            p["expected"] = (m.chunk_seq if m.id else 0) + 1
        if p["expected"] is not None and p["expected"] == len(p["chunks"]):
            done.append("".join(p["chunks"][k] for k in sorted(p["chunks"])))
            del pending[m.id]
    return done, pending


def _qgc_reassemble(msgs):
    """QGroundControl's (src/MAVLink/StatusTextHandler.cc, ``_handleStatusText``): id 0 is a
    whole message; otherwise chunks collect until one is shorter than 50 characters (it held
    the NUL); an empty chunk is shown as " ... " (a missing chunk)."""
    done, chunks = [], None
    for m in msgs:
        if m.id == 0:
            done.append(m.text)
            continue
        chunks = (chunks or []) + [m.text]
        if len(m.text) < 50:
            done.append("".join(c if c else " ... " for c in chunks))
            chunks = None
    return done, chunks


def _expected_text(text: str) -> str:
    """What the robot promises to deliver for ``text`` (docs/ground_station.md, STATUSTEXT)."""
    import unicodedata

    out = "".join(ch if ch < "\x80" and ch != "\x00" else
                  (unicodedata.normalize("NFKD", ch).encode("ascii", "ignore").decode() or "?") for ch in text)
    if len(out) > 50 and len(out) % 50 == 0:
        out += " "               # the last chunk must hold the NUL: one trailing space
    if len(out) > 199:
        out = out[:196] + "..."
    return out


@pytest.mark.parametrize("alphabet", ["ascii", "unicode"])
def test_statustext_of_every_length_arrives_whole_and_never_as_an_empty_message(spec, alphabet):
    """Every length 0..300 (50, 100, 150, 200 included): pymavlink sees no empty STATUSTEXT, and
    MAVProxy's and QGC's reassembly both give back the text (ASCII: pymavlink decodes the field
    as ASCII and QGC ends a chunk at fewer than 50 characters, so a multi-byte character would
    end the message early)."""
    r = Robot(spec, plant=False, statustext_queue=400)
    base = "arm stream stopped: q3 would step 0.5 rad " if alphabet == "ascii" else "dose 12 µSv/h at 25 °C, née "
    texts_in = [(base * 10)[:n] for n in range(0, 301)]
    for t in texts_in:
        r.link._text(M.MAV_SEVERITY_INFO, t)
    msgs = of_type(Gcs().decode(r.at(0.1)), "STATUSTEXT")
    assert all(m.text for m in msgs), "an empty STATUSTEXT"
    assert all(len(m.text.encode("ascii")) <= 50 for m in msgs)
    expected = [_expected_text(t) for t in texts_in if t]
    for reassemble in (_mavproxy_reassemble, _qgc_reassemble):
        done, left = reassemble(msgs)
        assert not left and done == expected
    # One message for up to 50 bytes (id 0), chunks with one id and consecutive chunk_seq beyond.
    by_id: dict[int, list] = {}
    singles = [m for m in msgs if m.id == 0]
    for m in msgs:
        if m.id:
            by_id.setdefault(m.id, []).append(m.chunk_seq)
    assert len(singles) == sum(1 for e in expected if len(e) <= 50)
    assert all(seqs == list(range(len(seqs))) and 2 <= len(seqs) <= 4 for seqs in by_id.values())


@pytest.mark.parametrize("how", ["gcs", "host_api"])
@pytest.mark.parametrize("encoding", ["COMMAND_LONG", "COMMAND_INT"])
def test_arming_while_e_stopped_names_the_mavlink_command_that_releases_it(spec, bare, how, encoding):
    gcs = Gcs()
    ARM, TERM = M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_FLIGHTTERMINATION

    def command(cmd, p1):
        if encoding == "COMMAND_LONG":
            return gcs.command(cmd, p1)
        return gcs.pack(gcs.enc.command_int_encode(1, 1, 0, cmd, 0, 0, p1, 0, 0, 0, 0, 0, 0))

    connect(bare, gcs)
    if how == "gcs":
        bare.at(0.6, command(TERM, 1))
    else:
        bare.core.estop(t_s=bare.t)
    msgs = gcs.decode(bare.at(0.7, command(ARM, 1)))
    (ack,) = acks(msgs)
    assert ack.result == M.MAV_RESULT_DENIED
    done, _ = _mavproxy_reassemble(of_type(msgs, "STATUSTEXT"))
    (text,) = [t for t in done if "e-stop" in t]
    assert "MAV_CMD_DO_FLIGHTTERMINATION" in text and "param1 0" in text, text
    assert "()" not in text and "clear_estop" not in text          # not a Python call
    # And that command does release it (as the text says); arming then works.
    (ack,) = acks(gcs.decode(bare.at(0.8, command(TERM, 0))))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    (ack,) = acks(gcs.decode(bare.at(0.9, command(ARM, 1))))
    assert ack.result == M.MAV_RESULT_ACCEPTED and bare.core.enabled


def test_events_and_faults_become_statustext_with_severity(spec, robot):
    gcs = Gcs()
    connect(robot, gcs)
    robot.at(0.6, gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    robot.core.estop(t_s=robot.t, source=EstopSource.HOST_API)
    robot.run(1.2)
    msgs = of_type(gcs.decode(robot.since(0.0)), "STATUSTEXT")
    by_text = {m.text: m.severity for m in msgs}
    assert by_text["ground station connected (sysid 255)"] == M.MAV_SEVERITY_INFO
    assert by_text["enabled (armed)"] == M.MAV_SEVERITY_INFO
    assert by_text["E-STOP latched (host_api)"] == M.MAV_SEVERITY_CRITICAL
    assert by_text["wheel fault: estop"] == M.MAV_SEVERITY_INFO            # a reaction, not broken hardware
    assert any(t.startswith("board up: wheel") for t in by_text)


def test_long_statustext_is_chunked_and_the_queue_is_bounded(spec):
    r = Robot(spec, plant=False, statustext_queue=3)
    long = "arm stream stopped: " + "q3 would step 0.5000 rad in one period " * 3
    r.link._text(M.MAV_SEVERITY_ERROR, long)
    chunks = of_type(Gcs().decode(r.at(0.1)), "STATUSTEXT")
    assert len(chunks) == math.ceil(len(long) / 50) and len({c.id for c in chunks}) == 1 and chunks[0].id != 0
    assert [c.chunk_seq for c in chunks] == list(range(len(chunks)))
    assert "".join(c.text for c in chunks) == long
    for i in range(5):
        r.link._text(M.MAV_SEVERITY_INFO, f"t{i}")
    got = texts(Gcs().decode(r.at(0.3)))
    assert got == ["t2", "t3", "t4"] and r.link.counters().statustext_dropped == 2


# =============================================================================================
# Commands


def test_arm_disarm_with_acks_and_reasons(spec, bare):
    gcs = Gcs()
    ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
    # Before the ground station's heartbeat: the link cannot be watched, arming is denied.
    msgs = gcs.decode(bare.at(0.55, gcs.command(ARM, 1)))
    (ack,) = acks(msgs, ARM)
    assert ack.result == M.MAV_RESULT_DENIED and (ack.target_system, ack.target_component) == (GCS_SYS, GCS_COMP)
    assert any("no GCS heartbeat" in t for t in texts(msgs)) and not bare.core.enabled
    connect(bare, gcs)
    (ack,) = acks(gcs.decode(bare.at(0.6, gcs.command(ARM, 1))))
    assert ack.result == M.MAV_RESULT_ACCEPTED and bare.core.enabled
    (ack,) = acks(gcs.decode(bare.at(0.7, gcs.command(ARM, 0))))
    assert ack.result == M.MAV_RESULT_ACCEPTED and not bare.core.enabled
    bare.at(0.8, gcs.command(ARM, 1))
    (ack,) = acks(gcs.decode(bare.at(0.9, gcs.command(ARM, 0, 21196))))     # force disarm
    assert ack.result == M.MAV_RESULT_ACCEPTED and not bare.core.enabled
    (ack,) = acks(gcs.decode(bare.at(1.0, gcs.command(ARM, 0.5))))
    assert ack.result == M.MAV_RESULT_DENIED
    # COMMAND_INT takes the same path.
    cmd_int = gcs.pack(gcs.enc.command_int_encode(1, 1, 0, ARM, 0, 0, 1, 0, 0, 0, 0, 0, 0))
    (ack,) = acks(gcs.decode(bare.at(1.1, cmd_int)))
    assert ack.result == M.MAV_RESULT_ACCEPTED and bare.core.enabled
    c = bare.link.counters()
    assert (c.commands_accepted, c.commands_denied) == (5, 2)


def test_flight_termination_is_the_estop_and_enable_is_denied_while_latched(spec, bare):
    gcs = Gcs()
    ARM, TERM = M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_FLIGHTTERMINATION
    connect(bare, gcs)
    bare.at(0.6, gcs.command(ARM, 1))
    (ack,) = acks(gcs.decode(bare.at(0.7, gcs.command(TERM, 1))))
    assert ack.result == M.MAV_RESULT_ACCEPTED and bare.core.estop_latched
    assert bare.core.flags & SafetyFlag.ESTOP
    assert any(e.kind == "estop" and "ground_station" in e.detail for e in bare.core.events)
    msgs = gcs.decode(bare.at(0.8, gcs.command(ARM, 1)))
    (ack,) = acks(msgs)
    assert ack.result == M.MAV_RESULT_DENIED
    joined = "".join(texts(msgs))
    assert "e-stop is latched" in joined
    (ack,) = acks(gcs.decode(bare.at(0.9, gcs.command(TERM, 0))))           # release
    assert ack.result == M.MAV_RESULT_ACCEPTED and not bare.core.estop_latched and not bare.core.enabled
    (ack,) = acks(gcs.decode(bare.at(1.0, gcs.command(ARM, 1))))
    assert ack.result == M.MAV_RESULT_ACCEPTED and bare.core.enabled


def test_unknown_commands_are_unsupported_and_other_targets_ignored(spec, bare):
    gcs = Gcs()
    connect(bare, gcs)
    (ack,) = acks(gcs.decode(bare.at(0.6, gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0))))
    assert ack.result == M.MAV_RESULT_UNSUPPORTED and ack.command == M.MAV_CMD_NAV_TAKEOFF
    assert not acks(gcs.decode(bare.at(0.7, gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(2, 1)))))
    assert not acks(gcs.decode(bare.at(0.8, gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 154)))))
    (ack,) = acks(gcs.decode(bare.at(0.9, gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 0)))))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    c = bare.link.counters()
    assert c.commands_unsupported == 1 and c.not_for_us == 2


def test_manual_control_scaled_onto_the_base_limits(spec, bare):
    lim = spec.base_limits
    gcs = Gcs()
    connect(bare, gcs)
    req = lambda: bare.core.state().base.twist_requested
    bare.at(0.6, gcs.manual(1000))
    assert req() == (lim.vx_max_m_s, 0.0, 0.0)
    bare.at(0.61, gcs.manual(-500, 500, 0, 250))           # back, right, clockwise
    assert req() == pytest.approx((-0.5 * lim.vx_max_m_s, -0.5 * lim.vy_max_m_s, -0.25 * lim.wz_max_rad_s))
    bare.at(0.62, gcs.manual(32767, -1000, 32767, 32767))  # INT16_MAX: axis invalid -> 0; z never used
    assert req() == (0.0, lim.vy_max_m_s, 0.0)
    before = req()
    msgs = gcs.decode(bare.at(0.63, gcs.manual(1500)))
    assert req() == before and any("outside [-1000, 1000]" in t for t in texts(msgs))
    bare.at(0.64, gcs.manual(300, target=9))                # for another vehicle
    assert req() == before
    c = bare.link.counters()
    assert (c.setpoints_accepted, c.setpoints_rejected, c.not_for_us) == (3, 1, 1)
    assert manual_control_to_twist(0, 0, 1000, 1.0, 1.0, 2.0) == (0.0, 0.0, -2.0)


def test_velocity_setpoints_in_body_frames(spec, bare):
    gcs = Gcs()
    connect(bare, gcs)
    req = lambda: bare.core.state().base.twist_requested
    for frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_FRD, M.MAV_FRAME_BODY_OFFSET_NED):
        bare.at(bare.t + 0.01, gcs.velocity(frame, 0.5, 0.2, 0.3))
        # FRD -> FLU: vy (right) -> -vy (left), yaw rate about down -> minus the rate about up.
        assert req() == pytest.approx((0.5, -0.2, -0.3)), frame
    bare.at(bare.t + 0.01, gcs.velocity(M.MAV_FRAME_BODY_NED, 0.5, 0.2, 0.3,
                                          mask=VEL_MASK | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
                                          | M.POSITION_TARGET_TYPEMASK_VY_IGNORE))
    assert req() == pytest.approx((0.5, 0.0, 0.0))


def test_velocity_setpoint_in_local_ned_is_an_odom_twist(spec, robot):
    gcs = Gcs()
    connect(robot, gcs)
    robot.core.enable(t_s=robot.t)
    hb = lambda t: [gcs.heartbeat()] if abs(t * 10 - round(t * 10)) < 1e-6 and round(t * 10) % 5 == 0 else []
    robot.run(2.5, every=lambda t: (robot.core.set_twist(0.0, 0.0, 1.0, t_s=t), hb(t))[1])   # turn left
    robot.at(robot.t + 0.001, gcs.velocity(M.MAV_FRAME_LOCAL_NED, 0.4, 0.3, 0.0))
    yaw = robot.core.odometry.pose.yaw_rad          # the heading the core rotated with
    assert 1.0 < yaw < 2.0
    # Independently: north = odom x, east = -odom y; the body components are R(yaw)^T v_odom.
    v_odom = np.array([0.4, -0.3, 0.0])
    v_body = rot_z(yaw).T @ v_odom
    assert robot.core.state().base.twist_requested == pytest.approx((v_body[0], v_body[1], 0.0), abs=1e-6)  # float32


def test_other_setpoints_are_refused_and_counted(spec):
    robot = Robot(spec, plant=False, report_interval_s=0.0)     # a STATUSTEXT for every refusal here
    robot.at(0.5)
    gcs = Gcs()
    connect(robot, gcs)
    robot.at(0.6, gcs.velocity(M.MAV_FRAME_BODY_NED, 0.3, 0.0, 0.0))
    good = robot.core.state().base.twist_requested
    position_only = 0x0DF8
    accel = VEL_MASK & ~M.POSITION_TARGET_TYPEMASK_AX_IGNORE
    yaw_angle = VEL_MASK & ~M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    force = VEL_MASK | M.POSITION_TARGET_TYPEMASK_FORCE_SET
    cases = [gcs.velocity(M.MAV_FRAME_BODY_NED, 0.1, 0, 0, mask=m) for m in (position_only, accel, yaw_angle, force)]
    cases += [gcs.velocity(M.MAV_FRAME_GLOBAL_RELATIVE_ALT, 0.1, 0, 0),     # a frame we cannot follow
              gcs.velocity(M.MAV_FRAME_BODY_NED, math.nan, 0, 0),           # NaN
              gcs.velocity(M.MAV_FRAME_BODY_NED, 10.0, 0, 0)]               # beyond [limits.base]
    t = 0.6
    msgs = []
    for p in cases:
        t += 0.01
        msgs += gcs.decode(robot.at(t, p))
        assert robot.core.state().base.twist_requested == good
    c = robot.link.counters()
    assert c.setpoints_rejected == len(cases) and c.setpoints_accepted == 1
    joined = "".join(texts(msgs))                  # chunks of long texts joined
    assert "type_mask 0x0DF8 refused" in joined and "frame 3 refused" in joined and "beyond its limit" in joined
    assert "vx_m_s = nan" in joined


def test_refusal_reports_are_rate_limited_but_all_counted(spec):
    r = Robot(spec, plant=False)
    gcs = Gcs()
    r.at(0.1, gcs.heartbeat())
    interval = r.link.config.report_interval_s
    msgs = []
    for k in range(10):
        msgs += gcs.decode(r.at(0.2 + k * 0.01, gcs.manual(2000)))
    msgs += gcs.decode(r.at(0.2 + interval, gcs.manual(2000)))
    assert len([t for t in texts(msgs) if "outside" in t]) == 2
    assert r.link.counters().setpoints_rejected == 11


# =============================================================================================
# Failsafe, foreign systems


def test_gcs_heartbeat_loss_stops_the_base_and_sets_gcs_lost(spec, robot):
    gcs = Gcs()
    timeout = robot.link.config.gcs_timeout_s
    t_hb = 0.6
    connect(robot, gcs, t_hb)
    robot.core.enable(t_s=robot.t)
    assert robot.link.next_wakeup_s() <= t_hb + timeout + 1e-6
    # The joystick keeps streaming, the heartbeat does not.
    robot.run(t_hb + timeout - 0.01, every=lambda t: [gcs.manual(500)])
    assert robot.link.gcs_link_up() and not robot.core.flags & SafetyFlag.GCS_LOST
    assert robot.core.state().base.twist_requested[0] > 0
    robot.run(t_hb + timeout + 0.02, dt=0.01, every=lambda t: [gcs.manual(500)])
    st = robot.core.state()
    assert st.flags & SafetyFlag.GCS_LOST and st.base.twist_requested == (0.0, 0.0, 0.0)
    lost_ev = [e for e in robot.core.events if e.kind == "gcs_lost"]
    assert len(lost_ev) == 1 and t_hb + timeout < lost_ev[0].t_s <= t_hb + timeout + 0.01 + 1e-9
    msgs = gcs.decode(robot.since(t_hb + timeout))
    assert any(m.text.startswith("GCS lost") and m.severity == M.MAV_SEVERITY_CRITICAL
               for m in of_type(msgs, "STATUSTEXT"))
    assert robot.link.counters().refused_link_down >= 1
    # The wheels come to rest while the joystick keeps asking.
    robot.run(robot.t + 1.5, every=lambda t: [gcs.manual(500)])
    assert max(map(abs, robot.plant.world.wheels.speed_rad_s)) < 1e-3
    # The heartbeat returns: flag cleared, setpoints accepted again.
    robot.at(robot.t + 0.01, gcs.heartbeat(), gcs.manual(500))
    assert not robot.core.flags & SafetyFlag.GCS_LOST and robot.core.state().base.twist_requested[0] > 0
    assert "GCS link restored" in texts(gcs.decode(robot.since(robot.t)))
    assert robot.link.counters().gcs_lost == 1


def test_failsafe_timeout_is_configurable_and_the_link_wakes_for_it(spec):
    r = Robot(spec, plant=False, gcs_timeout_s=0.3)
    gcs = Gcs()
    r.at(0.1, gcs.heartbeat())
    # Driven only at its own wakeups (as a runner does), the link trips right at the deadline.
    while not r.core.flags & SafetyFlag.GCS_LOST:
        w = r.link.next_wakeup_s()
        assert w <= 0.4 + 1e-6
        r.at(max(w, r.t))
    (ev,) = [e for e in r.core.events if e.kind == "gcs_lost"]
    assert ev.t_s == pytest.approx(0.4, abs=1e-6)


def test_foreign_system_ids_are_ignored_and_counted(spec, bare):
    intruder = Gcs(sysid=42)
    msgs = intruder.decode(bare.at(0.6, intruder.heartbeat(), intruder.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1),
                                    intruder.manual(1000)))
    assert not acks(msgs) and not bare.core.enabled and not bare.link.gcs_seen
    assert bare.link.counters().foreign_sysid == 3
    # The allowed system ID is configurable.
    r2 = Robot(spec, plant=False, gcs_sysid=42)
    r2.at(0.5)
    connect(r2, intruder)
    (ack,) = acks(intruder.decode(r2.at(0.6, intruder.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))))
    assert ack.result == M.MAV_RESULT_ACCEPTED and r2.core.enabled


# =============================================================================================
# Signing


def test_signing_accepts_signed_rejects_unsigned_and_bad_signatures(spec):
    r = Robot(spec, signing_key=KEY)
    r.at(0.5)
    ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
    unsigned = Gcs(rx_key=KEY)
    msgs = unsigned.decode(r.at(0.55, unsigned.heartbeat(), unsigned.command(ARM, 1)))
    assert not acks(msgs) and not r.core.enabled and not r.link.gcs_seen   # an unsigned heartbeat does not count
    assert r.link.counters().unsigned_rejected == 2
    # Forged packets on the genuine GCS's stream (same link id, system, component), with a
    # timestamp far ahead: refused, and they must not make the genuine packets look replayed.
    wrong = Gcs(key=hashlib.sha256(b"not the key").digest(), rx_key=KEY)
    wrong.enc.signing.timestamp += 10**9
    assert not acks(wrong.decode(r.at(0.6, wrong.heartbeat(), wrong.command(ARM, 1))))
    assert r.link.counters().bad_signature == 2 and not r.core.enabled
    signed = Gcs(key=KEY, rx_key=KEY)
    connect(r, signed, 0.65)
    arm = signed.command(ARM, 1)
    msgs = signed.decode(r.at(0.7, arm))
    (ack,) = acks(msgs)
    assert ack.result == M.MAV_RESULT_ACCEPTED and r.core.enabled
    # Everything the robot sends is signed and verifies with the key (the decoder refuses unsigned).
    assert all(p[2] & M.MAVLINK_IFLAG_SIGNED for _, p in r.out)
    fresh = Gcs(rx_key=KEY)                        # a decoder that has not seen these packets yet
    got = fresh.decode(r.since(0.0))
    assert of_type(got, "HEARTBEAT") and not of_type(got, "BAD_DATA") and all(m._signed for m in got)
    # A recorded signed packet played back is refused (its timestamp is not newer).
    r.at(0.8, signed.command(ARM, 0))
    assert not r.core.enabled
    before = r.link.counters().bad_signature
    r.at(0.9, arm)
    assert not r.core.enabled and r.link.counters().bad_signature == before + 1


def test_key_file_format_raw_hex_or_passphrase():
    raw = bytes(range(32))
    assert signing_key_from_bytes(raw) == raw
    assert signing_key_from_bytes(raw.hex().encode() + b"\n") == raw                  # QGC's raw key form
    assert signing_key_from_bytes(b"  " + raw.hex().upper().encode() + b"  \r\n") == raw
    expected = hashlib.sha256(b"correct-horse").digest()
    assert signing_key_from_bytes(b"correct-horse\n") == expected == passphrase_to_key("correct-horse")
    assert signing_key_from_bytes(b"  correct-horse  \r\n") == expected
    with pytest.raises(ConfigError, match="empty"):
        signing_key_from_bytes(b"\n\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        signing_key_from_bytes(b"\xff\xfe" * 20)
    with pytest.raises(InputError):
        passphrase_to_key("")


# How each ground station derives a key from what the user types, read in its source (not from
# bridge/mavlink_link.py):
# - MAVProxy 1.8.75 (PyPI wheel mavproxy-1.8.75-py3-none-any.whl), MAVProxy/mavproxy.py: the
#   input loop cuts a line at ';' (``cmds = line.split(';')``), ``process_stdin`` splits each
#   with ``shlex_quotes`` (shlex, quotes='"', whitespace_split, no comments), strips quotes
#   around each word, and calls the command with ``args[1:]``; MAVProxy/modules/
#   mavproxy_signing.py ``cmd_signing_key``/``cmd_signing_setup`` hash ``args[0]`` after the
#   subcommand with ``passphrase_to_key``: SHA-256 of ``passphrase.encode('ascii')``.
# - QGroundControl 4.4/5.0: src/Comms/LinkInterface.cc ``initMavlinkSigning`` passes the
#   "MAVLink 2 signing key" setting's text as bytes (UTF-8) to src/MAVLink/MAVLinkSigning.cc
#   ``_setSigningKey``: QCryptographicHash::hash(key, Sha256).
# - QGroundControl's signing keystore (src/MAVLink/Signing/MAVLinkSigningKeys.cc): ``addRawKey``
#   QByteArray::fromHex of 64 hex digits (32 bytes); ``addKey`` PBKDF2-HMAC-SHA256 of the
#   passphrase, salt "QGroundControl-MAVLink-Signing-v1", 600 000 iterations.

def mavproxy_key_replica(command_line: str) -> bytes:
    """MAVProxy's key for ``command_line`` typed at its prompt (the replica of the source above).
    Raises ValueError (unbalanced quote), IndexError (no passphrase word) or UnicodeEncodeError
    (non-ASCII) where MAVProxy fails."""
    import shlex

    first = command_line.split(";")[0].strip()
    lex = shlex.shlex(first)
    lex.quotes = '"'
    lex.whitespace_split = True
    lex.commenters = ""
    args = []
    for arg in lex:
        for q in "'\"":
            if arg.startswith(q) and arg.endswith(q):
                arg = arg[1:-1]
                break
        args.append(arg)
    if args[:2] not in (["signing", "key"], ["signing", "setup"]):
        raise ValueError(f"not a signing command: {args}")
    return hashlib.sha256(args[2].encode("ascii")).digest()


def qgc_settings_key(text: str) -> bytes:
    return hashlib.sha256(text.encode("utf-8")).digest()


def qgc_keystore_raw_key(hex_key: str) -> bytes:
    key = bytes.fromhex(hex_key)
    assert len(key) == 32
    return key


def _mavproxy_master():
    """What MAVProxy's signing module drives: a pymavlink connection (``mavfile``) whose bytes
    are collected instead of sent; signing set up by pymavlink's own ``mavfile.setup_signing``."""
    from pymavlink import mavutil

    class Master(mavutil.mavfile):
        def __init__(self) -> None:      # no socket: the link's bytes are handed over by hand
            self.WIRE_PROTOCOL_VERSION = "2.0"
            self.mav = M.MAVLink(self, srcSystem=GCS_SYS, srcComponent=GCS_COMP)
            self.mav.robust_parsing = True
            self.written: list[bytes] = []

        def write(self, buf) -> None:
            self.written.append(bytes(buf))

    return Master()


def mavproxy_connection(command_line: str):
    """A ground station whose signing MAVProxy itself set up from ``command_line`` typed at its
    prompt: MAVProxy's input handling (``;`` cut, ``process_stdin``) and its signing module, on
    a pymavlink connection. Needs MAVProxy (``pip install MAVProxy``)."""
    import types

    mavproxy = pytest.importorskip("MAVProxy.mavproxy", reason="MAVProxy not installed (pip install MAVProxy)")
    signing = pytest.importorskip("MAVProxy.modules.mavproxy_signing")
    master = _mavproxy_master()
    state = types.SimpleNamespace(
        master=lambda: master, mav_master=[master], functions=types.SimpleNamespace(input_handler=None),
        status=types.SimpleNamespace(setup_mode=False), aliases={}, modules=[],
        settings=types.SimpleNamespace(target_system=1, target_component=1, allow_unsigned=False, requireexit=False,
                                   moddebug=0))
    module = object.__new__(signing.SigningModule)   # its __init__ wants a whole running MAVProxy
    module.mpstate, module.allow, module.saved_key = state, None, None
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mavproxy, "mpstate", state)
        mp.setattr(mavproxy, "command_map", {"signing": (module.cmd_signing, "signing control")})
        for cmd in command_line.split(";"):          # MAVProxy's input loop
            mavproxy.process_stdin(cmd)
    return master


_PASSPHRASES = st.one_of(
    st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=1, max_size=40),   # one ASCII word
    st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), min_size=1, max_size=40),   # with spaces
    st.text(min_size=1, max_size=20),                                                           # anything
)


@settings(max_examples=300)
@given(phrase=_PASSPHRASES)
def test_a_key_file_passphrase_is_accepted_only_if_every_ground_station_derives_its_key(phrase):
    """Accepted -> MAVProxy (``signing key`` / ``signing setup`` as typed) and QGC 4.4/5.0 (the
    settings field) derive the robot's key. Refused -> one ConfigError naming the character;
    and where the refusal is for a space, tab or line break or for non-ASCII, MAVProxy's key
    would indeed not be QGC's (quotes, ';' and control characters are refused as a simpler
    rule: MAVProxy's prompt treats the first apart, and none can be typed reliably)."""
    data = phrase.encode("utf-8") + b"\n"
    text = data.decode("utf-8").strip()
    if len(data) == 32 or not text or (len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text)):
        return                                    # the raw-key forms, tested above
    try:
        robot = signing_key_from_bytes(data, source="robot.key")
    except ConfigError as exc:
        assert exc.field == "signing_key" and "robot.key" in str(exc) and "character" in str(exc)
        if not any(c in " \t\r\n" or not c.isascii() for c in text):
            assert any(c in "\"';" or not c.isprintable() for c in text)   # the simpler rule
            return
        try:
            mav = mavproxy_key_replica(f"signing key {text}")
        except (UnicodeEncodeError, ValueError, IndexError):
            return                                # MAVProxy cannot even take it
        assert mav != qgc_settings_key(text)      # they disagree: refusing was right
        return
    for sub in ("key", "setup"):
        assert mavproxy_key_replica(f"signing {sub} {text}") == robot
    assert qgc_settings_key(text) == robot
    assert qgc_keystore_raw_key(robot.hex()) == robot


@settings(max_examples=60)
@given(phrase=_PASSPHRASES)
def test_the_replica_is_mavproxys_own_derivation(phrase):
    """The replica against MAVProxy itself (its prompt handling and its signing module): the
    same key, or MAVProxy sets none where the replica raises."""
    pytest.importorskip("MAVProxy.mavproxy", reason="MAVProxy not installed (pip install MAVProxy)")
    line = f"signing key {phrase}"
    try:
        want = mavproxy_key_replica(line)
    except (ValueError, IndexError, UnicodeEncodeError):
        want = None
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):   # MAVProxy prints its errors
        got = mavproxy_connection(line).mav.signing.secret_key
    assert (bytes(got) if got is not None else None) == want


def _documented_signing_setup():
    """The procedure as docs/ground_station.md gives it: the key file line and the MAVProxy
    and pymavlink lines of its Signing section."""
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "ground_station.md").read_text(encoding="utf-8")
    section = doc[doc.index("## Signing"):]
    key_file = re.search(r"echo '([^']*)' > robot\.key", section).group(1) + "\n"
    mavproxy_line = re.search(r"MAVProxy:?\s+`(signing (?:key|setup) [^`]+)`", section).group(1)
    pymavlink_phrase = re.search(r'hashlib\.sha256\(b"([^"]*)"\)', section).group(1)
    return key_file.encode("utf-8"), mavproxy_line, pymavlink_phrase


def test_the_documented_signing_setup_works_with_mavproxy(spec):
    """docs/ground_station.md's key file on the robot, its MAVProxy command in MAVProxy's own
    signing module: MAVProxy's signed heartbeat and arm command are accepted, and MAVProxy
    verifies what the robot sends (before: the docs' passphrase had spaces, MAVProxy hashed
    its first word, and every packet was refused)."""
    import time

    key_file, line, phrase = _documented_signing_setup()
    robot_key = signing_key_from_bytes(key_file, source="docs key file")
    assert hashlib.sha256(phrase.encode()).digest() == robot_key          # the docs' pymavlink line
    assert qgc_settings_key(key_file.decode().strip()) == robot_key      # the QGC 4.4/5.0 field
    assert mavproxy_key_replica(line) == robot_key
    gcs = mavproxy_connection(line)
    now = time.time()
    r = Robot(spec, plant=False, signing_key=robot_key, unix_time_s=now)
    r.at(0.5)
    hb = gcs.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE).pack(gcs.mav)
    arm = gcs.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs.mav)
    got = r.at(0.6, hb) + r.at(0.7, arm)
    c = r.link.counters()
    assert c.bad_signature == 0 and c.unsigned_rejected == 0 and r.link.gcs_seen and r.core.enabled
    msgs = [m for p in got for m in (gcs.mav.parse_buffer(p) or [])]
    assert msgs and not of_type(msgs, "BAD_DATA") and all(m._signed for m in msgs)
    assert acks(msgs, M.MAV_CMD_COMPONENT_ARM_DISARM)[0].result == M.MAV_RESULT_ACCEPTED
    assert gcs.mav.signing.goodsig_count == len(msgs) and gcs.mav.signing.badsig_count == 0


def test_the_documented_passphrase_with_the_replica_when_mavproxy_is_absent():
    """The same check on the key alone, against the replica (runs without MAVProxy installed)."""
    key_file, line, _ = _documented_signing_setup()
    assert mavproxy_key_replica(line) == signing_key_from_bytes(key_file)


def test_qgc_keystore_passphrases_give_another_key_so_the_docs_say_raw_key():
    """Why the docs send keystore QGC users to the raw-key field: its passphrase derivation
    (PBKDF2-HMAC-SHA256, fixed salt, 600 000 iterations) is not the SHA-256 the others use."""
    key_file, _, _ = _documented_signing_setup()
    phrase = key_file.decode().strip()
    pbkdf2 = hashlib.pbkdf2_hmac("sha256", phrase.encode("utf-8"), b"QGroundControl-MAVLink-Signing-v1", 600_000, 32)
    robot_key = signing_key_from_bytes(key_file)
    assert pbkdf2 != robot_key and qgc_keystore_raw_key(robot_key.hex()) == robot_key


# =============================================================================================
# Bad bytes


def test_garbage_split_and_unknown_packets_never_raise(spec):
    r = Robot(spec, plant=False)
    gcs = Gcs()
    hb = gcs.heartbeat()
    r.link.receive(0.1, b"\x00\x13garbage" + hb + b"\xfd\x05")      # junk, a heartbeat, half a header
    assert r.link.gcs_seen and r.link.counters().parse_errors >= 1
    arm = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.link.receive(0.2, b"\x00" * 15)                               # the bogus packet's remaining 15 bytes
    for i, b in enumerate(arm):                                     # then a command byte by byte
        r.link.receive(0.2, bytes([b]))
    assert r.core.enabled
    corrupt = bytearray(gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    corrupt[-1] ^= 0xFF                                             # bad CRC
    r.link.receive(0.3, bytes(corrupt))
    assert r.core.enabled
    unknown = bytearray(gcs.heartbeat())
    unknown[7:10] = (60000).to_bytes(3, "little")                  # a message ID no dialect has
    r.link.receive(0.35, bytes(unknown))
    c = r.link.counters()
    assert c.unknown_messages == 1 and c.parse_errors >= 2
    rnd = random.Random(5)
    for k in range(300):                                            # random bytes, some with a valid start
        blob = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 300)))
        if k % 3 == 0:
            blob = b"\xfd" + blob
        r.link.receive(0.4 + k * 1e-4, blob)
        r.link.poll(0.4 + k * 1e-4)
    r.link.receive(0.5, b"\x00" * 400 + gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    assert not r.core.enabled        # still parsing after all that


def test_a_datagram_is_parsed_on_its_own(spec):
    """A UDP datagram holds whole packets: one that claims 255 payload bytes and ends early is
    dropped at its end instead of swallowing the next datagram."""
    r = Robot(spec, plant=False)
    gcs = Gcs()
    r.link.receive(0.1, gcs.heartbeat(), datagram=True)
    before = r.link.counters().parse_errors
    r.link.receive(0.2, b"\xfd\xff\x00\x00\x00" + bytes(30), datagram=True)
    r.link.receive(0.2, gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), datagram=True)
    assert r.core.enabled and r.link.counters().parse_errors == before + 1
