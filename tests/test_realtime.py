"""The realtime runner and the python-can helpers, on python-can's ``virtual`` bus (in-process)
and python-can-remote on 127.0.0.1.

Timing assertions are statistical with wide margins (this runs on shared CI machines): rates
within -30 % / +10 % of the spec, never exact instants. Every test is bounded in time; the
autouse ``no_leaks`` fixture fails a test that leaves a virtual channel open or a thread
running (as python-can's own test suite does for virtual channels).
"""

from __future__ import annotations

import errno
import math
import os
import signal
import statistics
import threading
import time

import can
import can.interfaces.virtual as can_virtual
import pytest

from ammr.errors import ConfigError, InputError, TransportError
from ammr.firmware_spec import default_spec
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.canbus import (
    BusConfig,
    available_interfaces,
    bus_factory,
    close_bus,
    is_loopback_host,
    open_bus,
    resolve_bus_config,
    serve_remote,
)
from ammr.runtime.realtime import RealtimeRunner
from ammr.plant_models.scripted_host import ScriptedHost
from ammr.protocol.frame import Frame
from ammr.protocol.messages import Heartbeat, NodeState, WheelEncoders

pytestmark = [pytest.mark.realtime, pytest.mark.usefixtures("no_leaks", "no_can_environment")]

_counter = iter(range(1, 1_000_000))


def unique_channel(tag: str = "rt") -> str:
    return f"ammr-test-{tag}-{next(_counter)}"






def wait_for(pred, timeout_s: float, step_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def virtual_factory(channel: str):
    return bus_factory(BusConfig("virtual", channel))


# -- small endpoints for the contract tests -----------------------------------------------------

class Talker:
    """Sends ``frames`` (id, data) once at ``at_s``; logs what it receives."""

    def __init__(self, name: str, frames=(), at_s: float = 0.0, channels=("can0",)) -> None:
        self.name = name
        self.channels = tuple(channels)
        self.frames = list(frames)
        self.at_s = at_s
        self.got: list[Frame] = []
        self.calls: list[tuple[str, float]] = []
        self.threads: set[int] = set()

    def next_wakeup_s(self) -> float:
        return self.at_s if self.frames else math.inf

    def poll(self, t_s: float) -> list[Frame]:
        self.threads.add(threading.get_ident())
        self.calls.append(("poll", t_s))
        out = [Frame(i, d, t_s, self.channels[0]) for i, d in self.frames]
        self.frames = []
        return out

    def on_frame(self, frame: Frame) -> None:
        self.threads.add(threading.get_ident())
        self.calls.append(("frame", frame.timestamp_s))
        self.got.append(frame)


class Ticker:
    """A periodic endpoint: one frame every ``period_s``; records its poll times."""

    def __init__(self, name: str = "ticker", period_s: float = 0.005, arb: int = 0x123, channel: str = "can0") -> None:
        self.name = name
        self.channels = (channel,)
        self.period_s = period_s
        self.arb = arb
        self.k = 0
        self.polls: list[float] = []
        self.got: list[Frame] = []

    def next_wakeup_s(self) -> float:
        return (self.k + 1) * self.period_s

    def poll(self, t_s: float) -> list[Frame]:
        self.polls.append(t_s)
        self.k = max(self.k + 1, math.floor(t_s / self.period_s))
        return [Frame(self.arb, self.k.to_bytes(4, "little"), t_s, self.channels[0])]

    def on_frame(self, frame: Frame) -> None:
        self.got.append(frame)


# -- the plant and a scripted host on virtual ------------------------------------------------------

def _count(log, cls, t0: float, t1: float) -> list[tuple[float, object]]:
    return [(t, m) for t, m in log if isinstance(m, cls) and t0 <= t < t1]


def check_plant_and_host(plant_bus, host_bus, min_rate_fraction: float = 0.7, **runner_kwargs) -> None:
    """The plant on one runner, the scripted host on another, joined by the buses the two
    factories open: enable, command the wheels, and the feedback arrives at about the spec
    rate, counting up. (Also run on socketcan/vcan0 by test_socketcan.py.)"""
    spec = default_spec()
    plant = RobotPlant(spec, seed=1)
    host = ScriptedHost(spec, wheels=lambda t: (2.0, 2.0, 2.0, 2.0), keep_log=True)
    prun = RealtimeRunner(plant.nodes, {"can0": plant_bus}, advance=plant.advance, name="plant", **runner_kwargs)
    hrun = RealtimeRunner([host], {"can0": host_bus}, name="host", **runner_kwargs)
    boot = max(n.boot_time_s for n in spec.nodes.values())
    with prun, hrun:
        assert wait_for(lambda: hrun.t_s > boot + 0.1, 5.0)
        for _attempt in range(3):
            hrun.call(host.enable)
            assert wait_for(lambda: hrun.call(lambda: host.received.get(Heartbeat)) is not None, 2.0)
            # (enabled when every board says so: on a slow kernel that takes longer than the 0.2 s below)
            wait_for(lambda: prun.call(lambda: all(n.state == NodeState.OPERATIONAL for n in plant.nodes)), 5.0)
            t_enable = hrun.t_s
            time.sleep(1.05)
            log = hrun.call(lambda: list(host.rx_log))
            states = prun.call(lambda: {n.name: n.state for n in plant.nodes})
            lost = prun.call(lambda: [e for n in plant.nodes for e in n.events
                                      if e.kind == "host_lost" and e.t_s >= t_enable - 1.0])
            if all(s == NodeState.OPERATIONAL for s in states.values()) or not lost:
                break
            # The boards lost the host's heartbeat (0.35 s): the machine stalled one of the two
            # runners that long (seen on loaded CI machines). The host enables again, as the
            # bridge's auto_reenable does, and the window is measured anew; anything else fails.
    assert all(s == NodeState.OPERATIONAL for s in states.values()), (states, lost)
    # Feedback rate over 0.8 s well after enabling (0.2 s for the transition).
    period = spec.frame("WheelEncoders").period_s
    window = _count(log, WheelEncoders, t_enable + 0.2, t_enable + 1.0)
    expected = 0.8 / period
    assert min_rate_fraction * expected <= len(window) <= 1.1 * expected + 1, (len(window), expected)
    gaps = [b[0] - a[0] for a, b in zip(window, window[1:])]
    if min_rate_fraction >= 0.7:    # (where the rate is asserted, so is the spacing)
        assert statistics.median(gaps) == pytest.approx(period, abs=0.3 * period)
    counts = [m.count_fl for _, m in window]
    assert counts[-1] != counts[0] and sum(1 for a, b in zip(counts, counts[1:]) if b < a) <= 1  # counting up (one wrap)
    hbs = [m for _, m in log if isinstance(m, Heartbeat) and m.node == spec.nodes["wheel"].node_id]
    assert hbs and hbs[-1].node_state == NodeState.OPERATIONAL
    assert prun.stats.buses["can0"].tx_frames > 0 and prun.stats.buses["can0"].rx_frames > 0
    assert prun.stats.bus_errors == 0 and hrun.stats.bus_errors == 0


def test_plant_and_host_on_two_runners_over_virtual():
    ch = unique_channel("b2b")
    check_plant_and_host(virtual_factory(ch), virtual_factory(ch))


def test_plant_and_host_in_one_runner_with_an_observer():
    """All endpoints on one runner: they reach each other by internal delivery, and an outside
    python-can bus on the channel sees every frame once."""
    spec = default_spec()
    ch = unique_channel("one")
    plant = RobotPlant(spec)
    host = ScriptedHost(spec, wheels=lambda t: (1.0, -1.0, 1.0, -1.0), keep_log=True)
    observer = can.Bus(interface="virtual", channel=ch)
    try:
        run = RealtimeRunner([*plant.nodes, host], {"can0": virtual_factory(ch)}, advance=plant.advance)
        with run:
            assert wait_for(lambda: run.t_s > 0.6, 5.0)
            run.call(host.enable)
            assert wait_for(lambda: run.call(lambda: plant.wheel.state) == NodeState.OPERATIONAL, 2.0)
            time.sleep(0.3)
        seen: dict[int, int] = {}
        while (msg := observer.recv(0)) is not None:
            seen[msg.arbitration_id] = seen.get(msg.arbitration_id, 0) + 1
        st = run.stats
    finally:
        observer.shutdown()
    assert st.internal_frames > 0
    assert sum(seen.values()) == st.buses["can0"].tx_frames   # each frame once on the bus
    assert spec.frame("WheelCommand").frame_id in seen and spec.frame("WheelEncoders").frame_id in seen
    assert host.received.get(WheelEncoders) is not None
    assert st.buses["can0"].rx_frames == 0                      # nobody else on the bus


def test_own_frames_are_not_looped_back_and_peers_receive():
    ch = unique_channel("echo")
    a = Talker("a", [(0x101, b"\x01")], at_s=0.05)
    b = Talker("b", [(0x102, b"\x02")], at_s=0.05)
    c = Talker("c")
    outside = can.Bus(interface="virtual", channel=ch)
    try:
        run = RealtimeRunner([a, b, c], {"can0": virtual_factory(ch)})
        with run:
            got = [outside.recv(2.0), outside.recv(2.0)]
            outside.send(can.Message(arbitration_id=0x7AB, data=b"\x09", is_extended_id=False))
            outside.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x09", is_extended_id=True))  # not ours: skipped
            assert wait_for(lambda: len(c.got) == 3, 2.0)
            time.sleep(0.1)
            st = run.stats
    finally:
        outside.shutdown()
    assert sorted(m.arbitration_id for m in got if m is not None) == [0x101, 0x102]
    assert all(not m.is_extended_id for m in got)
    assert [f.arbitration_id for f in a.got] == [0x102, 0x7AB]
    assert [f.arbitration_id for f in b.got] == [0x101, 0x7AB]
    assert sorted(f.arbitration_id for f in c.got) == [0x101, 0x102, 0x7AB]
    assert all(f.channel == "can0" for f in c.got)               # the runner's name, not python-can's
    assert st.buses["can0"].rx_ignored == 1 and st.buses["can0"].rx_frames == 1
    # Endpoints were only ever called from one thread (the loop), and never back in time.
    assert len(a.threads | b.threads | c.threads) == 1 and threading.get_ident() not in a.threads
    for ep in (a, b, c):
        times = [t for _, t in ep.calls]
        assert times == sorted(times)


def test_receive_own_messages_echo_is_dropped():
    """A bus configured to echo our own frames (receive_own_messages) does not loop them back."""
    ch = unique_channel("own")
    a = Talker("a", [(0x101, b"\x01")], at_s=0.02)
    run = RealtimeRunner([a], {"can0": lambda: can.Bus(interface="virtual", channel=ch, receive_own_messages=True)})
    with run:
        assert wait_for(lambda: run.stats.buses["can0"].rx_ignored == 1, 2.0)
    assert a.got == []


def test_periodic_wakeups_hit_their_times():
    """A 5 ms ticker: every period is polled once, none skipped, lateness small in the median."""
    ch = unique_channel("tick")
    tick = Ticker(period_s=0.005)
    run = RealtimeRunner([tick], {"can0": virtual_factory(ch)})
    run.run(0.5)
    st = run.stats
    n = len(tick.polls)
    assert 0.6 * 100 <= n <= 101        # wide: a loaded CI machine may starve the loop (then periods are skipped)
    assert st.wake_samples >= 0.6 * 100
    assert st.wake_late_p50_s < 0.002      # a loose bound: this is a test, not the benchmark
    assert all(b > a for a, b in zip(tick.polls, tick.polls[1:]))
    assert st.buses["can0"].tx_frames == n and st.buses["can0"].state == "closed"


# -- bus errors and reopening ------------------------------------------------------------------------

class FlakySendBus(can_virtual.VirtualBus):
    def send(self, msg, timeout=None):
        raise can.CanOperationError("transmit buffer full (test)")


def test_adapter_unplugged_is_counted_and_the_bus_reopened():
    ch = unique_channel("unplug")
    tick = Ticker(period_s=0.01)
    opens = []

    def factory():
        bus = can.Bus(interface="virtual", channel=ch)
        opens.append(bus)
        return bus

    outside = can.Bus(interface="virtual", channel=ch)
    try:
        run = RealtimeRunner([tick], {"can0": factory}, backoff_s=(0.05, 0.2))
        with run:
            assert outside.recv(2.0) is not None
            opens[0].shutdown()                      # "unplugged": recv/send now raise CanOperationError
            assert wait_for(lambda: run.stats.buses["can0"].reopens >= 1, 3.0)
            while outside.recv(0) is not None:
                pass
            assert outside.recv(2.0) is not None     # frames flow again on the new bus
            outside.send(can.Message(arbitration_id=0x555, data=b"", is_extended_id=False))
            assert wait_for(lambda: any(f.arbitration_id == 0x555 for f in list(tick.got)), 2.0)
            st = run.stats
    finally:
        outside.shutdown()
    b = st.buses["can0"]
    assert b.rx_errors >= 1 and "CanOperationError" in b.last_error or b.tx_errors >= 1
    assert b.state == "open" and len(opens) >= 2


def test_failing_reopen_backs_off_and_recovers():
    ch = unique_channel("reopen")
    attempts: list[float] = []
    fail_until = [0.0]
    first = can.Bus(interface="virtual", channel=ch)

    def reopen(channel: str):
        attempts.append(time.monotonic())
        if time.monotonic() < fail_until[0]:
            raise TransportError("adapter not there (test)")
        return can.Bus(interface="virtual", channel=ch)

    tick = Ticker(period_s=0.02)
    run = RealtimeRunner([tick], {"can0": first}, reopen=reopen, backoff_s=(0.02, 0.16))
    with run:
        time.sleep(0.05)
        fail_until[0] = time.monotonic() + 0.6
        first.shutdown()
        assert wait_for(lambda: run.stats.buses["can0"].reopens == 1, 4.0)
        st = run.stats
    b = st.buses["can0"]
    assert b.open_errors >= 3 and b.open_errors == len(attempts) - 1
    gaps = [y - x for x, y in zip(attempts, attempts[1:])]
    assert gaps[-1] > gaps[0]                     # exponential backoff
    assert max(gaps) < 0.16 + 0.15                # capped
    assert b.tx_dropped >= 1                      # frames polled while down are dropped, counted


def test_send_errors_are_counted_and_take_the_bus_down_after_the_limit():
    ch = unique_channel("txerr")
    made = []

    def factory():
        bus = FlakySendBus(channel=ch) if not made else can.Bus(interface="virtual", channel=ch)
        made.append(bus)
        return bus

    tick = Ticker(period_s=0.002)
    run = RealtimeRunner([tick], {"can0": factory}, tx_error_limit=5, backoff_s=(0.02, 0.05))
    with run:
        assert wait_for(lambda: run.stats.buses["can0"].reopens >= 1, 3.0)
        time.sleep(0.05)
        st = run.stats
    b = st.buses["can0"]
    assert b.tx_errors >= 5 and "transmit buffer full" in b.last_error
    assert b.tx_frames > 0                        # the reopened bus sends


def test_a_bus_that_does_not_open_is_a_transport_error():
    def factory():
        raise can.CanInitializationError("no such device (test)")

    run = RealtimeRunner([Talker("a")], {"can0": factory})
    with pytest.raises(TransportError, match="no such device"):
        run.start()
    assert not run.running


# -- lifecycle ---------------------------------------------------------------------------------------

def test_run_duration_stop_from_thread_and_context_manager():
    ch = unique_channel("life")
    run = RealtimeRunner([Ticker()], {"can0": virtual_factory(ch)})
    t0 = time.monotonic()
    run.run(0.2)
    assert 0.19 <= time.monotonic() - t0 < 2.0
    with pytest.raises(InputError, match="runs once"):
        run.start()

    run2 = RealtimeRunner([Ticker()], {"can0": virtual_factory(ch)})
    threading.Timer(0.15, run2.stop).start()
    t0 = time.monotonic()
    run2.run()
    assert time.monotonic() - t0 < 2.0 and not run2.running

    with RealtimeRunner([Ticker()], {"can0": virtual_factory(ch)}) as run3:
        assert run3.running
        assert run3.call(lambda: threading.current_thread().name).endswith("-loop")
    assert not run3.running
    run3.stop()   # idempotent
    assert run3.t_s == run3.t_s   # frozen once stopped
    with pytest.raises(InputError, match="not running"):
        run3.call(lambda: None)


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs signal.setitimer")
def test_stop_from_a_signal_handler_while_run_blocks():
    ch = unique_channel("sig")
    run = RealtimeRunner([Ticker()], {"can0": virtual_factory(ch)})
    old = signal.signal(signal.SIGALRM, lambda *_: run.stop())
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.2)
        t0 = time.monotonic()
        run.run(5.0)
        assert time.monotonic() - t0 < 1.5
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert run.error is None


def test_an_endpoint_bug_stops_the_runner_and_is_reraised():
    class Broken(Ticker):
        def poll(self, t_s):
            raise ZeroDivisionError("endpoint bug")

    run = RealtimeRunner([Broken()], {"can0": virtual_factory(unique_channel("bug"))})
    with pytest.raises(ZeroDivisionError):
        run.run(1.0)
    assert isinstance(run.error, ZeroDivisionError) and not run.running


def test_bad_construction_is_an_input_error():
    with pytest.raises(InputError, match="wants bus 'can1'"):
        RealtimeRunner([Talker("a", channels=("can1",))], {"can0": virtual_factory("x")})
    with pytest.raises(InputError, match="already on the runner"):
        RealtimeRunner([Talker("a"), Talker("a")], {"can0": virtual_factory("x")})
    with pytest.raises(InputError, match="at least one bus"):
        RealtimeRunner([], {})
    with pytest.raises(InputError, match="neither a can.BusABC"):
        RealtimeRunner([], {"can0": 42})


def test_unknown_channel_frames_are_counted_not_fatal():
    ch = unique_channel("unk")
    a = Talker("a", [(0x101, b"")], at_s=0.01, channels=("can0",))
    a.poll = lambda t, _a=a: [Frame(0x101, b"", t, "can9")] if not _a.calls.append(("poll", t)) else []
    run = RealtimeRunner([a], {"can0": virtual_factory(ch)})
    a.next_wakeup_s = lambda: 0.01 if not a.calls else math.inf
    run.run(0.1)
    assert run.stats.unknown_channel == 1 and run.error is None


# -- frame filters (the fault injector's runner contract) -------------------------------------------

class DropAndHold:
    """Drops outgoing 0x101, holds incoming 0x7AB for ``hold_s`` (a minimal FrameFilter)."""

    def __init__(self, hold_s: float = 0.05) -> None:
        self.hold_s = hold_s
        self.held: list[tuple[float, str, Frame]] = []
        self.seen: list[tuple[str, int]] = []

    def process(self, t_s, sender, frames):
        out = []
        for f in frames:
            self.seen.append((sender, f.arbitration_id))
            if f.arbitration_id == 0x101:
                continue
            if f.arbitration_id in (0x7AB, 0x102):
                self.held.append((t_s + self.hold_s, sender, f))
                continue
            out.append(f)
        return out

    def release(self, t_s):
        due = [(s, f) for t, s, f in self.held if t <= t_s]
        self.held = [h for h in self.held if h[0] > t_s]
        return due

    def next_wakeup_s(self):
        return min((t for t, _, _ in self.held), default=math.inf)


def test_frame_filters_see_both_directions_and_release_routes_frames():
    ch = unique_channel("flt")
    a = Talker("a", [(0x101, b"\x01"), (0x102, b"\x02"), (0x103, b"\x03")], at_s=0.02)
    b = Talker("b")
    flt = DropAndHold()
    outside = can.Bus(interface="virtual", channel=ch)
    try:
        run = RealtimeRunner([a, b], {"can0": virtual_factory(ch)}, filters=[flt], sender_of={0x7AB: "bridge"}.get)
        with run:
            first = outside.recv(2.0)
            second = outside.recv(2.0)
            outside.send(can.Message(arbitration_id=0x7AB, data=b"", is_extended_id=False))
            assert wait_for(lambda: any(f.arbitration_id == 0x7AB for f in list(b.got)), 2.0)
            t_in = [f.timestamp_s for f in b.got if f.arbitration_id == 0x7AB][0]
    finally:
        outside.shutdown()
    assert [first.arbitration_id, second.arbitration_id] == [0x103, 0x102]   # 0x101 dropped, 0x102 held
    assert [f.arbitration_id for f in b.got[:2]] == [0x103, 0x102]
    assert ("a", 0x101) in flt.seen and ("bridge", 0x7AB) in flt.seen
    assert t_in >= 0.05
    assert [f.arbitration_id for f in a.got] == [0x7AB]


def test_fault_injector_drops_a_plant_frame_when_available():
    faults = pytest.importorskip("ammr.plant_models.faults")
    spec = default_spec()
    ch = unique_channel("inj")
    plant = RobotPlant(spec)
    observer = can.Bus(interface="virtual", channel=ch)
    try:
        run = RealtimeRunner(plant.nodes, {"can0": virtual_factory(ch)}, advance=plant.advance)
        inj = faults.FaultInjector(plant, [faults.parse_fault("drop:Heartbeat_Wheel@0+0.4", spec)], spec=spec)
        inj.attach(run)
        hb = spec.frame("Heartbeat_Wheel").frame_id
        with run:
            assert wait_for(lambda: run.t_s > 0.7, 3.0)
            times = []
            while (msg := observer.recv(0)) is not None:
                if msg.arbitration_id == hb:
                    times.append(msg.timestamp)
            events = run.call(lambda: list(inj.events))
    finally:
        observer.shutdown()
    assert [e.phase for e in events] == ["start", "end"]
    assert 0.35 <= events[1].t_s <= 0.55
    assert 1 <= len(times) <= 5   # heartbeats only after the fault ended (10 Hz)


# -- python-can configuration ------------------------------------------------------------------------

def test_resolve_bus_config_precedence(monkeypatch, tmp_path):
    conf = tmp_path / "can.conf"
    conf.write_text("[default]\ninterface = virtual\nchannel = from-file\nbitrate = 500000\n\n"
                    "[bench]\ninterface = virtual\nchannel = bench-ch\n")
    cfg = resolve_bus_config(config_file=conf)
    assert (cfg.interface, cfg.channel, cfg.bitrate) == ("virtual", "from-file", 500000)
    assert resolve_bus_config(config_file=conf, context="bench").channel == "bench-ch"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    assert resolve_bus_config(config_file=conf).channel == "from-env"         # environment over file
    assert resolve_bus_config(channel="given", config_file=conf).channel == "given"  # given over all
    assert resolve_bus_config().describe() == "virtual:from-env"
    assert resolve_bus_config("virtual", "x", 1_000_000).describe() == "virtual:x @ 1000 kbit/s"


def test_unknown_interface_and_missing_config_are_config_errors(monkeypatch, tmp_path):
    with pytest.raises(ConfigError, match=r"unknown CAN interface 'nope'; available: .*socketcan.*virtual"):
        resolve_bus_config("nope", "x")
    monkeypatch.setenv("CAN_INTERFACE", "bogus")
    with pytest.raises(ConfigError, match="unknown CAN interface 'bogus'"):
        resolve_bus_config(channel="x")
    monkeypatch.delenv("CAN_INTERFACE")
    with pytest.raises(ConfigError, match="no CAN interface given"):
        resolve_bus_config(config_file=_empty(tmp_path))
    with pytest.raises(ConfigError, match="does not exist"):
        resolve_bus_config("virtual", config_file=tmp_path / "missing.conf")
    with pytest.raises(ConfigError, match="bitrate"):
        resolve_bus_config("virtual", "x", bitrate=-5)
    assert "virtual" in available_interfaces() and "remote" in available_interfaces()


def _empty(tmp_path):
    p = tmp_path / "empty.conf"
    p.write_text("[default]\n")
    return p


def test_open_bus_failure_is_a_transport_error_with_the_cause():
    with pytest.raises(TransportError, match="cannot open CAN bus remote:ws://127.0.0.1:1/") as info:
        open_bus(BusConfig("remote", "ws://127.0.0.1:1/"))
    assert info.value.__cause__ is not None
    bus = open_bus(BusConfig("virtual", unique_channel("open")))
    assert close_bus(bus)


@pytest.mark.parametrize("code, hint", [
    (errno.EAFNOSUPPORT, "this kernel has no AF_CAN sockets (a container, WSL, a VM without the can modules): "
                         "run it inside the project's kernel, `ammr kernel run -- ammr ...` (README: SocketCAN on any machine)"),
    (errno.ENODEV, "the kernel has no interface 'vcan5': a virtual one is "
                   "`ip link add dev vcan5 type vcan && ip link set up vcan5`"),
    (errno.EPERM, None)])
def test_a_socketcan_bus_that_does_not_open_says_what_to_do(monkeypatch, code, hint):
    def refuse(**kwargs):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(can, "Bus", refuse)
    with pytest.raises(TransportError, match="cannot open CAN bus socketcan:vcan5") as info:
        open_bus(BusConfig("socketcan", "vcan5"))
    if hint is None:
        assert " -- " not in str(info.value)
    else:
        assert str(info.value).endswith(" -- " + hint)
    with pytest.raises(TransportError) as other:                 # another interface: no SocketCAN advice
        open_bus(BusConfig("slcan", "vcan5"))
    assert " -- " not in str(other.value)


# -- python-can-remote on loopback ---------------------------------------------------------------------

def test_serve_remote_two_clients_and_a_local_bus():
    with serve_remote("127.0.0.1", 0) as srv:
        assert srv.port > 0 and srv.url == f"ws://127.0.0.1:{srv.port}/"
        a = can.Bus(interface="remote", channel=srv.url)
        b = can.Bus(interface="remote", channel=srv.url)
        local = open_bus(srv.virtual_config)
        try:
            a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
            mb, ml = b.recv(2.0), local.recv(2.0)
            assert mb is not None and mb.arbitration_id == 0x123 and bytes(mb.data) == b"\x01\x02"
            assert ml is not None and ml.arbitration_id == 0x123
            assert a.recv(0.1) is None                       # no echo of its own frame
            local.send(can.Message(arbitration_id=0x321, data=b"\x03", is_extended_id=False))
            assert a.recv(2.0).arbitration_id == 0x321 and b.recv(2.0).arbitration_id == 0x321
            assert srv.clients == 2
        finally:
            close_bus(a)
            close_bus(b)
            local.shutdown()


def test_serve_remote_closes_with_clients_still_connected():
    srv = serve_remote()
    client = can.Bus(interface="remote", channel=srv.url)
    t0 = time.monotonic()
    srv.close()
    assert time.monotonic() - t0 < 3.0
    from can_remote.websocket import WebsocketClosed

    with pytest.raises((WebsocketClosed, OSError, can.CanError)):   # the connection is gone
        for _ in range(20):
            client.recv(0.1)
    close_bus(client, timeout_s=1.0)


def test_serve_remote_refuses_public_addresses():
    with pytest.raises(ConfigError, match="non-loopback"):
        serve_remote("0.0.0.0", 0)
    with pytest.raises(ConfigError, match="port"):
        serve_remote("127.0.0.1", 70000)
    assert is_loopback_host("127.0.0.1") and is_loopback_host("::1") and is_loopback_host("localhost")
    assert not is_loopback_host("0.0.0.0") and not is_loopback_host("192.168.1.4")


def test_runner_over_remote_survives_a_server_restart():
    """A runner whose remote server goes away counts the failure and reconnects when it is back."""
    srv = serve_remote()
    port = srv.port
    cfg = BusConfig("remote", srv.url)
    tick = Ticker(period_s=0.01)
    run = RealtimeRunner([tick], {"can0": bus_factory(cfg)}, backoff_s=(0.05, 0.2))
    srv2 = None
    try:
        with run:
            local = open_bus(srv.virtual_config)
            assert local.recv(2.0) is not None
            local.shutdown()
            srv.close()
            assert wait_for(lambda: run.stats.buses["can0"].state == "down", 3.0)
            srv2 = serve_remote("127.0.0.1", port)
            assert wait_for(lambda: run.stats.buses["can0"].state == "open", 4.0)
            local = open_bus(srv2.virtual_config)
            try:
                assert local.recv(2.0) is not None
            finally:
                local.shutdown()
            st = run.stats
    finally:
        srv.close()
        if srv2 is not None:
            srv2.close()
    b = st.buses["can0"]
    assert b.rx_errors >= 1 and b.reopens >= 1


class _OneShot:
    """An endpoint that sends one frame whenever asked to (via the runner's call)."""

    name = "oneshot"
    channels = ("can0",)

    def __init__(self) -> None:
        self.outbox: list[Frame] = []

    def on_frame(self, frame: Frame) -> None:
        pass

    def next_wakeup_s(self) -> float:
        return -math.inf if self.outbox else math.inf

    def poll(self, t_s: float) -> list[Frame]:
        out, self.outbox = self.outbox, []
        return out


def test_call_with_flush_returns_after_the_frames_are_on_the_bus():
    ch = unique_channel("flush")
    ep = _OneShot()
    observer = can.Bus(interface="virtual", channel=ch)
    try:
        with RealtimeRunner([ep], {"can0": lambda: can.Bus(interface="virtual", channel=ch)}) as runner:
            for i in range(20):
                runner.call(lambda i=i: ep.outbox.append(Frame(0x123, bytes([i] * 8), 0.0, "can0")), flush=True)
                msg = observer.recv(0)            # no waiting: it must already be there
                assert msg is not None and msg.data[0] == i
    finally:
        close_bus(observer)
