"""The realtime runner and ``ammr plant`` on SocketCAN (``vcan0``): the same back-to-back tests
as on ``virtual`` and python-can-remote, run where the kernel has AF_CAN and a vcan0 interface
(the robot runs on SocketCAN). Skipped, with the reason, elsewhere.

Set up vcan0 (root)::

    modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0

or run them in the project's kernel: ``ammr kernel run -- python -m pytest -m socketcan``.
"""

from __future__ import annotations

import re

import can
import pytest

from ammr.runtime.canbus import BusConfig, bus_factory, close_bus, open_bus
from test_cli_plant import drive_plant_from_a_client, stop_with_sigterm
from test_realtime import check_plant_and_host

# conftest skips these without AF_CAN and vcan0 (and fails them where SocketCAN is required).
pytestmark = [pytest.mark.socketcan, pytest.mark.usefixtures("no_leaks")]

VCAN = BusConfig("socketcan", "vcan0")


def test_back_to_back_frames_on_vcan0():
    """python-can's back2back test in small: what one socket sends the other receives, once,
    with its ID and data, and the sender does not get its own frame."""
    a, b = open_bus(VCAN), open_bus(VCAN)
    try:
        a.send(can.Message(arbitration_id=0x1A5, data=b"\x01\x02\x03", is_extended_id=False))
        got = b.recv(2.0)
        assert got is not None and got.arbitration_id == 0x1A5 and bytes(got.data) == b"\x01\x02\x03"
        assert not got.is_extended_id
        assert a.recv(0.1) is None
    finally:
        close_bus(a)
        close_bus(b)


def test_plant_and_host_on_vcan0():
    # In the project's user-mode kernel (one virtual CPU, a ptrace round trip per system call) the
    # plant reaches ~40-70 % of its nominal rate: there the test asserts the frames flow, in order
    # and decodable; the rate itself is asserted on native kernels.
    import os

    check_plant_and_host(bus_factory(VCAN), bus_factory(VCAN),
                         min_rate_fraction=0.3 if os.environ.get("AMMR_IN_KERNEL") == "1" else 0.7)


def test_plant_process_on_vcan0(plant_process):  # the fixture from conftest
    plant = plant_process("--interface", "socketcan", "--channel", "vcan0", "--status", "lines")
    plant.wait_for_line(re.compile(r"bus can0 on socketcan:vcan0"), 60.0)   # (an import takes ~4 s in user-mode Linux)
    client = open_bus(VCAN)
    try:
        drive_plant_from_a_client(client)
    finally:
        close_bus(client)
    stop_with_sigterm(plant)


def test_interface_down_and_up_is_reported_and_recovered():
    """``ip link set vcan0 down`` under a running bridge: the bus is reported down (an event and
    the status), the loop carries on, and the bridge is back on the bus once the link is up."""
    import shutil
    import subprocess
    import time

    from ammr.bridge.runtime import Bridge

    ip = shutil.which("ip") or "/sbin/ip"
    events = []
    with Bridge.from_config("socketcan", "vcan0", backoff_s=(0.05, 0.2)) as bridge:
        bridge.subscribe("event", events.append)
        try:
            subprocess.run([ip, "link", "set", "vcan0", "down"], check=True, timeout=10)
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and not any(e.kind == "bus_down" for e in events):
                bridge.estop()          # sends fail while the link is down
                time.sleep(0.05)
            assert any(e.kind == "bus_down" for e in events), [e.kind for e in events]
            assert bridge.running
        finally:
            subprocess.run([ip, "link", "set", "vcan0", "up"], check=True, timeout=10)
        # (a reopen may succeed while the link is still down -- binding works -- and fail again:
        # what counts is the last word on the bus once the link is up; other events may follow
        # it, such as the e-stop's reassertion to the boards back on the bus)
        def last_bus_event() -> str:
            kinds = [e.kind for e in events if e.kind in ("bus_up", "bus_down")]
            return kinds[-1] if kinds else ""

        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not (last_bus_event() == "bus_up" and bridge.status().buses_open):
            time.sleep(0.05)
        assert last_bus_event() == "bus_up", [e.kind for e in events]
        assert bridge.status().buses_open


def test_candump_sees_the_bridge_as_a_third_listener():
    """A public tool on the same bus (can-utils' candump) sees the bridge's frames, including the
    heartbeat the kernel's broadcast manager sends for it."""
    import shutil
    import subprocess

    from ammr.bridge.runtime import Bridge

    candump = shutil.which("candump")
    if candump is None:
        pytest.fail("candump (can-utils) is not installed: .ci/run installs it", pytrace=False)
    hb = "%03X" % __import__("ammr.firmware_spec", fromlist=["default_spec"]).default_spec().frame(
        "Heartbeat_Host").frame_id
    with Bridge.from_config("socketcan", "vcan0"):
        out = subprocess.run([candump, "-n", "3", "-T", "3000", f"vcan0,{hb}:7FF"], capture_output=True, text=True,
                             timeout=20).stdout
    lines = [line for line in out.splitlines() if hb in line]
    assert len(lines) == 3, out


def test_error_frames_on_the_bus_are_counted_not_delivered():
    """CAN error frames (here sent by another socket on vcan0, as a controller would report a bus
    error) are counted per bus and never reach the bridge core as data."""
    import time

    from ammr.bridge.runtime import Bridge

    injector = open_bus(VCAN)
    try:
        with Bridge.from_config("socketcan", "vcan0") as bridge:
            rx_before = bridge.state().rx.unknown_id if hasattr(bridge.state(), "rx") else None
            for _ in range(5):
                injector.send(can.Message(arbitration_id=0x004, is_error_frame=True, is_extended_id=False,
                                          data=bytes([0, 0x04, 0, 0, 0, 0, 0, 0])))   # CAN_ERR_CTRL: RX warning
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and bridge.status().buses["can0"].error_frames < 5:
                time.sleep(0.02)
            st = bridge.status()
            assert st.buses["can0"].error_frames == 5
            if rx_before is not None:
                assert bridge.state().rx.unknown_id == rx_before
    finally:
        close_bus(injector)


def test_the_two_bus_spec_on_vcan0_and_vcan1(tmp_path):
    """The base on can0 (vcan0) and the arm on can1 (vcan1): one plant and one bridge on both
    kernel interfaces; each board is reached on its own bus and the heartbeat goes on both."""
    import time

    from ammr.bridge.runtime import Bridge
    from ammr.firmware_spec import load_spec
    from ammr.plant_models.plant import RobotPlant
    from ammr.runtime.realtime import RealtimeRunner
    from test_cli_plant import _two_bus_behaviour

    spec = load_spec(None, _two_bus_behaviour(tmp_path), None)
    assert list(spec.buses) == ["can0", "can1"]
    plant = RobotPlant(spec, seed=5)
    prun = RealtimeRunner(plant.nodes, {"can0": bus_factory(VCAN), "can1": bus_factory(BusConfig("socketcan", "vcan1"))},
                          advance=plant.advance, name="plant")
    listen1 = open_bus(BusConfig("socketcan", "vcan1"))
    try:
        with prun, Bridge.from_config("socketcan", "vcan0,vcan1", spec=spec) as bridge:
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not all(n.alive for n in bridge.state().nodes.values()):
                time.sleep(0.05)
            assert all(n.alive for n in bridge.state().nodes.values()), bridge.state().nodes
            bridge.enable()
            ids1 = set()
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                bridge.set_twist(0.2, 0.0, 0.0)
                m = listen1.recv(0.02)
                if m is not None:
                    ids1.add(m.arbitration_id)
            st = bridge.state()
            assert st.enabled and st.odometry.pose.x_m > 0.0
            # The arm board, alone on can1, went operational on the enable and keeps hearing the
            # host's heartbeat there (else it would fall back to pre-operational, host lost).
            from ammr.protocol.messages import NodeState

            # The enable reached the arm board on can1 (operational at some point in the window: in
            # a loaded user-mode kernel a late heartbeat may send it back to pre-operational for a
            # while, and the bridge re-enables it).
            seen_op = st.nodes["arm"].state == NodeState.OPERATIONAL
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not seen_op:
                bridge.set_twist(0.2, 0.0, 0.0)
                seen_op = prun.call(lambda: plant.arm.state) == NodeState.OPERATIONAL
                time.sleep(0.05)
            assert seen_op
            assert bridge.state().nodes["arm"].alive
            assert spec.frame("JointState_1").frame_id in ids1                         # the arm is on can1
            assert spec.frame("WheelSpeeds").frame_id not in ids1                      # the base is not
            assert set(bridge.status().buses) == {"can0", "can1"} and bridge.status().buses_open
    finally:
        close_bus(listen1)
