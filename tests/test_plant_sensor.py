"""The sensor board: IMU model, dose-rate detector and radiation field, frames and their timing.

Statistical checks use honest bounds: a mean of N samples is compared with its expectation
within 4 standard deviations of that mean (false-failure rate ~6e-5 per check), and every random
stream is seeded, so a run is reproducible.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ammr.errors import ConfigError
from ammr.firmware_spec import default_spec, load_spec, resource_text
from ammr.plant_models.firmware.sensor import SensorBoard, select_range
from ammr.kinematics.planar import Twist2D
from ammr.plant_models.physics.imu import ImuNoise, angular_rate_body, specific_force_body
from ammr.plant_models.physics.radiation import (
    DoseDetector,
    PointSource,
    RadiationField,
    parse_field,
)
from ammr.plant_models.plant import RobotPlant, load_field
from ammr.runtime.lockstep import LockstepRunner
from ammr.plant_models.scripted_host import ScriptedHost
from ammr.protocol.messages import (
    DoseRange,
    DoseRate,
    DoseStatus,
    Heartbeat,
    ImuAccel,
    ImuGyro,
    NodeState,
    TargetNode,
)

SPEC = default_spec()
IMU = SPEC.robot.imu
G = IMU.gravity_m_s2
BOOT_S = SPEC.nodes["sensor"].boot_time_s
IMU_PERIOD_S = SPEC.frame("ImuGyro").period_s
DOSE_PERIOD_S = SPEC.frame("DoseRate").period_s
ACCEL_LSB = SPEC.frame("ImuAccel").signal("accel_x_m_s2").scale
GYRO_LSB = SPEC.frame("ImuGyro").signal("gyro_z_rad_s").scale
RATE_MAX = SPEC.frame("DoseRate").signal("dose_rate_usv_h").maximum


def quiet_spec(imu_xyz_m=None, sensitivity=None):
    """The default spec with an ideal IMU (no noise, no bias), optionally moved / re-calibrated."""
    imu = replace(IMU, gyro_noise_density_rad_s_rthz=0.0, gyro_bias_sigma_rad_s=0.0,
                  accel_noise_density_m_s2_rthz=0.0, accel_bias_sigma_m_s2=0.0)
    if imu_xyz_m is not None:
        imu = replace(imu, xyz_m=imu_xyz_m)
    dose = SPEC.robot.dose if sensitivity is None else replace(SPEC.robot.dose, sensitivity_cps_per_usv_h=sensitivity)
    return replace(SPEC, robot=replace(SPEC.robot, imu=imu, dose=dose))


class Rig:
    """The whole plant and a scripted host in lockstep; the host logs what it receives."""

    def __init__(self, spec=SPEC, *, seed=0, field=None, twist: Twist2D | None = None, host=True):
        self.plant = RobotPlant(spec, seed=seed, field=field)
        self.sensor: SensorBoard = self.plant.sensor
        eps = [*self.plant.nodes]
        self.host = None
        if host:
            wheels = None
            if twist is not None:
                w = [float(x) for x in self.plant.world.kinematics.inverse(twist)]
                wheels = lambda t: tuple(w)
            self.host = ScriptedHost(spec, wheels=wheels, keep_log=True)
            eps.insert(0, self.host)
        self.runner = LockstepRunner(spec, eps, advance=self.plant.advance)
        self.tapped: list[tuple[str, object]] = []
        self.runner.taps.append(lambda sender, fr: self.tapped.append((sender, fr)) if sender == "sensor" else None)

    def run_until(self, t_s):
        self.runner.run_until(t_s)

    def enable_all(self):
        self.host.enable()

    def rx(self, cls, t_from=0.0):
        return [(t, m) for t, m in self.host.rx_log if m.__class__ is cls and t >= t_from]


# -- IMU: the model ------------------------------------------------------------------------------

def test_specific_force_matches_world_frame_double_derivative():
    """f_B = R^T d2/dt2 (p + R r) - g, with p and psi arbitrary smooth functions of time: the model
    (body-frame terms dv + w x v + alpha x r + w x (w x r)) against finite differences of the
    world-frame position of the IMU point."""
    r = (0.31, -0.17, 0.12)

    def p(t):
        return np.array([0.7 * t + 0.2 * t * t, 0.4 * math.sin(1.3 * t), 0.0])

    def psi(t):
        return 0.5 * t + 0.35 * t * t - 0.1 * t ** 3

    def rot(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def imu_point(t):
        return p(t) + rot(psi(t)) @ np.array(r)

    def v_body(t, h=1e-5):
        return rot(psi(t)).T @ ((p(t + h) - p(t - h)) / (2 * h))

    h = 1e-4
    for t in (0.0, 0.37, 1.1, 2.5):
        acc_w = (imu_point(t + h) - 2 * imu_point(t) + imu_point(t - h)) / (h * h)
        ref = rot(psi(t)).T @ acc_w + np.array([0.0, 0.0, G])
        v = v_body(t)
        dv = (v_body(t + h) - v_body(t - h)) / (2 * h)          # d/dt of the body components
        wz = (psi(t + h) - psi(t - h)) / (2 * h)
        alpha = (psi(t + h) - 2 * psi(t) + psi(t - h)) / (h * h)
        f = specific_force_body(v[0], v[1], wz, dv[0], dv[1], alpha, r, G)
        assert np.allclose(f, ref, atol=2e-5), (t, f, ref)
    assert angular_rate_body(0.7) == (0.0, 0.0, 0.7)


def test_imu_at_rest_reads_plus_g_within_noise():
    rig = Rig(seed=3)
    rig.run_until(BOOT_S + 3.05)
    acc = np.array([[m.accel_x_m_s2, m.accel_y_m_s2, m.accel_z_m_s2] for _, m in rig.rx(ImuAccel)])
    gyr = np.array([[m.gyro_x_rad_s, m.gyro_y_rad_s, m.gyro_z_rad_s] for _, m in rig.rx(ImuGyro)])
    n = len(acc)
    assert n == len(gyr) >= 300
    noise = rig.sensor.noise
    sa, sg = noise.accel_sigma_m_s2, noise.gyro_sigma_rad_s
    # Around the truth: (0, 0, +g) and zero rate, within the turn-on bias and the noise of the mean.
    tol_a = 4 * math.sqrt(IMU.accel_bias_sigma_m_s2 ** 2 + sa ** 2 / n) + ACCEL_LSB
    tol_g = 4 * math.sqrt(IMU.gyro_bias_sigma_rad_s ** 2 + sg ** 2 / n) + GYRO_LSB
    assert np.all(np.abs(acc.mean(axis=0) - [0.0, 0.0, G]) < tol_a)
    assert np.all(np.abs(gyr.mean(axis=0)) < tol_g)
    # Given this boot's bias, the mean is within 4 sigma of the mean (+ rounding to the LSB).
    assert np.all(np.abs(acc.mean(axis=0) - ([0.0, 0.0, G] + np.array(noise.accel_bias_m_s2))) < 4 * sa / math.sqrt(n) + ACCEL_LSB)
    assert np.all(np.abs(gyr.mean(axis=0) - noise.gyro_bias_rad_s) < 4 * sg / math.sqrt(n) + GYRO_LSB)
    # The white noise has the spec's density * sqrt(bandwidth) (the std of a std: sigma/sqrt(2n)).
    assert sa == pytest.approx(IMU.accel_noise_density_m_s2_rthz * math.sqrt(IMU.bandwidth_hz))
    for axis in range(3):
        assert acc[:, axis].std() == pytest.approx(sa, rel=6 / math.sqrt(2 * n))
        assert math.sqrt(gyr[:, axis].var() - GYRO_LSB ** 2 / 12) == pytest.approx(sg, rel=6 / math.sqrt(2 * n) + 0.05)


def test_imu_on_constant_twist_arc_matches_world_path():
    """Noise-free IMU with a lever arm; the plant drives a constant twist (forward, sideways and
    turning). Reference: the world's own integrated path of the IMU point, differentiated twice
    numerically and rotated into base_link."""
    r = (0.25, -0.15, 0.12)
    twist = Twist2D(0.8, 0.3, 0.9)
    rig = Rig(quiet_spec(imu_xyz_m=r), twist=twist)
    rig.run_until(0.35)
    rig.enable_all()
    rig.run_until(3.0)
    t_from = rig.runner.t_s
    rig.run_until(4.0)
    gyro = [m for _, m in rig.rx(ImuGyro, t_from)]
    accel = [m for _, m in rig.rx(ImuAccel, t_from)]
    assert len(accel) >= 99
    world = rig.plant.world
    b = world.base
    assert b.wz_rad_s == pytest.approx(twist.wz_rad_s, abs=2e-3)   # the wheel command's resolution
    for m in gyro:
        assert (m.gyro_x_rad_s, m.gyro_y_rad_s) == (0.0, 0.0)
        assert m.gyro_z_rad_s == pytest.approx(b.wz_rad_s, abs=GYRO_LSB / 2 + 1e-9)
    # Independent formulation: step the world on and differentiate the IMU point's positions.
    h = 0.01
    pts, yaws = [], []
    t0 = world.t_s
    for k in range(3):
        world.advance(t0 + k * h)
        pts.append(np.array(world.sensor_position_m(r)[:2]))
        yaws.append(world.base.yaw_rad)
    acc_w = (pts[2] - 2 * pts[1] + pts[0]) / (h * h)
    c, s = math.cos(yaws[1]), math.sin(yaws[1])
    ref = (c * acc_w[0] + s * acc_w[1], -s * acc_w[0] + c * acc_w[1], G)
    # The numerical second difference is exact to ~v w^3 h^2 / 12 (1e-5 m/s^2 here).
    assert abs(ref[0]) > 0.3 and abs(ref[1]) > 0.3   # the rotating-frame and lever terms matter here
    for m in accel:
        assert (m.accel_x_m_s2, m.accel_y_m_s2, m.accel_z_m_s2) == pytest.approx(ref, abs=ACCEL_LSB / 2 + 1e-4)


def test_imu_noise_seeded_and_new_bias_per_boot():
    a, b = ImuNoise(IMU, np.random.default_rng(7)), ImuNoise(IMU, np.random.default_rng(7))
    a.new_bias(), b.new_bias()
    assert [a.gyro(0, 0, 0.1) for _ in range(500)] == [b.gyro(0, 0, 0.1) for _ in range(500)]
    bias = a.accel_bias_m_s2
    a.new_bias()
    assert a.accel_bias_m_s2 != bias


# -- IMU: frames and timing ----------------------------------------------------------------------

def test_imu_frames_at_spec_rate_with_shared_wrapping_counter():
    rig = Rig()
    rig.run_until(BOOT_S + 0.3)
    rig.sensor.sample_counter = 65534   # near the wrap of the 16-bit counter
    rig.run_until(BOOT_S + 2.0)
    gyro, accel = rig.rx(ImuGyro), rig.rx(ImuAccel)
    assert gyro[0][0] >= BOOT_S                                # nothing before the board is operational
    assert gyro[0][0] < BOOT_S + IMU_PERIOD_S + 0.001
    jitter = SPEC.frame("ImuGyro").jitter_s
    for series in (gyro, accel):
        dts = np.diff([t for t, _ in series])
        assert np.all(np.abs(dts - IMU_PERIOD_S) <= jitter)
        assert abs(np.mean(dts) - IMU_PERIOD_S) < 1e-5
    assert len(gyro) == len(accel) == pytest.approx(2.0 / IMU_PERIOD_S, abs=1)
    # One sample feeds both frames: the counters pair up, count by one and wrap at 2^16.
    counters = [m.sample_counter for _, m in gyro]
    assert counters == [m.sample_counter for _, m in accel]
    counters = counters[counters.index(65534):]
    steps = [(b - a) % 65536 for a, b in zip(counters, counters[1:])]
    assert set(steps) == {1}
    i = counters.index(65535)
    assert counters[i + 1] == 0


def test_sensor_auto_enables_and_stops_publishing_while_disabled():
    rig = Rig()
    rig.run_until(BOOT_S + 0.05)
    assert rig.sensor.state == NodeState.OPERATIONAL            # [nodes.sensor] auto_enable, no host request
    rig.run_until(1.0)
    rig.host.disable(TargetNode.SENSOR)
    rig.run_until(1.02)
    assert rig.sensor.state == NodeState.PRE_OPERATIONAL
    n = len(rig.rx(ImuGyro))
    rig.run_until(2.0)
    assert len(rig.rx(ImuGyro)) == n and not rig.rx(DoseRate, 1.02)
    hb = [m for _, m in rig.rx(Heartbeat, 1.5) if m.node == SPEC.nodes["sensor"].node_id]
    assert hb and all(m.node_state == NodeState.PRE_OPERATIONAL for m in hb)   # heartbeat goes on
    last_counter = rig.rx(ImuGyro)[-1][1].sample_counter
    rig.host.enable(TargetNode.SENSOR)
    rig.run_until(2.6)
    again = rig.rx(ImuGyro, 2.0)
    assert again and again[0][1].sample_counter == last_counter + 1
    first_dose = rig.rx(DoseRate, 2.0)[0][0]
    assert 2.0 + DOSE_PERIOD_S <= first_dose < 2.0 + DOSE_PERIOD_S + 0.002  # a fresh full window
    # A reset (brown-out) restarts the counter and the warm-up.
    rig.sensor.reset(rig.runner.t_s)
    t_reset = rig.runner.t_s
    rig.run_until(t_reset + BOOT_S + 0.6)
    after = rig.rx(ImuGyro, t_reset)
    assert after[0][1].sample_counter == 0
    assert rig.rx(DoseRate, t_reset)[0][1].dose_status == DoseStatus.WARMING_UP


# -- dose rate: field and detector ----------------------------------------------------------------

def test_field_inverse_square_with_background_and_clamp():
    f = RadiationField(0.2, (PointSource("a", (1.0, 2.0, 0.5), 10.0), PointSource("b", (-3.0, 0.0, 0.0), 4.0)),
                       min_distance_m=0.25)
    # (3, 2, 0): 2^2 + 0.5^2 = 4.25 m^2 from a, 6^2 + 2^2 = 40 m^2 from b.
    assert f.dose_rate_usv_h(3.0, 2.0, 0.0) == pytest.approx(0.2 + 10.0 / 4.25 + 4.0 / 40.0)
    # Doubling the distance along a ray quarters a source's share.
    near = f.dose_rate_usv_h(1.0, 2.0, 1.5) - 0.2 - 4.0 / (16 + 4 + 2.25)
    far = f.dose_rate_usv_h(1.0, 2.0, 2.5) - 0.2 - 4.0 / (16 + 4 + 6.25)
    assert near == pytest.approx(10.0) and far == pytest.approx(10.0 / 4)
    # Inside min_distance_m the inverse square is held at its value there.
    at = f.dose_rate_usv_h(1.0, 2.0, 0.5)
    assert at == pytest.approx(0.2 + 10.0 / 0.25 ** 2 + 4.0 / (16.0 + 4.0 + 0.25))
    assert f.dose_rate_usv_h(1.0, 2.1, 0.5) == pytest.approx(at, rel=1e-3)
    assert RadiationField(0.3).dose_rate_usv_h(5.0, -2.0, 1.0) == 0.3
    with pytest.raises(ConfigError):
        RadiationField(-0.1)


def test_detector_poisson_mean_and_variance():
    k, rate, window = 50.0, 3.0, 0.5
    det = DoseDetector(k, np.random.default_rng(11))
    det.start(0.0, rate)
    counts = []
    for i in range(1, 2001):
        det.sample(i * window - 0.25, rate)
        n, w, mean = det.read(i * window, rate)
        assert w == pytest.approx(window) and mean == pytest.approx(rate)
        counts.append(n)
    lam, n_win = k * rate * window, len(counts)
    assert abs(np.mean(counts) - lam) < 4 * math.sqrt(lam / n_win)
    # Var of a sample variance of Poisson(lam): (lam + 2 lam^2 (n/(n-1))) / n ~ (lam + 2 lam^2) / n.
    assert abs(np.var(counts, ddof=1) - lam) < 4 * math.sqrt((lam + 2 * lam * lam) / n_win)


def test_dose_near_source_higher_and_inverse_square_on_average():
    """The robot at rest; one source 1 m or 2 m ahead of the detector: the mean reading over many
    windows equals background + S/d^2 within 4 sigma of the mean (Poisson)."""
    dx, dy, dz = SPEC.robot.dose.xyz_m
    k = SPEC.robot.dose.sensitivity_cps_per_usv_h
    strength, bg = 8.0, 0.1
    means = {}
    for d in (1.0, 2.0):
        field = RadiationField(bg, (PointSource("s", (dx + d, dy, dz), strength),))
        rig = Rig(field=field, host=False, seed=5)
        rig.run_until(BOOT_S + 40 * DOSE_PERIOD_S + 0.01)
        windows = list(rig.sensor.windows)
        assert len(windows) == 40
        true = bg + strength / d ** 2
        assert all(w.mean_true_usv_h == pytest.approx(true) for w in windows)
        readings = [w.reading.dose_rate_usv_h for w in windows]
        assert readings == [pytest.approx(w.counts / (k * DOSE_PERIOD_S), abs=1e-9) for w in windows]
        sigma_mean = math.sqrt(true / (k * DOSE_PERIOD_S) / len(readings))
        assert abs(np.mean(readings) - true) < 4 * sigma_mean
        means[d] = np.mean(readings)
    assert means[1.0] > 3 * means[2.0]


def test_dose_integrates_the_true_rate_along_the_path():
    """Driving past a source: each window's true mean equals the rate sampled at every physics
    step along the detector's path, and the counts follow Poisson of that integral."""
    spec = quiet_spec()
    dx, dy, dz = spec.robot.dose.xyz_m
    field = RadiationField(0.1, (PointSource("drum", (2.0, 0.35, dz), 10.0),))
    rig = Rig(spec, field=field, twist=Twist2D(1.0, 0.0, 0.0))
    world = rig.plant.world
    fine: list[tuple[float, float]] = []

    class Probe:   # a world component: the true rate at the detector at every physics step
        def step(self, t_s, dt_s):
            x, y, z = world.sensor_position_m((dx, dy, dz))
            fine.append((t_s, field.dose_rate_usv_h(x, y, z)))

    world.add(Probe())
    rig.run_until(0.35)
    rig.enable_all()
    rig.run_until(4.6)
    windows = [w for w in rig.sensor.windows if w.t_start_s >= BOOT_S]
    assert len(windows) >= 7
    ts = np.array([t for t, _ in fine])
    hs = np.array([h for _, h in fine])
    for w in windows:
        sel = (ts >= w.t_start_s - 1e-9) & (ts <= w.t_end_s + 1e-9)
        ref = np.trapezoid(hs[sel], ts[sel]) / (ts[sel][-1] - ts[sel][0])
        assert w.mean_true_usv_h == pytest.approx(ref, rel=2e-3)
    # A clear rise near the source: the true peak is ~ S / 0.35^2 = 82 uSv/h (4.7 at the start).
    assert max(w.mean_true_usv_h for w in windows) > 10 * windows[0].mean_true_usv_h
    k = spec.robot.dose.sensitivity_cps_per_usv_h
    lam = sum(k * w.mean_true_usv_h * (w.t_end_s - w.t_start_s) for w in windows)
    assert abs(sum(w.counts for w in windows) - lam) < 4 * math.sqrt(lam)
    peak = max(windows, key=lambda w: w.mean_true_usv_h)
    assert peak.reading.dose_rate_usv_h > 8 * windows[0].reading.dose_rate_usv_h


def test_dose_timing_warmup_then_ok():
    rig = Rig()
    rig.run_until(BOOT_S + 6 * DOSE_PERIOD_S + 0.01)
    dose = rig.rx(DoseRate)
    assert len(dose) == 6
    times = [t for t, _ in dose]
    assert BOOT_S + DOSE_PERIOD_S <= times[0] < BOOT_S + DOSE_PERIOD_S + 0.002
    jitter = SPEC.frame("DoseRate").jitter_s
    assert np.all(np.abs(np.diff(times) - DOSE_PERIOD_S) <= jitter)
    for t, m in dose:
        assert m.integration_time_s == pytest.approx(DOSE_PERIOD_S)
        window_start = t - DOSE_PERIOD_S
        expected = DoseStatus.WARMING_UP if window_start < SPEC.dose.warmup_s - 1e-3 else DoseStatus.OK
        assert m.dose_status == expected, (t, m)
    assert [m.dose_status for _, m in dose].count(DoseStatus.WARMING_UP) == 3   # windows from 0.5, 1.0, 1.5 s


def test_select_range_hysteresis():
    up, down = SPEC.dose.range_up_usv_h, SPEC.dose.range_down_usv_h    # (10, 1000), (8, 800)
    seq = [1, 9.9, 10.5, 9, 8.5, 7.9, 9.5, 1500, 900, 810, 790, 2, 5000, 0.0]
    got, r = [], 0
    for v in seq:
        r = select_range(v, r, up, down)
        got.append(r)
    assert got == [0, 0, 1, 1, 1, 0, 0, 2, 2, 2, 1, 0, 2, 0]


def test_dose_range_switching_and_overrange_on_the_board():
    spec = quiet_spec(sensitivity=5000.0)   # 2500 counts per uSv/h per window: the noise is far below the bands
    rig = Rig(spec, host=False, field=RadiationField(1.0))
    t = BOOT_S + SPEC.dose.warmup_s + 0.01
    rig.run_until(t)
    got = []
    for level in (1.0, 12.0, 9.0, 5.0, 9.0, 1200.0, 900.0, 700.0, 2.0e5, 1.0):
        rig.sensor.field = RadiationField(level)
        t += 3 * DOSE_PERIOD_S
        rig.run_until(t)
        got.append((level, rig.sensor.last_dose))
    ranges = [m.dose_range for _, m in got]
    assert ranges == [DoseRange.LOW, DoseRange.MEDIUM, DoseRange.MEDIUM, DoseRange.LOW, DoseRange.LOW,
                      DoseRange.HIGH, DoseRange.HIGH, DoseRange.MEDIUM, DoseRange.HIGH, DoseRange.LOW]
    for level, m in got:
        if level > SPEC.dose.overrange_usv_h:
            assert m.dose_status == DoseStatus.OVERRANGE and m.dose_rate_usv_h == RATE_MAX
        else:
            assert m.dose_status == DoseStatus.OK
            assert m.dose_rate_usv_h == pytest.approx(level, rel=5 * math.sqrt(1 / (level * 2500)))
    rig.sensor.detector_fault = True
    rig.run_until(t + 2 * DOSE_PERIOD_S)
    assert rig.sensor.last_dose.dose_status == DoseStatus.FAULT and rig.sensor.last_dose.dose_rate_usv_h == 0.0


# -- determinism -------------------------------------------------------------------------------

def _sensor_stream(seed):
    rig = Rig(seed=seed, host=False)
    rig.run_until(2.5)
    return [(fr.arbitration_id, fr.data, fr.timestamp_s) for _, fr in rig.tapped]


def test_same_seed_same_sensor_frames_byte_for_byte():
    a, b = _sensor_stream(21), _sensor_stream(21)
    assert len(a) > 200 and a == b
    assert _sensor_stream(22) != a


# -- configuration ------------------------------------------------------------------------------

def test_default_field_loads_and_shows_a_rise_on_the_demo_leg():
    f = load_field()
    assert f.sources and f.background_usv_h > 0
    start = f.dose_rate_usv_h(*SPEC.robot.dose.xyz_m)
    along = max(f.dose_rate_usv_h(x / 10, 0.0, SPEC.robot.dose.xyz_m[2]) for x in range(30))
    assert along > 5 * start


def _write(tmp_path, text, name="field.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


GOOD = """schema = "ammr-radiation-field/1"
background_usv_h = 0.1
min_distance_m = 0.1
[[sources]]
xyz_m = [1.0, 0.0, 0.0]
dose_rate_at_1m_usv_h = 5.0
[[sources]]
name = "b"
xyz_m = [2.0, 1.0, 0.0]
dose_rate_at_1m_usv_h = 3.0
"""


@pytest.mark.parametrize("old, new, key", [
    ('schema = "ammr-radiation-field/1"', 'schema = "ammr-radiation-field/9"', "schema"),
    ("background_usv_h = 0.1\n", "", "background_usv_h"),
    ("background_usv_h = 0.1", "background_usv_h = -1.0", "background_usv_h"),
    ("min_distance_m = 0.1", "min_distance_m = 0", "min_distance_m"),
    ("dose_rate_at_1m_usv_h = 3.0", "dose_rate_at_1m_usv_h = -3.0", "sources[1].dose_rate_at_1m_usv_h"),
    ("xyz_m = [2.0, 1.0, 0.0]", "xyz_m = [2.0, 1.0]", "sources[1].xyz_m"),
    ('name = "b"', 'name = "b"\nstrength = 2', "sources[1].strength"),
    ("min_distance_m = 0.1", 'min_distance_m = 0.1\nbackgound = 1', "backgound"),
])
def test_field_toml_errors_name_the_key(tmp_path, old, new, key):
    assert load_field(_write(tmp_path, GOOD)).sources[1].name == "b"
    path = _write(tmp_path, GOOD.replace(old, new))
    with pytest.raises(ConfigError) as exc:
        load_field(path)
    assert exc.value.field == key
    assert str(path) in str(exc.value) and key in str(exc.value)


def test_field_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_field(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_field(_write(tmp_path, "schema = \n"))
    assert parse_field({"schema": "ammr-radiation-field/1", "background_usv_h": 0.0, "min_distance_m": 0.1},
                       "<t>").sources == ()
    plant = RobotPlant(field=_write(tmp_path, GOOD))   # RobotPlant(field=path) passes it to the board
    assert plant.sensor.field.source.endswith("field.toml")


@pytest.mark.parametrize("file, old, new, key", [
    ("behaviour.toml", "range_down_usv_h = [8.0, 800.0]", "range_down_usv_h = [12.0, 800.0]",
     "sensors.dose.range_down_usv_h"),
    ("behaviour.toml", "range_up_usv_h = [10.0, 1000.0]", "range_up_usv_h = [10.0]", "sensors.dose.range_up_usv_h"),
    ("behaviour.toml", "warmup_s = 2.0", "warmup_s = -1.0", "sensors.dose.warmup_s"),
    ("robot.toml", "sensitivity_cps_per_usv_h = 50.0", "sensitivity_cps_per_usv_h = 0.0",
     "sensors.dose.sensitivity_cps_per_usv_h"),
    ("robot.toml", "gyro_noise_density_rad_s_rthz = 2.4e-4", "gyro_noise_density_rad_s_rthz = -2.4e-4",
     "sensors.imu.gyro_noise_density_rad_s_rthz"),
    ("robot.toml", "gravity_m_s2 = 9.80665", "gravity_m_s2 = \"g\"", "sensors.imu.gravity_m_s2"),
])
def test_sensor_spec_errors_name_file_and_key(tmp_path, file, old, new, key):
    text = resource_text(file)
    assert old in text
    path = _write(tmp_path, text.replace(old, new), file)
    with pytest.raises(ConfigError) as exc:
        load_spec(**{file.split(".")[0]: path})
    assert exc.value.field == key and str(path) in str(exc.value)
