"""The firmware's contract where the bridge alone never goes: over-limit commands, torn sets,
repeated frames, lost e-stop frames, a latch that must hold, units and timing against ground
truth. Each test kills defects of the mutation catalogue (hil_tests/mutants.py) that the other
suites let survive (issue 13). Frames a correct bridge never sends are put on the bus by a
second sender ("bench" frames through the lockstep bus), with the bridge's own stream of that
frame dropped meanwhile, so the board sees one sender at a time."""

from __future__ import annotations

import math

import pytest

from ammr.plant_models.faults import Fault
from ammr.protocol.codec import Codec
from ammr.protocol.frame import Frame
from ammr.protocol.messages import (
    ArmMode,
    ArmSync,
    DriveMode,
    JointCommand,
    ModeRequest,
    NodeState,
    RequestedMode,
    TargetNode,
    WheelCommand,
    WheelFault,
)

pytestmark = [pytest.mark.truth, pytest.mark.faults, pytest.mark.lockstep_only]

Q_START = (0.0, -1.2, 1.2, -1.57, -1.57, 0.0)


def bench_send(rig, msg, codec):
    """Put ``msg`` on the bus now, encoded by ``codec`` (a sender of its own), as the host port."""
    arb, data = codec.encode(msg)
    bus = rig.spec.by_id[arb].bus[0]
    rig.runner.buses[bus].submit("host", [Frame(arb, data, rig.t_s, bus)], rig.t_s)


def fault_bits(rig, status_frame, since_s):
    bits = 0
    for _, m in rig.messages_of(status_frame, since_s):
        bits |= m.faults
    return bits


def arm_fault(rig, name):
    return 1 << rig.spec.faults["arm"][name]


def settle(rig, q, timeout_s=6.0):
    rig.command(rig.bridge.set_joint_targets, q)
    rig.wait_for(lambda: rig.bridge.state().joints is not None
                 and max(abs(a - b) for a, b in zip(rig.bridge.state().joints.position_rad, q)) < 1e-3,
                 timeout_s, "arm at the start configuration")


def test_the_wheel_board_clamps_over_limit_speeds_and_flags_them(rig):
    vmax = rig.spec.wheel_limits.speed_max_rad_s
    over = vmax + 1.0                                   # inside the DBC range (+-32), beyond the limit
    rig.inject(Fault("drop", "WheelCommand", at_s=rig.t_s))
    rig.run_for(2 * rig.spec.frame("WheelCommand").timeout_s)
    codec, t0 = Codec(rig.spec), rig.t_s
    names = rig.spec.wheel_fields("WheelCommand")
    top = 0.0
    while rig.t_s - t0 < 2.0:
        bench_send(rig, WheelCommand(**{n: over for n in names}), codec)
        rig.run_for(rig.spec.frame("WheelCommand").period_s)
        top = max(top, max(abs(w) for w in rig.world.wheels.speed_rad_s))
    assert top <= vmax + 0.05, f"wheels reached {top:.2f} rad/s, the limit is {vmax}"
    assert top > vmax - 0.5                              # and they did run at the limit
    assert fault_bits(rig, "WheelStatus", t0) & WheelFault.SPEED_CLAMPED


def test_the_arm_board_clamps_positions_and_flags_an_infeasible_target_sequence(rig):
    q = list(Q_START)
    q[0] = 6.2                                          # near the +2 pi limit of joint 1
    settle(rig, tuple(q))
    rig.inject(Fault("drop", "JointCommand", at_s=rig.t_s), Fault("drop", "ArmSync", at_s=rig.t_s))
    rig.run_for(0.1)
    codec, t0 = Codec(rig.spec), rig.t_s
    period = rig.spec.frame("ArmSync").period_s
    target = list(q)
    target[0] = 6.3                                     # inside the command's range, beyond the joint limit
    for k in range(120):
        sid = (k + 1) % 16
        target[1] = q[1] + (0.2 if k >= 60 else 0.0)     # a step of 0.2 rad in one period: 25 rad/s
        for j in range(6):
            bench_send(rig, JointCommand(joint=j + 1, set_id=sid, position_rad=target[j], velocity_ff_rad_s=0.0),
                       codec)
        bench_send(rig, ArmSync(set_id=sid, joint_mask=0x3F), codec)
        rig.run_for(period)
    bits = fault_bits(rig, "ArmStatus", t0)
    assert bits & arm_fault(rig, "position_clamped")
    assert bits & arm_fault(rig, "acceleration_clamped") and bits & arm_fault(rig, "velocity_clamped")
    assert rig.true_joint_positions()[0] <= rig.spec.joint_limits.position_max_rad[0] + 1e-3


def test_a_joint_command_that_misses_its_sync_makes_the_board_reject_the_set(rig):
    settle(rig, Q_START)
    # The arm moves, and JointCommand_3 arrives after its ArmSync for a while: no set is complete.
    q = list(Q_START)
    q[2] += 0.6
    rig.command(rig.bridge.set_joint_targets, tuple(q))
    rig.run_for(0.1)
    t0 = rig.t_s
    rig.inject(Fault("delay", "JointCommand_3", at_s=t0, duration_s=0.4, delay_s=0.004))
    rig.run_for(0.4)
    inside = rig.messages_of("ArmStatus", t0 + 0.05)
    inside = [(t, m) for t, m in inside if t < t0 + 0.4]
    assert inside
    n_syncs = len([s for s in rig.frames_of("ArmSync", t0) if s.t_s < inside[-1][0]])
    rejects = (inside[-1][1].sync_rejects - rig.messages_of("ArmStatus", t0 - 0.2)[0][1].sync_rejects) % 256
    assert rejects >= 0.8 * n_syncs, f"{rejects} of {n_syncs} incomplete sets rejected"
    assert all(m.faults & arm_fault(rig, "sync_torn") for _, m in inside[1:])
    assert len({m.applied_set_id for _, m in inside[1:]}) == 1          # nothing applied meanwhile


@pytest.mark.parametrize("missing_joint", [1, 3, 6])
def test_a_set_without_one_joint_is_never_applied_however_long_that_joint_is_missing(rig, missing_joint):
    # One JointCommand is lost for longer than the alive counter's and set_id's wraps (a board
    # that matched a left-over target by counter or set_id alone would complete a set with it
    # every 15 or 16 sets) while the other joints are commanded to move: no set may be applied,
    # so no joint moves and sync_torn stays set.
    settle(rig, Q_START)
    period = rig.spec.frame("ArmSync").period_s
    rig.inject(Fault("drop", f"JointCommand_{missing_joint}", at_s=rig.t_s, duration_s=0.6))
    rig.run_for(2 * period)
    t0, q0 = rig.t_s, rig.true_joint_positions()
    (_, before), = rig.messages_of("ArmStatus", t0 - 0.15)[-1:]
    q = [a + (0.3 if j + 1 != missing_joint else 0.0) for j, a in enumerate(Q_START)]
    rig.command(rig.bridge.set_joint_targets, tuple(q))
    moved = 0.0
    while rig.t_s - t0 < 0.5:                            # 62 sets: 4 counter wraps
        rig.run_for(period)
        moved = max(moved, max(abs(a - b) for a, b in zip(rig.true_joint_positions(), q0)))
    inside = [(t, m) for t, m in rig.messages_of("ArmStatus", t0 + 0.05) if t < t0 + 0.5]
    assert inside
    assert moved < 1e-3, f"joints moved {moved:.4f} rad while JointCommand_{missing_joint} was missing"
    assert {m.applied_set_id for _, m in inside} == {before.applied_set_id}, "a set was applied meanwhile"
    assert all(m.faults & arm_fault(rig, "sync_torn") for _, m in inside)
    # and once the joint is back, the sets are applied again and the arm gets there
    rig.wait_for(lambda: max(abs(a - b) for a, b in zip(rig.true_joint_positions(), q)) < 1e-2, 4.0,
                 "arm at the target once every joint is commanded again")


def test_a_latched_estop_stays_latched_on_every_board(rig):
    rig.command(rig.bridge.estop)
    rig.run_for(3.0)
    t = rig.t_s
    (_, ws), = rig.messages_of("WheelStatus", t - 0.1)[-1:]
    (_, arm), = rig.messages_of("ArmStatus", t - 0.1)[-1:]
    assert ws.drive_mode == DriveMode.ESTOP and ws.faults & WheelFault.ESTOP
    assert arm.arm_mode == ArmMode.ESTOP and arm.faults & arm_fault(rig, "estop")
    # and an enable that reaches a latched board (in sequence, from the host's own codec) is refused
    bench_send(rig, ModeRequest(target_node=TargetNode.ALL, requested_mode=RequestedMode.ENABLE), rig.bridge.codec)
    rig.run_for(0.3)
    (_, ws), = rig.messages_of("WheelStatus", rig.t_s - 0.1)[-1:]
    assert ws.drive_mode == DriveMode.ESTOP
    assert rig.plant.wheel.estop_latched and rig.plant.arm.estop_latched


def test_one_lost_estop_frame_still_stops_and_latches_every_board(rig):
    rig.inject(Fault("drop", "EStop", at_s=rig.t_s, frames=1))
    t0 = rig.t_s
    rig.command(rig.bridge.estop)
    rig.run_for(0.05)
    for node in (rig.plant.wheel, rig.plant.arm):
        assert node.estop_latched, f"{node.name} did not latch: the e-stop must survive one lost frame"
    assert rig.t_s - t0 < 0.06


def _estop_bit(rig, board):
    return WheelFault.ESTOP if board == "wheel" else arm_fault(rig, "estop")


def _latched_throughout(rig, board, since_s):
    """Every status of ``board`` since ``since_s`` reports the e-stop, and there are some."""
    status = "WheelStatus" if board == "wheel" else "ArmStatus"
    seen = rig.messages_of(status, since_s)
    assert seen, f"no {status} since {since_s:.3f} s"
    bad = [round(t, 3) for t, m in seen if not m.faults & _estop_bit(rig, board)]
    assert not bad, f"{board} reported the e-stop unlatched at {bad[:5]} s (the e-stop is in force)"


@pytest.mark.parametrize("board", ["wheel", "arm"])
def test_a_board_that_reboots_during_an_estop_is_latched_again(rig, board):
    # A reboot clears a board's latch ([estop]); the e-stop in force must reach it again once it
    # is back: within the bridge's retry period and a status period of its first heartbeat.
    rig.command(rig.bridge.estop)
    rig.run_for(0.3)
    rig.inject(f"reset:{board}@{rig.t_s:.6f}")
    t0 = rig.t_s
    boot_s = rig.spec.nodes[board].boot_time_s
    rig.run_for(boot_s + 1.0)
    assert any(e.kind == "node_rebooted" and e.detail == board for e in rig.bridge.events), "the board did not reboot"
    _latched_throughout(rig, board, t0 + boot_s + 0.5)
    assert getattr(rig.plant, board).estop_latched


def test_an_estop_whose_every_copy_is_lost_still_latches_every_board(rig):
    n = rig.spec.frame("EStop").repeat
    rig.inject(Fault("drop", "EStop", at_s=rig.t_s, frames=n))      # every copy of this e-stop
    t0 = rig.t_s
    rig.command(rig.bridge.estop)
    rig.run_for(0.6)
    for board in ("wheel", "arm"):
        _latched_throughout(rig, board, t0 + 0.5)
    assert rig.plant.wheel.estop_latched and rig.plant.arm.estop_latched


def test_repeated_command_frames_are_rejected_and_counted_by_the_board(rig):
    rig.command(rig.bridge.set_twist, 0.2, 0.0, 0.0)
    rig.run_for(0.3)
    before = rig.bridge.state().nodes["wheel"].board_e2e_seq_errors
    rig.inject(Fault("duplicate", "WheelCommand", at_s=rig.t_s, duration_s=0.5, copies=1))
    for _ in range(14):
        rig.command(rig.bridge.set_twist, 0.2, 0.0, 0.0)
        rig.run_for(0.05)
    after = rig.bridge.state().nodes["wheel"].board_e2e_seq_errors
    assert (after - before) % 256 >= 40, (before, after)     # ~50 copies in 0.5 s, each REPEATED


def test_the_dose_rate_reads_the_true_field(rig):
    samples = []
    rig.bridge.subscribe("dose", samples.append)
    for _ in range(100):
        rig.command(rig.bridge.set_twist, 0.3, 0.0, 0.0)      # toward the demo field's drum
        rig.run_for(0.1)
    windows = [w for w in rig.plant.sensor.windows if w.reading.dose_status == 0]
    assert len(windows) >= 10
    measured = sum(w.reading.dose_rate_usv_h for w in windows)
    true = sum(w.mean_true_usv_h for w in windows)
    assert 0.7 < measured / true < 1.3, (measured, true)       # Poisson noise over ~10 windows, not units
    got = [s.dose_rate_usv_h for s in samples if s.dose_status == 0]
    assert got and max(got) <= 1.5 * max(w.mean_true_usv_h for w in windows) + 1.0


def test_the_base_moves_at_the_commanded_twist(rig):
    for twist in ((0.5, 0.0, 0.0), (0.0, 0.4, 0.0), (0.0, 0.0, 0.6)):
        for _ in range(40):
            rig.command(rig.bridge.set_twist, *twist)
            rig.run_for(0.05)
        b = rig.world.base                                   # the true body twist
        err = max(abs(g - w) for g, w in zip((b.vx_m_s, b.vy_m_s, b.wz_rad_s), twist))
        assert err < 0.01 * max(map(abs, twist)), (twist, (b.vx_m_s, b.vy_m_s, b.wz_rad_s))


def test_odometry_on_an_arc_matches_the_ground_truth_to_a_millimetre(rig):
    for _ in range(80):
        rig.command(rig.bridge.set_twist, 0.5, 0.0, 0.8)
        rig.run_for(0.05)
    for _ in range(20):
        rig.command(rig.bridge.stop_base)
        rig.run_for(0.05)
    est, b = rig.bridge.state().odometry.pose, rig.world.base
    assert math.hypot(est.x_m - b.x_m, est.y_m - b.y_m) < 1e-3


def test_the_wheel_watchdog_runs_from_the_enable(rig_factory):
    rig = rig_factory()
    rig.start(enable=False)
    rig.inject(Fault("drop", "WheelCommand", at_s=rig.t_s))
    rig.command(rig.bridge.enable)
    rig.wait_for(lambda: rig.plant.wheel.state == NodeState.OPERATIONAL, 1.0, "wheel board operational")
    t_op = rig.t_s
    rig.run_for(0.2)
    trips = [e for e in rig.plant.wheel.events if e.kind == "watchdog" and e.t_s >= t_op - 0.01]
    timeout = rig.spec.frame("WheelCommand").timeout_s
    assert trips and trips[0].t_s - t_op <= timeout + 0.005, trips
