"""BridgeCore alone, fed frames by hand: whatever the boards send, ``on_frame`` and ``poll`` never
raise, and what the core sends stays within the contract.

The boards are emulated here by a sender :class:`~ammr.protocol.codec.Codec` (valid frames, E2E
counters and CRCs filled in as a board would) plus raw bytes (anything on the wire). Expected
values come from the spec, not from bridge/core.py.
"""

from __future__ import annotations

import enum
import math
import typing

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.bridge.core import BridgeCore
from ammr.bridge.state import SafetyFlag
from ammr.errors import AmmrError
from ammr.firmware_spec import default_spec
from ammr.protocol import messages as msgs
from ammr.protocol.codec import Codec
from ammr.protocol.crc import e2e_crc
from ammr.protocol.frame import Frame
from ammr.protocol.messages import Heartbeat, JointState, NodeState

SPEC = default_spec()
CH = SPEC.nodes["host"].buses[0]
N_JOINTS = SPEC.robot.arm.n_joints
JL = SPEC.joint_limits
ARM_PERIOD = SPEC.frame("ArmSync").period_s
HB_PERIOD = SPEC.frame("Heartbeat_Arm").period_s
BOARDS = {n.name: n.node_id for n in SPEC.nodes.values() if n.name != "host"}
FEEDBACK = [f for f in SPEC.frames.values() if "host" in f.receivers]          # what the boards send the host
JOINT_CMD_IDS = {SPEC.frame(f"JointCommand_{j + 1}").frame_id for j in range(N_JOINTS)}
ARM_CMD_IDS = JOINT_CMD_IDS | {SPEC.frame("ArmSync").frame_id}
WHEEL_ID = SPEC.frame("WheelCommand").frame_id
HOST_HB_ID = SPEC.frame(SPEC.nodes["host"].heartbeat).frame_id
# The angles a JointCommand can carry, from the spec: the joint limits within the signal's range.
CMD_LO = [max(JL.position_min_rad[j], SPEC.frame(f"JointCommand_{j + 1}").signal("position_rad").minimum)
          for j in range(N_JOINTS)]
CMD_HI = [min(JL.position_max_rad[j], SPEC.frame(f"JointCommand_{j + 1}").signal("position_rad").maximum)
          for j in range(N_JOINTS)]
STATE_POS = SPEC.frame("JointState_1").signal("position_rad")   # what the arm may report (+-2147 rad)


class Boards:
    """The three boards' transmit side: one sender codec (own alive counters), frames on ``CH``."""

    def __init__(self) -> None:
        self.codec = Codec(SPEC)

    def frame(self, msg, t: float) -> Frame:
        arb, data = self.codec.encode(msg)
        return Frame(arb, data, t, CH)

    def heartbeats(self, t: float, state: NodeState = NodeState.OPERATIONAL) -> list[Frame]:
        return [self.frame(Heartbeat(node_id, state, round(t, 3), 0, 0), t) for node_id in BOARDS.values()]

    def joints(self, q, t: float) -> list[Frame]:
        return [self.frame(JointState(j + 1, x, 0.0, 0.0, 0), t) for j, x in enumerate(q)]


def running_core(q0=(0.1, -1.0, 1.2, -0.3, 1.5, 0.0)):
    """A core with every board alive and operational, enabled, and the arm reporting ``q0``."""
    core, boards = BridgeCore(SPEC), Boards()
    t = 0.0
    for f in boards.heartbeats(t, NodeState.PRE_OPERATIONAL):
        core.on_frame(f)
    core.enable(t_s=t)
    core.poll(t)
    t = 0.01
    for f in boards.heartbeats(t) + boards.joints(q0, t):
        core.on_frame(f)
    return core, boards, t


def arm_frames(frames):
    return [f for f in frames if f.arbitration_id in ARM_CMD_IDS]


# =============================================================================================
# One valid feedback frame must not stop the arm loop


def _out_of_range_angles():
    """Angles valid on the wire (JointState's range) that no JointCommand can hold: just beyond
    the joint limits, the command signal's own bound, 7.0 rad, a few turns, the wire's extremes."""
    out = []
    for j in range(N_JOINTS):
        for x in (CMD_HI[j] + 1e-6, CMD_HI[j] + 0.017, 6.3 + 1e-6, 7.0, 2 * math.pi * 3 + 0.5, STATE_POS.maximum):
            out.append((j, x))
        for x in (CMD_LO[j] - 1e-6, -7.0, STATE_POS.minimum):
            out.append((j, x))
    return out


@pytest.mark.parametrize("joint, angle", _out_of_range_angles(),
                         ids=lambda v: f"q{v + 1}" if isinstance(v, int) else f"{v:+.6f}")
def test_a_measured_joint_outside_the_command_range_holds_the_arm_and_the_loop_goes_on(joint, angle):
    q = [0.1, -1.0, 1.2, -0.3, 1.5, 0.0]
    q[joint] = angle
    core, boards, t = running_core(q)            # the arm starts from the measured joints: these
    core.set_twist(0.2, 0.0, 0.0, t_s=t)
    sent = []
    for k in range(1, 40):                       # 40 arm periods, feedback repeated every period
        t = 0.01 + k * ARM_PERIOD
        for f in boards.joints(q, t) + (boards.heartbeats(t) if k % 10 == 0 else []):
            core.on_frame(f)
        sent.extend(core.poll(t))                # must not raise (it raised EncodeError every tick)
    st = core.state()
    assert not arm_frames(sent), "the arm must not be commanded from an angle no command can hold"
    assert st.flags & SafetyFlag(1 << 11)
    held = [e for e in core.events if e.kind == "arm_held"]
    assert len(held) == 1 and f"q{joint + 1} = {angle:.6f} rad" in held[0].detail
    assert f"q{joint + 1}" in st.arm.reason and st.arm.q_commanded_rad is None
    # The rest of the loop went on: wheel commands every period, the host heartbeat.
    assert sum(f.arbitration_id == WHEEL_ID for f in sent) >= 0.9 * (t - 0.01) / SPEC.frame("WheelCommand").period_s
    assert any(f.arbitration_id == HOST_HB_ID for f in sent)
    # Back in range (the arm was moved, or re-homed): the stream starts from the measured joints.
    q[joint] = 0.5
    sent = []
    for k in range(40, 45):
        t = 0.01 + k * ARM_PERIOD
        for f in boards.joints(q, t):
            core.on_frame(f)
        sent.extend(core.poll(t))
    st = core.state()
    assert not st.flags & SafetyFlag(1 << 11) and st.arm.reason == ""
    assert [e.kind for e in core.events].count("arm_hold_released") == 1
    dec = Codec(SPEC)
    cmds = [dec.decode(f.arbitration_id, f.data) for f in sent if f.arbitration_id in JOINT_CMD_IDS]
    assert cmds and all(abs(c.position_rad - q[c.joint - 1]) < 1e-5 for c in cmds)


def test_a_pose_stream_cannot_start_from_an_uncommandable_measurement():
    q = [0.1, -1.0, 1.2, -0.3, 1.5, 7.0]
    core, _, t = running_core(q)
    T = core.arm_kin.fk([0.1, -1.0, 1.2, -0.3, 1.5, 7.0 - 2 * math.pi])
    with pytest.raises(AmmrError, match=r"q6 = 7\.000000 rad is outside the command range"):
        core.stream_pose(T, t_s=t)
    core.poll(t + ARM_PERIOD)                    # and the loop still runs


# =============================================================================================
# Property: random feedback into a running core never raises from on_frame or poll


def _message_strategy(frame) -> st.SearchStrategy:
    """Any message of ``frame`` the DBC allows, on the signal's grid (encoded by a board codec)."""
    cls = getattr(msgs, frame.family)
    hints = typing.get_type_hints(cls)
    parts = []
    if frame.index_field:
        parts.append(st.just(frame.index))
    for s in frame.payload_signals:
        kind = hints[s.name]
        if isinstance(kind, type) and issubclass(kind, enum.Enum):
            parts.append(st.sampled_from(list(kind)))
            continue
        lo = math.ceil((s.minimum - s.offset) / s.scale - 1e-9)
        hi = math.floor((s.maximum - s.offset) / s.scale + 1e-9)
        raw = st.integers(lo, hi)
        if s.name == "position_rad":             # the interesting part: around and beyond the limits
            near = st.floats(-8.0, 8.0).map(lambda x, s=s: round(x / s.scale))
            raw = st.one_of(near, st.sampled_from([lo, hi, round(7.0 / s.scale), round(-6.3 / s.scale) - 1]), raw)
        digits = max(0, -math.floor(math.log10(s.scale)))      # the value on the grid, without float noise
        if kind is int:
            parts.append(raw.map(lambda r, s=s: int(round(r * s.scale + s.offset))))
        else:
            parts.append(raw.map(lambda r, s=s, d=digits: min(max(round(r * s.scale + s.offset, d), s.minimum),
                                                              s.maximum)))
    return st.tuples(*parts).map(lambda args, cls=cls: cls(*args))


_ALL_IDS = sorted(SPEC.by_id)
_messages = st.one_of(*[_message_strategy(f) for f in FEEDBACK])
_raw = st.tuples(st.one_of(st.sampled_from(_ALL_IDS), st.integers(0, 0x7FF)),
                 st.binary(min_size=0, max_size=8), st.booleans())
_joint_set = st.lists(st.one_of(st.floats(-2.0, 2.0), st.floats(-8.0, 8.0),
                                st.sampled_from([7.0, -7.0, 6.3, STATE_POS.maximum, STATE_POS.minimum])),
                      min_size=N_JOINTS, max_size=N_JOINTS)
_good_joint_set = st.lists(st.floats(-2.0, 2.0), min_size=N_JOINTS, max_size=N_JOINTS)
_any_joint_set = st.one_of(_good_joint_set, _good_joint_set, _joint_set)    # mostly commandable
_steps = st.lists(st.one_of(
    st.tuples(st.just("message"), _messages),
    st.tuples(st.just("raw"), _raw),
    st.tuples(st.just("joints"), _any_joint_set),
    st.tuples(st.just("tick"), st.sampled_from([0.0, 0.0005, 0.002, 0.004, 0.008, 0.01, 0.02, 0.05])),
    st.tuples(st.just("silence"), st.sampled_from([0.2, 0.4, 0.6])),     # boards quiet: nodes lost and back
    st.tuples(st.just("api"), st.sampled_from(["targets", "twist", "enable", "disable", "estop", "clear_estop",
                                               "restart", "pose"])),
), min_size=20, max_size=200)


@settings(max_examples=150)
@given(start=_any_joint_set, steps=_steps, q_target=_joint_set)
def test_random_feedback_never_raises_from_on_frame_or_poll(start, steps, q_target):
    core, boards, t = running_core(start)
    target = [min(max(x, CMD_LO[j]), CMD_HI[j]) for j, x in enumerate(q_target)]
    last_hb = t
    sent: list[Frame] = []
    for kind, arg in steps:
        if kind == "message":
            core.on_frame(boards.frame(arg, t))
        elif kind == "raw":
            fid, data, fix_crc = arg
            frame = SPEC.by_id.get(fid)
            if fix_crc and frame is not None and frame.has_e2e and len(data) == 8:
                data = bytearray(data)
                data[0] = e2e_crc(frame.e2e_data_id, data)   # a valid CRC: the counter decides
                data = bytes(data)
            core.on_frame(Frame(fid, data, t, CH))
        elif kind == "joints":
            for f in boards.joints(arg, t):
                core.on_frame(f)
        elif kind in ("tick", "silence"):
            t += arg
            if kind == "tick" and t - last_hb >= HB_PERIOD:          # the boards keep their heartbeats
                last_hb = t
                for f in boards.heartbeats(t):
                    core.on_frame(f)
            sent.extend(core.poll(t))
        else:                                                        # the API may refuse, never break
            try:
                if arg == "targets":
                    core.set_joint_targets(target, t_s=t)
                elif arg == "twist":
                    core.set_twist(0.3, -0.2, 0.4, t_s=t)
                elif arg == "pose":
                    core.stream_pose(core.arm_kin.fk(target), t_s=t)
                elif arg == "restart":
                    core.restart_pose_stream(t_s=t)
                else:
                    getattr(core, arg)(t_s=t)
            except AmmrError:
                pass
    # What was sent is within the contract: every joint command decodes and is in the joint's range.
    dec = Codec(SPEC)
    for f in sent:
        if f.arbitration_id in JOINT_CMD_IDS:
            dec.reset_e2e()
            c = dec.decode(f.arbitration_id, f.data)
            assert CMD_LO[c.joint - 1] <= c.position_rad <= CMD_HI[c.joint - 1]
    q = core.state().arm.q_commanded_rad
    assert q is None or all(CMD_LO[j] <= x <= CMD_HI[j] for j, x in enumerate(q))


# =============================================================================================
# Odometry velocity: the boards' sample period, not the receive-time differences

ENC = SPEC.frame("WheelEncoders")
ENC_P = ENC.period_s
MOD = 1 << ENC.payload_signals[0].length
RPC = 2 * math.pi / SPEC.robot.encoder.counts_per_wheel_rev            # rad per count
R_WHEEL = SPEC.robot.base.wheel_radius_m


def _latencies(pattern: str, n: int, seed: int) -> list[float]:
    """Receive latency of each encoder frame (s): the arrival patterns of a real-time receiver."""
    import random

    rng = random.Random(seed)
    if pattern == "alternating":            # the ripple seen on /odom: arrivals 10.5 / 9.5 ms apart
        return [0.0002 + (0.0005 if k % 2 else 0.0) for k in range(n)]
    if pattern == "uniform":                # any latency in [0, 3 ms]
        return [rng.uniform(0.0, 0.003) for _ in range(n)]
    if pattern == "bursty":                 # mostly on time, now and then a loop that woke 4 ms late
        return [0.004 if rng.random() < 0.1 else rng.uniform(0.0, 0.0005) for _ in range(n)]
    if pattern == "bunched":                # two frames seen together: one stamp for both
        out = [rng.uniform(0.0, 0.0005) for _ in range(n)]
        for k in range(1, n, 7):
            out[k - 1] = ENC_P + out[k]     # frame k-1 is handed over with frame k
        return out
    raise ValueError(pattern)


def _encoder_stream(core, twist, n: int, latencies, *, phase_s: float = 0.0043, drop=()):
    """The wheel board's encoder frames for a constant ``twist``: sampled every period on the
    board's timer (counts = floor(angle / rad per count)), received ``latencies`` late."""
    w = core.mecanum.wheel_matrix @ list(twist)          # rad/s per wheel
    dec = []
    boards = Boards()
    offset = [1000, 20000, 40000, 60000]
    for k in range(n):
        if k in drop:
            continue
        ts = phase_s + k * ENC_P
        counts = [(offset[i] + math.floor(w[i] * ts / RPC)) % MOD for i in range(4)]
        dec.append(boards.frame(msgs.WheelEncoders(*counts), max(ts + latencies[k], dec[-1].timestamp_s if dec
                                                                 else 0.0)))
    return dec


@pytest.mark.parametrize("pattern", ["alternating", "uniform", "bursty", "bunched"])
@pytest.mark.parametrize("twist", [(0.3, 0.0, 0.0), (0.3, 0.0, 0.4), (0.0, -0.5, 0.0), (1.2, 0.6, -1.5)],
                         ids=["vx", "vx+wz", "vy", "all"])
def test_odometry_velocity_does_not_ripple_with_arrival_jitter(pattern, twist):
    core = BridgeCore(SPEC)
    got = []
    core.subscribe("odometry", got.append)
    frames = _encoder_stream(core, twist, 300, _latencies(pattern, 300, seed=len(pattern)))
    for f in frames:
        core.on_frame(f)
    states = [s for s in got if s.dt_s > 0]
    assert len(states) == len(frames) - 1              # every sample used, none skipped
    # One count per wheel over one period is the resolution: the velocity may be off by that,
    # never by the arrival jitter (before: 5 % at 0.5 ms, 30 % at 3 ms).
    tol_v = R_WHEEL * RPC / ENC_P * 1.0001
    tol_w = tol_v / (SPEC.robot.base.l1_m + SPEC.robot.base.l2_m)
    for s in states:
        assert s.dt_s == pytest.approx(ENC_P, rel=1e-9)
        assert abs(s.twist.vx_m_s - twist[0]) <= tol_v, (s.time_s, s.twist)
        assert abs(s.twist.vy_m_s - twist[1]) <= tol_v, (s.time_s, s.twist)
        assert abs(s.twist.wz_rad_s - twist[2]) <= tol_w, (s.time_s, s.twist)
    # The stamps are the board's sample times: one per sample, in order (two frames handed over
    # with one stamp still get two: /odom and /tf must not repeat a stamp), never (but for a
    # nanosecond per such frame) after the arrival.
    assert all(b.time_s > a.time_s for a, b in zip(states, states[1:]))
    assert core.state().odometry.time_s <= frames[-1].timestamp_s + 1e-9     # (to the ns)


def test_a_missed_encoder_sample_is_one_step_over_two_periods():
    core = BridgeCore(SPEC)
    got = []
    core.subscribe("odometry", got.append)
    twist = (0.3, 0.0, 0.4)
    for f in _encoder_stream(core, twist, 60, _latencies("uniform", 60, seed=1), drop={20, 40, 41}):
        core.on_frame(f)
    steps = [s for s in got if s.dt_s > 0]
    assert sorted({round(s.dt_s / ENC_P) for s in steps}) == [1, 2, 3]
    from ammr.kinematics.odometry import OdometryFlag

    assert all(bool(s.flags & OdometryFlag.GAP) == (s.dt_s > 1.5 * ENC_P) for s in steps)
    assert all(abs(s.twist.vx_m_s - twist[0]) <= R_WHEEL * RPC / ENC_P for s in steps)


@pytest.mark.parametrize("twist", [(0.3, 0.0, 0.0), (0.3, 0.0, 0.4), (0.0, 0.4, 0.0), (0.6, -0.3, 0.8)],
                         ids=["vx", "vx+wz", "vy", "all"])
def test_odom_velocity_is_steady_sample_to_sample_in_lockstep(twist):
    """The plant's wheel board against the core on the simulated bus (CAN timing: the encoder
    frames arrive when arbitration lets them): at a steady twist each odometry sample reads it
    within one count per wheel per period (before: a +-1 % ripple from the arrival times)."""
    from ammr.hil_tests.rig import LockstepRig

    rig = LockstepRig(SPEC, seed=2)
    rig.start()
    got = []
    rig.bridge.subscribe("odometry", got.append)
    end = rig.t_s + 2.5
    while rig.t_s < end:
        rig.command(rig.bridge.set_twist, *twist)
        rig.run_for(0.05)
    steady = [s for s in got if s.time_s > end - 1.0]
    assert len(steady) >= 95
    tol_v = R_WHEEL * RPC / ENC_P * 1.0001
    tol_w = tol_v / (SPEC.robot.base.l1_m + SPEC.robot.base.l2_m)
    for s in steady:
        assert abs(s.twist.vx_m_s - twist[0]) <= tol_v, (s.time_s, s.twist)
        assert abs(s.twist.vy_m_s - twist[1]) <= tol_v, (s.time_s, s.twist)
        assert abs(s.twist.wz_rad_s - twist[2]) <= tol_w, (s.time_s, s.twist)
