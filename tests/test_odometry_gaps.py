"""Encoder gaps: increments over a run of lost samples are unwrapped against the speed before the
gap (the 16-bit counters cover 383 mm of rim travel on the default robot; at 1 m/s 0.2 s of lost
frames wrap past half of that), and the odometry says when it had to (issue 13)."""

from __future__ import annotations

import math
import random

import pytest

from ammr.firmware_spec import default_spec, load_robot
from ammr.kinematics import MecanumKinematics, OdometryFlag, WheelOdometry

ROBOT = load_robot()
KIN = MecanumKinematics.from_spec(ROBOT.base)
CPR = ROBOT.encoder.counts_per_wheel_rev
MOD = 2 ** 16
T = 0.01
A_MAX = default_spec().wheel_limits.accel_max_rad_s2     # the board's drive slew
ALIAS = OdometryFlag.ALIAS_CORRECTED | OdometryFlag.ALIAS_AMBIGUOUS


def make(**kw) -> WheelOdometry:
    return WheelOdometry(KIN, counts_per_wheel_rev=CPR, counter_modulus=MOD, nominal_period_s=T,
                         max_wheel_accel_rad_s2=A_MAX, **kw)


def drive(odo, rate_counts_per_period, n_before, gap, n_after, start=(100, 20000, 40000, 60000)):
    """A constant wheel rate, sampled every period, with ``gap`` periods lost in the middle."""
    c = list(start)
    odo.update(0.0, [x % MOD for x in c])
    states, k = [], 0
    for i in range(1, n_before + gap + n_after + 1):
        c = [a + r for a, r in zip(c, rate_counts_per_period)]
        if n_before < i <= n_before + gap - 1:
            continue                                   # lost: the next sample spans the gap
        dt = T * (i - k)
        states.append(odo.update(i * T, [x % MOD for x in c], dt_s=dt))
        k = i
    return states


@pytest.mark.parametrize("seed", range(6))
def test_a_gap_at_constant_speed_gives_the_exact_pose_whatever_its_length(seed):
    rng = random.Random(seed)
    ref = make()
    for gap in (1, 2, 5, 9, 15, 20, 25, 30, 45, 60):
        # A rigid straight motion (all wheels alike) at up to the wheel speed limit.
        w = rng.uniform(-1.0, 1.0) * default_spec().wheel_limits.speed_max_rad_s
        r = round(w * T * CPR / (2 * math.pi))
        rate = (r, r, r, r)
        odo, ref = make(), make()
        got = drive(odo, rate, 10, gap, 5)[-1]
        want = drive(ref, rate, 10 + gap + 5, 0, 0)[-1]     # the same motion, no sample lost
        assert math.isclose(got.pose.x_m, want.pose.x_m, abs_tol=1e-9), (gap, r, got.pose, want.pose)
        assert abs(got.pose.y_m) < 1e-9 and abs(got.pose.yaw_rad) < 1e-9
        travel = abs(r) * gap
        gap_state = [s for s in drive(make(), rate, 10, gap, 5) if s.dt_s > 1.5 * T]
        if travel >= MOD // 2:
            # the shortest way round would have been wrong: said so
            assert gap_state and gap_state[0].flags & OdometryFlag.ALIAS_CORRECTED, (gap, r)
        else:
            assert not any(s.flags & OdometryFlag.ALIAS_CORRECTED for s in gap_state)


def test_ambiguity_is_flagged_exactly_when_the_acceleration_bound_admits_another_increment():
    rpc = 2 * math.pi / CPR
    for gap in range(2, 80, 3):
        dt = gap * T
        band = 0.5 * A_MAX * dt * dt / rpc + 1.0
        st = [s for s in drive(make(), (700, 700, 700, 700), 10, gap, 1) if s.dt_s > 1.5 * T]
        ambiguous = bool(st) and bool(st[0].flags & OdometryFlag.ALIAS_AMBIGUOUS)
        assert ambiguous == (band >= MOD), (gap, band)


def test_without_gaps_nothing_is_unwrapped_or_flagged_even_at_the_speed_limit():
    for r in (-5000, -1, 0, 1, 3000, 5200):
        states = drive(make(), (r, -r, r, -r), 200, 0, 0)
        assert not any(s.flags & ALIAS for s in states)


def test_without_an_acceleration_bound_the_old_shortest_way_round_holds():
    odo = WheelOdometry(KIN, counts_per_wheel_rev=CPR, counter_modulus=MOD, nominal_period_s=T)
    st = [s for s in drive(odo, (2000, 2000, 2000, 2000), 10, 25, 1) if s.dt_s > 1.5 * T][0]
    assert st.delta_counts[0] == 2000 * 25 - MOD and not st.flags & ALIAS
