"""Fault injection (plant_models/faults/) in lockstep with RobotPlant + ScriptedHost.

Each fault kind: the plant's reaction and its deadline from the spec, the fault's start and end
in the log at the scheduled times, and recovery after the end. Then the compact syntax, the
scenario files and their errors.
"""

from __future__ import annotations

import math
import re
from types import SimpleNamespace
from dataclasses import dataclass, field

import pytest

from ammr.errors import AmmrError, ConfigError, InputError
from ammr.firmware_spec import default_spec
from ammr.plant_models.faults import (
    KINDS,
    Fault,
    FaultEvent,
    FaultInjector,
    FaultSchedule,
    check_fault,
    dump_scenario,
    format_fault,
    load_scenario,
    loads_scenario,
    parse_fault,
    parse_faults,
    scenario_names,
)
from ammr.plant_models.firmware.base import NodeState
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.lockstep import LockstepRunner
from ammr.plant_models.scripted_host import ScriptedHost
from ammr.protocol.codec import Codec
from ammr.protocol.frame import Frame
from ammr.protocol.messages import Heartbeat, JointState, WheelEncoders, WheelStatus

SPEC = default_spec()
WC = SPEC.frame("WheelCommand")
WC_ID = WC.frame_id
WC_PERIOD = WC.period_s
WATCHDOG_S = WC.timeout_s
HB_WHEEL_ID = SPEC.frame("Heartbeat_Wheel").frame_id
WHEEL_NODE_ID = SPEC.nodes["wheel"].node_id
STATUS_PERIOD = SPEC.frame("WheelStatus").period_s
CMD = 5.0  # rad/s on every wheel
ENABLE_AT = 0.5


@dataclass
class Rig:
    plant: RobotPlant
    host: ScriptedHost
    runner: LockstepRunner
    inj: FaultInjector
    taps: list = field(default_factory=list)

    def delivered(self, fid: int, sender: str | None = None, t0: float = -math.inf, t1: float = math.inf):
        """End-of-frame times of the frames ``fid`` (from ``sender``) delivered in [t0, t1)."""
        return [f.timestamp_s for s, f in self.taps
                if f.arbitration_id == fid and (sender is None or s == sender) and t0 <= f.timestamp_s < t1]

    def from_sender(self, sender: str, t0: float, t1: float):
        return [f for s, f in self.taps if s == sender and t0 <= f.timestamp_s < t1]

    def host_msgs(self, cls, t0: float = -math.inf, t1: float = math.inf, node: int | None = None):
        return [(t, m) for t, m in self.host.rx_log
                if isinstance(m, cls) and t0 <= t < t1 and (node is None or m.node == node)]

    def node_events(self, node: str, kind: str, detail: str | None = None):
        return [e for e in self.plant.node(node).events if e.kind == kind and (detail is None or e.detail == detail)]


def rig(*faults: Fault | str, wheels=lambda t: (CMD,) * 4, joints=None) -> Rig:
    plant = RobotPlant(SPEC)
    host = ScriptedHost(SPEC, wheels=wheels, joints=joints, keep_log=True)
    runner = LockstepRunner(SPEC, [*plant.nodes, host], advance=plant.advance)
    inj = FaultInjector(plant, [parse_fault(f) if isinstance(f, str) else f for f in faults]).attach(runner)
    r = Rig(plant, host, runner, inj)
    runner.taps.append(lambda s, fr: r.taps.append((s, fr)))
    runner.run_until(ENABLE_AT)
    host.enable()
    return r


def phases(inj: FaultInjector):
    """The log as (time, kind, target, phase); times to 1 ns (the host's clock sums periods)."""
    return [(round(e.t_s, 9), e.kind, e.target, e.phase) for e in inj.events]


# -- frame faults ------------------------------------------------------------------------------

def test_drop_wheel_command_trips_the_watchdog_within_the_deadline_and_recovers():
    r = rig("drop:WheelCommand@1.0+0.2")
    r.runner.run_until(1.6)
    assert phases(r.inj) == [(1.0, "drop", "WheelCommand", "start"), (1.2, "drop", "WheelCommand", "end")]
    assert r.delivered(WC_ID, t0=1.0, t1=1.2) == []
    t_last = max(r.delivered(WC_ID, t1=1.0))
    (trip,) = r.node_events("wheel", "fault", "command_timeout")
    # [frames.WheelCommand] timeout_s, [reactions.wheel_watchdog]: timeout < reaction <= timeout + one period.
    assert WATCHDOG_S < trip.t_s - t_last <= WATCHDOG_S + WC_PERIOD
    assert trip.t_s - 1.0 <= WATCHDOG_S + WC_PERIOD
    # The host sees the fault bit in the next status frame.
    bit = SPEC.fault_bit("wheel", "command_timeout")
    flagged = [t for t, m in r.host_msgs(WheelStatus, 1.0) if m.faults & bit]
    assert flagged and flagged[0] - trip.t_s <= STATUS_PERIOD + 0.002
    # Recovery: the first command after the end clears the fault and the wheels come back.
    (resume,) = r.node_events("wheel", "watchdog_resume")
    assert 1.2 <= resume.t_s <= 1.2 + WC_PERIOD + 0.001
    assert r.node_events("wheel", "fault_cleared", "command_timeout")
    assert r.plant.world.wheels.speed_rad_s == pytest.approx([CMD] * 4, abs=1e-3)
    assert r.inj.affected(0) == 20


@pytest.mark.parametrize("delay_s, trips", [(0.035, False), (0.085, True)])
def test_delay_holds_frames_and_the_watchdog_sees_the_gap(delay_s, trips):
    r = rig(Fault("delay", "WheelCommand", at_s=1.0, duration_s=0.3, delay_s=delay_s))
    r.runner.run_until(1.8)
    assert phases(r.inj) == [(1.0, "delay", "WheelCommand", "start"), (1.3, "delay", "WheelCommand", "end")]
    # The host sends on the 10 ms grid; the bus adds < 1 ms. Frames sent in [1.0, 1.3) arrive
    # delay_s later (half-way between grid points); the frames sent after the end while some are
    # still held wait behind them (no overtaking: CAN keeps one sender's frames of an ID in order).
    phase = {t: (t / WC_PERIOD) % 1.0 for t in r.delivered(WC_ID, t0=0.9, t1=1.8)}
    late = [t for t, ph in phase.items() if ph >= 0.1]
    on_time = [t for t, ph in phase.items() if ph < 0.1]
    trailing = int(delay_s // WC_PERIOD)  # sent at 1.30 .. while the last delayed one is still held
    assert len(late) == 30 + trailing
    assert late[0] == pytest.approx(1.0 + delay_s, abs=0.001) and late[-1] == pytest.approx(1.29 + delay_s, abs=0.002)
    assert [t for t in on_time if 1.0 <= t < late[-1]] == [] and len(on_time) == len(phase) - len(late)
    assert r.inj.affected(0) == 30
    # In order: nothing stale during the delay. When it ends, the frames that waited behind the
    # held ones arrive bunched, and the stream is back on its earlier schedule: sooner than the
    # board's freshness rule allows for the schedule it followed ([frames.WheelCommand]
    # e2e_freshness), so they are rejected until two periods pass with nothing accepted; then the
    # board follows the new schedule (fewer than the watchdog's five periods).
    rejects = [e.t_s for e in r.plant.wheel.events if e.kind == "e2e_reject"]
    assert all(t >= 1.29 + delay_s - 0.002 for t in rejects), rejects   # from the release of the held frames
    assert len(rejects) <= trailing + 6     # the bunched ones, then a few of the new schedule
    trip = r.node_events("wheel", "fault", "command_timeout")
    if trips:
        # The gap is delay_s + one period > the timeout; the first delayed frame resumes the wheels.
        assert trip[0].t_s - 0.99 <= WATCHDOG_S + WC_PERIOD
        resume = r.node_events("wheel", "watchdog_resume")
        assert resume[0].t_s == pytest.approx(late[0])
    else:
        assert not trip
    assert r.plant.wheel.rx.e2e_crc_errors == 0


def test_duplicate_is_rejected_as_repeated_and_motion_is_unaffected():
    r = rig("duplicate:WheelCommand@1.0+#5")
    r.runner.run_until(1.5)
    assert phases(r.inj) == [(1.0, "duplicate", "WheelCommand", "start"), (1.04, "duplicate", "WheelCommand", "end")]
    wheel = r.plant.wheel
    checker = wheel.codec.checkers["WheelCommand"]
    assert wheel.rx.e2e_seq_errors == 5
    assert checker.repeated == 5 and checker.wrong_sequence == 0
    assert len(r.delivered(WC_ID, t0=1.0, t1=1.05)) == 10
    assert not r.node_events("wheel", "fault", "command_timeout")
    assert r.plant.world.wheels.speed_rad_s == pytest.approx([CMD] * 4, abs=1e-9)
    # The status frame carries the counter.
    assert r.host_msgs(WheelStatus)[-1][1].e2e_seq_errors == 5


def test_corrupt_one_frame_is_a_crc_error_and_the_next_is_accepted():
    r = rig("corrupt:WheelCommand@#80+#1")
    r.runner.run_until(1.5)
    # The 80th command (queued at 0.79 s) passes; the 81st is corrupted and ends the fault.
    assert phases(r.inj) == [(0.79, "corrupt", "WheelCommand", "start"), (0.8, "corrupt", "WheelCommand", "end")]
    assert r.inj.events[0].detail.endswith("80 frames of WheelCommand seen")
    assert r.inj.events[1].detail == "after 1 frame"
    wheel = r.plant.wheel
    assert wheel.rx.e2e_crc_errors == 1 and wheel.rx.e2e_seq_errors == 0
    assert wheel.codec.checkers["WheelCommand"].lost == 1  # the next frame: OK_SOME_LOST
    assert r.host_msgs(WheelStatus)[-1][1].e2e_crc_errors == 1
    assert not r.node_events("wheel", "fault", "command_timeout")


def test_corrupt_for_longer_than_the_watchdog_trips_it():
    r = rig("corrupt:WheelCommand@1.0+0.1,byte=3,mask=0x10")
    r.runner.run_until(1.5)
    wheel = r.plant.wheel
    assert wheel.rx.e2e_crc_errors == 10 == r.inj.affected(0)
    (trip,) = r.node_events("wheel", "fault", "command_timeout")
    assert trip.t_s - 0.99 <= WATCHDOG_S + WC_PERIOD
    # Nothing valid for longer than the frame's timeout: the next frame is INITIAL (accepted), not
    # WRONG_SEQUENCE, and the wheels resume with it.
    (resume,) = r.node_events("wheel", "watchdog_resume")
    assert 1.1 < resume.t_s < 1.1 + 0.001
    assert wheel.rx.e2e_seq_errors == 0


def test_freeze_counter_of_a_command_frame_is_repeated_at_the_board():
    r = rig("freeze_counter:WheelCommand@1.0+#3")
    r.runner.run_until(1.3)
    wheel = r.plant.wheel
    checker = wheel.codec.checkers["WheelCommand"]
    assert wheel.rx.e2e_crc_errors == 0  # the CRC is recomputed over the frozen counter
    assert checker.repeated == 3
    # The sender's own counter went on meanwhile: the first frame after is a jump of 4, inside
    # the command's forward window ([frames.WheelCommand] e2e_max_delta_counter = 5) and on the
    # sender's schedule (four periods after the last accepted one): accepted, 3 frames lost.
    assert checker.wrong_sequence == 0 and checker.sync == 0 and checker.lost >= 3
    assert wheel.rx.e2e_seq_errors == 3
    assert "counter frozen at" in r.inj.events[0].detail


def test_probabilistic_drop_is_seeded():
    def dropped(seed):
        r = rig(Fault("drop", "WheelCommand", at_s=0.6, duration_s=0.6, probability=0.3, seed=seed))
        r.runner.run_until(1.2)
        return tuple(r.delivered(WC_ID, t0=0.6, t1=1.2)), r.inj.affected(0)

    a, b, c = dropped(1), dropped(1), dropped(2)
    assert a == b and a != c
    assert 8 <= a[1] <= 28  # ~18 of 60
    assert len(a[0]) == 60 - a[1]


def test_sender_filter_and_family_target():
    r = rig("drop:Heartbeat@1.0+0.5,sender=arm")
    r.runner.run_until(1.6)
    arm_hb = SPEC.frame("Heartbeat_Arm").frame_id
    assert r.delivered(arm_hb, t0=1.0, t1=1.5) == []
    assert len(r.delivered(HB_WHEEL_ID, t0=1.0, t1=1.5)) == 5
    assert len(r.delivered(SPEC.frame("Heartbeat_Host").frame_id, t0=1.0, t1=1.5)) == 5


# -- node faults -------------------------------------------------------------------------------

def test_freeze_counter_of_a_board_heartbeat_is_repeated_at_the_host():
    # 0.3 s: shorter than the heartbeat timeout (0.35 s), after which the host's checker would
    # take the stale counter as a new sequence (INITIAL).
    r = rig("freeze_counter:wheel@1.0+0.3")
    r.runner.run_until(0.99)
    errors0 = r.host.rx_errors
    r.runner.run_until(1.8)
    assert phases(r.inj) == [(1.0, "freeze_counter", "wheel", "start"), (1.3, "freeze_counter", "wheel", "end")]
    checker = r.host.codec.checkers["Heartbeat_Wheel"]
    assert checker.repeated == 3  # heartbeats at 1.0, 1.1, 1.2, all with the counter of 0.9
    assert r.host.rx_errors - errors0 == 3
    assert r.host_msgs(Heartbeat, 1.0, 1.3, node=WHEEL_NODE_ID) == []
    # After the end the counter moves on by one: accepted again at once.
    assert len(r.host_msgs(Heartbeat, 1.3, 1.8, node=WHEEL_NODE_ID)) == 5
    assert checker.wrong_sequence == 0
    assert r.plant.wheel.frozen_counter is None


def test_silence_a_board_the_host_sees_no_heartbeat():
    r = rig("silence:wheel@1.0+0.5")
    r.runner.run_until(2.0)
    assert phases(r.inj) == [(1.0, "silence", "wheel", "start"), (1.5, "silence", "wheel", "end")]
    assert r.from_sender("wheel", 1.0, 1.5) == []
    assert r.host_msgs(Heartbeat, 0.5, 1.0, node=WHEEL_NODE_ID)
    assert r.host_msgs(Heartbeat, 1.5, 2.0, node=WHEEL_NODE_ID)
    # The board keeps working while silent (it still receives commands).
    assert r.plant.wheel.state == NodeState.OPERATIONAL
    assert not r.node_events("wheel", "fault", "command_timeout")


def test_silence_the_host_the_boards_lose_its_heartbeat():
    r = rig("silence:host@1.0+0.6")
    r.runner.run_until(1.8)
    hb_host = SPEC.frame("Heartbeat_Host")
    # (the host's clock sums 0.1 s periods: its "1.0 s" heartbeat goes out just before 1.0)
    t_last = max(r.delivered(hb_host.frame_id, t1=1.001))
    assert r.delivered(hb_host.frame_id, t0=1.001, t1=1.6) == []
    (lost,) = r.node_events("wheel", "host_lost")
    # [frames.Heartbeat] timeout_s, [reactions.heartbeat_lost]: safe state within timeout + 1 ms.
    assert hb_host.timeout_s < lost.t_s - t_last <= hb_host.timeout_s + 0.001
    assert r.plant.wheel.state == NodeState.PRE_OPERATIONAL
    assert r.delivered(WC_ID, t0=1.0, t1=1.6) == []


def test_reset_reboots_the_board_and_its_counters():
    r = rig("reset:wheel@1.0")
    hb = r.host.codec.checkers["Heartbeat_Wheel"]
    r.runner.run_until(0.95)
    wrong0 = hb.wrong_sequence
    r.runner.run_until(1.6)
    assert phases(r.inj) == [(1.0, "reset", "wheel", "start"), (1.0, "reset", "wheel", "end")]
    wheel = r.plant.wheel
    assert [e.t_s for e in r.node_events("wheel", "reset")] == [1.0]
    booted = [e for e in r.node_events("wheel", "state") if e.detail.startswith("boot ->")]
    assert [e.t_s for e in booted] == [0.2, 1.0 + SPEC.nodes["wheel"].boot_time_s]
    assert wheel.state == NodeState.PRE_OPERATIONAL  # needs a new enable
    # The heartbeat counter restarted at 0 (the last before was 9): the host sees WRONG_SEQUENCE,
    # resynchronises, and the uptime starts again from 0.
    assert hb.wrong_sequence == wrong0 + 1
    after = r.host_msgs(Heartbeat, 1.0, 1.6, node=WHEEL_NODE_ID)
    assert after and after[0][1].uptime_s < 0.25
    assert after[-1][1].node_state == NodeState.PRE_OPERATIONAL
    # What the board sent (decoded without the host's sequence state): BOOT from 1.0, uptime from 0.
    raw = Codec(SPEC)
    sent = []
    for fr in (f for s, f in r.taps if s == "wheel" and f.arbitration_id == HB_WHEEL_ID and f.timestamp_s >= 1.0):
        raw.reset_e2e()
        sent.append(raw.decode(fr.arbitration_id, fr.data))
    assert sent[0].node_state == NodeState.BOOT and sent[0].uptime_s == 0.0
    assert r.plant.world.wheels.target_rad_s == [0.0] * 4
    # Commands after the reset are E2E-fresh for the rebooted board: refused (not rejected) while booting.
    assert wheel.rx.e2e_seq_errors == 0


def test_reset_by_frame_count_starts_after_the_nth_frame():
    r = rig("reset:wheel@WheelCommand#50")
    r.runner.run_until(0.6)
    start, _ = r.inj.window(0)
    sent = [f.timestamp_s for s, f in r.taps if f.arbitration_id == WC_ID]
    # The 50th WheelCommand is queued at 0.49 s: the reset happens right then.
    assert start == pytest.approx(0.49)
    assert len([t for t in sent if t <= start + 0.001]) == 50
    assert r.inj.events[0].detail.endswith("50 frames of WheelCommand seen")


@pytest.mark.parametrize("text", ["reset:wheel@0.60518", "reset:wheel@0.61221", "reset:wheel@WheelCommand#57"])
def test_a_node_fault_acts_at_its_exact_time(text):
    # The board reboots at the fault's start and sends its first heartbeat right then, not at
    # the next time the runner happened to poll it (the runner re-reads the endpoints' timers
    # when the injector is due; a start by frame count is applied by the time hook at that time).
    r = rig(text)
    wheel, log = r.plant.wheel, []
    poll = wheel.poll

    def logged(t):
        out = poll(t)
        log.extend((t, f.arbitration_id) for f in out)
        return out

    wheel.poll = logged
    r.runner.run_until(0.65)
    start, end = r.inj.window(0)
    assert start == end and start > ENABLE_AT
    assert [t for t, i in log if i == HB_WHEEL_ID and t >= start][0] == start


def test_bus_off_nothing_from_the_node_and_it_comes_back():
    # 150 ms from 1.02 s: the board misses one host heartbeat (1.1 s); the next is OK_SOME_LOST.
    # (Missing two would make the next one WRONG_SEQUENCE and the board would lose the host.)
    r = rig("bus_off:wheel@1.02+0.15")
    r.runner.run_until(1.6)
    assert phases(r.inj) == [(1.02, "bus_off", "wheel", "start"), (1.17, "bus_off", "wheel", "end")]
    frames = r.from_sender("wheel", 1.0205, 1.17)  # a frame already on the wire at the start finishes
    assert frames == []
    assert r.from_sender("wheel", 1.17, 1.3)
    assert not r.node_events("wheel", "host_lost")
    assert r.runner.buses["can0"].stats.per_port["wheel"].dropped_bus_off > 0
    # It heard nothing either: its watchdog tripped, and resumed after.
    (trip,) = r.node_events("wheel", "fault", "command_timeout")
    assert trip.t_s - 1.01 <= WATCHDOG_S + WC_PERIOD
    assert r.node_events("wheel", "watchdog_resume")[0].t_s >= 1.17
    assert r.plant.world.wheels.speed_rad_s == pytest.approx([CMD] * 4, abs=1e-3)


def test_bus_off_without_a_simulated_bus_is_emulated():
    # The realtime runner has no SimBus: the injector drops the node's frames and deafens it.
    plant = RobotPlant(SPEC)
    inj = FaultInjector(plant, [parse_fault("bus_off:wheel@1.0+0.2")])
    hb = Frame(HB_WHEEL_ID, bytes(8), 0.0, "can0")
    assert inj.process(0.5, "wheel", [hb]) == [hb]
    assert inj.next_wakeup_s() == 1.0
    assert inj.release(1.0) == []
    assert "emulated" in inj.events[0].detail
    assert inj.process(1.1, "wheel", [hb]) == []
    assert inj.process(1.1, "host", [hb]) == [hb]
    frames0 = plant.wheel.rx.frames
    plant.wheel.on_frame(Frame(WC_ID, bytes(8), 1.1, "can0"))
    assert plant.wheel.rx.frames == frames0
    assert inj.next_wakeup_s() == pytest.approx(1.2)
    inj.release(1.2)
    assert inj.process(1.2, "wheel", [hb]) == [hb]
    assert "on_frame" not in plant.wheel.__dict__


# -- physics faults ----------------------------------------------------------------------------

def test_stick_encoder_count_is_constant_while_the_wheel_turns():
    r = rig("stick_encoder:fl@1.0+0.5")
    r.runner.run_until(1.8)
    assert phases(r.inj) == [(1.0, "stick_encoder", "fl", "start"), (1.5, "stick_encoder", "fl", "end")]
    during = [m for _, m in r.host_msgs(WheelEncoders, 1.0, 1.5)]
    assert len(during) >= 45
    assert len({m.count_fl for m in during}) == 1
    assert len({m.count_fr for m in during}) == len(during)  # the others count on
    after = [m for _, m in r.host_msgs(WheelEncoders, 1.5, 1.8)]
    assert after[0].count_fl != during[0].count_fl
    assert r.plant.world.wheels.stuck == [False] * 4
    with pytest.raises(InputError, match="unknown wheel"):
        parse_fault("stick_encoder:5")
    assert parse_fault("stick_encoder:3").target == "3"


def test_stall_joint_on_a_plant_without_the_stall_hook_is_a_clear_error():
    armless = SimpleNamespace(spec=SPEC, nodes=[], arm=SimpleNamespace(), world=SimpleNamespace())
    with pytest.raises(InputError, match=r"stall_joint:3: needs a plant with the fault hook 'set_joint_stalled'"):
        FaultInjector(armless, [parse_fault("stall_joint:3@1.0+0.5")])


def test_stall_joint_holds_the_joint_and_the_arm_board_flags_it():
    target = (0.0, -1.0, 1.0, 0.0, 0.5, 0.0)
    r = rig("stall_joint:3@1.0+0.5", joints=lambda t: target if t >= 0.9 else (0.0, -1.0, 0.3, 0.0, 0.5, 0.0))
    r.runner.run_until(1.6)
    assert phases(r.inj) == [(1.0, "stall_joint", "3", "start"), (1.5, "stall_joint", "3", "end")]
    assert r.plant.arm.joints.stalled == [False] * r.plant.joint_count
    # Joint 3 was moving toward 1.0 rad at 1.0 s; stalled, its angle stays put.
    states = [(t, m) for t, m in r.host_msgs(JointState, 1.0, 1.5) if m.joint == 3]
    assert len({m.position_rad for t, m in states if t > 1.01}) == 1
    # The board sees the following error grow with no motion: joint_stalled (fatal) and the joint's bit.
    (stall,) = [e for e in r.plant.arm.events if e.kind == "fault" and e.detail == "joint_stalled"]
    assert 1.0 < stall.t_s < 1.5
    assert r.plant.arm.state == NodeState.FAULT
    assert any(m.joint_status & (1 << SPEC.faults["joint"]["stalled"]) for _, m in states)
    with pytest.raises(InputError, match="unknown joint"):
        parse_fault("stall_joint:7")


# -- the schedule ------------------------------------------------------------------------------

def test_permanent_fault_until_cleared_and_overlapping_faults():
    r = rig("drop:WheelCommand@1.0", "silence:wheel@1.0+0.4", "silence:wheel@1.2+0.4")
    r.runner.run_until(1.3)
    assert [f.kind for f in r.inj.active()] == ["drop", "silence", "silence"]
    r.inj.clear(0)
    assert r.inj.events[-1] == FaultEvent(1.3, "drop", "WheelCommand", "end", r.inj.events[-1].detail, 0)
    assert "cleared" in r.inj.events[-1].detail
    r.runner.run_until(1.5)
    assert r.plant.wheel.silenced  # the second window still holds it
    r.runner.run_until(1.7)
    assert not r.plant.wheel.silenced
    assert r.from_sender("wheel", 1.0, 1.6) == []
    assert r.from_sender("wheel", 1.6, 1.7)
    assert r.inj.window(2) == (1.2, pytest.approx(1.6))


def test_listeners_and_runtime_add():
    r = rig()
    seen = []
    r.inj.listeners.append(seen.append)
    r.runner.run_until(1.0)
    r.inj.add(parse_fault("drop:WheelCommand@0.5+0.1"))  # in the past: starts now
    r.runner.run_until(1.2)
    assert [(e.t_s, e.phase) for e in seen] == [(1.0, "start"), (pytest.approx(1.1), "end")]


def test_no_faults_changes_nothing():
    def stream(faults):
        r = rig(*faults)
        r.runner.run_until(1.0)
        return [(s, f.arbitration_id, f.data, f.timestamp_s) for s, f in r.taps]

    assert stream([]) == stream(["drop:WheelCommand@5.0+1.0"])


# -- parsing and scenarios -----------------------------------------------------------------------

ROUND_TRIP = [
    "drop:WheelCommand@1.0+0.2",
    "delay:JointCommand@0.5+1.0,delay_s=0.03",
    "duplicate:0x220@#10+#3,delay_s=0.005,copies=2",
    "corrupt:WheelCommand@WheelCommand#100+#1,byte=2,mask=0x80",
    "drop:Heartbeat,sender=arm,probability=0.5,seed=3",
    "freeze_counter:wheel@2.0+0.5,value=7",
    "freeze_counter:ArmSync@1.0",
    "silence:sensor@1.0+0.5",
    "reset:arm@3.0",
    "bus_off:wheel@1.5+0.25",
    "stick_encoder:rl@1.0",
    "stall_joint:3@1.0+0.5",
    "drop:*@1.0+0.1",
]


@pytest.mark.parametrize("text", ROUND_TRIP)
def test_compact_syntax_round_trip(text):
    f = parse_fault(text)
    assert format_fault(f) == text
    assert parse_fault(format_fault(f)) == f


def test_compact_syntax_forms():
    f = parse_fault(" delay:WheelCommand @ 250ms + 1.5s , delay=30ms, p=0.5 ")
    assert (f.at_s, f.duration_s, f.delay_s, f.probability) == (0.25, 1.5, 0.03, 0.5)
    assert parse_fault("drop:wheelcommand").target == "wheelcommand"
    assert parse_fault("drop:WheelCommand").start_s == 0.0
    assert parse_fault("silence:WheelBoard@1").target == "WheelBoard"
    f = parse_fault("reset:wheel@0x220#5")
    assert (f.after_frames, f.count) == (5, "0x220")
    assert parse_faults(["drop:WheelCommand@1", "reset:wheel@2"]).faults[1].kind == "reset"


@pytest.mark.parametrize("text, match", [
    ("dorp:WheelCommand@1", "unknown kind 'dorp'"),
    ("drop", "expected KIND:TARGET"),
    ("drop:WheelCmd@1", "unknown frame target 'WheelCmd'"),
    ("silence:wheels@1", "unknown node target 'wheels'"),
    ("drop:WheelCommand@soon", "is not a time"),
    ("drop:WheelCommand@1+-1", "is not a time"),
    ("drop:WheelCommand@1,delay_s=0.1", "drop takes no parameter 'delay_s'"),
    ("drop:WheelCommand@1,colour=red", "'colour=red' is not key=value with a known key"),
    ("delay:WheelCommand@1", "delay needs delay_s"),
    ("drop:WheelCommand@1,p=1.5", r"probability = 1.5 must be in \(0, 1\]"),
    ("drop:WheelCommand,sender=bridge", "unknown node sender 'bridge'"),
    ("reset:wheel@1+0.5", "instantaneous"),
    ("silence:wheel@1+#3", "only frame faults"),
    ("reset:wheel@#3", "needs the frame to count"),
    ("freeze_counter:WheelSpeeds@1", "has no E2E alive counter"),
    ("freeze_counter:wheel@1,value=15", "value = 15 must be 0..14"),
    ("drop:0x900", "a standard CAN ID is 0..0x7FF"),
    ("corrupt:WheelCommand,byte=8", "byte = 8 must be 0..7"),
])
def test_compact_syntax_errors(text, match):
    with pytest.raises(InputError, match=match) as ei:
        parse_fault(text)
    assert isinstance(ei.value, AmmrError) and ei.value.field


def test_fault_api_errors():
    with pytest.raises(InputError, match="not both"):
        Fault("drop", "WheelCommand", at_s=1.0, after_frames=3)
    with pytest.raises(InputError, match="duration_s"):
        Fault("drop", "WheelCommand", duration_s=0)
    with pytest.raises(InputError, match="unknown fault kind"):
        Fault("explode", "wheel")
    with pytest.raises(InputError, match="needs a plant"):
        FaultInjector(None, [Fault("stick_encoder", "fl")])
    with pytest.raises(InputError, match="only a node of the plant can be reset"):
        FaultInjector(RobotPlant(SPEC), [Fault("reset", "host")])
    assert check_fault(Fault("drop", "JointCommand")) == Fault("drop", "JointCommand")
    assert set(KINDS) == {"drop", "delay", "duplicate", "corrupt", "freeze_counter", "silence", "bus_off", "reset",
                          "stick_encoder", "stall_joint"}


def test_scenario_round_trip_and_shipped_scenarios(tmp_path):
    faults = tuple(parse_fault(t) for t in ROUND_TRIP) + (
        Fault("drop", "WheelCommand", at_s=1.0, duration_s=0.5, frames=3),)
    text = dump_scenario(FaultSchedule(faults, name="all", description='every kind, "quoted"'))
    path = tmp_path / "all.toml"
    path.write_text(text)
    s = load_scenario(path)
    assert s.faults == faults and s.name == "all" and s.description == 'every kind, "quoted"'
    assert s.source == str(path)
    assert {"watchdog", "brownout"} <= set(scenario_names())
    for name in scenario_names():
        sc = load_scenario(name)
        assert sc.faults and sc.description
        assert load_scenario(f"{name}.toml").faults == sc.faults


def test_shipped_watchdog_scenario_runs():
    r = rig(*load_scenario("watchdog"))
    r.runner.run_until(3.0)
    starts = [e for e in r.inj.events if e.phase == "start"]
    ends = [e for e in r.inj.events if e.phase == "end"]
    assert len(starts) == len(ends) == len(r.inj.faults)
    assert r.node_events("wheel", "fault", "command_timeout")


def test_shipped_brownout_scenario_runs():
    r = rig(*load_scenario("brownout"))
    r.runner.run_until(3.0)
    assert r.node_events("wheel", "reset")
    assert len([e for e in r.inj.events if e.phase == "end"]) == len(r.inj.faults)


@pytest.mark.parametrize("body, key, match", [
    ('[[fault]]\nkind = "drop"\ntarget = "WheelCommand"\n', "version", "version = None"),
    ('version = 2\n', "version", "reads scenario version 1"),
    ('version = 1\nfaults = []\n', "faults", r"unknown key 'faults' \(faults are \[\[fault\]\] tables\)"),
    ('version = 1\n[[fault]]\nkind = "dorp"\ntarget = "WheelCommand"\n', "fault[0].kind", "unknown fault kind 'dorp'"),
    ('version = 1\n[[fault]]\nkind = "drop"\ntarget = "WheelCmd"\n', "fault[0].target", "unknown frame target"),
    ('version = 1\n[[fault]]\nkind = "drop"\ntarget = "WheelCommand"\nat_s = "1.0"\n', "fault[0].at_s",
     "must be a number of seconds"),
    ('version = 1\n[[fault]]\nkind = "drop"\ntarget = "WheelCommand"\n[[fault]]\nkind = "drop"\n'
     'target = "WheelCommand"\ndelay = 1\n', "fault[1].delay", "unknown key"),
    ('version = 1\n[[fault]]\nkind = "silence"\n', "fault[0].target", "has no target"),
    ('version = 1\n[[fault]]\nkind = "drop"\ntarget = "WheelCommand"\ndelay_s = 0.1\n', "fault[0].delay_s",
     "takes no parameter"),
    ('version = 1\n[[fault]\n', "path", "not valid TOML"),
])
def test_scenario_errors_name_file_key_and_value(tmp_path, body, key, match):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError, match=match) as ei:
        load_scenario(path)
    assert str(path) in str(ei.value)
    assert ei.value.field == key


def test_missing_scenario_names_the_shipped_ones():
    with pytest.raises(ConfigError, match="shipped scenarios: .*watchdog"):
        load_scenario("no-such-scenario")


def test_scenario_text_with_integer_target():
    s = loads_scenario('version = 1\n[[fault]]\nkind = "stick_encoder"\ntarget = 2\nat_s = 1\n')
    assert s.faults == (Fault("stick_encoder", "2", at_s=1.0),)


def test_realtime_order_process_before_release_and_delayed_duplicates():
    # A runner that reads bus frames before it calls release (realtime) still gets the fault at its time.
    inj = FaultInjector(None, [parse_fault("drop:WheelCommand@1.0+0.1"),
                               parse_fault("duplicate:Heartbeat_Host@2.0+#1,delay_s=0.005,copies=2")])
    wc = Frame(WC_ID, bytes(8), 0.0, "can0")
    hb = Frame(SPEC.frame("Heartbeat_Host").frame_id, bytes(8), 0.0, "can0")
    assert inj.process(0.99, "host", [wc]) == [wc]
    assert inj.process(1.01, "host", [wc]) == []          # no release at 1.0: process applied the start
    assert inj.release(1.05) == [] and inj.process(1.05, "host", [wc]) == []
    assert inj.release(1.1) == [] and inj.process(1.1, "host", [wc]) == [wc]
    assert inj.release(2.0) == [] and inj.process(2.0, "host", [hb]) == [hb]
    assert inj.next_wakeup_s() == pytest.approx(2.005)
    assert inj.release(2.004) == []
    assert inj.release(2.005) == [("host", hb), ("host", hb)]
    assert [(round(e.t_s, 6), e.phase) for e in inj.events] == [(1.01, "start"), (1.1, "end"), (2.0, "start"),
                                                                (2.0, "end")]


def test_every_example_in_the_user_doc_parses():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "faults.md").read_text()
    examples = re.findall(r"^((?:%s):\S+)" % "|".join(KINDS), doc, flags=re.M)
    assert len(examples) >= 12
    for text in examples:
        assert parse_fault(text) == parse_fault(format_fault(parse_fault(text)))


# -- cost per step, and the counter writer ----------------------------------------------------

def _injector_lines(inj: FaultInjector, t0: float, steps: int, frames: list[Frame]) -> int:
    """Lines of the injector package executed over ``steps`` runner steps of 1 ms from ``t0``
    (release, process of every frame, next wakeup: what a runner calls): work counted, not timed."""
    import sys
    from pathlib import Path

    import ammr.plant_models.faults as pkg

    folder = str(Path(pkg.__file__).parent)
    count = 0

    def local(frame, event, arg):
        nonlocal count
        if event == "line":
            count += 1
        return local

    def tracer(frame, event, arg):
        return local if frame.f_code.co_filename.startswith(folder) else None

    sys.settrace(tracer)
    try:
        for i in range(steps):
            t = t0 + i * 0.001
            inj.release(t)
            inj.process(t, "host", frames)
            inj.next_wakeup_s()
    finally:
        sys.settrace(None)
    return count


def _finished(n: int) -> list[Fault]:
    """``n`` faults of every way of ending (duration, frame count, instantaneous), all over by 0.5 s,
    plus one fault still to come and one active for the whole measurement."""
    out: list[Fault] = []
    for i in range(n):
        t = 0.4 * i / max(n, 1)
        out.append([Fault("drop", "WheelCommand", at_s=t, duration_s=1e-4),
                    Fault("corrupt", "Heartbeat_Host", at_s=t, frames=1),
                    Fault("duplicate", "WheelCommand", at_s=t, duration_s=2e-4, copies=2),
                    Fault("delay", "JointCommand", at_s=t, duration_s=1e-4, delay_s=0.001)][i % 4])
    return out + [Fault("drop", "WheelSpeeds", at_s=5.0, duration_s=0.1),
                  Fault("corrupt", "WheelCommand", at_s=0.45, byte=3)]


@pytest.mark.parametrize("n", [250, 3000])
def test_the_cost_of_a_step_does_not_grow_with_finished_faults(n):
    # Issue 13: the injector looped over every fault it had seen on every step (real-time factor
    # 6.2 -> 0.5 with 3,000 finished faults). Finished faults leave its working sets: the work of
    # the same 300 steps is the same with 0 or n faults behind it.
    frames = [Frame(WC_ID, bytes(8), 0.0, "can0"), Frame(SPEC.frame("Heartbeat_Host").frame_id, bytes(8), 0.0, "can0")]
    counts = []
    for faults in (_finished(0), _finished(n)):
        inj = FaultInjector(None, faults)
        for i in range(500):  # run through the finished ones (frame-counted ones need frames)
            t = i * 0.001
            inj.release(t)
            inj.process(t, "host", frames)
        assert len(inj.active()) == 1 and len(inj.events) == 2 * len(faults) - 3
        counts.append(_injector_lines(inj, 0.5, 300, frames))
    base, loaded = counts
    assert loaded <= base * 1.02 + 50, (base, loaded)


def test_the_frozen_counter_is_written_by_the_codec_over_a_sweep_of_frames():
    # freeze_counter rewrites a protected frame's counter through the codec (no second E2E
    # writer): over random messages of every protected frame and every counter value, the result
    # is a valid frame carrying that counter and the same message.
    import random

    from ammr.plant_models.faults.kinds import CounterWriter
    from ammr.protocol import messages as msgs

    rng = random.Random(7)
    writer = CounterWriter(SPEC)
    sender, rx, ref = Codec(SPEC), Codec(SPEC), Codec(SPEC)
    checked = 0
    for fs in (fs for fs in SPEC.frames.values() if fs.has_e2e):
        cls = getattr(msgs, fs.family)
        for _ in range(40):
            kw = {fs.index_field: fs.index} if fs.index_field else {}
            for s in fs.payload_signals:
                if s.choices:
                    kw[s.name] = rng.choice(sorted(s.choices))
                elif s.is_integer:
                    kw[s.name] = rng.randint(math.ceil(s.minimum), math.floor(s.maximum))
                else:
                    kw[s.name] = rng.uniform(s.minimum, s.maximum)
            arb, data = sender.encode(cls(**kw))
            value = rng.randrange(SPEC.e2e.counter_modulus)
            fr = writer.with_counter(Frame(arb, data, 0.0, "can0"), value)
            rx.reset_e2e()
            ref.reset_e2e()
            got = rx.decode(arb, fr.data)  # the CRC is valid over the new counter
            assert rx.checkers[fs.name].last_counter == value == writer.counter(fr)
            assert got == ref.decode(arb, data)  # only the counter (and the CRC) changed
            checked += 1
    assert checked >= 5 * 40
    # A frame the codec rejects (its CRC broken by a corrupt fault) is left as it is.
    arb, data = sender.encode(msgs.WheelCommand(1.0, 1.0, 1.0, 1.0))
    bad = Frame(arb, bytes([data[0] ^ 1]) + data[1:], 0.0, "can0")
    assert writer.with_counter(bad, 3) == bad and writer.counter(bad) is None


def test_every_kind_of_the_table_has_its_row_in_the_user_doc_and_nothing_else_lists_kinds():
    # A new kind is one class in kinds.py plus its documentation row: the row is checked here,
    # and the parser and the scenario loader take the kind from the table.
    from pathlib import Path

    from ammr.plant_models.faults import KIND_TABLE, PARAMS

    doc = (Path(__file__).resolve().parents[1] / "docs" / "faults.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \|", doc, flags=re.M)
    assert rows == list(KIND_TABLE), (rows, list(KIND_TABLE))
    for name, kind in KIND_TABLE.items():
        assert kind.name == name and PARAMS[name] == kind.params
        row = next(line for line in doc.splitlines() if line.startswith(f"| `{name}` |"))
        for p in kind.params:
            assert f"`{p}`" in row, (name, p)
