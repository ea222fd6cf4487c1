"""``ammr demo``: the main job on the embedded default — the bridge and the emulated plant in one
process, drive a square and a strafe, stream a Cartesian arm trajectory through IK, and print a
summary (odometry against the plant's ground truth, arm tracking, frames, E2E rejects, timing).

By default it runs in real time over python-can's ``virtual`` bus (the bridge and the plant on
separate runners, as on the robot); ``--lockstep`` runs the same program on the simulated bus and
clock, as fast as the CPU allows.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import dataclass, field


def add_subparser(sub) -> None:
    p = sub.add_parser("demo", help="run the bridge against the emulated robot: square, strafe, arm circle",
                       description="Drive the emulated robot through a square and a strafe, stream a Cartesian "
                                   "arm trajectory through IK, and print a summary.")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated bus and clock (deterministic, faster than real time) instead of real time "
                        "over python-can's virtual bus")
    p.add_argument("--seed", type=int, default=0, help="plant seed (noise, dose counting)")
    p.add_argument("--quiet", action="store_true", help="only the summary")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="record the session (raw CAN frames + decoded ROS 2 topics) into an MCAP log; "
                        "read it with `ammr log` or Foxglove")
    from ammr.tools.log_cmd import add_can_layout_option

    add_can_layout_option(p)
    p.set_defaults(func=run)


@dataclass
class Phase:
    name: str
    t_start: float
    t_end: float = 0.0


@dataclass
class DemoResult:
    """What the demo measured (also used by the tests)."""

    sim_s: float = 0.0
    wall_s: float = 0.0
    path_m: float = 0.0
    odom_error_m: float = 0.0
    odom_yaw_error_rad: float = 0.0
    arm_error_max_m: float = 0.0
    arm_error_rms_m: float = 0.0
    arm_samples: int = 0
    tx_frames: int = 0
    rx_frames: int = 0
    rx_rejects: dict = field(default_factory=dict)
    board_rejects: dict = field(default_factory=dict)
    period_error_p99_ms: dict = field(default_factory=dict)
    bus_load: float = 0.0
    wake_late_p99_ms: float | None = None
    node_states: dict = field(default_factory=dict)
    flags: str = ""
    phases: list = field(default_factory=list)
    mode: str = ""
    record_path: str = ""                         # --record: the MCAP log
    record_counts: dict = field(default_factory=dict)
    record_frames: int = 0                        # raw CAN frames in it (either layout)


def run(args: argparse.Namespace) -> int:
    res = run_demo(lockstep=args.lockstep, seed=args.seed, progress=None if args.quiet else _progress,
                   record=args.record, can_layout=args.can_layout)
    print(format_summary(res))
    return 0 if res.odom_error_m < 0.05 and res.arm_samples > 0 else 1


def _progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_demo(*, lockstep: bool = False, seed: int = 0, progress=None, record: str | None = None,
             can_layout: str = "frames") -> DemoResult:
    from ammr.hil_tests.rig import LockstepRig, Rig

    rig: Rig
    if lockstep:
        rig = LockstepRig(seed=seed)
    else:
        from ammr.hil_tests.realtime_rig import RealtimeRig

        rig = RealtimeRig.with_plant(seed=seed)
    rec = None
    try:
        if record is not None:
            from ammr.bridge.recorder import McapRecorder

            # t0: the wall time of the bridge runner's t_s = 0.
            rec = McapRecorder(record, rig.spec, t0_unix_ns=time.time_ns() - round(rig.t_s * 1e9),
                               can_layout=can_layout)
            rec.attach(rig.core)
            rig.on_frame_seen(lambda seen: rec.tap(seen.sender, seen.frame))
        res = _program(rig, "lockstep (simulated bus and clock)" if lockstep else
                       "real time over python-can virtual", progress)
    finally:
        rig.close()
        if rec is not None:
            rec.finish()
    if rec is not None:
        if rec.error is not None:
            raise rec.error
        res.record_path, res.record_counts, res.record_frames = str(rec.path), dict(rec.counts), rec.can_frames
    return res


def _program(rig, mode: str, progress) -> DemoResult:
    import numpy as np

    from ammr.kinematics.planar import wrap_angle

    res = DemoResult(mode=mode)
    wall0 = time.perf_counter()
    say = progress or (lambda line: None)
    phases: list[Phase] = []

    def phase(name: str) -> None:
        if phases:
            phases[-1].t_end = rig.t_s
        phases.append(Phase(name, rig.t_s))
        say(f"[{rig.t_s:6.2f} s] {name}")

    def hold_twist(twist, duration_s):
        end = rig.t_s + duration_s
        while rig.t_s < end - 1e-9:
            rig.command(rig.bridge.set_twist, *twist)
            rig.run_for(min(0.05, end - rig.t_s))

    phase("boot and enable")
    rig.start()
    q_home = (0.0, -1.2, 1.2, -1.57, -1.57, 0.0)
    rig.command(rig.bridge.set_joint_targets, q_home)
    for side in range(4):
        phase(f"square: side {side + 1} of 4 (1 m at 0.5 m/s), then turn 90 degrees")
        hold_twist((0.5, 0.0, 0.0), 2.0)
        hold_twist((0.0, 0.0, math.pi / 4), 2.0)
    phase("strafe: 0.5 m left, 0.5 m right")
    hold_twist((0.0, 0.25, 0.0), 2.0)
    hold_twist((0.0, -0.25, 0.0), 2.0)
    # The radiation survey (plant_models/data/radiation_field.toml): past the drum at (1.5, 0.4)
    # on both sides -- 0.4 m to its right going out along y = 0, 0.4 m to its left coming back
    # along y = 0.8 -- so the log brackets the source (`ammr log survey` locates it).
    phase("survey: 2 m out past the drum, 0.8 m left, 1.5 m back")
    hold_twist((0.5, 0.0, 0.0), 4.0)
    hold_twist((0.0, 0.25, 0.0), 3.2)
    hold_twist((-0.5, 0.0, 0.0), 3.0)
    hold_twist((0.0, 0.0, 0.0), 0.8)

    phase("arm: Cartesian circle (r = 0.1 m, 4 s) through IK")
    rig.wait_for(lambda: rig.bridge.state().joints is not None and
                 max(abs(a - b) for a, b in zip(rig.bridge.state().joints.position_rad, q_home)) < 2e-3,
                 8.0, "arm at its start pose")
    arm = rig.bridge.arm_kin
    T0 = arm.fk(q_home)
    period = rig.spec.frame("ArmSync").period_s
    t0 = rig.t_s
    errors = []

    def target(t):
        T = T0.copy()
        a = 2 * math.pi * t / 4.0
        T[1, 3] += 0.1 * math.sin(a)
        T[2, 3] += 0.1 * (1 - math.cos(a))
        return T

    while rig.t_s - t0 < 4.0:
        rig.command(rig.bridge.stream_pose, target(rig.t_s - t0))
        rig.run_for(period)
        if rig.t_s - t0 > 0.5 and rig.has_truth:
            T = arm.fk(rig.true_joint_positions())
            errors.append(float(np.linalg.norm(T[:3, 3] - target(rig.t_s - t0)[:3, 3])))
    phase("stop and disable")
    rig.command(rig.bridge.set_joint_targets, q_home)
    hold_twist((0.0, 0.0, 0.0), 0.5)
    rig.command(rig.bridge.disable)           # ModeRequest DISABLE: the boards leave operational
    rig.run_for(0.3)
    st = rig.bridge.state()
    phases[-1].t_end = rig.t_s

    # -- summary figures --------------------------------------------------------------------
    res.sim_s = rig.t_s
    res.wall_s = time.perf_counter() - wall0
    if rig.has_truth:
        base = rig.world.base
        pose = st.odometry.pose
        res.path_m = base.distance_m
        res.odom_error_m = math.hypot(pose.x_m - base.x_m, pose.y_m - base.y_m)
        res.odom_yaw_error_rad = abs(wrap_angle(pose.yaw_rad - base.yaw_rad))
    if errors:
        res.arm_error_max_m = max(errors)
        res.arm_error_rms_m = math.sqrt(statistics.fmean(e * e for e in errors))
        res.arm_samples = len(errors)
    res.tx_frames = st.tx_frames
    res.rx_frames = st.rx.frames
    res.rx_rejects = {k: getattr(st.rx, k) for k in ("unknown_id", "bad_dlc", "decode_errors", "e2e_crc_errors",
                                                      "e2e_seq_errors")}
    res.board_rejects = {n: (h.board_e2e_crc_errors, h.board_e2e_seq_errors) for n, h in st.nodes.items()}
    res.node_states = {n: (h.state.name.lower() if h.state is not None else "?") for n, h in st.nodes.items()}
    res.flags = ", ".join(f.name.lower() for f in type(st.flags) if f and f in st.flags) or "none"
    for name in ("WheelCommand", "ArmSync", "Heartbeat_Host"):
        times = [s.t_s for s in rig.frames_of(name, since_s=phases[1].t_start)]
        p = rig.spec.frame(name).period_s
        errs = sorted(abs((b - a) - p) for a, b in zip(times, times[1:]))
        if errs:
            res.period_error_p99_ms[name] = errs[min(len(errs) - 1, int(0.99 * len(errs)))] * 1e3
    res.bus_load = rig.bus_load()
    late = rig.wake_lateness_p99_s()
    res.wake_late_p99_ms = None if late is None else late * 1e3
    res.phases = [(p.name, p.t_start, p.t_end) for p in phases]
    return res


def format_summary(r: DemoResult) -> str:
    lines = [f"ammr demo — {r.mode}",
             f"  ran {r.sim_s:.1f} s of robot time in {r.wall_s:.1f} s wall ({r.sim_s / max(r.wall_s, 1e-9):.1f}x)",
             f"  base: {r.path_m:.2f} m driven; odometry vs ground truth: {r.odom_error_m * 1e3:.3f} mm, "
             f"{math.degrees(r.odom_yaw_error_rad):.4f} deg",
             f"  arm: Cartesian circle tracked by the true joints: max {r.arm_error_max_m * 1e3:.2f} mm, "
             f"rms {r.arm_error_rms_m * 1e3:.2f} mm over {r.arm_samples} samples",
             f"  frames: bridge sent {r.tx_frames}, received {r.rx_frames}; bus load {r.bus_load:.1%}",
             "  rejects at the bridge: " + (", ".join(f"{k} {v}" for k, v in r.rx_rejects.items()) or "none"),
             "  rejects at the boards (E2E crc/seq): " + ", ".join(f"{n} {c}/{s}" for n, (c, s) in r.board_rejects.items()),
             "  periodic TX, p99 period error: " + ", ".join(f"{k} {v:.3f} ms" for k, v in r.period_error_p99_ms.items())]
    if r.wake_late_p99_ms is not None:
        lines.append(f"  bridge loop wake lateness p99: {r.wake_late_p99_ms:.3f} ms")
    lines.append("  boards: " + ", ".join(f"{n} {s}" for n, s in r.node_states.items()) + f"; bridge flags: {r.flags}")
    if r.record_path:
        batched = any(k.endswith("/batch") for k in r.record_counts)
        lines.append(f"  log: {r.record_path} ({sum(r.record_counts.values())} messages; {r.record_frames} raw CAN "
                     f"frames{', batched' if batched else ''}): `ammr log info {r.record_path}`, or open it in "
                     "Foxglove")
    return "\n".join(lines)
