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

from ammr.plant_models.runners.canbus import BusConfig, bus_factory, close_bus, open_bus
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
    plant.wait_for_line(re.compile(r"bus can0 on socketcan:vcan0"), 20.0)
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
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not any(e.kind == "bus_up" for e in events):
            time.sleep(0.05)
        assert any(e.kind == "bus_up" for e in events), [e.kind for e in events]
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
