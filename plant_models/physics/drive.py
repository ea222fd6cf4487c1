"""Wheel drive dynamics: the motor controller's velocity loop, per wheel, at the wheel shaft.

Model (robot.toml [base.drive]): the loop tracks the target speed as a first-order system with
time constant tau, its acceleration limited to a_max (the drive's torque limit); the loop's
integral action compensates a load torque, so the load shows in the current, not in the speed
(until the torque limit). Over a step of dt with a constant target w_t:

    unsaturated: w(t+dt) = w_t + (w - w_t) * exp(-dt / tau)      (exact)
    saturated:   w(t+dt) = w + sign(w_t - w) * a_max * dt          (exact, stops at w_t)

The step is exact when the whole step is in one regime; the regime is chosen from the step's
mean acceleration, so the error of a regime switch inside a step is second order in dt.
Current: I = (J * dw/dt + load) / (Kt * gear_ratio), J the inertia reflected to the wheel.

:class:`DriveModel` is the interface an FMU plant also implements (``plant_models.fmu``).
"""

from __future__ import annotations

import math
from typing import Protocol

from ammr.firmware_spec.robot import DriveSpec, EncoderSpec

__all__ = ["DriveModel", "NativeDrive", "drive_step"]


class DriveModel(Protocol):
    """Four wheel drives stepped together. Speeds in rad/s at the wheel, loads in N*m."""

    n: int

    def step(self, dt_s: float, target_rad_s: list[float], load_nm: list[float]) -> None: ...

    @property
    def speed_rad_s(self) -> list[float]: ...

    @property
    def current_a(self) -> list[float]: ...

    def reset(self) -> None: ...


def drive_step(w: float, w_target: float, dt_s: float, tau_s: float, a_max: float) -> float:
    """One exact step of the velocity loop (see the module docstring); returns the new speed."""
    w_exp = w_target + (w - w_target) * math.exp(-dt_s / tau_s)
    if abs(w_exp - w) <= a_max * dt_s:
        return w_exp
    step = a_max * dt_s
    if w_target > w:
        return min(w + step, w_target)
    return max(w - step, w_target)


class NativeDrive:
    """The drives as Python code (the default)."""

    def __init__(self, drive: DriveSpec, encoder: EncoderSpec, n: int = 4) -> None:
        self.n = n
        self.tau_s = drive.time_constant_s
        self.a_max = drive.max_accel_rad_s2
        self.inertia = drive.inertia_kg_m2
        self.nm_per_a = drive.torque_constant_nm_a * encoder.gear_ratio
        self.reset()

    def reset(self) -> None:
        self._w = [0.0] * self.n
        self._i = [0.0] * self.n
        self._dt = math.nan
        self._decay = 0.0

    def step(self, dt_s: float, target_rad_s: list[float], load_nm: list[float]) -> None:
        # drive_step inlined, with exp(-dt/tau) cached per dt: the same float operations in the
        # same order (bit-identical results), at a third of the cost; this runs 4000 times per
        # simulated second.
        if dt_s != self._dt:
            self._dt, self._decay = dt_s, math.exp(-dt_s / self.tau_s)
        decay = self._decay
        step = self.a_max * dt_s
        w, cur = self._w, self._i
        J, k = self.inertia, self.nm_per_a
        for i in range(self.n):
            w0 = w[i]
            wt = target_rad_s[i]
            w1 = wt + (w0 - wt) * decay
            if abs(w1 - w0) > step:
                w1 = min(w0 + step, wt) if wt > w0 else max(w0 - step, wt)
            w[i] = w1
            cur[i] = (J * (w1 - w0) / dt_s + load_nm[i]) / k if dt_s > 0 else load_nm[i] / k

    @property
    def speed_rad_s(self) -> list[float]:
        return self._w

    @property
    def current_a(self) -> list[float]:
        return self._i
