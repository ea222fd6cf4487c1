"""Wheel odometry from wrapping encoder counters: ``odom`` -> ``base_link`` (REP-105).

The wheel board reports each wheel's encoder as an unsigned counter that wraps at
``counter_modulus`` (its width is the DBC signal's; ``2**16`` for a 16-bit signal). The odometry
integrates *position* increments, not sampled speeds: between two samples each wheel turned by

    delta_i = ((raw_i - prev_i + M/2) mod M) - M/2        counts, in [-M/2, M/2)

so a counter that wrapped once, a late sample or a missed sample (one larger delta) are all
handled, as long as no wheel turns by M/2 counts or more between two *accepted* samples (then
the increment aliases; ``max_wheel_speed_rad_s`` flags steps whose implied speed is implausible).
The increments map linearly onto a body displacement integral ``xi = (dx, dy, dyaw)`` (the
mecanum least-squares fit); the pose update is

- ``"exact"``: ``pose * exp(xi)``, the SE(2) exponential (the arc). Exact whenever the body twist
  was constant over the step, independent of the step length: a missed sample gives the same
  pose as the two samples it replaces.
- ``"midpoint"``: the straight chord rotated by the mid-step heading (2nd order).
- ``"euler"``: rotated by the start heading (1st order; drifts on arcs).

The first sample only sets the reference (no jump); :meth:`WheelOdometry.reset` starts over.
Time comes in as an argument: nothing here reads a clock.
"""

from __future__ import annotations

import enum
import math
import operator
from dataclasses import dataclass
from typing import ClassVar, Sequence

from ammr.errors import ConfigError, InputError
from ammr.plant_models.kinematics.mecanum import MecanumKinematics
from ammr.plant_models.kinematics.planar import INTEGRATION_METHODS, IntegrationMethod, Pose2D, Twist2D, step_pose

__all__ = ["OdometryFlag", "OdometryState", "WheelOdometry", "counter_delta"]


def counter_delta(raw: int, prev: int, modulus: int) -> int:
    """The signed increment of a wrapping counter from ``prev`` to ``raw``, in
    ``[-modulus // 2, modulus - modulus // 2)`` (shortest way round)."""
    half = modulus // 2
    return (raw - prev + half) % modulus - half


class OdometryFlag(enum.IntFlag):
    """What an :class:`OdometryState` says about its step."""

    NONE = 0
    #: The sample only set the reference counts; pose unchanged, twist zero.
    FIRST_SAMPLE = 1
    #: ``dt_s`` exceeded ``gap_factor * nominal_period_s``: at least one sample was missed. The
    #: exact method still gives the right pose if the twist was constant over the gap.
    GAP = 2
    #: Some wheel's implied speed exceeded ``max_wheel_speed_rad_s``: the counter may have aliased
    #: (turned by half its range or more). The step was still integrated as decoded.
    SPEED_IMPLAUSIBLE = 4


@dataclass(frozen=True, slots=True)
class OdometryState:
    """The odometry after one sample.

    ``pose`` is ``T_odom_base_link``; ``twist`` the mean body twist of ``base_link`` over the last
    step (its displacement integral / ``dt_s``); ``slip_residual_m_s`` the mean non-rigid rim
    speed over the step (m/s, see :mod:`~ammr.plant_models.kinematics.mecanum`);
    ``wheel_speeds_rad_s`` the mean wheel speeds; ``delta_counts`` the decoded increments.
    On the first sample ``dt_s`` is 0 and twist, slip and speeds are zero.
    """

    frame_id: ClassVar[str] = "odom"
    child_frame_id: ClassVar[str] = "base_link"

    time_s: float
    pose: Pose2D
    twist: Twist2D
    slip_residual_m_s: float
    wheel_speeds_rad_s: tuple[float, float, float, float]
    dt_s: float
    delta_counts: tuple[int, int, int, int]
    n_samples: int
    flags: OdometryFlag


class WheelOdometry:
    """Encoder-counter odometry (sans-IO: feed it ``(time_s, raw_counts)``, read the state).

    ``counts_per_wheel_rev``: encoder counts per wheel revolution (``robot.encoder``).
    ``counter_modulus``: where the raw counters wrap (``2**bits`` of the DBC signal).
    ``method``: ``"exact"`` (default), ``"midpoint"`` or ``"euler"``.
    ``nominal_period_s`` (optional): the sample period; a step longer than ``gap_factor`` times
    it is flagged :attr:`OdometryFlag.GAP`. ``max_wheel_speed_rad_s`` (optional) flags
    :attr:`OdometryFlag.SPEED_IMPLAUSIBLE`. Raw counts are in the kinematics' wheel order and
    increase when the wheel turns in its positive (robot-forward) direction.
    """

    def __init__(self, kinematics: MecanumKinematics, *, counts_per_wheel_rev: float, counter_modulus: int,
                 method: IntegrationMethod = "exact", initial_pose: Pose2D | None = None,
                 nominal_period_s: float | None = None, gap_factor: float = 1.5,
                 max_wheel_speed_rad_s: float | None = None) -> None:
        if not isinstance(kinematics, MecanumKinematics):
            raise ConfigError(f"kinematics = {kinematics!r}: must be a MecanumKinematics", field="kinematics",
                              value=repr(kinematics))
        if isinstance(counter_modulus, bool) or not isinstance(counter_modulus, int) or counter_modulus < 4:
            raise ConfigError(f"counter_modulus = {counter_modulus!r}: must be an integer >= 4 (e.g. 2**16)",
                              field="counter_modulus", value=counter_modulus)
        cpr = _positive(counts_per_wheel_rev, "counts_per_wheel_rev")
        if method not in INTEGRATION_METHODS:
            raise ConfigError(f"method = {method!r}: must be one of {', '.join(INTEGRATION_METHODS)}",
                              field="method", value=method)
        if nominal_period_s is not None:
            nominal_period_s = _positive(nominal_period_s, "nominal_period_s")
        gap_factor = _positive(gap_factor, "gap_factor")
        if gap_factor <= 1.0:
            raise ConfigError(f"gap_factor = {gap_factor!r}: must be > 1", field="gap_factor", value=gap_factor)
        if max_wheel_speed_rad_s is not None:
            max_wheel_speed_rad_s = _positive(max_wheel_speed_rad_s, "max_wheel_speed_rad_s")
        if initial_pose is None:
            initial_pose = Pose2D()
        if not isinstance(initial_pose, Pose2D):
            raise ConfigError(f"initial_pose = {initial_pose!r}: must be a Pose2D", field="initial_pose",
                              value=repr(initial_pose))
        self.kinematics = kinematics
        self.counts_per_wheel_rev = cpr
        self.rad_per_count = 2.0 * math.pi / cpr
        self.counter_modulus = counter_modulus
        self.method: IntegrationMethod = method
        self.nominal_period_s = nominal_period_s
        self.gap_factor = gap_factor
        self.max_wheel_speed_rad_s = max_wheel_speed_rad_s
        self._fit = [tuple(float(x) * self.rad_per_count for x in row) for row in kinematics.fit_matrix]
        self._slip = tuple(float(x) * kinematics.wheel_radius_m * self.rad_per_count for x in kinematics.slip_vector)
        self._initial_pose = initial_pose
        self._pose = initial_pose
        self._prev_counts: tuple[int, ...] | None = None
        self._prev_time: float | None = None
        self._n = 0
        self._state: OdometryState | None = None

    @classmethod
    def from_spec(cls, robot, *, counter_modulus: int, **kwargs) -> "WheelOdometry":
        """From a ``RobotSpec``: base geometry and ``robot.encoder.counts_per_wheel_rev``."""
        return cls(MecanumKinematics.from_spec(robot.base), counts_per_wheel_rev=robot.encoder.counts_per_wheel_rev,
                   counter_modulus=counter_modulus, **kwargs)

    @property
    def state(self) -> OdometryState | None:
        """The state after the last accepted sample (``None`` before the first)."""
        return self._state

    @property
    def pose(self) -> Pose2D:
        """``T_odom_base_link`` now."""
        return self._pose

    def reset(self, pose: Pose2D | None = None) -> None:
        """Forget the reference counts (the next sample is a first sample again) and set the
        pose to ``pose`` (default: the initial pose)."""
        if pose is not None and not isinstance(pose, Pose2D):
            raise InputError(f"pose = {pose!r}: must be a Pose2D", field="pose", value=repr(pose))
        self._pose = self._initial_pose if pose is None else pose
        self._prev_counts = None
        self._prev_time = None
        self._n = 0
        self._state = None

    def _counts(self, raw_counts: Sequence[int]) -> tuple[int, ...]:
        try:
            values = tuple(operator.index(c) for c in raw_counts)
        except TypeError:
            raise InputError(f"raw_counts = {raw_counts!r}: must be four integers", field="raw_counts",
                             value=repr(raw_counts)) from None
        if len(values) != 4:
            raise InputError(f"raw_counts has {len(values)} entries: must be 4", field="raw_counts", value=values)
        m = self.counter_modulus
        for i, c in enumerate(values):
            if not 0 <= c < m:
                raise InputError(f"raw_counts[{i}] = {c}: must be in [0, {m})", field=f"raw_counts[{i}]", value=c)
        return values

    def update(self, time_s: float, raw_counts: Sequence[int]) -> OdometryState:
        """Consume one sample: ``time_s`` (s, strictly increasing) and the four raw counters.

        Returns the new :class:`OdometryState`. Bad input (non-finite or non-increasing time,
        counts that are not integers in ``[0, counter_modulus)``) raises :class:`InputError` and
        leaves the odometry unchanged.
        """
        try:
            t = float(time_s)
        except (TypeError, ValueError):
            raise InputError(f"time_s = {time_s!r}: must be a number", field="time_s", value=time_s) from None
        if not math.isfinite(t):
            raise InputError(f"time_s = {t!r}: must be finite", field="time_s", value=t)
        counts = self._counts(raw_counts)
        prev, t_prev = self._prev_counts, self._prev_time
        if prev is None or t_prev is None:
            self._prev_counts, self._prev_time, self._n = counts, t, 1
            self._state = OdometryState(t, self._pose, Twist2D(), 0.0, (0.0, 0.0, 0.0, 0.0), 0.0, (0, 0, 0, 0), 1,
                                        OdometryFlag.FIRST_SAMPLE)
            return self._state
        dt = t - t_prev
        if not dt > 0.0:
            raise InputError(f"time_s = {t!r}: must be later than the previous sample's {t_prev!r}",
                             field="time_s", value=t)
        m = self.counter_modulus
        half = m // 2
        d0, d1, d2, d3 = ((c - p + half) % m - half for c, p in zip(counts, prev))
        f0, f1, f2 = self._fit
        dx = f0[0] * d0 + f0[1] * d1 + f0[2] * d2 + f0[3] * d3
        dy = f1[0] * d0 + f1[1] * d1 + f1[2] * d2 + f1[3] * d3
        dyaw = f2[0] * d0 + f2[1] * d1 + f2[2] * d2 + f2[3] * d3
        n = self._slip
        slip_m = n[0] * d0 + n[1] * d1 + n[2] * d2 + n[3] * d3
        pose = step_pose(self._pose, dx, dy, dyaw, self.method)
        flags = OdometryFlag.NONE
        if self.nominal_period_s is not None and dt > self.gap_factor * self.nominal_period_s:
            flags |= OdometryFlag.GAP
        k = self.rad_per_count / dt
        speeds = (d0 * k, d1 * k, d2 * k, d3 * k)
        if self.max_wheel_speed_rad_s is not None and max(abs(s) for s in speeds) > self.max_wheel_speed_rad_s:
            flags |= OdometryFlag.SPEED_IMPLAUSIBLE
        self._pose, self._prev_counts, self._prev_time = pose, counts, t
        self._n += 1
        self._state = OdometryState(t, pose, Twist2D(dx / dt, dy / dt, dyaw / dt), slip_m / dt, speeds, dt,
                                    (d0, d1, d2, d3), self._n, flags)
        return self._state


def _positive(value, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{field} = {value!r}: must be a finite number > 0", field=field, value=value)
    return float(value)
