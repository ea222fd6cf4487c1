"""Mecanum base kinematics (paper eqs 1-5, eq. 3 corrected) and the slip residual."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.errors import ConfigError, InputError
from ammr.firmware_spec import load_robot
from ammr.firmware_spec.robot import MecanumGeometry
from ammr.kinematics import MecanumKinematics, Twist2D, twist_body_to_world, twist_world_to_body

ROBOT = load_robot()
BASE = ROBOT.base
KIN = MecanumKinematics.from_spec(BASE)
HYP = settings(max_examples=80, derandomize=True, deadline=None, database=None)
speeds = st.floats(-3.0, 3.0)


def eqs_1_2(g: MecanumGeometry, xd: float, yd: float, thd: float) -> np.ndarray:
    """The paper's eqs 1 and 2 as printed (they are right): rim speeds v1..v4 -> w = v / r."""
    l1, l2 = g.l1_m, g.l2_m
    v1x, v1y = xd - thd * l2, yd + thd * l1
    v2x, v2y = xd + thd * l2, yd + thd * l1
    v3x, v3y = xd + thd * l2, yd - thd * l1
    v4x, v4y = xd - thd * l2, yd - thd * l1
    return np.array([v1x - v1y, v2x + v2y, v3x - v3y, v4x + v4y]) / g.wheel_radius_m


def eq3(g: MecanumGeometry, corrected: bool) -> np.ndarray:
    L = g.l1_m + g.l2_m if corrected else 1.0
    return g.wheel_radius_m / 4 * np.array([[1, 1, 1, 1], [-1, 1, -1, 1], [-1 / L, 1 / L, 1 / L, -1 / L]])


def random_geometry(rng) -> MecanumGeometry:
    return dataclasses.replace(BASE, wheel_radius_m=rng.uniform(0.03, 0.2), l1_m=rng.uniform(0.1, 0.6),
                               l2_m=rng.uniform(0.1, 0.6))


def test_inverse_kinematics_is_eqs_1_and_2():
    rng = np.random.default_rng(1)
    for g in [BASE] + [random_geometry(rng) for _ in range(10)]:
        kin = MecanumKinematics(g)
        for v in rng.uniform(-2, 2, (20, 3)):
            np.testing.assert_allclose(kin.inverse(Twist2D(*v)), eqs_1_2(g, *v), atol=1e-13)
            np.testing.assert_allclose(kin.inverse(v), eqs_1_2(g, *v), atol=1e-13)


def test_default_layout_matrix():
    L = BASE.l1_m + BASE.l2_m
    np.testing.assert_allclose(KIN.wheel_matrix * BASE.wheel_radius_m,
                               [[1, -1, -L], [1, 1, L], [1, -1, L], [1, 1, -L]], atol=1e-15)
    assert KIN.wheel_names == ("front_left", "front_right", "rear_right", "rear_left")
    np.testing.assert_allclose(KIN.slip_vector, [0.5, 0.5, -0.5, -0.5], atol=1e-15)


def test_forward_kinematics_is_eq3_with_the_missing_factor_restored():
    rng = np.random.default_rng(2)
    for g in [BASE] + [random_geometry(rng) for _ in range(10)]:
        kin = MecanumKinematics(g)
        np.testing.assert_allclose(kin.fit_matrix, eq3(g, corrected=True), atol=1e-13)
        # the printed eq. 3 is right in rows 1-2 and off by the factor l1 + l2 in row 3
        np.testing.assert_allclose(eq3(g, corrected=False)[:2], kin.fit_matrix[:2], atol=1e-15)
        np.testing.assert_allclose(eq3(g, corrected=False)[2], kin.fit_matrix[2] * (g.l1_m + g.l2_m), atol=1e-15)
        np.testing.assert_allclose(kin.fit_matrix @ kin.wheel_matrix, np.eye(3), atol=1e-13)


@HYP
@given(vx=speeds, vy=speeds, wz=speeds)
def test_forward_of_inverse_is_the_identity_and_slip_free(vx, vy, wz):
    fit = KIN.forward(KIN.inverse(Twist2D(vx, vy, wz)))
    np.testing.assert_allclose(fit.twist.as_array(), [vx, vy, wz], atol=1e-12)
    assert abs(fit.slip_residual_m_s) < 1e-12
    assert np.abs(fit.residual_rim_m_s).max() < 1e-12


@HYP
@given(vx=speeds, vy=speeds, wz=speeds, slip=st.floats(-2.0, 2.0))
def test_slip_residual_is_the_non_rigid_component(vx, vy, wz, slip):
    """Adding k * n to the wheel speeds leaves the twist alone and shows up as r * k of slip."""
    w = KIN.inverse(Twist2D(vx, vy, wz)) + slip * KIN.slip_vector
    fit = KIN.forward(w)
    np.testing.assert_allclose(fit.twist.as_array(), [vx, vy, wz], atol=1e-12)
    assert fit.slip_residual_m_s == pytest.approx(BASE.wheel_radius_m * slip, abs=1e-12)
    np.testing.assert_allclose(fit.residual_rim_m_s, BASE.wheel_radius_m * slip * KIN.slip_vector, atol=1e-12)
    assert np.linalg.norm(fit.residual_rim_m_s) == pytest.approx(abs(fit.slip_residual_m_s), abs=1e-12)


def test_forward_is_the_least_squares_fit():
    rng = np.random.default_rng(3)
    for w in rng.uniform(-20, 20, (50, 4)):
        fit = KIN.forward(w)
        v = fit.twist.as_array()
        best = np.linalg.norm(KIN.rim_matrix @ v - BASE.wheel_radius_m * w)
        for dv in rng.normal(0, 1e-3, (10, 3)):
            assert np.linalg.norm(KIN.rim_matrix @ (v + dv) - BASE.wheel_radius_m * w) >= best
        assert abs(fit.slip_residual_m_s) == pytest.approx(best, rel=1e-9, abs=1e-12)
        # the residual is orthogonal to every rigid motion
        np.testing.assert_allclose(KIN.rim_matrix.T @ np.array(fit.residual_rim_m_s), 0.0, atol=1e-12)


def test_one_stuck_wheel():
    """Three wheels commanded forward and the front-left one stalled: the fit splits the
    difference, the slip residual says a quarter of the rim speed does not fit."""
    r = BASE.wheel_radius_m
    fit = KIN.forward([0.0, 10.0, 10.0, 10.0])
    assert fit.slip_residual_m_s == pytest.approx(-r * 10 / 2, rel=1e-12)
    assert fit.twist.vx_m_s == pytest.approx(r * 30 / 4)


def test_wheel_order_and_rollers_follow_the_geometry():
    """Another wheel order permutes the rows; the map still matches eq. 1's per-wheel formula."""
    order = ("rear_left", "front_left", "rear_right", "front_right")
    signs = (1, -1, -1, 1)   # each wheel keeps its roller
    kin = MecanumKinematics(dataclasses.replace(BASE, wheel_order=order, roller_sign=signs))
    perm = [KIN.wheel_names.index(n) for n in order]
    np.testing.assert_allclose(kin.wheel_matrix, KIN.wheel_matrix[perm], atol=1e-15)
    v = Twist2D(0.3, -0.2, 0.5)
    np.testing.assert_allclose(kin.inverse(v), KIN.inverse(v)[perm], atol=1e-15)


def test_batched_versions():
    rng = np.random.default_rng(4)
    V = rng.uniform(-1, 1, (100, 3))
    W = KIN.inverse_batch(V)
    assert W.shape == (100, 4)
    np.testing.assert_allclose(W[17], KIN.inverse(V[17]), atol=1e-15)
    W = W + rng.normal(0, 0.1, W.shape)
    tw, slip = KIN.forward_batch(W)
    assert tw.shape == (100, 3) and slip.shape == (100,)
    fit = KIN.forward(W[42])
    np.testing.assert_allclose(tw[42], fit.twist.as_array(), atol=1e-14)
    assert slip[42] == pytest.approx(fit.slip_residual_m_s, abs=1e-14)


def test_body_and_world_velocities_eqs_4_5():
    body = Twist2D(1.0, 0.5, 0.3)
    world = twist_body_to_world(body, math.pi / 2)      # facing +y: forward is +y, left is -x
    np.testing.assert_allclose(world.as_array(), [-0.5, 1.0, 0.3], atol=1e-15)
    rng = np.random.default_rng(5)
    for v, yaw in zip(rng.uniform(-2, 2, (50, 3)), rng.uniform(-7, 7, 50)):
        w = twist_body_to_world(Twist2D(*v), yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        np.testing.assert_allclose(w.as_array(), np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ v, atol=1e-14)
        np.testing.assert_allclose(twist_world_to_body(w, yaw).as_array(), v, atol=1e-14)


def test_bad_input_and_bad_geometry():
    with pytest.raises(InputError) as e:
        KIN.forward([1.0, float("nan"), 0.0, 0.0])
    assert e.value.field == "wheel_speeds_rad_s"
    with pytest.raises(InputError, match=r"\(4,\)"):
        KIN.forward([1.0, 2.0, 3.0])
    with pytest.raises(InputError):
        Twist2D(float("inf"), 0.0, 0.0)
    with pytest.raises(InputError):
        KIN.inverse([0.0, 0.0])
    with pytest.raises(ConfigError, match="rank") as e:
        MecanumKinematics(dataclasses.replace(BASE, roller_sign=(1, 1, 1, 1)))
    assert e.value.field == "base.roller_sign"
    with pytest.raises(ConfigError, match="wheel_radius_m"):
        MecanumKinematics(dataclasses.replace(BASE, wheel_radius_m=0.0))
