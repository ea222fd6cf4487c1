"""The robot's ground truth, advanced in simulated time: wheels, base pose, battery, and the
components the boards add (arm joints ...).

:class:`World` steps its components on a fixed grid of ``dt_max_s`` up to the times the runner
asks for (``advance(t_s)``); nothing here reads a clock. The base's true pose is the
exact SE(2) integral of the body twist that the true wheel speeds imply (the least-squares fit of
the mecanum kinematics, which is the rigid motion when the wheels agree), so it is the ground
truth the HIL odometry tests compare against. Optional wheel slip makes the ground move less than
the wheels turn: each wheel's ground speed is ``(1 - slip_i) * w_i`` with ``slip_i`` drawn once
(seeded) per slip episode; the encoders still count wheel rotation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from ammr.errors import InputError
from ammr.firmware_spec.robot import RobotSpec
from ammr.kinematics.mecanum import MecanumKinematics
from ammr.kinematics.planar import Pose2D, Twist2D, wrap_angle
from ammr.plant_models.physics.drive import DriveModel, NativeDrive

__all__ = ["World", "WheelSet", "BaseBody", "Component"]


class Component(Protocol):
    """Anything with state that evolves in time; ``step`` covers [t_s - dt_s, t_s]."""

    def step(self, t_s: float, dt_s: float) -> None: ...


class WheelSet:
    """Four wheels: the drive's setpoints (slew-limited by the board), true speeds and angles,
    and the encoders that count them.

    The wheel board sets ``target_rad_s`` and ``slew_rad_s2`` (its command slew limit, or the
    stop deceleration); the drive loop follows the slewed ``setpoint_rad_s``.
    """

    def __init__(self, robot: RobotSpec, drive: DriveModel | None, counter_modulus: int,
                 rng: np.random.Generator) -> None:
        self.drive: DriveModel = drive if drive is not None else NativeDrive(robot.drive, robot.encoder)
        self.rad_per_count = robot.encoder.rad_per_count
        self.counter_modulus = counter_modulus
        self.rng = rng
        self.target_rad_s = [0.0] * 4
        self.setpoint_rad_s = [0.0] * 4
        self.slew_rad_s2 = 1.0
        self.load_nm = [0.0] * 4
        self.angle_rad = [0.0] * 4
        self.encoder_noise_counts = 0.0   # std dev of the count jitter (0 = ideal quantiser)
        self.stuck: list[bool] = [False] * 4
        self._prev = (0.0, 0.0, 0.0, 0.0)   # speeds at the start of the last step
        self._stuck_counts: list[int] = [0] * 4

    @property
    def speed_rad_s(self) -> list[float]:
        return self.drive.speed_rad_s

    @property
    def current_a(self) -> list[float]:
        return self.drive.current_a

    def step(self, t_s: float, dt_s: float) -> None:
        sp, tgt = self.setpoint_rad_s, self.target_rad_s
        lim = self.slew_rad_s2 * dt_s
        for i in range(4):
            d = tgt[i] - sp[i]
            sp[i] = tgt[i] if -lim <= d <= lim else sp[i] + (lim if d > 0 else -lim)
        w = self.drive.speed_rad_s
        w0, w1, w2, w3 = w
        self.drive.step(dt_s, sp, self.load_nm)
        w = self.drive.speed_rad_s
        ang = self.angle_rad
        h = 0.5 * dt_s  # trapezoid: exact for a linear ramp within the step
        ang[0] += (w0 + w[0]) * h
        ang[1] += (w1 + w[1]) * h
        ang[2] += (w2 + w[2]) * h
        ang[3] += (w3 + w[3]) * h
        self._prev = (w0, w1, w2, w3)

    def counts(self) -> list[int]:
        """The raw, wrapping encoder counters as the board latches them now."""
        out = []
        for i, a in enumerate(self.angle_rad):
            if self.stuck[i]:
                out.append(self._stuck_counts[i])
                continue
            c = math.floor(a / self.rad_per_count)
            if self.encoder_noise_counts:
                c += int(round(self.rng.normal(0.0, self.encoder_noise_counts)))
            c %= self.counter_modulus
            self._stuck_counts[i] = c
            out.append(c)
        return out


class BaseBody:
    """The base's true motion in ``odom`` (plain floats: this is stepped at 1 kHz).

    ``x_m, y_m, yaw_rad``: pose of ``base_link``; ``vx_m_s, vy_m_s, wz_rad_s``: body twist;
    ``ax_m_s2, ay_m_s2``: d/dt of the body-frame velocity components; ``alpha_rad_s2``: yaw
    acceleration; ``distance_m``: path length driven.
    """

    __slots__ = ("x_m", "y_m", "yaw_rad", "vx_m_s", "vy_m_s", "wz_rad_s", "ax_m_s2", "ay_m_s2", "alpha_rad_s2",
                 "distance_m")

    def __init__(self) -> None:
        self.x_m = self.y_m = self.yaw_rad = 0.0
        self.vx_m_s = self.vy_m_s = self.wz_rad_s = 0.0
        self.ax_m_s2 = self.ay_m_s2 = self.alpha_rad_s2 = 0.0
        self.distance_m = 0.0

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x_m, self.y_m, self.yaw_rad)

    @property
    def twist(self) -> Twist2D:
        return Twist2D(self.vx_m_s, self.vy_m_s, self.wz_rad_s)


class World:
    """Ground truth of the whole robot. Components are stepped in the order they were added."""

    def __init__(self, robot: RobotSpec, *, counter_modulus: int, seed: int = 0, drive: DriveModel | None = None,
                 dt_max_s: float = 0.001, t0_s: float = 0.0) -> None:
        if not (dt_max_s > 0 and math.isfinite(dt_max_s)):
            raise InputError(f"dt_max_s = {dt_max_s!r} must be a positive number of seconds", field="dt_max_s",
                             value=dt_max_s)
        self.robot = robot
        self.t_s = t0_s
        self.t0_s = t0_s
        self._k = 0
        self.dt_max_s = dt_max_s
        self.seed = seed
        self._seeds = np.random.SeedSequence(seed)
        self.kinematics = MecanumKinematics(robot.base)
        self.wheels = WheelSet(robot, drive, counter_modulus, self.rng())
        self.base = BaseBody()
        self.slip = [0.0, 0.0, 0.0, 0.0]   # fraction of each wheel's rim speed lost to the ground
        self._fit = [[float(x) for x in row] for row in self.kinematics.fit_matrix]
        self._components: list[Component] = []
        self._observers: list[Callable[[float], None]] = []

    def rng(self) -> np.random.Generator:
        """A fresh, independent generator for a component (deterministic in the world's seed)."""
        return np.random.default_rng(self._seeds.spawn(1)[0])

    def add(self, component: Component) -> Component:
        self._components.append(component)
        return component

    def battery_voltage_v(self) -> float:
        b = self.robot.battery
        return b.nominal_v - b.internal_resistance_ohm * sum(abs(i) for i in self.wheels.current_a)

    def advance(self, t_s: float) -> None:
        """Integrate on the fixed grid ``t0 + k * dt_max_s`` up to the last grid point <= ``t_s``.

        Why a grid: the boards' control loops run at a fixed rate and latch their sensors on it,
        so the emulation does the same; it also keeps the cost at one step per ``dt_max_s``
        however densely frames arrive. ``t_s`` is the grid time the state belongs to.
        """
        dt = self.dt_max_s
        k_end = math.floor((t_s - self.t0_s) / dt + 1e-9)
        k = self._k
        while k < k_end:
            k += 1
            self._step(self.t0_s + k * dt, dt)
        self._k = k
        self.t_s = self.t0_s + k * dt

    def _step(self, t_s: float, dt_s: float) -> None:
        wheels = self.wheels
        wheels.step(t_s, dt_s)
        w0, w1 = wheels._prev, wheels.speed_rad_s
        s0, s1, s2, s3 = self.slip
        # Ground speed of each wheel, averaged over the step (the speeds ramp linearly within it).
        g0 = 0.5 * (w0[0] + w1[0]) * (1.0 - s0)
        g1 = 0.5 * (w0[1] + w1[1]) * (1.0 - s1)
        g2 = 0.5 * (w0[2] + w1[2]) * (1.0 - s2)
        g3 = 0.5 * (w0[3] + w1[3]) * (1.0 - s3)
        f0, f1, f2 = self._fit
        vx = f0[0] * g0 + f0[1] * g1 + f0[2] * g2 + f0[3] * g3
        vy = f1[0] * g0 + f1[1] * g1 + f1[2] * g2 + f1[3] * g3
        wz = f2[0] * g0 + f2[1] * g1 + f2[2] * g2 + f2[3] * g3
        b = self.base
        # Exact SE(2) step of the constant body twist over dt (see kinematics.planar).
        dth = wz * dt_s
        if abs(dth) < 1e-9:
            dxb, dyb = vx * dt_s, vy * dt_s
        else:
            s, c = math.sin(dth), math.cos(dth)
            dxb = (vx * s - vy * (1.0 - c)) * dt_s / dth
            dyb = (vx * (1.0 - c) + vy * s) * dt_s / dth
        cy, sy = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
        b.x_m += cy * dxb - sy * dyb
        b.y_m += sy * dxb + cy * dyb
        b.yaw_rad = wrap_angle(b.yaw_rad + dth)
        b.ax_m_s2 = (vx - b.vx_m_s) / dt_s
        b.ay_m_s2 = (vy - b.vy_m_s) / dt_s
        b.alpha_rad_s2 = (wz - b.wz_rad_s) / dt_s
        b.vx_m_s, b.vy_m_s, b.wz_rad_s = vx, vy, wz
        b.distance_m += math.hypot(dxb, dyb)
        for comp in self._components:
            comp.step(t_s, dt_s)

    def sensor_position_m(self, xyz_base_m: tuple[float, float, float]) -> tuple[float, float, float]:
        """Where a point fixed on the base (``base_link`` coordinates) is in ``odom``."""
        b = self.base
        c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
        x, y, z = xyz_base_m
        return (b.x_m + c * x - s * y, b.y_m + s * x + c * y, z)
