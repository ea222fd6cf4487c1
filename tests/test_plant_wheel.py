"""The wheel board as the firmware behaves: state machine, commands, watchdog, limits, e-stop,
host-heartbeat loss, feedback. Driven with frames through the lockstep runner; every number is
read from the spec."""

from __future__ import annotations

import math

import pytest

from ammr.firmware_spec import default_spec
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.lockstep import LockstepRunner
from ammr.plant_models.scripted_host import ScriptedHost
from ammr.protocol.messages import (
    DriveMode,
    Heartbeat,
    NodeState,
    TargetNode,
    WheelCommand,
    WheelEncoders,
    WheelFault,
    WheelSpeeds,
    WheelStatus,
)

SPEC = default_spec()
WC = SPEC.frame("WheelCommand")


class Bench:
    """The plant with a scripted host whose wheel stream is ``self.speeds`` (None: not sent)."""

    def __init__(self, speeds=(5.0, 5.0, 5.0, 5.0), heartbeat=True, seed=0):
        self.speeds = speeds
        self.plant = RobotPlant(SPEC, seed=seed)
        self.host = ScriptedHost(SPEC, wheels=lambda t: self.speeds, heartbeat=heartbeat, keep_log=True)
        self.runner = LockstepRunner(SPEC, [self.host, *self.plant.nodes], advance=self.plant.advance)
        self.frames = []
        self.runner.taps.append(lambda s, f: self.frames.append((s, f)))
        self.wheel = self.plant.wheel

    def run_until(self, t):
        self.runner.run_until(t)

    def msgs(self, cls, t0=-math.inf, t1=math.inf):
        return [(t, m) for t, m in self.host.rx_log if isinstance(m, cls) and t0 <= t < t1]

    def events(self, kind):
        return [e for e in self.wheel.events if e.kind == kind]

    def stop_stream(self):
        self.host.wheels = None


def test_boot_then_pre_operational_then_enable():
    b = Bench()
    boot = SPEC.nodes["wheel"].boot_time_s
    b.run_until(boot - 0.01)
    assert b.wheel.state == NodeState.BOOT
    b.host.enable(TargetNode.WHEEL)          # refused while booting (counted, nothing changes)
    b.run_until(boot + 0.01)
    assert b.wheel.state == NodeState.PRE_OPERATIONAL
    assert b.wheel.rx.ignored_requests >= 1
    b.host.enable(TargetNode.WHEEL)
    b.run_until(boot + 0.25)
    assert b.wheel.state == NodeState.OPERATIONAL
    # Heartbeats carried every state, at the spec's period.
    states = [m.node_state for _, m in b.msgs(Heartbeat) if m.node == SPEC.nodes["wheel"].node_id]
    assert NodeState.BOOT in states and NodeState.PRE_OPERATIONAL in states and NodeState.OPERATIONAL in states


def test_commands_move_the_wheels_only_when_operational():
    b = Bench()
    b.run_until(0.5)
    assert max(map(abs, b.plant.world.wheels.speed_rad_s)) == 0.0    # pre-operational: ignored
    assert b.wheel.rx.ignored_requests > 0
    b.host.enable()
    b.run_until(1.5)
    assert b.plant.world.wheels.speed_rad_s == pytest.approx([5.0] * 4, abs=1e-3)
    _, speeds = b.msgs(WheelSpeeds)[-1]
    assert speeds.speed_fl_rad_s == pytest.approx(5.0, abs=0.01)       # measured from encoder deltas


def test_speed_beyond_the_limit_is_clamped_and_flagged():
    vmax = SPEC.wheel_limits.speed_max_rad_s
    b = Bench(speeds=(vmax + 1.5, 1.0, 1.0, 1.0))
    b.run_until(0.4)
    b.host.enable()
    b.run_until(2.5)
    assert b.plant.world.wheels.target_rad_s[0] == vmax
    _, st = b.msgs(WheelStatus)[-1]
    assert st.faults & WheelFault.SPEED_CLAMPED
    b.speeds = (1.0, 1.0, 1.0, 1.0)           # within limits again: the flag clears
    b.run_until(2.8)
    _, st = b.msgs(WheelStatus)[-1]
    assert not st.faults & WheelFault.SPEED_CLAMPED


def test_a_command_outside_the_dbc_range_is_rejected_whole_and_counted_not_clamped():
    """behaviour.toml "Receiving": beyond [limits.wheels] but inside the DBC range is clamped and
    flagged (above); outside the DBC range (the issue's -34.05 rad/s, valid CRC and counter) the
    frame is rejected whole, counted, and changes nothing: not the other wheels either."""
    from support_sweep import with_raw

    b = Bench(speeds=(5.0, 5.0, 5.0, 5.0))
    b.run_until(0.4)
    b.host.enable()
    b.run_until(1.5)
    b.stop_stream()
    arb, data = b.host.codec.encode(WheelCommand(9.0, 9.0, 9.0, 9.0))
    bad = with_raw(WC, data, WC.signal("speed_fl_rad_s"), -3405)
    b.host.send_raw(arb, bad)
    b.run_until(1.52)
    assert b.plant.world.wheels.target_rad_s == [5.0] * 4
    assert b.wheel.rx.decode_errors == 1 and b.wheel.rx.e2e_crc_errors == 0
    (ev,) = b.events("decode_error")
    assert "speed_fl_rad_s = -34.05 rad/s (raw -3405) is outside its range [-32, 32]" in ev.detail
    assert not b.wheel.faults & WheelFault.SPEED_CLAMPED and not b.events("fault")


def test_watchdog_trips_at_its_deadline_ramps_down_and_resumes():
    b = Bench()
    b.run_until(0.4)
    b.host.enable()
    b.run_until(1.5)
    b.stop_stream()
    b.run_until(2.5)
    last_cmd = max(f.timestamp_s for s, f in b.frames if f.arbitration_id == WC.frame_id and f.timestamp_s < 2.0)
    trips = b.events("watchdog")
    assert len(trips) == 1
    # [frames.WheelCommand] timeout_s after the last command (checked on the board's timer).
    assert trips[0].t_s - last_cmd == pytest.approx(WC.timeout_s, abs=1e-6)
    assert max(map(abs, b.plant.world.wheels.speed_rad_s)) < 1e-3
    _, st = b.msgs(WheelStatus)[-1]
    assert st.drive_mode == DriveMode.STOPPING and st.faults & WheelFault.COMMAND_TIMEOUT
    b.host.wheels = lambda t: (2.0,) * 4      # the next valid command resumes
    b.run_until(3.5)
    _, st = b.msgs(WheelStatus)[-1]
    assert st.drive_mode == DriveMode.VELOCITY and not st.faults & WheelFault.COMMAND_TIMEOUT
    assert b.plant.world.wheels.speed_rad_s == pytest.approx([2.0] * 4, abs=1e-3)


def test_the_stop_ramp_respects_the_stop_deceleration():
    b = Bench(speeds=(20.0,) * 4)
    b.run_until(0.4)
    b.host.enable()
    b.run_until(1.5)
    b.stop_stream()
    b.run_until(1.5 + WC.timeout_s + 0.05)
    sp = b.plant.world.wheels.setpoint_rad_s[0]
    # 50 ms into the ramp (at most), the setpoint fell by stop_decel * elapsed, no faster.
    assert sp >= 20.0 - SPEC.wheel_limits.stop_decel_rad_s2 * 0.06


def test_estop_latches_and_release_needs_disable_first():
    b = Bench()
    b.run_until(0.4)
    b.host.enable()
    b.run_until(1.0)
    b.host.estop()
    b.run_until(1.6)
    assert b.wheel.estop_latched and max(map(abs, b.plant.world.wheels.speed_rad_s)) < 1e-2
    _, st = b.msgs(WheelStatus)[-1]
    assert st.drive_mode == DriveMode.ESTOP and st.faults & WheelFault.ESTOP
    b.host.release_estop()                    # refused: still operational ([estop] release_requires_disabled)
    b.run_until(1.7)
    assert b.wheel.estop_latched
    assert any("release refused" in e.detail for e in b.events("refused"))
    b.host.enable()                           # refused too: latched
    b.run_until(1.8)
    assert b.wheel.estop_latched
    b.host.disable()
    b.run_until(1.85)
    b.host.release_estop()
    b.run_until(1.9)
    assert not b.wheel.estop_latched and b.wheel.state == NodeState.PRE_OPERATIONAL
    b.host.enable()
    b.run_until(2.5)
    assert b.wheel.state == NodeState.OPERATIONAL
    assert b.plant.world.wheels.speed_rad_s == pytest.approx([5.0] * 4, abs=1e-2)


def test_losing_the_host_heartbeat_stops_and_needs_a_new_enable():
    b = Bench()
    b.run_until(0.4)
    b.host.enable()
    b.run_until(1.0)
    b.host.heartbeat = False                  # the host's heartbeat stops; commands continue
    b.run_until(2.0)
    last_hb = max(f.timestamp_s for s, f in b.frames if f.arbitration_id == SPEC.frame("Heartbeat_Host").frame_id)
    lost = b.events("host_lost")
    assert len(lost) == 1
    assert lost[0].t_s - last_hb == pytest.approx(SPEC.frame("Heartbeat_Host").timeout_s, abs=1e-6)
    assert b.wheel.state == NodeState.PRE_OPERATIONAL
    assert max(map(abs, b.plant.world.wheels.speed_rad_s)) < 1e-2
    b.host.heartbeat = True                   # the host is back: still stopped until enabled
    b.run_until(2.5)
    assert b.wheel.state == NodeState.PRE_OPERATIONAL
    b.host.enable()
    b.run_until(3.2)
    assert b.wheel.state == NodeState.OPERATIONAL and not b.wheel.faults & WheelFault.HOST_LOST


def test_corrupt_and_repeated_commands_are_rejected_and_counted_in_the_status():
    b = Bench()
    b.run_until(0.4)
    b.host.enable()
    b.run_until(1.0)
    arb, data = b.host.codec.encode(WheelCommand(9.0, 9.0, 9.0, 9.0))
    bad = bytes([data[0] ^ 0x5A]) + data[1:]
    b.host.send_raw(arb, bad)                 # CRC mismatch
    b.host.send_raw(arb, data)                # valid once ...
    b.host.send_raw(arb, data)                # ... then REPEATED
    b.run_until(1.3)
    assert b.wheel.rx.e2e_crc_errors == 1
    assert b.wheel.rx.e2e_seq_errors >= 1
    _, st = b.msgs(WheelStatus)[-1]
    assert st.e2e_crc_errors == 1 and st.e2e_seq_errors == b.wheel.rx.e2e_seq_errors % 256


def test_feedback_frames_at_their_spec_periods_and_encoders_wrap():
    b = Bench(speeds=(30.0,) * 4)
    b.run_until(0.4)
    b.host.enable()
    b.run_until(4.0)
    for name in ("WheelSpeeds", "WheelEncoders", "WheelStatus", "WheelCurrents", "Heartbeat_Wheel"):
        f = SPEC.frame(name)
        times = [fr.timestamp_s for s, fr in b.frames if fr.arbitration_id == f.frame_id and s == "wheel"]
        iv = [y - x for x, y in zip(times[5:], times[6:])]
        assert max(abs(x - f.period_s) for x in iv) <= f.jitter_s, name
    counts = [m.count_fl for _, m in b.msgs(WheelEncoders, 1.5)]
    # at 30 rad/s a 16-bit counter wraps about every 0.17 s: it must have wrapped and kept counting
    assert any(b_ < a_ for a_, b_ in zip(counts, counts[1:]))
    modulus = 1 << SPEC.frame("WheelEncoders").signal("count_fl").length
    assert all(0 <= c < modulus for c in counts)


def test_two_runs_with_the_same_seed_give_the_same_frames_byte_for_byte():
    def run(seed):
        b = Bench(seed=seed)
        b.run_until(0.4)
        b.host.enable()
        b.run_until(1.5)
        return [(s, f.arbitration_id, f.data, f.timestamp_s) for s, f in b.frames]

    assert run(7) == run(7)
