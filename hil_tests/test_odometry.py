"""Odometry end to end: the bridge integrates the wheel board's encoder frames; the plant's
ground truth says where the robot really went."""

from __future__ import annotations

import math
import operator

import pytest

from ammr.kinematics.odometry import WheelOdometry
from ammr.kinematics.planar import wrap_angle

pytestmark = pytest.mark.truth


def drive(rig, twist, duration_s, frame="base_link"):
    """Hold a twist (refreshed every 50 ms, as a teleop node would) for ``duration_s``; returns
    the times of the refreshes."""
    end = rig.t_s + duration_s
    sent = []
    while rig.t_s < end - 1e-9:
        sent.append(rig.t_s)
        rig.command(rig.bridge.set_twist, *twist, frame=frame)
        rig.run_for(min(0.05, end - rig.t_s))
    return sent


def pose_error(rig):
    est = rig.bridge.state().odometry.pose
    b = rig.world.base
    return math.hypot(est.x_m - b.x_m, est.y_m - b.y_m), abs(wrap_angle(est.yaw_rad - b.yaw_rad))


def test_square_and_strafe_odometry_matches_ground_truth(rig):
    for _ in range(4):                       # a 1 m square: forward, then turn 90 degrees
        drive(rig, (0.5, 0.0, 0.0), 2.0)
        drive(rig, (0.0, 0.0, math.pi / 4), 2.0)
    drive(rig, (0.0, 0.4, 0.0), 2.0)         # strafe left
    drive(rig, (0.3, -0.3, 0.2), 2.0)        # all three at once
    drive(rig, (0.0, 0.0, 0.0), 1.0)
    dist = rig.world.base.distance_m
    pos_err, yaw_err = pose_error(rig)
    assert dist > 5.0
    # Encoders are exact to one count (5.8 um of rim travel); what remains is the sampling phase
    # of the encoder frames against the physics grid. Budget: 1 mm per 5 m and 0.05 degrees.
    assert pos_err < 1e-3, f"position error {pos_err * 1e3:.3f} mm after {dist:.2f} m"
    assert yaw_err < math.radians(0.05), f"yaw error {math.degrees(yaw_err):.4f} deg"
    odo = rig.bridge.state().odometry
    assert odo.frame_id == "odom" and odo.child_frame_id == "base_link"
    assert abs(odo.slip_residual_m_s) < 1e-3  # no slip in this plant


def test_odom_frame_twist_moves_the_robot_along_odom_axes(rig):
    drive(rig, (0.0, 0.0, math.pi / 2), 1.0)  # face +y
    x0, y0 = rig.world.base.x_m, rig.world.base.y_m
    sent = drive(rig, (0.4, 0.0, 0.0), 2.0, frame="odom")  # +x of odom: a sideways move for the robot
    drive(rig, (0.0, 0.0, 0.0), 1.0)
    dx, dy = rig.world.base.x_m - x0, rig.world.base.y_m - y0
    # The robot is still turning when the odom-frame twist starts (the yaw ramps down), and the
    # bridge turns an odom twist into base_link at the yaw of the call: between two refreshes the
    # heading drifts, so the sideways error grows with the refresh interval -- as the duration-
    # weighted mean interval, sum(dt^2) / sum(dt) (1.87 % at exactly 50 ms in lockstep). In real
    # time the test thread's sleeps overshoot (tens of ms in the user-mode kernel), so the bound
    # scales with the intervals actually achieved; in lockstep the factor is 1.
    dts = [b - a for a, b in zip(sent, sent[1:])]
    scale = max(1.0, sum(d * d for d in dts) / sum(dts) / 0.05) if dts else 1.0
    assert dx > 0.5 and abs(dy) < 0.02 * scale * dx, (dx, dy, scale)


@pytest.mark.lockstep_only  # needs a twist held exactly constant between samples
def test_exact_integration_beats_midpoint_and_euler_on_the_same_encoder_stream(rig):
    """The suite's comparison of the three integrators: same recorded encoder frames, replayed
    at the full rate and with 9 of 10 samples dropped."""
    t0 = rig.t_s
    drive(rig, (0.6, 0.0, 1.2), 3.0)         # an arc of ~0.5 m radius
    drive(rig, (0.0, 0.0, 0.0), 0.5)
    msgs = rig.messages_of("WheelEncoders", since_s=t0)
    b = rig.world.base
    truth_dx = (b.x_m, b.y_m)
    start = rig.bridge.state().odometry  # the bridge's own estimate, for the starting pose
    modulus = 1 << rig.spec.frame("WheelEncoders").payload_signals[0].length
    counts = operator.attrgetter(*rig.spec.wheel_fields("WheelEncoders"))   # in wheel_order, by name
    errors = {}
    for method in ("exact", "midpoint", "euler"):
        for decimate in (1, 10):
            odo = WheelOdometry.from_spec(rig.spec.robot, counter_modulus=modulus, method=method)
            # replay from the pose the robot had at t0 (the origin here: nothing moved before)
            for i, (t, m) in enumerate(msgs):
                if i % decimate == 0 or i == len(msgs) - 1:
                    odo.update(t, counts(m))
            p = odo.pose
            errors[(method, decimate)] = math.hypot(p.x_m - truth_dx[0], p.y_m - truth_dx[1])
    assert start is not None
    # Exact is exact for a constant twist whatever the step: dropping samples costs nothing.
    assert errors[("exact", 10)] < 2e-3
    assert errors[("exact", 10)] < errors[("midpoint", 10)] < errors[("euler", 10)]
    assert errors[("euler", 10)] > 10 * errors[("exact", 10)]


def test_ground_slip_is_invisible_to_the_encoders_but_not_to_the_ground_truth(rig_factory):
    """Slip between rim and floor: the drives still hold consistent wheel speeds, so the encoders
    (and the slip residual) cannot see it; only the ground truth shows the robot fell short and
    drifted. This is why the residual is a *kinematic consistency* indicator, not a slip meter."""
    rig = rig_factory(seed=3)
    rig.start()
    rig.world.slip = [0.08, 0.0, 0.08, 0.0]   # wheels 1 and 3 lose 8 % of their rim speed
    drive(rig, (0.5, 0.0, 0.0), 3.0)
    odo = rig.bridge.state().odometry
    pos_err, _ = pose_error(rig)
    assert pos_err > 0.02
    assert rig.world.base.y_m > 0.005          # the weaker diagonal pair makes it drift left
    assert abs(odo.slip_residual_m_s) < 1e-3


def test_a_stuck_encoder_shows_in_the_slip_residual(rig):
    drive(rig, (0.5, 0.0, 0.0), 1.0)
    assert abs(rig.bridge.state().odometry.slip_residual_m_s) < 1e-3
    rig.world.wheels.stuck[1] = True           # wheel 2's encoder stops counting; the wheel turns
    drive(rig, (0.5, 0.0, 0.0), 0.5)
    residual = rig.bridge.state().odometry.slip_residual_m_s
    # One wheel reading zero while three read w: the non-rigid component is r*w/2 per the
    # mecanum left null vector (1, 1, -1, -1)/2 (X rollers); |r*w| = 0.5 m/s here.
    assert abs(residual) == pytest.approx(0.25, rel=0.05)
