"""The IMU's measurement model: what a strapdown gyro and accelerometer on the base read.

Pure functions of the base's ground truth (:class:`~ammr.plant_models.physics.world.BaseBody`)
plus a small, seeded noise model. Plain floats throughout: this runs at the IMU rate for the
whole plant in lockstep.

Frames and symbols
------------------
``W`` is ``odom`` (z up, gravity ``g_W = (0, 0, -g)``), ``B`` is ``base_link``, with yaw ``psi``
and rotation ``R = Rz(psi)`` (``B`` to ``W``). The base moves on flat ground: body angular rate
``w = (0, 0, wz)``, angular acceleration ``alpha = (0, 0, az)``, body-frame velocity
``v = R^T dp/dt = (vx, vy, 0)`` and its component derivative ``dv = (ax, ay, 0)`` (what
``BaseBody.ax_m_s2, ay_m_s2`` hold: d/dt of the body-frame components, *not* the acceleration).
The IMU sits at the fixed lever arm ``r = (rx, ry, rz)`` in ``B``; its axes are ``B``'s.

Derivation
----------
Position of the IMU point: ``p_I = p + R r``. With ``dR/dt = R [w]x`` (``[w]x`` the cross-product
matrix) and ``r`` constant::

    dp_I/dt   = dp/dt + R (w x r)
    d2p_I/dt2 = d2p/dt2 + R (alpha x r + w x (w x r))

and, since ``dp/dt = R v``::

    d2p/dt2 = R (dv + w x v)

so the IMU point's acceleration, resolved in ``B``, is::

    a_B = R^T d2p_I/dt2 = dv + w x v + alpha x r + w x (w x r)

An accelerometer reads the specific force ``f = a - g``; in ``B`` on flat ground
``R^T g_W = (0, 0, -g)``, so ``f_B = a_B + (0, 0, g)`` (at rest: ``(0, 0, +g)``). Written out with
``w x v = (-wz vy, wz vx, 0)``, ``alpha x r = (-az ry, az rx, 0)``,
``w x (w x r) = (-wz^2 rx, -wz^2 ry, 0)``::

    f_x = ax - wz vy - az ry - wz^2 rx
    f_y = ay + wz vx + az rx - wz^2 ry
    f_z = g

(``rz`` drops out on flat ground.) The gyro reads the body angular rate ``(0, 0, wz)``.
``tests/test_plant_sensor.py`` checks ``f_B`` against an independent formulation: the IMU
point's world position differentiated twice numerically and rotated into ``B``.

Noise (robot.toml [sensors.imu]): per axis, a turn-on bias ``b ~ N(0, bias_sigma)`` drawn at
every boot, plus white noise of std dev ``noise_density * sqrt(bandwidth_hz)`` per sample.
"""

from __future__ import annotations

import math

import numpy as np

from ammr.firmware_spec.robot import ImuSpec

__all__ = ["angular_rate_body", "specific_force_body", "ImuNoise"]


def angular_rate_body(wz_rad_s: float) -> tuple[float, float, float]:
    """The body angular rate in ``base_link`` (rad/s) of a base moving on flat ground."""
    return (0.0, 0.0, wz_rad_s)


def specific_force_body(vx_m_s: float, vy_m_s: float, wz_rad_s: float, ax_m_s2: float, ay_m_s2: float,
                        alpha_rad_s2: float, r_m: tuple[float, float, float],
                        gravity_m_s2: float) -> tuple[float, float, float]:
    """Specific force (m/s^2) in ``base_link`` at the point ``r_m`` (``base_link``) of the base.

    ``vx, vy, wz``: body twist; ``ax, ay``: d/dt of the body-frame velocity components;
    ``alpha``: yaw acceleration. ``f = dv + w x v + alpha x r + w x (w x r) - g`` (module docstring).
    """
    rx, ry, _ = r_m
    w2 = wz_rad_s * wz_rad_s
    return (ax_m_s2 - wz_rad_s * vy_m_s - alpha_rad_s2 * ry - w2 * rx,
            ay_m_s2 + wz_rad_s * vx_m_s + alpha_rad_s2 * rx - w2 * ry,
            gravity_m_s2)


class ImuNoise:
    """Seeded bias + white noise for the six IMU axes.

    Standard normals are drawn from ``rng`` in blocks and handed out as plain floats (a numpy call
    per value would cost more than the rest of the IMU sample). ``new_bias()`` draws the turn-on
    biases (called at every boot); ``gyro``/``accel`` return the measured triple.
    """

    BLOCK = 1200  # normals per refill (a multiple of 3): 2 s of samples at 100 Hz, 6 axes

    def __init__(self, spec: ImuSpec, rng: np.random.Generator) -> None:
        self.rng = rng
        root_bw = math.sqrt(spec.bandwidth_hz)
        self.gyro_sigma_rad_s = spec.gyro_noise_density_rad_s_rthz * root_bw
        self.accel_sigma_m_s2 = spec.accel_noise_density_m_s2_rthz * root_bw
        self.gyro_bias_sigma_rad_s = spec.gyro_bias_sigma_rad_s
        self.accel_bias_sigma_m_s2 = spec.accel_bias_sigma_m_s2
        self._buf: list[float] = []
        self._i = 0
        self.gyro_bias_rad_s = (0.0, 0.0, 0.0)
        self.accel_bias_m_s2 = (0.0, 0.0, 0.0)

    def _normals3(self) -> tuple[float, float, float]:
        i = self._i
        if i + 3 > len(self._buf):
            self._buf = self.rng.standard_normal(self.BLOCK).tolist()
            i = 0
        self._i = i + 3
        b = self._buf
        return b[i], b[i + 1], b[i + 2]

    def new_bias(self) -> None:
        """Draw the turn-on biases (a board reboot gives new ones)."""
        n = self._normals3()
        s = self.gyro_bias_sigma_rad_s
        self.gyro_bias_rad_s = (s * n[0], s * n[1], s * n[2])
        n = self._normals3()
        s = self.accel_bias_sigma_m_s2
        self.accel_bias_m_s2 = (s * n[0], s * n[1], s * n[2])

    def gyro(self, wx: float, wy: float, wz: float) -> tuple[float, float, float]:
        n0, n1, n2 = self._normals3()
        s = self.gyro_sigma_rad_s
        b = self.gyro_bias_rad_s
        return wx + b[0] + s * n0, wy + b[1] + s * n1, wz + b[2] + s * n2

    def accel(self, fx: float, fy: float, fz: float) -> tuple[float, float, float]:
        n0, n1, n2 = self._normals3()
        s = self.accel_sigma_m_s2
        b = self.accel_bias_m_s2
        return fx + b[0] + s * n0, fy + b[1] + s * n1, fz + b[2] + s * n2
