"""Analytic arm IK: every solution, verified; singularities; reach; batched; cross-checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.errors import InputError, KinematicsError, UnreachableError
from ammr.firmware_spec import load_robot
from ammr.firmware_spec.robot import Pose3
from ammr.plant_models.kinematics import ArmKinematics, IKFlag, nearest_representation, representations, wrap_to_pi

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
    """An absurdly strict verify_tol rejects every candidate: a KinematicsError, not an answer."""
    strict = ArmKinematics.from_spec(ROBOT.arm, verify_tol=1e-30)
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
    FK_paper(q) = FK_UR(q + (0, pi, 0, 0, 0, 0)) Rz(pi)."""
    ua = pytest.importorskip("ur_analytic_ik", reason="test-only dependency: pip install ur-analytic-ik")
    if ROBOT.arm.model != "UR5":
        pytest.skip("robot.toml is not a UR5")
    offset = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])
    Rz_pi = np.diag([-1.0, -1.0, 1.0, 1.0])
    rng = np.random.default_rng(31337)
    for q in rng.uniform(-math.pi, math.pi, (400, 6)):
        np.testing.assert_allclose(BARE.fk(q), ua.ur5.forward_kinematics(*(q + offset)) @ Rz_pi, atol=1e-12)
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
