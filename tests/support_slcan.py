"""An emulated USB-CAN adapter for the tests: a pseudo-terminal that speaks slcan (Lawicel).

:class:`PtyAdapter` owns a pty pair. Its *slave* end is the adapter's serial port as the host
sees it, published under a stable symlink (``<dir>/ttyCAN-<n>``, the way udev publishes
``/dev/serial/by-id/...``); the host opens that path with python-can's ``slcan`` interface.
Its *master* end is the adapter's firmware: :class:`SlcanDeviceBus`, a python-can bus, so the
plant's realtime runner uses it as its bus and its reader thread is the thread that reads the
ASCII protocol:

- commands from the host, each answered as a Lawicel adapter does: ``S0``-``S8`` / ``s..``
  (bitrate, ``\\r``), ``O`` / ``L`` (open / listen only, ``\\r``), ``C`` (close, ``\\r``), ``V``
  (``V1013\\r``), ``v`` (``v1013\\r``), ``N`` (``NAMMR\\r``), ``F`` (``F00\\r``); anything else,
  and a frame while the channel is closed, gets ``\\a`` (error);
- ``tIIILDD..`` / ``TIIIIIIIILDD..`` (and ``r``/``R``) from the host become received frames
  (``z\\r`` / ``Z\\r`` acknowledges them, as Lawicel's CANUSB does);
- frames the plant sends are written back as ``tIIILDD..\\r`` -- only while the host has the
  channel open, and dropped (counted) if the host does not read fast enough (a full pty buffer:
  the adapter's own buffer overflowing), so the plant never blocks on the host.

``unplug()`` closes both ends and removes the symlink: the host's next read fails (the pty
hangs up) and the plant's bus raises until ``plug()`` makes a new pty (a new ``/dev/pts/N``, a
new symlink ``ttyCAN-<n+1>``): a replugged adapter under a new name. ``close()`` ends it all.
"""

from __future__ import annotations

import errno
import os
import re
import select
import threading
import time
import tty
from collections import deque
from pathlib import Path
from typing import Any

import can

from ammr.errors import TransportError

__all__ = ["PtyAdapter", "SlcanDeviceBus"]

_BITRATES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000, "S5": 250_000,
             "S6": 500_000, "S7": 750_000, "S8": 1_000_000}
_STD = re.compile(r"^t([0-9A-Fa-f]{3})([0-8])([0-9A-Fa-f]*)$")
_EXT = re.compile(r"^T([0-9A-Fa-f]{8})([0-8])([0-9A-Fa-f]*)$")
_RTR = re.compile(r"^(r)([0-9A-Fa-f]{3})([0-8])$|^(R)([0-9A-Fa-f]{8})([0-8])$")


class Unplugged(OSError):
    def __init__(self) -> None:
        super().__init__(errno.ENODEV, "adapter unplugged (test)")


class PtyAdapter:
    """See the module docstring. ``directory``: where the ``ttyCAN-<n>`` symlinks go."""

    def __init__(self, directory: Path | str, *, ack: bool = True) -> None:
        self.directory = Path(directory)
        self.ack = ack
        self.lock = threading.Lock()      # guards the fds against unplug while a bus uses them
        self.generation = 0
        self.master: int | None = None
        self.slave: int | None = None
        self.path: Path | None = None      # the symlink (what the host opens)
        self.pts: str | None = None        # the /dev/pts/N it points to
        self.commands: list[str] = []      # every non-frame command the host sent, in order
        self.open = False                  # the host has the CAN channel open ("O")
        self.bitrate: int | None = None
        self.host_frames = 0               # frames the host sent
        self.device_frames = 0             # frames written to the host
        self.dropped = 0                   # frames not written: channel closed or buffer full
        self.errors_sent = 0
        self.buses: list[SlcanDeviceBus] = []
        self.plug()

    @property
    def glob(self) -> str:
        """A channel pattern that finds the adapter under whichever name it has now."""
        return str(self.directory / "ttyCAN-*")

    def plug(self) -> Path:
        with self.lock:
            if self.master is not None:
                raise RuntimeError("already plugged")
            master, slave = os.openpty()
            tty.setraw(slave)              # no echo, no line editing until the host configures it
            os.set_blocking(master, False)
            self.generation += 1
            self.master, self.slave = master, slave
            self.pts = os.ttyname(slave)
            self.path = self.directory / f"ttyCAN-{self.generation}"
            self.path.symlink_to(self.pts)
            self.open = False
            return self.path

    def unplug(self) -> None:
        with self.lock:
            if self.master is None:
                return
            for fd in (self.master, self.slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self.master = self.slave = None
            self.open = False
            if self.path is not None:
                try:
                    self.path.unlink()
                except FileNotFoundError:
                    pass

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def close(self) -> None:
        for bus in list(self.buses):
            bus.shutdown()
        self.unplug()

    def device_bus(self) -> "SlcanDeviceBus":
        """The adapter's side as a python-can bus (a factory for the plant's runner: raises while
        unplugged, like opening a device that is not there)."""
        with self.lock:
            if self.master is None:
                raise TransportError("the emulated adapter is unplugged", field="channel", value=str(self.path))
            gen = self.generation
        bus = SlcanDeviceBus(self, gen)
        self.buses = [b for b in self.buses if not b._closed] + [bus]
        return bus

    # -- fd access under the lock, checked against unplug/replug ------------------------------------
    def _fd(self, gen: int) -> int:
        if self.master is None or self.generation != gen:
            raise Unplugged()
        return self.master

    def read(self, gen: int) -> bytes:
        with self.lock:
            fd = self._fd(gen)
            try:
                return os.read(fd, 65536)
            except BlockingIOError:
                return b""
            except OSError as exc:
                if exc.errno == errno.EIO:     # no slave open at the moment: nothing to read
                    return b""
                raise

    def write(self, gen: int, data: bytes) -> bool:
        """Write all of ``data`` or nothing useful: False (and counted) if the host's buffer is full."""
        deadline = time.monotonic() + 0.005
        view = memoryview(data)
        while view:
            with self.lock:
                fd = self._fd(gen)
                try:
                    n = os.write(fd, view)
                except BlockingIOError:
                    n = 0
            view = view[n:]
            if view:
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.0002)
        return True


class SlcanDeviceBus(can.BusABC):
    """The adapter's firmware as a python-can bus (see the module docstring)."""

    def __init__(self, adapter: PtyAdapter, generation: int, **kwargs: Any) -> None:
        self.adapter = adapter
        self.gen = generation
        self._buf = bytearray()
        self._rx: deque[can.Message] = deque()
        self._closed = False
        self.channel_info = f"emulated slcan adapter on {adapter.pts}"
        super().__init__(channel=str(adapter.path), **kwargs)

    # -- host -> adapter ----------------------------------------------------------------------------
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        ad = self.adapter
        while True:
            if self._rx:
                return self._rx.popleft(), False
            try:
                fd = ad._fd(self.gen)
                remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
                r, _, _ = select.select([fd], [], [], remaining if remaining is None else min(remaining, 0.05))
                data = ad.read(self.gen) if r else b""
            except (OSError, ValueError) as exc:   # closed under us (unplugged): a bus failure
                raise can.CanOperationError(f"emulated adapter: {exc}") from None
            if data:
                self._feed(data)
                continue
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def _feed(self, data: bytes) -> None:
        buf = self._buf
        buf.extend(data)
        while True:
            i = buf.find(b"\r")
            if i < 0:
                if len(buf) > 4096:
                    buf.clear()
                return
            line = buf[:i].decode("ascii", "replace")
            del buf[: i + 1]
            self._line(line)

    def _reply(self, text: str) -> None:
        try:
            self.adapter.write(self.gen, text.encode("ascii"))
        except OSError:
            pass

    def _line(self, line: str) -> None:
        ad = self.adapter
        if not line:
            return
        c = line[0]
        if c in "tTrR":
            if not ad.open:
                ad.errors_sent += 1
                self._reply("\a")
                return
            m = _STD.match(line) or _EXT.match(line)
            if m is not None:
                arb, dlc, hexdata = int(m.group(1), 16), int(m.group(2)), m.group(3)
                if len(hexdata) != 2 * dlc:
                    ad.errors_sent += 1
                    self._reply("\a")
                    return
                self._rx.append(can.Message(arbitration_id=arb, data=bytes.fromhex(hexdata), is_extended_id=c == "T",
                                            timestamp=time.time(), is_rx=True))
            elif (r := _RTR.match(line)) is not None:
                ext = r.group(4) == "R"
                arb = int(r.group(5) if ext else r.group(2), 16)
                dlc = int(r.group(6) if ext else r.group(3))
                self._rx.append(can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=True, dlc=dlc,
                                            timestamp=time.time(), is_rx=True))
            else:
                ad.errors_sent += 1
                self._reply("\a")
                return
            ad.host_frames += 1
            if ad.ack:
                self._reply("Z\r" if c in "TR" else "z\r")
            return
        ad.commands.append(line)
        if line in _BITRATES:
            ad.bitrate = _BITRATES[line]
            self._reply("\r")
        elif c == "s" and len(line) == 5:
            self._reply("\r")
        elif line in ("O", "L"):
            ad.open = True
            self._reply("\r")
        elif line == "C":
            ad.open = False
            self._reply("\r")
        elif line == "V":
            self._reply("V1013\r")
        elif line == "v":
            self._reply("v1013\r")
        elif line == "N":
            self._reply("NAMMR\r")
        elif line == "F":
            self._reply("F00\r")
        else:
            ad.errors_sent += 1
            self._reply("\a")

    # -- adapter -> host -----------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed:
            raise can.CanOperationError("bus is shut down")
        ad = self.adapter
        if not ad.open:
            ad.dropped += 1     # the host has not opened the channel: a real adapter stays silent
            return
        if msg.is_extended_id:
            line = f"T{msg.arbitration_id:08X}{msg.dlc:d}{bytes(msg.data).hex().upper()}\r"
        else:
            line = f"t{msg.arbitration_id:03X}{msg.dlc:d}{bytes(msg.data).hex().upper()}\r"
        try:
            ok = ad.write(self.gen, line.encode("ascii"))
        except OSError as exc:
            raise can.CanOperationError(f"emulated adapter: {exc}") from None
        if ok:
            ad.device_frames += 1
        else:
            ad.dropped += 1

    def shutdown(self) -> None:
        self._closed = True
        super().shutdown()
