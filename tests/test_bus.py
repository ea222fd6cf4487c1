"""The simulated CAN bus and the lockstep runner: exact frame length, arbitration by ID,
latency, bus-off, load, and determinism."""

from __future__ import annotations

import math
import random

import pytest

from ammr.firmware_spec import default_spec
from ammr.firmware_spec.spec import frame_bits_nominal, frame_bits_worst_case
from ammr.runtime.bus import SimBus, frame_bits, frame_bits_bitwise
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.lockstep import LockstepRunner
from ammr.plant_models.scripted_host import ScriptedHost
from ammr.protocol.frame import Frame


def test_frame_length_matches_the_bit_by_bit_reference():
    rng = random.Random(5)
    for _ in range(5000):
        fid = rng.randrange(0x800)
        data = bytes(rng.choice((0x00, 0xFF, 0x0F, rng.randrange(256))) for _ in range(rng.randrange(9)))
        assert frame_bits(fid, data) == frame_bits_bitwise(fid, data)


def test_frame_length_within_the_unstuffed_and_worst_case_bounds():
    rng = random.Random(6)
    for _ in range(2000):
        data = bytes(rng.randrange(256) for _ in range(8))
        n = frame_bits(rng.randrange(0x800), data)
        assert frame_bits_nominal(8) <= n <= frame_bits_worst_case(8)
    # A known value: an all-zero frame with ID 0 needs a stuff bit after every five zeros.
    assert frame_bits_bitwise(0, bytes(8)) == frame_bits(0, bytes(8)) > frame_bits_nominal(8)


def _bus(*ports):
    bus = SimBus("can0", 1_000_000)
    for p in ports:
        bus.attach(p)
    return bus


def _drain(bus, t):
    """Run the bus until idle; returns [(t_end, sender, id)]."""
    out = []
    bus.start(t)
    while (te := bus.next_event_s()) < math.inf:
        for sender, fr in bus.deliver_due(te):
            out.append((te, sender, fr.arbitration_id))
        bus.start(te)
    return out


def test_lowest_id_wins_arbitration_and_equal_ids_keep_their_order():
    bus = _bus("a", "b", "c")
    bus.submit("a", [Frame(0x300, b"\x01" * 8), Frame(0x300, b"\x02" * 8)], 0.0)
    bus.submit("b", [Frame(0x200, bytes(8))], 0.0)
    bus.submit("c", [Frame(0x000, bytes(8)), Frame(0x640, bytes(8))], 0.0)
    order = [(s, i) for _, s, i in _drain(bus, 0.0)]
    assert order == [("c", 0x000), ("b", 0x200), ("a", 0x300), ("a", 0x300), ("c", 0x640)]


def test_frames_take_their_exact_bit_time_back_to_back():
    bus = _bus("a", "b")
    frames = [Frame(0x123, bytes([i] * 8)) for i in range(5)]
    bus.submit("a", frames, 0.0)
    ends = [t for t, _, _ in _drain(bus, 0.0)]
    expected, t = [], 0.0
    for f in frames:
        t += frame_bits(f.arbitration_id, f.data) * 1e-6
        expected.append(t)
    assert ends == pytest.approx(expected, abs=1e-12)
    assert bus.stats.busy_s == pytest.approx(expected[-1])
    assert bus.stats.per_port["a"].latency_max_s == pytest.approx(expected[-1])


def test_a_frame_queued_while_the_bus_is_busy_waits_for_the_frame_on_the_wire():
    bus = _bus("a", "b")
    bus.submit("a", [Frame(0x700, bytes(8))], 0.0)
    bus.start(0.0)
    first_end = bus.next_event_s()
    bus.submit("b", [Frame(0x000, bytes(8))], first_end / 2)   # e-stop: no pre-emption on CAN
    bus.start(first_end / 2)
    assert bus.next_event_s() == first_end
    got = _drain(bus, first_end)
    assert got[0][2] == 0x700 and got[1][2] == 0x000


def test_a_bus_off_port_neither_sends_nor_receives_until_it_recovers():
    bus = _bus("a", "b", "c")
    bus.submit("a", [Frame(0x100, bytes(8))], 0.0)
    bus.set_bus_off("a", 0.01)                                 # its pending frame is aborted
    assert _drain(bus, 0.0) == []
    bus.submit("a", [Frame(0x100, bytes(8))], 0.005)           # still off
    assert not bus.has_pending()
    bus.set_bus_off("c", 0.01)
    bus.submit("b", [Frame(0x200, bytes(8))], 0.006)
    bus.start(0.006)
    sender, fr = bus.deliver_due(1.0)[0]
    assert fr.timestamp_s < 0.01
    assert bus.receivers(sender, fr.timestamp_s) == ()          # both others are still off
    assert set(bus.receivers("b", 0.02)) == {"a", "c"}          # recovered
    assert bus.stats.per_port["a"].dropped_bus_off == 2


def _plant_run(seed, until=1.5):
    spec = default_spec()
    plant = RobotPlant(spec, seed=seed)
    host = ScriptedHost(spec, wheels=lambda t: (3.0, 3.5, 3.0, 3.5),
                        joints=lambda t: tuple(0.1 * math.sin(t + j) for j in range(6)))
    runner = LockstepRunner(spec, [host, *plant.nodes], advance=plant.advance)
    seen = []
    runner.taps.append(lambda s, f: seen.append((s, f.arbitration_id, f.data, f.timestamp_s)))
    runner.run_until(0.5)
    host.enable()
    runner.run_until(until)
    return seen, runner


def test_lockstep_runs_are_deterministic_byte_for_byte():
    a, _ = _plant_run(11)
    b, _ = _plant_run(11)
    c, _ = _plant_run(12)
    assert a == b
    assert a != c           # the seed reaches the frames (IMU noise, dose counting)


def test_the_runner_reaches_every_time_it_is_asked_for():
    seen, runner = _plant_run(0, until=1.2345)
    assert runner.t_s == 1.2345
    assert max(t for *_, t in seen) <= 1.2345
    bus = runner.buses["can0"]
    nominal, worst = default_spec().bus_load("can0")
    load = bus.stats.load(runner.t_s)
    assert 0.5 * nominal < load < worst
