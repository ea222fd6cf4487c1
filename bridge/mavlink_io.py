"""Thin transports for the ground-station link, and the pump that feeds a :class:`GroundLink`.

Connection strings (mavutil/MAVProxy style):

- ``udpin:HOST:PORT``: listen on HOST:PORT (``udp:`` is the same, as in mavutil); telemetry goes
  to every peer heard from (the most recent ``max_peers``), so a ground station with
  ``udpout:ROBOT:PORT`` (or QGC's "UDP, target host") is answered. Port 0 binds a free port
  (``transport.local_address`` says which).
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port; replies arrive there (a ground
  station listening with ``udpin:0.0.0.0:14550``, QGC's default).
- ``serial:DEVICE[:BAUD]``: a telemetry radio (SiK, RFD900, ...) through pyserial, default 57600
  baud; an unplugged radio is closed, counted and reopened with backoff.

Nothing here raises for bad bytes or a failing socket once open: the pump counts and carries on.
The clock is the caller's: :meth:`MavlinkPump.step` takes ``t_s`` (the runner's time), so the
pump runs inside a runner's loop (:class:`GroundLinkEndpoint` is an Endpoint with no CAN
channels: the lockstep and realtime runners poll it like a board) or in a thread of its own
(:meth:`MavlinkPump.run`, with the lock or ``call`` that guards the core).
"""

from __future__ import annotations

import logging
import math
import select
import socket
import stat
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

from ammr.errors import ConfigError, TransportError
from ammr.protocol.frame import Frame

from ammr.bridge.mavlink_link import GroundLink, GroundLinkConfig, signing_key_from_bytes

__all__ = [
    "GroundLinkEndpoint",
    "LinkAddress",
    "MavlinkPump",
    "PumpCounters",
    "SerialTransport",
    "Transport",
    "UdpTransport",
    "load_signing_key",
    "open_ground_link",
    "open_transport",
    "parse_link_address",
]

log = logging.getLogger(__name__)

DEFAULT_BAUD = 57600
_UDP_MAX = 65535
_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE[:BAUD]"


# =============================================================================================
# Addresses

@dataclass(frozen=True, slots=True)
class LinkAddress:
    kind: str            # "udpin", "udpout", "serial"
    host: str = ""       # UDP host, or the serial device
    port: int = 0        # UDP port, or the baud rate

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_link_address(text: str) -> LinkAddress:
    """``udpin:HOST:PORT``, ``udp:HOST:PORT`` (= udpin), ``udpout:HOST:PORT``,
    ``serial:DEVICE[:BAUD]``; a ConfigError naming the string otherwise."""
    if not isinstance(text, str) or ":" not in text:
        raise ConfigError(f"MAVLink address {text!r}: expected {_FORMS}", field="mavlink", value=text)
    kind, rest = text.split(":", 1)
    kind = kind.lower()
    if kind in ("udp", "udpin", "udpout"):
        host, sep, port_s = rest.rpartition(":")
        if not sep or not host:
            raise ConfigError(f"MAVLink address {text!r}: {kind} needs HOST:PORT", field="mavlink", value=text)
        try:
            port = int(port_s)
        except ValueError:
            port = -1
        if not 0 <= port <= 65535 or (kind == "udpout" and port == 0):
            raise ConfigError(f"MAVLink address {text!r}: port {port_s!r} must be 0..65535 (udpout: 1..65535)",
                              field="mavlink", value=text)
        return LinkAddress("udpout" if kind == "udpout" else "udpin", host.strip("[]"), port)
    if kind == "serial":
        device, baud = rest, DEFAULT_BAUD
        head, sep, tail = rest.rpartition(":")
        if sep and tail.isdigit():
            device, baud = head, int(tail)
        if not device:
            raise ConfigError(f"MAVLink address {text!r}: serial needs a device", field="mavlink", value=text)
        if baud <= 0:
            raise ConfigError(f"MAVLink address {text!r}: baud rate must be > 0", field="mavlink", value=text)
        return LinkAddress("serial", device, baud)
    raise ConfigError(f"MAVLink address {text!r}: unknown kind {kind!r}; expected {_FORMS}", field="mavlink",
                      value=text)


# =============================================================================================
# Transports

class Transport(Protocol):
    """Bytes in and out, never blocking. ``recv(t_s)`` returns what has arrived (datagrams or
    serial reads); ``send(t_s, data)`` returns False if the bytes were dropped; ``fileno()``
    for select (-1 while closed); ``errors`` counts failures; ``close()``."""

    description: str
    errors: int
    datagrams: bool          # True: each recv() item is one datagram of whole packets (UDP)

    def recv(self, t_s: float) -> list[bytes]: ...

    def send(self, t_s: float, data: bytes) -> bool: ...

    def fileno(self) -> int: ...

    def close(self) -> None: ...


class UdpTransport:
    """A UDP socket, ``udpin`` (bound, answers its peers) or ``udpout`` (sends to one address)."""

    datagrams = True

    def __init__(self, address: LinkAddress, *, max_peers: int = 4) -> None:
        self.address = address
        self.max_peers = max_peers
        self.errors = 0
        self.rx_datagrams = 0
        self.tx_datagrams = 0
        self.dropped = 0               # packets with nowhere to go (udpin before any peer) or failed
        self.peers: OrderedDict[tuple[str, int], None] = OrderedDict()
        try:
            infos = socket.getaddrinfo(address.host, address.port, type=socket.SOCK_DGRAM)
            family, _, _, _, sockaddr = infos[0]
            self.sock = socket.socket(family, socket.SOCK_DGRAM)
            self.sock.setblocking(False)
            if address.kind == "udpin":
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.sock.bind(sockaddr)
                self.dest: tuple[str, int] | None = None
            else:
                self.dest = (str(sockaddr[0]), int(sockaddr[1]))
        except OSError as exc:
            raise TransportError(f"cannot open {address}: {exc.strerror or exc}", field="mavlink",
                                 value=str(address)) from None
        self.description = str(address)

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def recv(self, t_s: float) -> list[bytes]:
        out: list[bytes] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(_UDP_MAX)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # e.g. ECONNREFUSED from an ICMP "port unreachable" after a send: not fatal.
                self.errors += 1
                break
            self.rx_datagrams += 1
            if self.address.kind == "udpin":
                addr = addr[:2]
                self.peers.pop(addr, None)
                self.peers[addr] = None
                while len(self.peers) > self.max_peers:
                    self.peers.popitem(last=False)
            out.append(data)
        return out

    def send(self, t_s: float, data: bytes) -> bool:
        targets = [self.dest] if self.dest is not None else list(self.peers)
        if not targets:
            self.dropped += 1
            return False
        ok = True
        for addr in targets:
            try:
                self.sock.sendto(data, addr)
                self.tx_datagrams += 1
            except OSError:
                self.errors += 1
                self.dropped += 1
                ok = False
        return ok

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()


class SerialTransport:
    """A serial port (telemetry radio) through pyserial; reopened with backoff after a failure."""

    datagrams = False

    def __init__(self, address: LinkAddress, *, backoff_s: tuple[float, float] = (0.5, 5.0),
                 serial_factory: Callable[..., Any] | None = None) -> None:
        import serial  # pyserial

        self._serial_mod = serial
        self.address = address
        self.description = str(address)
        self.backoff_s = backoff_s
        self._factory = serial_factory or serial.Serial
        self.errors = 0
        self.reopens = 0
        self.dropped = 0
        self._retry_at = -math.inf
        self._backoff = backoff_s[0]
        self.port: Any = None
        try:
            self._open()
        except (OSError, serial.SerialException) as exc:
            raise TransportError(f"cannot open {address}: {exc}", field="mavlink", value=str(address)) from None

    def _open(self) -> None:
        self.port = self._factory(self.address.host, self.address.port, timeout=0, write_timeout=0)

    def _fail(self, t_s: float, exc: BaseException) -> None:
        self.errors += 1
        log.warning("%s failed (%s); reopening in %.1f s", self.description, exc, self._backoff)
        try:
            if self.port is not None:
                self.port.close()
        except Exception:  # noqa: BLE001 - closing a dead port
            pass
        self.port = None
        self._retry_at = t_s + self._backoff
        self._backoff = min(self._backoff * 2, self.backoff_s[1])

    def _ensure(self, t_s: float) -> bool:
        if self.port is not None:
            return True
        if t_s < self._retry_at:
            return False
        try:
            self._open()
        except (OSError, self._serial_mod.SerialException) as exc:
            self._fail(t_s, exc)
            return False
        self.reopens += 1
        self._backoff = self.backoff_s[0]
        log.info("%s reopened", self.description)
        return True

    def recv(self, t_s: float) -> list[bytes]:
        if not self._ensure(t_s):
            return []
        try:
            n = self.port.in_waiting
            data = self.port.read(n if n > 0 else 1)
        except (OSError, self._serial_mod.SerialException) as exc:
            self._fail(t_s, exc)
            return []
        return [bytes(data)] if data else []

    def send(self, t_s: float, data: bytes) -> bool:
        if not self._ensure(t_s):
            self.dropped += 1
            return False
        try:
            written = self.port.write(data)
        except self._serial_mod.SerialTimeoutException:
            self.dropped += 1            # the radio's buffer is full: drop, do not block the loop
            return False
        except (OSError, self._serial_mod.SerialException) as exc:
            self._fail(t_s, exc)
            self.dropped += 1
            return False
        if written is not None and written < len(data):
            self.dropped += 1
            return False
        return True

    def fileno(self) -> int:
        try:
            return self.port.fileno() if self.port is not None else -1
        except Exception:  # noqa: BLE001
            return -1

    def close(self) -> None:
        if self.port is not None:
            self.port.close()
            self.port = None


def open_transport(address: str | LinkAddress) -> UdpTransport | SerialTransport:
    addr = parse_link_address(address) if isinstance(address, str) else address
    if addr.kind == "serial":
        return SerialTransport(addr)
    return UdpTransport(addr)


def load_signing_key(path: str | Path) -> bytes:
    """Read a signing key file (format: :func:`~ammr.bridge.mavlink_link.signing_key_from_bytes`:
    32 raw bytes, 64 hex digits, or a one-word passphrase line hashed with SHA-256). Warns if
    others may read it."""
    p = Path(path)
    try:
        data = p.read_bytes()
        mode = p.stat().st_mode
    except OSError as exc:
        raise ConfigError(f"cannot read the signing key {p}: {exc.strerror or exc}", field="signing_key",
                          value=str(p)) from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("signing key %s is readable by other users (chmod 600 it)", p)
    return signing_key_from_bytes(data, source=str(p))


# =============================================================================================
# The pump

@dataclass(frozen=True, slots=True)
class PumpCounters:
    rx_chunks: int
    tx_packets: int
    tx_dropped: int
    transport_errors: int


class MavlinkPump:
    """Moves bytes between ``transport`` and ``link`` at the caller's times."""

    def __init__(self, link: GroundLink, transport: Transport) -> None:
        self.link = link
        self.transport = transport
        self.rx_chunks = 0
        self.tx_packets = 0
        self.tx_dropped = 0

    def step(self, t_s: float) -> float:
        """Read everything that has arrived, hand it to the link, send what the link has due.
        Returns the link's next wakeup."""
        datagram = getattr(self.transport, "datagrams", False)
        for data in self.transport.recv(t_s):
            self.rx_chunks += 1
            self.link.receive(t_s, data, datagram=datagram)
        if self.link.next_wakeup_s() <= t_s:
            for pkt in self.link.poll(t_s):
                if self.transport.send(t_s, pkt):
                    self.tx_packets += 1
                else:
                    self.tx_dropped += 1
        return self.link.next_wakeup_s()

    def counters(self) -> PumpCounters:
        return PumpCounters(self.rx_chunks, self.tx_packets, self.tx_dropped, self.transport.errors)

    def run(self, clock: Callable[[], float], stop: threading.Event, *,
            call: Callable[[Callable[[], Any]], Any] | None = None, max_wait_s: float = 0.1) -> None:
        """A loop for a thread of its own: wait until bytes arrive or the link has something due,
        then ``step(clock())`` -- through ``call(fn)`` if given (e.g. ``RealtimeRunner.call``, or
        a function taking a lock), so the core is only touched where it may be."""
        run = call if call is not None else (lambda fn: fn())
        wake = -math.inf
        while not stop.is_set():
            now = clock()
            timeout = min(max_wait_s, max(0.0, wake - now))
            fd = self.transport.fileno()
            if timeout > 0:
                if fd >= 0:
                    try:
                        select.select([fd], [], [], timeout)
                    except (OSError, ValueError):
                        stop.wait(timeout)
                else:
                    stop.wait(timeout)
            if stop.is_set():
                break
            wake = run(lambda: self.step(clock()))


class GroundLinkEndpoint:
    """The pump as a runner :class:`~ammr.protocol.frame.Endpoint` with no CAN channels: the
    runner's loop thread (which owns the core) polls it at the link's wakeups and at least every
    ``rx_poll_s`` to read the transport (the command latency is at most that)."""

    channels: tuple[str, ...] = ()

    def __init__(self, link: GroundLink, transport: Transport, *, rx_poll_s: float = 0.005,
                 name: str = "mavlink") -> None:
        if not (math.isfinite(rx_poll_s) and rx_poll_s > 0):
            raise ConfigError(f"rx_poll_s = {rx_poll_s!r}: must be > 0", field="rx_poll_s", value=rx_poll_s)
        self.name = name
        self.link = link
        self.transport = transport
        self.pump = MavlinkPump(link, transport)
        self.rx_poll_s = rx_poll_s
        self._last = -math.inf

    def on_frame(self, frame: Frame) -> None:
        pass

    def next_wakeup_s(self) -> float:
        return min(self.link.next_wakeup_s(), self._last + self.rx_poll_s)

    def poll(self, t_s: float) -> list[Frame]:
        self._last = t_s
        self.pump.step(t_s)
        return []

    def close(self) -> None:
        self.transport.close()


def open_ground_link(core: Any, address: str | LinkAddress, *, key_file: str | Path | None = None,
                     config: GroundLinkConfig | None = None, t0_s: float = 0.0, unix_time_s: float | None = None,
                     rx_poll_s: float = 0.005) -> GroundLinkEndpoint:
    """Transport + GroundLink + endpoint in one call, for the bridge runtime:
    ``runner.add(open_ground_link(core, "udpin:0.0.0.0:14550", key_file=..., t0_s=runner.t_s))``.
    With a key file, ``unix_time_s`` defaults to the wall clock now (signing timestamps)."""
    cfg = config if config is not None else GroundLinkConfig.from_spec(core.spec)
    if key_file is not None:
        cfg = replace(cfg, signing_key=load_signing_key(key_file))
        if unix_time_s is None:
            unix_time_s = time.time()
    link = GroundLink(core, cfg, t0_s=t0_s, unix_time_s=unix_time_s)
    return GroundLinkEndpoint(link, open_transport(address), rx_poll_s=rx_poll_s)

