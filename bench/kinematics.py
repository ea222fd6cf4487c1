"""Kinematics benchmark: arm IK (single pose, all solutions; batched), FK, IK stream, odometry.

    python bench/kinematics.py [--quick]

Every figure is the best of several repeats (the machine is shared; the minimum is the least
disturbed run) and is printed with a ratio against baselines measured in the same run:

- ``ur-analytic-ik`` (C++/Eigen behind nanobind; UR's DH convention, mapped to ours) and
  ``ik-geo`` (Rust behind PyO3) when installed (both are in the ``dev`` extras);
- a straightforward numpy implementation of the same analytic IK (4x4 matrices, ``np.linalg.inv``),
  written here as the "obvious" way;
- a numerical IK with ``scipy.optimize.least_squares`` (one solution per call, from a seed
  0.3 rad away; the analytic solvers return all of them).

Targets (issue 3): single pose, all solutions, <= 15 us from Python; batched >= 1e6 poses/s.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import platform
import sys
import time
from typing import Callable

import numpy as np

from ammr.firmware_spec import load_robot
from ammr.kinematics import ArmKinematics, IKStream, MecanumKinematics, WheelOdometry, wrap_to_pi


CLOCK = time.process_time   # CPU time of this process: a shared machine's descheduling does not count


def best_of(fn: Callable[[], object], number: int, repeats: int) -> float:
    """Best time per call (s) of ``fn`` over ``repeats`` runs of ``number`` calls, GC off."""
    was = gc.isenabled()
    gc.disable()
    try:
        best = math.inf
        for _ in range(repeats):
            t0 = CLOCK()
            for _ in range(number):
                fn()
            best = min(best, (CLOCK() - t0) / number)
        return best
    finally:
        if was:
            gc.enable()


class Table:
    def __init__(self) -> None:
        self.rows: list[tuple[str, str, str]] = []

    def add(self, name: str, value: str, note: str = "") -> None:
        self.rows.append((name, value, note))
        print(f"  {name:<58} {value:>16}  {note}", flush=True)


def us(t: float) -> str:
    return f"{t * 1e6:.2f} us"


def rate(t: float, n: int) -> str:
    return f"{n / t:,.0f} /s"


def naive_ik(arm: ArmKinematics, T: np.ndarray) -> list[np.ndarray]:
    """The same analytic IK written the obvious way with numpy 4x4 matrices (baseline only:
    the paper's Table 1 structure, zero offsets, no mount/tool, no singularity handling)."""
    ur = arm._ur
    dh = arm.dh

    def A(i: int, th: float) -> np.ndarray:
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(dh.alpha_rad[i]), math.sin(dh.alpha_rad[i])
        return np.array([[ct, -st * ca, st * sa, dh.a_m[i] * ct], [st, ct * ca, -ct * sa, dh.a_m[i] * st],
                         [0, sa, ca, dh.d_m[i]], [0, 0, 0, 1.0]])

    p5 = T[:3, 3] - ur.d6 * T[:3, 2]
    R = np.hypot(p5[0], p5[1])
    phi = np.arctan2(p5[1], p5[0])
    delta = np.arcsin(ur.e1 * ur.D / R)
    out = []
    for th1 in (phi + delta, phi + np.pi - delta):
        z1 = A(0, th1)[:3, 2]
        w = T[:3, :3].T @ z1
        c5 = -ur.e4 * ur.e5 * w[2]
        for sgn in (1.0, -1.0):
            s5 = sgn * np.hypot(w[0], w[1])
            th5 = np.arctan2(s5, c5)
            th6 = np.arctan2(-ur.e4 * w[1] / s5, ur.e4 * w[0] / s5)
            T14 = np.linalg.inv(A(0, th1)) @ T @ np.linalg.inv(A(4, th5) @ A(5, th6))
            px, py = T14[0, 3], T14[1, 3]
            c3 = (px * px + py * py - ur.a2 ** 2 - ur.a3 ** 2) / (2 * ur.a2 * ur.a3)
            if abs(c3) > 1:
                continue
            for th3 in (np.arccos(c3), -np.arccos(c3)):
                th2 = np.arctan2(py, px) - np.arctan2(ur.a3 * np.sin(th3), ur.a2 + ur.a3 * np.cos(th3))
                th4 = np.arctan2(T14[1, 0], T14[0, 0]) - th2 - th3
                out.append(wrap_to_pi(np.array([th1, th2, th3, th4, th5, th6])))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run)")
    ap.add_argument("--wall", action="store_true", help="time with the wall clock instead of CPU time")
    args = ap.parse_args(argv)
    global CLOCK
    if args.wall:
        CLOCK = time.perf_counter
    reps = 3 if args.quick else 9
    n_single = 300 if args.quick else 2000
    n_batch = 20_000 if args.quick else 200_000

    robot = load_robot()
    arm = ArmKinematics.from_spec(robot.arm)                   # in base_link, with the mount
    bare = ArmKinematics.from_spec(robot.arm, mount=None, tool=None)
    rng = np.random.default_rng(2024)
    Q = rng.uniform(-math.pi, math.pi, (n_batch, 6))
    T_bare = bare.fk_batch(Q)
    T_arm = arm.fk_batch(Q)
    poses = [T_arm[i] for i in range(64)]
    poses_bare = [T_bare[i] for i in range(64)]

    print(f"ammr kinematics benchmark - {platform.python_implementation()} {platform.python_version()}, "
          f"numpy {np.__version__}, {platform.machine()}; {'wall' if args.wall else 'CPU'} time, best of {reps}")
    if hasattr(os, "getloadavg"):
        print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs (figures are noisier above ~1)")
    t = Table()

    # ------------------------------------------------------------------ single pose, all IK --
    print("\nArm IK, one pose, all solutions (mean over 64 poses; best of repeats)")

    def cycle(fn, items):
        it = iter(())

        def call():
            nonlocal it
            try:
                x = next(it)
            except StopIteration:
                it = iter(items)
                x = next(it)
            fn(x)
        return call

    t_raw = best_of(cycle(arm.ik_raw, poses), n_single, reps)
    t_rich = best_of(cycle(arm.ik, poses), n_single, reps)
    t_core = best_of(cycle(bare.ik_raw, poses_bare), n_single, reps)
    t.add("ours: ArmKinematics.ik_raw (tuples, finite check)", us(t_raw), "target <= 15 us")
    t.add("ours: ArmKinematics.ik (IKResult, orthonormality check)", us(t_rich), "target <= 15 us")
    t.add("ours: ik_raw without mount/tool", us(t_core))
    baselines: dict[str, float] = {}
    try:
        import ur_analytic_ik as ua
        Rz_pi = np.diag([-1.0, -1.0, 1.0, 1.0])
        ur_poses = [np.ascontiguousarray(p @ Rz_pi) for p in poses_bare]
        baselines["ur-analytic-ik (C++)"] = best_of(cycle(ua.ur5.inverse_kinematics, ur_poses), n_single, reps)
    except ImportError:
        t.add("ur-analytic-ik", "not installed", "pip install ur-analytic-ik")
    try:
        import ik_geo
        F = bare.fk_frames(np.zeros(6))
        o = [F[i][:3, 3] for i in range(7)]
        axes = [F[i][:3, 2].tolist() for i in range(6)]
        offsets = [o[0].tolist()] + [(o[i] - o[i - 1]).tolist() for i in range(1, 7)]
        robot_geo = ik_geo.Robot.three_parallel_two_intersecting(axes, offsets)
        R0t = F[6][:3, :3].T
        geo_args = [((p[:3, :3] @ R0t).T.tolist(), p[:3, 3].tolist()) for p in poses_bare]
        baselines["ik-geo (Rust)"] = best_of(cycle(lambda a: robot_geo.get_ik(*a), geo_args), n_single, reps)
    except ImportError:
        t.add("ik-geo", "not installed", "pip install ik-geo")
    baselines["straightforward numpy (same maths)"] = best_of(cycle(lambda p: naive_ik(bare, p), poses_bare),
                                                              max(n_single // 10, 20), reps)
    for name, tb in baselines.items():
        t.add(f"baseline: {name}", us(tb), f"ours ik_raw is {tb / t_raw:.2f}x, ik {tb / t_rich:.2f}x faster")

    try:
        from scipy.optimize import least_squares
        seeds = [Q[i] + rng.uniform(-0.3, 0.3, 6) for i in range(16)]

        def residual(q, T):
            F_ = bare.fk(q)
            return np.concatenate([F_[:3, 3] - T[:3, 3], 0.5 * (F_[:3, :3] - T[:3, :3]).ravel()])

        def numeric(i):
            return least_squares(residual, seeds[i], args=(T_bare[i],), xtol=1e-14, ftol=1e-14, gtol=1e-14)
        t_ls = best_of(cycle(numeric, list(range(16))), 16, max(reps // 3, 1))
        errs = [np.abs(bare.fk(numeric(i).x) - T_bare[i]).max() for i in range(16)]
        t.add("baseline: scipy least_squares (ONE solution, seeded)", us(t_ls),
              f"ours (all 8) is {t_ls / t_raw:.0f}x faster; its FK error {max(errs):.1e}")
    except ImportError:
        t.add("scipy least_squares", "not installed")

    # ------------------------------------------------------------------------------ batched --
    print(f"\nArm IK, batched (N = {n_batch:,} poses -> (N, 8, 6) + mask)")
    t_b = best_of(lambda: arm.ik_batch(T_arm), 1, reps)
    t_bn = best_of(lambda: arm.ik_batch(T_arm, verify=False), 1, reps)
    t.add("ours: ik_batch (verified)", rate(t_b, n_batch), "target >= 1,000,000 /s")
    t.add("ours: ik_batch(verify=False)", rate(t_bn, n_batch))
    n_loop = min(n_batch, 20_000)
    t_loop = best_of(lambda: [arm.ik_raw(T_arm[i]) for i in range(n_loop)], 1, max(reps // 3, 1)) / n_loop
    t.add("ours: a Python loop of ik_raw", rate(t_loop, 1), f"batched is {t_loop * n_batch / t_b:.1f}x")
    if "ur-analytic-ik (C++)" in baselines:
        Tu = np.ascontiguousarray(T_bare[:n_loop] @ np.diag([-1.0, -1.0, 1.0, 1.0]))
        t_ul = best_of(lambda: [ua.ur5.inverse_kinematics(Tu[i]) for i in range(n_loop)], 1, max(reps // 3, 1)) / n_loop
        t.add("baseline: a Python loop of ur-analytic-ik", rate(t_ul, 1),
              f"ours batched is {t_ul * n_batch / t_b:.1f}x faster")
    b = arm.ik_batch(T_arm[:20000])
    idx = np.nonzero(b.valid)
    err = np.abs(arm.fk_batch(b.q_rad[idx]) - T_arm[:20000][idx[0]]).max()
    t.add("check: max |FK(q) - T| over all batched solutions", f"{err:.1e}", f"{b.valid.sum(axis=1).mean():.2f} "
          "solutions per pose")

    # ----------------------------------------------------------------------------------- FK --
    print("\nArm FK")
    q0 = Q[0]
    t_fk = best_of(lambda: arm.fk(q0), n_single, reps)
    t.add("ours: ArmKinematics.fk (with mount and tool)", us(t_fk))
    t_fkb = best_of(lambda: arm.fk_batch(Q), 1, reps)
    t.add(f"ours: fk_batch (N = {n_batch:,})", rate(t_fkb, n_batch))
    if "ur-analytic-ik (C++)" in baselines:
        t_ufk = best_of(lambda: ua.ur5.forward_kinematics(*q0), n_single, reps)
        t.add("baseline: ur-analytic-ik forward_kinematics", us(t_ufk), f"ours is {t_ufk / t_fk:.2f}x")
    t_j = best_of(lambda: arm.jacobian(q0), n_single, reps)
    t.add("ours: jacobian (6x6, base frame)", us(t_j))

    # ------------------------------------------------------------------ stream and odometry --
    print("\nStreams")
    traj = np.linspace(Q[0], Q[0] + 0.5, 2001)
    T_traj = arm.fk_batch(traj)
    stream = IKStream(arm, traj[0], max_step_rad=0.5)
    t_s = best_of(lambda: [stream.update(T) for T in T_traj[1:]], 1, 1) / 2000
    t.add("ours: IKStream.update (IK + selection)", us(t_s))
    kin = MecanumKinematics.from_spec(robot.base)
    odo = WheelOdometry(kin, counts_per_wheel_rev=robot.encoder.counts_per_wheel_rev, counter_modulus=2 ** 16)
    counts = [[(i * d) % 65536 for d in (300, 310, 290, 305)] for i in range(5000)]
    odo.update(0.0, counts[0])
    t_o = best_of(lambda: [odo.update(0.01 * i, counts[i % 5000]) for i in range(1, 5000)], 1, 1) / 4999
    t.add("ours: WheelOdometry.update (exact SE(2))", us(t_o))
    w = kin.inverse([0.3, 0.1, 0.2])
    t.add("ours: MecanumKinematics.forward (twist + slip)", us(best_of(lambda: kin.forward(w), n_single, reps)))

    print("\nSummary")
    print(f"  single pose, all solutions: ik_raw {t_raw * 1e6:.2f} us, ik {t_rich * 1e6:.2f} us "
          f"(target 15 us: {'met' if t_rich <= 15e-6 else 'NOT met'})")
    print(f"  batched: {n_batch / t_b:,.0f} poses/s verified, {n_batch / t_bn:,.0f} unverified "
          f"(target 1,000,000: {'met' if n_batch / t_b >= 1e6 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
