"""Arm forward kinematics: the DH matrix (paper eq. 7, corrected), the product (eq. 8), the
paper's closed form (eq. 9) typed in element by element, the Jacobian and manipulability."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.errors import ConfigError, InputError
from ammr.firmware_spec import load_robot
from ammr.firmware_spec.robot import Pose3
from ammr.kinematics import ArmKinematics, dh_matrix

ROBOT = load_robot()
DH = ROBOT.arm.dh
RNG_SEED = 20240607
HYP = settings(max_examples=60, derandomize=True, deadline=None, database=None)


def rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def eq7_as_printed(t: float, d: float, a: float, al: float) -> np.ndarray:
    """The paper's eq. 7 exactly as printed, with element (1,3) = sin(t) cos(alpha)."""
    ct, st_, ca, sa = math.cos(t), math.sin(t), math.cos(al), math.sin(al)
    return np.array([[ct, -st_ * ca, st_ * ca, a * ct], [st_, ct * ca, -ct * sa, a * st_], [0, sa, ca, d],
                     [0, 0, 0, 1]])


def eq9(q, d1, d2_d3_d4, d5, d6, a2, a3) -> np.ndarray:
    """The paper's eq. 9, typed in element by element in its own symbols (theta_i = q_i, Table 1
    has zero offsets); d2_d3_d4 is the paper's (d2 - d3 + d4)."""
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    c2 = math.cos(q[1])
    s2 = math.sin(q[1])
    s5, c5 = math.sin(q[4]), math.cos(q[4])
    s6, c6 = math.sin(q[5]), math.cos(q[5])
    c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
    c234, s234 = math.cos(q[1] + q[2] + q[3]), math.sin(q[1] + q[2] + q[3])
    nx = -c6 * (s1 * s5 - c1 * c234 * c5) - c1 * s234 * s6
    ny = c6 * (c1 * s5 + s1 * c234 * c5) - s1 * s234 * s6
    nz = c234 * s6 + s234 * c5 * c6
    ox = s6 * (s1 * s5 - c1 * c234 * c5) - c1 * s234 * c6
    oy = -s6 * (c1 * s5 + s1 * c234 * c5) - s1 * s234 * c6
    oz = c234 * c6 - s234 * c5 * s6
    ax = s1 * c5 + c1 * s5 * c234
    ay = -c1 * c5 + s1 * s5 * c234
    az = s234 * s5
    px = d6 * (c1 * c234 * s5 + s1 * c5) + d2_d3_d4 * s1 + a2 * c1 * c2 - d5 * c1 * s234 + a3 * c1 * c23
    py = d6 * (s1 * c234 * s5 - c1 * c5) - d2_d3_d4 * c1 + a2 * s1 * c2 - d5 * s1 * s234 + a3 * s1 * c23
    pz = d1 + a2 * s2 + a3 * s23 + d5 * c234 + d6 * s5 * s234
    return np.array([[nx, ox, ax, px], [ny, oy, ay, py], [nz, oz, az, pz], [0, 0, 0, 1.0]])


def paper_symbols():
    """robot.toml's Table 1 rows -> the paper's (d1, d2 - d3 + d4, d5, d6, a2, a3)."""
    return DH[0].d_m, DH[1].d_m + DH[2].d_m + DH[3].d_m, DH[4].d_m, DH[5].d_m, DH[1].a_m, DH[2].a_m


@pytest.fixture(scope="module")
def arm() -> ArmKinematics:
    return ArmKinematics.from_spec(ROBOT.arm)


@pytest.fixture(scope="module")
def bare() -> ArmKinematics:
    """The DH chain alone: arm base -> flange."""
    return ArmKinematics.from_spec(ROBOT.arm, mount=None, tool=None)


# --------------------------------------------------------------------------------- eq. 6 / 7 --
def test_dh_matrix_is_the_product_of_eq6():
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        t, d, a, al = rng.uniform(-4, 4), rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-4, 4)
        product = rot("z", t) @ trans(0, 0, d) @ trans(a, 0, 0) @ rot("x", al)
        np.testing.assert_allclose(dh_matrix(t, d, a, al), product, atol=1e-15)
        # element (1,3) is sin(theta) sin(alpha); the paper prints sin(theta) cos(alpha)
        assert dh_matrix(t, d, a, al)[0, 2] == pytest.approx(math.sin(t) * math.sin(al), abs=1e-15)


def test_eq7_as_printed_is_not_a_rotation():
    A = eq7_as_printed(0.7, 0.1, 0.2, 0.3)
    assert abs(A[0, 2] - math.sin(0.7) * math.sin(0.3)) > 0.1
    assert np.abs(A[:3, :3].T @ A[:3, :3] - np.eye(3)).max() > 0.1   # the printed form is wrong
    np.testing.assert_allclose(np.delete(A, (0,), axis=0), np.delete(dh_matrix(0.7, 0.1, 0.2, 0.3), (0,), axis=0))


# ----------------------------------------------------------------------------- eq. 8 / 9 --
def test_fk_flange_is_the_dh_product(bare):
    rng = np.random.default_rng(RNG_SEED + 1)
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, (300, 6)):
        T = np.eye(4)
        for qi, row in zip(q, DH):
            T = T @ dh_matrix(qi + row.theta_offset_rad, row.d_m, row.a_m, row.alpha_rad)
        np.testing.assert_allclose(bare.fk_flange(q), T, atol=1e-14)
        np.testing.assert_allclose(bare.fk(q), T, atol=1e-14)


def test_eq9_agrees_with_the_dh_product_element_by_element(bare):
    """All twelve elements of the paper's eq. 9 are right (to 1e-12 on random joints)."""
    assert all(r.theta_offset_rad == 0.0 for r in DH)   # eq. 9 is written for Table 1's zero offsets
    sym = paper_symbols()
    rng = np.random.default_rng(RNG_SEED + 2)
    names = [["n_x", "o_x", "a_x", "p_x"], ["n_y", "o_y", "a_y", "p_y"], ["n_z", "o_z", "a_z", "p_z"]]
    worst = np.zeros((3, 4))
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, (2000, 6)):
        worst = np.maximum(worst, np.abs(eq9(q, *sym) - bare.fk_flange(q))[:3])
    for i in range(3):
        for j in range(4):
            assert worst[i, j] < 1e-12, f"eq. 9 element {names[i][j]} differs by {worst[i, j]:.3g}"


def test_eq9_was_derived_from_the_corrected_eq7():
    """With eq. 7 as printed the product of Table 1 differs from eq. 9: the eq. 7 error is a
    typo in the printed matrix, not in the derivation."""
    sym = paper_symbols()
    q = np.array([0.3, -0.7, 1.1, 0.4, -1.3, 0.9])
    T = np.eye(4)
    for qi, row in zip(q, DH):
        T = T @ eq7_as_printed(qi, row.d_m, row.a_m, row.alpha_rad)
    assert np.abs(T - eq9(q, *sym)).max() > 1e-2


def test_eq9_symbolically():
    sp = pytest.importorskip("sympy", reason="sympy is a test-only dependency (pip install sympy)")
    t = sp.symbols("t1:7", real=True)
    d1, d2, d3, d4, d5, d6, a2, a3 = sp.symbols("d1 d2 d3 d4 d5 d6 a2 a3", real=True)

    def A(th, d, a, al):
        return sp.Matrix([[sp.cos(th), -sp.sin(th) * sp.cos(al), sp.sin(th) * sp.sin(al), a * sp.cos(th)],
                          [sp.sin(th), sp.cos(th) * sp.cos(al), -sp.cos(th) * sp.sin(al), a * sp.sin(th)],
                          [0, sp.sin(al), sp.cos(al), d], [0, 0, 0, 1]])

    h = sp.pi / 2
    T = sp.eye(4)
    for row in [(t[0], d1, 0, h), (t[1], d2, a2, 0), (t[2], d4 - d3, a3, 0), (t[3], 0, 0, -h), (t[4], d5, 0, h),
                (t[5], d6, 0, 0)]:
        T = T * A(*row)
    c = [sp.cos(x) for x in t]
    s = [sp.sin(x) for x in t]
    c234, s234 = sp.cos(t[1] + t[2] + t[3]), sp.sin(t[1] + t[2] + t[3])
    c23, s23 = sp.cos(t[1] + t[2]), sp.sin(t[1] + t[2])
    c1, s1, c2, s2, c5, s5, c6, s6 = c[0], s[0], c[1], s[1], c[4], s[4], c[5], s[5]
    D = d2 - d3 + d4
    paper = [
        [-c6 * (s1 * s5 - c1 * c234 * c5) - c1 * s234 * s6, s6 * (s1 * s5 - c1 * c234 * c5) - c1 * s234 * c6,
         s1 * c5 + c1 * s5 * c234,
         d6 * (c1 * c234 * s5 + s1 * c5) + D * s1 + a2 * c1 * c2 - d5 * c1 * s234 + a3 * c1 * c23],
        [c6 * (c1 * s5 + s1 * c234 * c5) - s1 * s234 * s6, -s6 * (c1 * s5 + s1 * c234 * c5) - s1 * s234 * c6,
         -c1 * c5 + s1 * s5 * c234,
         d6 * (s1 * c234 * s5 - c1 * c5) - D * c1 + a2 * s1 * c2 - d5 * s1 * s234 + a3 * s1 * c23],
        [c234 * s6 + s234 * c5 * c6, c234 * c6 - s234 * c5 * s6, s234 * s5,
         d1 + a2 * s2 + a3 * s23 + d5 * c234 + d6 * s5 * s234],
    ]
    for i in range(3):
        for j in range(4):
            diff = sp.expand(sp.expand_trig(T[i, j] - paper[i][j]))
            assert diff == 0, f"eq. 9 element ({i + 1},{j + 1}) differs: {diff}"


# --------------------------------------------------------------------------------- frames --
def test_mount_and_tool(arm, bare):
    rng = np.random.default_rng(RNG_SEED + 3)
    M, G = ROBOT.arm.mount.matrix(), ROBOT.arm.tool.matrix()
    for q in rng.uniform(-np.pi, np.pi, (50, 6)):
        np.testing.assert_allclose(arm.fk(q), M @ bare.fk_flange(q) @ G, atol=1e-14)
    tool = Pose3((0.01, -0.02, 0.15), (0.1, -0.2, 0.3))
    mount = Pose3((0.2, 0.1, 0.4), (0.0, 0.05, 1.2))
    other = arm.with_tool(tool).with_mount(mount)
    for q in rng.uniform(-np.pi, np.pi, (50, 6)):
        np.testing.assert_allclose(other.fk(q), mount.matrix() @ bare.fk_flange(q) @ tool.matrix(), atol=1e-14)
        np.testing.assert_allclose(other.fk_frames(q)[-1], mount.matrix() @ bare.fk_flange(q), atol=1e-14)
        np.testing.assert_allclose(other.fk_frames(q)[0], mount.matrix(), atol=1e-15)


def test_fk_batch_equals_fk():
    rng = np.random.default_rng(RNG_SEED + 4)
    arm = ArmKinematics.from_spec(ROBOT.arm, tool=Pose3((0.01, 0.02, 0.1), (0.3, 0.2, 0.1)),
                                  mount=Pose3((0.1, 0.2, 0.3), (0.1, -0.2, 0.5)))
    Q = rng.uniform(-2 * np.pi, 2 * np.pi, (20000, 6))
    Tb = arm.fk_batch(Q)
    assert Tb.shape == (20000, 4, 4)
    for i in range(0, 20000, 997):
        np.testing.assert_allclose(Tb[i], arm.fk(Q[i]), atol=1e-14)
    np.testing.assert_allclose(arm.fk_batch(Q[0]), arm.fk(Q[0])[None], atol=1e-14)   # a single (6,) row


# ------------------------------------------------------------------------------- Jacobian --
def numeric_jacobian(arm: ArmKinematics, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    J = np.empty((6, 6))
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        Tp, Tm = arm.fk(q + dq), arm.fk(q - dq)
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ arm.fk(q)[:3, :3].T   # R_dot R^T = [w]x
        J[3:, i] = (W[2, 1] - W[1, 2]) / 2, (W[0, 2] - W[2, 0]) / 2, (W[1, 0] - W[0, 1]) / 2
    return J


@pytest.mark.parametrize("with_tool", [False, True])
def test_jacobian_against_finite_differences(arm, with_tool):
    if with_tool:
        arm = arm.with_tool(Pose3((0.02, -0.03, 0.2), (0.4, 0.1, -0.3)))
        arm = arm.with_mount(Pose3((0.1, 0, 0.4), (0.2, 0.1, 0.7)))
    rng = np.random.default_rng(RNG_SEED + 5)
    for q in rng.uniform(-np.pi, np.pi, (40, 6)):
        np.testing.assert_allclose(arm.jacobian(q), numeric_jacobian(arm, q), atol=2e-9)


def test_jacobian_batch_equals_jacobian(arm):
    rng = np.random.default_rng(RNG_SEED + 6)
    other = arm.with_tool(Pose3((0.02, -0.03, 0.2), (0.4, 0.1, -0.3))).with_mount(Pose3((0.1, 0, 0.4), (0.2, 0.1, 0.7)))
    Q = rng.uniform(-np.pi, np.pi, (200, 6))
    Jb = other.jacobian_batch(Q)
    for i in range(0, 200, 17):
        np.testing.assert_allclose(Jb[i], other.jacobian(Q[i]), atol=1e-14)


def test_manipulability(arm):
    rng = np.random.default_rng(RNG_SEED + 7)
    moved = arm.with_tool(Pose3((0.0, 0.05, 0.2), (0.3, 0.0, 0.0))).with_mount(Pose3((1, 2, 3), (0.5, 0.2, 0.1)))
    for q in rng.uniform(-np.pi, np.pi, (30, 6)):
        m = arm.manipulability(q)
        assert m == pytest.approx(abs(np.linalg.det(arm.jacobian(q))), rel=1e-9)
        assert moved.manipulability(q) == pytest.approx(m, rel=1e-9)   # independent of base frame and tool point
    generic = np.array([0.3, -1.0, 1.2, -0.5, 1.1, 0.2])
    assert arm.manipulability(generic) > 1e-3
    wrist, elbow = generic.copy(), generic.copy()
    wrist[4] = 0.0
    elbow[2] = 0.0
    shoulder = np.array([0.3, math.pi / 2, 0.0, -math.pi / 2, 1.1, 0.2])   # wrist centre over the q1 axis
    for q in (wrist, elbow, shoulder):
        assert arm.manipulability(q) < 1e-12
    assert arm.singularity_margins(shoulder)["shoulder_m"] < 1e-15
    assert arm.singularity_margins(shoulder)["shoulder"] < 1e-15
    assert arm.singularity_margins(wrist)["wrist"] < 1e-15
    assert arm.singularity_margins(elbow)["elbow"] < 1e-15


@HYP
@given(st.lists(st.floats(-6.3, 6.3), min_size=6, max_size=6))
def test_fk_is_a_rigid_transform(q):
    arm = ArmKinematics.from_spec(ROBOT.arm)
    T = arm.fk(q)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-14)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


# ------------------------------------------------------------------------------ bad input --
def test_bad_joint_vectors_raise_input_error(arm):
    with pytest.raises(InputError) as e:
        arm.fk([0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
    assert e.value.field == "q_rad"
    with pytest.raises(InputError, match=r"shape \(5,\)"):
        arm.fk(np.zeros(5))
    with pytest.raises(InputError):
        arm.fk_batch(np.zeros((3, 5)))
    with pytest.raises(InputError):
        arm.jacobian([0, 0, 0, 0, 0, float("inf")])


def test_tables_the_analytic_ik_cannot_handle_raise_config_error():
    rows = [(r.theta_offset_rad, r.d_m, r.a_m, r.alpha_rad) for r in DH]
    bad = list(rows)
    bad[1] = (0.0, 0.1, 0.4, math.pi / 2)       # joint 2 not parallel to joint 3
    with pytest.raises(ConfigError) as e:
        ArmKinematics(bad)
    assert e.value.field == "arm.dh[1].alpha_deg"
    bad = list(rows)
    bad[3] = (0.0, 0.0, 0.05, -math.pi / 2)     # a4 != 0
    with pytest.raises(ConfigError, match=r"arm.dh\[3\].a_m"):
        ArmKinematics(bad)
    with pytest.raises(ConfigError, match="6"):
        ArmKinematics(rows[:5])
    fk_only = ArmKinematics(bad, analytic_ik=False)   # FK and Jacobian still work
    assert fk_only.fk(np.zeros(6)).shape == (4, 4)
    with pytest.raises(ConfigError, match="analytic_ik"):
        fk_only.ik(np.eye(4))
    with pytest.raises(ConfigError, match="finite"):
        ArmKinematics([(0.0, float("nan"), 0.0, 0.0)] * 6)


def test_singularity_margins_use_the_wrist_centre():
    """With a6 != 0 and a tool the wrist centre is still DH frame 5's origin."""
    h = math.pi / 2
    arm = ArmKinematics([(0.1, 0.1, 0, -h), (0.2, 0.05, -0.4, 0), (0, 0.02, 0.35, 0), (0.3, 0.07, 0, h),
                         (0, 0.09, 0, -h), (0.4, 0.08, 0.03, 0.5)], tool=Pose3((0.0, 0.0, 0.2), (0.0, 0.0, 0.0)),
                        mount=Pose3((0.3, 0.0, 0.0), (0.0, 0.0, 0.7)))
    rng = np.random.default_rng(RNG_SEED + 8)
    D = 0.05 + 0.02 + 0.07
    for q in rng.uniform(-np.pi, np.pi, (20, 6)):
        o5 = arm.with_mount(None).fk_frames(q)[5][:3, 3]
        m = arm.singularity_margins(q)
        R = math.hypot(o5[0], o5[1])
        assert m["shoulder_m"] == pytest.approx(math.sqrt(R * R - D * D), abs=1e-12)   # z1 . p5 = D
        assert m["shoulder"] == pytest.approx(m["shoulder_m"] / R, abs=1e-12)
        assert m["wrist"] == pytest.approx(abs(math.sin(q[4])), abs=1e-15)
        assert m["elbow"] == pytest.approx(abs(math.sin(q[2])), abs=1e-15)
