"""A python-can bus over an AF_UNIX stream socket pair: a real file descriptor per end, so the
realtime runner's inline reception (select on the bus sockets in the loop thread) runs on a
kernel without AF_CAN. A frame is a 16-byte record: id (4 bytes, little-endian), dlc, data
padded to 11 bytes. (A stream, not datagrams: an AF_UNIX datagram queue holds only
net.unix.max_dgram_qlen = 10 frames, less than one burst of the plant.)"""

from __future__ import annotations

import errno
import select
import socket
import struct

import can

_HDR = struct.Struct("<IB")
_REC = 16


class DgramBus(can.BusABC):
    def __init__(self, sock: socket.socket, channel: str = "dgram", **kwargs) -> None:
        self.socket = sock
        self.channel = channel
        self.channel_info = f"dgram {channel}"
        self.fail_next_recv = False   # a test sets it: the next receive raises (an interface gone)
        self.pending = b""             # a partial record read from the stream
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        rec = (_HDR.pack(msg.arbitration_id, msg.dlc) + bytes(msg.data)).ljust(_REC, b"\0")
        self.socket.setblocking(True)    # a full buffer waits (a record is never half-written)
        try:
            self.socket.sendall(rec)
        except (BrokenPipeError, ConnectionResetError):
            pass    # the peer has gone: on CAN a frame nobody receives is not an error either
        finally:
            self.socket.setblocking(False)

    def _message(self, raw: bytes) -> can.Message:
        fid, dlc = _HDR.unpack_from(raw)
        return can.Message(arbitration_id=fid, data=raw[_HDR.size:_HDR.size + dlc], is_extended_id=False,
                           channel=self.channel)

    def read_records(self, limit: int) -> list[can.Message]:
        """Up to ``limit`` whole records already in the socket (non-blocking)."""
        try:
            data = self.socket.recv(_REC * limit - len(self.pending))
        except (BlockingIOError, ConnectionResetError):
            data = b""
        buf = self.pending + data
        n = len(buf) // _REC
        self.pending = buf[n * _REC:]
        return [self._message(buf[i * _REC:(i + 1) * _REC]) for i in range(n)]

    def _recv_internal(self, timeout: float | None):
        if self.fail_next_recv:
            self.fail_next_recv = False
            raise can.CanOperationError("the interface went away", errno.ENETDOWN)
        if not select.select([self.socket], [], [], timeout)[0]:
            return None, True
        got = self.read_records(1)
        return (got[0] if got else None), True

    def shutdown(self) -> None:
        self.socket.close()
        super().shutdown()


class DgramFastIO:
    """The runner's fast path for a DgramBus (the shape of :class:`ammr.runtime.canbus.SocketcanFastIO`)."""

    def __init__(self, bus: DgramBus) -> None:
        self.bus = bus
        self._sock = bus.socket
        self._sock.setblocking(False)

    short_by = 0   # a test sets it: send_many_packed takes that many frames fewer (a full queue mid-burst)
    bursts: list[int] = []

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)

    def pack(self, frame_id: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)

    def send_many_packed(self, msgs: list[can.Message]) -> int:
        n = max(0, len(msgs) - self.short_by)
        for m in msgs[:n]:
            self.bus.send(m)
        DgramFastIO.bursts.append(len(msgs))
        return n

    def drain(self, limit: int) -> list[can.Message]:
        if self.bus.fail_next_recv:
            self.bus.fail_next_recv = False
            raise can.CanOperationError("the interface went away", errno.ENETDOWN)
        return self.bus.read_records(limit)


def dgram_fast_io(bus: can.BusABC):
    return DgramFastIO(bus) if isinstance(bus, DgramBus) else None


def dgram_pair(channel: str = "dgram") -> tuple[DgramBus, DgramBus]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    a.setblocking(False)
    b.setblocking(False)
    return DgramBus(a, channel), DgramBus(b, channel)
