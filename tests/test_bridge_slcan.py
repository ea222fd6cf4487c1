"""The bridge over a serial slcan adapter, for real: python-can's ``slcan`` interface on a
pseudo-terminal whose other end is an emulated Lawicel adapter (tests/support_slcan.py) wired
to the emulated plant. Then the adapter is unplugged (the pty closed, its path gone) and plugged
back under a new name: the bridge counts the failure, keeps running, finds the adapter again
(a glob channel) and the boards come back.

Bounded: every wait has a deadline; the no_leaks fixture fails a test that leaves a thread, a
virtual channel or an open pty behind.
"""

from __future__ import annotations

import math
import os
import threading
import time

import can
import pytest

from ammr.bridge.runtime import Bridge
from ammr.bridge.state import SafetyFlag
from ammr.runtime.transports import SlcanBus, open_can_bus
from ammr.errors import TransportError
from ammr.firmware_spec import default_spec
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.canbus import BusConfig, close_bus
from ammr.runtime.realtime import RealtimeRunner
from ammr.protocol.messages import NodeState

from support_slcan import PtyAdapter

pytestmark = [pytest.mark.realtime, pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals (POSIX)")]


def _open_fds() -> set[str]:
    try:
        return {os.readlink(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")
                if os.path.exists(f"/proc/self/fd/{fd}")}
    except OSError:  # pragma: no cover - no /proc
        return set()


@pytest.fixture(autouse=True)
def no_leaks():
    threads_before = set(threading.enumerate())
    ptys_before = {p for p in _open_fds() if p.startswith("/dev/pts/") or p == "/dev/ptmx"}
    yield
    deadline = time.monotonic() + 3.0
    while True:
        leaked_th = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]
        ptys = {p for p in _open_fds() if p.startswith("/dev/pts/") or p == "/dev/ptmx"} - ptys_before
        if not (leaked_th or ptys) or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not leaked_th, f"threads left running: {[t.name for t in leaked_th]}"
    assert not ptys, f"pseudo-terminals left open: {sorted(ptys)}"


@pytest.fixture
def adapter(tmp_path):
    ad = PtyAdapter(tmp_path)
    yield ad
    ad.close()


def wait_for(pred, timeout_s: float, step_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


def slcan_config(channel: str, **options) -> BusConfig:
    return BusConfig("slcan", channel, 1_000_000, {"sleep_after_open": 0, **options})


# -- the protocol, with python-can's own slcan class ---------------------------------------------

@pytest.mark.parametrize("reader", ["bytewise", "chunked"])
def test_python_can_slcan_opens_and_exchanges_frames_with_the_adapter(adapter, reader):
    """python-can's open sequence reaches the adapter (close, bitrate S8, open), a frame goes
    each way, the version query is answered, and shutdown closes the channel."""
    dev = adapter.device_bus()
    host = open_can_bus(slcan_config(str(adapter.path), reader=reader))
    try:
        assert isinstance(host, can.interfaces.slcan.slcanBus)
        assert isinstance(host, SlcanBus) == (reader == "chunked")
        assert wait_for(lambda: (dev.recv(0.01), adapter.open)[1], 2.0), adapter.commands
        assert adapter.commands[:2] == ["C", "S8"] and adapter.commands[-1] == "O"
        assert adapter.bitrate == 1_000_000
        host.send(can.Message(arbitration_id=0x220, data=bytes.fromhex("3e01000000000000"), is_extended_id=False))
        got = dev.recv(2.0)
        assert got is not None and got.arbitration_id == 0x220 and bytes(got.data) == bytes.fromhex("3e01000000000000")
        dev.send(can.Message(arbitration_id=0x621, data=b"\x01\x02\x03", is_extended_id=False))
        msg = None
        deadline = time.monotonic() + 2.0
        while msg is None and time.monotonic() < deadline:
            msg = host.recv(0.1)     # the "z" acknowledgement and "\r" replies are skipped
        assert msg is not None and msg.arbitration_id == 0x621 and bytes(msg.data) == b"\x01\x02\x03"
        assert not msg.is_extended_id
        answered = threading.Event()

        def answer() -> None:          # the adapter answers while python-can waits for "V"
            deadline = time.monotonic() + 3.0
            while not answered.is_set() and time.monotonic() < deadline:
                dev.recv(0.01)
        dev_reader = threading.Thread(target=answer)
        dev_reader.start()
        try:
            assert host.get_version(2.0) == (10, 13)
        finally:
            answered.set()
            dev_reader.join()
    finally:
        close_bus(host)
    assert wait_for(lambda: (dev.recv(0.01), not adapter.open)[1], 2.0)
    assert adapter.commands[-1] == "C"
    dev.shutdown()


def test_chunked_reader_skips_malformed_lines_and_keeps_frames(adapter):
    host = SlcanBus(str(adapter.path), bitrate=1_000_000, sleep_after_open=0)
    try:
        os.write(adapter.master, b"t12X2zz\rgarbage\rt1232ABCD\r\at3210\r")
        got = []
        deadline = time.monotonic() + 2.0
        while len(got) < 2 and time.monotonic() < deadline:
            m = host.recv(0.1)
            if m is not None:
                got.append(m)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x123, b"\xab\xcd"), (0x321, b"")]
        assert host.malformed_lines >= 1
    finally:
        close_bus(host)


def test_slcan_config_errors_name_the_option(tmp_path):
    from ammr.errors import ConfigError

    with pytest.raises(ConfigError, match="sleep_after_open = 'soon'"):
        open_can_bus(BusConfig("slcan", str(tmp_path / "x"), None, {"sleep_after_open": "soon"}))
    with pytest.raises(ConfigError, match="reader = 'fast'"):
        open_can_bus(BusConfig("slcan", str(tmp_path / "x"), None, {"reader": "fast"}))
    with pytest.raises(TransportError, match="cannot open CAN bus slcan:.*nothing-here"):
        open_can_bus(slcan_config(str(tmp_path / "nothing-here")))
    with pytest.raises(TransportError, match="no serial device matches"):
        open_can_bus(slcan_config(str(tmp_path / "ttyNONE-*")))


def test_the_bridge_and_the_plant_open_buses_through_one_registry(monkeypatch):
    """``OPENERS`` is the one place an interface gets its own opener: an entry there is what
    ``open_can_bus`` and ``can_bus_factory`` use, and the bridge and ``ammr plant`` open with them."""
    import inspect

    from ammr.bridge import runtime as bridge_runtime
    from ammr.runtime import transports
    from ammr.tools import plant_cmd

    assert transports.OPENERS["slcan"] is transports._open_slcan
    opened = []
    monkeypatch.setitem(transports.OPENERS, "fake", lambda cfg: opened.append(cfg) or "bus")
    cfg = BusConfig("fake", "x0", None, {})
    assert transports.open_can_bus(cfg) == "bus" and transports.can_bus_factory(cfg)() == "bus"
    assert opened == [cfg, cfg]
    assert bridge_runtime.can_bus_factory is transports.can_bus_factory
    assert "can_bus_factory(cfg)" in inspect.getsource(plant_cmd)


# -- the bridge on slcan against the plant --------------------------------------------------------

def _plant_on(adapter: PtyAdapter):
    spec = default_spec()
    plant = RobotPlant(spec, seed=3)
    runner = RealtimeRunner(plant.nodes, {"can0": adapter.device_bus}, advance=plant.advance, name="plant",
                            backoff_s=(0.02, 0.1))
    return plant, runner


def _drive(bridge: Bridge, seconds: float, vx: float = 0.3) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        bridge.set_twist(vx, 0.0, 0.0)
        time.sleep(0.05)


def _operational(bridge: Bridge, names=("wheel", "arm", "sensor")) -> bool:
    nodes = bridge.state().nodes
    return all(nodes[n].alive and nodes[n].state == NodeState.OPERATIONAL for n in names)


def test_bridge_over_slcan_drives_the_plant_and_survives_an_unplug(adapter):
    plant, prun = _plant_on(adapter)
    odometry = []
    bridge = Bridge.from_config("slcan", adapter.glob, bus_options={"sleep_after_open": 0}, backoff_s=(0.05, 0.2))
    bridge.subscribe("odometry", odometry.append)
    events = []
    bridge.subscribe("event", events.append)
    with prun, bridge:
        assert isinstance(bridge.runner.bus("can0"), SlcanBus)
        assert wait_for(lambda: all(n.alive for n in bridge.state().nodes.values()), 5.0), bridge.state().nodes
        bridge.enable()
        assert wait_for(lambda: _operational(bridge), 3.0), bridge.state().nodes
        odometry.clear()
        _drive(bridge, 1.0)
        st = bridge.status()
        assert st.state.nodes["wheel"].state == NodeState.OPERATIONAL
        assert st.buses["can0"].state == "open" and st.bus_errors == 0
        assert st.state.odometry is not None and st.state.odometry.pose.x_m > 0.05
        counts = [sum(o.delta_counts) for o in odometry if o.dt_s > 0]
        assert len(counts) >= 30 and sum(counts) > 100 and sum(1 for c in counts if c > 0) >= 0.8 * len(counts)
        assert adapter.host_frames > 0 and adapter.device_frames > 0

        # Unplug: the pty hangs up and its path disappears.
        first_path = adapter.path
        adapter.unplug()
        assert wait_for(lambda: bridge.status().buses["can0"].state == "down", 3.0), bridge.status().buses
        assert wait_for(lambda: not bridge.state().nodes["wheel"].alive, 3.0)
        t_down = bridge.t_s
        time.sleep(0.3)
        st = bridge.status()
        assert st.running and st.t_s > t_down                       # the loop carries on
        assert st.buses["can0"].rx_errors + st.buses["can0"].tx_errors >= 1
        assert st.buses["can0"].open_errors >= 1                    # reopen attempts fail meanwhile
        assert st.state.flags & SafetyFlag.WHEEL_NODE_LOST
        assert any(e.kind == "bus_down" for e in bridge.bus_events)

        # Plug it back under a new name: the glob finds it, the boards come back and are
        # re-enabled (they went pre-operational when they lost the host's heartbeat).
        new_path = adapter.plug()
        assert new_path != first_path and not first_path.exists()
        assert wait_for(lambda: bridge.status().reconnects >= 1, 5.0), bridge.status().buses
        assert wait_for(lambda: _operational(bridge, ("wheel",)), 5.0), bridge.state().nodes
        odometry.clear()
        x0 = bridge.state().odometry.pose.x_m
        _drive(bridge, 0.8)
        st = bridge.status()
        assert st.buses["can0"].state == "open"
        assert not st.state.flags & SafetyFlag.WHEEL_NODE_LOST
        assert st.state.odometry.pose.x_m > x0 + 0.02
        assert sum(sum(o.delta_counts) for o in odometry if o.dt_s > 0) > 50
        assert any(e.kind == "bus_up" for e in bridge.bus_events)
        assert any(e.kind == "reenable" for e in events)
        report = bridge.stop()
    assert report.zero_wheel_command_sent and report.disable_sent
    assert math.isfinite(report.duration_s)


@pytest.mark.socketcan
def test_the_kernels_slcan_line_discipline_against_the_emulated_adapter(adapter):
    """The kernel's own slcan driver (can-utils' slcand attaches it to the adapter's serial port)
    makes the emulated USB-CAN adapter a SocketCAN interface, slcan0; the bridge runs on it as on
    a robot with such an adapter: the Lawicel set-up comes from the kernel, frames cross both
    ways, the plant is enabled and driven."""
    import shutil
    import subprocess

    slcand = shutil.which("slcand")
    if slcand is None:
        pytest.fail("slcand (can-utils) is not installed: .ci/run installs it", pytrace=False)
    ip = shutil.which("ip") or "/sbin/ip"
    plant, prun = _plant_on(adapter)
    with prun:   # the adapter's firmware (the plant's bus) reads the serial port from now on
        # -o open, -c close first, -s8 1 Mbit/s, -F foreground (this test owns the process);
        # slcand names the tty relative to /dev (pts/N)
        daemon = subprocess.Popen([slcand, "-o", "-c", "-s8", "-F", adapter.pts.removeprefix("/dev/"), "slcan0"])
        try:
            assert wait_for(lambda: subprocess.run([ip, "link", "show", "slcan0"], capture_output=True).returncode == 0,
                            10.0), "slcand did not create slcan0"
            # slcan's default queue is 10 frames: at 2,200 frames/s through a serial line that is a
            # burst of ENOBUFS (what users of slcan set it for)
            subprocess.run([ip, "link", "set", "slcan0", "txqueuelen", "1000"], check=True, timeout=10)
            subprocess.run([ip, "link", "set", "slcan0", "up"], check=True, timeout=10)
            assert wait_for(lambda: adapter.open, 5.0), adapter.commands     # the kernel's set-up reached it
            assert "S8" in adapter.commands, adapter.commands
            with Bridge.from_config("socketcan", "slcan0") as bridge:
                assert wait_for(lambda: all(n.alive for n in bridge.state().nodes.values()), 10.0)
                bridge.enable()
                assert wait_for(lambda: _operational(bridge), 10.0)
                wheel_max = 0.0
                t_end = time.monotonic() + 10.0       # generous: a loaded user-mode kernel is slow
                while time.monotonic() < t_end and wheel_max <= 0.2:   # commands reach the wheels via slcan0
                    bridge.set_twist(0.3, 0.0, 0.0)
                    wheel_max = max(wheel_max, max(map(abs, prun.call(lambda: list(plant.world.wheels.speed_rad_s)))))
                    time.sleep(0.05)
                assert wheel_max > 0.2, wheel_max
                assert bridge.state().odometry is not None     # and the encoders come back
                # (a pty through a user-mode kernel carries ~1,000 frames/s of ASCII at best: some sends
                # meet a full queue and are counted; the rate is not what this test is about)
        finally:
            daemon.terminate()
            daemon.wait(10)
    assert adapter.host_frames > 50 and adapter.device_frames > 500
