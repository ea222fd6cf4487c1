"""The arm's joints: one position servo per joint, following the arm board's reference, and the
true joint angles that the IK stream tests compare against.

A World component (``step(t_s, dt_s)``), stepped right after the arm board's interpolator, which
writes the reference of every step into ``q_ref`` / ``v_ref`` (plain lists, mutated in place).

Servo model (per joint; ``K`` = robot.toml ``[arm.servo] bandwidth_rad_s``)::

    u    = v_ref + K (q_ref - q)          position loop: P gain K plus the reference velocity
                                          as feed-forward (the firmware's servo command, rad/s)
    qdd  = K (u - qd)                     velocity loop / motor: the joint velocity follows u
                                          with a first-order lag of bandwidth K

With ``e = q_ref - q`` (the following error) this is ``e'' + K e' + K^2 e = a_ref``: a
second-order error dynamics with natural frequency ``K`` and damping 1/2. The feed-forward
removes the error at constant reference velocity; while the reference accelerates at ``a`` the
error settles at ``a / K^2`` (5 mrad at 8 rad/s^2 and K = 40/s) with a peak 16.3 % above that
(``1 + exp(-pi / sqrt(3))``), and the true joint overshoots a stopping reference by about the
same amount -- the realistic following error of a servo with velocity feed-forward.

Integration is exact: within a world step the reference is the straight line that ends at
``q_ref`` with slope ``v_ref`` (the interpolator guarantees it), so ``a_ref = 0`` inside the step
and ``(e, e')`` evolve by the matrix exponential ``Phi(dt)`` of the homogeneous system (any step
size; ``Phi`` is cached for the last one -- the world steps on a fixed grid).

Current (a simple, gravity-free torque model; documented, not identified on a robot)::

    tau = J qdd_cmd + F sat(qd / v_res)   inertia J, Coulomb friction F, linear below v_res
    i   = tau / k_t                       k_t = robot.toml [arm.servo] torque_per_current_nm_a

``qdd_cmd`` is the servo's commanded acceleration (equal to the actual one for a free joint; for a
stalled joint it is the torque the drive pushes with, growing with the error). ``v_res`` is the
velocity resolution the board measures with (the JointState signal's scale). ``J`` and ``F`` are
robot.toml ``[arm.servo] inertia_kg_m2`` / ``friction_nm`` (UR5-like figures) and can be passed in.

Stall (fault injection): ``stalled[j] = True`` freezes joint ``j`` (``q`` constant, ``qd = 0``);
the board sees its following error grow. ``stalled`` is one list for the component's life.

Cost: plain floats and lists, no allocation per step; a joint at rest (reference and joint
settled) is skipped.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ammr.errors import InputError
from ammr.firmware_spec.robot import ArmSpec

__all__ = ["ArmJoints"]
# A joint whose error and velocity are below these is at rest and is snapped onto its reference
# (numerical settling, 1000x below the 1e-6 rad resolution of the feedback).
_SETTLED_RAD = 1e-9
_SETTLED_RAD_S = 1e-9


def _floats(name: str, values: Sequence[float] | None, default: Sequence[float], n: int) -> list[float]:
    vals = list(default if values is None else values)
    if len(vals) != n or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
        raise InputError(f"{name} = {values!r} must be {n} finite numbers (one per joint)", field=name, value=values)
    return [float(v) for v in vals]


class ArmJoints:
    """The arm's joint servos and true joint state (``n = arm.n_joints`` joints, index 0..n-1).

    Inputs (written by the arm board's interpolator each step): ``q_ref`` [rad], ``v_ref``
    [rad/s]; fault injection: ``stalled``. Ground truth: ``q`` [rad], ``qd`` [rad/s];
    ``qdd_cmd(j)`` [rad/s^2], ``current_a(j)`` [A], ``following_error_rad(j)`` [rad].
    """

    def __init__(self, arm: ArmSpec, *, q0_rad: Sequence[float] | None = None,
                 inertia_kg_m2: Sequence[float] | None = None, friction_nm: Sequence[float] | None = None,
                 velocity_resolution_rad_s: float = 0.001) -> None:
        n = arm.n_joints
        self.n = n
        self.bandwidth_rad_s = arm.servo.bandwidth_rad_s         # robot.toml [arm.servo] bandwidth_rad_s
        self.torque_per_current_nm_a = list(arm.servo.torque_per_current_nm_a)  # [arm.servo]
        if len(self.torque_per_current_nm_a) != n or min(self.torque_per_current_nm_a) <= 0:
            raise InputError(f"[arm.servo] torque_per_current_nm_a needs {n} positive values",
                             field="torque_per_current_nm_a", value=self.torque_per_current_nm_a)
        # robot.toml [arm.servo] inertia_kg_m2, friction_nm (overridable here for experiments)
        self.inertia_kg_m2 = _floats("inertia_kg_m2", inertia_kg_m2, arm.servo.inertia_kg_m2, n)
        self.friction_nm = _floats("friction_nm", friction_nm, arm.servo.friction_nm, n)
        if not (velocity_resolution_rad_s > 0):
            raise InputError("velocity_resolution_rad_s must be > 0", field="velocity_resolution_rad_s",
                             value=velocity_resolution_rad_s)
        self.velocity_resolution_rad_s = velocity_resolution_rad_s
        q0 = _floats("q0_rad", q0_rad, [0.0] * n, n)
        self.q = list(q0)
        self.qd = [0.0] * n
        self.q_ref = list(q0)
        self.v_ref = [0.0] * n
        self.stalled: list[bool] = [False] * n
        self._rest = [True] * n
        self._dt = -1.0
        self._phi = (1.0, 0.0, 0.0, 1.0)

    # -- the matrix exponential of e'' + K e' + K^2 e = 0 over dt ---------------------------------
    def _transition(self, dt: float) -> tuple[float, float, float, float]:
        k = self.bandwidth_rad_s
        sigma = 0.5 * k                       # damping 1/2: sigma = zeta * wn
        wd = k * math.sqrt(3.0) * 0.5         # damped frequency wn * sqrt(1 - zeta^2)
        ex = math.exp(-sigma * dt)
        c, s = math.cos(wd * dt), math.sin(wd * dt)
        self._dt = dt
        self._phi = (ex * (c + sigma / wd * s), ex * s / wd, -ex * k * k / wd * s, ex * (c - sigma / wd * s))
        return self._phi

    def step(self, t_s: float, dt_s: float) -> None:
        p11, p12, p21, p22 = self._phi if dt_s == self._dt else self._transition(dt_s)
        q, qd, qr, vr, stalled, rest = self.q, self.qd, self.q_ref, self.v_ref, self.stalled, self._rest
        for j in range(self.n):
            v = vr[j]
            if rest[j]:
                if v == 0.0 and q[j] == qr[j] and not stalled[j]:
                    continue
                rest[j] = False
            if stalled[j]:
                qd[j] = 0.0          # the joint does not move; the drive pushes (see current_a)
                continue
            r1 = qr[j]
            e0 = r1 - v * dt_s - q[j]           # error at the start of the step
            de0 = v - qd[j]
            e1 = p11 * e0 + p12 * de0
            de1 = p21 * e0 + p22 * de0
            if v == 0.0 and -_SETTLED_RAD < e1 < _SETTLED_RAD and -_SETTLED_RAD_S < de1 < _SETTLED_RAD_S:
                q[j] = r1
                qd[j] = 0.0
                rest[j] = True
            else:
                q[j] = r1 - e1
                qd[j] = v - de1

    def qdd_cmd(self, j: int) -> float:
        """The servo's commanded acceleration ``K (u - qd)`` of joint ``j`` now [rad/s^2] (the
        actual acceleration of a free joint)."""
        k = self.bandwidth_rad_s
        return k * (self.v_ref[j] - self.qd[j] + k * (self.q_ref[j] - self.q[j]))

    # -- what the drive measures ------------------------------------------------------------------
    def current_a(self, j: int) -> float:
        """Motor current of joint ``j`` now: ``(J qdd_cmd + F sat(qd / v_res)) / k_t``."""
        x = self.qd[j] / self.velocity_resolution_rad_s
        fr = self.friction_nm[j] * (1.0 if x > 1.0 else -1.0 if x < -1.0 else x)
        return (self.inertia_kg_m2[j] * self.qdd_cmd(j) + fr) / self.torque_per_current_nm_a[j]

    def following_error_rad(self, j: int) -> float:
        return self.q_ref[j] - self.q[j]
