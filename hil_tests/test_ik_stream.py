"""Cartesian command streams end to end: poses -> IK and solution selection in the bridge ->
JointCommand sets with ArmSync -> the arm board's servos; the plant's true joint angles say how
well the tool followed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ammr.bridge.state import SafetyFlag
from ammr.errors import BranchFlipError, KinematicsError, UnreachableError

Q_HOME = (0.0, -1.2, 1.2, -1.57, -1.57, 0.0)


def settle_at(rig, q, timeout_s=6.0):
    rig.command(rig.bridge.set_joint_targets, q)
    rig.wait_for(lambda: rig.bridge.state().joints is not None
                 and max(abs(a - b) for a, b in zip(rig.bridge.state().joints.position_rad, q)) < 1e-3,
                 timeout_s, "arm at the start configuration")
    rig.run_for(0.2)


def circle(T0, radius_m, period_s, t):
    T = T0.copy()
    a = 2 * math.pi * t / period_s
    T[1, 3] += radius_m * math.sin(a)
    T[2, 3] += radius_m * (1 - math.cos(a))
    return T


def stream(rig, poses_at, duration_s):
    """Send one pose per arm command period, as a motion planner would."""
    period = rig.spec.frame("ArmSync").period_s
    t0 = rig.t_s
    results = []
    while rig.t_s - t0 < duration_s:
        results.append(rig.command(rig.bridge.stream_pose, poses_at(rig.t_s - t0)))
        rig.run_for(period)
    return results


def true_tool_pose(rig):
    return rig.bridge.arm_kin.fk(rig.true_joint_positions())


@pytest.mark.truth
def test_a_cartesian_circle_is_followed_by_the_real_joints(rig):
    settle_at(rig, Q_HOME)
    T0 = rig.bridge.arm_kin.fk(Q_HOME)
    errors = []
    period = rig.spec.frame("ArmSync").period_s
    t0 = rig.t_s
    n = 0
    # In real time the plant's truth is a request to its process (milliseconds in the user-mode
    # kernel): asked for every period, it slowed the stream it measures below the spec's rate.
    every = 1 if rig.deterministic else 4
    while rig.t_s - t0 < 4.0:
        t = rig.t_s - t0
        rig.command(rig.bridge.stream_pose, circle(T0, 0.10, 4.0, t))
        rig.run_for(period)
        n += 1
        if t > 0.5 and n % every == 0:  # after the start transient: tool position error against the pose just sent
            t_a = rig.t_s - t0
            p = true_tool_pose(rig)[:3, 3]
            t_b = rig.t_s - t0
            # The joints were sampled at some instant of [t_a, t_b] (in real time, a request to the
            # plant's process and back; in lockstep t_a == t_b): the tool's target at that instant.
            err = min(np.linalg.norm(p - circle(T0, 0.10, 4.0, tau)[:3, 3]) for tau in np.linspace(t_a, t_b, 9))
            errors.append(err)
    # The tool moves at 0.157 m/s; the servos lag by about 1/bandwidth (robot.toml [arm.servo])
    # plus one command period, i.e. ~ v * (1/40 + 0.008) = 5 mm.
    servo = rig.spec.robot.arm.servo
    budget = 0.157 * (1 / servo.bandwidth_rad_s + 2 * period) + 1e-3
    if not rig.deterministic:
        # In real time the stream itself is sent from a sleeping test thread: its own timing
        # jitter (a period or two on a loaded machine) adds to the lag.
        budget += 0.157 * 2 * period
    assert max(errors) < budget, f"max tool error {max(errors) * 1e3:.2f} mm, budget {budget * 1e3:.2f} mm"
    assert not rig.bridge.flags & SafetyFlag.ARM_STREAM_STOPPED


def test_the_joint_command_stream_never_jumps(rig):
    settle_at(rig, Q_HOME)
    T0 = rig.bridge.arm_kin.fk(Q_HOME)
    t_start = rig.t_s
    stream(rig, lambda t: circle(T0, 0.10, 2.0, t), 2.0)
    jl = rig.spec.joint_limits
    period = rig.spec.frame("ArmSync").period_s
    for j in range(1, 7):
        cmds = [m for _, m in rig.messages_of(f"JointCommand_{j}", since_s=t_start)]
        steps = [abs(b.position_rad - a.position_rad) for a, b in zip(cmds, cmds[1:])]
        assert max(steps) <= jl.velocity_max_rad_s[j - 1] * period + 1e-6, f"q{j} stepped {max(steps)} rad"


def test_every_command_set_is_complete_and_synchronised(rig):
    settle_at(rig, Q_HOME)
    t_start = rig.t_s
    rig.run_for(0.5)
    syncs = rig.messages_of("ArmSync", since_s=t_start)
    cmds = rig.messages_of("JointCommand", since_s=t_start)
    by_set: dict[int, set[int]] = {}
    for _, m in cmds:
        by_set.setdefault(m.set_id, set()).add(m.joint)
    for _, s in syncs:
        assert s.joint_mask == 0b111111
        assert by_set.get(s.set_id) == {1, 2, 3, 4, 5, 6}
    # each set has its own set_id: it advances by one per ArmSync (the contract's sequence; the
    # board's torn-set guard relies on it even where the alive counter also binds the set)
    modulus = int(rig.spec.frame("ArmSync").signal("set_id").maximum) + 1
    ids = [s.set_id for _, s in syncs]
    # (a set the kernel's broadcast manager sent with a spoiled sync -- an update that may have
    # landed late, runtime/bcm.py -- has a foreign set id: two breaks each; none on the loop)
    spoiled = rig.kernel_spoiled_sets()
    breaks = sum((b - a) % modulus != 1 for a, b in zip(ids, ids[1:]))
    assert len(ids) > 10 and breaks <= 2 * spoiled, (ids[:20], spoiled)
    # and the board applied them (but the spoiled ones): its status reports the last set
    _, status = rig.expect("ArmStatus", timeout_s=0.2)
    assert status.sync_rejects <= spoiled


def test_a_branch_flip_stops_the_stream_and_is_never_commanded(rig):
    settle_at(rig, Q_HOME)
    T0 = rig.bridge.arm_kin.fk(Q_HOME)
    stream(rig, lambda t: circle(T0, 0.05, 2.0, t), 0.3)
    q_before = rig.bridge.state().arm.q_commanded_rad
    flipped = T0.copy()
    flipped[:3, :3] = T0[:3, :3] @ np.diag([-1.0, -1.0, 1.0])   # the same point, tool turned half a turn
    t_flip = rig.t_s
    with pytest.raises(BranchFlipError):
        rig.command(rig.bridge.stream_pose, flipped)
    st = rig.bridge.state()
    assert st.arm.mode == "stopped" and "BranchFlipError" in st.arm.reason
    assert st.flags & SafetyFlag.ARM_STREAM_STOPPED
    with pytest.raises(KinematicsError, match="stopped"):
        rig.command(rig.bridge.stream_pose, T0)
    rig.run_for(0.5)
    # The arm holds: after the refusal the commands only brake to a stop from where the stream
    # was (within the joint's stopping distance v^2 / 2a), never move toward the flipped pose.
    # "Where the stream was": the commanded state at the refusal (``st``, read after it), not the
    # one read before the pose was sent: the stream moves on until the loop runs the call (a
    # period or two on a busy machine, a step v T each), and a bound from before it measured that
    # latency, not the hold. Behind it on the wire: the stream's own sets from before the
    # refusal, the last of them sent after ``t_flip`` when the kernel sends the set -- within a
    # step v T of where it was (the bound the test had from ``q_before`` all along).
    q_ref = st.arm.q_commanded_rad
    jl = rig.spec.joint_limits
    period = rig.spec.frame("ArmSync").period_s
    q_res = rig.spec.frame("JointCommand_1").signal("position_rad").scale   # (the wire's q, q_ref unquantised)
    for j in range(1, 7):
        msgs = rig.messages_of(f"JointCommand_{j}", since_s=t_flip - 0.2)
        before = [(t, m.position_rad) for t, m in msgs if t < t_flip]
        after = [m for t, m in msgs if t >= t_flip]
        cmds = [m.position_rad for m in after]
        # the way the stream went (its last step before the refusal): beyond q_ref only its
        # braking; behind where it was only its own last sets, or braking that turned back
        # (its last step that moved: with the kernel sending the set, the last before t_flip may
        # be a held one, a late loop's braking set having just stopped it)
        steps = [qb - qa for (_, qa), (_, qb) in zip(before, before[1:]) if abs(qb - qa) > q_res]
        d = steps[-1] if steps else q_ref[j - 1] - q_before[j - 1]
        d = math.copysign(1.0, d) if abs(d) > q_res else 0.0
        # How fast the arm moved at the refusal, from the wire: the largest step of its last
        # three sets before t_flip, or the velocity a set carries (its feed-forward) up to q_ref --
        # the stream goes on moving, and maybe speeding up (back from a late loop's braking sets
        # on the kernel's timer), until the loop runs the call; the braking sets past q_ref are
        # left out, so a hold that sped the arm up cannot widen its own bound.
        v = max(abs(qb - qa) for (_, qa), (_, qb) in zip(before[-4:], before[-3:])) / period
        v = max([v] + [abs(m.velocity_ff_rad_s) for m in after if (m.position_rad - q_ref[j - 1]) * d <= q_res])
        brake = v * v / (2 * jl.acceleration_max_rad_s2[j - 1]) + q_res
        if d:
            ahead = max((q - q_ref[j - 1]) * d for q in cmds)
            back = min(q_before[j - 1] * d, q_ref[j - 1] * d)
            behind = max(back - q * d for q in cmds)
            assert ahead <= brake and behind <= v * period + brake, \
                (f"q{j} moved after the refusal: {ahead * 1e3:.2f} mrad past it (braking {brake * 1e3:.2f}), "
                 f"{behind * 1e3:.2f} mrad behind")
        else:
            assert max(abs(q - q_ref[j - 1]) for q in cmds) <= brake, f"q{j} moved after the refusal"
        assert cmds[-1] == cmds[-2], f"q{j} has not come to rest"
    rig.command(rig.bridge.restart_pose_stream)
    rig.command(rig.bridge.stream_pose, circle(T0, 0.05, 2.0, 0.3))


def test_an_unreachable_pose_stops_the_stream_saying_how_far(rig):
    settle_at(rig, Q_HOME)
    far = rig.bridge.arm_kin.fk(Q_HOME)
    far[:3, 3] = [2.5, 0.0, 0.8]
    with pytest.raises(UnreachableError) as info:
        rig.command(rig.bridge.stream_pose, far)
    assert info.value.distance_m > 1.0
    assert rig.bridge.state().arm.mode == "stopped"
