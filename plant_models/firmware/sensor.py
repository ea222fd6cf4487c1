"""The sensor board: a 6-axis IMU and a counting dose-rate detector, read by one STM32.

Behaviour, each from the spec:
- Node (``behaviour.toml [nodes.sensor]``): boots in ``boot_time_s`` and, with ``auto_enable``,
  goes OPERATIONAL by itself; no commands of its own (ModeRequest, FaultClear, EStop and the
  host heartbeat monitor come from :class:`FirmwareNode`). The measurement frames are sent while
  OPERATIONAL (as a CANopen node sends its PDOs); in PRE_OPERATIONAL (disabled, or after host
  heartbeat loss, ``[reactions.heartbeat_lost]``) only the heartbeat goes out, and a new enable
  restarts the sampling and a fresh counting window. An e-stop does not stop the sensors.
- IMU (``[frames.ImuGyro]``, ``[frames.ImuAccel]`` period_s, one sampling loop for both): each
  sample reads the body angular rate and the specific force at the IMU's position
  (``robot.toml [sensors.imu]``, model in :mod:`~ammr.plant_models.physics.imu`) with a turn-on
  bias drawn at every boot and white noise, and sends ImuGyro then ImuAccel with one shared
  ``sample_counter`` (+1 per sample, wraps at the signal's width; restarts at boot).
- Dose rate (``[frames.DoseRate]`` period_s = the counting window; ``[sensors.dose]`` in both
  files): the detector counts Poisson pulses of the true rate integrated along its path (sampled
  by the IMU loop and at both ends of the window, :class:`~ammr.plant_models.physics.radiation.DoseDetector`);
  the reading is ``counts / (sensitivity * T)`` quantised to the signal; ``dose_range`` follows
  the reading with hysteresis (``range_up_usv_h`` / ``range_down_usv_h``); ``dose_status`` is
  OVERRANGE above ``overrange_usv_h`` (value pegged at the signal maximum, range high), else
  WARMING_UP for windows that start within ``warmup_s`` of boot, else OK.
- Fault-injection hook ``detector_fault``: a dead detector reads 0 with status FAULT.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from ammr.errors import ConfigError
from ammr.firmware_spec.spec import SignalSpec, Spec
from ammr.plant_models.firmware.base import FirmwareNode, NodeState, PeriodicTask
from ammr.plant_models.physics.imu import ImuNoise, specific_force_body
from ammr.plant_models.physics.radiation import DoseDetector, RadiationField
from ammr.plant_models.physics.world import World
from ammr.protocol.messages import DoseRange, DoseRate, DoseStatus, ImuAccel, ImuGyro

__all__ = ["SensorBoard", "DoseWindow", "select_range"]

S = NodeState

# Firmware timer phase of the IMU loop after enable (real board timers are not aligned with the
# other boards'; this keeps the IMU frames off the wheel board's 10 ms slots).
_IMU_PHASE_S = 0.0047


def select_range(rate_usv_h: float, current: int, up_usv_h: tuple[float, ...], down_usv_h: tuple[float, ...]) -> int:
    """Autoranging with hysteresis: from range ``current``, go up while the reading is above the
    current range's switch-up point, down while it is below the switch-down point of the range
    under it (``down[i] < up[i]``, so it never oscillates). Returns the range index."""
    r = current
    while r < len(up_usv_h) and rate_usv_h > up_usv_h[r]:
        r += 1
    while r > 0 and rate_usv_h < down_usv_h[r - 1]:
        r -= 1
    return r


@dataclass(frozen=True, slots=True)
class DoseWindow:
    """One counting window as the board saw it (for tests and diagnostics)."""

    t_start_s: float
    t_end_s: float
    counts: int
    mean_true_usv_h: float   # ground truth: the true rate averaged along the path over the window
    reading: DoseRate


def _quantiser(sig: SignalSpec):
    lo, hi, scale = sig.minimum, sig.maximum, sig.scale
    digits = max(0, math.ceil(-math.log10(scale)) + 1)  # drops the float noise of raw * scale

    def q(v: float) -> float:
        # Round to the signal's resolution, then saturate (the value a real ADC/firmware would send).
        v = round(round(v / scale) * scale, digits)
        return lo if v < lo else hi if v > hi else v

    return q


class SensorBoard(FirmwareNode):
    """``field``: the :class:`RadiationField` the detector sees (the plant loads it: :func:`ammr.plant_models.plant.load_field`)."""

    def __init__(self, spec: Spec, world: World, *, field: RadiationField,
                 t0_s: float = 0.0) -> None:
        self.world = world
        if not isinstance(field, RadiationField):
            # (a board loads no files: the plant, or whoever builds the board, reads the field)
            raise ConfigError(f"SensorBoard: field = {field!r} must be a RadiationField (load it with ammr.plant_models.plant.load_field)",
                              field="field", value=field)
        self.field = field
        imu = spec.robot.imu
        gyro, accel = spec.frame("ImuGyro"), spec.frame("ImuAccel")
        if gyro.period_s != accel.period_s or gyro.period_s <= 0:
            raise ConfigError(f"{spec.sources['behaviour']}: frames.ImuAccel.period_s = {accel.period_s!r} must equal "
                              f"frames.ImuGyro.period_s = {gyro.period_s!r} (> 0): one IMU sample feeds both frames",
                              field="frames.ImuAccel.period_s", value=accel.period_s)
        self.imu_period_s = gyro.period_s
        dose = spec.frame("DoseRate")
        if dose.period_s <= 0:
            raise ConfigError(f"{spec.sources['behaviour']}: frames.DoseRate.period_s = {dose.period_s!r} must be > 0 "
                              "(it is the counting window)", field="frames.DoseRate.period_s", value=dose.period_s)
        self.window_s = dose.period_s
        self.dose_behaviour = spec.dose
        self._imu_r = imu.xyz_m
        self._g = imu.gravity_m_s2
        self._dose_xyz = spec.robot.dose.xyz_m
        # The IMU's full scale is the signals' range (one range for the three axes of each frame);
        # the codec rounds to the signal resolution.
        gsig = [gyro.signal(n) for n in ("gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s")]
        asig = [accel.signal(n) for n in ("accel_x_m_s2", "accel_y_m_s2", "accel_z_m_s2")]
        self._gyro_fs = (max(s.minimum for s in gsig), min(s.maximum for s in gsig))
        self._accel_fs = (max(s.minimum for s in asig), min(s.maximum for s in asig))
        self._counter_modulus = 1 << gyro.signal("sample_counter").length
        rate_sig = dose.signal("dose_rate_usv_h")
        self._q_rate = _quantiser(rate_sig)
        self._rate_max = rate_sig.maximum
        self._q_time = _quantiser(dose.signal("integration_time_s"))
        self._top_range = max(DoseRange)
        if len(spec.dose.range_up_usv_h) != len(DoseRange) - 1:
            raise ConfigError(f"sensors.dose.range_up_usv_h needs {len(DoseRange) - 1} entries for the ranges "
                              f"{', '.join(r.name.lower() for r in DoseRange)}", field="sensors.dose.range_up_usv_h",
                              value=spec.dose.range_up_usv_h)
        # Seeded generators (spawned once: a reboot continues the streams, it does not replay them).
        self.noise = ImuNoise(imu, world.rng())
        self.detector = DoseDetector(spec.robot.dose.sensitivity_cps_per_usv_h, world.rng())
        self.detector_fault = False  # fault-injection hook
        # The last counting windows (since construction, across reboots), bounded for long runs.
        self.windows: deque[DoseWindow] = deque(maxlen=4096)
        super().__init__(spec, "sensor", t0_s=t0_s)

    # -- lifecycle ------------------------------------------------------------------------------
    def on_boot(self, t_s: float) -> None:
        self.sample_counter = 0
        self.noise.new_bias()
        self.dose_range = DoseRange.LOW
        self.last_dose: DoseRate | None = None
        # Registered at boot, run while OPERATIONAL (see on_state_change).
        self._imu_task = self.add_task(PeriodicTask("ImuGyro+ImuAccel", self.imu_period_s, self._imu_sample), t_s)
        self._dose_task = self.add_task(PeriodicTask("DoseRate", self.window_s, self._dose_reading), t_s)
        self._imu_task.enabled = self._dose_task.enabled = False

    def on_state_change(self, old, new, t_s: float) -> None:
        if new == S.OPERATIONAL:
            self._imu_task.restart(t_s + _IMU_PHASE_S)
            self._dose_task.restart(t_s + self.window_s)   # the first reading after one full window
            self.detector.start(t_s, self._dose_rate_now())
            self._imu_task.enabled = self._dose_task.enabled = True
        elif old == S.OPERATIONAL:
            self._imu_task.enabled = self._dose_task.enabled = False

    # -- measurements ---------------------------------------------------------------------------
    def _dose_rate_now(self) -> float:
        """The true dose rate at the detector now (the world is at the runner's time)."""
        b = self.world.base
        c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
        x, y, z = self._dose_xyz
        return self.field.dose_rate_usv_h(b.x_m + c * x - s * y, b.y_m + s * x + c * y, z)

    def _imu_sample(self, t_s: float) -> list:
        b = self.world.base
        wz = b.wz_rad_s
        fx, fy, fz = specific_force_body(b.vx_m_s, b.vy_m_s, wz, b.ax_m_s2, b.ay_m_s2, b.alpha_rad_s2,
                                         self._imu_r, self._g)
        gx, gy, gz = self.noise.gyro(0.0, 0.0, wz)
        ax, ay, az = self.noise.accel(fx, fy, fz)
        lo, hi = self._gyro_fs   # saturate at full scale (the codec rounds to the resolution)
        gx = lo if gx < lo else hi if gx > hi else gx
        gy = lo if gy < lo else hi if gy > hi else gy
        gz = lo if gz < lo else hi if gz > hi else gz
        lo, hi = self._accel_fs
        ax = lo if ax < lo else hi if ax > hi else ax
        ay = lo if ay < lo else hi if ay > hi else ay
        az = lo if az < lo else hi if az > hi else az
        n = self.sample_counter
        self.sample_counter = (n + 1) % self._counter_modulus
        # The same loop samples the detector's true rate for the counting window's integral.
        self.detector.sample(t_s, self._dose_rate_now())
        return [self.frame(ImuGyro(gx, gy, gz, n), t_s), self.frame(ImuAccel(ax, ay, az, n), t_s)]

    def _dose_reading(self, t_s: float) -> list:
        t_start = self.detector.window_start_s
        counts, window_s, mean_true = self.detector.read(t_s, self._dose_rate_now())
        b = self.dose_behaviour
        if self.detector_fault:
            value, status = 0.0, DoseStatus.FAULT
        else:
            k = self.detector.sensitivity_cps_per_usv_h
            value = counts / (k * window_s) if window_s > 0 else 0.0
            if value > b.overrange_usv_h:
                # [sensors.dose] overrange_usv_h: off-scale, the value pegged at the signal maximum.
                value, status = self._rate_max, DoseStatus.OVERRANGE
                self.dose_range = self._top_range
            else:
                self.dose_range = DoseRange(select_range(value, self.dose_range, b.range_up_usv_h, b.range_down_usv_h))
                status = DoseStatus.WARMING_UP if t_start < self.boot_t_s + b.warmup_s else DoseStatus.OK
        msg = DoseRate(self._q_rate(value), self.dose_range, status, self._q_time(window_s))
        self.last_dose = msg
        self.windows.append(DoseWindow(t_start, t_s, counts, mean_true, msg))
        return [self.frame(msg, t_s)]
