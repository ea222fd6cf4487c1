"""IK solution selection for command streams (paper eqs 10-11, corrected) and its flip guard."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ammr.errors import BranchFlipError, ConfigError, InputError, KinematicsError, UnreachableError
from ammr.firmware_spec import load_robot
from ammr.kinematics import ArmKinematics, IKFlag, IKStream, SelectFlag
from ammr.kinematics.selection import select_solution

ROBOT = load_robot()
ARM = ArmKinematics.from_spec(ROBOT.arm)


def trajectory(q_start, q_end, n: int) -> np.ndarray:
    """n + 1 joint vectors on the straight line from q_start to q_end (equal steps)."""
    s = np.linspace(0.0, 1.0, n + 1)[:, None]
    return np.asarray(q_start) + s * (np.asarray(q_end) - np.asarray(q_start))


def follow(stream: IKStream, Q: np.ndarray, times=None):
    results = []
    for i, T in enumerate(ARM.fk_batch(Q[1:])):
        results.append(stream.update(T) if times is None else stream.update(T, times[i + 1]))
    return results


@pytest.mark.parametrize("joint", [0, 5], ids=["q1", "q6"])
def test_through_plus_minus_pi_without_a_branch_change(joint):
    start = np.array([0.4, -1.2, 1.1, -0.6, 1.0, 0.3])
    end = start.copy()
    start[joint], end[joint] = 2.9, 3.5            # crosses +pi: the IK returns -2.78..., the stream 3.5
    Q = trajectory(start, end, 120)
    stream = IKStream(ARM, Q[0], k1=0.5, max_step_rad=0.05)
    results = follow(stream, Q)
    assert all(r.accepted for r in results)
    assert len({r.branch for r in results}) == 1
    assert not any(r.flags & SelectFlag.BRANCH_CHANGED for r in results)
    np.testing.assert_allclose(np.array([r.q_rad for r in results]), Q[1:], atol=1e-9)   # not wrapped
    assert stream.q_rad[joint] == pytest.approx(3.5)
    assert results[0].flags & SelectFlag.NO_VELOCITY and not results[1].flags & SelectFlag.NO_VELOCITY


def test_through_the_wrist_singularity_stays_continuous():
    """q5 from +0.2 to -0.2 through exactly 0 while q4 and q6 turn: the chosen joints follow the
    generating trajectory, the wrist branch (the sign of sin q5) changes once, nothing jumps."""
    n = 100
    Q = trajectory([0.3, -1.0, 1.2, -0.5, 0.2, 0.4], [0.35, -0.9, 1.1, -0.3, -0.2, 0.9], n)
    assert Q[n // 2, 4] == 0.0
    stream = IKStream(ARM, Q[0], k1=0.5, max_step_rad=0.05)
    results = follow(stream, Q)
    nominal = np.abs(np.diff(Q, axis=0)).max()
    steps = np.abs(np.diff(np.array([Q[0]] + [r.q_rad for r in results]), axis=0)).max(axis=1)
    assert all(r.accepted for r in results) and steps.max() < 3 * nominal
    singular = [i for i, r in enumerate(results) if r.ik_flags & IKFlag.WRIST_SINGULAR]
    assert singular == [n // 2 - 1]
    changes = [i for i, r in enumerate(results) if r.flags & SelectFlag.BRANCH_CHANGED]
    assert len(changes) == 1 and results[changes[0]].branch ^ results[0].branch == 2   # the wrist bit
    for i, r in enumerate(results):
        np.testing.assert_allclose(ARM.fk(r.q_rad), ARM.fk(Q[i + 1]), atol=1e-9)       # always the pose
        if i not in singular:
            np.testing.assert_allclose(r.q_rad, Q[i + 1], atol=1e-8)                   # and the joints


def test_a_branch_flip_is_refused():
    q0 = np.array([0.3, -1.0, 1.2, -0.5, 1.0, 0.2])
    stream = IKStream(ARM, q0, max_step_rad=0.3)
    T_far = ARM.fk(q0 + [1.2, 0.3, -0.4, 0.5, 0.6, -0.7])   # reachable, but far from q0 in every branch
    with pytest.raises(BranchFlipError) as e:
        stream.update(T_far)
    assert 1 <= e.value.joint <= 6 and e.value.step_rad > 0.3 and f"q{e.value.joint}" in str(e.value)
    np.testing.assert_array_equal(stream.q_rad, q0)             # nothing moved
    flagging = IKStream(ARM, q0, max_step_rad=0.3, on_flip="flag")
    r = flagging.update(T_far)
    assert not r.accepted and r.flags & SelectFlag.STEP_LIMIT and r.step_rad == pytest.approx(e.value.step_rad)
    assert r.step_joint == e.value.joint
    np.testing.assert_array_equal(flagging.q_rad, q0)
    r = flagging.update(ARM.fk(q0 + 0.01))                        # the stream goes on from q0
    assert r.accepted and r.flags == SelectFlag.NO_VELOCITY


def test_a_joint_that_would_have_to_unwind_is_a_flip():
    """q6 driven past its +2 pi limit: no in-limit representation is near; the best candidate
    left is the wrist flip (q6 by about pi) or a full turn back, and the guard refuses both."""
    start = np.array([0.3, -1.0, 1.2, -0.5, 1.0, 6.1])
    Q = trajectory(start, start + [0, 0, 0, 0, 0, 0.4], 40)
    stream = IKStream(ARM, Q[0], max_step_rad=0.1)
    with pytest.raises(BranchFlipError) as e:
        follow(stream, Q)
    assert e.value.joint == 6 and e.value.step_rad > 3.0
    assert stream.q_rad[5] <= ARM.q_max_rad[5]


def test_prediction_equal_steps_and_timed():
    q0 = np.array([0.3, -1.0, 1.2, -0.5, 1.0, 0.2])
    dq = np.array([0.01, -0.02, 0.015, 0.0, 0.01, 0.03])
    stream = IKStream(ARM, q0)
    np.testing.assert_array_equal(stream.predict(), q0)
    stream.update(ARM.fk(q0 + dq))
    stream.update(ARM.fk(q0 + 2 * dq))
    np.testing.assert_allclose(stream.predict(), q0 + 3 * dq, atol=1e-9)   # q1 + (q1 - q2), no dt factor
    timed = IKStream(ARM, q0, time_s=10.0)
    timed.update(ARM.fk(q0 + dq), 10.001)
    timed.update(ARM.fk(q0 + 3 * dq), 10.003)                                # velocity dq per ms
    np.testing.assert_allclose(timed.predict(10.0065), q0 + 6.5 * dq, atol=1e-9)
    with pytest.raises(InputError, match="time_s"):
        timed.update(ARM.fk(q0), 10.003)
    with pytest.raises(InputError, match="time_s is required"):
        timed.update(ARM.fk(q0))
    with pytest.raises(InputError, match="without a time"):
        stream.update(ARM.fk(q0), 1.0)


def test_the_chosen_representation_is_the_one_nearest_the_prediction():
    q0 = np.array([0.3, -1.0, 1.2, -0.5, 1.0, 3.1])
    stream = IKStream(ARM, q0, k1=0.0)               # k2 = 1: purely the prediction
    stream.update(ARM.fk(q0 + [0, 0, 0, 0, 0, 0.03]))
    r = stream.update(ARM.fk(q0 + [0, 0, 0, 0, 0, 0.06]))   # 3.16 > pi: IK gives -3.12...
    assert r.q_rad[5] == pytest.approx(3.16) and r.cost < 1e-18
    assert r.q_pred_rad[5] == pytest.approx(3.16)


def test_narrow_limits_exclude_solutions():
    lim = ARM.with_limits([-1.0, -3.0, -3.0, -3.0, -3.0, -3.0], [1.0, 3.0, 3.0, 3.0, 3.0, 3.0])
    q0 = np.array([0.3, -1.0, 1.2, -0.5, 1.0, 0.2])
    r = IKStream(lim, q0).update(lim.fk(q0 + 0.01))
    assert r.flags & SelectFlag.LIMITS_EXCLUDED and r.n_candidates < 8 and r.accepted
    tight = ARM.with_limits([-0.1] * 6, [0.1] * 6)
    with pytest.raises(KinematicsError, match="joint limits"):
        IKStream(tight, np.zeros(6)).update(tight.fk(q0))   # every solution has a joint outside +-0.1
    with pytest.raises(InputError, match="limits"):
        IKStream(tight, q0)


def test_unreachable_targets_leave_the_stream_alone():
    q0 = np.array([0.3, -1.0, 1.2, -0.5, 1.0, 0.2])
    stream = IKStream(ARM, q0)
    T = ARM.fk(q0)
    T[:3, 3] += [3.0, 0.0, 0.0]
    with pytest.raises(UnreachableError):
        stream.update(T)
    np.testing.assert_array_equal(stream.q_rad, q0)


def test_select_solution_is_the_pure_rule():
    lo, hi = ARM.q_min_rad, ARM.q_max_rad
    prev = np.zeros(6)
    cands = np.array([[0.1] * 6, [-0.1] * 6, [2 * math.pi + 0.05] * 6])
    i, q, cost = select_solution(cands, prev, prev, lo, hi)
    assert i == 2 and np.allclose(q, 0.05) and cost == pytest.approx(6 * 0.05 ** 2)   # modulo 2 pi
    i, _, _ = select_solution(cands[:2], prev, prev, lo, hi)
    assert i == 0                                                     # ties: the lower index
    assert select_solution(np.empty((0, 6)), prev, prev, lo, hi)[0] == -1
    assert select_solution(cands, prev, prev, [-0.01] * 6, [0.01] * 6)[0] == -1


def test_configuration_is_checked():
    q0 = np.zeros(6)
    for kw, field in (({"k1": 0.3, "k2": 0.3}, "k2"), ({"k1": -0.1}, "k1"), ({"k1": 1.5}, "k1"),
                      ({"max_step_rad": 0.0}, "max_step_rad"), ({"on_flip": "ignore"}, "on_flip"),
                      ({"weights": [1, 1, 1, 1, 1, -1]}, "weights")):
        with pytest.raises(ConfigError) as e:
            IKStream(ARM, q0, **kw)
        assert e.value.field == field
    s = IKStream(ARM, q0, k1=0.25)
    assert (s.k1, s.k2) == (0.25, 0.75)
    with pytest.raises(InputError):
        IKStream(ARM, [0.0] * 5)
