"""The bridge's own joint command stream stays within the joint velocity and acceleration limits
whatever the targets do (target jumps, several stream poses in one arm period): issue 13, where
the old limiter stopped dead at the target and the stream reached 2x the acceleration limit."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.bridge.core import _limited_step
from ammr.firmware_spec import default_spec

SPEC = default_spec()
T = SPEC.frame("ArmSync").period_s
JL = SPEC.joint_limits
HYP = settings(max_examples=300, derandomize=True, deadline=None, database=None)

targets = st.lists(st.tuples(st.integers(1, 40), st.floats(-3.0, 3.0)), min_size=1, max_size=12)


@HYP
@given(targets, st.integers(0, 5), st.floats(-1.0, 1.0))
def test_the_command_stream_never_exceeds_the_joint_limits(plan, joint, v0_frac):
    vmax, amax = JL.velocity_max_rad_s[joint], JL.acceleration_max_rad_s2[joint]
    q, v = 0.0, 0.0
    steps = []
    for hold, target in plan:
        for _ in range(hold):
            q_new, v_new, _ = _limited_step(q, v, target, vmax, amax, T)
            steps.append((q_new - q) / T)
            assert abs(v_new - (q_new - q) / T) < 1e-9          # the step is v dt: what the board sees
            q, v = q_new, v_new
    prev = 0.0
    for s in steps:
        assert abs(s) <= vmax + 1e-9
        assert abs(s - prev) <= amax * T + 1e-9, (s, prev)
        prev = s


@HYP
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-1.0, 1.0), st.integers(0, 5))
def test_a_still_target_is_reached_exactly_and_held(q0, target, v_frac, joint):
    vmax, amax = JL.velocity_max_rad_s[joint], JL.acceleration_max_rad_s2[joint]
    q, v = q0, v_frac * vmax
    for _ in range(2000):
        q, v, _ = _limited_step(q, v, target, vmax, amax, T)
        if q == target and v == 0.0:
            break
    assert q == target and v == 0.0
    assert _limited_step(q, v, target, vmax, amax, T) == (target, 0.0, False)
