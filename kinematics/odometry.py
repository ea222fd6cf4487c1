"""Wheel odometry from wrapping encoder counters: ``odom`` -> ``base_link`` (REP-105).

The wheel board reports each wheel's encoder as an unsigned counter that wraps at
``counter_modulus`` (its width is the DBC signal's; ``2**16`` for a 16-bit signal). The odometry
integrates *position* increments, not sampled speeds: between two samples each wheel turned by

    delta_i = ((raw_i - prev_i + M/2) mod M) - M/2        counts, in [-M/2, M/2)

so a counter that wrapped once, a late sample or a missed sample (one larger delta) are all
handled, as long as no wheel turns by M/2 counts or more between two *accepted* samples (then
the increment aliases; ``max_wheel_speed_rad_s`` flags steps whose implied speed is implausible).
A gap longer than that (lost encoder frames: at 1 m/s the default 16-bit counter covers 383 mm, so
0.2 s of lost frames is enough) is unwrapped against the previous speed when
``max_wheel_accel_rad_s2`` is given: of the increments ``delta_i + k M`` the one nearest
``previous speed x dt`` is integrated (``ALIAS_CORRECTED`` when that is not the shortest way
round), and ``ALIAS_AMBIGUOUS`` says when the acceleration bound ``a dt^2 / 2`` admits another.
The increments map linearly onto a body displacement integral ``xi = (dx, dy, dyaw)`` (the
mecanum least-squares fit); the pose update is

- ``"exact"``: ``pose * exp(xi)``, the SE(2) exponential (the arc). Exact whenever the body twist
  was constant over the step, independent of the step length: a missed sample gives the same
  pose as the two samples it replaces.
- ``"midpoint"``: the straight chord rotated by the mid-step heading (2nd order).
- ``"euler"``: rotated by the start heading (1st order; drifts on arcs).

The first sample only sets the reference (no jump); :meth:`WheelOdometry.reset` starts over.
Time comes in as an argument: nothing here reads a clock.

The velocity's time base. The increments cover the board's own sample period (its timer), not
the time between two *receptions*: receive times jitter with the bus, the kernel and a loop that
wakes late, and an increment divided by a jittered interval is a jittered velocity (a steady
0.300 m/s read as 0.286 / 0.317 m/s on alternate samples when the arrivals alternate 10.5 /
9.5 ms). :class:`SampleClock` recovers the board's sample times from the receive times (the
frames carry none) and how many periods each increment covers; ``update(..., dt_s=)`` then
divides by that, so the velocity is exact up to the count resolution whatever the arrival
jitter. Positions never depended on time (they integrate counts).
"""

from __future__ import annotations

import enum
import math
import operator
from dataclasses import dataclass
from typing import ClassVar, Sequence

from ammr.errors import ConfigError, InputError
from ammr.kinematics.mecanum import MecanumKinematics
from ammr.kinematics.planar import INTEGRATION_METHODS, IntegrationMethod, Pose2D, Twist2D, step_pose

__all__ = ["OdometryFlag", "OdometryState", "SampleClock", "WheelOdometry", "counter_delta"]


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
    #: A step over a gap: a wheel's shortest-way-round increment contradicted the speed before
    #: the gap (the counter wrapped by half its range or more); the increment nearest the
    #: prediction (previous speed x gap, within the acceleration bound) was integrated instead.
    ALIAS_CORRECTED = 8
    #: A step over a gap so long that more than one increment fits the acceleration bound: the
    #: counter may have aliased and the count cannot tell; the increment nearest the prediction
    #: was integrated (exact if the speed held), but the pose may be off by a counter range.
    ALIAS_AMBIGUOUS = 16


@dataclass(frozen=True, slots=True)
class OdometryState:
    """The odometry after one sample.

    ``pose`` is ``T_odom_base_link``; ``twist`` the mean body twist of ``base_link`` over the last
    step (its displacement integral / ``dt_s``); ``slip_residual_m_s`` the mean non-rigid rim
    speed over the step (m/s, see :mod:`~ammr.kinematics.mecanum`);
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
                 max_wheel_speed_rad_s: float | None = None, max_wheel_accel_rad_s2: float | None = None) -> None:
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
        if max_wheel_accel_rad_s2 is not None:
            max_wheel_accel_rad_s2 = _positive(max_wheel_accel_rad_s2, "max_wheel_accel_rad_s2")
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
        self.max_wheel_accel_rad_s2 = max_wheel_accel_rad_s2
        self._rate: tuple[float, ...] | None = None     # counts/s per wheel over the previous step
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
        self._rate = None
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

    def increments(self, raw_counts: Sequence[int]) -> tuple[int, int, int, int] | None:
        """The increments ``raw_counts`` would decode to against the previous sample (None before
        the first); nothing changes. Raises :class:`InputError` for bad counts."""
        counts = self._counts(raw_counts)
        prev = self._prev_counts
        if prev is None:
            return None
        m = self.counter_modulus
        half = m // 2
        d0, d1, d2, d3 = ((c - p + half) % m - half for c, p in zip(counts, prev))
        return d0, d1, d2, d3

    def update(self, time_s: float, raw_counts: Sequence[int], *, dt_s: float | None = None) -> OdometryState:
        """Consume one sample: ``time_s`` (s) and the four raw counters.

        ``dt_s``: the time the increments since the previous sample cover, when it is known
        better than the difference of the time stamps (the board's sample period times the
        periods elapsed, from :class:`SampleClock`); the twist and the wheel speeds are the
        increments over it. Without it, ``time_s`` must increase strictly and the step is the
        difference; with it, ``time_s`` (the state's stamp) must not decrease.

        Returns the new :class:`OdometryState`. Bad input (non-finite or decreasing time, a
        ``dt_s`` that is not a finite number > 0, counts that are not integers in
        ``[0, counter_modulus)``) raises :class:`InputError` and leaves the odometry unchanged.
        """
        try:
            t = float(time_s)
        except (TypeError, ValueError):
            raise InputError(f"time_s = {time_s!r}: must be a number", field="time_s", value=time_s) from None
        if not math.isfinite(t):
            raise InputError(f"time_s = {t!r}: must be finite", field="time_s", value=t)
        if dt_s is not None and (isinstance(dt_s, bool) or not isinstance(dt_s, (int, float))
                                 or not math.isfinite(dt_s) or dt_s <= 0):
            raise InputError(f"dt_s = {dt_s!r}: must be a finite number > 0", field="dt_s", value=dt_s)
        counts = self._counts(raw_counts)
        prev, t_prev = self._prev_counts, self._prev_time
        if prev is None or t_prev is None:
            self._prev_counts, self._prev_time, self._n = counts, t, 1
            self._state = OdometryState(t, self._pose, Twist2D(), 0.0, (0.0, 0.0, 0.0, 0.0), 0.0, (0, 0, 0, 0), 1,
                                        OdometryFlag.FIRST_SAMPLE)
            return self._state
        if dt_s is None:
            dt = t - t_prev
            if not dt > 0.0:
                raise InputError(f"time_s = {t!r}: must be later than the previous sample's {t_prev!r}",
                                 field="time_s", value=t)
        else:
            if t < t_prev:
                raise InputError(f"time_s = {t!r}: must not be earlier than the previous sample's {t_prev!r}",
                                 field="time_s", value=t)
            dt = float(dt_s)
        m = self.counter_modulus
        half = m // 2
        d0, d1, d2, d3 = ((c - p + half) % m - half for c, p in zip(counts, prev))
        flags = OdometryFlag.NONE
        rate = self._rate
        if (rate is not None and self.max_wheel_accel_rad_s2 is not None and self.nominal_period_s is not None
                and dt > self.gap_factor * self.nominal_period_s):
            (d0, d1, d2, d3), flags = self._unwrap((d0, d1, d2, d3), rate, dt)
        f0, f1, f2 = self._fit
        dx = f0[0] * d0 + f0[1] * d1 + f0[2] * d2 + f0[3] * d3
        dy = f1[0] * d0 + f1[1] * d1 + f1[2] * d2 + f1[3] * d3
        dyaw = f2[0] * d0 + f2[1] * d1 + f2[2] * d2 + f2[3] * d3
        n = self._slip
        slip_m = n[0] * d0 + n[1] * d1 + n[2] * d2 + n[3] * d3
        pose = step_pose(self._pose, dx, dy, dyaw, self.method)
        if self.nominal_period_s is not None and dt > self.gap_factor * self.nominal_period_s:
            flags |= OdometryFlag.GAP
        k = self.rad_per_count / dt
        speeds = (d0 * k, d1 * k, d2 * k, d3 * k)
        if self.max_wheel_speed_rad_s is not None and max(abs(s) for s in speeds) > self.max_wheel_speed_rad_s:
            flags |= OdometryFlag.SPEED_IMPLAUSIBLE
        self._pose, self._prev_counts, self._prev_time = pose, counts, t
        self._rate = (d0 / dt, d1 / dt, d2 / dt, d3 / dt)
        self._n += 1
        self._state = OdometryState(t, pose, Twist2D(dx / dt, dy / dt, dyaw / dt), slip_m / dt, speeds, dt,
                                    (d0, d1, d2, d3), self._n, flags)
        return self._state


    def _unwrap(self, d: tuple[int, int, int, int], rate: tuple[float, ...], dt: float
                ) -> tuple[tuple[int, int, int, int], OdometryFlag]:
        """The increments over a gap of ``dt`` s, unwrapped against the previous speeds ``rate``
        (counts/s): per wheel the ``d_i + k M`` nearest ``rate_i dt``; ambiguous when a neighbour
        ``+-M`` is also within ``a dt^2 / 2`` (+1 count of resolution) of the prediction."""
        m = self.counter_modulus
        accel = self.max_wheel_accel_rad_s2
        assert accel is not None      # (called only when it is given: see update)
        band = 0.5 * accel * dt * dt / self.rad_per_count + 1.0
        flags = OdometryFlag.NONE
        out = []
        for di, ri in zip(d, rate):
            pred = ri * dt
            c = di + m * round((pred - di) / m)
            if c != di:
                flags |= OdometryFlag.ALIAS_CORRECTED
            if abs(c + m - pred) <= band or abs(c - m - pred) <= band:
                flags |= OdometryFlag.ALIAS_AMBIGUOUS
            out.append(c)
        return (out[0], out[1], out[2], out[3]), flags


class SampleClock:
    """The sample times of a periodic sender, recovered from the receive times of its frames.

    The sender samples every ``period_s`` on its own timer; its frames carry no time stamp and
    arrive late by a varying latency (arbitration, the kernel, a receiving loop that wakes
    late; two frames seen together get one stamp). :meth:`update` takes each frame's receive
    time and returns ``(sample_time_s, periods)``: how many sample periods the sender's data
    advanced since the previous frame (0 for the first, otherwise at least 1: every frame is a
    new sample, and a missed one makes 2 or more), and the estimated sample time on the
    receiver's clock.

    The estimate is the earliest arrival the period allows: a frame may arrive late, never
    before it was sampled, so an arrival earlier than predicted moves the estimate back to it,
    and one later than predicted moves it forward by ``follow`` of the excess (a sender clock
    slower than nominal is followed; latency jitter barely moves it). The sample times increase
    strictly (a frame stamped like the previous one gets the previous time + 1 ns). ``periods`` rounds the time
    since the estimate to whole periods: exact while the latency varies by less than half a
    period. Times are kept in integer nanoseconds, so receive times read back from a log with
    nanosecond stamps (MCAP) give the same sample times again (``ammr log replay`` compares
    stamp by stamp). Pure: no clock, the times come in.
    """

    __slots__ = ("period_s", "follow", "_period_ns", "_t", "_last_rx")

    def __init__(self, period_s: float, *, follow: float = 0.05) -> None:
        self.period_s = _positive(period_s, "period_s")
        follow = _positive(follow, "follow")
        if follow > 1.0:
            raise ConfigError(f"follow = {follow!r}: must be in (0, 1]", field="follow", value=follow)
        self.follow = follow
        self._period_ns = round(self.period_s * 1e9)
        if self._period_ns < 1:
            raise ConfigError(f"period_s = {period_s!r}: must be at least 1 ns", field="period_s", value=period_s)
        self._t: int | None = None          # the latest sample's estimated time, ns
        self._last_rx = -math.inf

    def reset(self) -> None:
        """Forget the phase: the next frame is a first one (e.g. after the sender rebooted)."""
        self._t = None
        self._last_rx = -math.inf

    def _check(self, rx_time_s: float) -> float:
        if isinstance(rx_time_s, bool) or not isinstance(rx_time_s, (int, float)) or not math.isfinite(rx_time_s):
            raise InputError(f"rx_time_s = {rx_time_s!r}: must be a finite time in seconds", field="rx_time_s",
                             value=rx_time_s)
        rx = float(rx_time_s)
        if rx < self._last_rx:
            raise InputError(f"rx_time_s = {rx!r} is earlier than the previous frame's {self._last_rx!r}",
                             field="rx_time_s", value=rx)
        return rx

    def periods(self, rx_time_s: float) -> int:
        """What :meth:`update` would count for a frame received at ``rx_time_s`` (nothing changes)."""
        rx = round(self._check(rx_time_s) * 1e9)
        return 0 if self._t is None else max(1, round((rx - self._t) / self._period_ns))

    def update(self, rx_time_s: float, *, periods: int | None = None) -> tuple[float, int]:
        """One frame received at ``rx_time_s`` (finite, not earlier than the previous one) ->
        ``(sample_time_s, periods)``. ``periods`` (>= 1) overrides the count when the caller knows
        better (a frame delayed by a period or more looks like one after a loss: the data tells).
        Raises :class:`InputError` for bad input, changing nothing."""
        rx = self._check(rx_time_s)
        if periods is not None and (isinstance(periods, bool) or not isinstance(periods, int) or periods < 1):
            raise InputError(f"periods = {periods!r}: must be an integer >= 1", field="periods", value=periods)
        self._last_rx = rx
        rx_ns = round(rx * 1e9)
        t = self._t
        if t is None:
            self._t = rx_ns
            return rx_ns / 1e9, 0
        p = self._period_ns
        n = max(1, round((rx_ns - t) / p)) if periods is None else periods
        predicted = t + n * p
        if rx_ns <= predicted:
            est = rx_ns                 # earlier than the phase allows: the phase was late
        else:
            est = predicted + round(self.follow * (rx_ns - predicted))
        if est <= t:
            # Two frames handed over with one stamp, the first taken for on time: its estimate
            # was late. This one is still a later sample, and gets a later time (by 1 ns: the
            # stamps stay unique and in order, as /odom and /tf need).
            est = t + 1
        self._t = est
        return est / 1e9, n


def _positive(value, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{field} = {value!r}: must be a finite number > 0", field=field, value=value)
    return float(value)
