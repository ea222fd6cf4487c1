"""The realtime runner and ``ammr plant`` on SocketCAN (``vcan0``): the same back-to-back tests
as on ``virtual`` and python-can-remote, run where the kernel has AF_CAN and a vcan0 interface
(the robot runs on SocketCAN). Skipped, with the reason, elsewhere.

Set up vcan0 (root)::

    modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0
"""

from __future__ import annotations

import re
import socket

import pytest


def _socketcan_missing() -> str | None:
    """Why SocketCAN tests cannot run here, or None if AF_CAN and vcan0 work."""
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return "this Python has no socket.AF_CAN (SocketCAN is Linux only)"
    try:
        s = socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel has no AF_CAN sockets ({exc.strerror or exc}): SocketCAN is not available here"
    try:
        s.bind(("vcan0",))
    except OSError as exc:
        return (f"no usable vcan0 interface ({exc.strerror or exc}); create it with "
                "`ip link add dev vcan0 type vcan && ip link set up vcan0`")
    finally:
        s.close()
    return None


REASON = _socketcan_missing()
pytestmark = [pytest.mark.socketcan, pytest.mark.skipif(REASON is not None, reason=REASON or ""),
              pytest.mark.usefixtures("no_leaks")]

if REASON is None:  # the helpers import python-can and the plant; only needed when the tests run
    import can

    from ammr.plant_models.runners.canbus import BusConfig, bus_factory, close_bus, open_bus
    from test_cli_plant import drive_plant_from_a_client, stop_with_sigterm
    from test_realtime import check_plant_and_host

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
    check_plant_and_host(bus_factory(VCAN), bus_factory(VCAN))


def test_plant_process_on_vcan0(plant_process):  # the fixture from conftest
    plant = plant_process("--interface", "socketcan", "--channel", "vcan0", "--status", "lines")
    plant.wait_for_line(re.compile(r"bus can0 on socketcan:vcan0"), 20.0)
    client = open_bus(VCAN)
    try:
        drive_plant_from_a_client(client)
    finally:
        close_bus(client)
    stop_with_sigterm(plant)
