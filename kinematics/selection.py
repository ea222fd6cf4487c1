"""Choosing one IK solution per sample of a command stream (paper eqs 10-11, corrected).

The paper's cost for a candidate ``q`` given the two previous choices ``q1`` (at ``t - dt``) and
``q2`` (at ``t - 2 dt``) is printed as ``W = k1 (q - q1)^2 + k2 [q - (q1 + dt (q1 - q2))]^2``;
the ``dt`` factor is wrong (it mixes rad with rad*s). The linear extrapolation is

    q_pred = q1 + (q1 - q2)                        equal steps
    q_pred = q1 + (q1 - q2) / (t1 - t2) * (t - t1)  timestamps given (a velocity times dt)

and ``W = sum_j w_j [k1 (q_j - q1_j)^2 + k2 (q_j - q_pred_j)^2]`` with ``k1 + k2 = 1`` (eq. 11).
Angles are compared modulo 2 pi: each IK solution (angles in [-pi, pi]) is first moved, joint by
joint, to its representation ``q + 2 pi k`` inside the joint limits that minimises that joint's
term of ``W`` - the one nearest ``k1 q1 + k2 q_pred`` (the prediction itself when ``k2 = 1``) -
and the candidate of least ``W`` wins (ties: the lower branch number).

Branch-flip guard: if the winner moves any joint by more than ``max_step_rad`` from ``q1`` (L-inf)
the stream does not take it: it raises :class:`~ammr.errors.BranchFlipError` (``on_flip="raise"``)
or returns a result with ``accepted=False`` and :attr:`SelectFlag.STEP_LIMIT` (``on_flip="flag"``);
either way its state is unchanged, so the caller can hold the last command, re-plan, or
:meth:`IKStream.reset`. This is what catches a wrist/shoulder/elbow flip, a pose that jumped, and
a joint that would have to unwind because its limit is in the way.

Sans-IO: time comes in as ``time_s`` arguments (optional, but all or none); nothing here reads
a clock.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ammr.errors import BranchFlipError, ConfigError, InputError, KinematicsError
from ammr.kinematics._checks import check_vector
from ammr.kinematics.arm import ArmKinematics, IKFlag

__all__ = ["SelectFlag", "SelectionResult", "IKStream", "select_solution"]

_TWO_PI = 2.0 * math.pi


class SelectFlag(enum.IntFlag):
    NONE = 0
    #: The best candidate moves a joint by more than ``max_step_rad``: not accepted.
    STEP_LIMIT = 1
    #: The chosen branch differs from the previous one (normal when passing a singularity:
    #: through the wrist singularity the sign of sin q5, and so the branch number, changes).
    BRANCH_CHANGED = 2
    #: Fewer than two previous solutions: the prediction is the previous solution.
    NO_VELOCITY = 4
    #: Some IK solutions had no representation inside the joint limits and were not candidates.
    LIMITS_EXCLUDED = 8


@dataclass(frozen=True, slots=True)
class SelectionResult:
    """The stream's choice for one target.

    ``q_rad`` (6): the chosen joint angles (the in-limit representation; this is what to command
    when ``accepted``). ``branch``: its IK branch (0-7). ``cost``: ``W`` (rad^2). ``step_rad``: the
    largest |q - q_prev| and ``step_joint`` its joint (1-based). ``q_pred_rad``: the prediction
    used. ``ik_flags``: the chosen solution's :class:`IKFlag`. ``n_candidates``: solutions that
    had an in-limit representation.
    """

    q_rad: tuple[float, ...]
    accepted: bool
    branch: int
    cost: float
    step_rad: float
    step_joint: int
    q_pred_rad: tuple[float, ...]
    ik_flags: IKFlag
    flags: SelectFlag
    n_candidates: int
    time_s: float | None = None

    def array(self) -> np.ndarray:
        return np.array(self.q_rad)


def _nearest_joint(q: float, target: float, lo: float, hi: float) -> float | None:
    """The ``q + 2 pi k`` in [lo, hi] nearest ``target`` (None if there is none)."""
    c = q + _TWO_PI * round((target - q) / _TWO_PI)
    if c > hi:
        c -= _TWO_PI * math.ceil((c - hi) / _TWO_PI - 1e-12)
    if c < lo:
        c += _TWO_PI * math.ceil((lo - c) / _TWO_PI - 1e-12)
    return c if lo - 1e-12 <= c <= hi + 1e-12 else None


def _select(candidates, q1, qp, lo, hi, k1: float, k2: float, w) -> tuple[int, tuple[float, ...] | None, float, int]:
    """Scalar core of :func:`select_solution` (at most 8 x 6 numbers: plain floats beat numpy).
    Returns (index, representation, cost, number of candidates with an in-limit representation)."""
    best_i, best_rep, best_cost, n_ok = -1, None, math.inf, 0
    n = len(q1)
    for i, cand in enumerate(candidates):
        rep = []
        cost = 0.0
        for j in range(n):
            c = _nearest_joint(cand[j], k1 * q1[j] + k2 * qp[j], lo[j], hi[j])
            if c is None:
                break
            a, b = c - q1[j], c - qp[j]
            cost += w[j] * (k1 * a * a + k2 * b * b)
            rep.append(c)
        else:
            n_ok += 1
            if cost < best_cost:
                best_i, best_rep, best_cost = i, tuple(rep), cost
    return best_i, best_rep, best_cost, n_ok


def select_solution(candidates_rad, q_prev_rad, q_pred_rad, q_min_rad, q_max_rad, *, k1: float = 0.5,
                    k2: float = 0.5, weights=None) -> tuple[int, np.ndarray, float]:
    """The pure selection rule: candidates (M, n) in any representation -> (index of the best,
    its in-limit representation (n,), its cost W). Index -1 (and NaN, inf) if no candidate has a
    representation inside the limits. Ties go to the lower index."""
    q1 = np.asarray(q_prev_rad, dtype=float).tolist()
    Q = np.asarray(candidates_rad, dtype=float).reshape(-1, len(q1)).tolist()
    w = [1.0] * len(q1) if weights is None else np.asarray(weights, dtype=float).tolist()
    i, rep, cost, _ = _select(Q, q1, np.asarray(q_pred_rad, dtype=float).tolist(),
                              np.asarray(q_min_rad, dtype=float).tolist(), np.asarray(q_max_rad, dtype=float).tolist(),
                              k1, k2, w)
    if i < 0:
        return -1, np.full(len(q1), np.nan), math.inf
    return i, np.array(rep), cost


class IKStream:
    """Stateful (but pure) IK solution selection for a stream of target poses.

    ``arm``: the :class:`ArmKinematics`. ``q0_rad`` (6): the joint angles the stream starts from
    (e.g. the measured position; must be within the limits). ``k1``/``k2``: weights of the
    previous solution and of the prediction (``k2`` defaults to ``1 - k1``; both >= 0 and
    ``k1 + k2 = 1``). ``max_step_rad``: the branch-flip guard (L-inf per update). ``on_flip``:
    ``"raise"`` or ``"flag"``. ``time_s``: the time of ``q0_rad`` for a timed stream (then every
    :meth:`update` needs ``time_s``); ``None`` for equal steps. ``weights`` (6): per-joint weights
    of ``W`` (default ones).
    """

    def __init__(self, arm: ArmKinematics, q0_rad, *, k1: float = 0.5, k2: float | None = None,
                 max_step_rad: float = 0.5, on_flip: Literal["raise", "flag"] = "raise",
                 time_s: float | None = None, weights=None) -> None:
        if not isinstance(arm, ArmKinematics):
            raise ConfigError(f"arm = {arm!r}: must be an ArmKinematics", field="arm", value=repr(arm))
        arm._require_ik()
        self.arm = arm
        k1 = _weight(k1, "k1")
        k2 = 1.0 - k1 if k2 is None else _weight(k2, "k2")
        if abs(k1 + k2 - 1.0) > 1e-12:
            raise ConfigError(f"k1 + k2 = {k1} + {k2} = {k1 + k2!r}: must be 1 (paper eq. 11)", field="k2", value=k2)
        self.k1, self.k2 = k1, k2
        if not (isinstance(max_step_rad, (int, float)) and math.isfinite(max_step_rad) and max_step_rad > 0):
            raise ConfigError(f"max_step_rad = {max_step_rad!r}: must be a finite number > 0", field="max_step_rad",
                              value=max_step_rad)
        self.max_step_rad = float(max_step_rad)
        if on_flip not in ("raise", "flag"):
            raise ConfigError(f"on_flip = {on_flip!r}: must be 'raise' or 'flag'", field="on_flip", value=on_flip)
        self.on_flip = on_flip
        if weights is None:
            self.weights = np.ones(arm.n_joints)
        else:
            self.weights = check_vector(weights, arm.n_joints, "weights")
            if (self.weights < 0).any() or not (self.weights > 0).any():
                raise ConfigError(f"weights = {self.weights.tolist()}: must be >= 0, not all 0", field="weights",
                                  value=self.weights.tolist())
        self._lo = arm.q_min_rad.tolist()
        self._hi = arm.q_max_rad.tolist()
        self._w = self.weights.tolist()
        self._hist: list[tuple[float | None, np.ndarray]] = []
        self._branch: int | None = None
        self._timed = False
        self.reset(q0_rad, time_s)

    # -- state ----------------------------------------------------------------------------------
    def reset(self, q_rad, time_s: float | None = None) -> None:
        """Restart from ``q_rad`` (6, within the limits), forgetting the history. ``time_s``
        makes the stream timed (see the class docstring)."""
        q = check_vector(q_rad, self.arm.n_joints, "q_rad")
        if not self.arm.within_limits(q):
            raise InputError(f"q_rad = {q.tolist()}: outside the joint limits", field="q_rad", value=q.tolist())
        t = None if time_s is None else _time(time_s)
        self._timed = t is not None
        self._hist = [(t, q.copy())]
        self._branch = None

    @property
    def q_rad(self) -> np.ndarray:
        """The last accepted joint angles, shape (6,)."""
        return self._hist[-1][1].copy()

    @property
    def time_s(self) -> float | None:
        return self._hist[-1][0]

    def predict(self, time_s: float | None = None) -> np.ndarray:
        """``q_pred`` for a target at ``time_s`` (see the module docstring), shape (6,)."""
        t = self._check_time(time_s)
        return self._predict(t)

    def _check_time(self, time_s: float | None) -> float | None:
        if self._timed:
            if time_s is None:
                raise InputError("time_s is required: this stream was started with a time", field="time_s", value=None)
            t = _time(time_s)
            t1 = self._hist[-1][0]
            assert t1 is not None
            if not t > t1:
                raise InputError(f"time_s = {t!r}: must be later than the last accepted sample's {t1!r}",
                                 field="time_s", value=t)
            return t
        if time_s is not None:
            raise InputError("time_s given, but this stream was started without a time (equal steps)",
                             field="time_s", value=time_s)
        return None

    def _predict(self, t: float | None) -> np.ndarray:
        if len(self._hist) < 2:
            return self._hist[-1][1].copy()
        (t2, q2), (t1, q1) = self._hist[-2], self._hist[-1]
        if t is None or t1 is None or t2 is None:
            return q1 + (q1 - q2)
        return q1 + (q1 - q2) * ((t - t1) / (t1 - t2))

    # -- update ---------------------------------------------------------------------------------
    def update(self, T_base_tool, time_s: float | None = None) -> SelectionResult:
        """Select the joint angles for ``T_base_tool`` ((4, 4), in the arm's base frame).

        Raises :class:`UnreachableError` (out of reach), :class:`KinematicsError` (no solution
        within the joint limits) or :class:`BranchFlipError` (guard, ``on_flip="raise"``); in
        each case the stream's state is unchanged.
        """
        t = self._check_time(time_s)
        q1 = self._hist[-1][1]
        q_pred = self._predict(t)
        target = self.k1 * q1 + self.k2 * q_pred
        res = self.arm.ik(T_base_tool, q_ref_rad=target)
        i, rep, cost, n_cand = _select([e[0] for e in res.entries], q1.tolist(), q_pred.tolist(), self._lo, self._hi,
                                       self.k1, self.k2, self._w)
        if i < 0:
            raise KinematicsError(f"none of the {len(res)} IK solutions has a representation within the joint limits",
                                  field="T_base_tool")
        assert rep is not None  # i >= 0: _select returned the chosen representation
        flags = SelectFlag.NONE
        if n_cand < len(res):
            flags |= SelectFlag.LIMITS_EXCLUDED
        if len(self._hist) < 2:
            flags |= SelectFlag.NO_VELOCITY
        sol = res[i]
        if self._branch is not None and sol.branch != self._branch:
            flags |= SelectFlag.BRANCH_CHANGED
        dq = [abs(a - b) for a, b in zip(rep, q1.tolist())]
        step = max(dq)
        j = dq.index(step)
        accepted = step <= self.max_step_rad
        if not accepted:
            flags |= SelectFlag.STEP_LIMIT
            if self.on_flip == "raise":
                raise BranchFlipError(
                    f"the best IK candidate (branch {sol.branch}) moves q{j + 1} by {step:.4g} rad "
                    f"> max_step_rad = {self.max_step_rad:g} (from {q1[j]:.6g} to {rep[j]:.6g} rad); not commanded",
                    joint=j + 1, step_rad=step, field="T_base_tool")
        result = SelectionResult(rep, accepted, sol.branch, cost, step, j + 1, tuple(q_pred.tolist()),
                                 sol.flags, flags, n_cand, t)
        if accepted:
            self._hist = [self._hist[-1], (t, np.array(rep))]
            self._branch = sol.branch
        return result


def _weight(v, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
        raise ConfigError(f"{field} = {v!r}: must be a number in [0, 1]", field=field, value=v)
    return float(v)


def _time(v) -> float:
    try:
        t = float(v)
    except (TypeError, ValueError):
        raise InputError(f"time_s = {v!r}: must be a number", field="time_s", value=v) from None
    if not math.isfinite(t):
        raise InputError(f"time_s = {t!r}: must be finite", field="time_s", value=t)
    return t
