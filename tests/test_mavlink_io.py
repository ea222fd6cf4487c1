"""The ground-link transports and pump: address strings, UDP on loopback (udpin and udpout, port
0), a serial telemetry radio on a pseudo-terminal pair, a radio that fails and comes back, the
key file, the pump's own thread. The peer is a plain socket or pty with pymavlink encoding."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import tty

import pytest
from pymavlink.dialects.v20 import common as M

from ammr.bridge.core import BridgeCore
from ammr.bridge.mavlink_io import (
    GroundLinkEndpoint,
    LinkAddress,
    MavlinkPump,
    SerialTransport,
    UdpTransport,
    load_signing_key,
    open_ground_link,
    parse_link_address,
)
from ammr.bridge.mavlink_link import GroundLink, passphrase_to_key
from ammr.errors import ConfigError, TransportError

pytestmark = pytest.mark.realtime     # wall-clock: one lane of a parallel run (tests/conftest.py)


class Peer:
    """A ground station's encoder/decoder."""

    def __init__(self) -> None:
        self.enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.dec = M.MAVLink(None)
        self.dec.robust_parsing = True

    def pack(self, msg) -> bytes:
        b = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        return b

    def heartbeat(self) -> bytes:
        return self.pack(self.enc.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def arm(self) -> bytes:
        return self.pack(self.enc.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))

    def decode(self, data: bytes) -> list:
        return self.dec.parse_buffer(data) or []


def test_addresses_parse_like_mavutil_and_bad_ones_name_the_string():
    assert parse_link_address("udpin:127.0.0.1:14550") == LinkAddress("udpin", "127.0.0.1", 14550)
    assert parse_link_address("udp:0.0.0.0:0") == LinkAddress("udpin", "0.0.0.0", 0)
    assert parse_link_address("udpout:localhost:14550") == LinkAddress("udpout", "localhost", 14550)
    assert parse_link_address("udpout:[::1]:14550") == LinkAddress("udpout", "::1", 14550)
    assert parse_link_address("serial:/dev/ttyUSB0:115200") == LinkAddress("serial", "/dev/ttyUSB0", 115200)
    assert parse_link_address("serial:/dev/ttyUSB0") == LinkAddress("serial", "/dev/ttyUSB0", 57600)
    for bad, why in (("tcp:1.2.3.4:5", "unknown kind 'tcp'"), ("udpin:14550", "needs HOST:PORT"),
                     ("udpout:host:0", "port"), ("udpin:h:99999", "port"), ("serial:", "needs a device"),
                     ("/dev/ttyUSB0", "expected")):
        with pytest.raises(ConfigError, match=why):
            parse_link_address(bad)
    with pytest.raises(TransportError, match="cannot open"):
        UdpTransport(parse_link_address("udpin:192.0.2.1:0"))     # not a local address


def test_udpin_answers_the_peer_it_heard_from(spec):
    core = BridgeCore(spec)
    link = GroundLink(core)
    tr = UdpTransport(parse_link_address("udpin:127.0.0.1:0"))
    pump = MavlinkPump(link, tr)
    port = tr.local_address[1]
    assert port != 0
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer = Peer()
    try:
        pump.step(0.0)                     # telemetry before any peer: nowhere to go, counted
        assert pump.tx_dropped >= 1 and pump.tx_packets == 0
        gcs.sendto(peer.heartbeat() + peer.arm(), ("127.0.0.1", port))
        deadline = time.monotonic() + 2.0
        while not core.enabled and time.monotonic() < deadline:
            pump.step(0.1)
            time.sleep(0.001)
        assert core.enabled and link.gcs_seen
        gcs.settimeout(1.0)
        got = []
        while not any(m.get_type() == "COMMAND_ACK" for m in got):
            data, addr = gcs.recvfrom(65535)
            assert addr == ("127.0.0.1", port)
            got += peer.decode(data)
        assert [m.result for m in got if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
        # A datagram of garbage is counted by the link, never raised.
        gcs.sendto(b"\xfd\xff\x00" + os.urandom(40), ("127.0.0.1", port))
        time.sleep(0.05)
        pump.step(0.2)
        assert link.counters().parse_errors + link.counters().unknown_messages >= 1
    finally:
        gcs.close()
        tr.close()


def test_udpout_sends_to_the_ground_station_and_hears_its_replies(spec):
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(1.0)
    ep = open_ground_link(BridgeCore(spec), f"udpout:127.0.0.1:{gcs.getsockname()[1]}")
    peer = Peer()
    try:
        ep.poll(0.0)                                        # first heartbeat goes out
        data, robot_addr = gcs.recvfrom(65535)
        assert any(m.get_type() == "HEARTBEAT" for m in peer.decode(data))
        gcs.sendto(peer.heartbeat(), robot_addr)            # answer to the robot's ephemeral port
        deadline = time.monotonic() + 2.0
        while not ep.link.gcs_seen and time.monotonic() < deadline:
            ep.poll(0.01)
            time.sleep(0.001)
        assert ep.link.gcs_seen
        assert ep.channels == () and ep.poll(0.02) == []    # an endpoint without CAN frames
        assert ep.next_wakeup_s() <= 0.02 + ep.rx_poll_s
    finally:
        ep.close()
        gcs.close()


def _pty_pair():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    return master, os.ttyname(slave), slave


def test_serial_radio_on_a_pty(spec):
    master, path, slave = _pty_pair()
    core = BridgeCore(spec)
    link = GroundLink(core)
    tr = SerialTransport(parse_link_address(f"serial:{path}:57600"))
    pump = MavlinkPump(link, tr)
    peer = Peer()
    try:
        data = peer.heartbeat() + peer.arm()
        for i in range(0, len(data), 7):                    # a radio delivers in odd pieces
            os.write(master, data[i:i + 7])
        deadline = time.monotonic() + 2.0
        while not core.enabled and time.monotonic() < deadline:
            pump.step(0.05)
            time.sleep(0.002)
        assert core.enabled
        os.set_blocking(master, False)
        got, deadline = [], time.monotonic() + 2.0
        while not any(m.get_type() == "COMMAND_ACK" for m in got) and time.monotonic() < deadline:
            try:
                got += peer.decode(os.read(master, 4096))
            except BlockingIOError:
                time.sleep(0.002)
        assert any(m.get_type() == "HEARTBEAT" and m.type == M.MAV_TYPE_GROUND_ROVER for m in got)
        assert any(m.get_type() == "COMMAND_ACK" and m.result == M.MAV_RESULT_ACCEPTED for m in got)
    finally:
        tr.close()
        os.close(master)
        os.close(slave)


class FlakySerial:
    """A pyserial stand-in whose port fails on demand and refuses to reopen while "unplugged"."""

    plugged = True
    opened = 0

    def __init__(self, port, baud, **kwargs) -> None:
        import serial

        if not FlakySerial.plugged:
            raise serial.SerialException(f"could not open port {port}")
        FlakySerial.opened += 1
        self.rx = bytearray()

    @property
    def in_waiting(self) -> int:
        self._check()
        return len(self.rx)

    def read(self, n):
        self._check()
        out, self.rx[:] = bytes(self.rx[:n]), self.rx[n:]
        return out

    def write(self, data):
        self._check()
        return len(data)

    def _check(self):
        import serial

        if not FlakySerial.plugged:
            raise serial.SerialException("device reports readiness to read but returned no data")

    def fileno(self):
        return -1

    def close(self):
        pass


def test_an_unplugged_radio_is_counted_and_reopened_with_backoff(caplog):
    FlakySerial.plugged, FlakySerial.opened = True, 0
    tr = SerialTransport(LinkAddress("serial", "/dev/fake", 57600), backoff_s=(0.5, 2.0), serial_factory=FlakySerial)
    assert tr.send(0.0, b"x") and FlakySerial.opened == 1
    FlakySerial.plugged = False
    with caplog.at_level(logging.WARNING):
        assert tr.recv(1.0) == [] and tr.errors == 1
    assert not tr.send(1.2, b"x") and tr.dropped == 1         # within the backoff: not even tried
    assert tr.recv(1.6) == [] and tr.errors == 2              # retried at 1.5, still unplugged; backoff 1 s
    FlakySerial.plugged = True
    assert tr.recv(2.0) == []                                 # next try at 2.6
    assert FlakySerial.opened == 1
    assert tr.send(2.7, b"x") and tr.reopens == 1 and FlakySerial.opened == 2
    assert "reopening" in caplog.text


def test_key_file_and_permission_warning(tmp_path, caplog):
    raw = tmp_path / "robot.key"
    raw.write_bytes(bytes(range(32)))
    raw.chmod(0o600)
    with caplog.at_level(logging.WARNING):
        assert load_signing_key(raw) == bytes(range(32))
    assert "readable by other users" not in caplog.text
    phrase = tmp_path / "phrase.txt"
    phrase.write_text("radiation-survey-2024\n")
    phrase.chmod(0o644)
    with caplog.at_level(logging.WARNING):
        assert load_signing_key(phrase) == passphrase_to_key("radiation-survey-2024")
    assert "readable by other users" in caplog.text
    with pytest.raises(ConfigError, match="cannot read the signing key"):
        load_signing_key(tmp_path / "missing.key")


def test_pump_thread_with_a_lock(spec):
    core = BridgeCore(spec)
    link = GroundLink(core)
    tr = UdpTransport(parse_link_address("udpin:127.0.0.1:0"))
    pump = MavlinkPump(link, tr)
    lock = threading.Lock()
    stop = threading.Event()
    t0 = time.monotonic()

    def call(fn):
        with lock:
            return fn()

    th = threading.Thread(target=pump.run, args=(lambda: time.monotonic() - t0, stop), kwargs={"call": call},
                          daemon=True)
    th.start()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer = Peer()
    try:
        gcs.sendto(peer.heartbeat() + peer.arm(), tr.local_address)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            with lock:
                if core.enabled:
                    break
            time.sleep(0.005)
        with lock:
            assert core.enabled
    finally:
        stop.set()
        th.join(2.0)
        gcs.close()
        tr.close()
    assert not th.is_alive()


def test_endpoint_rejects_a_bad_poll_interval(spec):
    link = GroundLink(BridgeCore(spec))
    tr = UdpTransport(parse_link_address("udpin:127.0.0.1:0"))
    try:
        with pytest.raises(ConfigError, match="rx_poll_s"):
            GroundLinkEndpoint(link, tr, rx_poll_s=0)
    finally:
        tr.close()
