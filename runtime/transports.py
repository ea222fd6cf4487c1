"""The CAN transports of the plant and the bridge alike: python-can buses from configuration,
with a faster slcan reader. ``open_can_bus`` / ``can_bus_factory`` (over the one registry of
openers, :data:`OPENERS`) are the one way either opens a bus (the plant's ``ammr plant`` and the
bridge open slcan the same way).

Every transport is a python-can :class:`can.BusABC`, opened from a resolved
:class:`~ammr.runtime.canbus.BusConfig` (python-can's own conventions: the given
values, else ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE``, else python-can's config
file; see :func:`~ammr.runtime.canbus.resolve_bus_config`):

- ``socketcan`` on the robot (``can0``; ``vcan0`` on a desktop), ``virtual`` in-process,
  ``remote`` (python-can-remote) across processes: opened by python-can unchanged.
- ``slcan``: USB-CAN adapters speaking the Lawicel ASCII protocol over a serial port (pyserial).
  Opened as :class:`SlcanBus`, python-can's ``slcanBus`` with two changes that matter on a busy
  bus: it reads the port in chunks (python-can reads one byte per call, about 2,400 frames/s at
  most on this machine with a whole core busy, less than the spec's 2,200 frames/s feedback
  stream leaves room for) and a malformed line is counted and skipped instead of raising (a
  raise from ``recv`` is a bus failure: the runner would reopen the adapter for one bad line).
  Everything else -- the open sequence (``C``, ``S<n>``, ``O``), the frame syntax, ``send`` --
  is python-can's. ``reader="bytewise"`` in the options opens python-can's class as it is.
- The serial channel may be a glob (``/dev/serial/by-id/usb-*CANable*``): it is resolved on
  each open, so a replugged adapter that comes back under another name is found again.
  Stable names (``/dev/serial/by-id/...`` symlinks, udev rules) are the usual way; the glob
  covers adapters without a serial number.

Options from a python-can config file arrive as strings; :class:`SlcanBus` converts the
numeric and boolean ones it knows (``tty_baudrate``, ``sleep_after_open``, ``timeout``,
``rtscts``, ``listen_only``). ``sleep_after_open`` (python-can's default: 2 s, for adapters that
reset when the port opens) also applies to each reopen after an unplug.

:func:`can_bus_factory` gives the zero-argument callable the realtime runner opens and
reopens the bus with; failures are :class:`~ammr.errors.TransportError` with the cause.
"""

from __future__ import annotations

import glob
import logging
import os
import re
import select
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import can
from can.interfaces.slcan import slcanBus

from ammr.errors import ConfigError, TransportError
from ammr.runtime.canbus import BusConfig, bus_factory, open_bus, resolve_bus_config

__all__ = ["SlcanBus", "OPENERS", "open_can_bus", "can_bus_factory", "resolve_host_buses", "is_glob"]

log = logging.getLogger(__name__)

_LINE = re.compile(rb"[^\r\a]*[\r\a]")
_GLOB_CHARS = re.compile(r"[*?\[]")


def is_glob(channel: Any) -> bool:
    return isinstance(channel, str) and bool(_GLOB_CHARS.search(channel))


def resolve_serial_channel(channel: str) -> str:
    """``channel`` itself, or the first existing path its glob matches (sorted); the
    ``@BAUD`` suffix python-can accepts is kept."""
    if not is_glob(channel):
        return channel
    path, at, baud = channel.partition("@")
    matches = sorted(glob.glob(path))
    if not matches:
        raise can.CanInitializationError(f"no serial device matches {path!r}")
    if len(matches) > 1:
        log.info("serial channel %s matches %s; using %s", path, ", ".join(matches), matches[0])
    return matches[0] + (at + baud if at else "")


def _coerce(options: Mapping[str, Any]) -> dict[str, Any]:
    """Config-file strings -> the types python-can's slcan wants."""
    out = dict(options)
    for key, kind in (("tty_baudrate", int), ("sleep_after_open", float), ("timeout", float)):
        v = out.get(key)
        if isinstance(v, str):
            try:
                out[key] = kind(v)
            except ValueError:
                raise ConfigError(f"slcan option {key} = {v!r}: must be a number", field=key, value=v) from None
    for key in ("rtscts", "listen_only"):
        v = out.get(key)
        if isinstance(v, str):
            low = v.strip().lower()
            if low not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise ConfigError(f"slcan option {key} = {v!r}: must be true or false", field=key, value=v)
            out[key] = low in ("1", "true", "yes", "on")
    return out


class SlcanBus(slcanBus):
    """python-can's slcan bus reading the serial port in chunks (see the module docstring).

    Writes go into the tty buffer without blocking; ``write_timeout_s`` (default 20 ms) is how
    long a full buffer may stay full before a send fails. ``shutdown`` closes the port even when
    the adapter is gone. ``malformed_lines`` counts lines that were neither a response nor a
    parsable frame.
    """

    def __init__(self, channel: str, *args: Any, write_timeout_s: float = 0.02, **kwargs: Any) -> None:
        self._lines: deque[bytes] = deque()
        self.malformed_lines = 0
        try:
            self.write_timeout_s = float(write_timeout_s)
        except (TypeError, ValueError):
            raise ConfigError(f"slcan option write_timeout_s = {write_timeout_s!r}: must be a number of seconds",
                              field="write_timeout_s", value=write_timeout_s) from None
        channel = resolve_serial_channel(channel) if channel else channel
        super().__init__(channel, *args, **_coerce(kwargs))
        self.channel_info = f"slcan on {channel}"

    def _read(self, timeout: float | None) -> str | None:  # noqa: C901 - one loop, kept together
        # One line (a response "\r"/"\a" or a frame "t...\r"), like python-can's _read, but
        # everything waiting is read in one call and split here.
        lines = self._lines
        if lines:
            return lines.popleft().decode("ascii", "replace")
        port = self.serialPortOrig
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            fd = port.fileno()
        except Exception:  # noqa: BLE001 - not a file descriptor (e.g. loop://): poll the port
            fd = -1
        buf = self._buffer
        try:
            while True:
                n = port.in_waiting
                if n == 0 and fd >= 0:
                    remaining = None if deadline is None else deadline - time.monotonic()
                    if remaining is not None and remaining <= 0:
                        return None
                    r, _, _ = select.select([fd], [], [], remaining)
                    if not r:
                        return None
                    n = port.in_waiting
                chunk = port.read(n if n > 0 else 1)   # select said readable and nothing came: read raises
                if chunk:
                    buf.extend(chunk)
                    if b"\r" in chunk or b"\a" in chunk:
                        end = 0
                        for m in _LINE.finditer(buf):
                            lines.append(m.group())
                            end = m.end()
                        del buf[:end]
                        return lines.popleft().decode("ascii", "replace")
                    if len(buf) > 4096:   # no terminator in 4 kB: not slcan; drop it
                        self.malformed_lines += 1
                        buf.clear()
                if deadline is not None and time.monotonic() >= deadline:
                    return None
        except (OSError, ValueError, TypeError) as exc:   # pyserial's SerialException is an OSError
            raise can.CanOperationError(f"Could not read from serial device: {exc}") from exc

    def _write(self, string: str) -> None:
        # python-can writes through pyserial with the send timeout (5 ms from the runner) and then
        # tcdrain()s. pyserial raises a write timeout when the write call itself took longer than
        # that -- also when every byte went out (a thread descheduled for 5 ms on a loaded machine),
        # and tcdrain blocks the loop until a UART has shifted the bytes out. Here: a non-blocking
        # write into the tty buffer; only a buffer that stays full for write_timeout_s (the
        # adapter stopped reading) is an error.
        data = string.encode("ascii") + self.LINE_TERMINATOR
        port = self.serialPortOrig
        try:
            fd = port.fileno()
        except Exception:  # noqa: BLE001 - not a file descriptor: python-can's way
            super()._write(string)
            return
        view = memoryview(data)
        deadline = None
        try:
            while view:
                try:
                    n = os.write(fd, view)
                except BlockingIOError:
                    n = 0
                view = view[n:]
                if view:
                    now = time.monotonic()
                    if deadline is None:
                        deadline = now + self.write_timeout_s
                    elif now >= deadline:
                        raise can.CanOperationError(f"serial write timed out after {self.write_timeout_s} s: the "
                                                    f"adapter is not reading ({len(data) - len(view)} of {len(data)} "
                                                    "bytes written)")
                    select.select([], [fd], [], deadline - now)
        except OSError as exc:
            raise can.CanOperationError(f"Could not write to serial device: {exc}") from exc

    def shutdown(self) -> None:
        # python-can's shutdown writes "C" first and never closes the port if that fails (an
        # unplugged adapter): the file descriptor would leak on every reopen.
        try:
            can.BusABC.shutdown(self)
            try:
                self.close()
            except can.CanError as exc:
                log.debug("slcan close on %s: %s", self.channel_info, exc)
        finally:
            try:
                self.serialPortOrig.close()
            except Exception as exc:  # noqa: BLE001 - closing a dead port
                log.debug("closing serial port %s: %s", self.channel_info, exc)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return super()._recv_internal(timeout)
        except can.CanError:
            raise
        except (ValueError, IndexError, KeyError):   # a line that is not a well-formed frame
            self.malformed_lines += 1
            return None, False

    def flush(self) -> None:
        self._lines.clear()
        super().flush()


def _open_slcan(config: BusConfig) -> can.BusABC:
    """``slcan`` -> :class:`SlcanBus` (python-can's class as it is with ``reader="bytewise"``)."""
    opts = dict(config.options)
    reader = str(opts.pop("reader", "chunked")).lower()
    if reader not in ("chunked", "bytewise"):
        raise ConfigError(f"slcan option reader = {reader!r}: must be 'chunked' or 'bytewise'", field="reader",
                          value=reader)
    if not config.channel:
        raise ConfigError("slcan needs a channel: the serial port, e.g. /dev/ttyACM0 or /dev/serial/by-id/...",
                          field="channel", value=config.channel)
    try:
        if reader == "bytewise":
            opts = _coerce(opts)
            return can.Bus(ignore_config=True, interface="slcan",
                           channel=resolve_serial_channel(str(config.channel)), bitrate=config.bitrate, **opts)
        return SlcanBus(str(config.channel), bitrate=config.bitrate, **opts)
    except (ConfigError, TransportError):
        raise
    except Exception as exc:
        raise TransportError(f"cannot open CAN bus {config.describe()}: {type(exc).__name__}: {exc}",
                             field="channel", value=config.channel) from exc


#: The one registry of openers: interface -> how this project opens it instead of python-can's
#: ``can.Bus``. The plant (``ammr plant``), the bridge and the tools all open through
#: :func:`open_can_bus`, so an adapter with its own opener is one entry here.
OPENERS: dict[str, Callable[[BusConfig], can.BusABC]] = {"slcan": _open_slcan}


def open_can_bus(config: BusConfig) -> can.BusABC:
    """Open ``config`` (already resolved) with its interface's entry in :data:`OPENERS`
    (``slcan`` -> :class:`SlcanBus`), every other interface through python-can unchanged
    (:func:`~ammr.runtime.canbus.open_bus`). Raises :class:`~ammr.errors.TransportError` with
    the cause."""
    opener = OPENERS.get(config.interface)
    return open_bus(config) if opener is None else opener(config)


def can_bus_factory(config: BusConfig) -> Callable[[], can.BusABC]:
    """A callable that opens ``config`` with :func:`open_can_bus` anew each time (the realtime
    runner reopens with it)."""
    return bus_factory(config, open_can_bus)


def resolve_host_buses(spec: Any, interface: str | None = None, channels: str | Sequence[str] | None = None,
                       bitrate: int | None = None, *, config_file: Any = None, context: str | None = None,
                       **options: Any) -> dict[str, BusConfig]:
    """The host's spec buses -> resolved configurations, in the spec's order.

    ``channels``: one channel per host bus (a sequence, or a comma-separated string), or None
    (python-can's configuration supplies it; a one-bus spec only). The bitrate defaults to the
    spec's. Two buses mapped to the same interface and channel are a ConfigError.
    """
    names = list(spec.nodes["host"].buses)
    if isinstance(channels, str):
        chans = [c.strip() for c in channels.split(",")]
    else:
        chans = [str(c) for c in channels] if channels is not None else []
    if any(not c for c in chans):
        raise ConfigError(f"channel {channels!r}: empty channel name", field="channel", value=channels)
    listing = f"{len(names)} bus{'es' if len(names) != 1 else ''} ({', '.join(names)})"
    if chans and len(chans) != len(names):
        raise ConfigError(f"the host is on {listing} but {len(chans)} channel(s) were given ({', '.join(chans)}): give "
                          "one per bus, in the spec's order", field="channel", value=chans)
    if not chans and len(names) > 1:
        raise ConfigError(f"the host is on {listing}: give one channel per bus, in the spec's order", field="channel",
                          value=None)
    kw = dict(config_file=config_file, context=context, **options)
    cfgs = {}
    for i, name in enumerate(names):
        cfg = resolve_bus_config(interface, chans[i] if chans else None, bitrate, **kw)
        if cfg.bitrate is None:
            cfg = BusConfig(cfg.interface, cfg.channel, spec.buses[name].bitrate, cfg.options)
        cfgs[name] = cfg
    seen: dict[tuple[str, str], str] = {}
    for name, cfg in cfgs.items():
        key = (cfg.interface, str(cfg.channel))
        if key in seen:
            raise ConfigError(f"buses {seen[key]} and {name} are both mapped to {cfg.describe()}", field="channel",
                              value=cfg.channel)
        seen[key] = name
    return cfgs
