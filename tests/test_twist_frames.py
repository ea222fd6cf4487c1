"""set_twist(frame="odom"): the limits are base_link's per axis ([limits.base]); an odom-frame
twist within them is accepted at every heading, turned into base_link and, where that exceeds
an axis limit, scaled down along its direction with SafetyFlag.TWIST_LIMITED (issue 13)."""

from __future__ import annotations

import math
import random

import pytest

from ammr.bridge.core import BridgeCore
from ammr.bridge.state import SafetyFlag
from ammr.errors import InputError
from ammr.firmware_spec import default_spec
from ammr.kinematics import Pose2D

SPEC = default_spec()
LIM = SPEC.base_limits


def core_at(yaw: float) -> BridgeCore:
    core = BridgeCore(SPEC)
    core.odometry.reset(Pose2D(0.0, 0.0, yaw))
    return core


@pytest.mark.parametrize("seed", range(4))
def test_odom_twists_within_the_limits_are_accepted_at_every_heading(seed):
    rng = random.Random(seed)
    for i in range(90):
        yaw = 2 * math.pi * i / 90 + rng.uniform(-0.01, 0.01)
        vx = rng.uniform(-1, 1) * LIM.vx_max_m_s
        vy = rng.uniform(-1, 1) * LIM.vy_max_m_s
        wz = rng.uniform(-1, 1) * LIM.wz_max_rad_s
        core = core_at(yaw)
        core.set_twist(vx, vy, wz, t_s=0.0, frame="odom")     # raised at headings off the axes
        bx, by, bwz = core.state().base.twist_requested
        assert abs(bx) <= LIM.vx_max_m_s + 1e-12 and abs(by) <= LIM.vy_max_m_s + 1e-12
        assert bwz == wz
        # The direction in odom is kept: rotate back and compare.
        ox, oy = math.cos(yaw) * bx - math.sin(yaw) * by, math.sin(yaw) * bx + math.cos(yaw) * by
        k = math.hypot(ox, oy) / math.hypot(vx, vy)
        assert math.isclose(ox, vx * k, abs_tol=1e-9) and math.isclose(oy, vy * k, abs_tol=1e-9)
        # Scaled (and flagged) exactly when the body components at this heading exceed a limit.
        cx, cy = math.cos(yaw) * vx + math.sin(yaw) * vy, -math.sin(yaw) * vx + math.cos(yaw) * vy
        over = abs(cx) > LIM.vx_max_m_s or abs(cy) > LIM.vy_max_m_s
        assert bool(core.flags & SafetyFlag.TWIST_LIMITED) == over
        if over:
            assert k < 1.0 - 1e-12
        else:
            assert math.isclose(k, 1.0, rel_tol=1e-12)
        # a fitting twist afterwards clears the flag
        core.set_twist(0.1, 0.0, 0.0, t_s=0.01, frame="odom")
        assert not core.flags & SafetyFlag.TWIST_LIMITED


@pytest.mark.parametrize("axis,limit", [(0, LIM.vx_max_m_s), (1, LIM.vy_max_m_s), (2, LIM.wz_max_rad_s)])
def test_odom_twists_beyond_a_limit_are_refused_at_every_heading(axis, limit):
    for i in range(36):
        core = core_at(2 * math.pi * i / 36)
        v = [0.0, 0.0, 0.0]
        v[axis] = limit * 1.01
        with pytest.raises(InputError, match="beyond its limit"):
            core.set_twist(*v, t_s=0.0, frame="odom")


def test_base_link_twists_keep_the_per_axis_refusal():
    core = core_at(math.pi / 4)
    core.set_twist(LIM.vx_max_m_s, LIM.vy_max_m_s, 0.0, t_s=0.0)
    assert core.state().base.twist_requested == (LIM.vx_max_m_s, LIM.vy_max_m_s, 0.0)
    with pytest.raises(InputError):
        core.set_twist(LIM.vx_max_m_s * 1.01, 0.0, 0.0, t_s=0.0)
