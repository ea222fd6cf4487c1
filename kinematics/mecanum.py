"""Mecanum base kinematics (paper sec. 3.2, eqs 1-5), built from ``firmware_spec`` geometry.

Wheel numbering is the paper's (``robot.toml`` ``base.wheel_order``): 1 front-left, 2 front-right,
3 rear-right, 4 rear-left, at ``(x_i, y_i) = (+l1, +l2), (+l1, -l2), (-l1, -l2), (-l1, +l2)`` in
``base_link`` (x forward, y left). Roller convention (eq. 1, 45-degree rollers, ``roller_sign``
``s = [-1, +1, -1, +1]``): the contact point of wheel i moves at ``(vx - wz*y_i, vy + wz*x_i)``
(eq. 2) and only its component along the roller axis direction ``(1, s_i)`` is driven by the
wheel, so the rim speed is::

    r * w_i = vx + s_i * vy + (s_i * x_i - y_i) * wz          (inverse kinematics, eqs 1-2)

which for the default layout is ``r*w = [vx - vy - L*wz, vx + vy + L*wz, vx - vy + L*wz,
vx + vy - L*wz]`` with ``L = l1 + l2``. Positive ``w_i`` drives the robot forward on every wheel.

Forward kinematics is the least-squares inverse of that 4x3 map (the paper's eq. 3 with the
``1/(l1 + l2)`` it drops from the third row restored)::

    [vx, vy, wz] = r/4 * [[ 1,  1,  1,  1],
                          [-1,  1, -1,  1],
                          [-1/L, 1/L, 1/L, -1/L]] @ w

Four wheel speeds carry one number more than a rigid twist. The rest is the **slip residual**::

    slip_m_s = r * n . w,     n = [1, 1, -1, -1] / 2   (unit; default layout)

the component of the rim speeds that no rigid planar motion produces (front pair against rear
pair), in m/s of rim speed. The least-squares residual vector is ``slip_m_s * n`` and its norm
is ``|slip_m_s|``. It is 0 for rolling without slip; wheel slip, a stalled or mis-scaled wheel
or encoder shows up in it. For any other layout ``n`` is the unit left null vector of the map,
signed so that its first non-zero entry is positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ammr.errors import ConfigError
from ammr.firmware_spec.robot import MecanumGeometry
from ammr.kinematics._checks import check_matrix_stack, check_vector
from ammr.kinematics.planar import Twist2D

__all__ = ["MecanumKinematics", "WheelFit"]


@dataclass(frozen=True, slots=True)
class WheelFit:
    """Forward kinematics of one set of wheel speeds.

    ``twist``: the least-squares body twist of ``base_link``. ``slip_residual_m_s``: the
    non-rigid component of the rim speeds (m/s, see the module docstring). ``residual_rim_m_s``:
    the least-squares residual per wheel, ``r*w - r*w_fit`` (m/s), wheel order as configured.
    """

    twist: Twist2D
    slip_residual_m_s: float
    residual_rim_m_s: tuple[float, float, float, float]


class MecanumKinematics:
    """Twist <-> wheel speeds for a four-wheel mecanum base.

    ``MecanumKinematics(geometry)`` or ``MecanumKinematics.from_spec(robot.base)`` (a
    :class:`~ammr.firmware_spec.robot.RobotSpec` is accepted too). Immutable.
    """

    __slots__ = ("geometry", "wheel_radius_m", "wheel_names", "wheel_xy_m", "roller_sign",
                 "rim_matrix", "wheel_matrix", "fit_matrix", "slip_vector", "_fit_rim", "_n_rim")

    def __init__(self, geometry: MecanumGeometry) -> None:
        g = geometry
        for name in ("wheel_radius_m", "l1_m", "l2_m"):
            v = getattr(g, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"base.{name} = {v!r}: must be a finite number > 0", field=f"base.{name}", value=v)
        signs = tuple(int(s) for s in g.roller_sign)
        if len(signs) != 4 or any(s not in (-1, 1) for s in signs):
            raise ConfigError(f"base.roller_sign = {list(g.roller_sign)}: must be four entries, each -1 or +1",
                              field="base.roller_sign", value=list(g.roller_sign))
        xy = tuple((float(x), float(y)) for x, y in g.wheel_xy_m)
        rim = np.array([[1.0, s, s * x - y] for s, (x, y) in zip(signs, xy)])  # (4, 3): m/s per (m/s, m/s, rad/s)
        u, sv, _ = np.linalg.svd(rim)
        if sv[2] < 1e-9 * sv[0]:
            raise ConfigError(
                f"base.roller_sign = {list(signs)} with wheel_order {list(g.wheel_order)}: the wheel speeds "
                "do not determine the twist (the 4x3 wheel map has rank < 3); mecanum bases need rollers "
                "in an X or O pattern", field="base.roller_sign", value=list(signs))
        n = u[:, 3].copy()
        first = next(i for i in range(4) if abs(n[i]) > 1e-12)
        if n[first] < 0:
            n = -n
        n[np.abs(n) < 1e-15] = 0.0
        r = float(g.wheel_radius_m)
        self.geometry = g
        self.wheel_radius_m = r
        self.wheel_names: tuple[str, ...] = tuple(g.wheel_order)
        self.wheel_xy_m = xy
        self.roller_sign = signs
        self.rim_matrix = rim
        #: (4, 3): wheel speeds (rad/s) = wheel_matrix @ [vx_m_s, vy_m_s, wz_rad_s]
        self.wheel_matrix = rim / r
        fit_rim = np.linalg.pinv(rim)  # (3, 4): twist per rim speed (m/s)
        #: (3, 4): least-squares [vx_m_s, vy_m_s, wz_rad_s] = fit_matrix @ wheel speeds (rad/s)
        self.fit_matrix = fit_rim * r
        #: (4,): unit left null vector; slip_residual_m_s = wheel_radius_m * slip_vector @ w
        self.slip_vector = n
        self._fit_rim = fit_rim
        self._n_rim = n * r
        for a in (self.rim_matrix, self.wheel_matrix, self.fit_matrix, self.slip_vector):
            a.setflags(write=False)

    @classmethod
    def from_spec(cls, spec) -> "MecanumKinematics":
        """From ``robot.base`` (a :class:`MecanumGeometry`) or a whole ``RobotSpec``."""
        return cls(spec.base if hasattr(spec, "base") else spec)

    def __repr__(self) -> str:
        g = self.geometry
        return f"MecanumKinematics(r={g.wheel_radius_m} m, l1={g.l1_m} m, l2={g.l2_m} m)"

    # -- single ---------------------------------------------------------------------------------
    def inverse(self, twist: Twist2D) -> np.ndarray:
        """Inverse kinematics (eqs 1-2): the body twist (a :class:`Twist2D` or
        ``[vx_m_s, vy_m_s, wz_rad_s]``) -> wheel speeds (rad/s), shape (4,)."""
        if isinstance(twist, Twist2D):
            v = np.array([twist.vx_m_s, twist.vy_m_s, twist.wz_rad_s])
        else:
            v = check_vector(twist, 3, "twist")
        return self.wheel_matrix @ v

    def forward(self, wheel_speeds_rad_s) -> WheelFit:
        """Forward kinematics (eq. 3 corrected): wheel speeds (rad/s, shape (4,)) -> the
        least-squares body twist and the slip residual."""
        w = check_vector(wheel_speeds_rad_s, 4, "wheel_speeds_rad_s")
        v = self.fit_matrix @ w
        rim = self.wheel_radius_m * w
        res = rim - self.rim_matrix @ v
        return WheelFit(Twist2D(float(v[0]), float(v[1]), float(v[2])), float(self._n_rim @ w),
                        tuple(float(x) for x in res))  # type: ignore[arg-type]

    def displacement(self, wheel_delta_rad) -> tuple[float, float, float, float]:
        """Wheel angle increments (rad, shape (4,)) -> the least-squares body displacement
        integral ``(dx_m, dy_m, dyaw_rad)`` and the slip distance ``slip_m`` (rim metres).

        Exact for the integral of any motion whose twist is constant in the body frame over the
        increment (the map is linear and time-invariant)."""
        d = np.asarray(wheel_delta_rad, dtype=float)
        v = self.fit_matrix @ d
        return float(v[0]), float(v[1]), float(v[2]), float(self._n_rim @ d)

    # -- batched --------------------------------------------------------------------------------
    def inverse_batch(self, twists) -> np.ndarray:
        """(N, 3) body twists ``[vx_m_s, vy_m_s, wz_rad_s]`` -> (N, 4) wheel speeds (rad/s)."""
        t = check_matrix_stack(twists, (3,), "twists")
        return t @ self.wheel_matrix.T

    def forward_batch(self, wheel_speeds_rad_s) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) wheel speeds (rad/s) -> ((N, 3) twists, (N,) slip residuals in m/s)."""
        w = check_matrix_stack(wheel_speeds_rad_s, (4,), "wheel_speeds_rad_s")
        return w @ self.fit_matrix.T, w @ self._n_rim
