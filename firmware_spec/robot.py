"""The robot file (``robot.toml``): mecanum base and arm geometry, as typed, checked data."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ammr.firmware_spec._fields import Table

__all__ = ["WHEEL_NAMES", "WHEEL_TOKENS", "Pose3", "MecanumGeometry", "EncoderSpec", "DriveSpec", "BatterySpec", "ThermalSpec", "DHRow", "ServoSpec", "ArmSpec",
           "ImuSpec", "DoseSensorSpec", "RobotSpec", "parse_robot"]

WHEEL_NAMES = ("front_left", "front_right", "rear_right", "rear_left")
#: The token that names a wheel in the DBC's signal names (speed_fl_rad_s, count_rl, ...): wheels
#: are bound to signals by these names, never by position (``Spec.wheel_fields``).
WHEEL_TOKENS = {"front_left": "fl", "front_right": "fr", "rear_right": "rr", "rear_left": "rl"}


@dataclass(frozen=True, slots=True)
class Pose3:
    """A rigid transform given as translation ``xyz_m`` and URDF roll-pitch-yaw ``rpy_rad``.

    ``matrix()`` is the 4x4 homogeneous transform R = Rz(yaw) @ Ry(pitch) @ Rx(roll).
    """

    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        roll, pitch, yaw = self.rpy_rad
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
        T[:3, 3] = self.xyz_m
        return T


@dataclass(frozen=True, slots=True)
class MecanumGeometry:
    """Base geometry in the paper's symbols (sec. 3.2).

    Wheel i (paper order 1 FL, 2 FR, 3 RR, 4 RL) sits at (x_i, y_i) = (+-l1, +-l2); its rim speed
    is ``r*w_i = vx + roller_sign[i]*vy + (roller_sign[i]*x_i - y_i)*wz``. ``wheel_order`` numbers
    the wheels for the kinematics and the plant (and ``roller_sign`` follows it); on the bus each
    wheel is the signal its name says (``speed_fl_rad_s`` ...), whatever the order.
    """

    wheel_radius_m: float
    l1_m: float
    l2_m: float
    wheel_order: tuple[str, str, str, str]
    roller_sign: tuple[int, int, int, int]

    @property
    def wheel_xy_m(self) -> tuple[tuple[float, float], ...]:
        """Wheel contact positions in base_link, in ``wheel_order``."""
        where = {"front_left": (self.l1_m, self.l2_m), "front_right": (self.l1_m, -self.l2_m),
                 "rear_right": (-self.l1_m, -self.l2_m), "rear_left": (-self.l1_m, self.l2_m)}
        return tuple(where[name] for name in self.wheel_order)


@dataclass(frozen=True, slots=True)
class EncoderSpec:
    counts_per_motor_rev: int
    gear_ratio: float

    @property
    def counts_per_wheel_rev(self) -> float:
        return self.counts_per_motor_rev * self.gear_ratio

    @property
    def rad_per_count(self) -> float:
        """Wheel angle per encoder count."""
        return 2.0 * math.pi / self.counts_per_wheel_rev


@dataclass(frozen=True, slots=True)
class DriveSpec:
    time_constant_s: float
    max_accel_rad_s2: float
    inertia_kg_m2: float
    torque_constant_nm_a: float
    rated_current_a: float
    overcurrent_a: float
    overcurrent_time_s: float


@dataclass(frozen=True, slots=True)
class BatterySpec:
    nominal_v: float
    internal_resistance_ohm: float
    undervoltage_v: float


@dataclass(frozen=True, slots=True)
class DHRow:
    """One row of the paper's Table 1: theta_i = q_i + theta_offset_rad, then d, a, alpha."""

    joint: int
    theta_offset_rad: float
    d_m: float
    a_m: float
    alpha_rad: float


@dataclass(frozen=True, slots=True)
class ServoSpec:
    bandwidth_rad_s: float
    following_error_max_rad: float
    torque_per_current_nm_a: tuple[float, ...]
    inertia_kg_m2: tuple[float, ...]
    friction_nm: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class ThermalSpec:
    ambient_c: float
    rise_c_per_a2: float


@dataclass(frozen=True, slots=True)
class ArmSpec:
    model: str
    dh: tuple[DHRow, ...]
    position_min_rad: tuple[float, ...]
    position_max_rad: tuple[float, ...]
    mount: Pose3      # T_base_link_arm_base
    tool: Pose3       # T_flange_tool
    servo: ServoSpec

    @property
    def n_joints(self) -> int:
        return len(self.dh)


@dataclass(frozen=True, slots=True)
class ImuSpec:
    """robot.toml [sensors.imu]: a 6-axis IMU mounted at ``xyz_m`` with its axes along base_link.

    White-noise std per sample = noise density * sqrt(``bandwidth_hz``); the turn-on biases are
    drawn per axis at every boot with the given std devs.
    """

    xyz_m: tuple[float, float, float]
    gravity_m_s2: float
    bandwidth_hz: float
    gyro_noise_density_rad_s_rthz: float
    gyro_bias_sigma_rad_s: float
    accel_noise_density_m_s2_rthz: float
    accel_bias_sigma_m_s2: float


@dataclass(frozen=True, slots=True)
class DoseSensorSpec:
    """robot.toml [sensors.dose]: the dose-rate detector's effective centre and its sensitivity."""

    xyz_m: tuple[float, float, float]
    sensitivity_cps_per_usv_h: float


@dataclass(frozen=True, slots=True)
class RobotSpec:
    name: str
    base: MecanumGeometry
    encoder: EncoderSpec
    drive: DriveSpec
    battery: BatterySpec
    arm: ArmSpec
    imu: ImuSpec
    dose: DoseSensorSpec
    thermal: ThermalSpec
    source: str

    @property
    def imu_xyz_m(self) -> tuple[float, float, float]:
        return self.imu.xyz_m

    @property
    def dose_xyz_m(self) -> tuple[float, float, float]:
        return self.dose.xyz_m


def _pose(t: Table) -> Pose3:
    t.unknown_keys(["xyz_m", "rpy_rad"])
    x, y, z = t.floats("xyz_m", 3, [0.0, 0.0, 0.0])
    roll, pitch, yaw = t.floats("rpy_rad", 3, [0.0, 0.0, 0.0])
    return Pose3((x, y, z), (roll, pitch, yaw))


def parse_robot(data: dict, source: str) -> RobotSpec:
    top = Table(data, source)
    schema = top.str("schema")
    if schema != "ammr-robot/1":
        raise top.error("schema", schema, "this version reads 'ammr-robot/1'")

    b = top.table("base")
    order = b.strs("wheel_order")
    if sorted(order) != sorted(WHEEL_NAMES):
        raise b.error("wheel_order", list(order), f"must name each of {', '.join(WHEEL_NAMES)} once")
    signs = b.raw("roller_sign")
    if not (isinstance(signs, list) and len(signs) == 4 and all(s in (-1, 1) and not isinstance(s, bool) for s in signs)):
        raise b.error("roller_sign", signs, "must be four entries, each -1 or +1")
    base = MecanumGeometry(
        wheel_radius_m=b.float("wheel_radius_m", positive=True),
        l1_m=b.float("l1_m", positive=True),
        l2_m=b.float("l2_m", positive=True),
        wheel_order=order,  # type: ignore[arg-type]
        roller_sign=tuple(signs),
    )
    e = b.table("encoder")
    encoder = EncoderSpec(e.int("counts_per_motor_rev", min=1), e.float("gear_ratio", positive=True))
    d = b.table("drive")
    drive = DriveSpec(d.float("time_constant_s", positive=True), d.float("max_accel_rad_s2", positive=True),
                      d.float("inertia_kg_m2", positive=True), d.float("torque_constant_nm_a", positive=True),
                      d.float("rated_current_a", positive=True), d.float("overcurrent_a", positive=True),
                      d.float("overcurrent_time_s", positive=True))
    bt = b.table("battery")
    battery = BatterySpec(bt.float("nominal_v", positive=True), bt.float("internal_resistance_ohm", min=0.0),
                          bt.float("undervoltage_v", positive=True))

    a = top.table("arm")
    rows = []
    for i, r in enumerate(a.tables("dh")):
        r.unknown_keys(["joint", "theta_offset_deg", "d_m", "a_m", "alpha_deg"])
        joint = r.int("joint")
        if joint != i + 1:
            raise r.error("joint", joint, f"rows must be in joint order; expected {i + 1}")
        rows.append(DHRow(joint, math.radians(r.float("theta_offset_deg", 0.0)), r.float("d_m"),
                          r.float("a_m"), math.radians(r.float("alpha_deg"))))
    n = len(rows)
    if n == 0:
        raise a.error("dh", [], "needs at least one row")
    qmin = a.floats("position_min_rad", n)
    qmax = a.floats("position_max_rad", n)
    for j, (lo, hi) in enumerate(zip(qmin, qmax)):
        if not lo < hi:
            raise a.error("position_min_rad", list(qmin), f"joint {j + 1}: min {lo} must be < max {hi}")
    s = a.table("servo")
    servo = ServoSpec(s.float("bandwidth_rad_s", positive=True), s.float("following_error_max_rad", positive=True),
                      s.floats("torque_per_current_nm_a", n), s.floats("inertia_kg_m2", n), s.floats("friction_nm", n))
    for key, values in (("inertia_kg_m2", servo.inertia_kg_m2), ("friction_nm", servo.friction_nm)):
        if min(values) < 0:
            raise s.error(key, list(values), "must be >= 0 for every joint")
    th = top.table("thermal")
    thermal = ThermalSpec(th.float("ambient_c", min=-60.0, max=100.0), th.float("rise_c_per_a2", min=0.0))
    arm = ArmSpec(model=a.str("model", "custom"), dh=tuple(rows), position_min_rad=qmin, position_max_rad=qmax,
                  mount=_pose(a.table("mount", {})), tool=_pose(a.table("tool", {})), servo=servo)

    sensors = top.table("sensors")
    return RobotSpec(
        name=top.str("name", "robot"), base=base, encoder=encoder, drive=drive, battery=battery, arm=arm,
        imu=_imu(sensors.table("imu")), dose=_dose(sensors.table("dose")), thermal=thermal, source=source,
    )


def _imu(t: Table) -> ImuSpec:
    t.unknown_keys(["xyz_m", "gravity_m_s2", "bandwidth_hz", "gyro_noise_density_rad_s_rthz", "gyro_bias_sigma_rad_s",
                    "accel_noise_density_m_s2_rthz", "accel_bias_sigma_m_s2"])
    return ImuSpec(
        xyz_m=t.floats("xyz_m", 3),  # type: ignore[arg-type]
        gravity_m_s2=t.float("gravity_m_s2", positive=True), bandwidth_hz=t.float("bandwidth_hz", positive=True),
        gyro_noise_density_rad_s_rthz=t.float("gyro_noise_density_rad_s_rthz", min=0.0),
        gyro_bias_sigma_rad_s=t.float("gyro_bias_sigma_rad_s", min=0.0),
        accel_noise_density_m_s2_rthz=t.float("accel_noise_density_m_s2_rthz", min=0.0),
        accel_bias_sigma_m_s2=t.float("accel_bias_sigma_m_s2", min=0.0),
    )


def _dose(t: Table) -> DoseSensorSpec:
    t.unknown_keys(["xyz_m", "sensitivity_cps_per_usv_h"])
    return DoseSensorSpec(t.floats("xyz_m", 3), t.float("sensitivity_cps_per_usv_h", positive=True))  # type: ignore[arg-type]


def check_robot(robot: RobotSpec) -> list[str]:
    """Problems that are not type errors: geometry that cannot be right."""
    problems = []
    if robot.encoder.counts_per_wheel_rev < 16:
        problems.append(f"{robot.source}: base.encoder resolution {robot.encoder.counts_per_wheel_rev} counts/rev is too coarse")
    return problems
