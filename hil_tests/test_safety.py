"""Safety end to end: input timeout, e-stop latch, bad input, node loss and E2E rejects.
Every deadline is the spec's (behaviour.toml); the margins are one period of the frame that
carries the reaction."""

from __future__ import annotations

import math

import pytest

from ammr.bridge.state import SafetyFlag
from ammr.errors import InputError
from ammr.protocol.messages import DriveMode, NodeState, WheelFault


def wheel_speeds(msg):
    return (msg.speed_fl_rad_s, msg.speed_fr_rad_s, msg.speed_rr_rad_s, msg.speed_rl_rad_s)


def test_twist_timeout_zeroes_the_command_and_a_fresh_twist_resumes(rig):
    spec = rig.spec
    t_set = rig.t_s       # (read before the call: the twist is stamped with the time it was asked at)
    rig.command(rig.bridge.set_twist, 0.5, 0.0, 0.0)
    t_zero, _ = rig.expect("WheelCommand", where=lambda m: max(map(abs, wheel_speeds(m))) == 0.0
                           and rig.t_s > t_set + 0.1, timeout_s=2.0)
    timeout = spec.base_limits.twist_timeout_s
    # After the timeout the ramp brings the twist to zero at [limits.base] accel_max_m_s2; in
    # real time the loop's tick that sends it may be as late as the OS woke it (0 in lockstep).
    ramp = 0.5 / spec.base_limits.accel_max_m_s2
    period = spec.frame("WheelCommand").period_s
    late_s = rig.wake_lateness_max_s() or 0.0
    assert timeout <= t_zero - t_set <= timeout + ramp + 2 * period + late_s, (t_zero - t_set, late_s)
    assert rig.bridge.flags & SafetyFlag.TWIST_TIMEOUT
    rig.command(rig.bridge.set_twist, 0.2, 0.0, 0.0)
    rig.expect("WheelCommand", where=lambda m: m.speed_fl_rad_s > 0.1, timeout_s=1.0)
    assert not rig.bridge.flags & SafetyFlag.TWIST_TIMEOUT


def test_bad_api_input_is_refused_with_the_field_and_value(rig):
    lim = rig.spec.base_limits
    with pytest.raises(InputError, match="vx_m_s = nan"):
        rig.command(rig.bridge.set_twist, math.nan, 0.0, 0.0)
    with pytest.raises(InputError, match=r"wz_rad_s = .* beyond its limit"):
        rig.command(rig.bridge.set_twist, 0.0, 0.0, lim.wz_max_rad_s * 2)
    with pytest.raises(InputError, match=r"q3\) = 9\.0 is outside the joint limits"):
        rig.command(rig.bridge.set_joint_targets, [0, 0, 9.0, 0, 0, 0])
    with pytest.raises(InputError, match="frame"):
        rig.command(rig.bridge.set_twist, 0.1, 0.0, 0.0, frame="map")
    # Nothing bad got in: the bridge keeps commanding a finite twist.
    rig.run_for(0.1)
    assert all(math.isfinite(x) for x in rig.bridge.state().base.twist_commanded)


@pytest.mark.truth
def test_estop_is_latched_until_cleared_and_the_robot_stops(rig):
    spec = rig.spec
    drive_s = 0.0
    while drive_s < 1.0:
        rig.command(rig.bridge.set_twist, 0.8, 0.0, 0.0)
        rig.run_for(0.05)
        drive_s += 0.05
    rig.command(rig.bridge.estop)
    t_stop = rig.t_s
    w0 = max(map(abs, rig.world.wheels.speed_rad_s))
    # The boards ramp their setpoints to zero at [limits.wheels] stop_decel_rad_s2; the drive
    # loop follows with its time constant tau (robot.toml [base.drive]): allow 8 tau for the tail.
    ramp = w0 / spec.wheel_limits.stop_decel_rad_s2
    budget = ramp + 8 * spec.robot.drive.time_constant_s + 0.02
    rig.wait_for(lambda: max(map(abs, rig.world.wheels.speed_rad_s)) < 1e-2, budget, "wheels stopped")
    assert rig.t_s - t_stop >= ramp - 0.02  # and not abruptly: the ramp is respected
    t, status = rig.expect("WheelStatus", where=lambda m: m.drive_mode == DriveMode.ESTOP, timeout_s=0.3)
    assert status.faults & WheelFault.ESTOP
    # Latched: twists are ignored, enable is refused, no wheel commands go out.
    n_cmd = len(rig.frames_of("WheelCommand"))
    rig.command(rig.bridge.set_twist, 0.5, 0.0, 0.0)
    with pytest.raises(InputError, match="e-stop is latched"):
        rig.command(rig.bridge.enable)
    rig.run_for(0.5)
    assert len(rig.frames_of("WheelCommand")) == n_cmd
    assert max(map(abs, rig.world.wheels.speed_rad_s)) < 1e-3
    # Release: disable, FaultClear(clear_estop), then a new enable.
    rig.command(rig.bridge.clear_estop)
    rig.expect("WheelStatus", where=lambda m: m.drive_mode == DriveMode.DISABLED and not m.faults & WheelFault.ESTOP,
               timeout_s=0.5)
    rig.command(rig.bridge.enable)
    rig.wait_for(lambda: rig.bridge.state().nodes["wheel"].state == NodeState.OPERATIONAL, 0.5, "wheel operational")
    for _ in range(10):
        rig.command(rig.bridge.set_twist, 0.5, 0.0, 0.0)
        rig.run_for(0.05)
    assert rig.world.base.vx_m_s > 0.1


def test_wheel_limit_scales_the_twist_and_keeps_its_direction(rig):
    lim = rig.spec.base_limits
    # Full vx, vy and wz at once need more than [limits.wheels] speed_max_rad_s on some wheel.
    for _ in range(60):
        rig.command(rig.bridge.set_twist, lim.vx_max_m_s, lim.vy_max_m_s, lim.wz_max_rad_s)
        rig.run_for(0.05)
    st = rig.bridge.state()
    assert st.flags & SafetyFlag.WHEEL_LIMITED
    w = st.base.wheel_commanded_rad_s
    assert max(map(abs, w)) == pytest.approx(rig.spec.wheel_limits.speed_max_rad_s, rel=1e-6)
    vx, vy, wz = st.base.twist_commanded
    assert vx / lim.vx_max_m_s == pytest.approx(vy / lim.vy_max_m_s) == pytest.approx(wz / lim.wz_max_rad_s)
    # The board never had to clamp: what the bridge sends is within the firmware's limit.
    assert not rig.bridge.state().nodes["wheel"].faults & WheelFault.SPEED_CLAMPED


@pytest.mark.faults
def test_a_silent_wheel_board_is_lost_the_base_goes_safe_and_comes_back(rig):
    spec = rig.spec
    for _ in range(10):
        rig.command(rig.bridge.set_twist, 0.4, 0.0, 0.0)
        rig.run_for(0.05)
    t0 = rig.t_s
    rig.inject(f"silence:wheel@{t0:.6f}+0.6")
    hb = spec.frame("Heartbeat_Wheel")
    rig.wait_for(lambda: rig.bridge.flags & SafetyFlag.WHEEL_NODE_LOST, 1.0, "wheel board lost")
    # Judged by the bridge's own decision (its event's time), not by when this thread saw the flag:
    # in real time that thread polls behind the loop (8-15 ms in user-mode Linux, 2026-12-17).
    events = [(e.t_s, e.detail) for e in rig.bridge.events if e.kind == "node_lost" and e.t_s >= t0]
    assert len(events) == 1 and events[0][1].startswith("wheel:"), events
    t_ev = events[0][0]
    # Lost one heartbeat timeout after the last heartbeat on the bus (at most a period before t0),
    # never earlier, and later only by how late the OS woke the loop (real time; 0 in lockstep).
    hbs = [s.t_s for s in rig.frames_of("Heartbeat_Wheel", since_s=t0 - 1.0) if s.t_s < t_ev]
    late_s = rig.wake_lateness_max_s() or 0.0
    why = f"t0 {t0:.4f}, lost at {t_ev:.4f}, heartbeats seen {[round(t, 4) for t in hbs[-4:]]}, wake late <= {late_s:.4f}"
    assert hbs and hbs[-1] >= t0 - hb.period_s - 0.002, why
    assert hb.timeout_s <= t_ev - hbs[-1] <= hb.timeout_s + 0.002 + late_s, why
    # Safe state: the bridge stops commanding the base, so the board's own watchdog stops it
    # (its timeout, the stop ramp and the drive's tail of 8 time constants).
    w0 = 0.4 / spec.robot.base.wheel_radius_m
    budget = (spec.frame("WheelCommand").timeout_s + w0 / spec.wheel_limits.stop_decel_rad_s2
              + 8 * spec.robot.drive.time_constant_s)
    rig.wait_for(lambda: max(map(abs, rig.world.wheels.speed_rad_s)) < 0.01, budget, "base stopped")
    # The board speaks again: the bridge sees it, clears the flag and drives again on a fresh twist.
    rig.wait_for(lambda: not rig.bridge.flags & SafetyFlag.WHEEL_NODE_LOST, 1.0, "wheel board back")
    assert rig.bridge.state().nodes["wheel"].lost_count == 1
    for _ in range(20):
        rig.command(rig.bridge.set_twist, 0.4, 0.0, 0.0)
        rig.run_for(0.05)
    assert rig.world.base.vx_m_s > 0.2


@pytest.mark.faults
def test_a_board_that_reboots_is_re_enabled_and_odometry_keeps_its_pose(rig):
    for _ in range(20):
        rig.command(rig.bridge.set_twist, 0.5, 0.0, 0.0)
        rig.run_for(0.05)
    x_before = rig.bridge.state().odometry.pose.x_m
    rig.inject(f"reset:wheel@{rig.t_s:.6f}")
    rig.wait_for(lambda: any(e.kind == "reenable" for e in rig.bridge.events), 1.5, "bridge re-enables the wheel board")
    rig.wait_for(lambda: rig.bridge.state().nodes["wheel"].state == NodeState.OPERATIONAL, 1.0, "wheel operational")
    for _ in range(20):
        rig.command(rig.bridge.set_twist, 0.5, 0.0, 0.0)
        rig.run_for(0.05)
    st = rig.bridge.state()
    # The board's counters restarted at zero; the bridge took a new reference instead of a jump.
    assert x_before < st.odometry.pose.x_m < x_before + 1.0
    assert abs(st.odometry.pose.x_m - rig.world.base.x_m) < 0.02


@pytest.mark.faults
def test_corrupt_commands_are_rejected_by_the_board_and_reported_to_the_bridge(rig):
    rig.inject(f"corrupt:WheelCommand@{rig.t_s:.6f}+#5")
    for _ in range(10):
        rig.command(rig.bridge.set_twist, 0.2, 0.0, 0.0)
        rig.run_for(0.05)
    rig.run_for(spec_status_period(rig) * 2)
    health = rig.bridge.state().nodes["wheel"]
    assert health.board_e2e_crc_errors == 5       # from the board's WheelStatus
    assert rig.world.base.vx_m_s > 0.1            # the good commands around them still drive


@pytest.mark.faults
def test_a_frozen_heartbeat_counter_counts_as_a_lost_board(rig):
    rig.inject(f"freeze_counter:arm@{rig.t_s:.6f}+0.8")
    rig.wait_for(lambda: rig.bridge.flags & SafetyFlag.ARM_NODE_LOST, 1.0, "arm board lost (frozen counter)")
    assert rig.bridge.state().nodes["arm"].e2e_repeated >= 2
    rig.wait_for(lambda: not rig.bridge.flags & SafetyFlag.ARM_NODE_LOST, 1.5, "arm board back")


def spec_status_period(rig) -> float:
    return rig.spec.frame("WheelStatus").period_s
