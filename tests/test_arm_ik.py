"""Analytic arm IK: every solution, verified; singularities; reach; batched; cross-checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.errors import ConfigError, InputError, KinematicsError, UnreachableError
from ammr.firmware_spec import load_robot
from ammr.firmware_spec.robot import Pose3
from ammr.kinematics import (IK_TOLERANCES, ArmKinematics, IKFlag, IKTolerances, dh_matrix,
                                         nearest_representation, representations, wrap_to_pi)

ROBOT = load_robot()
ARM = ArmKinematics.from_spec(ROBOT.arm)
BARE = ArmKinematics.from_spec(ROBOT.arm, mount=None, tool=None)
TWO_PI = 2 * math.pi
HYP = settings(max_examples=40, derandomize=True, deadline=None, database=None)


def fk_errors(arm: ArmKinematics, Q: np.ndarray, T: np.ndarray) -> np.ndarray:
    """max |FK(q) - T| over the 16 elements, per row of Q (M, 6)."""
    return np.abs(arm.fk_batch(Q) - T).reshape(len(Q), -1).max(axis=1)


def distance_mod_2pi(Q: np.ndarray, q) -> np.ndarray:
    """L-inf distance of each row of Q from q, comparing angles modulo 2 pi."""
    return np.abs(wrap_to_pi(np.asarray(Q) - np.asarray(q))).max(axis=-1)


def shoulder_singular_q(arm: ArmKinematics, q1=0.4, q2=1.7, q3=-0.5, q5=1.1, q6=0.2) -> np.ndarray:
    """A configuration whose wrist centre lies on the (offset) q1 axis, with q3 and q5 generic:
    the x1-component of the wrist centre, a2 c2 + a3 c23 + d5 e4 s234, is zero."""
    dh = arm.dh
    e4 = math.copysign(1.0, dh.alpha_rad[3])
    a2, a3, d5 = dh.a_m[1], dh.a_m[2], dh.d_m[4]
    s234 = -(a2 * math.cos(q2) + a3 * math.cos(q2 + q3)) / (d5 * e4)
    q4 = math.asin(s234) - q2 - q3
    return np.array([q1, q2, q3, q4, q5, q6])


# ---------------------------------------------------------------------------- round trips --
@pytest.mark.parametrize("span", [math.pi, TWO_PI])
def test_round_trip_on_thousands_of_random_poses(span):
    rng = np.random.default_rng(12345 if span == math.pi else 54321)
    Qgen = rng.uniform(-span, span, (3000, 6))
    Ts = ARM.fk_batch(Qgen)
    counts = []
    for q, T in zip(Qgen, Ts):
        res = ARM.ik(T)
        Q = res.q_rad
        assert np.isfinite(Q).all()
        assert (np.abs(Q) <= math.pi + 1e-12).all()
        assert fk_errors(ARM, Q, T).max() < 1e-9
        assert distance_mod_2pi(Q, q).min() < 1e-9, "the generating joints are not among the solutions"
        branches = res.branches
        assert list(branches) == sorted(set(branches)) and len(branches) <= 8
        assert res.n_rejected == 0
        counts.append(len(res))
    assert max(counts) == 8 and np.mean(counts) > 6   # most random poses have all 8


def test_solution_objects():
    q = np.array([0.3, -1.0, 1.2, -0.5, 1.1, 0.2])
    res = ARM.ik(ARM.fk(q))
    assert len(res) == 8 and res.flags == IKFlag.NONE
    for i, s in enumerate(res):
        assert s.branch == i and (s.shoulder, s.wrist, s.elbow) == (i >> 2 & 1, i >> 1 & 1, i & 1)
        assert s.residual < 1e-12 and s.flags == IKFlag.NONE
        assert (math.sin(s.q_rad[4]) >= 0) == (s.wrist == 0)
        assert (math.sin(s.q_rad[2]) >= 0) == (s.elbow == 0)
        np.testing.assert_array_equal(s.array(), res.q_rad[i])
    assert res[3].q_rad == res.solutions[3].q_rad
    # the wrist flip: branch b+2 has the same q1, -q5, q6 + pi and q2 + q3 + q4 + pi
    for b in (0, 1, 4, 5):
        a, f = res.q_rad[b], res.q_rad[b + 2]
        assert distance_mod_2pi([f[0], f[4], f[5], f[1:4].sum()],
                                [a[0], -a[4], a[5] + math.pi, a[1:4].sum() + math.pi]) < 1e-9
    raw = ARM.ik_raw(ARM.fk(q))
    assert [r[0] for r in raw] == [s.q_rad for s in res]


@HYP
@given(q=st.lists(st.floats(-TWO_PI, TWO_PI), min_size=6, max_size=6),
       tool_xyz=st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3),
       tool_rpy=st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3),
       mount_xyz=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
       mount_rpy=st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3))
def test_round_trip_with_any_tool_and_mount(q, tool_xyz, tool_rpy, mount_xyz, mount_rpy):
    arm = ARM.with_tool(Pose3(tuple(tool_xyz), tuple(tool_rpy))).with_mount(Pose3(tuple(mount_xyz), tuple(mount_rpy)))
    T = arm.fk(q)
    res = arm.ik(T, q_ref_rad=q)          # the reference resolves the angles a singular pose leaves free
    assert fk_errors(arm, res.q_rad, T).max() < 1e-9
    # hypothesis finds the corners (q3 = 0 next to q5 = 1e-9): there the pose determines the
    # joints only to ~sqrt(roundoff), so membership is asserted away from them; FK always
    if min(arm.singularity_margins(q).values()) > 1e-3:
        assert distance_mod_2pi(res.q_rad, q).min() < 1e-8
    b = arm.ik_batch(T, q_ref_rad=q)
    assert distance_mod_2pi(b.q_rad[0][b.valid[0]], res.q_rad).max() < 1e-9


def random_ur_family_table(rng) -> list[tuple[float, float, float, float]]:
    """A random table of the structure the analytic IK handles: any signs of alpha1/4/5, any
    link lengths and offsets along the parallel axes, any theta offsets, any a6/alpha6."""
    h = math.pi / 2
    s = rng.choice([-1.0, 1.0], 3)
    off = rng.uniform(-math.pi, math.pi, 6) * (rng.random(6) < 0.5)
    a2 = rng.choice([-1, 1]) * rng.uniform(0.1, 0.8)
    a3 = rng.choice([-1, 1]) * rng.uniform(0.1, 0.8)
    return [(off[0], rng.uniform(0.0, 0.3), 0.0, s[0] * h),
            (off[1], rng.uniform(-0.2, 0.2), a2, 0.0),
            (off[2], rng.uniform(-0.2, 0.2), a3, 0.0),
            (off[3], rng.uniform(-0.2, 0.2), 0.0, s[1] * h),
            (off[4], rng.uniform(-0.2, 0.2), 0.0, s[2] * h),
            (off[5], rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.05) * (rng.random() < 0.5),
             rng.uniform(-math.pi, math.pi) * (rng.random() < 0.5))]


def test_round_trip_on_random_geometries():
    rng = np.random.default_rng(777)
    for _ in range(25):
        arm = ArmKinematics(random_ur_family_table(rng), mount=Pose3((0.1, 0.2, 0.3), (0.1, 0.2, 0.3)),
                            tool=Pose3((0.0, 0.01, 0.1), (0.0, 0.3, 0.0)))
        Qgen = rng.uniform(-math.pi, math.pi, (120, 6))
        Ts = arm.fk_batch(Qgen)
        batch = arm.ik_batch(Ts)
        for i, (q, T) in enumerate(zip(Qgen, Ts)):
            res = arm.ik(T)
            assert fk_errors(arm, res.q_rad, T).max() < 1e-9
            assert distance_mod_2pi(res.q_rad, q).min() < 1e-8
            assert list(np.flatnonzero(batch.valid[i])) == list(res.branches)
            assert distance_mod_2pi(batch.q_rad[i, list(res.branches)], res.q_rad).max() < 1e-9


def test_universal_robots_own_dh_table():
    """UR's published UR5 table (a2, a3 < 0, alpha4 = +90, alpha5 = -90, the shoulder offset in d4)."""
    h = math.pi / 2
    ur = ArmKinematics([(0, 0.089159, 0, h), (0, 0, -0.425, 0), (0, 0, -0.39225, 0), (0, 0.10915, 0, h),
                        (0, 0.09465, 0, -h), (0, 0.0823, 0, 0)])
    rng = np.random.default_rng(99)
    for q in rng.uniform(-math.pi, math.pi, (300, 6)):
        T = ur.fk(q)
        res = ur.ik(T)
        assert fk_errors(ur, res.q_rad, T).max() < 1e-9 and distance_mod_2pi(res.q_rad, q).min() < 1e-9


# --------------------------------------------------------------------------- singularities --
def check_all_valid(arm, res, T, tol=1e-9):
    Q = res.q_rad
    assert np.isfinite(Q).all() and len(Q) >= 1
    assert fk_errors(arm, Q, T).max() < tol


def nearest(res, q):
    """The solution nearest q (mod 2 pi) and its distance."""
    d = distance_mod_2pi(res.q_rad, q)
    return res[int(np.argmin(d))], float(d.min())


@pytest.mark.parametrize("q5", [0.0, -0.0, math.pi, -math.pi, 3e-13])
def test_wrist_singularity(q5):
    """sin q5 = 0: joint 6 is parallel to joints 2-4 and the pose leaves a one-parameter family.
    Convention: q6 from the reference, q2-q4 follow; flagged; never NaN."""
    q = np.array([0.3, -1.0, 1.2, -0.5, q5, 0.7])
    T = ARM.fk(q)
    res = ARM.ik(T)                                    # reference: zeros
    check_all_valid(ARM, res, T)
    singular = [s for s in res if s.flags & IKFlag.WRIST_SINGULAR]
    assert len(singular) == 2 and len(res) < 8         # this q1 root's two wrist branches merged
    for s in singular:
        assert s.flags & IKFlag.REFERENCE_USED and s.wrist == 0 and s.q_rad[5] == 0.0
        assert abs(wrap_to_pi(s.q_rad[0] - q[0])) < 1e-12
    res = ARM.ik(T, q_ref_rad=q)                       # the generating q as the reference
    check_all_valid(ARM, res, T)
    sol, d = nearest(res, q)
    assert d < 1e-9 and sol.flags & IKFlag.WRIST_SINGULAR
    res = ARM.ik(T, q_ref_rad=[0, 0, 0, 0, 0, 2.5])
    check_all_valid(ARM, res, T)
    # what the pose fixes is the total rotation about the four parallel axes: q2 + q3 + q4 + c5 q6
    c5 = math.cos(q5)
    for s in res:
        if s.flags & IKFlag.WRIST_SINGULAR:
            assert s.q_rad[5] == pytest.approx(2.5, abs=1e-15)
            assert abs(wrap_to_pi(sum(s.q_rad[1:4]) + c5 * s.q_rad[5] - (q[1:4].sum() + c5 * q[5]))) < 1e-9


@pytest.mark.parametrize("q5", [1e-4, 1e-6, 1e-8])
def test_near_the_wrist_singularity_is_still_exact(q5):
    q = np.array([0.3, -1.0, 1.2, -0.5, q5, 0.7])
    T = ARM.fk(q)
    res = ARM.ik(T)
    assert res.flags == IKFlag.NONE
    check_all_valid(ARM, res, T)
    assert nearest(res, q)[1] < 1e-7


@pytest.mark.parametrize("q3", [0.0, math.pi])
def test_elbow_singularity(q3):
    q = np.array([0.3, -1.0, q3, -0.5, 1.1, 0.2])
    T = ARM.fk(q)
    res = ARM.ik(T)
    check_all_valid(ARM, res, T)
    sol, d = nearest(res, q)
    assert d < 1e-7 and sol.flags == IKFlag.ELBOW_SINGULAR and sol.elbow == 0
    assert not any(s.elbow for s in res if s.flags & IKFlag.ELBOW_SINGULAR)   # merged: only b3 = 0
    assert len(res) < 8


def test_shoulder_singularity():
    q = shoulder_singular_q(ARM)
    assert ARM.singularity_margins(q)["shoulder_m"] < 1e-12
    T = ARM.fk(q)
    res = ARM.ik(T)
    check_all_valid(ARM, res, T)
    assert len(res) <= 4 and all(s.flags & IKFlag.SHOULDER_SINGULAR and s.shoulder == 0 for s in res)
    sol, d = nearest(res, q)
    assert d < 1e-7 and sol.flags == IKFlag.SHOULDER_SINGULAR


def test_every_singularity_at_once():
    q = np.array([0.4, math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.3])   # stretched, straight up, wrist folded
    T = ARM.fk(q)
    res = ARM.ik(T, q_ref_rad=q)
    check_all_valid(ARM, res, T)
    sol, d = nearest(res, q)
    assert d < 1e-7
    assert sol.flags == IKFlag.WRIST_SINGULAR | IKFlag.ELBOW_SINGULAR | IKFlag.SHOULDER_SINGULAR | IKFlag.REFERENCE_USED


def test_degenerate_geometries_use_the_reference():
    """D = 0 with the wrist centre on the q1 axis leaves q1 free; |a2| = |a3| folded leaves q2 free."""
    h = math.pi / 2
    no_offset = ArmKinematics([(0, 0.1, 0, h), (0, 0.05, 0.4, 0), (0, -0.05, 0.3, 0), (0, 0, 0, -h), (0, 0.1, 0, h),
                               (0, 0.08, 0, 0)])
    q = np.array([0.7, h, 0.0, -h, 0.4, 0.3])      # wrist centre straight above the base
    T = no_offset.fk(q)
    res = no_offset.ik(T, q_ref_rad=q)
    check_all_valid(no_offset, res, T)
    assert all(s.flags & IKFlag.SHOULDER_SINGULAR and s.flags & IKFlag.REFERENCE_USED for s in res)
    assert distance_mod_2pi(res.q_rad, q).min() < 1e-9
    res0 = no_offset.ik(T)                          # q1 = 0 by convention, still exact
    check_all_valid(no_offset, res0, T)
    assert all(s.q_rad[0] == 0.0 for s in res0)
    equal = ArmKinematics([(0, 0.1, 0, h), (0, 0.1, 0.4, 0), (0, 0.0, 0.4, 0), (0, 0, 0, -h), (0, 0.1, 0, h),
                           (0, 0.08, 0, 0)])
    q = np.array([0.2, 0.5, math.pi, 0.3, 0.9, 0.1])   # folded: frame 4 on joint 2's axis
    T = equal.fk(q)
    res = equal.ik(T, q_ref_rad=q)
    check_all_valid(equal, res, T)
    sol, d = nearest(res, q)
    assert d < 1e-9 and sol.flags == IKFlag.ELBOW_SINGULAR | IKFlag.REFERENCE_USED
    res0 = equal.ik(T)
    check_all_valid(equal, res0, T)
    assert [s.q_rad[1] for s in res0 if s.flags & IKFlag.REFERENCE_USED] == [0.0]


# ------------------------------------------------------------------- singular sweeps --
# Seeded sweeps of poses at and near each singularity. The oracle for "what is reachable" is built
# from the DH matrices alone (no IK code): for wrist angles (q1, q5, q6), T14 = A1^-1 T (A5 A6)^-1
# must be the planar A2 A3 A4, whose frame-4 origin at distance r from joint 2's axis needs
# cos q3 = (r^2 - a2^2 - a3^2) / (2 a2 a3) (law of cosines).
TOL = IK_TOLERANCES


def dh_batch(arm: ArmKinematics, i: int, q_rad: np.ndarray) -> np.ndarray:
    """A_i (paper eq. 7, corrected) for an array of joint angles, shape (M, 4, 4)."""
    t = np.asarray(q_rad, dtype=float) + arm.dh.theta_offset_rad[i]
    d, a, al = arm.dh.d_m[i], arm.dh.a_m[i], arm.dh.alpha_rad[i]
    ct, st_, ca, sa = np.cos(t), np.sin(t), math.cos(al), math.sin(al)
    A = np.zeros(t.shape + (4, 4))
    A[..., 0, :] = np.stack([ct, -st_ * ca, st_ * sa, a * ct], axis=-1)
    A[..., 1, :] = np.stack([st_, ct * ca, -ct * sa, a * st_], axis=-1)
    A[..., 2, 1], A[..., 2, 2], A[..., 2, 3], A[..., 3, 3] = sa, ca, d, 1.0
    return A


def test_dh_batch_is_dh_matrix():
    for i in range(6):
        for q in (-2.0, 0.0, 0.7):
            dh = BARE.dh
            np.testing.assert_allclose(dh_batch(BARE, i, np.array([q]))[0],
                                       dh_matrix(q + dh.theta_offset_rad[i], dh.d_m[i], dh.a_m[i], dh.alpha_rad[i]),
                                       atol=1e-15)


def elbow_sines(T_flange: np.ndarray, q1: float, q5: float, q6_rad, arm: ArmKinematics = BARE) -> np.ndarray:
    """|sin q3| that the pose ``T_flange`` (T_arm_base_flange: ``arm``'s DH product) needs with
    wrist angles (q1, q5, q6) for each q6 in ``q6_rad``; NaN where frame 4 is outside the 2-link
    annulus (that q6 does not reach). Oracle: DH matrices and the law of cosines only."""
    q6 = np.atleast_1d(np.asarray(q6_rad, dtype=float))
    A1 = dh_batch(arm, 0, np.array([q1]))[0]
    A5 = dh_batch(arm, 4, np.array([q5]))[0]
    T14 = np.linalg.inv(A1) @ T_flange @ np.linalg.inv(A5 @ dh_batch(arm, 5, q6))
    a2, a3 = arm.dh.a_m[1], arm.dh.a_m[2]
    r2 = T14[:, 0, 3] ** 2 + T14[:, 1, 3] ** 2
    c3 = (r2 - a2 ** 2 - a3 ** 2) / (2 * a2 * a3)
    with np.errstate(invalid="ignore"):
        return np.where(np.abs(c3) <= 1.0, np.sqrt(1.0 - c3 * c3), np.nan)


def assert_scalar_equals_batch(res, batch, i: int) -> None:
    """Same branches, same flags, same angles (to rounding; +-pi compared mod 2 pi)."""
    assert list(np.flatnonzero(batch.valid[i])) == list(res.branches)
    assert [int(f) for f in batch.flags[i, list(res.branches)]] == [int(s.flags) for s in res]
    if len(res):
        assert distance_mod_2pi(batch.q_rad[i, list(res.branches)], res.q_rad).max() < 1e-12


def shoulder_margin(q) -> float:
    """sin of half the angle between the two q1 roots: |x1 . p5| / |p5_xy|, from FK frames
    (x1: frame 1's x axis, p5: the wrist centre, DH frame 5's origin)."""
    F = BARE.fk_frames(q)
    p5 = F[5][:3, 3]
    return abs(F[1][:3, 0] @ p5) / math.hypot(p5[0], p5[1])


def signed_margins(rng, n: int, lo_exp: float, hi_exp: float, tol: float) -> np.ndarray:
    """+-10^U(lo_exp, hi_exp), 10 % exact zeros, none within a factor 3 of ``tol`` (in that band
    rounding of the pose decides which side of the tolerance it falls)."""
    m = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(lo_exp, hi_exp, n)
    while True:
        band = (np.abs(m) > tol / 3) & (np.abs(m) < 3 * tol)
        if not band.any():
            break
        m[band] = rng.choice([-1.0, 1.0], band.sum()) * 10.0 ** rng.uniform(lo_exp, hi_exp, band.sum())
    m[rng.random(n) < 0.1] = 0.0
    return m


def generic_q(rng, n: int) -> np.ndarray:
    """Random joints away from every singularity (|sin q3|, |sin q5|, shoulder margin > 0.05)."""
    out = []
    while len(out) < n:
        q = rng.uniform(-math.pi, math.pi, 6)
        if abs(math.sin(q[2])) > 0.05 and abs(math.sin(q[4])) > 0.05 and shoulder_margin(q) > 0.05:
            out.append(q)
    return np.array(out)


def test_the_issues_wrist_singular_example_solves_with_q6_in_its_interval():
    """q5 = 0 and only q6 in about [0.680, 2.817] reaches (the issue's example): q6 is the nearest
    point of that interval to the reference (inside it by the elbow margin: both elbow branches),
    the reference itself when it is inside."""
    q = np.array([0.0, 0.0, 0.5, -1.0, 0.0, 1.0])
    T = ARM.fk(q)
    grid = np.linspace(-math.pi, math.pi, 400001)
    lo, hi = grid[np.isfinite(elbow_sines(BARE.fk(q), q[0], q[4], grid))][[0, -1]]
    assert lo == pytest.approx(0.680, abs=2e-3) and hi == pytest.approx(2.817, abs=2e-3)
    for ref6, expected in ((0.0, lo), (-1.0, lo), (2.0, 2.0), (3.0, hi), (-2.5, hi)):
        res = ARM.ik(T, q_ref_rad=[0, 0, 0, 0, 0, ref6])
        check_all_valid(ARM, res, T)
        fam = [s for s in res if abs(wrap_to_pi(s.q_rad[0] - q[0])) < 1e-9]
        assert sorted(s.elbow for s in fam) == [0, 1]
        assert all(s.flags & IKFlag.WRIST_SINGULAR and s.flags & IKFlag.REFERENCE_USED for s in fam)
        assert all(s.q_rad[5] == pytest.approx(expected, abs=2e-5) for s in fam)
        b = ARM.ik_batch(T, q_ref_rad=[0, 0, 0, 0, 0, ref6])
        assert_scalar_equals_batch(res, b, 0)


def test_exactly_wrist_singular_poses_all_solve_with_every_reachable_branch():
    """300 poses with sin q5 = 0 (each the FK of a valid q), references zero or random: every one
    solves; the singular q1 root has both elbow branches wherever some q6 gives both; q6 is the
    reference when that reaches with both elbows, else the nearest q6 that does (to the oracle's
    grid step); scalar = batch."""
    rng = np.random.default_rng(1105)
    N = 300
    Q = rng.uniform(-math.pi, math.pi, (N, 6))
    Q[:, 4] = rng.choice([0.0, math.pi, -math.pi], N)
    refs = np.where(rng.random((N, 1)) < 0.5, 0.0, rng.uniform(-math.pi, math.pi, (N, 6)))
    Ts = ARM.fk_batch(Q)
    batch = ARM.ik_batch(Ts, q_ref_rad=refs)
    grid = np.linspace(-math.pi, math.pi, 3600, endpoint=False)
    step = grid[1] - grid[0]
    n_both = 0
    for i, (q, T, ref) in enumerate(zip(Q, Ts, refs)):
        res = ARM.ik(T, q_ref_rad=ref)                     # raises if the pose is refused
        check_all_valid(ARM, res, T)
        assert_scalar_equals_batch(res, batch, i)
        fam = [s for s in res if abs(wrap_to_pi(s.q_rad[0] - q[0])) < 1e-9]
        assert fam and all(s.flags & IKFlag.WRIST_SINGULAR and s.wrist == 0 for s in fam)
        s3 = elbow_sines(BARE.fk(q), q[0], q[4], grid)
        inner = s3 > 1e-6                                  # both elbow branches, clear of the tolerance
        if inner.any():
            n_both += 1
            assert sorted(s.elbow for s in fam) == [0, 1], f"pose {i}: an elbow branch is missing"
            q6 = fam[0].q_rad[5]
            assert all(s.q_rad[5] == q6 for s in fam)
            if elbow_sines(BARE.fk(q), q[0], q[4], ref[5])[0] > 1e-6:
                assert abs(wrap_to_pi(q6 - ref[5])) < 1e-15           # the reference itself
            else:
                d = abs(wrap_to_pi(q6 - ref[5]))
                d_grid = np.abs(wrap_to_pi(grid[inner] - ref[5])).min()
                assert d_grid - step - 1e-9 <= d <= d_grid + 1e-12     # the nearest that reaches
    assert n_both > 250


def test_exactly_wrist_singular_poses_on_random_geometries():
    """The same on 20 random tables of the handled family (signs of alpha, negative d5, offsets,
    a6/alpha6) with a mount and a tool: every pose solves, with both elbow branches on the
    singular root wherever some q6 gives both; scalar = batch."""
    rng = np.random.default_rng(1106)
    grid = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    n_both = 0
    for _ in range(20):
        arm = ArmKinematics(random_ur_family_table(rng), mount=Pose3((0.1, 0.2, 0.3), (0.1, 0.2, 0.3)),
                            tool=Pose3((0.0, 0.01, 0.1), (0.0, 0.3, 0.0)))
        bare = arm.with_mount(None).with_tool(None)
        Q = rng.uniform(-math.pi, math.pi, (30, 6))
        Q[:, 4] = rng.choice([0.0, math.pi], 30) - arm.dh.theta_offset_rad[4]     # theta5 = 0 or pi
        refs = rng.uniform(-math.pi, math.pi, (30, 6))
        Ts = arm.fk_batch(Q)
        batch = arm.ik_batch(Ts, q_ref_rad=refs)
        for i, (q, T) in enumerate(zip(Q, Ts)):
            res = arm.ik(T, q_ref_rad=refs[i])
            check_all_valid(arm, res, T)
            assert_scalar_equals_batch(res, batch, i)
            fam = [s for s in res if abs(wrap_to_pi(s.q_rad[0] - q[0])) < 1e-9]
            assert fam and all(s.flags & IKFlag.WRIST_SINGULAR for s in fam)
            if (elbow_sines(bare.fk(q), q[0], q[4], grid, bare) > 1e-5).any():
                n_both += 1
                assert sorted(s.elbow for s in fam) == [0, 1]
    assert n_both > 400


@pytest.mark.parametrize("kind", ["wrist", "elbow", "shoulder"])
def test_near_singular_sweeps(kind):
    """Hundreds of seeded poses at and near one singularity (margins 1e-16 .. 1e-3 and exact zeros,
    the other joints generic): every pose solves, FK residual < 1e-9, scalar = batch, and the
    number of solutions is what the documented tolerance says: merged (one, flagged) at or below
    it, both branches above it."""
    rng = np.random.default_rng({"wrist": 51, "elbow": 52, "shoulder": 53}[kind])
    N = 300
    Q = generic_q(rng, N)
    refs = rng.uniform(-math.pi, math.pi, (N, 6))
    if kind == "wrist":
        margin = signed_margins(rng, N, -16, -3, TOL.wrist_rad)
        Q[:, 4] = rng.choice([0.0, math.pi], N) + margin
    elif kind == "elbow":
        margin = signed_margins(rng, N, -16, -3, TOL.elbow_rad)
        Q[:, 2] = rng.choice([0.0, math.pi], N) + margin
    else:
        margin = signed_margins(rng, N, -15, -3, TOL.shoulder_rad)
        for i in range(N):
            while True:   # q2, q3 such that the wrist centre can be put on the q1 axis with q4
                q2, q3 = rng.uniform(-math.pi, math.pi, 2)
                a2, a3, d5 = BARE.dh.a_m[1], BARE.dh.a_m[2], BARE.dh.d_m[4]
                if abs(a2 * math.cos(q2) + a3 * math.cos(q2 + q3)) < 0.8 * d5 and abs(math.sin(q3)) > 0.05:
                    break
            Q[i] = shoulder_singular_q(ARM, Q[i, 0], q2, q3, Q[i, 4], Q[i, 5])
            Q[i, 3] += margin[i]
        margin = np.array([shoulder_margin(q) for q in Q])   # the margin as the tolerance measures it
    Ts = ARM.fk_batch(Q)
    batch = ARM.ik_batch(Ts, q_ref_rad=refs)
    counts = {"merged": 0, "two": 0}
    for i, (q, T) in enumerate(zip(Q, Ts)):
        res = ARM.ik(T, q_ref_rad=refs[i])
        check_all_valid(ARM, res, T)
        assert_scalar_equals_batch(res, batch, i)
        if kind == "wrist":
            s5 = abs(math.sin(q[4]))
            fam = [s for s in res if abs(wrap_to_pi(s.q_rad[0] - q[0])) < 1e-6]
            if s5 <= TOL.wrist_rad:
                counts["merged"] += 1
                assert sorted(s.elbow for s in fam) == [0, 1] and all(s.wrist == 0 for s in fam)
                assert all(s.flags & IKFlag.WRIST_SINGULAR for s in fam)
            else:
                counts["two"] += 1
                assert not any(s.flags & IKFlag.WRIST_SINGULAR for s in res)
                gen = int(math.sin(q[4]) < 0)
                assert sorted(s.elbow for s in fam if s.wrist == gen) == [0, 1]
                # the wrist flip (-q5, q6 + pi): its elbows as the oracle says (unless near its boundary)
                s3 = elbow_sines(BARE.fk(q), q[0], -q[4], q[5] + math.pi + np.array([-1e-3, 0.0, 1e-3]))
                flip = sorted(s.elbow for s in fam if s.wrist != gen)
                if (s3 > 1e-3).all():
                    assert flip == [0, 1]
                elif np.isnan(s3).all():
                    assert flip == []
        elif kind == "elbow":
            s3 = abs(math.sin(q[2]))
            grp = [s for s in res if abs(wrap_to_pi(s.q_rad[0] - q[0])) < 1e-6 and s.wrist == int(math.sin(q[4]) < 0)]
            if s3 <= TOL.elbow_rad:
                counts["merged"] += 1
                assert len(grp) == 1 and grp[0].elbow == 0 and grp[0].flags == IKFlag.ELBOW_SINGULAR
            else:
                counts["two"] += 1
                assert sorted(s.elbow for s in grp) == [0, 1] and all(s.flags == IKFlag.NONE for s in grp)
        else:
            gen = int(math.sin(q[4]) < 0)
            grp = [s for s in res if s.wrist == gen]
            if margin[i] <= TOL.shoulder_rad:
                counts["merged"] += 1
                assert all(s.flags & IKFlag.SHOULDER_SINGULAR and s.shoulder == 0 for s in res)
                assert sorted(s.elbow for s in grp) == [0, 1]
            else:
                counts["two"] += 1
                assert not any(s.flags & IKFlag.SHOULDER_SINGULAR for s in res)
                assert sorted((s.shoulder, s.elbow) for s in grp) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert counts["merged"] > 50 and counts["two"] > 50, counts


@pytest.mark.parametrize("kinds", [("wrist", "elbow"), ("wrist", "shoulder"), ("elbow", "shoulder"),
                                   ("wrist", "elbow", "shoulder")])
def test_compound_near_singular_sweeps(kinds):
    """Two or three singularities near at once (independent margins 1e-17 .. 1e-3): every pose
    solves, FK residual < 1e-9, scalar = batch. This is where |sin q5| in [1e-10, 1e-5] leaves
    q6 resolved only to ~1e-16 / |sin q5| and a stretched or folded elbow then missed its reach."""
    rng = np.random.default_rng(71 + len(kinds) * 7 + ("elbow" in kinds) * 3)
    N = 300
    Q = generic_q(rng, N)
    if "shoulder" in kinds:
        a2, a3, d5 = BARE.dh.a_m[1], BARE.dh.a_m[2], BARE.dh.d_m[4]
        for i in range(N):
            q3 = Q[i, 2]
            q2 = rng.uniform(-math.pi, math.pi)
            while abs(a2 * math.cos(q2) + a3 * math.cos(q2 + q3)) >= 0.8 * d5:
                q2, q3 = rng.uniform(-math.pi, math.pi, 2)
            Q[i] = shoulder_singular_q(ARM, Q[i, 0], q2, q3, Q[i, 4], Q[i, 5])
        Q[:, 3] += rng.choice([-1.0, 1.0], N) * 10.0 ** rng.uniform(-17, -3, N)
    if "elbow" in kinds:    # after the shoulder: q3 -> 0 or pi moves the wrist centre, q4 keeps s234
        Q[:, 2] = rng.choice([0.0, math.pi], N) + rng.choice([-1.0, 1.0], N) * 10.0 ** rng.uniform(-17, -3, N)
    if "wrist" in kinds:
        Q[:, 4] = rng.choice([0.0, math.pi], N) + rng.choice([-1.0, 1.0], N) * 10.0 ** rng.uniform(-17, -3, N)
    Ts = ARM.fk_batch(Q)
    refs = rng.uniform(-math.pi, math.pi, (N, 6))
    batch = ARM.ik_batch(Ts, q_ref_rad=refs)
    for i, T in enumerate(Ts):
        res = ARM.ik(T, q_ref_rad=refs[i])
        check_all_valid(ARM, res, T)
        assert_scalar_equals_batch(res, batch, i)


def test_one_tolerance_set_decides_in_scalar_and_batch():
    """Another tolerance set moves every decision the same way in ik and ik_batch."""
    loose = IKTolerances(wrist_rad=1e-5, elbow_rad=1e-4, shoulder_rad=1e-4, fk_residual=1e-4)
    arm = ArmKinematics.from_spec(ROBOT.arm, tolerances=loose)
    assert arm.tolerances == loose and ARM.tolerances == IK_TOLERANCES
    rng = np.random.default_rng(61)
    Q = generic_q(rng, 200)
    Q[:100, 4] = signed_margins(rng, 100, -8, -2, loose.wrist_rad)
    Q[100:, 2] = signed_margins(rng, 100, -8, -2, loose.elbow_rad)
    Ts = arm.fk_batch(Q)
    batch = arm.ik_batch(Ts)
    for i, (q, T) in enumerate(zip(Q, Ts)):
        res = arm.ik(T)
        check_all_valid(arm, res, T, tol=1e-4)      # a loose wrist tolerance costs accuracy: ~ wrist_rad
        assert_scalar_equals_batch(res, batch, i)
        fam = [s for s in res if abs(wrap_to_pi(s.q_rad[0] - q[0])) < 1e-6]
        if i < 100:
            assert all(bool(s.flags & IKFlag.WRIST_SINGULAR) == (abs(q[4]) <= loose.wrist_rad) for s in fam)
        else:
            grp = [s for s in fam if s.wrist == int(math.sin(q[4]) < 0)]
            assert len(grp) == (1 if abs(q[2]) <= loose.elbow_rad else 2)


def test_tolerances_are_validated():
    for bad in (dict(reach_m=0.0), dict(wrist_rad=float("nan")), dict(elbow_rad=-1e-7), dict(fk_residual=float("inf")),
                dict(elbow_rad=0.6), dict(wrist_rad=1e-8)):
        with pytest.raises(ConfigError) as e:
            IKTolerances(**bad)
        assert e.value.field == f"tolerances.{next(iter(bad))}"
    with pytest.raises(ConfigError, match="tolerances"):
        ArmKinematics.from_spec(ROBOT.arm, tolerances=1e-9)


# ----------------------------------------------------------------------------------- reach --
def test_unreachable_says_how_far():
    ur = BARE._ur
    rmax = abs(ur.a2) + abs(ur.a3)
    for height, radius in ((1.5, abs(ur.D)), (1.5, 0.05), (ur.d1 + 0.3, 0.05), (3.0, 0.0), (0.6, abs(ur.D))):
        # wrist centre at (radius from the q1 axis, height), tool z vertical; at q1 = 0, z1 = e1 (0, -1, 0)
        p5 = np.array([0.0, -ur.e1 * math.copysign(radius, ur.D), height])
        T = np.eye(4)
        T[:3, 3] = p5 + [0, 0, ur.d6]
        e_shoulder = max(abs(ur.D) - radius, 0.0)
        e_planar = max(math.hypot(ur.d5, height - ur.d1) - rmax, 0.0)
        expected = math.hypot(e_shoulder, e_planar)
        if expected == 0.0:
            check_all_valid(BARE, BARE.ik(T), T)
            continue
        with pytest.raises(UnreachableError) as e:
            BARE.ik(T)
        assert e.value.distance_m == pytest.approx(expected, abs=1e-12)
        assert e.value.field == "T_base_tool" and f"{expected:.4g}"[:4] in str(e.value)
        b = BARE.ik_batch(T)
        assert not b.reachable[0] and b.excess_m[0] == pytest.approx(expected, abs=1e-12)


def test_moving_a_pose_out_of_reach_reports_the_move():
    """A stretched arm's target moved outward along the arm by delta is out by delta (for the
    generating branch; the nearest branch decides)."""
    q = np.array([0.3, 0.4, 0.0, 0.2, 1.0, 0.5])
    T = BARE.fk(q)
    frames = BARE.fk_frames(q)
    outward = frames[4][:3, 3] - frames[1][:3, 3]
    outward -= (outward @ frames[1][:3, 2]) * frames[1][:3, 2]       # in the arm plane
    outward /= np.linalg.norm(outward)
    for delta in (1e-3, 0.05, 0.3):
        T2 = T.copy()
        T2[:3, 3] += delta * outward
        try:
            res = BARE.ik(T2)
            assert all(s.branch != 0 for s in res)              # only other branches can reach it
        except UnreachableError as e:
            assert 0.0 < e.distance_m <= delta + 1e-12


@HYP
@given(q=st.lists(st.floats(-math.pi, math.pi), min_size=6, max_size=6), scale=st.floats(2.0, 10.0))
def test_far_targets_are_unreachable_consistently(q, scale):
    T = ARM.fk(q)
    T[:3, 3] *= scale
    T[:3, 3] += [2.0, 0.0, 0.0]
    with pytest.raises(UnreachableError) as e:
        ARM.ik(T)
    assert e.value.distance_m > 0.0
    b = ARM.ik_batch(T)
    assert not b.valid.any() and b.excess_m[0] == pytest.approx(e.value.distance_m, abs=1e-12)
    assert np.isnan(b.q_rad).all()


# ------------------------------------------------------------------------------- batched --
def test_ik_batch_matches_scalar_everywhere():
    rng = np.random.default_rng(2024)
    Q = rng.uniform(-math.pi, math.pi, (3000, 6))
    Q[::7, 4] = 0.0                     # wrist singular
    Q[1::7, 2] = 0.0                    # elbow singular
    Q[2::7] = [shoulder_singular_q(ARM, q1=x) for x in Q[2::7, 0]]
    Ts = ARM.fk_batch(Q)
    Ts[3::7, :3, 3] *= 3.0              # out of reach
    ref = rng.uniform(-math.pi, math.pi, (3000, 6))
    b = ARM.ik_batch(Ts, q_ref_rad=ref)
    assert b.q_rad.shape == (3000, 8, 6) and b.valid.shape == (3000, 8) and b.flags.shape == (3000, 8)
    assert np.isfinite(b.q_rad[b.valid]).all() and np.isnan(b.q_rad[~b.valid]).all()
    for i, T in enumerate(Ts):
        try:
            res = ARM.ik(T, q_ref_rad=ref[i])
        except UnreachableError as e:
            assert not b.valid[i].any() and b.excess_m[i] == pytest.approx(e.distance_m, abs=1e-12)
            continue
        assert b.excess_m[i] == 0.0
        assert list(np.flatnonzero(b.valid[i])) == list(res.branches)
        assert distance_mod_2pi(b.q_rad[i, list(res.branches)], res.q_rad).max() < 1e-9   # +-pi may differ
        assert [int(f) for f in b.flags[i, list(res.branches)]] == [int(s.flags) for s in res]
    fast = ARM.ik_batch(Ts, q_ref_rad=ref, verify=False)
    np.testing.assert_array_equal(fast.valid, b.valid)
    np.testing.assert_array_equal(fast.q_rad[fast.valid], b.q_rad[b.valid])
    assert fk_errors(ARM, b.q_rad[b.valid], np.repeat(Ts, b.valid.sum(axis=1), axis=0)).max() < 1e-9


def test_ik_batch_small_chunks_and_shapes():
    Q = np.random.default_rng(5).uniform(-3, 3, (37, 6))
    Ts = ARM.fk_batch(Q)
    a, b = ARM.ik_batch(Ts, chunk=5), ARM.ik_batch(Ts)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.q_rad[a.valid], b.q_rad[b.valid])
    assert len(ARM.ik_batch(Ts[0])) == 1
    with pytest.raises(InputError):
        ARM.ik_batch(Ts[:, :3])
    with pytest.raises(InputError, match="q_ref_rad"):
        ARM.ik_batch(Ts, q_ref_rad=np.zeros((2, 6)))


# ---------------------------------------------------------------------------- joint limits --
def test_representations_inside_the_limits():
    q = np.array([0.5, -0.5, 3.0, -3.0, 0.0, math.pi])
    reps = ARM.representations(q)
    per_joint = [2, 2, 2, 2, 3, 2]        # 0 has -2pi, 0, 2pi inside +-2pi (bounds inclusive)
    assert reps.shape == (math.prod(per_joint), 6)
    assert (reps >= ARM.q_min_rad - 1e-12).all() and (reps <= ARM.q_max_rad + 1e-12).all()
    assert distance_mod_2pi(reps, q).max() < 1e-12
    narrow = representations(q, [-1.0] * 6, [1.0] * 6)
    assert narrow.shape == (0, 6)          # 3.0 has no representation in [-1, 1]
    one = representations([0.5] * 6, [-1.0] * 6, [7.0] * 6)
    assert one.shape == (2 ** 6, 6)


def test_nearest_representation():
    lo, hi = ARM.q_min_rad, ARM.q_max_rad
    q = np.array([3.0, -3.0, 0.1, 0.0, 1.0, -1.0])
    target = np.array([-3.2, 3.4, 6.3, -6.0, -5.3, 5.3])
    np.testing.assert_allclose(nearest_representation(q, target, lo, hi),
                               [3.0 - TWO_PI, -3.0 + TWO_PI, 0.1, -TWO_PI, 1.0 - TWO_PI, -1.0 + TWO_PI])  # 6.38 > 2pi
    # the nearest one may be outside the limits: then the nearest inside
    assert nearest_representation([-0.2] * 6, [9.0] * 6, lo, hi)[0] == pytest.approx(-0.2 + TWO_PI)
    assert nearest_representation([0.2] * 6, [9.0] * 6, lo, hi)[0] == pytest.approx(0.2)   # 0.2 + 2 pi > 2 pi
    assert nearest_representation([3.0] * 6, [0.0] * 6, [-1.0] * 6, [1.0] * 6) is None
    batch = nearest_representation(np.array([[0.5] * 6, [3.0] * 6]), np.zeros(6), [-1.0] * 6, [1.0] * 6)
    assert np.isnan(batch[1]).all() and (batch[0] == 0.5).all()


# ----------------------------------------------------------------------------- bad input --
def test_bad_targets_raise_input_error():
    T = ARM.fk(np.array([0.3, -1.0, 1.2, -0.5, 1.1, 0.2]))
    scaled = T.copy()
    scaled[:3, :3] *= 1.01
    for bad, pattern in ((np.full((4, 4), np.nan), "finite"), (T[:3], "shape"), (scaled, "orthonormal")):
        with pytest.raises(InputError, match=pattern) as e:
            ARM.ik(bad)
        assert e.value.field == "T_base_tool"
    mirrored = T.copy()
    mirrored[:3, 2] *= -1
    with pytest.raises(InputError, match="orthonormal"):
        ARM.ik(mirrored)
    bottom = T.copy()
    bottom[3, 0] = 0.5
    with pytest.raises(InputError, match="bottom row"):
        ARM.ik(bottom)
    with pytest.raises(InputError, match="q_ref_rad"):
        ARM.ik(T, q_ref_rad=[0.0] * 5)
    with pytest.raises(InputError):
        ARM.ik_raw(np.full((4, 4), np.inf))
    assert len(ARM.ik(T.tolist())) == 8        # nested lists work too


def test_verification_rejects_and_says_so():
    """An absurdly strict fk_residual tolerance rejects every candidate: a KinematicsError, not an answer."""
    strict = ArmKinematics.from_spec(ROBOT.arm, tolerances=IKTolerances(wrist_rad=1e-31, fk_residual=1e-30))
    T = strict.fk(np.array([0.3, -1.0, 1.2, -0.5, 1.1, 0.2]))
    with pytest.raises(KinematicsError, match="verification") as e:
        strict.ik(T)
    assert not isinstance(e.value, UnreachableError)
    b = strict.ik_batch(T)
    assert not b.valid.any() and b.excess_m[0] == 0.0      # rejected, not out of reach


# ----------------------------------------------------------------------------- cross-checks --
def same_solution_sets(ours: np.ndarray, theirs: np.ndarray, tol: float) -> bool:
    if len(ours) != len(theirs):
        return False
    return all(distance_mod_2pi(ours, t).min() < tol for t in theirs) and \
        all(distance_mod_2pi(theirs, o).min() < tol for o in ours)


def test_cross_check_against_ur_analytic_ik():
    """ur-analytic-ik (C++, UR's published DH) agrees after mapping conventions: the paper's
    Table 1 is UR's table with q2 offset by pi and the flange turned by pi about z, i.e.
    FK_paper(q) = FK_UR(q + (0, pi, 0, 0, 0, 0)) Rz(pi) = FK_UR(q + (0, pi, 0, 0, 0, pi))."""
    ua = pytest.importorskip("ur_analytic_ik", reason="test-only dependency: pip install ur-analytic-ik")
    if ROBOT.arm.model != "UR5":
        pytest.skip("robot.toml is not a UR5")
    offset = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])
    Rz_pi = np.diag([-1.0, -1.0, 1.0, 1.0])
    rng = np.random.default_rng(31337)
    for q in rng.uniform(-math.pi, math.pi, (400, 6)):
        np.testing.assert_allclose(BARE.fk(q), ua.ur5.forward_kinematics(*(q + offset)) @ Rz_pi, atol=1e-12)
        # the same as q6 + pi (UR5's a6 = alpha6 = 0: Rz(pi) commutes into A6), as the README says
        np.testing.assert_allclose(BARE.fk(q), ua.ur5.forward_kinematics(*(q + offset + [0, 0, 0, 0, 0, math.pi])),
                                   atol=1e-12)
        T = BARE.fk(q)
        theirs = np.array(ua.ur5.inverse_kinematics(np.ascontiguousarray(T @ Rz_pi))).reshape(-1, 6) - offset
        assert same_solution_sets(BARE.ik(T).q_rad, theirs, 1e-9)


def test_cross_check_against_ik_geo():
    """ik-geo (Rust, IK-Geo subproblem decomposition) on the product-of-exponentials form of our
    own DH table: no convention mapping at all. Its Python binding passes 3x3 rotations
    transposed (its own forward_kinematics returns R^T), so we hand it R^T."""
    ik_geo = pytest.importorskip("ik_geo", reason="test-only dependency: pip install ik-geo")
    F = BARE.fk_frames(np.zeros(6))
    h = [F[i][:3, 2].tolist() for i in range(6)]
    o = [F[i][:3, 3] for i in range(7)]
    p = [o[0].tolist()] + [(o[i] - o[i - 1]).tolist() for i in range(1, 7)]
    R0 = F[6][:3, :3]
    robot = ik_geo.Robot.three_parallel_two_intersecting(h, p)
    rng = np.random.default_rng(4242)
    for q in rng.uniform(-math.pi, math.pi, (300, 6)):
        T = BARE.fk(q)
        R_fk, t_fk = robot.forward_kinematics(q.tolist())
        np.testing.assert_allclose(np.array(R_fk).T, T[:3, :3] @ R0.T, atol=1e-12)
        np.testing.assert_allclose(t_fk, T[:3, 3], atol=1e-12)
        sols = robot.get_ik((T[:3, :3] @ R0.T).T.tolist(), T[:3, 3].tolist())
        theirs = np.array([s for s, least_squares in sols if not least_squares]).reshape(-1, 6)
        assert same_solution_sets(BARE.ik(T).q_rad, theirs, 1e-9)
