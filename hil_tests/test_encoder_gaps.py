"""Odometry through encoder frames that are late or lost (lockstep, fault injection): late
frames are all integrated in order; a gap long enough for the 16-bit counters to wrap is unwrapped
against the speed before it and reported (``odometry_alias`` event, odometry flags)."""

from __future__ import annotations

import math

import pytest

from ammr.plant_models.faults import Fault

pytestmark = [pytest.mark.truth, pytest.mark.faults, pytest.mark.lockstep_only]


def drive_through(rig, make_fault, speed_m_s=1.0, after_s=1.0):
    """Drive at ``speed_m_s``; once at speed inject ``make_fault(t_s)``; return the position error."""
    for _ in range(30):                       # the twist ramp (1 m/s^2) and the wheel slew
        rig.command(rig.bridge.set_twist, speed_m_s, 0.0, 0.0)
        rig.run_for(0.05)
    fault = make_fault(rig.t_s)
    rig.inject(fault)
    end = rig.t_s + 2 * (fault.duration_s or 0.0) + (fault.delay_s or 0.0) + after_s
    while rig.t_s < end:
        rig.run_for(0.05)
        rig.command(rig.bridge.set_twist, speed_m_s, 0.0, 0.0)
    rig.command(rig.bridge.stop_base)
    rig.run_for(1.0)
    est, b = rig.bridge.state().odometry.pose, rig.world.base
    return math.hypot(est.x_m - b.x_m, est.y_m - b.y_m)


@pytest.mark.parametrize("delay_s", [0.02, 0.07, 0.13, 0.21, 0.3, 0.45])
def test_late_encoder_frames_are_all_integrated(rig, delay_s):
    err = drive_through(rig, lambda t: Fault("delay", "WheelEncoders", at_s=t, duration_s=delay_s,
                                             delay_s=delay_s))
    assert err < 1e-3, f"{err * 1e3:.1f} mm after a {delay_s} s delay"
    st = rig.bridge.state()
    assert st.rx.decode_errors == 0
    assert not [e for e in rig.bridge.events if e.kind == "odometry_alias"]   # every sample arrived


@pytest.mark.parametrize("lost_s", [0.05, 0.12, 0.2, 0.26, 0.33, 0.45])
def test_a_gap_of_lost_encoder_frames_is_unwrapped_and_reported(rig, lost_s):
    err = drive_through(rig, lambda t: Fault("drop", "WheelEncoders", at_s=t, duration_s=lost_s))
    # 383 mm (one counter range) before the fix, from 0.2 s at 1 m/s
    assert err < 1e-3, f"{err * 1e3:.1f} mm after {lost_s} s of lost encoder frames"
    alias = [e for e in rig.bridge.events if e.kind == "odometry_alias"]
    travel_m = 1.0 * lost_s
    if travel_m > 0.383 / 2 + 0.02:
        assert alias, "a wrapped counter must be reported"
    elif travel_m < 0.383 / 2 - 0.02:
        assert not alias
