"""The one periodic schedule (ammr.clock.Ticker): integer ticks, no drift over long runs, used
by every periodic sender (bridge core, boards, MAVLink link, scripted host)."""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.clock import Ticker
from ammr.errors import InputError

PERIODS = (0.01, 0.1, 0.005, 1 / 30, 1 / 7, 0.0125)


def _ulp_bound(x: float) -> Fraction:
    return Fraction(2 * math.ulp(x))


@pytest.mark.parametrize("period_s", PERIODS)
def test_a_long_run_of_ticks_has_no_float_drift(period_s):
    # 200,000 ticks fired at their due times: every fire moves exactly one tick (none skipped,
    # none repeated), and the 200,000th due time is phase + k * period to within the two
    # roundings of that expression -- where summing the period drifts by many ulps.
    phase = 0.123
    tk = Ticker(period_s, phase)
    n = 200_000
    acc = phase
    for k in range(n):
        assert tk.k == k
        tk.fire(tk.due_s)
        acc += period_s
    assert tk.k == n
    exact = Fraction(phase) + n * Fraction(period_s)
    assert abs(Fraction(tk.due_s) - exact) <= _ulp_bound(tk.due_s)
    if period_s in (0.1, 1 / 30, 1 / 7):  # the test can fail: accumulation would not pass it
        assert abs(Fraction(acc) - exact) > _ulp_bound(acc)


@settings(max_examples=200, deadline=None)
@given(period_s=st.floats(1e-4, 10.0), phase_s=st.floats(-1e3, 1e3), late=st.floats(0.0, 50.0))
def test_a_late_fire_skips_to_the_first_tick_after_now(period_s, phase_s, late):
    tk = Ticker(period_s, phase_s)
    t = tk.due_s + late * period_s
    tk.fire(t)
    assert tk.due_s > t - 1e-9 * period_s
    assert tk.phase_s + (tk.k - 1) * period_s <= t + 1e-9 * period_s  # no tick in (t, due) was skipped


def test_a_disabled_ticker_is_never_due_and_bad_periods_are_named():
    assert Ticker.at_rate(0.0, 5.0).due_s == math.inf
    assert Ticker.at_rate(4.0, 1.0).due_s == 1.0 and Ticker.at_rate(4.0).period_s == 0.25
    for bad in (0.0, -1.0, math.inf, math.nan, True, "1"):
        with pytest.raises(InputError, match="period_s"):
            Ticker(bad)  # type: ignore[arg-type]


def test_every_periodic_sender_uses_the_one_schedule(spec):
    from ammr.bridge.core import BridgeCore
    from ammr.bridge.mavlink_link import GroundLink
    from ammr.plant_models.plant import RobotPlant
    from ammr.plant_models.scripted_host import ScriptedHost

    core = BridgeCore(spec)
    assert core._ticks and all(type(t) is Ticker for t in core._ticks.values())
    link = GroundLink(core)
    assert all(type(t) is Ticker for t in link._streams.values())
    host = ScriptedHost(spec)
    assert all(type(t) is Ticker for t in host._ticks.values())
    for node in RobotPlant(spec).nodes:
        assert node._tasks and all(isinstance(t, Ticker) for t in node._tasks)


def test_the_ground_link_streams_do_not_drift_over_a_long_run(spec):
    # 10 Hz heartbeats for 2,000 simulated seconds, polled at the link's own wakeups: the k-th is
    # sent at t0 + k * 0.1 (one rounding), the count is exact -- a due time summed 20,000 times
    # would have drifted off the grid.
    from pymavlink.dialects.v20 import common as M

    from ammr.bridge.core import BridgeCore
    from ammr.bridge.mavlink_link import GroundLink, GroundLinkConfig

    cfg = GroundLinkConfig.from_spec(spec, heartbeat_hz=10.0, sys_status_hz=0.0, odometry_hz=0.0,
                                     local_position_hz=0.0, dose_hz=0.0, fault_check_hz=10.0)
    t0 = 3.7
    link = GroundLink(BridgeCore(spec), cfg, t0_s=t0)
    parser = M.MAVLink(None)
    times = []
    t = link.next_wakeup_s()
    while t <= t0 + 2000.0:
        for buf in link.poll(t):
            for m in parser.parse_buffer(buf) or ():
                if m.get_type() == "HEARTBEAT":
                    times.append(t)
        t = link.next_wakeup_s()
    assert len(times) == 20_001
    assert all(tt == t0 + k * 0.1 for k, tt in enumerate(times))


@pytest.mark.parametrize("period_s", (0.01, 0.1, 0.005, 0.0125, 0.02))
def test_a_caller_on_its_own_grid_meets_every_tick(period_s):
    # A poller whose clock is its own rounded grid (round(t + dt, 9), decimal periods) sees tick k at the grid
    # point k * period even when phase + k * period rounds a hair above it: is_due agrees with
    # fire's tolerance, so no tick is taken one grid step late and none is skipped.
    tk = Ticker(period_s, 0.0)
    for k in range(1, 20_000):
        t = round(k * period_s, 9)
        assert tk.is_due(t), (k, t, tk.due_s)
        tk.fire(t)
        assert tk.k == k + 1 and not tk.is_due(t)
