"""Opening python-can buses from configuration, and a python-can-remote server on loopback.

This is the only place that turns user configuration into :class:`can.BusABC` objects, so the
plant, the bridge and the tools honour python-can's conventions the same way:

- :func:`resolve_bus_config` follows :func:`can.util.load_config`: explicit values first, then
  ``can.rc``, the ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG``
  environment, then python-can's config file (``~/can.conf``, ``/etc/can.conf``, ``~/.can``,
  ``~/.canrc``, or the file given), section ``context`` (default ``[default]``). An unknown
  interface is a :class:`~ammr.errors.ConfigError` naming it and listing the available ones.
- :func:`open_bus` opens the resolved configuration (and no other source: the config is already
  resolved); any failure is a :class:`~ammr.errors.TransportError` carrying the cause.
- :func:`bus_factory` gives a zero-argument callable for the realtime runner, which calls it
  again to reopen a bus that failed.
- :func:`serve_remote` starts a python-can-remote server on a ``virtual`` bus, bound to
  loopback unless ``allow_public`` is set; several processes then share one bus with
  ``can.Bus(interface="remote", channel=server.url)``. Processes in the server's own process
  can join the virtual channel directly (``server.virtual_config``).
"""

from __future__ import annotations

import errno
import functools
import ipaddress
import itertools
import logging
import os
import socket
import struct
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import can

from ammr.errors import ConfigError, TransportError

__all__ = [
    "BusConfig",
    "available_interfaces",
    "resolve_bus_config",
    "open_bus",
    "bus_factory",
    "close_bus",
    "echo_mode",
    "EchoFilter",
    "is_loopback_host",
    "RemoteServerHandle",
    "serve_remote",
]

log = logging.getLogger(__name__)


def available_interfaces() -> list[str]:
    """The interface names python-can knows in this environment (built-in and plug-ins)."""
    from can.interfaces import VALID_INTERFACES

    return sorted(VALID_INTERFACES)


@dataclass(frozen=True, slots=True)
class BusConfig:
    """A resolved python-can bus configuration: ``interface``, ``channel``, ``bitrate`` and any
    further keyword arguments for the interface (``options``)."""

    interface: str
    channel: Any = None
    bitrate: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus(ignore_config=True, **kwargs)``."""
        kw: dict[str, Any] = dict(self.options)
        kw["interface"] = self.interface
        if self.channel is not None:
            kw["channel"] = self.channel
        if self.bitrate is not None:
            kw["bitrate"] = self.bitrate
        return kw

    def describe(self) -> str:
        """``interface:channel`` (and the bitrate), for messages and the live status."""
        text = f"{self.interface}:{self.channel}" if self.channel is not None else self.interface
        if self.bitrate:
            text += f" @ {self.bitrate // 1000} kbit/s" if self.bitrate % 1000 == 0 else f" @ {self.bitrate} bit/s"
        return text

    def with_channel(self, channel: Any) -> "BusConfig":
        return BusConfig(self.interface, channel, self.bitrate, self.options)


def resolve_bus_config(interface: str | None = None, channel: Any = None, bitrate: int | None = None, *,
                       config_file: str | os.PathLike[str] | None = None, context: str | None = None,
                       **options: Any) -> BusConfig:
    """Resolve a bus configuration the way ``can.Bus()`` does (see the module docstring).

    Values given here win; ``None`` means "not given" (so the environment or the config file
    may supply it). Raises :class:`~ammr.errors.ConfigError` for an unknown interface (listing
    the available ones), a missing config file, or no interface from any source.
    """
    given: dict[str, Any] = {k: v for k, v in options.items() if v is not None}
    if interface is not None:
        given["interface"] = interface
    if channel is not None:
        given["channel"] = channel
    if bitrate is not None:
        if isinstance(bitrate, bool) or not isinstance(bitrate, int) or bitrate <= 0:
            raise ConfigError(f"bitrate {bitrate!r} must be a positive integer (bit/s)", field="bitrate",
                              value=bitrate)
        given["bitrate"] = bitrate
    if config_file is not None and not os.path.isfile(os.path.expanduser(os.fspath(config_file))):
        raise ConfigError(f"python-can config file {os.fspath(config_file)} does not exist", field="config_file",
                          value=os.fspath(config_file))
    try:
        cfg = dict(can.util.load_config(path=config_file, config=given, context=context))
    except can.CanInterfaceNotImplementedError:
        bad = _raw_interface(given, config_file, context)
        if not bad:
            raise ConfigError("no CAN interface given (an --interface option, CAN_INTERFACE or a python-can config "
                              f"file); available: {', '.join(available_interfaces())}", field="interface",
                              value=None) from None
        raise ConfigError(f"unknown CAN interface {bad!r}; available: {', '.join(available_interfaces())}",
                          field="interface", value=bad) from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"invalid python-can configuration: {exc}", field="can_config", value=given) from None
    iface = cfg.pop("interface", None)
    if not iface:
        raise ConfigError("no CAN interface given (an --interface option, CAN_INTERFACE or a python-can config file); "
                          f"available: {', '.join(available_interfaces())}", field="interface", value=None)
    ch = cfg.pop("channel", None)
    br = cfg.pop("bitrate", None)
    return BusConfig(str(iface), ch, int(br) if br is not None else None, cfg)


def _raw_interface(given: Mapping[str, Any], config_file: Any, context: str | None) -> Any:
    # Which interface name was unknown: the given one, else the one from the environment or file.
    if "interface" in given:
        return given["interface"]
    env = os.environ.get("CAN_INTERFACE")
    if env:
        return env
    try:
        cfg = can.util.load_file_config(config_file, context)
        return cfg.get("interface") or cfg.get("bustype")
    except Exception:  # pragma: no cover - only for the message
        return None


def open_bus(config: BusConfig) -> can.BusABC:
    """Open ``config`` (already resolved: no other configuration source is read).

    Raises :class:`~ammr.errors.TransportError` with the cause when the bus does not open
    (no such device, server not reachable, driver missing, ...).
    """
    try:
        return can.Bus(ignore_config=True, **config.kwargs())
    except Exception as exc:
        raise TransportError(f"cannot open CAN bus {config.describe()}: {type(exc).__name__}: {exc}"
                             f"{_socketcan_hint(config, exc)}", field="channel", value=config.channel) from exc


def _socketcan_hint(config: BusConfig, exc: BaseException) -> str:
    """What to do about the two SocketCAN failures a newcomer meets first."""
    import errno

    if config.interface != "socketcan" or not isinstance(exc, OSError):
        return ""
    if exc.errno == errno.EAFNOSUPPORT:
        return (" -- this kernel has no AF_CAN sockets (a container, WSL, a VM without the can modules): "
                "run it inside the project's kernel, `ammr kernel run -- ammr ...` (README: SocketCAN on any machine)")
    if exc.errno == errno.ENODEV:
        return (f" -- the kernel has no interface {config.channel!r}: a virtual one is "
                f"`ip link add dev {config.channel} type vcan && ip link set up {config.channel}`")
    return ""


def bus_factory(config: BusConfig, opener: Callable[[BusConfig], can.BusABC] | None = None) -> Callable[[], can.BusABC]:
    """A callable that opens ``config`` anew each time (the realtime runner reopens with it),
    with ``opener`` (default :func:`open_bus`; the bridge passes its transports' opener)."""
    open_config = opener or open_bus

    def open_() -> can.BusABC:
        return open_config(config)

    open_.config = config  # type: ignore[attr-defined]
    open_.__qualname__ = f"{getattr(open_config, '__name__', 'open')}({config.describe()})"
    return open_


def close_bus(bus: can.BusABC, timeout_s: float = 2.0) -> bool:
    """Shut ``bus`` down without letting a broken transport hang or raise.

    python-can-remote's ``shutdown`` waits for the server's close handshake and can raise when
    the connection is already gone; this runs ``shutdown`` in a helper thread, logs a failure
    and gives up after ``timeout_s``. Returns True if it finished cleanly.
    """
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            bus.shutdown()
            outcome.append(None)
        except BaseException as exc:  # noqa: BLE001 - a failing close is logged, never raised
            outcome.append(exc)

    t = threading.Thread(target=run, name="ammr-bus-close", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        log.warning("closing CAN bus %s did not finish within %.1f s", _bus_name(bus), timeout_s)
        return False
    if outcome and outcome[0] is not None:
        log.debug("closing CAN bus %s: %r", _bus_name(bus), outcome[0])
        # It is as closed as it will get: keep BusABC.__del__ from trying (and failing) again.
        try:
            bus._is_shutdown = True
        except AttributeError:  # pragma: no cover
            pass
        return False
    return True


# -- own frames coming back ------------------------------------------------------------------

def echo_mode(bus: can.BusABC, options: Mapping[str, Any] | None = None) -> str:
    """How ``bus`` hands this process's own sent frames back to its ``recv``. ``options``: the
    keyword arguments it was opened with, where the bus object does not keep them (remote).

    - ``"none"``: never. socketcan with ``receive_own_messages`` off (python-can's default:
      ``CAN_RAW_RECV_OWN_MSGS`` = 0; read back from the socket), virtual with it off, slcan
      (an adapter does not echo what it transmits), remote with it off.
    - ``"is_rx"``: echoes come back with ``Message.is_rx`` False and nothing else does:
      python-can's virtual bus with ``receive_own_messages``.
    - ``"match_local"``: socketcan with ``CAN_RAW_RECV_OWN_MSGS``. python-can derives ``is_rx``
      from ``MSG_DONTROUTE``, which the kernel sets on *every* frame created on this host
      (another process, ``cansend``, a BCM socket), so ``is_rx`` False only says "local": among
      those, a match against what this bus sent finds the echoes (``is_rx`` True -- another
      host -- is never ours).
    - ``"match"``: python-can-remote with ``receive_own_messages``: the protocol does not carry
      ``is_rx`` at all, so every frame is matched against what this bus sent.
    """
    kind = type(bus).__name__
    if kind == "SocketcanBus":
        sock = getattr(bus, "socket", None)
        try:
            from can.interfaces.socketcan import constants

            own = sock.getsockopt(constants.SOL_CAN_RAW, constants.CAN_RAW_RECV_OWN_MSGS) if sock else 0
        except (OSError, AttributeError, ImportError):  # pragma: no cover - no such option: assume the default
            own = 0
        return "match_local" if own else "none"
    own = getattr(bus, "receive_own_messages", None)
    if own is None:
        own = str((options or {}).get("receive_own_messages", "")).strip().lower() in ("1", "true", "yes", "on")
    if not own:
        return "none"
    return "is_rx" if kind == "VirtualBus" else "match"


#: struct can_frame for a standard-ID data frame of up to 8 bytes: can_id, len, __pad, __res0,
#: len8_dlc, data[8] (python-can's layout). python-can's build_can_frame finds the length code by
#: scanning the CAN FD DLC table with a generator per frame: a few microseconds per frame.
_CLASSIC_FRAME = struct.Struct("=IBBBB8s")


def pack_classic_frame(frame_id: int, data: bytes) -> bytes:
    """A standard-ID data frame of at most 8 bytes as ``struct can_frame`` (raw and BCM sockets)."""
    n = len(data)
    return _CLASSIC_FRAME.pack(frame_id, n, 0, 0, n, data)


class SocketcanFastIO:
    """One system call per frame on a python-can socketcan bus, where ``send``/``recv`` take three.

    python-can's ``SocketcanBus.send`` reads the clock and ``select``s for writability before
    each ``send``; ``recv`` reads the clock and ``select``s before each ``recvmsg`` (and reads the
    clock again when nothing came). A clock read is a system call where there is no vDSO (a
    user-mode kernel: ~30-60 us each), so a plant sending 1,200 frames/s spent most of its CPU
    there. This uses python-can's own frame packing and parsing (``build_can_frame``,
    ``capture_message``) and only drops the per-frame clock and ``select``:

    - ``send(msg)``: one ``send`` on the raw socket. The kernel does not block a CAN raw socket
      whose queue is full, it returns ENOBUFS: that is raised (``can.CanOperationError``), as
      python-can raises it after its own zero-timeout wait.
    - ``drain(limit)``: the frames already queued on the socket (it is non-blocking): up to 64 in
      one ``recvmmsg(MSG_DONTWAIT)`` where libc has it (:class:`_RecvMmsg`), as light
      :class:`RxFrame` records (no ``can.Message``, no timestamp: the runner stamps a burst with its
      own clock); else one ``recvmsg`` each through python-can's ``capture_message`` until EAGAIN.
      Why: a burst of the boards' frames (the arm's six joint states, the joint set) was six or
      seven system calls and one more for the EAGAIN; in a user-mode kernel each is a ptrace round
      trip (~45 us measured), which is most of what a frame costs there.
    """

    __slots__ = ("bus", "_sock", "_build", "_capture", "_mmsg", "_rmmsg")

    def __init__(self, bus: can.BusABC) -> None:
        from can.interfaces.socketcan import socketcan as sc

        self.bus = bus
        self._sock = bus.socket
        self._sock.setblocking(False)   # python-can selects before every recvmsg/send: still correct
        self._build = sc.build_can_frame
        self._capture = sc.capture_message
        # Its own buffers: two runners in one process (plant and bridge) send from two threads, and
        # ctypes lets go of the GIL around each call, so a shared buffer mixes their frames.
        self._mmsg = _SendMmsg.new()
        self._rmmsg = _RecvMmsg.new(timestamps=True)   # the kernel's receive time of each frame

    def send_many_packed(self, frames: list[bytes]) -> int:
        """Send the packed ``frames`` (:meth:`pack`) in order with one ``sendmmsg`` where libc has it; returns how many went.

        Fewer than ``len(frames)`` means the next one failed: the caller sends it (and the rest) one
        by one, which raises for it as :meth:`send` does. Why by hand: Python's socket module has
        no ``sendmmsg``; a board's tick sends a burst (the joint set is 7 frames), and one system
        call per burst instead of per frame is what a user-mode kernel (a ptrace stop per call)
        needs to keep up with the bus.
        """
        mm = self._mmsg
        if mm is None or len(frames) < 2:
            for f in frames:
                self.send_packed(f)
            return len(frames)
        return mm.send(self._sock.fileno(), frames)

    def send(self, msg: can.Message) -> None:
        self.send_packed(self._build(msg))

    def pack(self, frame_id: int, data: bytes) -> bytes:
        """A standard-ID data frame as ``struct can_frame`` (python-can's layout, without its DLC scan)."""
        if len(data) > 8 or frame_id > 0x7FF:
            return self._build(can.Message(arbitration_id=frame_id, data=data, is_extended_id=frame_id > 0x7FF))
        return pack_classic_frame(frame_id, data)

    def send_packed(self, frame: bytes) -> None:
        try:
            self._sock.send(frame)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", exc.errno) from exc

    def drain(self, limit: int) -> list[Any]:
        rm = self._rmmsg
        if rm is not None:
            return rm.recv(self._sock.fileno(), limit)
        out: list[Any] = []
        capture, sock, channel = self._capture, self._sock, self.bus.channel
        for _ in range(limit):
            try:
                msg = capture(sock, False)
            except can.CanOperationError as exc:
                if exc.error_code in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                raise
            if msg is None:
                break
            msg.channel = channel
            out.append(msg)
        return out


@functools.cache
def _mmsg_types() -> tuple[type, type, type]:
    """ctypes' ``struct iovec``, ``struct msghdr`` and ``struct mmsghdr`` (sendmmsg/recvmmsg);
    the types are shared, every user keeps its own buffers."""
    import ctypes

    class IoVec(ctypes.Structure):
        _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]

    class MsgHdr(ctypes.Structure):
        _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                    ("msg_iov", ctypes.POINTER(IoVec)), ("msg_iovlen", ctypes.c_size_t),
                    ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                    ("msg_flags", ctypes.c_int)]

    class MMsgHdr(ctypes.Structure):
        _fields_ = [("msg_hdr", MsgHdr), ("msg_len", ctypes.c_uint)]

    return IoVec, MsgHdr, MMsgHdr


def _mmsg_slots(count: int, slot: int) -> tuple[Any, Any, Any]:
    """``count`` message headers, each with one iovec over its own ``slot`` bytes of one buffer
    (``iov_len`` = the slot; a sender sets it per frame): ``(buffer, iovecs, headers)``."""
    import ctypes

    IoVec, _, MMsgHdr = _mmsg_types()
    buf = ctypes.create_string_buffer(slot * count)
    iov = (IoVec * count)()
    hdr = (MMsgHdr * count)()
    base = ctypes.addressof(buf)
    for i in range(count):
        iov[i].iov_base = base + i * slot
        iov[i].iov_len = slot
        hdr[i].msg_hdr.msg_iov = ctypes.pointer(iov[i])
        hdr[i].msg_hdr.msg_iovlen = 1
    return buf, iov, hdr


class _SendMmsg:
    """``sendmmsg(2)`` through ctypes, with preallocated message headers (see :meth:`SocketcanFastIO.send_many_packed`)."""

    MAX = 64
    _libc_has_it: bool | None = None

    def __init__(self) -> None:
        import ctypes

        _, _, MMsgHdr = _mmsg_types()

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.sendmmsg
        fn.argtypes = (ctypes.c_int, ctypes.POINTER(MMsgHdr), ctypes.c_uint, ctypes.c_int)
        fn.restype = ctypes.c_int
        self._fn = fn
        self._ctypes = ctypes
        self._slot = 72   # CANFD_MTU: room for a CAN FD frame too
        self._buf, self._iov, self._hdr = _mmsg_slots(self.MAX, self._slot)

    @classmethod
    def new(cls) -> "_SendMmsg | None":
        """A sender with buffers of its own (one per socket: see :class:`SocketcanFastIO`), or None
        where libc has no ``sendmmsg`` (then one send per frame)."""
        if cls._libc_has_it is False:
            return None
        try:
            made = cls()
        except (OSError, AttributeError):
            cls._libc_has_it = False
            return None
        cls._libc_has_it = True
        return made

    def send(self, fd: int, frames: list[bytes]) -> int:
        """Send ``frames`` (packed CAN frames) on ``fd``; returns how many the kernel took (0 on an error)."""
        ct, done = self._ctypes, 0
        base = ct.addressof(self._buf)
        while done < len(frames):
            chunk = frames[done:done + self.MAX]
            for i, data in enumerate(chunk):
                ct.memmove(base + i * self._slot, data, len(data))
                self._iov[i].iov_len = len(data)
            n = self._fn(fd, self._hdr, len(chunk), 0)
            if n <= 0:
                return done
            done += n
            if n < len(chunk):
                return done
        return done


class RxFrame:
    """A received frame, as light as the runner needs it (the attributes of ``can.Message`` that
    :meth:`RealtimeRunner._accept <ammr.runtime.realtime.RealtimeRunner>` and
    :class:`EchoFilter` read): ``is_rx`` is python-can's (False when the kernel set MSG_DONTROUTE,
    i.e. the frame was created on this host)."""

    __slots__ = ("arbitration_id", "data", "is_rx", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
                 "timestamp")

    def __init__(self, can_id: int, data: bytes, is_rx: bool, is_fd: bool, timestamp: float | None = None) -> None:
        self.timestamp = timestamp     # the kernel's receive time (CLOCK_REALTIME, s), if asked for
        self.arbitration_id = can_id & 0x1FFFFFFF if can_id & 0x80000000 else can_id & 0x7FF
        self.data = data
        self.is_rx = is_rx
        self.is_extended_id = bool(can_id & 0x80000000)     # CAN_EFF_FLAG
        self.is_remote_frame = bool(can_id & 0x40000000)    # CAN_RTR_FLAG
        self.is_error_frame = bool(can_id & 0x20000000)     # CAN_ERR_FLAG
        self.is_fd = is_fd


class _RecvMmsg:
    """``recvmmsg(2)`` with ``MSG_DONTWAIT`` through ctypes, preallocated headers and frame buffers
    (see :meth:`SocketcanFastIO.drain`). Without ``timestamps`` there is no control buffer: the
    kernel's receive timestamp (python-can asks for SO_TIMESTAMPNS) is dropped (MSG_CTRUNC) and the
    runner stamps a burst with its clock; with it, each :class:`RxFrame` carries the kernel's
    receive time (``timestamp``, CLOCK_REALTIME seconds; None if the socket does not send one)."""

    MAX = 64
    _SLOT = 72   # CANFD_MTU
    _libc_has_it: bool | None = None
    _HEAD = struct.Struct("=IB")

    def __init__(self, timestamps: bool = False) -> None:
        import ctypes

        _, MsgHdr, MMsgHdr = _mmsg_types()

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.recvmmsg
        fn.argtypes = (ctypes.c_int, ctypes.POINTER(MMsgHdr), ctypes.c_uint, ctypes.c_int, ctypes.c_void_p)
        fn.restype = ctypes.c_int
        self._fn = fn
        self._ctypes = ctypes
        self._buf, self._iov, self._hdr = _mmsg_slots(self.MAX, self._SLOT)
        # msg_len and msg_flags of every header, read straight from the array's memory
        self._hview = memoryview(self._hdr).cast("B")
        self._hsize = ctypes.sizeof(MMsgHdr)
        self._off_len = MMsgHdr.msg_len.offset
        self._off_flags = MMsgHdr.msg_hdr.offset + MsgHdr.msg_flags.offset
        self._u32 = struct.Struct("=I")
        self._i32 = struct.Struct("=i")
        self._cspace = 0
        if timestamps:   # one SCM_TIMESTAMPNS control message per frame: struct timespec (two longs)
            self._cspace = socket.CMSG_SPACE(16)
            self._cbuf = ctypes.create_string_buffer(self._cspace * self.MAX)
            cbase = ctypes.addressof(self._cbuf)
            for i in range(self.MAX):
                self._hdr[i].msg_hdr.msg_control = cbase + i * self._cspace
            self._off_clen = MMsgHdr.msg_hdr.offset + MsgHdr.msg_controllen.offset
            for i in range(self.MAX):
                self._hdr[i].msg_hdr.msg_controllen = self._cspace
            self._size_t = struct.Struct("@N")
            self._cmsg = struct.Struct("@Nii")      # struct cmsghdr: len, level, type
            self._ts = struct.Struct("@ll")         # struct timespec
            self._cdata = socket.CMSG_LEN(0)

    @classmethod
    def new(cls, timestamps: bool = False) -> "_RecvMmsg | None":
        """A receiver with buffers of its own, or None where libc has no ``recvmmsg``."""
        if cls._libc_has_it is False:
            return None
        try:
            made = cls(timestamps)
        except (OSError, AttributeError, TypeError, ValueError, struct.error):
            cls._libc_has_it = False
            return None
        cls._libc_has_it = True
        return made

    def recv(self, fd: int, limit: int) -> list[RxFrame]:
        """The frames queued on ``fd`` (at most ``limit``, one system call per 64): ``[]`` when none.
        Raises ``can.CanOperationError`` for any error but EAGAIN."""
        out: list[RxFrame] = []
        buf, hv, hs = self._buf, self._hview, self._hsize
        ol, of, u32, i32, head = self._off_len, self._off_flags, self._u32.unpack_from, self._i32.unpack_from, \
            self._HEAD.unpack_from
        raw = memoryview(buf).cast("B")
        cspace = self._cspace
        if cspace:
            craw = memoryview(self._cbuf).cast("B")
            oc, put_size, get_size, cmsg, ts, cdata = (self._off_clen, self._size_t.pack_into, self._size_t.unpack_from,
                                                       self._cmsg.unpack_from, self._ts.unpack_from, self._cdata)
        while limit > 0:
            want = min(limit, self.MAX)
            n = self._fn(fd, self._hdr, want, socket.MSG_DONTWAIT, None)
            if n < 0:
                err = self._ctypes.get_errno()
                if err in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                raise can.CanOperationError(f"Error receiving: {os.strerror(err)}", err)
            for i in range(n):
                size = u32(hv, i * hs + ol)[0]
                flags = i32(hv, i * hs + of)[0]
                at = i * self._SLOT
                can_id, length = head(raw, at)
                stamp = None
                if cspace:
                    if get_size(hv, i * hs + oc)[0] >= cdata + 16:
                        _, level, kind = cmsg(craw, i * cspace)
                        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                            sec, nsec = ts(craw, i * cspace + cdata)
                            stamp = sec + nsec * 1e-9
                    put_size(hv, i * hs + oc, cspace)   # the kernel wrote back what it used: room again
                out.append(RxFrame(can_id, bytes(raw[at + 8:at + 8 + min(length, 64)]), not flags & socket.MSG_DONTROUTE,
                                   size == self._SLOT, stamp))
            limit -= n
            if n < want:
                break
        return out


_SO_TIMESTAMPNS = 35   # asm-generic/socket.h (SCM_TIMESTAMPNS has the same value)


def receive_burst(bus: can.BusABC, limit: int = 4096, timestamps: bool = True) -> list[RxFrame] | None:
    """A listener's read of a python-can socketcan ``bus``: every frame queued on its socket now, in
    as few ``recvmmsg`` calls as it takes, each with the kernel's receive time (``RxFrame.timestamp``,
    CLOCK_REALTIME) -- or None if ``bus`` has no such fast path (not socketcan, no recvmmsg). The
    socket is made non-blocking. For a sniffer that reads a busy bus in batches: its stamps are the
    frames' times on the bus, however late it reads them."""
    rm = getattr(bus, "_ammr_rmmsg", None)
    if rm is None:
        if type(bus).__name__ != "SocketcanBus" or getattr(bus, "socket", None) is None:
            return None
        rm = _RecvMmsg.new(timestamps)
        if rm is None:
            return None
        bus.socket.setblocking(False)
        bus._ammr_rmmsg = rm    # type: ignore[attr-defined]
    return rm.recv(bus.socket.fileno(), limit)


def fast_io(bus: can.BusABC) -> SocketcanFastIO | None:
    """The one-syscall-per-frame path for ``bus`` (python-can socketcan), else None."""
    if type(bus).__name__ != "SocketcanBus" or getattr(bus, "socket", None) is None:
        return None
    if getattr(bus, "_is_filtered", True) is False and getattr(bus, "_filters", None):
        return None   # python-can filters in software on this bus: keep its recv
    try:
        return SocketcanFastIO(bus)
    except (OSError, AttributeError, ImportError):   # pragma: no cover - an unexpected python-can layout
        return None


class EchoFilter:
    """Tells this process's own frames from peers' on one bus (see :func:`echo_mode`).

    ``sent(id, data)`` on every successful send; ``is_echo(msg)`` on every received frame. In
    the ``match`` modes the frames sent and not yet seen again wait in a FIFO (bounded: an echo that
    never comes is forgotten after ``window`` newer sends); a received frame equal to one of them
    is its echo -- echoes arrive in sending order, so the ones before it were lost and are
    dropped too. A peer that sends exactly our frame while our echo is outstanding is taken for
    the echo: the cost of an interface that cannot say which is which.
    """

    __slots__ = ("mode", "_pending", "_lock", "window", "echoes")

    def __init__(self, mode: str, window: int = 256) -> None:
        if mode not in ("none", "is_rx", "match_local", "match"):
            raise ValueError(f"echo mode {mode!r}")
        self.mode = mode
        self.window = window
        self._pending: list[tuple[int, bytes]] = []
        self._lock = threading.Lock()
        self.echoes = 0

    def sent(self, arbitration_id: int, data: bytes) -> None:
        if self.mode in ("none", "is_rx"):
            return
        with self._lock:
            pending = self._pending
            pending.append((arbitration_id, bytes(data)))
            if len(pending) > self.window:
                del pending[: len(pending) - self.window]

    def is_echo(self, msg: can.Message) -> bool:
        mode = self.mode
        if mode == "none":
            return False
        if mode == "is_rx":
            if not msg.is_rx:
                self.echoes += 1
                return True
            return False
        if mode == "match_local" and msg.is_rx:
            return False      # socketcan: a frame from another host is never ours
        key = (msg.arbitration_id, bytes(msg.data))
        with self._lock:
            pending = self._pending
            for i, item in enumerate(pending):
                if item == key:
                    del pending[: i + 1]
                    self.echoes += 1
                    return True
        return False


def _bus_name(bus: can.BusABC) -> str:
    return f"{type(bus).__name__}({getattr(bus, 'channel_info', '?')})"


# -- python-can-remote server -------------------------------------------------------------------

def is_loopback_host(host: str) -> bool:
    """True for ``localhost``, ``127.0.0.0/8`` and ``::1``."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


_server_ids = itertools.count(1)


class RemoteServerHandle:
    """A running python-can-remote server (see :func:`serve_remote`).

    ``host``, ``port`` (the bound port, also when 0 was asked), ``url`` (the ``channel`` for
    ``interface="remote"`` clients), ``virtual_channel`` (the in-process virtual channel the
    server bridges; ``virtual_config`` opens it directly), ``clients`` (connected now).
    ``close()`` disconnects every client, stops the server and joins its threads; idempotent.
    """

    def __init__(self, server: Any, thread: threading.Thread, virtual_channel: str) -> None:
        self._server = server
        self._thread = thread
        self.virtual_channel = virtual_channel
        host, port = server.server_address[:2]
        self.host: str = host
        self.port: int = int(port)
        url_host = f"[{host}]" if ":" in host else host
        self.url = f"ws://{url_host}:{self.port}/"
        self._closed = False

    @property
    def virtual_config(self) -> BusConfig:
        """The configuration of a bus on the server's virtual channel (same process only)."""
        return BusConfig("virtual", self.virtual_channel)

    @property
    def clients(self) -> int:
        return len(self._server.clients)

    def close(self, timeout_s: float = 3.0) -> None:
        if self._closed:
            return
        self._closed = True
        srv = self._server
        srv.shutdown()                       # serve_forever returns (polls every 50 ms)
        self._thread.join(timeout_s)
        srv.close_connections()
        for t in list(srv.handler_threads):
            t.join(timeout_s)
        for proto in list(srv.protocols):   # a handler that died mid-way leaves its bus open
            bus = getattr(proto, "bus", None)
            if bus is not None:
                try:
                    bus.shutdown()
                except Exception:  # noqa: BLE001
                    pass
        srv.server_close()
        log.info("python-can-remote server on %s closed", self.url)

    def __enter__(self) -> "RemoteServerHandle":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RemoteServerHandle({self.url!r}, virtual_channel={self.virtual_channel!r})"


def _server_class():
    from can_remote.server import RemoteServer

    class _Server(RemoteServer):
        """RemoteServer that remembers its connections so :meth:`close` can end them."""

        daemon_threads = True
        block_on_close = False
        allow_reuse_address = True

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            self.handler_threads: list[threading.Thread] = []
            self.requests: list[socket.socket] = []
            self.protocols: list[Any] = []
            self._track = threading.Lock()
            self._closing = False
            super().__init__(*args, **kwargs)
            server = self

            class _Clients(list):
                def append(self, proto: Any) -> None:  # RemoteServer appends each connection's protocol
                    with server._track:
                        server.protocols.append(proto)
                        closing = server._closing
                    super().append(proto)
                    if closing:
                        _end_protocol(proto)

            self.clients = _Clients()

        def process_request(self, request: socket.socket, client_address: Any) -> None:
            t = threading.Thread(target=self.process_request_thread, args=(request, client_address),
                                 name=f"ammr-remote-client-{client_address[1] if len(client_address) > 1 else ''}",
                                 daemon=True)
            with self._track:
                self.handler_threads = [h for h in self.handler_threads if h.is_alive()]
                self.handler_threads.append(t)
                self.requests.append(request)
            t.start()

        def shutdown_request(self, request: socket.socket) -> None:
            with self._track:
                if request in self.requests:
                    self.requests.remove(request)
            super().shutdown_request(request)

        def handle_error(self, request: Any, client_address: Any) -> None:
            log.debug("python-can-remote client %s ended with an error", client_address, exc_info=True)

        def close_connections(self) -> None:
            with self._track:
                self._closing = True
                protos, reqs = list(self.protocols), list(self.requests)
            for p in protos:
                _end_protocol(p)
            for r in reqs:
                try:
                    r.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    return _Server


def _end_protocol(proto: Any) -> None:
    # Stop a server-side connection: no more sends to the client (its send thread would write to
    # a dead socket and die before shutting its bus down), then the socket is shut so the
    # receive side sees EOF and the handler returns.
    proto.running = False
    ws = proto._ws
    with ws._send_lock:
        ws.closed = True
    try:
        ws.socket.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


def serve_remote(host: str = "127.0.0.1", port: int = 0, *, channel: str | None = None,
                 allow_public: bool = False, **bus_options: Any) -> RemoteServerHandle:
    """Start a python-can-remote server on a ``virtual`` bus and return its handle.

    ``host`` must be a loopback address unless ``allow_public`` is set (the remote protocol has
    no authentication: anyone who reaches the port can send on the bus). ``port=0`` picks a free
    port (``handle.port``). ``channel`` is the virtual channel bridged (default: a unique name);
    ``bus_options`` go to each client's virtual bus on the server. Each client gets its own
    server-side virtual bus, so clients receive each other's frames but not their own.
    Raises :class:`~ammr.errors.ConfigError` for a public host without ``allow_public`` or a bad
    port, :class:`~ammr.errors.TransportError` when the address cannot be bound.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigError(f"port {port!r} must be an integer 0..65535", field="port", value=port)
    if not is_loopback_host(host) and not allow_public:
        raise ConfigError(f"refusing to serve the CAN bus on non-loopback address {host!r}: python-can-remote has "
                          "no authentication, anyone who reaches the port can drive the robot (allow it explicitly, "
                          "e.g. --serve-public)", field="serve", value=host)
    vchannel = channel or f"ammr-remote-{os.getpid()}-{next(_server_ids)}"
    try:
        server_cls = _server_class()
    except ImportError as exc:
        raise TransportError(f"python-can-remote is not installed: {exc}", field="serve", value=host) from exc
    server_cls.address_family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    try:
        server = server_cls(host.strip("[]"), port, channel=vchannel, interface="virtual", **bus_options)
    except OSError as exc:
        raise TransportError(f"cannot serve the CAN bus on {host}:{port}: {exc.strerror or exc}", field="serve",
                             value=f"{host}:{port}") from exc
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05},
                              name=f"ammr-remote-server-{server.server_address[1]}", daemon=True)
    thread.start()
    handle = RemoteServerHandle(server, thread, vchannel)
    log.info("python-can-remote server on %s (virtual channel %r)", handle.url, vchannel)
    return handle
