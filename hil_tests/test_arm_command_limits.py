"""The JointCommand stream the bridge sends, as the arm board checks it: a pose stream whose poses
come at irregular times (two in one arm period, then none) never makes the board flag
velocity_clamped or acceleration_clamped (lockstep: ground-truth board events)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from ammr.hil_tests.test_ik_stream import Q_HOME, circle, settle_at

pytestmark = [pytest.mark.truth, pytest.mark.lockstep_only]


@pytest.mark.parametrize("seed", range(3))
def test_an_irregular_pose_stream_stays_within_the_arm_limits(rig, seed):
    rng = random.Random(seed)
    settle_at(rig, Q_HOME)
    T0 = rig.bridge.arm_kin.fk(Q_HOME)
    t_start = rig.t_s
    n_events = len(rig.plant.arm.events)
    period = rig.spec.frame("ArmSync").period_s
    while rig.t_s - t_start < 3.0:
        rig.command(rig.bridge.stream_pose, circle(T0, 0.08, 2.5, rig.t_s - t_start))
        # 0.5 to 1.6 periods between poses: sometimes two land between arm ticks, sometimes none
        rig.run_for(period * rng.uniform(0.5, 1.6))
    rig.run_for(0.5)
    faults = [e for e in list(rig.plant.arm.events)[n_events:] if e.kind == "fault"]
    assert not [e for e in faults if e.detail in ("velocity_clamped", "acceleration_clamped")], faults
    # and the commanded positions themselves: first and second differences within the limits
    jl = rig.spec.joint_limits
    qres = rig.spec.frame("JointCommand_1").signal("position_rad").scale
    for j in range(6):
        p = np.array([m.position_rad for _, m in rig.messages_of(f"JointCommand_{j + 1}", t_start)])
        s = np.diff(p) / period
        assert np.max(np.abs(s)) <= jl.velocity_max_rad_s[j] + qres / period
        assert np.max(np.abs(np.diff(s))) <= jl.acceleration_max_rad_s2[j] * period + 2 * qres / period
