"""Planar rigid motion: poses, body twists, the SE(2) exponential, and the body/world velocity maps.

Frames follow ROS REP-103/REP-105: the robot's ``base_link`` has x forward, y left, z up; yaw is
counter-clockwise about z. A :class:`Pose2D` is ``T_odom_base_link`` (where the base is in the
``odom`` frame); a :class:`Twist2D` holds the *body* twist of ``base_link`` (components along its
own axes) unless a function name says otherwise.

The exact pose update for a body twist held constant over ``dt`` is the SE(2) exponential of
``xi = twist * dt``::

    exp(vx, vy, w) = [ R(w)  V(w) [vx, vy]^T ]      V(w) = 1/w [ sin w   -(1 - cos w) ]
                     [ 0          1          ]                 [ 1-cos w    sin w     ]

i.e. the robot drives the circular arc of radius |v|/|w|; Euler and midpoint are the first- and
second-order approximations of it (paper eqs 4-5 give the velocity map these integrate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ammr.errors import InputError

__all__ = ["Twist2D", "Pose2D", "IntegrationMethod", "INTEGRATION_METHODS", "wrap_angle", "se2_exp",
           "se2_log", "integrate_twist", "step_pose", "twist_body_to_world", "twist_world_to_body"]

IntegrationMethod = Literal["exact", "midpoint", "euler"]
INTEGRATION_METHODS: tuple[str, ...] = ("exact", "midpoint", "euler")

_TWO_PI = 2.0 * math.pi
# Below this |angle| the series of sin(w)/w and (1 - cos w)/w are used; with terms up to w^4
# their truncation error is below w^6/5040 < 1e-21.
_SERIES_RAD = 1e-3


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` reduced to [-pi, pi] (IEEE remainder; exact, no drift)."""
    return math.remainder(angle_rad, _TWO_PI)


def _finite(cls_name: str, names: tuple[str, ...], values: tuple[float, ...]) -> None:
    for name, v in zip(names, values):
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise InputError(f"{cls_name}.{name} = {v!r}: must be a finite number", field=name, value=v)


@dataclass(frozen=True, slots=True)
class Twist2D:
    """A planar twist: linear velocity (m/s) along x and y, angular velocity (rad/s) about z.

    Unless a function says otherwise the components are along ``base_link``'s axes (body twist).
    """

    vx_m_s: float = 0.0
    vy_m_s: float = 0.0
    wz_rad_s: float = 0.0

    def __post_init__(self) -> None:
        _finite("Twist2D", ("vx_m_s", "vy_m_s", "wz_rad_s"), (self.vx_m_s, self.vy_m_s, self.wz_rad_s))

    def as_array(self) -> np.ndarray:
        """``[vx_m_s, vy_m_s, wz_rad_s]``, shape (3,)."""
        return np.array([self.vx_m_s, self.vy_m_s, self.wz_rad_s])

    @classmethod
    def from_array(cls, v) -> "Twist2D":
        """From a length-3 sequence ``[vx_m_s, vy_m_s, wz_rad_s]``."""
        a = np.asarray(v, dtype=float)
        if a.shape != (3,):
            raise InputError(f"twist has shape {a.shape}: must be (3,)", field="twist", value=a.tolist())
        return cls(float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose ``T_parent_child``: position (m) of the child in the parent and yaw (rad, CCW).

    For odometry the parent is ``odom`` and the child ``base_link``.
    """

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        _finite("Pose2D", ("x_m", "y_m", "yaw_rad"), (self.x_m, self.y_m, self.yaw_rad))

    def as_array(self) -> np.ndarray:
        """``[x_m, y_m, yaw_rad]``, shape (3,)."""
        return np.array([self.x_m, self.y_m, self.yaw_rad])

    @classmethod
    def from_array(cls, v) -> "Pose2D":
        a = np.asarray(v, dtype=float)
        if a.shape != (3,):
            raise InputError(f"pose has shape {a.shape}: must be (3,)", field="pose", value=a.tolist())
        return cls(float(a[0]), float(a[1]), float(a[2]))

    def matrix(self) -> np.ndarray:
        """The homogeneous SE(2) matrix, shape (3, 3)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([[c, -s, self.x_m], [s, c, self.y_m], [0.0, 0.0, 1.0]])

    def matrix4(self) -> np.ndarray:
        """The same pose as a 4x4 SE(3) transform in the z = 0 plane (e.g. ``T_odom_base_link``)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([[c, -s, 0.0, self.x_m], [s, c, 0.0, self.y_m], [0.0, 0.0, 1.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])

    def compose(self, other: "Pose2D") -> "Pose2D":
        """``self * other``: ``other`` is expressed in this pose's child frame. Yaw is wrapped."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return Pose2D(self.x_m + c * other.x_m - s * other.y_m, self.y_m + s * other.x_m + c * other.y_m,
                      wrap_angle(self.yaw_rad + other.yaw_rad))

    def inverse(self) -> "Pose2D":
        """``T_child_parent``."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return Pose2D(-c * self.x_m - s * self.y_m, s * self.x_m - c * self.y_m, wrap_angle(-self.yaw_rad))


def _v_coeffs(w: float) -> tuple[float, float]:
    """(sin w / w, (1 - cos w) / w), accurate for every w including 0."""
    if abs(w) < _SERIES_RAD:
        w2 = w * w
        return 1.0 - w2 / 6.0 + w2 * w2 / 120.0, w * (0.5 - w2 / 24.0 + w2 * w2 / 720.0)
    h = math.sin(0.5 * w)
    return math.sin(w) / w, 2.0 * h * h / w   # 1 - cos w = 2 sin^2(w/2): no cancellation


def se2_exp(dx_m: float, dy_m: float, dyaw_rad: float) -> Pose2D:
    """The relative pose reached by holding a body twist constant until its integral is
    ``(dx_m, dy_m, dyaw_rad)`` (the arc), as a :class:`Pose2D` in the start pose's frame."""
    a, b = _v_coeffs(dyaw_rad)
    return Pose2D(a * dx_m - b * dy_m, b * dx_m + a * dy_m, wrap_angle(dyaw_rad))


def se2_log(pose: Pose2D) -> tuple[float, float, float]:
    """Inverse of :func:`se2_exp` for |yaw| < pi: the integral ``(dx_m, dy_m, dyaw_rad)`` of the
    constant body twist that moves the origin onto ``pose``."""
    w = wrap_angle(pose.yaw_rad)
    a, b = _v_coeffs(w)
    det = a * a + b * b  # det V(w) = 2 (1 - cos w) / w^2 > 0 for |w| < 2 pi
    return (a * pose.x_m + b * pose.y_m) / det, (-b * pose.x_m + a * pose.y_m) / det, w


def integrate_twist(pose: Pose2D, twist: Twist2D, dt_s: float,
                    method: IntegrationMethod = "exact") -> Pose2D:
    """The pose after ``dt_s`` seconds of the constant *body* twist ``twist`` from ``pose``.

    ``method``: ``"exact"`` (SE(2) exponential, the arc; what the plant uses for ground truth),
    ``"midpoint"`` (translation rotated by the mid-step heading) or ``"euler"`` (by the start
    heading). ``dt_s`` may be 0 or negative (integrates backwards).
    """
    if not math.isfinite(dt_s):
        raise InputError(f"dt_s = {dt_s!r}: must be finite", field="dt_s", value=dt_s)
    return step_pose(pose, twist.vx_m_s * dt_s, twist.vy_m_s * dt_s, twist.wz_rad_s * dt_s, method)


def step_pose(pose: Pose2D, dx_m: float, dy_m: float, dyaw_rad: float,
              method: IntegrationMethod = "exact") -> Pose2D:
    """``pose`` moved by the body-frame displacement integral ``(dx_m, dy_m, dyaw_rad)``.

    ``"exact"`` composes with :func:`se2_exp`; ``"midpoint"`` and ``"euler"`` rotate the
    straight-line displacement by the heading at mid-step and at the start respectively.
    """
    if method == "exact":
        return pose.compose(se2_exp(dx_m, dy_m, dyaw_rad))
    if method == "midpoint":
        heading = pose.yaw_rad + 0.5 * dyaw_rad
    elif method == "euler":
        heading = pose.yaw_rad
    else:
        raise InputError(f"method = {method!r}: must be one of {', '.join(INTEGRATION_METHODS)}",
                         field="method", value=method)
    c, s = math.cos(heading), math.sin(heading)
    return Pose2D(pose.x_m + c * dx_m - s * dy_m, pose.y_m + s * dx_m + c * dy_m,
                  wrap_angle(pose.yaw_rad + dyaw_rad))


def twist_body_to_world(twist: Twist2D, yaw_rad: float) -> Twist2D:
    """Paper eq. 4: the body twist's components along the world (``odom``) axes,
    ``[xdot, ydot, yawdot] = Rot(z, yaw) [vx, vy, wz]``. ``wz`` is the same in both frames."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return Twist2D(c * twist.vx_m_s - s * twist.vy_m_s, s * twist.vx_m_s + c * twist.vy_m_s, twist.wz_rad_s)


def twist_world_to_body(world_velocity: Twist2D, yaw_rad: float) -> Twist2D:
    """Paper eq. 5, the inverse of :func:`twist_body_to_world`: ``Rot(z, yaw)^T`` applied to the
    world-frame velocity ``(xdot, ydot, yawdot)``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    v = world_velocity
    return Twist2D(c * v.vx_m_s + s * v.vy_m_s, -s * v.vx_m_s + c * v.vy_m_s, v.wz_rad_s)
