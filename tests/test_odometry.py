"""Encoder odometry (odom -> base_link) and the SE(2) integration it rests on."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.errors import ConfigError, InputError
from ammr.firmware_spec import load_robot
from ammr.kinematics.odometry import SampleClock
from ammr.kinematics import (MecanumKinematics, OdometryFlag, OdometryState, Pose2D, Twist2D,
                                          WheelOdometry, counter_delta, integrate_twist, se2_exp, se2_log, wrap_angle)

ROBOT = load_robot()
KIN = MecanumKinematics.from_spec(ROBOT.base)
CPR = ROBOT.encoder.counts_per_wheel_rev
MOD = 2 ** 16                      # the DBC's 16-bit counters
RPC = 2 * math.pi / CPR
HYP = settings(max_examples=60, derandomize=True, deadline=None, database=None)

# Integer count increments per step that a rigid motion produces exactly (n . dc = 0).
STRAIGHT = (300, 300, 300, 300)
ROTATE = (-200, 200, 200, -200)
STRAFE = (-250, 250, -250, 250)
ARC = (300 - 1000, 300 + 1000, 300 + 1000, 300 - 1000)


def make(method="exact", **kw) -> WheelOdometry:
    return WheelOdometry(KIN, counts_per_wheel_rev=CPR, counter_modulus=MOD, method=method, **kw)


def run(odo: WheelOdometry, times, deltas, start=(1000, 2000, 3000, 4000)) -> OdometryState:
    c = list(start)
    odo.update(times[0], [x % MOD for x in c])
    state = None
    for t, d in zip(times[1:], deltas):
        c = [a + b for a, b in zip(c, d)]
        state = odo.update(t, [x % MOD for x in c])
    return state


def xi(dc) -> np.ndarray:
    """The body displacement integral of one step of count increments dc."""
    return KIN.fit_matrix @ (np.asarray(dc, dtype=float) * RPC)


def pose_error(a: Pose2D, b: Pose2D) -> float:
    return max(abs(a.x_m - b.x_m), abs(a.y_m - b.y_m), abs(wrap_angle(a.yaw_rad - b.yaw_rad)))


# ------------------------------------------------------------------------- constant twists --
@pytest.mark.parametrize("dc", [STRAIGHT, ROTATE, STRAFE, ARC], ids=["straight", "rotate", "strafe", "arc"])
def test_constant_twist_matches_the_closed_form(dc):
    n, dt = 400, 0.01
    times = [i * dt for i in range(n + 1)]
    state = run(make("exact"), times, [dc] * n)
    v = xi(dc) / dt
    closed = se2_exp(*(xi(dc) * n))
    assert pose_error(state.pose, closed) < 1e-12
    np.testing.assert_allclose(state.twist.as_array(), v, atol=1e-12)
    assert abs(state.slip_residual_m_s) < 1e-12
    assert state.n_samples == n + 1 and state.flags == OdometryFlag.NONE
    assert (state.frame_id, state.child_frame_id) == ("odom", "base_link")


def test_arc_against_the_circle():
    """An independent closed form: forward speed v and yaw rate w drive a circle of radius v/w."""
    n, dt = 600, 0.01
    state = run(make("exact"), [i * dt for i in range(n + 1)], [ARC] * n)
    v, _, w = xi(ARC) / dt
    t = n * dt
    assert state.pose.x_m == pytest.approx(v / w * math.sin(w * t), abs=1e-12)
    assert state.pose.y_m == pytest.approx(v / w * (1 - math.cos(w * t)), abs=1e-12)
    assert state.pose.yaw_rad == pytest.approx(wrap_angle(w * t), abs=1e-12)
    assert w * t > 2 * math.pi                 # more than a full circle


def test_pure_rotation_stays_in_place_and_euler_drifts_on_arcs():
    state = run(make("exact"), [i * 0.01 for i in range(1001)], [ROTATE] * 1000)
    assert abs(state.pose.x_m) < 1e-12 and abs(state.pose.y_m) < 1e-12
    times = [i * 0.05 for i in range(201)]
    closed = se2_exp(*(xi(ARC) * 200))
    errors = {m: pose_error(run(make(m), times, [ARC] * 200).pose, closed) for m in ("exact", "midpoint", "euler")}
    assert errors["exact"] < 1e-12
    assert 1e-9 < errors["midpoint"] < errors["euler"]
    assert errors["euler"] > 1e-3             # first order: visibly off after a full arc


# ---------------------------------------------------------------------- wrap, gaps, timing --
def test_counter_delta():
    assert counter_delta(5, 65530, MOD) == 11
    assert counter_delta(65530, 5, MOD) == -11
    assert counter_delta(32767, 0, MOD) == 32767
    assert counter_delta(32768, 0, MOD) == -32768     # half the range is where it becomes ambiguous


@pytest.mark.parametrize("dc", [STRAIGHT, tuple(-x for x in ARC)])
def test_wraparound_is_invisible(dc):
    times = [i * 0.01 for i in range(301)]
    mid = run(make(), times, [dc] * 300, start=(30000, 30000, 30000, 30000))
    for start in ((MOD - 50, MOD - 1, 0, 7), (10, 3, MOD - 2, 40000)):
        wrapped = run(make(), times, [dc] * 300, start=start)
        assert wrapped.pose == mid.pose and wrapped.twist == mid.twist


def test_a_missed_sample_gives_the_same_pose_with_the_exact_method():
    n = 200
    times = [i * 0.01 for i in range(n + 1)]
    every = {m: run(make(m), times, [ARC] * n) for m in ("exact", "midpoint", "euler")}
    half = {m: run(make(m, nominal_period_s=0.01), times[::2], [tuple(2 * x for x in ARC)] * (n // 2))
            for m in ("exact", "midpoint", "euler")}
    assert pose_error(every["exact"].pose, half["exact"].pose) < 1e-12
    np.testing.assert_allclose(half["exact"].twist.as_array(), every["exact"].twist.as_array(), atol=1e-12)
    assert half["exact"].flags & OdometryFlag.GAP and not every["exact"].flags & OdometryFlag.GAP
    assert pose_error(every["euler"].pose, half["euler"].pose) > 1e-4       # Euler depends on the step


def test_uneven_steps():
    rng = np.random.default_rng(7)
    steps = rng.integers(1, 6, 300)                  # each step 1-5 base periods long
    dt0 = 0.004
    times = np.concatenate([[0.0], np.cumsum(steps) * dt0]).tolist()
    odo = make()
    odo.update(times[0], [100, 200, 300, 400])
    c = np.array([100, 200, 300, 400])
    for t, k in zip(times[1:], steps):
        c = c + k * np.array(ARC)
        state = odo.update(t, (c % MOD).tolist())
        np.testing.assert_allclose(state.twist.as_array(), xi(ARC) / dt0, atol=1e-11)
        assert state.dt_s == pytest.approx(k * dt0)
    assert pose_error(state.pose, se2_exp(*(xi(ARC) * steps.sum()))) < 1e-12


def test_irregular_timing_with_quantised_counts():
    """Counts sampled from a continuous constant twist at random times: the exact method is off
    only by the encoder quantisation (a fraction of a count)."""
    twist = Twist2D(0.4, 0.1, 0.3)
    w = KIN.inverse(twist)
    rng = np.random.default_rng(8)
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.002, 0.03, 400))])
    odo = make()
    for t in times:
        odo.update(t, [int(round(wi * t / RPC)) % MOD for wi in w])
    truth = integrate_twist(Pose2D(), twist, times[-1])
    assert pose_error(odo.pose, truth) < 5 * ROBOT.base.wheel_radius_m * RPC


def test_first_sample_sets_the_reference_and_reset_starts_over():
    start = Pose2D(1.0, -2.0, 0.5)
    odo = make(initial_pose=start)
    assert odo.state is None
    s = odo.update(10.0, [65000, 12, 40000, 7])
    assert s.pose == start and s.flags == OdometryFlag.FIRST_SAMPLE and s.twist == Twist2D() and s.dt_s == 0.0
    s = odo.update(10.01, [(65000 + 300) % MOD, 312, 40300, 307])
    assert s.pose.x_m > start.x_m and s.flags == OdometryFlag.NONE
    odo.reset()
    s = odo.update(11.0, [1, 2, 3, 4])                 # far from the old counts: no jump
    assert s.pose == start and s.flags == OdometryFlag.FIRST_SAMPLE
    odo.reset(Pose2D(5.0, 5.0, 0.0))
    assert odo.update(12.0, [0, 0, 0, 0]).pose == Pose2D(5.0, 5.0, 0.0)


def test_slip_residual_per_step():
    odo = make()
    odo.update(0.0, [0, 0, 0, 0])
    s = odo.update(0.02, [300, 300, 300, 260])        # the rear-left wheel turned 40 counts less
    r = ROBOT.base.wheel_radius_m
    assert s.slip_residual_m_s == pytest.approx(r * RPC * (300 + 300 - 300 - 260) / 2 / 0.02, rel=1e-12)
    np.testing.assert_allclose(s.wheel_speeds_rad_s, np.array([300, 300, 300, 260]) * RPC / 0.02)
    assert s.delta_counts == (300, 300, 300, 260)


def test_implausible_speed_is_flagged():
    odo = make(max_wheel_speed_rad_s=30.0)
    odo.update(0.0, [0, 0, 0, 0])
    s = odo.update(0.01, [30000, 30000, 30000, 30000])   # 230 rad/s: the counter may have aliased
    assert s.flags & OdometryFlag.SPEED_IMPLAUSIBLE


def test_bad_samples_raise_and_change_nothing():
    odo = make()
    odo.update(1.0, [0, 0, 0, 0])
    good = odo.update(1.01, [300, 300, 300, 300])
    for t, counts, field in ((1.01, [600] * 4, "time_s"), (0.5, [600] * 4, "time_s"),
                             (float("nan"), [600] * 4, "time_s"), (1.02, [600, 600, 600, MOD], "raw_counts[3]"),
                             (1.02, [600, 600, -1, 600], "raw_counts[2]"), (1.02, [600, 600, 600], "raw_counts"),
                             (1.02, [600.5, 600, 600, 600], "raw_counts"), (1.02, None, "raw_counts")):
        with pytest.raises(InputError) as e:
            odo.update(t, counts)
        assert e.value.field == field
        assert odo.state == good
    later = odo.update(1.02, np.array([600, 600, 600, 600], dtype=np.uint16))   # numpy integers are fine
    assert later.pose.x_m == pytest.approx(2 * good.pose.x_m)


def test_configuration_is_checked():
    for kw, field in (({"counter_modulus": 2.0 ** 16}, "counter_modulus"),
                      ({"counter_modulus": True}, "counter_modulus"),
                      ({"counter_modulus": 2}, "counter_modulus"), ({"method": "rk4"}, "method"),
                      ({"counts_per_wheel_rev": 0}, "counts_per_wheel_rev"), ({"gap_factor": 1.0}, "gap_factor"),
                      ({"nominal_period_s": -0.01}, "nominal_period_s")):
        args = {"counts_per_wheel_rev": CPR, "counter_modulus": MOD, **kw}
        with pytest.raises(ConfigError) as e:
            WheelOdometry(KIN, **args)
        assert e.value.field == field
    odo = WheelOdometry.from_spec(ROBOT, counter_modulus=2 ** 16)
    assert odo.counts_per_wheel_rev == CPR and odo.method == "exact"


# ------------------------------------------------- the time base: the sender's sample clock --
def test_dt_s_is_the_step_whatever_the_stamps():
    """With ``dt_s`` the increments are divided by it; the stamps only have to be non-decreasing."""
    for stamps in ([0.0, 0.0105, 0.0195, 0.0305], [0.0, 0.0, 0.0, 0.0], [0.0, 0.013, 0.014, 0.014]):
        odo = make()
        c = [100, 200, 300, 400]
        odo.update(stamps[0], c)
        for t in stamps[1:]:
            c = [x + d for x, d in zip(c, STRAIGHT)]
            st_ = odo.update(t, c, dt_s=0.01)
            np.testing.assert_allclose(st_.twist.as_array(), xi(STRAIGHT) / 0.01, atol=1e-12)
            assert st_.dt_s == 0.01 and st_.time_s == t
    odo = make(nominal_period_s=0.01)
    odo.update(0.0, [0] * 4)
    assert odo.update(0.0, [600] * 4, dt_s=0.02).flags & OdometryFlag.GAP       # two periods: a gap
    for bad in (0.0, -0.01, math.nan, math.inf, True, "0.01"):
        with pytest.raises(InputError) as e:
            odo.update(1.0, [900] * 4, dt_s=bad)
        assert e.value.field == "dt_s"
    with pytest.raises(InputError) as e:
        odo.update(-1.0, [900] * 4, dt_s=0.01)                                   # earlier stamp
    assert e.value.field == "time_s"


def _clock_run(latencies, *, period=0.01, drift=0.0, drop=(), phase=0.37):
    """True sample times of a sender every ``period * (1 + drift)``, received ``latencies`` late
    (non-decreasing receive times, as a receiver sees them) -> (true times, results)."""
    clock = SampleClock(period)
    true, got, last = [], [], -math.inf
    for k, lat in enumerate(latencies):
        if k in drop:
            continue
        ts = phase + k * period * (1.0 + drift)
        rx = max(ts + lat, last)
        last = rx
        true.append((k, ts))
        got.append(clock.update(rx))
    return true, got


@pytest.mark.parametrize("spread_ms", [0.0, 0.5, 1.0, 2.0, 4.0, 4.9])
@pytest.mark.parametrize("drift", [0.0, 2e-4, -2e-4], ids=["nominal", "slow_200ppm", "fast_200ppm"])
def test_sample_clock_counts_every_period_while_the_latency_varies_by_less_than_half_of_it(spread_ms, drift):
    import random

    rng = random.Random(int(spread_ms * 10) + int(drift * 1e6))
    n = 3000                                                          # 30 s: drift accumulates 6 ms
    lat = [0.0003 + rng.uniform(0.0, spread_ms * 1e-3) for _ in range(n)]
    true, got = _clock_run(lat, drift=drift, drop={500, 1700, 1701})
    periods = [g[1] for g in got]
    expected = [0] + [b[0] - a[0] for a, b in zip(true, true[1:])]   # 1, or 2 and 3 after the drops
    assert periods == expected
    # The estimated sample time: never after the arrival, never going back, and within the
    # latency spread of the truth (plus what the drift adds between two corrections).
    est = [g[0] for g in got]
    assert all(b >= a for a, b in zip(est, est[1:]))
    err = [e - ts for e, (_, ts) in zip(est, true)]
    assert max(err) <= spread_ms * 1e-3 + 0.0003 + 1e-9
    assert min(err) >= -(0.0005 + abs(drift) * 0.01 / 0.05 + 1e-9)


def test_sample_clock_times_increase_strictly_when_frames_share_a_stamp():
    """A receiving loop that stalls stamps the frames it then reads alike; a sample time is
    still one per sample and in order (a repeated /odom stamp breaks tf and log replay)."""
    clock = SampleClock(0.01)
    rx = [0.0, 0.01, 0.02, 0.037, 0.037, 0.037, 0.05, 0.0505, 0.0505, 0.07]
    got = [clock.update(t) for t in rx]
    times = [round(g[0] * 1e9) for g in got]
    assert all(b > a for a, b in zip(times, times[1:])), times
    assert all(g[0] <= t + 3e-9 for g, t in zip(got, rx))       # never more than 1 ns a frame late


def test_sample_clock_bad_input_and_reset():
    clock = SampleClock(0.01)
    assert clock.update(1.0) == (1.0, 0)
    assert clock.periods(1.0101) == 1 and clock.periods(1.026) == 3
    assert clock.update(1.0102, periods=1) == (pytest.approx(1.0 + 0.01 + 0.05 * 0.0002), 1)
    for bad, field in ((math.nan, "rx_time_s"), (math.inf, "rx_time_s"), (None, "rx_time_s"), (True, "rx_time_s"),
                       (1.0, "rx_time_s")):                          # 1.0: earlier than the previous frame
        with pytest.raises(InputError) as e:
            clock.update(bad)
        assert e.value.field == field
    for bad in (0, -1, 1.5, True):
        with pytest.raises(InputError) as e:
            clock.update(1.03, periods=bad)
        assert e.value.field == "periods"
    clock.reset()
    assert clock.update(5.0) == (5.0, 0)
    for kw, field in (({"period_s": 0.0}, "period_s"), ({"period_s": math.nan}, "period_s"),
                      ({"period_s": 0.01, "follow": 0.0}, "follow"), ({"period_s": 0.01, "follow": 1.5}, "follow")):
        with pytest.raises(ConfigError) as e:
            SampleClock(**kw)
        assert e.value.field == field


# --------------------------------------------------------------------- the SE(2) functions --
def test_integrate_twist_exact_midpoint_euler():
    twist = Twist2D(1.0, 0.0, 1.0)
    p = integrate_twist(Pose2D(), twist, math.pi / 2)          # a quarter circle of radius 1
    assert pose_error(p, Pose2D(1.0, 1.0, math.pi / 2)) < 1e-15
    e = integrate_twist(Pose2D(), twist, math.pi / 2, "euler")
    m = integrate_twist(Pose2D(), twist, math.pi / 2, "midpoint")
    assert pose_error(e, Pose2D(math.pi / 2, 0.0, math.pi / 2)) < 1e-15
    c = math.pi / 2 / math.sqrt(2)
    assert pose_error(m, Pose2D(c, c, math.pi / 2)) < 1e-15
    with pytest.raises(InputError, match="method"):
        integrate_twist(Pose2D(), twist, 1.0, "rk4")         # type: ignore[arg-type]
    with pytest.raises(InputError):
        integrate_twist(Pose2D(), twist, float("inf"))


@pytest.mark.parametrize("w", [0.0, 1e-12, 1e-6, 0.99e-3, 1.01e-3, 0.1])
def test_small_yaw_rates_are_smooth(w):
    """The series branch of sin(w)/w and (1 - cos w)/w matches the direct one around its switch."""
    p = se2_exp(0.7, -0.3, w)
    a = float(np.sinc(w / math.pi))                         # sin(w)/w, no cancellation
    b = 2.0 * math.sin(w / 2) ** 2 / w if w else 0.0        # (1 - cos w)/w, no cancellation
    assert p.x_m == pytest.approx(a * 0.7 + b * 0.3, abs=2e-16)
    assert p.y_m == pytest.approx(b * 0.7 - a * 0.3, abs=2e-16)
    assert p.yaw_rad == w


@HYP
@given(v=st.lists(st.floats(-3, 3), min_size=3, max_size=3), dt1=st.floats(0.0, 2.0), dt2=st.floats(0.0, 2.0),
       pose=st.lists(st.floats(-10, 10), min_size=3, max_size=3))
def test_exact_integration_is_a_flow(v, dt1, dt2, pose):
    """Integrating dt1 then dt2 equals integrating dt1 + dt2; log inverts exp."""
    start, twist = Pose2D(*pose), Twist2D(*v)
    two = integrate_twist(integrate_twist(start, twist, dt1), twist, dt2)
    one = integrate_twist(start, twist, dt1 + dt2)
    assert pose_error(one, two) < 1e-11
    back = integrate_twist(one, twist, -(dt1 + dt2))
    assert pose_error(back, Pose2D(start.x_m, start.y_m, wrap_angle(start.yaw_rad))) < 1e-10
    d = np.array(v) * 0.5
    if abs(d[2]) < 3.0:
        np.testing.assert_allclose(se2_log(se2_exp(*d)), d, atol=1e-12)


def test_pose_algebra():
    a, b = Pose2D(1.0, 2.0, 0.3), Pose2D(-0.5, 0.2, -1.2)
    np.testing.assert_allclose(a.compose(b).matrix(), a.matrix() @ b.matrix(), atol=1e-15)
    np.testing.assert_allclose(a.inverse().matrix(), np.linalg.inv(a.matrix()), atol=1e-15)
    T = a.matrix4()
    np.testing.assert_allclose(T[[0, 1, 3]][:, [0, 1, 3]], a.matrix(), atol=1e-15)
    assert Pose2D.from_array(a.as_array()) == a and Twist2D.from_array([1, 2, 3]) == Twist2D(1.0, 2.0, 3.0)
    with pytest.raises(InputError):
        Pose2D(float("nan"), 0.0, 0.0)
