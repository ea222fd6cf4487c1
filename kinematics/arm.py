"""The 6-DOF arm (paper secs 3.3-3.4): DH forward kinematics, analytic inverse kinematics with
all (up to 8) solutions, Jacobian, manipulability, joint-limit representations, batched versions.

Frames and names
----------------
``base``: the frame the arm's mount is given in (``base_link`` for :meth:`ArmKinematics.from_spec`;
pass ``mount=None`` to work in the arm's own DH frame 0). ``arm_base``: DH frame 0. ``flange``:
DH frame 6. ``tool``: the tool frame, ``T_flange_tool`` from the spec. So
``T_base_tool = T_base_arm_base @ A1 @ ... @ A6 @ T_flange_tool``.

DH convention (paper eq. 6, with eq. 7 corrected)
-------------------------------------------------
``A_i = Rot(z, theta_i) Trans(0, 0, d_i) Trans(a_i, 0, 0) Rot(x, alpha_i)``, ``theta_i = q_i +
theta_offset_i``::

    A_i = [[cos t, -sin t cos a,  sin t sin a, a_i cos t],
           [sin t,  cos t cos a, -cos t sin a, a_i sin t],
           [0,      sin a,        cos a,       d_i      ],
           [0,      0,            0,           1        ]]

(the paper prints element (1,3) as ``sin t cos a``; it is ``sin t sin a``).

Analytic IK (structure: ``a1 = a4 = a5 = 0``, ``alpha1, alpha4, alpha5 = +-90 deg``,
``alpha2 = alpha3 = 0``, ``a2, a3 != 0``; any ``d``, any offsets, any ``a6``/``alpha6``)
-----------------------------------------------------------------------------------------------
Write ``e1, e4, e5`` for the signs of ``alpha1, alpha4, alpha5`` and ``D = d2 + d3 + d4`` (the
paper's ``d2 - d3 + d4``: its Table 1 puts ``d4 - d3`` in row 3). With ``x, y, z, p`` the columns
of the wrist flange pose ``F = A1..A5 Rz(theta6) Tz(d6)`` (the target with mount, tool and the
constant ``Tx(a6) Rx(alpha6)`` removed):

1. Wrist centre ``p5 = p - d6 z``. Joints 2-4 are parallel to ``z1 = e1 (s1, -c1, 0)``, so
   ``z1 . p5 = D``: ``theta1 = atan2(p5y, p5x) + asin(e1 D / R)`` or ``... + pi - asin(e1 D / R)``,
   ``R = |p5_xy|``; the two roots lie ``+-gamma`` about the direction where ``x1 . p5 = 0``,
   ``sin gamma = k / R``, ``k = sqrt(R^2 - D^2) = |x1 . p5|``. Out of reach if ``R < |D|``;
   **shoulder singularity** at ``k = 0`` (the wrist centre on the q1 axis, offset by ``D`` into the
   arm plane; the two q1 branches merge). If ``D = 0`` and ``R = 0`` q1 is arbitrary: it is taken
   from the reference.
2. ``z1`` seen from the flange is ``e4 (s5 c6, -s5 s6, -e5 c5)``, so with ``w = F^T z1``:
   ``c5 = -e4 e5 w_z``, ``|s5| = |w_xy|``, ``theta5 = atan2(+-|s5|, c5)`` and
   ``theta6 = atan2(-e4 w_y / s5, e4 w_x / s5)``. **Wrist singularity** at ``s5 = 0``: joint 6 is
   parallel to joints 2-4 and the pose leaves a one-parameter family (only the total rotation
   ``theta234 -+ theta6`` about the common direction is fixed), but not every theta6 of it
   reaches: with ``z = +-z1`` the flange's ``x, y`` lie in the arm plane, ``z4 = e5 (s6 x + c6 y)``
   turns in it with theta6, and frame 4's origin in step 3's plane coordinates,
   ``(px, py) = (P, pz1) - d5 e5 (s6 u + c6 v)`` (``P = x1 . p5``, ``pz1 = e1 (p5_z - d1)``,
   ``u``, ``v`` = ``x``, ``y`` in those coordinates, orthonormal), runs round a circle of radius
   ``|d5|`` about the wrist centre::

       r^2(theta6) = A - 2 (a c6 + b s6) = A - M cos(theta6 - psi),
       A = P^2 + pz1^2 + d5^2,  (a, b) = d5 e5 ((P, pz1) . v, (P, pz1) . u),
       M = 2 |(a, b)|,  psi = atan2(b, a).

   Step 3 needs ``r_lo^2 <= r^2 <= r_hi^2``, i.e. ``(A - r_hi^2) / M <= cos(theta6 - psi) <=
   (A - r_lo^2) / M``: ``|theta6 - psi|`` in ``[acos((A - r_lo^2)/M), acos((A - r_hi^2)/M)]``,
   an arc on each side of psi. Convention: theta6 is the reference's (default 0; the stream
   passes its prediction) if it lies in the arcs where ``|sin q3| >= 2 elbow_rad`` (both elbow
   branches, not merged); else the nearest point of those arcs, ``psi +- acos((A - r_b^2) / M)``
   on the reference's side, ``r_b`` the bound it violates; if those arcs are empty (only a
   merged elbow reaches), the same with ``r_lo, r_hi = |a2| -+ |a3|``; if no theta6 reaches,
   the circle's point nearest the annulus (how far out of reach is reported from it).
   q2-q4 follow from step 3. *Near* the singularity (``|s5|`` just above ``wrist_rad``) theta6
   is resolved only to ``~1e-16 / |s5|`` rad by the pose's rounding; a wrist branch whose 2-link
   target then misses (a stretched or folded elbow) has theta6 moved along the same circle to
   the nearest that reaches, if that turns the tool by at most ``wrist_rad`` (``|s5| |dtheta6|``;
   the verification measures it).
3. ``T14 = A1^-1 F (A5 Rz(theta6) Tz(d6))^-1 = A2 A3 A4`` is planar:
   ``theta234 = atan2(T14[1,0], T14[0,0])``, ``(px, py) = T14[0:2, 3]``, ``r^2 = px^2 + py^2``,
   ``c3 = (r^2 - a2^2 - a3^2) / (2 a2 a3)``, ``s3 = +-sqrt((rmax^2 - r^2)(r^2 - rmin^2)) / |2 a2 a3|``
   (``rmax, rmin = |a2| +- |a3|``; the product form keeps ``r^2 - rmin^2`` exact when
   ``rmin = 0``), ``theta3 = atan2(s3, c3)``, ``theta2 = atan2(py, px) - atan2(a3 s3, a2 + a3 c3)``
   with ``a2 + a3 c3 = (r^2 + a2^2 - a3^2) / (2 a2)``, ``theta4 = theta234 - theta2 - theta3``.
   Out of reach unless ``rmin <= r <= rmax``; **elbow singularity** at ``s3 = 0`` (stretched or
   folded; the two q3 branches merge).

Singular means within :class:`IKTolerances` (one set for the scalar and the batched code, which
evaluate every compared quantity with the same operations): ``|sin q5| <= wrist_rad``,
``|sin q3| <= elbow_rad``, ``sin gamma <= shoulder_rad``; a target up to ``reach_m`` outside the
workspace is solved on its boundary. Merging the elbow or shoulder roots does not move the
solution (the ``b = 0`` root is returned as computed, its twin dropped); only the wrist snaps
``s5`` to 0.

Solutions are numbered as in the paper's Table 2: ``branch = 4*b1 + 2*b5 + b3`` (``b1``: q1 root,
``b5``: sign of sin q5 (0 positive), ``b3``: sign of sin q3 (0 positive)). Where two roots merge at
a singularity only ``b = 0`` is returned. Every solution is verified by FK in factored form:
``FK(q) = T`` is equivalent to ``A2 A3 A4 (q) = A1(q1)^-1 T (A5 A6 (q5, q6))^-1``; the residual of
the latter (position in m, rotation entries) must be below ``IKTolerances.fk_residual`` or the
candidate is dropped and counted. Returned angles are in [-pi, pi]; :func:`representations` gives
the ``q + 2 pi k`` within the joint limits.
"""

from __future__ import annotations

import dataclasses
import enum
import itertools
import math
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np

from ammr.errors import ConfigError, InputError, KinematicsError, UnreachableError
from ammr.kinematics._checks import as_transform, check_matrix_stack, check_vector

__all__ = ["IKFlag", "IKSolution", "IKResult", "IKBatch", "IKTolerances", "IK_TOLERANCES", "DHParams", "ArmKinematics",
           "dh_matrix", "representations", "nearest_representation", "wrap_to_pi"]

_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi


def wrap_to_pi(q_rad):
    """Angles reduced to [-pi, pi] (scalar or array)."""
    if isinstance(q_rad, (int, float)):
        return math.remainder(q_rad, _TWO_PI)
    q = np.asarray(q_rad, dtype=float)
    return q - _TWO_PI * np.round(q / _TWO_PI)


#: The wrist flange pose as 12 floats: x column, y column, z column, position (arm base frame).
_Pose12 = tuple[float, float, float, float, float, float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class IKTolerances:
    """The tolerances of the analytic IK: one set, read by :meth:`ArmKinematics.ik`,
    :meth:`~ArmKinematics.ik_raw` and :meth:`~ArmKinematics.ik_batch` alike (the scalar and the
    batched code evaluate every quantity compared here with the same floating-point operations, so
    the same pose gets the same decisions in both).

    Where two IK roots merge at a singularity, the tolerance is on the sine of *half the angle
    between the two roots* (dimensionless; to first order the angle in rad), the same measure for
    all three, which is what :meth:`ArmKinematics.singularity_margins` reports:

    ``wrist_rad``: ``|sin q5|``. At or below it the wrist is singular: ``q5`` is snapped to 0 or pi
        and ``q6`` chosen (see the module docstring). The snap moves the tool by about
        ``wrist_rad`` (rad; times the lever, m), so it must stay below ``fk_residual``; above it
        ``q6`` is resolved only to about ``1e-16 / |sin q5|`` rad (the pose's rounding).
    ``elbow_rad``: ``|sin q3|``. At or below it the two elbow roots ``+-q3`` are returned once (the
        ``b3 = 0`` one, as computed: merging does not move the solution, it drops its twin). The
        pose determines ``|sin q3|`` near 0 only to about ``sqrt(rounding)``: an exactly stretched
        or folded UR5 pose computes it below ``1e-7`` in 99.9 % of cases and up to ``~1e-6`` where
        the wrist or the shoulder is near-singular too, hence ``1e-6``.
    ``shoulder_rad``: ``|x1 . p5| / |p5_xy|`` (x1 = frame 1's x axis, p5 = the wrist centre). At or
        below it the two q1 roots are returned once (the ``b1 = 0`` one, as computed). Rounding
        floor about ``5e-8``, for the same reason as the elbow's.
    ``reach_m`` (m): a target at most this far outside the workspace (the wrist centre inside the
        shoulder cylinder ``R < |D|``, frame 4 outside the 2-link annulus) is solved on its
        boundary; farther is :class:`UnreachableError`. The wrist centre within this of the q1 axis
        leaves q1 free, frame 4 within this of joint 2's axis (``|a2| = |a3|``) leaves q2 free
        (both then come from the reference).
    ``fk_residual`` (m for positions, rotation-matrix entries ~ rad): the largest accepted FK
        verification residual of a returned solution.
    ``orthonormal``: the largest accepted ``|R^T R - I|`` entry of a target's rotation
        (:meth:`ArmKinematics.ik` with ``check=True``).
    """

    wrist_rad: float = 1e-10
    elbow_rad: float = 1e-6
    shoulder_rad: float = 1e-6
    reach_m: float = 1e-12
    fk_residual: float = 1e-9
    orthonormal: float = 1e-6

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0.0:
                raise ConfigError(f"tolerances.{f.name} = {v!r}: must be a finite number > 0",
                                  field=f"tolerances.{f.name}", value=v)
        for name in ("wrist_rad", "elbow_rad", "shoulder_rad"):
            v = getattr(self, name)
            if v >= 0.25:
                raise ConfigError(f"tolerances.{name} = {v!r}: must be < 0.25 (it is the sine of half the angle "
                                  "between two merging roots)", field=f"tolerances.{name}", value=v)
        if self.wrist_rad > self.fk_residual:
            raise ConfigError(f"tolerances.wrist_rad = {self.wrist_rad!r} > fk_residual = {self.fk_residual!r}: "
                              "snapping q5 moves the tool by about wrist_rad, so every singular-wrist solution "
                              "would fail verification", field="tolerances.wrist_rad", value=self.wrist_rad)


#: The default tolerances (see :class:`IKTolerances` for what each means).
IK_TOLERANCES = IKTolerances()


class IKFlag(enum.IntFlag):
    """Per-solution flags. Flags never mean the solution is inexact: every returned solution
    passed FK verification; they say *where* it is and which angles were a convention."""

    NONE = 0
    #: |sin q5| <= ``IKTolerances.wrist_rad`` (joint 6 parallel to joints 2-4): q6 is the
    #: reference's if that reaches the pose, else the q6 nearest it that does; q2-q4 follow.
    WRIST_SINGULAR = 1
    #: The arm is stretched or folded (|sin q3| <= ``IKTolerances.elbow_rad``): the two elbow
    #: branches merged.
    ELBOW_SINGULAR = 2
    #: The wrist centre is on the (offset) q1 axis (``IKTolerances.shoulder_rad``): the two
    #: shoulder branches merged.
    SHOULDER_SINGULAR = 4
    #: An angle the pose does not determine was taken from ``q_ref`` (q6 at the wrist
    #: singularity, or the nearest q6 that reaches; q1 if ``D = 0`` and the wrist centre is on
    #: the q1 axis; q2 if ``|a2| = |a3|`` and the arm is folded onto joint 2).
    REFERENCE_USED = 8


_WRIST = int(IKFlag.WRIST_SINGULAR)
_ELBOW = int(IKFlag.ELBOW_SINGULAR)
_SHOULDER = int(IKFlag.SHOULDER_SINGULAR)
_REF = int(IKFlag.REFERENCE_USED)
_IKFLAGS = tuple(IKFlag(i) for i in range(16))


@dataclass(frozen=True, slots=True)
class IKSolution:
    """One IK solution: joint angles ``q_rad`` (6, in [-pi, pi]), its ``branch`` (0-7, paper
    Table 2 order, see :mod:`~ammr.kinematics.arm`), ``flags`` and the FK
    verification ``residual`` (m / rotation-matrix entries)."""

    q_rad: tuple[float, ...]
    branch: int
    flags: IKFlag
    residual: float

    @property
    def shoulder(self) -> int:
        """Which q1 root (0 or 1)."""
        return (self.branch >> 2) & 1

    @property
    def wrist(self) -> int:
        """0 if sin q5 >= 0, else 1."""
        return (self.branch >> 1) & 1

    @property
    def elbow(self) -> int:
        """0 if sin q3 >= 0, else 1."""
        return self.branch & 1

    def array(self) -> np.ndarray:
        """``q_rad`` as a float array, shape (6,)."""
        return np.array(self.q_rad)


@dataclass(frozen=True, slots=True)
class IKResult:
    """All IK solutions of one pose, in branch order.

    ``entries``: the solutions as plain tuples ``((q1..q6), branch, flags, residual)`` (cheap to
    build; :attr:`solutions` and iteration give :class:`IKSolution` objects). ``flags``: union of
    the solutions' flags. ``n_rejected``: candidates dropped because they failed FK verification
    (normally 0).
    """

    entries: tuple[tuple[tuple[float, ...], int, int, float], ...]
    flags: IKFlag
    n_rejected: int = 0

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[IKSolution]:
        return iter(self.solutions)

    def __getitem__(self, i: int) -> IKSolution:
        q, b, f, e = self.entries[i]
        return IKSolution(q, b, _IKFLAGS[f], e)

    @property
    def solutions(self) -> tuple[IKSolution, ...]:
        return tuple(IKSolution(q, b, _IKFLAGS[f], e) for q, b, f, e in self.entries)

    @property
    def q_rad(self) -> np.ndarray:
        """The solutions as an array, shape (M, 6)."""
        return np.array([e[0] for e in self.entries]).reshape(-1, 6)

    @property
    def branches(self) -> tuple[int, ...]:
        return tuple(e[1] for e in self.entries)


@dataclass(frozen=True, slots=True)
class IKBatch:
    """Batched IK of N poses. Slot ``j`` of each pose is branch ``j``.

    ``q_rad`` (N, 8, 6): solutions; slots that are not ``valid`` hold NaN (never read them).
    ``valid`` (N, 8) bool. ``flags`` (N, 8) uint8 (:class:`IKFlag` bits). ``residual`` (N, 8) FK
    verification residual (NaN where invalid). ``excess_m`` (N,): 0 where the pose has a
    solution, else how far out of reach it is (m, as :class:`UnreachableError` reports it); a
    pose with ``excess_m == 0`` and no valid slot had every candidate rejected by verification
    (the scalar :meth:`ArmKinematics.ik` raises :class:`KinematicsError` there).
    """

    q_rad: np.ndarray
    valid: np.ndarray
    flags: np.ndarray
    residual: np.ndarray
    excess_m: np.ndarray

    @property
    def reachable(self) -> np.ndarray:
        """(N,) bool: the pose has at least one solution."""
        return np.asarray(self.valid.any(axis=1))

    def __len__(self) -> int:
        return len(self.valid)


@dataclass(frozen=True, slots=True)
class DHParams:
    """A DH table as arrays (paper Table 1 form): ``theta_offset_rad``, ``d_m``, ``a_m``,
    ``alpha_rad``, each of length ``n``."""

    theta_offset_rad: tuple[float, ...]
    d_m: tuple[float, ...]
    a_m: tuple[float, ...]
    alpha_rad: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.d_m)

    @classmethod
    def from_rows(cls, rows: Sequence[Any]) -> "DHParams":
        """From ``DHRow``-like objects (``theta_offset_rad, d_m, a_m, alpha_rad`` attributes) or
        4-sequences ``(theta_offset_rad, d_m, a_m, alpha_rad)``."""
        cols: list[list[float]] = [[], [], [], []]
        if isinstance(rows, DHParams):
            return rows
        if len(rows) == 0:
            raise ConfigError("arm.dh: needs at least one row", field="arm.dh", value=[])
        for i, r in enumerate(rows):
            if hasattr(r, "theta_offset_rad"):
                vals = (r.theta_offset_rad, r.d_m, r.a_m, r.alpha_rad)
            else:
                vals = tuple(r)
                if len(vals) != 4:
                    raise ConfigError(f"arm.dh[{i}] = {r!r}: must be (theta_offset_rad, d_m, a_m, alpha_rad)",
                                      field=f"arm.dh[{i}]", value=repr(r))
            for name, v in zip(("theta_offset_rad", "d_m", "a_m", "alpha_rad"), vals):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(f"arm.dh[{i}].{name} = {v!r}: must be a finite number",
                                      field=f"arm.dh[{i}].{name}", value=v)
            for c, v in zip(cols, vals):
                c.append(float(v))
        return cls(*(tuple(c) for c in cols))


def dh_matrix(theta_rad: float, d_m: float, a_m: float, alpha_rad: float) -> np.ndarray:
    """Paper eq. 6/7 (corrected): ``Rot(z, theta) Trans(0,0,d) Trans(a,0,0) Rot(x, alpha)``, (4, 4)."""
    ct, st = math.cos(theta_rad), math.sin(theta_rad)
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    return np.array([[ct, -st * ca, st * sa, a_m * ct],
                     [st, ct * ca, -ct * sa, a_m * st],
                     [0.0, sa, ca, d_m],
                     [0.0, 0.0, 0.0, 1.0]])


def _trig(angle: float) -> tuple[float, float]:
    """(cos, sin) with exact zeros/ones at multiples of 90 degrees (so alpha = 90 deg gives 0)."""
    k = angle / _HALF_PI
    if abs(k - round(k)) < 1e-15:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(round(k)) % 4]
    return math.cos(angle), math.sin(angle)


def representations(q_rad, q_min_rad, q_max_rad, *, max_per_joint: int = 8) -> np.ndarray:
    """Every ``q + 2 pi k`` (per joint) inside ``[q_min_rad, q_max_rad]``: the Cartesian
    product, shape (M, n), M = 0 when some joint has no representation in its limits.
    ``max_per_joint`` guards against absurd limits (ConfigError beyond it)."""
    q = np.asarray(q_rad, dtype=float)
    lo = np.asarray(q_min_rad, dtype=float)
    hi = np.asarray(q_max_rad, dtype=float)
    per_joint = []
    for j in range(q.shape[0]):
        k_lo = math.ceil((lo[j] - q[j]) / _TWO_PI - 1e-12)
        k_hi = math.floor((hi[j] - q[j]) / _TWO_PI + 1e-12)
        ks = [k for k in range(k_lo, k_hi + 1) if lo[j] - 1e-12 <= q[j] + _TWO_PI * k <= hi[j] + 1e-12]
        if len(ks) > max_per_joint:
            raise ConfigError(f"joint {j + 1} limits [{lo[j]}, {hi[j]}] allow {len(ks)} turns (> {max_per_joint})",
                              field="position_max_rad", value=float(hi[j]))
        per_joint.append([q[j] + _TWO_PI * k for k in ks])
    if any(not v for v in per_joint):
        return np.empty((0, q.shape[0]))
    return np.array(list(itertools.product(*per_joint)), dtype=float)


def nearest_representation(q_rad, target_rad, q_min_rad, q_max_rad) -> np.ndarray | None:
    """Per joint, the ``q + 2 pi k`` inside the limits nearest ``target_rad`` (shape (n,)), or
    ``None`` if some joint has no representation inside its limits. Works on (..., n) arrays too;
    then returns NaN rows where there is none."""
    q = np.asarray(q_rad, dtype=float)
    t = np.asarray(target_rad, dtype=float)
    lo = np.asarray(q_min_rad, dtype=float)
    hi = np.asarray(q_max_rad, dtype=float)
    cand = q + _TWO_PI * np.round((t - q) / _TWO_PI)
    cand = np.where(cand > hi, cand - _TWO_PI * np.ceil((cand - hi) / _TWO_PI - 1e-12), cand)
    cand = np.where(cand < lo, cand + _TWO_PI * np.ceil((lo - cand) / _TWO_PI - 1e-12), cand)
    ok = (cand >= lo - 1e-12) & (cand <= hi + 1e-12)
    if q.ndim == 1:
        return cand if bool(ok.all()) else None
    return np.where(ok.all(axis=-1, keepdims=True), cand, np.nan)


@dataclass(frozen=True, slots=True)
class _URStructure:
    e1: float
    e4: float
    e5: float
    d1: float
    D: float
    d5: float
    d6: float
    a2: float
    a3: float
    trailing: np.ndarray  # Tx(a6) Rx(alpha6), (4, 4)


def _ur_structure(dh: DHParams) -> _URStructure:
    """Check that the table has the structure the analytic IK handles; ConfigError naming the row otherwise."""
    if dh.n != 6:
        raise ConfigError(f"arm.dh has {dh.n} rows: the analytic IK needs 6", field="arm.dh", value=dh.n)

    def sign90(i: int) -> float:
        a = math.remainder(dh.alpha_rad[i], _TWO_PI)
        for s in (1.0, -1.0):
            if abs(a - s * _HALF_PI) < 1e-12:
                return s
        raise ConfigError(f"arm.dh[{i}].alpha = {math.degrees(dh.alpha_rad[i]):.9g} deg: the analytic IK needs +-90 "
                          f"for joint {i + 1}", field=f"arm.dh[{i}].alpha_deg", value=math.degrees(dh.alpha_rad[i]))

    e1, e4, e5 = sign90(0), sign90(3), sign90(4)
    for i in (1, 2):
        if abs(math.remainder(dh.alpha_rad[i], _TWO_PI)) > 1e-12:
            deg = math.degrees(dh.alpha_rad[i])
            raise ConfigError(f"arm.dh[{i}].alpha = {deg:.9g} deg: the analytic IK needs 0 (joints 2-4 parallel)",
                              field=f"arm.dh[{i}].alpha_deg", value=deg)
    for i in (0, 3, 4):
        if dh.a_m[i] != 0.0:
            raise ConfigError(f"arm.dh[{i}].a_m = {dh.a_m[i]!r}: the analytic IK needs 0 for joint {i + 1}",
                              field=f"arm.dh[{i}].a_m", value=dh.a_m[i])
    for i in (1, 2):
        if abs(dh.a_m[i]) < 1e-9:
            raise ConfigError(f"arm.dh[{i}].a_m = {dh.a_m[i]!r}: the analytic IK needs a non-zero link length",
                              field=f"arm.dh[{i}].a_m", value=dh.a_m[i])
    ca6, sa6 = _trig(dh.alpha_rad[5])
    trailing = np.array([[1.0, 0.0, 0.0, dh.a_m[5]], [0.0, ca6, -sa6, 0.0], [0.0, sa6, ca6, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return _URStructure(e1, e4, e5, dh.d_m[0], dh.d_m[1] + dh.d_m[2] + dh.d_m[3], dh.d_m[4], dh.d_m[5],
                        dh.a_m[1], dh.a_m[2], trailing)


def _nearest_on_circle(t: float, r2_t: float, a: float, b: float, A: float, M: float, lo2: float,
                       hi2: float) -> tuple[float, bool]:
    """The angle nearest ``t`` (rad) at which ``r^2(th) = A - M cos(th - psi)``, ``psi = atan2(b, a)``,
    lies in ``[lo2, hi2]``, given that ``r2_t = r^2(t)`` does not; and whether one exists. If none
    does, the angle of the circle's point nearest the interval (``th = psi`` or ``psi + pi``).

    ``lo2 <= A - M cos d <= hi2`` is ``|d|`` in ``[acos((A - lo2) / M), acos((A - hi2) / M)]``, an
    interval on each side of ``d = 0``; from outside, the nearest point is the violated bound on
    the same side as ``d = t - psi``. :func:`_nearest_on_circle_batch` is the same arithmetic."""
    if not M > 0.0:
        return t, False
    psi = math.atan2(b, a)
    d = t - psi
    d = d - _TWO_PI * round(d / _TWO_PI)
    if r2_t > hi2:
        k = (A - hi2) / M
        ok = k <= 1.0
    else:
        k = (A - lo2) / M
        ok = k >= -1.0
    k = -1.0 if k < -1.0 else (1.0 if k > 1.0 else k)
    return psi + math.copysign(math.acos(k), d), ok


def _nearest_on_circle_batch(t, r2_t, a, b, A, M, lo2: float, hi2: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_nearest_on_circle` elementwise (arrays of one shape), the same operations."""
    psi = np.arctan2(b, a)
    d = t - psi
    d = d - _TWO_PI * np.round(d / _TWO_PI)
    above = r2_t > hi2
    pos = M > 0.0
    k = np.where(above, A - hi2, A - lo2) / np.where(pos, M, 1.0)
    ok = np.where(above, k <= 1.0, k >= -1.0) & pos
    k = np.minimum(np.maximum(k, -1.0), 1.0)
    return np.where(pos, psi + np.copysign(np.arccos(k), d), t), ok


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


class ArmKinematics:
    """Kinematics of a serial arm from its DH table (paper Table 1 form), with a base mount and a
    tool frame. FK and Jacobian work for any table; the analytic IK needs the UR structure
    (checked at construction: :class:`ConfigError` if the table does not have it, unless
    ``analytic_ik=False``).

    ``mount``: ``T_base_arm_base`` (a ``Pose3``, a (4, 4) array or ``None`` = identity).
    ``tool``: ``T_flange_tool`` (same forms). ``position_min_rad``/``position_max_rad``: joint
    limits (default +-2 pi). ``tolerances``: an :class:`IKTolerances` (default
    :data:`IK_TOLERANCES`), the one set the scalar and batched IK decide with: when a pose is *on*
    a singularity or the workspace boundary (then the merged branch is returned once and
    flagged), the largest accepted FK residual, the orthonormality check. Immutable.
    """

    def __init__(self, dh, *, mount=None, tool=None, position_min_rad=None, position_max_rad=None,
                 tolerances: IKTolerances = IK_TOLERANCES, analytic_ik: bool = True) -> None:
        self.dh = DHParams.from_rows(dh)
        n = self.dh.n
        self.n_joints = n
        self.T_base_arm_base = as_transform(mount, "mount")
        self.T_flange_tool = as_transform(tool, "tool")
        self.T_base_arm_base.setflags(write=False)
        self.T_flange_tool.setflags(write=False)
        self._tool_identity = bool(np.array_equal(self.T_flange_tool, np.eye(4)))
        self._mount_rot_identity = bool(np.array_equal(self.T_base_arm_base[:3, :3], np.eye(3)))
        lo = [-_TWO_PI] * n if position_min_rad is None else list(position_min_rad)
        hi = [_TWO_PI] * n if position_max_rad is None else list(position_max_rad)
        if len(lo) != n or len(hi) != n:
            raise ConfigError(f"joint limits need {n} entries each (got {len(lo)} and {len(hi)})",
                              field="position_min_rad", value=lo)
        for j in range(n):
            if not (math.isfinite(lo[j]) and math.isfinite(hi[j]) and lo[j] < hi[j]):
                raise ConfigError(f"joint {j + 1} limits [{lo[j]}, {hi[j]}]: need finite min < max",
                                  field="position_min_rad", value=lo)
        self.q_min_rad = np.array(lo, dtype=float)
        self.q_max_rad = np.array(hi, dtype=float)
        self.q_min_rad.setflags(write=False)
        self.q_max_rad.setflags(write=False)
        if not isinstance(tolerances, IKTolerances):
            raise ConfigError(f"tolerances = {tolerances!r}: must be an IKTolerances", field="tolerances",
                              value=repr(tolerances))
        self.tolerances = tolerances
        # per-joint constants for FK: (offset, d, a, cos alpha, sin alpha)
        dh = self.dh
        self._fk_rows = tuple((dh.theta_offset_rad[i], dh.d_m[i], dh.a_m[i]) + _trig(dh.alpha_rad[i]) for i in range(n))
        self._analytic_ik = bool(analytic_ik)
        self._ur: _URStructure | None = _ur_structure(self.dh) if analytic_ik else None
        self._setup_ik()

    @classmethod
    def from_spec(cls, arm, **kwargs) -> "ArmKinematics":
        """From ``robot.arm`` (an ``ArmSpec``) or a whole ``RobotSpec``: DH table, limits, mount
        (``T_base_link_arm_base``) and tool (``T_flange_tool``). Keyword arguments override."""
        arm = arm.arm if hasattr(arm, "arm") else arm
        kw: dict[str, Any] = dict(mount=arm.mount, tool=arm.tool, position_min_rad=arm.position_min_rad,
                                  position_max_rad=arm.position_max_rad)
        kw.update(kwargs)
        return cls(arm.dh, **kw)

    def _replace(self, **changes) -> "ArmKinematics":
        kw: dict[str, Any] = dict(mount=self.T_base_arm_base, tool=self.T_flange_tool, position_min_rad=self.q_min_rad,
                                  position_max_rad=self.q_max_rad, tolerances=self.tolerances,
                                  analytic_ik=self._analytic_ik)
        kw.update(changes)
        return ArmKinematics(self.dh, **kw)

    def with_tool(self, tool) -> "ArmKinematics":
        """A copy with another ``T_flange_tool`` (``None`` = the flange itself)."""
        return self._replace(tool=tool)

    def with_mount(self, mount) -> "ArmKinematics":
        """A copy with another ``T_base_arm_base`` (``None`` = work in DH frame 0)."""
        return self._replace(mount=mount)

    def with_limits(self, position_min_rad, position_max_rad) -> "ArmKinematics":
        return self._replace(position_min_rad=position_min_rad, position_max_rad=position_max_rad)

    def __repr__(self) -> str:
        return f"ArmKinematics(n_joints={self.n_joints}, analytic_ik={self._ur is not None})"

    # ------------------------------------------------------------------------------------ FK --
    def _check_q(self, q_rad, field: str = "q_rad") -> list[float]:
        if isinstance(q_rad, np.ndarray) and q_rad.shape == (self.n_joints,) and q_rad.dtype == np.float64:
            q = q_rad.tolist()
        else:
            q = check_vector(q_rad, self.n_joints, field).tolist()
        if not math.isfinite(sum(q)):
            raise InputError(f"{field} = {q}: must be finite", field=field, value=q)
        return q

    def _fk_flange_cols(self, q: Sequence[float], frames: list | None = None) -> tuple[float, ...]:
        """T_arm_base_flange as 12 floats (x col, y col, z col, p), pure Python."""
        cos, sin = math.cos, math.sin
        x0, x1, x2 = 1.0, 0.0, 0.0
        y0, y1, y2 = 0.0, 1.0, 0.0
        z0, z1, z2 = 0.0, 0.0, 1.0
        p0, p1, p2 = 0.0, 0.0, 0.0
        for qi, (off, d, a, ca, sa) in zip(q, self._fk_rows):
            if frames is not None:
                frames.append((z0, z1, z2, p0, p1, p2))
            th = qi + off
            c, s = cos(th), sin(th)
            # T <- T Rz(th)
            x0, x1, x2, y0, y1, y2 = (c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2,
                                      c * y0 - s * x0, c * y1 - s * x1, c * y2 - s * x2)
            # Tz(d) Tx(a)
            p0, p1, p2 = p0 + d * z0 + a * x0, p1 + d * z1 + a * x1, p2 + d * z2 + a * x2
            # Rx(alpha)
            if sa != 0.0 or ca != 1.0:
                y0, y1, y2, z0, z1, z2 = (ca * y0 + sa * z0, ca * y1 + sa * z1, ca * y2 + sa * z2,
                                          ca * z0 - sa * y0, ca * z1 - sa * y1, ca * z2 - sa * y2)
        if frames is not None:
            frames.append((z0, z1, z2, p0, p1, p2))
        return x0, x1, x2, y0, y1, y2, z0, z1, z2, p0, p1, p2

    def fk_flange(self, q_rad) -> np.ndarray:
        """``T_arm_base_flange``: the DH product ``A1 ... An`` (eq. 8), shape (4, 4)."""
        x0, x1, x2, y0, y1, y2, z0, z1, z2, p0, p1, p2 = self._fk_flange_cols(self._check_q(q_rad))
        return np.array([[x0, y0, z0, p0], [x1, y1, z1, p1], [x2, y2, z2, p2], [0.0, 0.0, 0.0, 1.0]])

    def fk(self, q_rad) -> np.ndarray:
        """``T_base_tool`` for joint angles ``q_rad`` (shape (n,)), shape (4, 4)."""
        T = self.fk_flange(q_rad)
        if not self._tool_identity:
            T = T @ self.T_flange_tool
        if self._mount_rot_identity:
            T[:3, 3] += self.T_base_arm_base[:3, 3]
            return T
        return self.T_base_arm_base @ T

    def fk_frames(self, q_rad) -> np.ndarray:
        """``T_base_i`` of every DH frame i = 0..n (frame 0 = arm base), shape (n + 1, 4, 4)."""
        q = self._check_q(q_rad)
        out = np.empty((self.n_joints + 1, 4, 4))
        T = self.T_base_arm_base.copy()
        out[0] = T
        for i, (qi, (off, d, a, ca, sa)) in enumerate(zip(q, self._fk_rows)):
            th = qi + off
            c, s = math.cos(th), math.sin(th)
            T = T @ np.array([[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0.0, sa, ca, d],
                              [0.0, 0.0, 0.0, 1.0]])
            out[i + 1] = T
        return out

    def fk_batch(self, q_rad, *, chunk: int = 8192) -> np.ndarray:
        """Vectorised FK: (N, n) joint angles -> (N, 4, 4) ``T_base_tool``."""
        q = check_matrix_stack(q_rad, (self.n_joints,), "q_rad")
        N = q.shape[0]
        out = np.empty((N, 4, 4))
        for s in range(0, N, max(int(chunk), 1)):
            e = min(N, s + chunk)
            cols = self._tool_cols(self._fk_flange_cols_batch(q[s:e]))
            out[s:e, :3] = np.stack(cols, axis=0).reshape(4, 3, e - s).transpose(2, 1, 0)
        out[:, 3] = (0.0, 0.0, 0.0, 1.0)
        return out

    def _tool_cols(self, cols: list) -> list:
        """12 columns (x, y, z, p; arrays) of ``T_arm_base_flange`` -> of ``T_base_tool``."""
        x, y, z, p = cols[0:3], cols[3:6], cols[6:9], cols[9:12]
        G = self.T_flange_tool
        if not np.array_equal(G, np.eye(4)):      # T @ G, column by column
            R = (x, y, z)
            new = []
            for j in range(4):
                col = []
                for k in range(3):
                    acc = p[k] if j == 3 else 0.0
                    for i in range(3):
                        if G[i, j] != 0.0:
                            acc = acc + R[i][k] * G[i, j]
                    col.append(acc)
                new.append(col)
            x, y, z, p = new
        M = self.T_base_arm_base
        Rm, pm = M[:3, :3], M[:3, 3]
        if not np.array_equal(Rm, np.eye(3)):     # M @ T
            x, y, z, p = ([sum(Rm[k, i] * c[i] for i in range(3) if Rm[k, i] != 0.0) + 0.0 * c[0] for k in range(3)]
                          for c in (x, y, z, p))
        p = [p[k] + pm[k] if pm[k] != 0.0 else p[k] for k in range(3)]
        return [*x, *y, *z, *p]

    def _fk_flange_cols_batch(self, q: np.ndarray, frames: list | None = None) -> list[np.ndarray]:
        N = q.shape[0]
        one, zero = np.ones(N), np.zeros(N)
        x = [one, zero, zero]
        y = [zero, one, zero]
        z = [zero, zero, one]
        p = [zero, zero, zero]
        for i, (off, d, a, ca, sa) in enumerate(self._fk_rows):
            if frames is not None:
                frames.append((z, p))
            th = q[:, i] + off if off != 0.0 else q[:, i]
            c, s = np.cos(th), np.sin(th)
            x, y = [c * x[k] + s * y[k] for k in range(3)], [c * y[k] - s * x[k] for k in range(3)]
            p = [p[k] + (d * z[k] if d != 0.0 else 0.0) + (a * x[k] if a != 0.0 else 0.0) for k in range(3)]
            if sa != 0.0 or ca != 1.0:
                y, z = [ca * y[k] + sa * z[k] for k in range(3)], [ca * z[k] - sa * y[k] for k in range(3)]
        if frames is not None:
            frames.append((z, p))
        return x + y + z + p

    # ------------------------------------------------------------------------------ Jacobian --
    def jacobian(self, q_rad) -> np.ndarray:
        """Geometric Jacobian at the tool origin, in the ``base`` frame, shape (6, n): rows
        ``[v_x, v_y, v_z, w_x, w_y, w_z]`` (linear velocity of the tool origin, then angular
        velocity) per unit joint velocity (rad/s)."""
        q = self._check_q(q_rad)
        frames: list = []
        c = self._fk_flange_cols(q, frames)
        Tt = self.T_flange_tool
        R = ((c[0], c[3], c[6]), (c[1], c[4], c[7]), (c[2], c[5], c[8]))
        pt = [c[9 + k] + R[k][0] * Tt[0, 3] + R[k][1] * Tt[1, 3] + R[k][2] * Tt[2, 3] for k in range(3)]
        J = np.empty((6, self.n_joints))
        for i in range(self.n_joints):
            z0, z1, z2, o0, o1, o2 = frames[i]
            r0, r1, r2 = pt[0] - o0, pt[1] - o1, pt[2] - o2
            J[0, i], J[1, i], J[2, i] = z1 * r2 - z2 * r1, z2 * r0 - z0 * r2, z0 * r1 - z1 * r0
            J[3, i], J[4, i], J[5, i] = z0, z1, z2
        Rm = self.T_base_arm_base[:3, :3]
        J[:3] = Rm @ J[:3]
        J[3:] = Rm @ J[3:]
        return J

    def jacobian_batch(self, q_rad) -> np.ndarray:
        """Vectorised :meth:`jacobian`: (N, n) -> (N, 6, n)."""
        q = check_matrix_stack(q_rad, (self.n_joints,), "q_rad")
        frames: list = []
        cols = self._fk_flange_cols_batch(q, frames)
        Tt = self.T_flange_tool
        pt = [cols[9 + k] + cols[k] * Tt[0, 3] + cols[3 + k] * Tt[1, 3] + cols[6 + k] * Tt[2, 3] for k in range(3)]
        N = q.shape[0]
        J = np.empty((N, 6, self.n_joints))
        for i in range(self.n_joints):
            z, o = frames[i]
            zz = [np.broadcast_to(np.asarray(v, dtype=float), (N,)) for v in z]
            r = [pt[k] - o[k] for k in range(3)]
            J[:, 0, i] = zz[1] * r[2] - zz[2] * r[1]
            J[:, 1, i] = zz[2] * r[0] - zz[0] * r[2]
            J[:, 2, i] = zz[0] * r[1] - zz[1] * r[0]
            J[:, 3, i], J[:, 4, i], J[:, 5, i] = zz
        Rm = self.T_base_arm_base[:3, :3]
        J[:, :3] = np.einsum("ij,njk->nik", Rm, J[:, :3])
        J[:, 3:] = np.einsum("ij,njk->nik", Rm, J[:, 3:])
        return J

    def manipulability(self, q_rad) -> float:
        """Yoshikawa's measure ``sqrt(det(J J^T))`` (= ``|det J|`` for 6 joints); 0 at a
        singularity. Independent of the base frame and of the tool offset for a 6-joint arm."""
        J = self.jacobian(q_rad)
        if J.shape[0] == J.shape[1]:
            return float(abs(np.linalg.det(J)))   # same value, without squaring the roundoff
        return float(math.sqrt(max(np.linalg.det(J @ J.T), 0.0)))

    def singularity_margins(self, q_rad) -> dict[str, float]:
        """How far ``q_rad`` is from each singularity of the UR structure, in the measures the IK's
        :class:`IKTolerances` apply to (the sine of half the angle between the two roots that
        merge there): ``wrist`` = |sin q5|, ``elbow`` = |sin q3|, ``shoulder`` = ``|x1 . p5| /
        |p5_xy|`` (x1: frame 1's x axis; p5: the wrist centre, DH frame 5's origin; 0 when p5 is
        on the q1 axis); and ``shoulder_m`` = ``|x1 . p5|`` (m), the wrist centre's distance
        from the plane through the q1 axis that the two q1 roots meet in."""
        self._require_ik()
        q = self._check_q(q_rad)
        o = self.dh.theta_offset_rad
        frames: list = []
        self._fk_flange_cols(q, frames)
        p5x, p5y = frames[5][3], frames[5][4]      # origin of DH frame 5: the wrist centre
        t1 = q[0] + o[0]
        x1p5 = abs(math.cos(t1) * p5x + math.sin(t1) * p5y)   # x1 = (cos t1, sin t1, 0) in the arm base
        R = math.hypot(p5x, p5y)
        return {"wrist": abs(math.sin(q[4] + o[4])), "elbow": abs(math.sin(q[2] + o[2])),
                "shoulder": x1p5 / R if R > 0.0 else 0.0, "shoulder_m": x1p5}

    # ----------------------------------------------------------------------- joint limits --
    def within_limits(self, q_rad) -> bool:
        q = np.asarray(q_rad, dtype=float)
        return bool(np.all(q >= self.q_min_rad) and np.all(q <= self.q_max_rad))

    def representations(self, q_rad) -> np.ndarray:
        """All ``q + 2 pi k`` (per joint) inside this arm's limits, shape (M, n)."""
        return representations(q_rad, self.q_min_rad, self.q_max_rad)

    def nearest_representation(self, q_rad, target_rad) -> np.ndarray | None:
        """The representation of ``q_rad`` inside the limits nearest ``target_rad`` per joint."""
        return nearest_representation(q_rad, target_rad, self.q_min_rad, self.q_max_rad)

    # ------------------------------------------------------------------------------------ IK --
    def _require_ik(self) -> _URStructure:
        if self._ur is None:
            raise ConfigError("this ArmKinematics was built with analytic_ik=False: no analytic IK",
                              field="analytic_ik", value=False)
        return self._ur

    def _setup_ik(self) -> None:
        ur = self._ur
        if ur is None:
            return
        G = ur.trailing @ self.T_flange_tool  # flange' -> tool
        self._Ginv = _rigid_inverse(G)
        self._Minv = _rigid_inverse(self.T_base_arm_base)
        eye = np.eye(3)
        self._m_rot_identity = bool(np.array_equal(self.T_base_arm_base[:3, :3], eye))
        sx, sy, sz = (float(v) for v in self.T_base_arm_base[:3, 3])
        self._m_shift = (sx, sy, sz)
        self._g_identity = bool(np.array_equal(G, np.eye(4)))
        off = self.dh.theta_offset_rad
        a2, a3 = ur.a2, ur.a3
        tol = self.tolerances
        rmax, rmin = abs(a2) + abs(a3), abs(abs(a2) - abs(a3))
        two_a2a3 = 2.0 * abs(a2 * a3)
        # the 2-link part: sin^2 q3 = (rmax^2 - r^2)(r^2 - rmin^2) / (2 a2 a3)^2, so the two elbow
        # roots are distinct iff that product exceeds e2lim; r^2 in [lo_c2, hi_c2] gives
        # |sin q3| >= 2 elbow_rad (where the wrist-singular q6 is put when the reference does not reach)
        half_c = two_a2a3 * math.sqrt(1.0 - (2.0 * tol.elbow_rad) ** 2)
        self._ikc = (ur.e1, ur.e4, ur.e5, ur.e4 * ur.e5, ur.d1, ur.D, abs(ur.D), ur.d5, ur.d6, a2, a3,
                     a2 * a2 + a3 * a3, 1.0 / (2.0 * a2 * a3), rmax, rmin, off, all(o == 0.0 for o in off),
                     tol.reach_m, tol.wrist_rad, tol.shoulder_rad, tol.fk_residual,
                     rmax * rmax, rmin * rmin, (two_a2a3 * tol.elbow_rad) ** 2, 1.0 / two_a2a3,
                     a2 * a2 - a3 * a3, 1.0 / (2.0 * a2),
                     a2 * a2 + a3 * a3 - half_c, a2 * a2 + a3 * a3 + half_c, tol.wrist_rad * abs(ur.d5))

    def _flange_pose(self, T, check: bool) -> _Pose12:
        """Validate ``T_base_tool`` and return the wrist flange pose F as 12 floats
        (x col, y col, z col, p) in the arm base frame."""
        if isinstance(T, np.ndarray):
            if T.shape != (4, 4):
                raise InputError(f"T_base_tool has shape {T.shape}: must be (4, 4)", field="T_base_tool",
                                 value=T.tolist() if T.size <= 16 else None)
            rows = T.tolist()
        else:
            try:
                rows = [list(map(float, r)) for r in T]
            except (TypeError, ValueError):
                raise InputError("T_base_tool must be a 4x4 array of numbers", field="T_base_tool",
                                 value=repr(T)) from None
            if len(rows) != 4 or any(len(r) != 4 for r in rows):
                raise InputError("T_base_tool must be 4x4", field="T_base_tool", value=rows)
        (xx, yx, zx, px), (xy, yy, zy, py), (xz, yz, zz, pz), last = rows
        if not math.isfinite(xx + yx + zx + px + xy + yy + zy + py + xz + yz + zz + pz):
            raise InputError(f"T_base_tool is not finite: {rows}", field="T_base_tool", value=rows)
        if check:
            if last != [0.0, 0.0, 0.0, 1.0]:
                raise InputError(f"T_base_tool bottom row is {last}: must be [0, 0, 0, 1]", field="T_base_tool",
                                 value=rows)
            err = max(abs(xx * xx + xy * xy + xz * xz - 1.0), abs(yx * yx + yy * yy + yz * yz - 1.0),
                      abs(zx * zx + zy * zy + zz * zz - 1.0), abs(xx * yx + xy * yy + xz * yz),
                      abs(xx * zx + xy * zy + xz * zz), abs(yx * zx + yy * zy + yz * zz),
                      # z must be x cross y (rules out reflections)
                      abs(xy * yz - xz * yy - zx), abs(xz * yx - xx * yz - zy), abs(xx * yy - xy * yx - zz))
            if err > self.tolerances.orthonormal:
                raise InputError(f"T_base_tool rotation is not a proper orthonormal matrix (error {err:.3g} > "
                                 f"tolerances.orthonormal = {self.tolerances.orthonormal:g})", field="T_base_tool",
                                 value=rows)
        if self._g_identity and self._m_rot_identity:
            mx, my, mz = self._m_shift
            return xx, xy, xz, yx, yy, yz, zx, zy, zz, px - mx, py - my, pz - mz
        F = self._Minv @ np.array(rows) @ self._Ginv
        (xx, yx, zx, px), (xy, yy, zy, py), (xz, yz, zz, pz), _ = F.tolist()
        return xx, xy, xz, yx, yy, yz, zx, zy, zz, px, py, pz

    def _solve(self, xx: float, xy: float, xz: float, yx: float, yy: float, yz: float, zx: float, zy: float,
               zz: float, px: float, py: float, pz: float, ref: Sequence[float]) -> tuple[list, float, int]:
        """The analytic IK core (pure-Python scalar code, written for speed; the maths is in the
        module docstring). The second wrist branch is the wrist flip of the first,
        ``(theta4 + pi, -theta5, theta6 + pi)``: its frame 4 is the first one's rotated by pi
        about z4's normal, so ``x4 -> -x4``, ``z4 -> -z4``, the rest follows by sign changes.
        :meth:`_solve_batch` evaluates every quantity a decision is made on with the same
        operations in the same order (so both decide alike on the same pose).

        Returns (solutions, excess_m, n_rejected); each solution is
        ``((q1, ..., q6), branch, flags, residual)``."""
        (e1, e4, e5, e45, d1, D, absD, d5, d6, a2, a3, a2a3sq, inv2a2a3, rmax, rmin, off, zero_off,
         reach, tol_w, tol_sh, vtol, rmax2, rmin2, e2lim, inv2abs, a2a3d, inv2a2, lo_c2, hi_c2, tol_wd5) = self._ikc
        sqrt, atan2, cos, sin, rem, copysign = math.sqrt, math.atan2, math.cos, math.sin, math.remainder, math.copysign
        pi, two_pi = math.pi, _TWO_PI
        out: list = []
        excess = math.inf
        rejected = 0
        # 1. wrist centre and q1
        p5x, p5y, p5z = px - d6 * zx, py - d6 * zy, pz - d6 * zz
        R2 = p5x * p5x + p5y * p5y
        R = sqrt(R2)
        sh = R - absD
        # out of reach at the shoulder: the wrist centre is inside the cylinder R < |D|. The rest
        # is still evaluated (at the nearest q1, on the cylinder) to tell how far out of reach.
        es = -sh if sh < -reach else 0.0
        eD = e1 * D
        if R <= reach:       # on the q1 axis (D = 0; else out of reach): q1 is free
            t1 = ref[0] + off[0]
            shoulders: tuple = ((0, cos(t1), sin(t1), _SHOULDER | _REF),)
        elif sh > 0.0:
            # the two roots are +-gamma about the merge point, sin gamma = k / R, k = |x1 . p5|
            k = sqrt(sh * (R + absD))
            inv = 1.0 / R2
            if k > tol_sh * R:
                shoulders = ((0, (p5x * k - p5y * eD) * inv, (p5y * k + p5x * eD) * inv, 0),
                             (4, (-p5x * k - p5y * eD) * inv, (-p5y * k + p5x * eD) * inv, 0))
            else:
                shoulders = ((0, (p5x * k - p5y * eD) * inv, (p5y * k + p5x * eD) * inv, _SHOULDER),)
        else:                # on (or within reach_m inside) the cylinder R = |D|: x1 normal to p5
            g = (1.0 if eD >= 0.0 else -1.0) / R
            shoulders = ((0, -p5y * g, p5x * g, _SHOULDER),)
        pz1 = e1 * (p5z - d1)          # frame-1 y of the wrist centre (same for every q1)
        ed5 = e1 * d5
        for b1, c1, s1, f1 in shoulders:
            th1 = atan2(s1, c1)
            z1x, z1y = e1 * s1, -e1 * c1
            # 2. z1 seen from the flange -> q5, q6
            xz1 = z1x * xx + z1y * xy
            yz1 = z1x * yx + z1y * yy
            zz1 = z1x * zx + z1y * zy
            c5 = -e45 * zz1
            s5 = sqrt(xz1 * xz1 + yz1 * yz1)
            P = c1 * p5x + s1 * p5y
            if s5 > tol_w:
                i5 = 1.0 / s5
                c6 = e4 * xz1 * i5
                s6 = -e4 * yz1 * i5
                f5 = f1
                flip = True
            else:
                # wrist singular: frame 4's origin is on a circle of radius d5 about the wrist
                # centre, r^2(theta6) = A - M cos(theta6 - psi) (module docstring, step 2)
                s5 = 0.0
                c5 = 1.0 if c5 >= 0.0 else -1.0
                f5 = f1 | _WRIST | _REF
                flip = False
                t6 = ref[5] + off[5]
                c6, s6 = cos(t6), sin(t6)
                a = (e5 * d5) * (P * (c1 * yx + s1 * yy) + pz1 * (e1 * yz))
                b = (e5 * d5) * (P * (c1 * xx + s1 * xy) + pz1 * (e1 * xz))
                A = P * P + pz1 * pz1 + d5 * d5
                r2_t = A - 2.0 * (a * c6 + b * s6)
                if not lo_c2 <= r2_t <= hi_c2:
                    M = 2.0 * sqrt(a * a + b * b)
                    t, ok = _nearest_on_circle(t6, r2_t, a, b, A, M, lo_c2, hi_c2)   # both elbow branches
                    if not ok:
                        if rmin2 <= r2_t <= rmax2:
                            t = t6
                        else:   # the nearest q6 that reaches at all (or, if none, the nearest miss)
                            t = _nearest_on_circle(t6, r2_t, a, b, A, M, rmin2, rmax2)[0]
                    if t != t6:
                        c6, s6 = cos(t), sin(t)
            th5 = atan2(s5, c5)
            th6 = atan2(s6, c6)
            # 3. frame 4: x4 = c5 (c6 x - s6 y) + e5 s5 z, z4 = e5 (s6 x + c6 y), o4 = p5 - d5 z4
            es5 = e5 * s5
            x4x = c5 * (c6 * xx - s6 * yx) + es5 * zx
            x4y = c5 * (c6 * xy - s6 * yy) + es5 * zy
            x4z = c5 * (c6 * xz - s6 * yz) + es5 * zz
            z4x = e5 * (s6 * xx + c6 * yx)
            z4y = e5 * (s6 * xy + c6 * yy)
            z4z = e5 * (s6 * xz + c6 * yz)
            # T14 = A1^-1 T04: theta234 and the planar target (qx, qy) = (P -+ Bx, pz1 -+ By)
            th234 = atan2(e1 * x4z, c1 * x4x + s1 * x4y)
            Bx = d5 * (c1 * z4x + s1 * z4y)
            By = ed5 * z4z
            # residual of the branch-level parts of T14 (p_z = D, R14[2,0] = 0, column 1 = e4 z)
            eb = abs(z1x * p5x + z1y * p5y - D) + abs(d5 * (z1x * z4x + z1y * z4y))
            v = abs(z1x * x4x + z1y * x4y)
            if v > eb:
                eb = v
            v = abs(s5 * c6 - e4 * xz1) + abs(s5 * s6 + e4 * yz1) + abs(e5 * c5 + e4 * zz1)
            if v > eb:
                eb = v
            if flip:
                f6 = th6 - copysign(pi, th6)
                f234 = th234 - copysign(pi, th234)
                wrists: tuple = ((b1, th5, th6, th234, P - Bx, pz1 - By),
                                 (b1 + 2, -th5, f6, f234, P + Bx, pz1 + By))
            else:
                wrists = ((b1, th5, th6, th234, P - Bx, pz1 - By),)
            for b, t5, t6, t234, qx, qy in wrists:
                # 4. the planar 2-link part: q3, q2, then q4
                r2 = qx * qx + qy * qy
                r = sqrt(r2)
                far = r - rmax
                near = rmin - r
                ebb = eb
                if far > reach or near > reach or es:
                    adj = None
                    if flip and not es and s5 * (far if far > reach else near) <= tol_wd5:
                        # near the wrist singularity the pose fixes q6 only to ~1e-16 / |sin q5|: the
                        # miss may be the rounding's; move q6 along the circle if that costs <= wrist_rad
                        sgn = -1.0 if b & 2 else 1.0
                        adj = self._near_wrist_q6(t6, sgn * c6, sgn * s6, c5, sgn * s5, c1, s1, P, pz1, p5x, p5y,
                                                  xz1, yz1, zz1, xx, xy, xz, yx, yy, yz, zx, zy, zz)
                        if adj is not None:
                            t6, t234, qx, qy, ebb = adj
                            r2 = qx * qx + qy * qy
                            r = sqrt(r2)
                            far = r - rmax
                            near = rmin - r
                    if adj is None or far > reach or near > reach:
                        # how far out of reach: the planar miss (in the arm plane) and the shoulder
                        # miss (along z1, normal to it) are orthogonal
                        ep = far if far > reach else (near if near > reach else 0.0)
                        v = sqrt(ep * ep + es * es)
                        if v < excess:
                            excess = v
                        continue
                # sin q3 from the product form (no cancellation in r^2 - rmin^2 when rmin = 0)
                pr = (rmax2 - r2) * (r2 - rmin2)
                if pr > e2lim and r > reach:       # two elbow roots (then |cos q3| < 1)
                    s3 = sqrt(pr) * inv2abs
                    t3 = atan2(s3, (r2 - a2a3sq) * inv2a2a3)
                    phi = atan2(qy, qx)
                    beta = atan2(a3 * s3, (r2 + a2a3d) * inv2a2)     # (r2 + a2^2 - a3^2) / (2 a2) = a2 + a3 c3
                    elbows: tuple = ((b, t3, phi - beta, f5), (b + 1, -t3, phi + beta, f5))
                else:
                    c3 = (r2 - a2a3sq) * inv2a2a3
                    c3 = 1.0 if c3 > 1.0 else (-1.0 if c3 < -1.0 else c3)
                    s3 = sqrt(pr) * inv2abs if pr > 0.0 else 0.0
                    t3 = atan2(s3, c3)
                    if r > reach:   # |sin q3| <= elbow_rad: the two roots are one; the b3 = 0 one as computed
                        beta = atan2(a3 * s3, (r2 + a2a3d) * inv2a2)
                        elbows = ((b, t3, atan2(qy, qx) - beta, f5 | _ELBOW),)
                    else:  # folded onto joint 2 (|a2| = |a3|): q2 is arbitrary
                        elbows = ((b, t3, ref[1] + off[1], f5 | _ELBOW | _REF),)
                for bb, t3, t2, f in elbows:
                    t23 = t2 + t3
                    # FK of the planar part with the returned angles
                    err = abs(a2 * cos(t2) + a3 * cos(t23) - qx) + abs(a2 * sin(t2) + a3 * sin(t23) - qy)
                    if ebb > err:
                        err = ebb
                    if err > vtol:
                        rejected += 1
                        continue
                    if zero_off:
                        out.append(((th1, rem(t2, two_pi), t3, rem(t234 - t23, two_pi), t5, t6), bb, f, err))
                    else:
                        out.append(((rem(th1 - off[0], two_pi), rem(t2 - off[1], two_pi), rem(t3 - off[2], two_pi),
                                     rem(t234 - t23 - off[3], two_pi), rem(t5 - off[4], two_pi),
                                     rem(t6 - off[5], two_pi)), bb, f, err))
        return out, excess, rejected

    def _near_wrist_q6(self, t6: float, c6: float, s6: float, c5: float, s5: float, c1: float, s1: float, P: float,
                       pz1: float, p5x: float, p5y: float, xz1: float, yz1: float, zz1: float, xx: float, xy: float,
                       xz: float, yx: float, yy: float, yz: float, zx: float, zy: float,
                       zz: float) -> tuple[float, float, float, float, float] | None:
        """One wrist branch (``theta6 = t6``, its ``(c6, s6)``, signed ``s5``) whose 2-link target
        misses: the nearest theta6 on the circle ``r^2(theta6)`` (as at the singularity) at which
        it reaches, if moving there turns the tool by at most ``wrist_rad`` (about
        ``|s5| |dtheta6|``); then ``(theta6, theta234, qx, qy, branch residual)`` of the moved
        branch, else None. :meth:`_solve_batch` does the same arithmetic."""
        (e1, e4, e5, _, _, D, _, d5, _, _, _, _, _, _, _, _, _, _, tol_w, _, _, rmax2, rmin2, _, _, _, _,
         lo_c2, hi_c2, _) = self._ikc
        a = (e5 * d5) * (P * (c1 * yx + s1 * yy) + pz1 * (e1 * yz))
        b = (e5 * d5) * (P * (c1 * xx + s1 * xy) + pz1 * (e1 * xz))
        A = P * P + pz1 * pz1 + d5 * d5
        r2_t = A - 2.0 * (a * c6 + b * s6)
        if lo_c2 <= r2_t <= hi_c2:
            return None
        M = 2.0 * math.sqrt(a * a + b * b)
        t, ok = _nearest_on_circle(t6, r2_t, a, b, A, M, lo_c2, hi_c2)
        if not ok:
            if rmin2 <= r2_t <= rmax2:
                return None
            t, ok = _nearest_on_circle(t6, r2_t, a, b, A, M, rmin2, rmax2)
            if not ok:
                return None
        d = t - t6
        d = d - _TWO_PI * round(d / _TWO_PI)
        if not abs(s5) * abs(d) <= tol_w:
            return None
        c6, s6 = math.cos(t), math.sin(t)
        es5 = e5 * s5
        x4x = c5 * (c6 * xx - s6 * yx) + es5 * zx
        x4y = c5 * (c6 * xy - s6 * yy) + es5 * zy
        x4z = c5 * (c6 * xz - s6 * yz) + es5 * zz
        z4x = e5 * (s6 * xx + c6 * yx)
        z4y = e5 * (s6 * xy + c6 * yy)
        z4z = e5 * (s6 * xz + c6 * yz)
        z1x, z1y = e1 * s1, -e1 * c1
        eb = abs(z1x * p5x + z1y * p5y - D) + abs(d5 * (z1x * z4x + z1y * z4y))
        eb = max(eb, abs(z1x * x4x + z1y * x4y))
        eb = max(eb, abs(s5 * c6 - e4 * xz1) + abs(s5 * s6 + e4 * yz1) + abs(e5 * c5 + e4 * zz1))
        return (math.atan2(s6, c6), math.atan2(e1 * x4z, c1 * x4x + s1 * x4y), P - d5 * (c1 * z4x + s1 * z4y),
                pz1 - (e1 * d5) * z4z, eb)

    def _raise_none(self, excess: float, rejected: int) -> None:
        if rejected and not math.isfinite(excess):
            raise KinematicsError(f"all {rejected} IK candidates failed FK verification (tolerances.fk_residual = "
                                  f"{self.tolerances.fk_residual:g}); the pose is numerically degenerate",
                                  field="T_base_tool")
        raise UnreachableError(f"T_base_tool is out of the arm's reach by {excess:.6g} m (the target position "
                               "would have to move that far, orientation fixed)", distance_m=excess,
                               field="T_base_tool")

    def ik(self, T_base_tool, *, q_ref_rad=None, check: bool = True) -> IKResult:
        """All analytic IK solutions of ``T_base_tool`` ((4, 4)), each verified by FK.

        ``q_ref_rad`` (6,): where the pose leaves an angle undetermined (singularities) it is taken
        from here (default zeros) and the solution is flagged. ``check``: validate that the
        rotation is orthonormal (finiteness is always checked).

        Raises :class:`UnreachableError` if no solution exists. Its ``distance_m`` is how far
        the target *position* is out of reach for its orientation: over the solution branches,
        the smallest ``hypot(e_shoulder, e_planar)``, where ``e_shoulder`` is how far the wrist
        centre is inside the shoulder cylinder ``R < |D|`` (a miss along z1) and ``e_planar`` how
        far frame 4's origin is outside the 2-link annulus ``||a2|-|a3|| <= r <= |a2|+|a3|`` (a
        miss in the arm plane, evaluated at the nearest q1). The two are orthogonal, so this is
        the length of the translation that fixes both for that branch; it is exact when one
        of them is zero and a close estimate otherwise.
        """
        self._require_ik()
        F = self._flange_pose(T_base_tool, check)
        ref = (0.0,) * 6 if q_ref_rad is None else self._check_q(q_ref_rad, "q_ref_rad")
        sols, excess, rejected = self._solve(*F, ref)
        if not sols:
            self._raise_none(excess, rejected)
        flags = 0
        for e in sols:
            flags |= e[2]
        return IKResult(tuple(sols), _IKFLAGS[flags], rejected)

    def ik_raw(self, T_base_tool, q_ref_rad=None, check: bool = False) -> list:
        """The fast path of :meth:`ik`: a list of ``((q1..q6), branch, flags_int, residual)``
        tuples. Same verification and errors; the orthonormality check is off by default."""
        F = self._flange_pose(T_base_tool, check)
        sols, excess, rejected = self._solve(*F, (0.0,) * 6 if q_ref_rad is None else q_ref_rad)
        if not sols:
            self._raise_none(excess, rejected)
        return sols

    # ----------------------------------------------------------------------------- batched IK --
    def ik_batch(self, T_base_tool, *, q_ref_rad=None, verify: bool = True, chunk: int = 4096) -> IKBatch:
        """Vectorised IK of (N, 4, 4) poses -> :class:`IKBatch` with (N, 8, 6) solutions and a
        validity mask; slot j is branch j (merged branches at singularities: only slot b = 0).
        Same maths, tolerances, verification and singular conventions as :meth:`ik`.
        ``q_ref_rad``: (6,) or (N, 6). Does not check orthonormality (finiteness is checked).

        ``verify=False`` skips the per-solution part of the FK verification (the planar 2-link
        residual, which needs cos/sin of every q2 - at about 16 ns per element numpy's float64
        sin/cos are the most expensive step here); the branch-level residual and all reach and
        singularity tests are still applied. ``residual`` then holds the branch-level part only."""
        self._require_ik()
        T = check_matrix_stack(T_base_tool, (4, 4), "T_base_tool")
        N = T.shape[0]
        if q_ref_rad is None:
            ref = np.broadcast_to(np.zeros(6), (N, 6))
        else:
            ref = np.asarray(q_ref_rad, dtype=float)
            if ref.shape == (6,):
                ref = np.broadcast_to(ref, (N, 6))
            if ref.shape != (N, 6) or not np.isfinite(ref).all():
                raise InputError(f"q_ref_rad has shape {ref.shape}: must be finite, (6,) or ({N}, 6)",
                                 field="q_ref_rad", value=None)
        shift = (0.0, 0.0, 0.0)
        if not (self._g_identity and self._m_rot_identity):
            T = self._Minv @ T @ self._Ginv
        else:
            shift = self._m_shift
        q = np.empty((N, 8, 6))
        valid = np.empty((N, 8), dtype=bool)
        flags = np.empty((N, 8), dtype=np.uint8)
        resid = np.empty((N, 8))
        excess = np.empty(N)
        chunk = max(int(chunk), 1)
        with np.errstate(all="ignore"):
            for s in range(0, N, chunk):
                e = min(N, s + chunk)
                self._solve_batch(T[s:e], ref[s:e], q[s:e], valid[s:e], flags[s:e], resid[s:e], excess[s:e], verify,
                                  shift)
        for a in (q, valid, flags, resid, excess):
            a.setflags(write=False)
        return IKBatch(q, valid, flags, resid, excess)

    def _solve_batch(self, T: np.ndarray, ref: np.ndarray, q_out: np.ndarray, valid_out: np.ndarray,
                     flags_out: np.ndarray, resid_out: np.ndarray, excess_out: np.ndarray, verify: bool,
                     shift: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Vectorised :meth:`_solve` over n poses. Branch-major layout: arrays are (n,) per pose,
        (2, n) per q1 root, (2, 2, n) per (q1, q5) and (2, 2, 2, n) = (b1, b5, b3, n) per solution;
        the wrist flip gives the b5 = 1 half from the b5 = 0 half by sign changes. Every quantity
        a decision is made on is computed with the same operations, in the same order, as in
        :meth:`_solve`."""
        (e1, e4, e5, e45, d1, D, absD, d5, d6, a2, a3, a2a3sq, inv2a2a3, rmax, rmin, off, zero_off,
         reach, tol_w, tol_sh, vtol, rmax2, rmin2, e2lim, inv2abs, a2a3d, inv2a2, lo_c2, hi_c2, tol_wd5) = self._ikc
        n = T.shape[0]
        C = np.ascontiguousarray(T.reshape(n, 16)[:, :12].T)   # (12, n): rows of T
        xx, yx, zx, px, xy, yy, zy, py, xz, yz, zz, pz = C
        sg = np.array([[1.0], [-1.0]])                          # (2, 1): + / - root
        # 1. q1
        p5x = (px - shift[0]) - d6 * zx
        p5y = (py - shift[1]) - d6 * zy
        p5z = (pz - shift[2]) - d6 * zz
        R2 = p5x * p5x + p5y * p5y
        R = np.sqrt(R2)
        sh = R - absD
        eD = e1 * D
        k = np.sqrt(np.maximum(sh * (R + absD), 0.0))
        inv = 1.0 / R2
        kk = sg * k                                              # (2, n)
        c1 = (p5x * kk - p5y * eD) * inv
        s1 = (p5y * kk + p5x * eD) * inv
        sh_deg = R <= reach                                      # q1 free (from the reference)
        sh_ok = sh >= -reach
        sh_two = (sh > 0.0) & (k > tol_sh * R) & ~sh_deg
        es = np.maximum(-sh, 0.0) * ~sh_ok     # shoulder miss (m), evaluated at the nearest q1
        f1 = np.zeros(n, dtype=np.uint8)
        ok1 = np.empty((2, n), dtype=bool)
        ok1[0] = sh_ok
        ok1[1] = sh_two
        if not sh_two.all():
            on_cyl = (sh <= 0.0) & ~sh_deg
            g = (1.0 if eD >= 0.0 else -1.0) / R
            t1 = ref[:, 0] + off[0]
            c1[0] = np.where(on_cyl, -p5y * g, np.where(sh_deg, np.cos(t1), c1[0]))
            s1[0] = np.where(on_cyl, p5x * g, np.where(sh_deg, np.sin(t1), s1[0]))
            f1 |= np.where(sh_two, 0, _SHOULDER).astype(np.uint8) | np.where(sh_deg, _REF, 0).astype(np.uint8)
        th1 = np.arctan2(s1, c1)
        # 2. q5, q6 (per q1 root)
        z1x, z1y = e1 * s1, -e1 * c1
        xz1 = z1x * xx + z1y * xy
        yz1 = z1x * yx + z1y * yy
        zz1 = z1x * zx + z1y * zy
        c5 = -e45 * zz1
        s5 = np.sqrt(xz1 * xz1 + yz1 * yz1)
        i5 = 1.0 / s5
        c6 = (e4 * xz1) * i5
        s6 = (-e4 * yz1) * i5
        P = c1 * p5x + s1 * p5y
        pz1 = e1 * (p5z - d1)
        w_two = s5 > tol_w                                        # (2, n)
        f5 = np.broadcast_to(f1, (2, n))
        if not w_two.all():
            # wrist singular: q6 from the reference if it reaches with both elbow branches, else
            # the nearest q6 that does, else the nearest that reaches at all (as in _solve)
            sing = ~w_two
            cols = [np.broadcast_to(v, (2, n))[sing] for v in (xx, xy, xz, yx, yy, yz, pz1)]
            sxx, sxy, sxz, syx, syy, syz, spz1 = cols
            sc1, ss1, sP = c1[sing], s1[sing], P[sing]
            t6 = np.broadcast_to(ref[:, 5] + off[5], (2, n))[sing]
            ct, st = np.cos(t6), np.sin(t6)
            a = (e5 * d5) * (sP * (sc1 * syx + ss1 * syy) + spz1 * (e1 * syz))
            b = (e5 * d5) * (sP * (sc1 * sxx + ss1 * sxy) + spz1 * (e1 * sxz))
            A = sP * sP + spz1 * spz1 + d5 * d5
            r2_t = A - 2.0 * (a * ct + b * st)
            M = 2.0 * np.sqrt(a * a + b * b)
            in_c = (lo_c2 <= r2_t) & (r2_t <= hi_c2)
            in_e = (rmin2 <= r2_t) & (r2_t <= rmax2)
            t_c, ok_c = _nearest_on_circle_batch(t6, r2_t, a, b, A, M, lo_c2, hi_c2)
            t_e = _nearest_on_circle_batch(t6, r2_t, a, b, A, M, rmin2, rmax2)[0]
            t = np.where(in_c, t6, np.where(ok_c, t_c, np.where(in_e, t6, t_e)))
            moved = t != t6
            c6[sing] = np.where(moved, np.cos(t), ct)
            s6[sing] = np.where(moved, np.sin(t), st)
            s5 = np.where(w_two, s5, 0.0)
            c5 = np.where(w_two, c5, np.where(c5 >= 0.0, 1.0, -1.0))
            f5 = f5 | np.where(w_two, 0, _WRIST | _REF).astype(np.uint8)
        th5 = np.arctan2(s5, c5)
        th6 = np.arctan2(s6, c6)
        # 3. frame 4 (b5 = 0; b5 = 1 is its flip)
        es5 = e5 * s5
        x4x = c5 * (c6 * xx - s6 * yx) + es5 * zx
        x4y = c5 * (c6 * xy - s6 * yy) + es5 * zy
        x4z = c5 * (c6 * xz - s6 * yz) + es5 * zz
        z4x = e5 * (s6 * xx + c6 * yx)
        z4y = e5 * (s6 * xy + c6 * yy)
        z4z = e5 * (s6 * xz + c6 * yz)
        th234 = np.arctan2(e1 * x4z, c1 * x4x + s1 * x4y)
        Bx = d5 * (c1 * z4x + s1 * z4y)
        By = (e1 * d5) * z4z
        eb = np.abs(z1x * p5x + z1y * p5y - D) + np.abs(d5 * (z1x * z4x + z1y * z4y))
        eb = np.maximum(eb, np.abs(z1x * x4x + z1y * x4y))
        eb = np.maximum(eb, np.abs(s5 * c6 - e4 * xz1) + np.abs(s5 * s6 + e4 * yz1) + np.abs(e5 * c5 + e4 * zz1))
        # (2, 2, n): b1, b5
        qx = P[:, None] - sg * Bx[:, None]
        qy = pz1 - sg * By[:, None]
        pi = math.pi
        th5w = np.stack([th5, -th5], axis=1)
        th6w = np.stack([th6, th6 - np.copysign(pi, th6)], axis=1)
        th234w = np.stack([th234, th234 - np.copysign(pi, th234)], axis=1)
        ok5 = np.stack([ok1, ok1 & w_two], axis=1)
        # 4. planar part
        r2 = qx * qx + qy * qy
        r = np.sqrt(r2)
        far = r - rmax
        near = rmin - r
        reach_ok = (far <= reach) & (near <= reach)
        eb5 = np.broadcast_to(eb[:, None, :], (2, 2, n))
        retry = ~reach_ok & ok5 & w_two[:, None, :]          # (ok5 implies the shoulder reaches)
        if retry.any():
            retry &= s5[:, None, :] * np.where(far > reach, far, near) <= tol_wd5
        if retry.any():   # near the wrist singularity: as _solve's _near_wrist_q6, elementwise
            i1, i5, j = np.nonzero(retry)
            sgn = np.where(i5 == 1, -1.0, 1.0)
            gx = [v[j] for v in (xx, xy, xz, yx, yy, yz, zx, zy, zz, pz1, p5x, p5y)]
            rxx, rxy, rxz, ryx, ryy, ryz, rzx, rzy, rzz, rpz1, rp5x, rp5y = gx
            rc1, rs1, rP, rc5 = c1[i1, j], s1[i1, j], P[i1, j], c5[i1, j]
            rs5 = sgn * s5[i1, j]
            rc6, rs6 = sgn * c6[i1, j], sgn * s6[i1, j]
            t6r = th6w[i1, i5, j]
            a = (e5 * d5) * (rP * (rc1 * ryx + rs1 * ryy) + rpz1 * (e1 * ryz))
            b = (e5 * d5) * (rP * (rc1 * rxx + rs1 * rxy) + rpz1 * (e1 * rxz))
            A = rP * rP + rpz1 * rpz1 + d5 * d5
            r2_t = A - 2.0 * (a * rc6 + b * rs6)
            M = 2.0 * np.sqrt(a * a + b * b)
            in_c = (lo_c2 <= r2_t) & (r2_t <= hi_c2)
            in_e = (rmin2 <= r2_t) & (r2_t <= rmax2)
            t_c, ok_c = _nearest_on_circle_batch(t6r, r2_t, a, b, A, M, lo_c2, hi_c2)
            t_e, ok_e = _nearest_on_circle_batch(t6r, r2_t, a, b, A, M, rmin2, rmax2)
            t = np.where(ok_c, t_c, t_e)
            d = t - t6r
            d = d - _TWO_PI * np.round(d / _TWO_PI)
            acc = ~in_c & (ok_c | (~in_e & ok_e)) & (np.abs(rs5) * np.abs(d) <= tol_w)
            if acc.any():
                i1, i5, j, t = i1[acc], i5[acc], j[acc], t[acc]
                rxx, rxy, rxz, ryx, ryy, ryz, rzx, rzy, rzz, rpz1, rp5x, rp5y = (v[acc] for v in gx)
                rc1, rs1, rP, rc5, rs5 = rc1[acc], rs1[acc], rP[acc], rc5[acc], rs5[acc]
                rc6, rs6 = np.cos(t), np.sin(t)
                es5 = e5 * rs5
                x4x = rc5 * (rc6 * rxx - rs6 * ryx) + es5 * rzx
                x4y = rc5 * (rc6 * rxy - rs6 * ryy) + es5 * rzy
                x4z = rc5 * (rc6 * rxz - rs6 * ryz) + es5 * rzz
                z4x = e5 * (rs6 * rxx + rc6 * ryx)
                z4y = e5 * (rs6 * rxy + rc6 * ryy)
                z4z = e5 * (rs6 * rxz + rc6 * ryz)
                z1x, z1y = e1 * rs1, -e1 * rc1
                rxz1, ryz1, rzz1 = xz1[i1, j], yz1[i1, j], zz1[i1, j]
                e = np.abs(z1x * rp5x + z1y * rp5y - D) + np.abs(d5 * (z1x * z4x + z1y * z4y))
                e = np.maximum(e, np.abs(z1x * x4x + z1y * x4y))
                e = np.maximum(e, np.abs(rs5 * rc6 - e4 * rxz1) + np.abs(rs5 * rs6 + e4 * ryz1) +
                               np.abs(e5 * rc5 + e4 * rzz1))
                eb5 = eb5.copy()
                eb5[i1, i5, j] = e
                th6w[i1, i5, j] = np.arctan2(rs6, rc6)
                th234w[i1, i5, j] = np.arctan2(e1 * x4z, rc1 * x4x + rs1 * x4y)
                qx[i1, i5, j] = rP - d5 * (rc1 * z4x + rs1 * z4y)
                qy[i1, i5, j] = rpz1 - (e1 * d5) * z4z
                r2 = qx * qx + qy * qy
                r = np.sqrt(r2)
                far = r - rmax
                near = rmin - r
                reach_ok = (far <= reach) & (near <= reach)
        # as in _solve: two elbow roots where pr > e2lim (then |c3| < 1); merged (c3 clamped,
        # s3 = 0 where pr <= 0) where the target reaches but pr <= e2lim; elsewhere unused
        c3 = (r2 - a2a3sq) * inv2a2a3
        pr = (rmax2 - r2) * (r2 - rmin2)
        s3 = np.sqrt(pr) * inv2abs
        folded = r <= reach        # folded onto joint 2 (|a2| = |a3|): q2 is arbitrary, from the reference
        e_two = (pr > e2lim) & ~folded
        f3 = np.broadcast_to(f5[:, None], (2, 2, n))
        snap = reach_ok & ~e_two
        if snap.any():
            c3 = np.where(snap, np.minimum(np.maximum(c3, -1.0), 1.0), c3)
            s3 = np.where(snap & ~(pr > 0.0), 0.0, s3)
            f3 = f3 | np.where(snap, _ELBOW, 0).astype(np.uint8)
        th3 = np.arctan2(s3, c3)
        # q2 = atan2(s2, c2) with (c2, s2) = e^{i phi} e^{-i beta}, phi = atan2(qy, qx),
        # beta = atan2(+-a3 s3, a2 + a3 c3): a unit pair, so cos q2 = c2 and sin q2 = s2 to an ulp
        bx = (r2 + a2a3d) * inv2a2
        by = a3 * s3
        inv = 1.0 / (r * np.sqrt(bx * bx + by * by))
        qxi, qyi = qx * inv, qy * inv
        byE = by[:, :, None] * sg                                # (2, 2, 2, n): b1, b5, b3
        c2 = (qxi * bx)[:, :, None] + qyi[:, :, None] * byE
        s2 = (qyi * bx)[:, :, None] - qxi[:, :, None] * byE
        if folded.any():
            t2 = ref[:, 1] + off[1]
            c2 = np.where(folded[:, :, None], np.cos(t2), c2)
            s2 = np.where(folded[:, :, None], np.sin(t2), s2)
            f3 = f3 | np.where(folded, _REF, 0).astype(np.uint8)
        th2e = np.arctan2(s2, c2)
        th3e = np.stack([th3, -th3], axis=2)
        th4e = th234w[:, :, None] - (th2e + th3e)
        ok = (ok5 & reach_ok)[:, :, None] & np.stack([np.ones_like(e_two), e_two], axis=2)
        if verify:
            # FK of the planar part with (cos, sin) of the returned q2 and q3 (angle-sum formulas)
            c3e = c3[:, :, None]
            s3e = s3[:, :, None] * sg
            err = np.abs(a2 * c2 + a3 * (c2 * c3e - s2 * s3e) - qx[:, :, None]) + \
                np.abs(a2 * s2 + a3 * (s2 * c3e + c2 * s3e) - qy[:, :, None])
            err = np.maximum(err, eb5[:, :, None])
            ok &= err <= vtol
        else:
            err = np.broadcast_to(eb5[:, :, None], (2, 2, 2, n))
        # 5. the angles, wrapped, as (6, 8, n)
        Q = np.empty((6, 2, 2, 2, n))
        Q[0] = th1[:, None, None]
        Q[1] = th2e
        Q[2] = th3e
        Q[3] = th4e
        Q[4] = th5w[:, :, None]
        Q[5] = th6w[:, :, None]
        if not zero_off:
            Q -= np.asarray(off).reshape(6, 1, 1, 1, 1)
            Q -= _TWO_PI * np.round(Q / _TWO_PI)
        else:
            Q[3] -= _TWO_PI * np.round(Q[3] / _TWO_PI)
        ok8 = ok.reshape(8, n)
        Q = Q.reshape(6, 8, n)  # type: ignore[assignment]  # numpy's shape types: same array, other view
        if not ok8.all():
            Q += np.where(ok8, 0.0, np.nan)
        q_out[:] = Q.transpose(2, 1, 0)
        valid_out[:] = ok8.T
        flags_out[:] = np.where(ok, f3[:, :, None], 0).reshape(8, n).T
        resid_out[:] = np.where(ok8, err.reshape(8, n), np.nan).T
        excess_out[:] = 0.0
        none = ~ok8.any(axis=0)
        if none.any():   # how far out of reach, over the evaluated branches
            ev1 = np.stack([np.ones(n, dtype=bool), sh_two])
            ev5 = np.stack([ev1, ev1 & w_two], axis=1)[..., none]
            fn, nn = far[..., none], near[..., none]
            ep = np.where(fn > reach, fn, np.where(nn > reach, nn, 0.0))     # as in _solve
            e2 = es[none]
            miss = np.where(ev5, np.sqrt(ep * ep + e2 * e2), np.inf).reshape(4, -1).min(axis=0)
            excess_out[none] = miss

