"""The arm board and the joint servos: sync/latch, limits, watchdog, e-stop, stall, feedback and
its timing, driven with frames through the lockstep runner (plus unit tests of the interpolator
and the servo physics). Every number comes from the spec.
"""

from __future__ import annotations

import math
import random

import pytest

from ammr.firmware_spec import default_spec
from ammr.plant_models.firmware.arm import JointInterpolator
from ammr.plant_models.physics.joints import ArmJoints
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.lockstep import LockstepRunner
from ammr.plant_models.scripted_host import ScriptedHost
from ammr.protocol.codec import Codec
from ammr.protocol.messages import (
    ArmFault,
    ArmMode,
    ArmStatus,
    ArmSync,
    Heartbeat,
    JointCommand,
    JointState,
    NodeState,
    TargetNode,
)

SPEC = default_spec()
N = SPEC.robot.arm.n_joints
LIM = SPEC.joint_limits
VMAX, AMAX = LIM.velocity_max_rad_s, LIM.acceleration_max_rad_s2
QMIN, QMAX = LIM.position_min_rad, LIM.position_max_rad
SERVO = SPEC.robot.arm.servo
K = SERVO.bandwidth_rad_s
FE_MAX = SERVO.following_error_max_rad
SYNC = SPEC.frame("ArmSync")
SYNC_ID = SYNC.frame_id
PERIOD, WATCHDOG_S = SYNC.period_s, SYNC.timeout_s
JS_PERIOD = SPEC.frame("JointState_1").period_s
STATUS_PERIOD = SPEC.frame("ArmStatus").period_s
Q_RES = SPEC.frame("JointState_1").signal("position_rad").scale
V_RES = SPEC.frame("JointState_1").signal("velocity_rad_s").scale
I_RES = SPEC.frame("JointState_1").signal("current_a").scale
DT = 0.001                      # the world's physics grid (RobotPlant's default dt_max_s)
ENABLE_AT = 0.5                 # after every node's boot_time_s
ARM_ID = SPEC.nodes["arm"].node_id
# Peak following error of the servo for a reference whose acceleration steps by +-a (and by 2a
# at a triangular profile's peak): e -> a/K^2 with the damping-1/2 overshoot exp(-pi/sqrt(3)).
OVERSHOOT = math.exp(-math.pi / math.sqrt(3.0))


def fault(name: str) -> int:
    return SPEC.fault_bit("arm", name)


def jbit(name: str) -> int:
    return SPEC.fault_bit("joint", name)


class Probe:
    """A World component after the arm's: records the ground truth on every physics tick."""

    def __init__(self, joints: ArmJoints) -> None:
        self.joints = joints
        self.rows: list[tuple[float, tuple[float, ...], tuple[float, ...], tuple[float, ...]]] = []

    def step(self, t_s: float, dt_s: float) -> None:
        j = self.joints
        self.rows.append((t_s, tuple(j.q_ref), tuple(j.v_ref), tuple(j.q)))

    def between(self, t0: float, t1: float = math.inf):
        return [row for row in self.rows if t0 <= row[0] <= t1]


class Rig:
    """The whole plant and a scripted host in lockstep. ``target`` is the host's joint stream
    (None: no stream); ``taps`` holds every delivered frame as (sender, frame)."""

    def __init__(self, target=None, *, seed: int = 0, probe: bool = True) -> None:
        self.plant = RobotPlant(SPEC, seed=seed)
        self.arm = self.plant.arm
        self.target = target
        self.host = ScriptedHost(SPEC, joints=self._joints if target is not None else None, keep_log=True)
        self.runner = LockstepRunner(SPEC, [self.host, *self.plant.nodes], advance=self.plant.advance)
        self.taps: list = []
        self.runner.taps.append(lambda s, fr: self.taps.append((s, fr)))
        self.probe = Probe(self.arm.joints) if probe else None
        if probe:
            self.plant.world.add(self.probe)

    def _joints(self, t):
        tgt = self.target
        return tgt(t) if callable(tgt) else tuple(tgt)

    def stream(self, target) -> None:
        self.target = target
        self.host.joints = None if target is None else self._joints

    def run(self, t: float) -> None:
        self.runner.run_until(t)

    def enable(self, at: float = ENABLE_AT) -> None:
        self.run(at)
        self.host.enable(TargetNode.ARM)

    def msgs(self, cls, t0: float = 0.0, t1: float = math.inf, joint: int | None = None):
        return [(t, m) for t, m in self.host.rx_log
                if m.__class__ is cls and t0 <= t <= t1 and (joint is None or m.joint == joint)]

    def status(self, t0: float = 0.0, t1: float = math.inf) -> list[tuple[float, ArmStatus]]:
        return self.msgs(ArmStatus, t0, t1)

    def syncs(self, t0: float = 0.0, t1: float = math.inf) -> list[float]:
        return [fr.timestamp_s for s, fr in self.taps if fr.arbitration_id == SYNC_ID and t0 <= fr.timestamp_s <= t1]

    def events(self, kind: str, detail: str | None = None):
        return [e for e in self.arm.events if e.kind == kind and (detail is None or e.detail == detail)]


def far(sign: float = 1.0) -> tuple[float, ...]:
    """A target that needs a long move at full speed on every joint (well inside the limits)."""
    return tuple(sign * 0.5 * min(QMAX[j], -QMIN[j]) for j in range(N))


# -- sync, latch, applied targets --------------------------------------------------------------------

def test_enable_then_targets_applied_on_sync_and_joint_state_converges_with_the_servo_error():
    target = (1.0, -0.5, 0.2, 2.0, 0.0, -1.0)
    r = Rig((0.0,) * N)
    r.run(ENABLE_AT - 0.05)
    # Before the enable every command is refused and nothing is applied.
    assert r.arm.rx.ignored_requests > 0
    assert r.status()[-1][1].applied_set_id == 255 and r.status()[-1][1].arm_mode == ArmMode.DISABLED
    r.enable()
    r.run(0.7)
    st = r.status(0.6)[-1][1]
    assert st.arm_mode == ArmMode.POSITION and st.faults == 0
    assert 0 <= st.applied_set_id < 16 and r.arm.applied_set_id != 255
    r.stream(target)
    r.run(2.5)
    t_move = r.syncs(0.7)[0]
    rows = r.probe.between(t_move)
    # The interpolator: |v| <= v_max, |a| <= a_max, no overshoot, exact arrival.
    for j in range(N):
        v = [row[2][j] for row in rows]
        assert max(abs(x) for x in v) <= VMAX[j] * (1 + 1e-12)
        assert max(abs(b - a) for a, b in zip(v, v[1:])) <= AMAX[j] * DT * (1 + 1e-9)
        ref = [row[1][j] for row in rows]
        lo, hi = sorted((0.0, target[j]))
        assert all(lo - 1e-12 <= x <= hi + 1e-12 for x in ref)
        # Rest-to-rest time of the trapezoid (triangle when v_max is not reached), plus the grid.
        d = abs(target[j])
        t_min = d / VMAX[j] + VMAX[j] / AMAX[j] if d >= VMAX[j] ** 2 / AMAX[j] else 2 * math.sqrt(d / AMAX[j])
        goal = r.arm.interpolator.goal_q[j]            # the target as decoded (1e-6 rad steps)
        assert goal == pytest.approx(target[j], abs=Q_RES)
        arrive = next(row[0] for row in rows if row[1][j] == goal and row[2][j] == 0.0)
        assert t_min - 2 * DT <= arrive - t_move <= t_min + 0.015   # semi-implicit steps gain < dt
        # The servo's following error: about a/K^2, never above its damping-1/2 peak.
        err = max(abs(row[1][j] - row[3][j]) for row in rows)
        if d:
            assert AMAX[j] / K**2 < err <= (1 + 2 * OVERSHOOT) * AMAX[j] / K**2 * 1.001
    # The frames: JointState ends on the target, at rest, with no status bits; ArmStatus clean.
    last = {m.joint: m for _, m in r.msgs(JointState, 2.4)}
    for j in range(N):
        m = last[j + 1]
        assert m.position_rad == pytest.approx(target[j], abs=Q_RES)
        assert m.velocity_rad_s == 0.0 and m.current_a == 0.0 and m.joint_status == 0
    st = r.status(2.4)[-1][1]
    assert st.faults == 0 and st.arm_mode == ArmMode.POSITION and st.sync_rejects == 0
    # Measured velocity stays near the limit (the joint overshoots the reference speed by the
    # servo transient only) and in_motion is set while moving.
    moving = r.msgs(JointState, t_move + 0.1, t_move + 0.3, joint=4)
    assert all(m.joint_status & jbit("in_motion") for _, m in moving)
    assert max(abs(m.velocity_rad_s) for _, m in r.msgs(JointState, t_move, joint=4)) <= VMAX[3] + AMAX[3] / K


def test_current_follows_the_torque_model():
    r = Rig((0.0,) * N)
    r.enable()
    r.run(0.7)
    r.stream(far())
    r.run(1.9)
    t_move = r.syncs(0.7)[0]
    jt = r.arm.joints
    j = 3  # joint 4: reaches v_max after v_max / a_max
    accel = [m.current_a for t, m in r.msgs(JointState, t_move + 0.15, t_move + 0.25, joint=j + 1)]
    cruise = [m.current_a for t, m in r.msgs(JointState, t_move + VMAX[j] / AMAX[j] + 0.2,
                                               t_move + VMAX[j] / AMAX[j] + 0.4, joint=j + 1)]
    kt = SERVO.torque_per_current_nm_a[j]
    assert accel and cruise
    for c in accel:  # J a_max + friction, within the servo's transient and the signal resolution
        assert c == pytest.approx((jt.inertia_kg_m2[j] * AMAX[j] + jt.friction_nm[j]) / kt, abs=0.1 + I_RES)
    for c in cruise:  # friction only
        assert c == pytest.approx(jt.friction_nm[j] / kt, abs=I_RES)


def _send_set(r: Rig, set_id: int, q, *, skip=(), ids=None, mask=None) -> None:
    ids = ids or {}
    for j in range(N):
        if j + 1 not in skip:
            r.host.send(JointCommand(j + 1, ids.get(j + 1, set_id), q[j], 0.0))
    r.host.send(ArmSync(set_id, (1 << N) - 1 if mask is None else mask))


def test_torn_set_is_rejected_counted_and_previous_targets_stay():
    r = Rig()
    r.enable()
    a = (0.3,) * N
    b = (-0.3,) * N
    t = 0.6
    r.run(t)
    _send_set(r, 1, a)
    # Keep the watchdog fed with complete repeats of set "a", interleaved with torn "b" sets.
    torn = [dict(skip=(3,)), dict(ids={5: 7}), dict(mask=0)]
    expect_rejects = 0
    for k in range(40):
        t += PERIOD
        r.run(t)
        if k in (5, 15, 25):
            _send_set(r, 8 + k % 8, b, **torn[expect_rejects])
            expect_rejects += 1
        else:
            _send_set(r, 2 + k % 2, a)
    r.run(t + 0.5)
    rejects = r.events("sync_rejected")
    assert len(rejects) == 3 and r.arm.sync_rejects == 3
    assert "joints [3]" in rejects[0].detail and "joints [5]" in rejects[1].detail and "empty" in rejects[2].detail
    # No joint ever moved toward "b": the reference goes to "a" and stays.
    assert all(min(row[1]) >= 0.0 for row in r.probe.rows)
    assert r.arm.joints.q_ref == pytest.approx(a, abs=Q_RES)
    # sync_torn is set by a rejected sync and cleared by the next good one (8 ms later).
    set_t = [e.t_s for e in r.arm.events if e.kind == "fault" and e.detail == "sync_torn"]
    clr_t = [e.t_s for e in r.arm.events if e.kind == "fault_cleared" and e.detail == "sync_torn"]
    assert len(set_t) == len(clr_t) == 3
    assert all(0 < c - s < PERIOD + 0.002 for s, c in zip(set_t, clr_t))
    st = r.status()[-1][1]
    assert st.sync_rejects == 3 and not st.faults & fault("sync_torn") and st.applied_set_id in (2, 3)
    assert not [e for e in r.events("watchdog") if 0.6 <= e.t_s <= t]   # torn sets never starved it


def test_partial_mask_moves_only_its_joints():
    r = Rig()
    r.enable()
    r.run(0.6)
    _send_set(r, 4, (0.2,) * N)
    r.run(0.6 + PERIOD)
    q = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5)
    for j in (2, 5):
        r.host.send(JointCommand(j, 5, q[j - 1], 0.0))
    r.host.send(ArmSync(5, 0b010010))
    r.run(0.6 + 2 * PERIOD)
    ip = r.arm.interpolator
    assert [ip.goal_q[j] for j in range(N)] == pytest.approx([0.2, 0.5, 0.2, 0.2, 0.5, 0.2], abs=Q_RES)
    assert r.arm.applied_set_id == 5


# -- limits ---------------------------------------------------------------------------------------

def _feed(r: Rig, t0: float, t1: float, q, v=None, set_id: int = 0) -> int:
    """Send a complete set every command period from t0 to t1 (the watchdog stays fed)."""
    t = t0
    while t < t1 - 1e-9:
        r.run(t)
        set_id = (set_id + 1) % 16
        for j in range(N):
            r.host.send(JointCommand(j + 1, set_id, q[j], 0.0 if v is None else v[j]))
        r.host.send(ArmSync(set_id, (1 << N) - 1))
        t += PERIOD
    r.run(t1)
    return set_id


def test_position_and_velocity_limits_clamp_and_flag():
    r = Rig()
    r.enable()
    beyond = QMAX[0] + 0.5 * (SPEC.frame("JointCommand_1").signal("position_rad").maximum - QMAX[0])
    q1 = (beyond,) + (0.0,) * (N - 1)
    v1 = (0.0, 1.5 * VMAX[1]) + (0.0,) * (N - 2)
    sid = _feed(r, 0.6, 0.601, q1, v1)     # one set with a clamped position and feed-forward
    sid = _feed(r, 0.601 + PERIOD, 0.75, q1, None, sid)
    st = r.status(0.6)[-1][1]
    assert st.faults & fault("position_clamped") and st.faults & fault("velocity_clamped")
    assert st.faults & fault("acceleration_clamped")   # a step from rest to the limit in one period
    js = {m.joint: m for _, m in r.msgs(JointState, 0.7, 0.75)}
    assert js[1].joint_status & jbit("clamped") and not js[3].joint_status & jbit("clamped")
    ip = r.arm.interpolator
    assert ip.goal_q[0] == QMAX[0]
    v2 = [row[2][1] for row in r.probe.between(0.6, 0.62)]
    assert max(v2) <= VMAX[1] and max(v2) > 0.0      # the clamped feed-forward moved joint 2
    # A target inside the limits clears position_clamped at the very next sync; the velocity /
    # acceleration statuses clear once the reference has caught up (joint 1 still travels).
    target = (1.0,) * N
    sid = _feed(r, 0.75, 0.85, target, None, sid)
    cleared = [e for e in r.arm.events if e.kind == "fault_cleared" and "position_clamped" in e.detail]
    assert len(cleared) == 1 and 0.75 <= cleared[0].t_s <= 0.75 + 0.002
    assert r.arm.faults & fault("velocity_clamped") and not r.arm.faults & fault("position_clamped")
    sid = _feed(r, 0.85, 2.5, target, None, sid)
    assert not r.arm.faults
    # It cleared when the last joint's reference caught up with its target (within the last
    # command period of braking) -- not at the first sync that needed no clamping.
    arrive = max(next(row[0] for row in r.probe.between(0.75) if row[1][j] == ip.goal_q[j] and row[2][j] == 0.0)
                 for j in range(N))
    (vel_clear,) = [e.t_s for e in r.arm.events if e.kind == "fault_cleared" and "velocity_clamped" in e.detail]
    assert -PERIOD - 2 * DT <= vel_clear - arrive <= JS_PERIOD + DT
    # The reference never left the limits and never exceeded v_max / a_max.
    assert max(row[1][0] for row in r.probe.rows) <= QMAX[0]
    assert max(abs(row[2][1]) for row in r.probe.rows) <= VMAX[1]


def test_feasible_stream_raises_no_limit_flag_and_an_infeasible_one_does():
    # 1 - cos: starts at rest; peak speed and acceleration 90 % of the limits.
    w = 0.9 * min(AMAX) / (0.9 * min(VMAX))
    amp = 0.9 * min(VMAX) / w

    def smooth(t, t0=0.6):
        x = amp * (1 - math.cos(w * max(t - t0, 0.0)))
        return (x,) * N

    r = Rig(smooth)
    r.enable(0.55)
    r.run(3.0)
    assert r.arm.applied_set_id != 255
    assert not [e for e in r.arm.events if e.kind == "fault"]
    assert max(abs(row[2][0]) for row in r.probe.rows) > 0.8 * min(VMAX)
    # The same peak speed 30 % faster needs 1.17 x a_max of joints 1-3 (not 4-6): flagged.
    w2 = 1.3 * w
    amp2 = 0.9 * min(VMAX) / w2
    r2 = Rig(lambda t: ((amp2 * (1 - math.cos(w2 * max(t - 0.6, 0.0)))),) * N)
    r2.enable(0.55)
    r2.run(1.5)
    assert [e.detail for e in r2.arm.events if e.kind == "fault"] == ["acceleration_clamped"]


# -- watchdog, e-stop, host loss, disable ------------------------------------------------------------

def _held_still(r: Rig, t0: float) -> None:
    rows = r.probe.between(t0)
    assert rows and all(row[1] == rows[0][1] and row[2] == (0.0,) * N for row in rows)


def test_watchdog_trips_after_the_timeout_holds_and_resumes():
    r = Rig(far())
    r.enable()
    r.run(1.0)           # cruising at v_max
    r.stream(None)
    r.run(2.0)
    t_last = r.syncs(0.9)[-1]
    (trip,) = r.events("watchdog")
    # [frames.ArmSync] timeout_s: the reaction comes at the deadline, not one tick later.
    assert WATCHDOG_S < trip.t_s - t_last <= WATCHDOG_S + 1e-6
    assert [e.t_s for e in r.arm.events if e.kind == "fault" and e.detail == "command_timeout"] == [trip.t_s]
    st = [m for t, m in r.status(trip.t_s, trip.t_s + STATUS_PERIOD + 0.002)]
    assert st and st[0].arm_mode == ArmMode.HOLDING and st[0].faults & fault("command_timeout")
    # [reactions.arm_watchdog] hold_position: each joint brakes at its a_max and stays.
    rows = r.probe.between(trip.t_s)
    for j in range(N):
        v0 = [row[2][j] for row in r.probe.between(trip.t_s - DT, trip.t_s)][0]
        r0 = [row[1][j] for row in r.probe.between(trip.t_s - DT, trip.t_s)][0]
        stop = next(row for row in rows if row[2][j] == 0.0)
        assert stop[0] - trip.t_s == pytest.approx(abs(v0) / AMAX[j], abs=2 * DT)
        assert stop[1][j] - r0 == pytest.approx(math.copysign(v0 * v0 / (2 * AMAX[j]), v0), abs=abs(v0) * DT)
    _held_still(r, trip.t_s + max(VMAX[j] / AMAX[j] for j in range(N)) + 0.01)
    last = {m.joint: m for _, m in r.msgs(JointState, 1.9)}
    assert all(m.velocity_rad_s == 0.0 for m in last.values())
    # Resume on the next valid applied sync.
    r.stream(far(-1.0))
    r.run(2.3)
    first = r.syncs(2.0)[0]
    (resume,) = r.events("watchdog_resume")
    applied = [t for t in r.syncs(2.0) if not [e for e in r.events("sync_rejected") if e.t_s == t]]
    assert resume.t_s == applied[0] and applied[0] - first <= 2 * PERIOD
    assert r.status(2.2)[-1][1].arm_mode == ArmMode.POSITION and not r.arm.faults & fault("command_timeout")
    assert r.probe.rows[-1][2][0] < 0.0   # moving toward the new target


def test_estop_holds_refuses_commands_and_needs_disable_release_enable():
    r = Rig(far())
    r.enable()
    r.run(1.0)
    r.host.estop()
    r.run(2.0)
    (es,) = r.events("estop")
    st = r.status(es.t_s + 0.01)[0][1]
    assert st.arm_mode == ArmMode.ESTOP and st.faults & fault("estop")
    _held_still(r, es.t_s + max(VMAX[j] / AMAX[j] for j in range(N)) + 0.01)
    refused = r.arm.rx.ignored_requests
    r.run(2.1)
    assert r.arm.rx.ignored_requests > refused          # the stream is refused and counted
    assert not r.events("watchdog")                      # a latched e-stop is not a watchdog trip
    r.host.enable(TargetNode.ARM)                        # refused: still latched
    r.run(2.2)
    assert r.arm.estop_latched and r.status()[-1][1].arm_mode == ArmMode.ESTOP
    r.host.disable(TargetNode.ARM)
    r.run(2.25)
    r.host.release_estop(TargetNode.ARM)
    r.run(2.3)
    r.host.enable(TargetNode.ARM)
    r.run(2.6)
    assert not r.arm.estop_latched and r.arm.state == NodeState.OPERATIONAL
    st = r.status()[-1][1]
    assert st.arm_mode == ArmMode.POSITION and not st.faults & fault("estop")


@pytest.mark.parametrize("how", ["disable", "host_lost"])
def test_disable_and_host_loss_hold_the_arm(how):
    r = Rig(far())
    r.enable()
    r.run(1.0)
    if how == "disable":
        r.host.disable(TargetNode.ARM)
    else:
        r.host.heartbeat = False
    r.run(2.2)
    if how == "host_lost":
        (lost,) = r.events("host_lost")
        t_stop = lost.t_s
        assert r.arm.faults & fault("host_lost")
    else:
        t_stop = [e.t_s for e in r.events("state") if "(disable)" in e.detail][0]
    assert r.arm.state == NodeState.PRE_OPERATIONAL
    assert r.status()[-1][1].arm_mode == ArmMode.DISABLED
    _held_still(r, t_stop + max(VMAX[j] / AMAX[j] for j in range(N)) + 0.01)


# -- following error and stall ------------------------------------------------------------------------

def test_stalled_joint_trips_following_error_and_joint_stalled_node_faults_and_recovers():
    r = Rig(far())
    r.enable()
    r.run(1.0)
    t_stall = r.plant.world.t_s
    r.arm.joints.stalled[1] = True
    r.run(1.6)
    # The joint does not move; its error grows with the reference.
    js2 = r.msgs(JointState, t_stall + 0.01, joint=2)
    assert max(m.position_rad for _, m in js2) - min(m.position_rad for _, m in js2) <= Q_RES
    cross = next(row[0] for row in r.probe.between(t_stall) if abs(row[1][1] - row[3][1]) > FE_MAX)
    (fe,) = r.events("following_error")
    assert "joint 2" in fe.detail
    assert 0 <= fe.t_s - cross <= JS_PERIOD + 0.001    # checked at the JointState rate
    assert r.arm.state == NodeState.FAULT
    assert r.arm.faults & fault("following_error") and r.arm.faults & fault("joint_stalled")
    hb = [m for t, m in r.msgs(Heartbeat, fe.t_s + 0.11) if m.node == ARM_ID]
    assert hb and hb[0].node_state == NodeState.FAULT
    st = r.status(fe.t_s + 0.01)[0][1]
    assert st.arm_mode == ArmMode.DISABLED and st.faults & fault("following_error")
    bits = {m.joint: m.joint_status for _, m in r.msgs(JointState, fe.t_s + 0.01, fe.t_s + 0.02)}
    assert bits[2] & jbit("following_error") and bits[2] & jbit("stalled")
    assert all(not bits[j] & (jbit("following_error") | jbit("stalled")) for j in bits if j != 2)
    # Every joint holds; the stalled joint's reference is where the joint is.
    _held_still(r, fe.t_s + max(VMAX[j] / AMAX[j] for j in range(N)) + 0.01)
    assert r.arm.joints.q_ref[1] == r.arm.joints.q[1]
    # Freed, cleared, re-enabled: it moves again without a jump.
    r.arm.joints.stalled[1] = False
    r.host.clear_faults(target=TargetNode.ARM)
    r.run(1.65)
    assert r.arm.state == NodeState.PRE_OPERATIONAL and not r.arm.faults & ArmFault.FOLLOWING_ERROR
    r.host.enable(TargetNode.ARM)
    r.run(2.5)
    assert r.arm.state == NodeState.OPERATIONAL
    assert not r.arm.faults & (fault("following_error") | fault("joint_stalled"))
    q2 = [row[3][1] for row in r.probe.between(1.6)]
    assert q2[-1] > q2[0] + 0.1
    assert max(abs(b - a) for a, b in zip(q2, q2[1:])) <= VMAX[1] * DT * 1.2


def test_fault_clear_is_refused_while_the_error_persists():
    r = Rig(far())
    r.enable()
    r.run(1.0)
    r.arm.joints.stalled[0] = True
    r.run(1.5)
    assert r.arm.state == NodeState.FAULT
    # Force the cause to persist: the reference away from the stuck joint.
    r.arm.interpolator.reset_joint(0, r.arm.joints.q[0] + 2 * FE_MAX)
    r.host.clear_faults(target=TargetNode.ARM)
    r.run(1.6)
    assert r.arm.state == NodeState.FAULT and r.arm.faults & fault("following_error")


# -- feedback timing and counters ---------------------------------------------------------------------

def test_feedback_rates_and_counter_wrap():
    r = Rig((0.1,) * N, probe=False)
    r.enable()
    r.run(1.5)
    for j in range(1, N + 1):
        ts = [t for t, _ in r.msgs(JointState, 0.6, joint=j)]
        gaps = [b - a for a, b in zip(ts, ts[1:])]
        assert len(ts) == pytest.approx(0.9 / JS_PERIOD, abs=1)
        assert all(abs(g - JS_PERIOD) <= SPEC.frame("JointState_1").jitter_s for g in gaps)
    ts = [t for t, _ in r.status(0.6)]
    assert all(abs(b - a - STATUS_PERIOD) <= SPEC.frame("ArmStatus").jitter_s for a, b in zip(ts, ts[1:]))
    r.arm.sync_rejects = 256 + 3
    r.arm.rx.e2e_crc_errors = 512 + 7
    r.run(1.7)
    st = r.status(1.6)[-1][1]
    assert st.sync_rejects == 3 and st.e2e_crc_errors == 7


def test_corrupt_joint_command_is_counted_and_its_set_rejected():
    r = Rig()
    r.enable()
    r.run(0.6)
    codec = Codec(SPEC)
    arb, data = codec.encode(JointCommand(3, 1, 0.2, 0.0))
    _send_set(r, 1, (0.2,) * N, skip=(3,))
    r.host.send_raw(arb, bytes([data[0] ^ 0xFF]) + data[1:])   # CRC broken
    r.run(0.7)
    assert r.arm.rx.e2e_crc_errors == 1 and r.arm.sync_rejects == 1
    st = r.status(0.6)[-1][1]
    assert st.e2e_crc_errors == 1 and st.sync_rejects == 1 and st.applied_set_id == 255


# -- determinism ----------------------------------------------------------------------------------------

def test_two_runs_give_identical_frames():
    def run():
        r = Rig(lambda t: tuple(0.4 * math.sin(3 * t + j) for j in range(N)), seed=7, probe=False)
        r.enable()
        r.run(0.9)
        r.arm.joints.stalled[4] = True
        r.run(1.6)
        return [(s, fr.arbitration_id, fr.data, fr.timestamp_s) for s, fr in r.taps]

    a, b = run(), run()
    assert a == b and len(a) > 1000


# -- unit tests: interpolator and servo -----------------------------------------------------------------

def _interp():
    joints = ArmJoints(SPEC.robot.arm)
    return JointInterpolator(SPEC, joints), joints


def test_interpolator_respects_limits_and_lands_without_overshoot_from_random_states():
    rnd = random.Random(1)
    ip, joints = _interp()
    for _ in range(40):
        j = rnd.randrange(N)
        r0 = rnd.uniform(-2.0, 2.0)
        goal = rnd.uniform(-2.0, 2.0)
        v0 = rnd.uniform(-1.0, 1.0) * VMAX[j]
        ip.reset_joint(j, r0)
        ip.v[j] = v0
        ip.set_goal(j, goal, 0.0, 0.0)
        dt = rnd.choice((0.001, 0.0005))
        t, rs, vs = 0.0, [r0], [v0]
        while not ip.idle[j] and t < 5.0:
            t += dt
            ip.step(t, dt)
            rs.append(ip.r[j])
            vs.append(ip.v[j])
        assert ip.idle[j] and ip.r[j] == goal and ip.v[j] == 0.0
        assert max(abs(v) for v in vs) <= VMAX[j] * (1 + 1e-12)
        assert max(abs(b - a) for a, b in zip(vs, vs[1:])) <= AMAX[j] * dt * (1 + 1e-9)
        # From where braking at a_max still stops before the goal, the reference never passes it.
        stop = r0 + math.copysign(v0 * v0 / (2 * AMAX[j]), v0)
        if (goal - r0) * v0 >= 0 and abs(goal - r0) >= abs(stop - r0) + abs(v0) * dt:
            lo, hi = sorted((r0, goal))
            assert all(lo - 1e-12 <= x <= hi + 1e-12 for x in rs)


def test_interpolator_follows_a_moving_goal_and_stops_inside_the_position_limits():
    ip, joints = _interp()
    j = 0
    ip.reset_joint(j, QMAX[j] - 0.3)
    t = 0.0
    v = VMAX[j]
    for k in range(2000):   # a host streaming toward the limit at full speed with feed-forward
        if k % 8 == 0:
            ip.set_goal(j, min(QMAX[j], QMAX[j] - 0.3 + v * t), v, t)
        t += DT
        ip.step(t, DT)
        assert ip.r[j] <= QMAX[j]
    assert ip.r[j] == QMAX[j] and ip.v[j] == 0.0


def test_servo_error_dynamics_exact_for_any_step_size():
    def run(dt, t_end=0.6, a=6.0):
        jt = ArmJoints(SPEC.robot.arm)
        t, v = 0.0, 0.0
        errs = []
        while t < t_end - 1e-12:
            t += dt
            v += a * dt
            jt.q_ref[0] += v * dt
            jt.v_ref[0] = v
            jt.step(t, dt)
            errs.append(jt.following_error_rad(0))
        return jt, errs

    jt1, e1 = run(0.001)
    # Under constant reference acceleration a the error settles at a / K^2, peaks 16.3 % above.
    assert e1[-1] == pytest.approx(6.0 / K**2, rel=0.01)
    assert max(e1) == pytest.approx((1 + OVERSHOOT) * 6.0 / K**2, rel=0.02)
    # The same piecewise-linear reference in half steps: the exact integration gives the same state.
    jt = ArmJoints(SPEC.robot.arm)
    t, v = 0.0, 0.0
    for _ in range(600):
        v += 6.0 * 0.001
        for _ in range(2):
            t += 0.0005
            jt.q_ref[0] += v * 0.0005
            jt.v_ref[0] = v
            jt.step(t, 0.0005)
    assert jt.q[0] == pytest.approx(jt1.q[0], abs=1e-12) and jt.qd[0] == pytest.approx(jt1.qd[0], abs=1e-10)
    # Stalled: the joint stays; the drive pushes harder as the error grows.
    jt1.stalled[0] = True
    q = jt1.q[0]
    i0 = jt1.current_a(0)
    for k in range(50):
        jt1.q_ref[0] += 0.002
        jt1.step(0.6 + (k + 1) * 0.001, 0.001)
    assert jt1.q[0] == q and jt1.qd[0] == 0.0 and jt1.current_a(0) > i0
