"""Timing on the bus: periodic frames at their spec periods, the bus load against the spec's
budget, and the latency of the e-stop. Figures come from the spec; the assertion margins are
the spec's allowed jitter (the emulated boards and the bridge must both meet it)."""

from __future__ import annotations

import statistics

import pytest

from ammr.firmware_spec.spec import frame_bits_nominal, frame_bits_worst_case

pytestmark = pytest.mark.lockstep_only  # wall-clock runs check these figures in bench/, not here


def _intervals(times: list[float]) -> list[float]:
    return [b - a for a, b in zip(times, times[1:])]


def test_every_periodic_frame_at_its_spec_period_within_its_jitter(rig):
    t0 = rig.t_s
    rig.command(rig.bridge.set_joint_targets, [0.0, -1.2, 1.0, -1.4, -1.57, 0.0])
    for _ in range(20):  # keep a twist fresh so the wheel stream carries motion
        rig.command(rig.bridge.set_twist, 0.2, 0.0, 0.1)
        rig.run_for(0.1)
    checked = 0
    for f in rig.spec.frames.values():
        if f.is_event:
            continue
        times = [s.t_s for s in rig.frames_of(f.name, since_s=t0 + 0.2)]
        assert len(times) >= 3, f"{f.name}: only {len(times)} frames in 1.8 s"
        iv = _intervals(times)
        mean = statistics.fmean(iv)
        assert mean == pytest.approx(f.period_s, rel=0.01), f"{f.name}: mean period {mean} s, spec {f.period_s} s"
        worst = max(abs(x - f.period_s) for x in iv)
        assert worst <= f.jitter_s, f"{f.name}: period error {worst * 1e3:.3f} ms > allowed jitter {f.jitter_s * 1e3} ms"
        checked += 1
    assert checked == sum(1 for f in rig.spec.frames.values() if not f.is_event)


def test_bus_load_between_nominal_and_worst_case_of_the_spec(rig):
    bus = rig.runner.buses["can0"]
    busy0, t0 = bus.stats.busy_s, rig.t_s
    rig.command(rig.bridge.set_joint_targets, [0.1] * 6)
    rig.run_for(2.0)
    load = (bus.stats.busy_s - busy0) / (rig.t_s - t0)
    nominal, worst = rig.spec.bus_load("can0")
    assert nominal * 0.98 <= load <= worst, f"measured {load:.3%}, spec nominal {nominal:.3%} worst {worst:.3%}"
    assert worst <= rig.spec.buses["can0"].max_load


def test_estop_reaches_the_bus_within_two_frame_times(rig):
    rig.run_for(0.0537)  # an arbitrary phase, so a frame may be on the wire
    t_cmd = rig.t_s
    rig.command(rig.bridge.estop)
    t, msg = rig.expect("EStop", timeout_s=0.01)
    # At worst the bus is busy with one frame when the e-stop is queued; the e-stop has the
    # highest priority, so it goes next: one worst-case frame in flight plus its own length.
    bit = 1 / rig.spec.buses["can0"].bitrate
    assert t - t_cmd <= 2 * frame_bits_worst_case(8) * bit + 1e-9
    assert msg.engage == 1
    n = len([s for s in rig.frames_of("EStop") if s.t_s >= t_cmd])
    rig.run_for(0.01)
    n = len([s for s in rig.frames_of("EStop") if s.t_s >= t_cmd])
    assert n == rig.spec.frame("EStop").repeat


def test_frame_lengths_on_the_bus_include_real_stuffing(rig):
    bus = rig.runner.buses["can0"]
    rig.run_for(0.5)
    per_frame = bus.stats.bits / bus.stats.frames
    assert frame_bits_nominal(8) < per_frame < frame_bits_worst_case(8)
