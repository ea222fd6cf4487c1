"""The realtime runner: sans-IO endpoints on real python-can buses with a monotonic clock.

Same :class:`~ammr.protocol.frame.Endpoint` contract as the lockstep runner; the differences are
the clock (``clock()`` relative to the runner's start, seconds) and the transport (one
:class:`can.BusABC` per spec bus name: ``virtual``, ``remote``, ``socketcan``, ``slcan``, ...).

Threading model
---------------
- **One loop thread** owns every endpoint and the physics: ``advance``, ``on_frame``, ``poll``
  and ``next_wakeup_s`` are only ever called from it, so endpoints need no locks. Code on other
  threads reaches them through :meth:`RealtimeRunner.call` (runs a function on the loop thread
  and returns its result).
- **One reader thread per bus** blocks in ``bus.recv``, stamps each frame with the runner's
  clock and the bus name, and puts it on a :class:`queue.SimpleQueue`. The loop waits on that
  queue until the earliest endpoint wakeup, so a frame is handled as soon as it arrives and a
  timer fires on time. Frames are delivered in arrival order; a frame's ``timestamp_s`` is its
  receive time, raised to the time of the previous endpoint call when the loop saw it late (the
  contract: never earlier than the previous call). Before a frame is handled the physics is
  advanced to its time; before the due endpoints are polled, to the poll time.
- **Inline reception** (socketcan, the default there): the loop thread itself waits in ``select`` on
  the bus sockets and a wake socket (jobs from :meth:`RealtimeRunner.call` write to it) until
  the next wakeup, and reads each burst off the non-blocking socket in one ``recvmmsg``
  (:class:`~ammr.runtime.canbus.SocketcanFastIO`): no reader thread, no thread switch per burst.
  Each frame's ``timestamp_s`` is then the kernel's receive time on the runner's clock, and
  within ``rx_coalesce_s`` of the next wakeup the loop does not wake for frames at all (it reads
  them when it wakes; see :meth:`RealtimeRunner._wait_inline`).
  A bus that fails is handed to a reader thread, which reopens it as below and keeps it.
  ``inline_rx=False`` gives every bus a reader thread.
- **Sending** happens on the loop thread: each polled frame goes to the bus named by
  ``frame.channel`` as a standard 11-bit data frame (``can.Message(is_extended_id=False)``); on
  socketcan the frames of one poll leave in one ``sendmmsg``.

Peers inside one runner: one bus instance per channel, internal delivery
-----------------------------------------------------------------------------
A frame polled from one endpoint is handed directly (``on_frame``, timestamp = send time) to
every *other* endpoint of this runner on the same channel, and sent once on the bus for the
peers outside. The sender never gets its own frame back: the runner does not deliver to it, and
a bus echo is dropped and counted as ignored. How an echo is recognised depends on the
interface (:func:`~ammr.runtime.canbus.echo_mode`): by default no interface
echoes (python-can's ``receive_own_messages`` is off), so every received frame is a peer's --
on socketcan that includes frames from other processes on this host, which python-can marks
``is_rx`` False (the kernel's MSG_DONTROUTE means "created on this host", not "mine"). With
``receive_own_messages`` on, virtual marks exactly the echoes ``is_rx`` False; socketcan and
remote echoes are found by matching what this bus sent. Frames the kernel's broadcast manager
sends for us (:mod:`ammr.runtime.bcm`) loop back to the raw socket too: their IDs
are the port's ``own_ids``, counted as ``own_frames`` (never delivered as a peer's). Why not one bus instance per
endpoint: a serial adapter (slcan) opens once, and N websocket connections to a remote server
would cost N reader threads for nothing. Internal delivery also happens while the bus is down:
the emulated boards share a local segment; only the outside link is lost.

Frame filters (fault injection)
-------------------------------
``filters`` are :class:`~ammr.runtime.lockstep.FrameFilter` objects (the fault
injector of :mod:`ammr.plant_models.faults`), run on the loop thread as that module's runner
contract says: the frames an endpoint polls pass ``process(t, endpoint.name, frames)`` before
they are delivered and sent; a frame read from a bus passes ``process(t, sender_of(id), [frame])``
(``sender_of`` maps an ID to its spec sender; "" without it) before the endpoints get it;
``release(t)`` runs every iteration and its held frames go out (sender is one of our endpoints)
or in (any other sender); the loop wakes no later than ``next_wakeup_s()``.

Bus errors
----------
An exception from ``recv`` (``can.CanError``, ``OSError``, a closed websocket, an adapter
unplugged), or ``tx_error_limit`` consecutive failed sends, takes the bus down: it is counted in
:attr:`RealtimeRunner.stats` and the reader thread reopens it with exponential backoff
(``backoff_s = (initial, max)``) through its **factory**. ``buses`` maps each channel to an
opened bus or a zero-argument factory (:func:`~ammr.runtime.canbus.bus_factory`);
for an opened bus, ``reopen(channel) -> bus`` is the factory, and without one the same bus is
retried after the backoff. Frames sent while a bus is down are dropped and counted. The loop
never stops for a bus error or a bad frame (extended, remote, FD and error frames are counted
and skipped); an exception raised by an *endpoint* is a bug: the runner stops and re-raises it.

Wake precision
--------------
The loop waits with ``SimpleQueue.get(timeout)`` until ``spin_s`` before the wakeup, then polls
the queue in a busy loop until the wakeup itself. Under load from other Python threads the GIL
dominates: a thread that wants the GIL back waits up to the interpreter's switch interval
(5 ms by default), so ``switch_interval_s`` sets :func:`sys.setswitchinterval` for the whole
process while the runner runs (restored on stop). When it is set, ``spin_s`` defaults to 1.5
times it (at least 0.3 ms), so the GIL is back before the wakeup and the spin absorbs the rest.

Measured with a 2 ms ticker for 3 s (stats.wake_late_*; ``chrt -f 10`` so that the other
sessions' processes on this shared 2-core VM do not take the CPU, i.e. as on an idle machine):

- idle, ``spin_s=0``: p50 0.04 ms, p99 0.08 ms (4 % of a core);
- idle, default ``spin_s`` (0.3 ms): p50 0.001 ms, p99 0.007 ms (15 % of a core: the spin);
- one busy Python thread, default switch interval: p50 4.8 ms, p99 5.05 ms;
- busy thread, ``switch_interval_s=0.0005``, ``spin_s=0.0003``: p50 0.32 ms, p99 0.57 ms;
- busy thread, ``switch_interval_s=0.0005``, ``spin_s`` auto (0.75 ms): p50 0.001 ms, p99 0.10 ms;
- busy thread, ``switch_interval_s=0.0002``, ``spin_s`` auto (0.3 ms): p50 0.01 ms, p99 0.13 ms.

The maximum is 4-10 ms in every case (the kernel or the VM preempting the process). Without
the priority, with the VM loaded by other processes (load average 6-8 on 2 cores), p99 is
5-7 ms idle and 20-50 ms with a busy thread: CPU contention between processes, which no
runner can fix (on the robot: ``chrt``/SCHED_FIFO or an isolated core for the bridge).
:attr:`RealtimeRunner.stats` reports the lateness of scheduled wakeups (median, p99, max).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import select
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, TypeVar

import can

from ammr.errors import InputError, TransportError
from ammr.runtime.canbus import EchoFilter, RxFrame, SocketcanFastIO, close_bus, echo_mode, fast_io
from ammr.runtime.lockstep import FrameFilter
from ammr.protocol.frame import Endpoint, Frame

__all__ = ["RealtimeRunner", "RunnerStats", "RealtimeBusStats", "BusOrFactory", "DEFAULT_RX_COALESCE_S"]

log = logging.getLogger(__name__)

#: What the runner takes per channel: an open python-can bus, or a factory it calls on start.
BusOrFactory = can.BusABC | Callable[[], can.BusABC]
T = TypeVar("T")

_STOP = object()

#: Inline reception (socketcan): within this long of its next wakeup the loop does not wake for a
#: frame; it reads what came when it wakes (see :meth:`RealtimeRunner._wait_inline`). The most a
#: frame's handling is delayed; its time is the kernel's receive stamp all the same.
DEFAULT_RX_COALESCE_S = 0.004


class _Job:
    __slots__ = ("fn", "future", "flush")

    def __init__(self, fn: Callable[[], Any], future: Future, flush: bool = False) -> None:
        self.fn = fn
        self.future = future
        self.flush = flush


@dataclass(frozen=True, slots=True)
class RealtimeBusStats:
    """Counters of one bus (a snapshot). ``state``: "open", "down" (failed, being reopened) or
    "closed" (not started or stopped)."""

    channel: str
    state: str
    rx_frames: int       # data frames received from the bus and delivered
    tx_frames: int       # frames sent on the bus
    rx_errors: int       # exceptions from recv
    tx_errors: int       # exceptions from send
    tx_dropped: int      # frames not sent because the bus was down
    error_frames: int    # CAN error frames received
    rx_ignored: int      # extended, remote or FD frames and own echoes: skipped
    reopens: int         # successful reopens after a failure
    open_errors: int     # failed reopen attempts
    last_error: str      # the latest error, "" if none
    info: str            # the bus's channel_info
    own_frames: int = 0  # our frames sent by the kernel (BCM), seen on the bus
    kernel_cyclic: str = ""   # "" (the loop sends every frame) or the IDs the kernel sends
    reader: str = ""     # "loop": read by the loop thread itself (select); "thread": a reader thread
    kernel_spoiled_sets: int = 0   # joint sets the kernel sent with a spoiled sync (runtime.bcm: rejected whole)
    kernel_set_updates: int = 0    # updates of the sets the kernel sends (the arm's joint set)
    kernel_late_sets: int = 0      # ... placed a set later than planned: the write was slow (a braking set first)


@dataclass(frozen=True, slots=True)
class RunnerStats:
    """A snapshot of :class:`RealtimeRunner` counters. Wake lateness is over the last
    ``wake_samples`` scheduled wakeups (seconds; NaN before the first)."""

    t_s: float
    running: bool
    iterations: int
    internal_frames: int     # frames handed between endpoints of this runner
    unknown_channel: int     # frames an endpoint sent on a channel the runner does not have
    buses: Mapping[str, RealtimeBusStats]
    wake_samples: int
    wake_late_p50_s: float
    wake_late_p99_s: float
    wake_late_max_s: float

    @property
    def rx_frames(self) -> int:
        return sum(b.rx_frames for b in self.buses.values())

    @property
    def tx_frames(self) -> int:
        return sum(b.tx_frames for b in self.buses.values())

    @property
    def bus_errors(self) -> int:
        return sum(b.rx_errors + b.tx_errors + b.open_errors for b in self.buses.values())


class _Port:
    """One bus: the current python-can bus object, its factory, counters and reader thread."""

    def __init__(self, name: str, bus: can.BusABC | None, factory: Callable[[], can.BusABC] | None,
                 fast_io_of: Callable[[can.BusABC], Any] = fast_io) -> None:
        self.name = name
        self.fast_io_of = fast_io_of
        self.bus = bus
        self.factory = factory
        self.lock = threading.Lock()    # held while sending and while swapping self.bus
        self.endpoints: list[Endpoint] = []
        self.thread: threading.Thread | None = None
        self.state = "closed"
        self.reopen_requested = False
        self.tx_fail_run = 0
        self.warned = False
        self.info = ""
        self.rx_frames = self.tx_frames = self.rx_errors = self.tx_errors = 0
        self.tx_dropped = self.error_frames = self.rx_ignored = self.reopens = self.open_errors = 0
        self.own_frames = 0
        self.last_error = ""
        self.echo = EchoFilter("none")
        self.own_ids: frozenset[int] = frozenset()   # IDs the kernel sends for us (BCM): their loopback is ours
        self.cyclic_frames: Mapping[int, Any] = {}   # ID -> CyclicFrame: sent by the kernel where it can
        self.kcyc: Any = None                        # the KernelCyclicTx of the open bus, if any
        self.kcyc_errors = 0
        self.sets_before = (0, 0, 0)                 # set_counts() of the kcyc of earlier opens
        self.fast: SocketcanFastIO | Any = None     # one syscall per frame where python-can takes three
        self.inline = False     # read by the loop thread (select), not by a reader thread

    def set_bus(self, bus: can.BusABC | None) -> None:
        """Swap the bus (hold ``lock``); the echo policy and the kernel's cyclic frames follow it."""
        if self.kcyc is not None:
            self.sets_before = self._set_counts()
            self.kcyc.close()    # its BCM operations end with it; the next offer starts them anew
            self.kcyc = None
            self.own_ids = frozenset()
        self.bus = bus
        self.fast = self.fast_io_of(bus) if bus is not None else None
        if bus is not None:
            cfg = getattr(self.factory, "config", None)
            self.echo = EchoFilter(echo_mode(bus, getattr(cfg, "options", None)))
            if self.cyclic_frames:
                from ammr.runtime.bcm import KernelCyclicTx, bcm_available

                if bcm_available(bus):
                    try:
                        self.kcyc = KernelCyclicTx(bus, self.cyclic_frames)
                        self.own_ids = self.kcyc.ids
                    except OSError as exc:   # no can-bcm module: the user-space loop sends them
                        self.kcyc_errors += 1
                        self.last_error = f"broadcast manager: {_describe(exc)}"
                        log.warning("bus %s: no broadcast manager (%s); periodic frames from the loop", self.name,
                                    _describe(exc))

    def _set_counts(self) -> tuple[int, int, int]:
        """(updates, late, spoiled) of the kernel's sets, this open's and the earlier ones'."""
        now = self.kcyc.set_counts() if self.kcyc is not None else (0, 0, 0)
        return (self.sets_before[0] + now[0], self.sets_before[1] + now[1], self.sets_before[2] + now[2])

    def snapshot(self) -> RealtimeBusStats:
        updates, late, spoiled = self._set_counts()
        return RealtimeBusStats(self.name, self.state, self.rx_frames, self.tx_frames, self.rx_errors, self.tx_errors,
                        self.tx_dropped, self.error_frames, self.rx_ignored, self.reopens, self.open_errors,
                        self.last_error, self.info, self.own_frames,
                        ",".join(f"0x{i:03X}" for i in sorted(self.own_ids)),
                        "" if self.state == "closed" else ("loop" if self.inline else "thread"),
                        spoiled, updates, late)


def _single_cpu() -> bool:
    try:
        return len(os.sched_getaffinity(0)) <= 1
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return (os.cpu_count() or 2) <= 1


def _describe(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class RealtimeRunner:
    """Drive ``endpoints`` on python-can ``buses`` in real time.

    ``buses`` maps a channel name (the spec's bus name, the ``frame.channel`` of the frames) to
    an opened :class:`can.BusABC` or a zero-argument factory returning one; the runner owns them
    and shuts them down on stop. ``advance(t_s)`` is the physics (called before frames at
    ``t_s`` are handled). ``clock`` is a monotonic clock in seconds; endpoint time is
    ``clock() - clock_at_start``.

    Tuning: ``spin_s`` (busy-wait before a wakeup; None: 0.3 ms, or 1.5 x ``switch_interval_s``;
    see the module docstring), ``switch_interval_s`` (``sys.setswitchinterval`` while running,
    None: unchanged), ``recv_timeout_s`` (reader
    poll, bounds the stop latency), ``backoff_s`` (reopen backoff, initial and max),
    ``tx_error_limit`` (consecutive send failures that take a bus down), ``send_timeout_s``
    (passed to ``bus.send``), ``wake_window`` (wakeups kept for the lateness statistics).

    ``rx_coalesce_s`` (inline reception only; None: :data:`DEFAULT_RX_COALESCE_S`, 0: wake for
    every frame): see :meth:`_wait_inline`.

    Reception: ``inline_rx`` None (auto) or True reads every bus that ``fast_io_of(bus)`` gives a
    fast path for (python-can socketcan: :func:`ammr.runtime.canbus.fast_io`) in the loop thread
    itself, with ``select`` (see :meth:`_wait_inline`); other buses, and all with
    ``inline_rx=False``, get a reader thread each. ``stats.buses[ch].reader`` says which.

    Use: ``run(duration_s)`` blocks in the calling thread; ``start()`` runs in a background thread
    until ``stop()``; ``with RealtimeRunner(...) as r:`` is ``start()``/``stop()``. A runner runs
    once.
    """

    def __init__(self, endpoints: Iterable[Endpoint], buses: Mapping[str, BusOrFactory], *,
                 advance: Callable[[float], None] | None = None, clock: Callable[[], float] = time.monotonic,
                 reopen: Callable[[str], can.BusABC] | None = None, spin_s: float | None = None,
                 switch_interval_s: float | None = None, recv_timeout_s: float = 0.05,
                 backoff_s: tuple[float, float] = (0.1, 5.0), tx_error_limit: int = 10,
                 send_timeout_s: float | None = 0.005, wake_window: int = 2048, name: str = "realtime",
                 filters: Iterable[FrameFilter] = (), sender_of: Callable[[int], str] | None = None,
                 kernel_cyclic: Mapping[str, Mapping[int, Any]] | None = None,
                 inline_rx: bool | None = None, fast_io_of: Callable[[can.BusABC], Any] = fast_io,
                 rx_coalesce_s: float | None = None) -> None:
        if not buses:
            raise InputError("the realtime runner needs at least one bus", field="buses", value={})
        if switch_interval_s is not None and not (isinstance(switch_interval_s, (int, float))
                                                  and math.isfinite(switch_interval_s) and switch_interval_s > 0):
            raise InputError(f"switch_interval_s = {switch_interval_s!r} must be > 0 seconds",
                             field="switch_interval_s", value=switch_interval_s)
        if spin_s is None:
            spin_s = 0.0003 if switch_interval_s is None else min(0.002, max(0.0003, 1.5 * switch_interval_s))
            if _single_cpu():
                spin_s = 0.0   # spinning on the only CPU keeps the thread we wait for from running
        for key, val in (("spin_s", spin_s), ("recv_timeout_s", recv_timeout_s)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
                raise InputError(f"{key} = {val!r} must be a finite number of seconds >= 0", field=key, value=val)
        if recv_timeout_s <= 0:
            raise InputError(f"recv_timeout_s = {recv_timeout_s!r} must be > 0", field="recv_timeout_s",
                             value=recv_timeout_s)
        b0, b1 = backoff_s
        if not (0 < b0 <= b1 and math.isfinite(b1)):
            raise InputError(f"backoff_s = {backoff_s!r} must be (initial, max) with 0 < initial <= max",
                             field="backoff_s", value=backoff_s)
        self.name = name
        self.inline_rx = inline_rx
        self._wake_r: socket.socket | None = None   # the loop's select wakes on it for jobs (inline mode)
        self._wake_w: socket.socket | None = None
        self._inline: list[_Port] = []
        self._batch: dict[_Port, list[tuple[can.Message, Frame]]] | None = None   # a poll's frames per bus
        self._clock = clock
        self._mono = clock is time.monotonic   # our time + _t0 is time.monotonic (the BCM's clock)
        self._t_wait: float | None = None      # the inline wait's last clock read (see _loop)
        self._rt_shift = 0.0                   # our clock - CLOCK_REALTIME (kernel receive stamps -> our time)
        self._rt_shift_at = -math.inf
        if rx_coalesce_s is None:
            rx_coalesce_s = DEFAULT_RX_COALESCE_S
        if not (isinstance(rx_coalesce_s, (int, float)) and math.isfinite(rx_coalesce_s) and rx_coalesce_s >= 0):
            raise InputError(f"rx_coalesce_s = {rx_coalesce_s!r} must be a finite number of seconds >= 0",
                             field="rx_coalesce_s", value=rx_coalesce_s)
        self.rx_coalesce_s = float(rx_coalesce_s)
        self._advance = advance
        self.spin_s = float(spin_s)
        self.switch_interval_s = switch_interval_s
        self.recv_timeout_s = float(recv_timeout_s)
        self.backoff_s = (float(b0), float(b1))
        self.tx_error_limit = max(1, int(tx_error_limit))
        self.send_timeout_s = send_timeout_s
        self.max_wait_s = 0.1       # the loop re-checks the stop flag at least this often
        self.batch_max = 64         # frames a reader hands over in one item
        self._started = False

        self._ports: dict[str, _Port] = {}
        for ch, src in buses.items():
            ch = str(ch)
            if isinstance(src, can.BusABC):
                factory = (lambda ch=ch: reopen(ch)) if reopen is not None else None
                self._ports[ch] = _Port(ch, src, factory, fast_io_of)
            elif callable(src):
                self._ports[ch] = _Port(ch, None, src, fast_io_of)
            else:
                raise InputError(f"bus {ch!r}: {src!r} is neither a can.BusABC nor a factory returning one",
                                 field="buses", value=ch)
        for ch, frames in (kernel_cyclic or {}).items():
            if ch not in self._ports:
                raise InputError(f"kernel_cyclic: no bus {ch!r}", field="kernel_cyclic", value=ch)
            self._ports[ch].cyclic_frames = dict(frames)
        self.endpoints: list[Endpoint] = []
        self._by_name: dict[str, Endpoint] = {}
        for ep in endpoints:
            self.add(ep)
        self.filters: list[FrameFilter] = list(filters)
        """Frame filters (fault injection); the list may be appended to before :meth:`start`."""
        self.sender_of = sender_of

        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._stopping = False
        self._stop_event = threading.Event()   # wakes reader threads out of their backoff waits
        self._finished = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop_ident: int | None = None
        self._t0: float | None = None   # clock() at start
        self._t_last = 0.0
        self._t_stop: float | None = None
        self._saved_switch: float | None = None
        self.iterations = 0
        self.internal_frames = 0
        self.unknown_channel = 0
        self._unknown_warned: set[str] = set()
        self._wake_late: deque[float] = deque(maxlen=max(1, int(wake_window)))
        self._transitions: list[tuple[float, str, str, str]] = []   # (t_s, channel, "down"|"up", detail)
        self._transitions_lock = threading.Lock()
        self.error: BaseException | None = None
        """The exception that stopped the loop (an endpoint or ``advance`` raised), else None."""

    # -- set-up ---------------------------------------------------------------------------------
    def add(self, ep: Endpoint) -> None:
        """Attach an endpoint (before :meth:`start`)."""
        if self._started:
            raise InputError(f"cannot add endpoint {ep.name!r} to a running runner", field="endpoint", value=ep.name)
        if ep.name in self._by_name:
            raise InputError(f"endpoint {ep.name!r} is already on the runner", field="endpoint", value=ep.name)
        for ch in ep.channels:
            if ch not in self._ports:
                raise InputError(f"endpoint {ep.name!r} wants bus {ch!r}, the runner has {', '.join(self._ports)}",
                                 field="channels", value=ch)
        for ch in ep.channels:
            self._ports[ch].endpoints.append(ep)
        self.endpoints.append(ep)
        self._by_name[ep.name] = ep

    def endpoint(self, name: str) -> Endpoint:
        return self._by_name[name]

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self._ports)

    def bus(self, channel: str) -> can.BusABC | None:
        """The python-can bus currently open for ``channel`` (None while it is down)."""
        return self._ports[channel].bus

    @property
    def buses(self) -> dict[str, can.BusABC | None]:
        """Channel -> the python-can bus currently open (None while down)."""
        return {name: p.bus for name, p in self._ports.items()}

    # -- clock and statistics ---------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """The runner's time now (0 before start; frozen at the stop time once stopped)."""
        if self._t_stop is not None:
            return self._t_stop
        return self._clock() - self._t0 if self._t0 is not None else 0.0

    @property
    def running(self) -> bool:
        return self._started and not self._finished.is_set()

    def bus_transitions(self, start: int = 0) -> list[tuple[float, str, str, str]]:
        """Buses going down and coming back since start, in order: ``(t_s, channel, "down" or
        "up", detail)``, from the ``start``-th on (a caller keeps its own count)."""
        with self._transitions_lock:
            return self._transitions[start:]

    def _transition(self, port: _Port, kind: str, detail: str) -> None:
        if self._stopping:
            return     # the stop closes every bus: that is not news
        t = self._clock() - self._t0 if self._t0 is not None else 0.0
        with self._transitions_lock:
            self._transitions.append((t, port.name, kind, detail))
            if len(self._transitions) > 10_000:   # a flapping bus for days: keep the recent ones
                del self._transitions[:5_000]

    def wake_errors_s(self) -> list[float]:
        """Lateness of the recent scheduled wakeups (poll time - wakeup time), seconds."""
        for _ in range(3):
            try:
                return list(self._wake_late)
            except RuntimeError:  # pragma: no cover - mutated while copying
                continue
        return []

    @property
    def stats(self) -> RunnerStats:
        late = sorted(self.wake_errors_s())
        n = len(late)
        if n:
            p50, p99, mx = late[n // 2], late[min(n - 1, math.ceil(0.99 * n) - 1)], late[-1]
        else:
            p50 = p99 = mx = math.nan
        return RunnerStats(self.t_s, self.running, self.iterations, self.internal_frames, self.unknown_channel,
                           {name: p.snapshot() for name, p in self._ports.items()}, n, p50, p99, mx)

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self, duration_s: float | None = None) -> "RealtimeRunner":
        """Open the buses and run in a background thread (until :meth:`stop`, or ``duration_s``)."""
        t_end = self._check_duration(duration_s)
        self._prepare()
        self._thread = threading.Thread(target=self._main, args=(t_end,), name=f"ammr-{self.name}-loop", daemon=True)
        self._thread.start()
        return self

    def run(self, duration_s: float | None = None) -> None:
        """Open the buses and run in the calling thread until :meth:`stop` (from another thread or a
        signal handler) or for ``duration_s``; then shut everything down. Re-raises an
        endpoint's exception."""
        t_end = self._check_duration(duration_s)
        self._loop_ident = threading.get_ident()  # a signal handler's stop() must not wait for itself
        self._prepare()
        self._main(t_end)
        if self.error is not None:
            raise self.error

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the runner: safe from any thread and from a signal handler; idempotent.

        From another thread it waits (up to ``timeout_s``) until the loop and the reader threads
        have ended and the buses are shut down. From the loop thread itself (a signal handler
        while :meth:`run` is blocking, or a function given to :meth:`call`) it only asks: the
        loop ends at its next iteration and :meth:`run` then cleans up.
        """
        self._stopping = True
        self._post(_STOP)   # SimpleQueue.put and socket.send are reentrant: fine in a signal handler
        if not self._started:
            self._started = True
            self._cleanup()
            self._finished.set()
            return
        if self._loop_ident == threading.get_ident():
            return
        self._finished.wait(timeout_s)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the loop has ended (``duration_s`` elapsed or :meth:`stop`); True if it has."""
        return self._finished.wait(timeout_s)

    def __enter__(self) -> "RealtimeRunner":
        return self.start()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.stop()
        if exc_type is None and self.error is not None:
            raise self.error

    def sync_kernel_sets(self) -> None:
        """Loop thread (a job): the endpoints whose sets the kernel sends told which set went out
        last (runtime.bcm.KernelCyclicTx.sync), before the job changes what they command."""
        for port in self._ports.values():
            if port.kcyc is not None:
                with port.lock:    # (as the tick: the bus may be swapped by its reader thread)
                    kc = port.kcyc
                    if kc is not None:
                        kc.sync()

    def call(self, fn: Callable[[], T], timeout_s: float | None = 2.0, *, flush: bool = False) -> T:
        """Run ``fn()`` on the loop thread (where the endpoints may be touched) and return its
        result (or raise its exception). From the loop thread itself, ``fn`` runs at once.

        ``flush``: the result is handed back only after the endpoints were polled and what they
        sent is on the bus — for calls whose frames must have left when they return (an e-stop)."""
        if self._loop_ident == threading.get_ident():
            return fn()
        if not self.running:
            raise InputError("the runner is not running", field="runner", value=self.name)
        fut: Future = Future()
        self._post(_Job(fn, fut, flush))
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            step = 0.05 if deadline is None else max(0.0, min(0.05, deadline - time.monotonic()))
            try:
                return fut.result(step)
            except TimeoutError:
                if self._finished.is_set() and fut.cancel():   # stopped before it ran
                    raise InputError("the runner stopped", field="runner", value=self.name) from None
                if deadline is not None and time.monotonic() >= deadline:
                    fut.cancel()
                    raise

    def _post(self, item: Any) -> None:
        """Queue ``item`` for the loop; in inline mode also wake its ``select``."""
        self._q.put(item)
        w = self._wake_w
        if w is not None:
            try:
                w.send(b"!")
            except OSError:   # full (the loop is behind and will look anyway) or closed (stopped)
                pass

    @staticmethod
    def _check_duration(duration_s: float | None) -> float | None:
        if duration_s is None:
            return None
        if not (isinstance(duration_s, (int, float)) and duration_s >= 0 and not math.isnan(duration_s)):
            raise InputError(f"duration_s = {duration_s!r} must be a number of seconds >= 0", field="duration_s",
                             value=duration_s)
        return float(duration_s)

    def _prepare(self) -> None:
        if self._started:
            raise InputError("a RealtimeRunner runs once; make a new one", field="runner", value=self.name)
        self._started = True
        opened: list[_Port] = []
        try:
            for port in self._ports.values():
                if port.bus is None:
                    try:
                        port.set_bus(port.factory())  # type: ignore[misc]
                    except TransportError:
                        raise
                    except Exception as exc:
                        raise TransportError(f"cannot open CAN bus {port.name!r}: {_describe(exc)}",
                                             field="channel", value=port.name) from exc
                else:
                    port.set_bus(port.bus)
                port.state = "open"
                port.info = str(getattr(port.bus, "channel_info", ""))
                opened.append(port)
        except BaseException:
            self._cleanup()
            self._finished.set()
            raise
        if self.switch_interval_s is not None:
            self._saved_switch = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
        self._t0 = self._clock()
        if self.inline_rx is not False and os.name == "posix":
            self._inline = [p for p in self._ports.values() if p.fast is not None]
            if self.inline_rx and len(self._inline) < len(self._ports):
                log.info("%s: inline reception needs socketcan buses; the others get reader threads", self.name)
        if self._inline:
            self._wake_r, self._wake_w = socket.socketpair()
            self._wake_r.setblocking(False)
            self._wake_w.setblocking(False)
        for port in self._ports.values():
            port.inline = port in self._inline
            if not port.inline:
                self._start_reader(port)

    def _start_reader(self, port: _Port) -> None:
        port.thread = threading.Thread(target=self._reader, args=(port,), name=f"ammr-{self.name}-rx-{port.name}",
                                       daemon=True)
        port.thread.start()

    def _main(self, t_end: float | None) -> None:
        self._loop_ident = threading.get_ident()
        try:
            self._loop(t_end)
        except BaseException as exc:  # noqa: BLE001 - an endpoint bug stops the runner, re-raised by run()
            self.error = exc
            if not isinstance(exc, (KeyboardInterrupt, SystemExit)):
                log.error("%s runner stopped: an endpoint raised %s", self.name, _describe(exc), exc_info=exc)
        finally:
            self._stopping = True
            self._cleanup()
            self._finished.set()

    def _cleanup(self) -> None:
        self._stopping = True
        self._stop_event.set()
        if self._t_stop is None:
            self._t_stop = self._clock() - self._t0 if self._t0 is not None else 0.0
        me = threading.current_thread()
        for port in self._ports.values():
            t = port.thread
            if t is not None and t is not me:
                t.join(self.recv_timeout_s + 3.0)
                if t.is_alive():  # pragma: no cover - a recv that ignores its timeout
                    log.warning("reader thread of bus %s did not stop", port.name)
        for port in self._ports.values():
            with port.lock:
                bus = port.bus
                port.set_bus(None)
                port.state = "closed"
            if bus is not None:
                close_bus(bus)
        if self._saved_switch is not None:
            sys.setswitchinterval(self._saved_switch)
            self._saved_switch = None
        for sock in (self._wake_w, self._wake_r):
            if sock is not None:
                sock.close()   # a later _post's send raises on the closed object (never a reused fd)
        # Jobs nobody will run: fail them so their callers do not wait for the timeout.
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, _Job) and not item.future.done():
                item.future.set_exception(InputError("the runner stopped", field="runner", value=self.name))

    # -- the loop thread -----------------------------------------------------------------------
    def _loop(self, t_end: float | None) -> None:
        clock, t0, q = self._clock, self._t0, self._q
        endpoints = self.endpoints
        ports = self._ports
        advance = self._advance
        late = self._wake_late
        filters = self.filters
        sender_of = self.sender_of
        by_name = self._by_name
        t_adv = -math.inf
        kports = [p for p in ports.values() if p.cyclic_frames]
        inline = bool(self._inline)
        batched = any(p.fast is not None for p in ports.values())
        items: list[Any] = []
        deferred: list[tuple[Future, bool, Any]] = []   # results of flush=True calls, handed back after the sends
        while not self._stopping:
            w = math.inf
            for ep in endpoints:
                wk = ep.next_wakeup_s()
                if wk < w:
                    w = wk
            for flt in filters:
                wk = flt.next_wakeup_s()
                if wk < w:
                    w = wk
            target = w if t_end is None or w <= t_end else t_end
            now = clock() - t0
            scheduled = target > now
            self._t_wait = None
            if scheduled or inline:   # inline: the sockets are read here even when the loop is behind
                item = self._wait(target, now)
                if item is not None:
                    if item.__class__ is list:
                        items.extend(item)
                    else:
                        items.append(item)
            while not q.empty():
                item = q.get_nowait()
                if item.__class__ is list:
                    items.extend(item)
                else:
                    items.append(item)
            # inline: the clock the wait read last (after its select: the frames' stamp) is now --
            # one clock read per iteration fewer (a system call where there is no vDSO)
            t = self._t_wait if self._t_wait is not None else clock() - t0
            if t < self._t_last:
                t = self._t_last
            if scheduled and w <= t and w == target:
                late.append(t - w)
            self.iterations += 1

            if items:
                for it in items:
                    if it.__class__ is Frame:
                        ts = it.timestamp_s
                        if ts < self._t_last:
                            ts = self._t_last
                            it = it._replace(timestamp_s=ts)
                        if advance is not None and ts > t_adv:
                            advance(ts)
                            t_adv = ts
                        self._t_last = ts
                        if filters:
                            sender = sender_of(it.arbitration_id) if sender_of is not None else ""
                            frames = [it]
                            for flt in filters:
                                frames = flt.process(ts, sender, frames)
                            for fr in frames:
                                self._deliver(fr)
                        else:
                            port = ports.get(it.channel)
                            if port is not None:
                                for ep in port.endpoints:
                                    ep.on_frame(it)
                    elif it is _STOP:
                        self._stopping = True
                    elif isinstance(it, _Job):
                        if it.future.set_running_or_notify_cancel():
                            try:
                                result = it.fn()
                            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                                if it.flush:
                                    deferred.append((it.future, False, exc))
                                else:
                                    it.future.set_exception(exc)
                            else:
                                if it.flush:
                                    deferred.append((it.future, True, result))
                                else:
                                    it.future.set_result(result)
                        # The job may have called endpoints with runner.t_s: nothing after it is earlier.
                        tj = clock() - t0
                        if tj > self._t_last:
                            self._t_last = tj
                items.clear()
                if self._stopping:
                    for fut, ok, value in deferred:   # stopping: hand the results back unsent
                        fut.set_result(value) if ok else fut.set_exception(value)
                    deferred.clear()
                    break
                if self._t_last > t:
                    t = self._t_last

            if filters:
                if advance is not None and t > t_adv:
                    advance(t)
                    t_adv = t
                self._t_last = t
                for flt in filters:
                    for sender, fr in flt.release(t):
                        src = by_name.get(sender)
                        if src is not None:      # a held frame of ours: now onto the bus
                            self._send(src, fr, t)
                        else:                    # a held frame from outside: now to our endpoints
                            self._deliver(fr._replace(timestamp_s=t))
            if w <= t or deferred:
                if advance is not None and t > t_adv:
                    advance(t)
                    t_adv = t
                self._t_last = t
                out: list[tuple[Endpoint, list[Frame]]] = []
                for ep in endpoints:
                    if ep.next_wakeup_s() <= t:
                        frames = ep.poll(t)
                        if frames:
                            out.append((ep, frames))
                if batched:
                    self._batch = {}
                for ep, frames in out:
                    for flt in filters:
                        frames = flt.process(t, ep.name, frames)
                    for fr in frames:
                        self._send(ep, fr, t)
                if batched:
                    self._flush_batch()
            for port in kports:
                if port.kcyc is not None:
                    with port.lock:    # (see _send: the bus may be swapped by its reader thread)
                        kc = port.kcyc
                        if kc is not None:
                            try:
                                kc.tick(t + t0 if self._mono else None)
                            except (OSError, can.CanError) as exc:
                                port.kcyc_errors += 1
                                port.last_error = f"broadcast manager: {_describe(exc)}"
            if self._inline:
                for port in self._inline:
                    if port.inline and port.reopen_requested:
                        self._to_thread(port, reopen=True)
            if deferred:   # flush=True calls: their frames are on the bus now
                for fut, ok, value in deferred:
                    if ok:
                        fut.set_result(value)
                    else:
                        fut.set_exception(value)
                deferred.clear()
            if t_end is not None and t >= t_end:
                break

    def _wait(self, deadline: float, now: float) -> Any:
        """Wait until ``deadline`` (runner time) or the first queued item; returns it or None."""
        if self._inline:
            return self._wait_inline(deadline, now)
        q, clock, t0, spin = self._q, self._clock, self._t0, self.spin_s
        while True:
            remaining = deadline - now
            if remaining <= 0:
                return None
            if remaining > spin:
                try:
                    return q.get(timeout=min(remaining - spin, self.max_wait_s))
                except queue.Empty:
                    if self._stopping:
                        return None
            else:
                while clock() - t0 < deadline:
                    if not q.empty():
                        return q.get_nowait()
                return None
            now = clock() - t0

    def _wait_inline(self, deadline: float, now: float) -> Any:
        """Inline reception: ``select`` on the buses' sockets and the wake socket until
        ``deadline``; returns the frames read (a list), or None (a job was queued, or the time came).

        Within ``rx_coalesce_s`` of the deadline the sockets are not selected on: the loop sleeps
        until the deadline (or a job) and then reads everything queued, each frame with the
        kernel's receive time (:class:`~ammr.runtime.canbus.RxFrame` ``timestamp``, on this
        runner's clock), so what the endpoints see is the same frames at the same times, handled
        before the poll that is due -- only later in wall time, by at most ``rx_coalesce_s``. Why:
        every wakeup is a context switch, which in a user-mode kernel costs ~0.5 ms; the boards'
        bursts come every few ms, so waking for each doubled the bridge's wakeups (measured: 628
        -> 298 a second, bench/README.md). A job is handed over after the frames queued before it.

        Why: a reader thread per bus hands every burst to the loop thread -- a thread switch and
        a GIL handover per burst, plus the queue's timed waits. Where a switch is cheap that is
        noise; on one CPU, and above all in a user-mode kernel (~0.5 ms per thread round trip,
        every system call a ptrace stop), it is most of the cost of a frame. Here the loop thread
        reads the sockets itself: no second thread runs while frames flow. A bus that fails is
        handed to a reader thread, which reopens it with the usual backoff and keeps reading it.
        """
        q, clock, t0, spin = self._q, self._clock, self._t0, self.spin_s
        wake = self._wake_r
        first = True
        while True:
            if not q.empty():
                # A job (an API call, a control request) runs after the frames already queued on the
                # sockets: they are read now and handed over first. Without this a job arriving
                # while the loop is behind went ahead of them, and the poll that follows it judged
                # timeouts (a board's command watchdog, a node's heartbeat) on frames left unread.
                item = q.get_nowait()
                frames: list[Any] = []
                now = clock() - t0
                self._t_wait = now
                for port in self._inline:
                    if port.inline and port.fast is not None:
                        self._read_inline(port, frames, now)
                if frames:
                    frames.append(item)
                    return frames
                return item
            remaining = deadline - now
            if remaining <= 0 and not first:
                return None
            first = False   # (one non-blocking look at the sockets even when the deadline has passed)
            socks = [p.fast._sock for p in self._inline if p.inline and p.fast is not None]   # type: ignore[union-attr]
            # Within rx_coalesce_s of the deadline the loop does not wake for frames: it reads them
            # when it wakes for the deadline (or a job), stamped with the kernel's receive times.
            deaf = 0.0 < remaining <= self.rx_coalesce_s
            # until spin_s before the deadline: sleep in select; in the last spin_s (more than one
            # CPU only), poll it -- the same busy wait as the threaded mode's
            timeout = remaining - spin
            try:
                ready = select.select([wake] if deaf else socks + [wake], [], [],
                                      min(timeout, self.max_wait_s) if timeout > 0 else 0.0)[0]
            except (OSError, ValueError):   # a socket closed under us: hand its bus to a thread, look again
                ready = []
                self._inline_health()
            now = clock() - t0    # (one clock read per select: the frames' stamp, and the loop's time)
            self._t_wait = now
            if deaf and (now >= deadline or ready):
                ready = ready + socks    # (each read is one recvmmsg; none queued: EAGAIN)
            if ready:
                frames = []
                for sock in ready:
                    if sock is wake:
                        try:
                            while wake.recv(4096):
                                pass
                        except OSError:   # drained (EAGAIN)
                            pass
                        continue
                    for port in self._inline:
                        if port.inline and port.fast is not None and port.fast._sock is sock:
                            self._read_inline(port, frames, now)
                if frames:
                    return frames
            elif self._stopping:
                return None

    def _read_inline(self, port: _Port, out: list[Frame], t: float) -> None:
        """The queued frames of an inline bus into ``out``; a failure hands the bus to a reader thread."""
        fast = port.fast
        assert fast is not None
        try:
            msgs = fast.drain(self.batch_max)
        except Exception as exc:  # noqa: BLE001 - any transport failure: counted, reopened by a thread
            port.rx_errors += 1
            port.last_error = f"recv: {_describe(exc)}"
            log.warning("bus %s: receive failed (%s); %s", port.name, _describe(exc),
                        "reopening" if port.factory else "retrying")
            self._to_thread(port, reopen=port.factory is not None)
            return
        if not msgs:
            return
        if port.state != "open":
            port.state = "open"
            self._transition(port, "up", port.info)
        if self._mono:
            # The kernel's receive time of each frame (CLOCK_REALTIME) on our clock: when the frame
            # reached the bus, however late the loop reads it (rx_coalesce_s, or a busy loop). The
            # offset between the two clocks is re-read every half second; a stamp is never later
            # than now (and the loop raises one earlier than its previous call, as for any frame).
            if t - self._rt_shift_at > 0.5:
                self._rt_shift = self.realtime_shift_s()
                self._rt_shift_at = t
            shift = self._rt_shift
            for m in msgs:
                ts = m.timestamp if m.__class__ is RxFrame else None
                if ts is not None:
                    ts += shift
                    if ts > t:
                        # Arrived after the clock read ``t`` (the process preempted between it and
                        # this read, milliseconds in a user-mode kernel): "now" is later than that.
                        # Clamped to ``t`` such frames were stamped up to that long before they
                        # arrived, and a board's freshness rule (behaviour.toml e2e_freshness) took
                        # the next of an ID for a stale copy, "sooner than the sender's schedule".
                        now = self._clock() - self._t0   # type: ignore[operator]
                        if now > t:
                            t = now
                            if self._t_wait is not None and now > self._t_wait:
                                self._t_wait = now    # (the loop's time for this iteration: not before its frames)
                        if ts > t:
                            ts = t
                else:
                    ts = t
                fr = self._accept(port, m, ts)
                if fr is not None:
                    out.append(fr)
            return
        for m in msgs:
            fr = self._accept(port, m, t)
            if fr is not None:
                out.append(fr)

    def realtime_shift_s(self) -> float:
        """The runner's clock less CLOCK_REALTIME (what turns a kernel receive stamp into runner
        time), from the tightest of three bracketed reads: one read of each, preempted in between
        (milliseconds in a user-mode kernel), set every kernel receive stamp off by that long until
        the next re-read."""
        best, shift = math.inf, 0.0
        for _ in range(3):
            r0 = time.time()
            m = self._clock() - self._t0   # type: ignore[operator]
            r1 = time.time()
            if r1 - r0 < best:
                best, shift = r1 - r0, m - (r0 + r1) / 2
            if best < 50e-6:
                break
        return shift

    def _to_thread(self, port: _Port, reopen: bool) -> None:
        """Leave inline reception for ``port``: a reader thread takes it (and reopens it if asked)."""
        port.inline = False
        if reopen:
            port.reopen_requested = True
        elif port.state == "open":
            port.state = "down"
            self._transition(port, "down", port.last_error)
        if not self._stopping:
            self._start_reader(port)

    def _inline_health(self) -> None:
        for port in self._inline:
            if port.inline and (port.bus is None or port.reopen_requested or port.fast is None):
                self._to_thread(port, reopen=True)

    def _deliver(self, fr: Frame) -> None:
        port = self._ports.get(fr.channel)
        if port is not None:
            for ep in port.endpoints:
                ep.on_frame(fr)

    def _send(self, sender: Endpoint, fr: Frame, t: float) -> None:
        port = self._ports.get(fr.channel)
        if port is None:
            self.unknown_channel += 1
            if fr.channel not in self._unknown_warned:
                self._unknown_warned.add(fr.channel)
                log.error("%s sent 0x%03X on bus %r; the runner has %s (frames dropped)", sender.name,
                          fr.arbitration_id, fr.channel, ", ".join(self._ports))
            return
        peers = port.endpoints
        if len(peers) > 1:
            local = fr if fr.timestamp_s == t else fr._replace(timestamp_s=t)
            for ep in peers:
                if ep is not sender:
                    ep.on_frame(local)
                    self.internal_frames += 1
        kcyc = port.kcyc
        unsent: list[tuple[int, bytes]] = []
        if kcyc is not None and fr.arbitration_id in kcyc.ids:
            queued = self._batch.pop(port, None) if self._batch else None
            if queued:
                # The frames this poll queued before this one go out first: the kernel sends an
                # offered frame at once, the burst only after the poll. Without this an enable
                # (ModeRequest) queued before the arm's first set went out after its first
                # members, which the board refused while still pre-operational: a sync reject the
                # task had not caused (the kernel arm set in the user-mode kernel, 2026-12-17).
                self._flush_items({port: queued})
            # Under the port's lock: a reader thread reopening the bus closes its BCM socket
            # (set_bus), and an offer on the closed socket raised EBADF out of the loop.
            with port.lock:
                kcyc = port.kcyc
                if kcyc is not None:
                    try:   # (the broadcast manager counts in time.monotonic: our clock, if it is that)
                        kcyc.offer(fr.arbitration_id, fr.data, t + self._t0 if self._mono else None)
                        port.tx_frames += 1
                        return
                    except (OSError, can.CanError) as exc:   # the BCM refused: this frame goes out from the loop
                        port.kcyc_errors += 1
                        port.last_error = f"broadcast manager: {_describe(exc)}"
                        if port.kcyc_errors == 1:
                            log.warning("bus %s: broadcast manager failed (%s); sending from the loop", port.name,
                                        _describe(exc))
                        unsent = kcyc.take_unsent()   # (a set's members, held for its sync)
            for fid, data in unsent:
                self._send_msg(port, Frame(fid, data, fr.timestamp_s, fr.channel))
        batch = self._batch
        fast = port.fast
        if batch is not None and fast is not None and port.bus is not None:
            # sent with the rest of this poll's burst, packed here (no can.Message on this path)
            batch.setdefault(port, []).append((fast.pack(fr.arbitration_id, fr.data), fr))
            return
        self._send_msg(port, fr)

    def _flush_batch(self) -> None:
        """Send the frames the last poll queued per bus: one ``sendmmsg`` each where it can."""
        batch, self._batch = self._batch, None
        if not batch:
            return
        self._flush_items(batch)

    def _flush_items(self, batch: dict) -> None:
        for port, items in batch.items():
            with port.lock:
                fast, bus = port.fast, port.bus
                sent = 0
                if fast is not None and bus is not None:
                    try:
                        sent = fast.send_many_packed([p for p, _ in items])
                    except Exception:  # noqa: BLE001 - the frame-by-frame path below counts the error
                        sent = 0
                    for _, fr in items[:sent]:
                        port.tx_frames += 1
                        port.tx_fail_run = 0
                        port.echo.sent(fr.arbitration_id, fr.data)
            for _, fr in items[sent:]:
                self._send_msg(port, fr)

    def _send_msg(self, port: _Port, fr: Frame) -> None:
        msg = can.Message(arbitration_id=fr.arbitration_id, data=fr.data, is_extended_id=False)
        with port.lock:
            bus = port.bus
            if bus is None:
                port.tx_dropped += 1
                return
            try:
                fast = port.fast
                if fast is not None:
                    fast.send(msg)
                else:
                    bus.send(msg, timeout=self.send_timeout_s)
            except Exception as exc:  # noqa: BLE001 - counted and reported, the loop carries on
                port.tx_errors += 1
                port.tx_fail_run += 1
                port.last_error = f"send: {_describe(exc)}"
                if port.tx_fail_run == 1:
                    log.warning("bus %s: send failed: %s", port.name, _describe(exc))
                if port.tx_fail_run >= self.tx_error_limit and port.factory is not None and not port.reopen_requested:
                    port.reopen_requested = True
                    log.warning("bus %s: %d sends failed in a row, reopening", port.name, port.tx_fail_run)
            else:
                port.tx_frames += 1
                port.tx_fail_run = 0
                port.echo.sent(fr.arbitration_id, fr.data)

    # -- reader threads --------------------------------------------------------------------------
    def _reader(self, port: _Port) -> None:
        clock, t0, put = self._clock, self._t0, self._q.put
        name = port.name
        b_init, b_max = self.backoff_s
        backoff = b_init
        up_since = clock()
        timeout = self.recv_timeout_s
        while not self._stopping:
            bus = port.bus
            if bus is None or port.reopen_requested:
                if bus is not None:
                    self._take_down(port)
                    if self._stop_event.wait(backoff):
                        break
                    backoff = min(2 * backoff, b_max)
                if self._reopen(port):
                    up_since = clock()
                elif self._stop_event.wait(backoff):
                    break
                else:
                    backoff = min(2 * backoff, b_max)
                continue
            try:
                msg = bus.recv(timeout)
            except Exception as exc:  # noqa: BLE001 - any transport failure: counted, reopened
                if self._stopping:
                    break
                port.rx_errors += 1
                port.last_error = f"recv: {_describe(exc)}"
                if clock() - up_since > b_max:
                    backoff = b_init  # it had been working for a while: start the backoff afresh
                if port.state == "open" or not port.warned:
                    port.warned = True
                    log.warning("bus %s: receive failed (%s); %s in %.2f s", name, _describe(exc),
                                "reopening" if port.factory else "retrying", backoff)
                if port.factory is not None:
                    self._take_down(port)
                elif port.state == "open":
                    port.state = "down"
                    self._transition(port, "down", port.last_error)
                if self._stop_event.wait(backoff):
                    break
                backoff = min(2 * backoff, b_max)
                continue
            if msg is None:
                continue
            t = clock() - t0
            if port.state != "open":
                port.state = "open"  # a retried bus (no factory) works again
                self._transition(port, "up", port.info)
            # A burst (the boards send several frames per tick) is handed to the loop as one item:
            # one wakeup of the loop thread per burst, not per frame (a thread switch per frame is
            # what a loaded machine -- or a user-mode kernel -- cannot afford).
            batch: list[Frame] = []
            fast = port.fast
            if fast is not None and fast.bus is bus:
                # socketcan: the rest of the burst straight off the non-blocking socket
                fr = self._accept(port, msg, t)
                if fr is not None:
                    batch.append(fr)
                try:
                    rest = fast.drain(self.batch_max - 1)
                except Exception:  # noqa: BLE001 - the next blocking recv reports it
                    rest = []
                for m in rest:
                    fr = self._accept(port, m, t)
                    if fr is not None:
                        batch.append(fr)
            else:
                for _ in range(self.batch_max):
                    fr = self._accept(port, msg, t)
                    if fr is not None:
                        batch.append(fr)
                    try:
                        msg = bus.recv(0.0)
                    except Exception:  # noqa: BLE001 - the next blocking recv reports it
                        break
                    if msg is None:
                        break
            # (one clock read per burst: they all arrived by now; a clock read is a system
            # call where there is no vDSO, ~30-60 us in a user-mode kernel)
            if batch:
                put(batch[0] if len(batch) == 1 else batch)

    def _accept(self, port: _Port, msg: can.Message, t: float) -> Frame | None:
        """A received message -> the Frame for the endpoints, or None (counted and skipped)."""
        if msg.is_error_frame:
            port.error_frames += 1
            return None
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            port.rx_ignored += 1
            return None
        fid = msg.arbitration_id
        if fid in port.own_ids and not msg.is_rx:
            # Sent for us by the kernel (the broadcast manager) and looped back to this
            # socket: our own frame, stamped when it went out -- not a peer's.
            port.own_frames += 1
            kc = port.kcyc
            if kc is not None:
                # (the BCM's clock; the data place a set's frame in its ring)
                kc.seen(fid, t + self._t0 if self._mono else time.monotonic(), bytes(msg.data))
            return None
        if port.echo.is_echo(msg):
            port.rx_ignored += 1
            return None
        port.rx_frames += 1
        return Frame(fid, bytes(msg.data), t, port.name)

    def _take_down(self, port: _Port) -> None:
        with port.lock:
            bus = port.bus
            port.set_bus(None)
            was = port.state
            port.state = "down"
            port.reopen_requested = False
        if was == "open":
            self._transition(port, "down", port.last_error)
        if bus is not None:
            close_bus(bus)

    def _reopen(self, port: _Port) -> bool:
        if port.factory is None:  # pragma: no cover - a given bus without reopen is never taken down
            return False
        try:
            bus = port.factory()
        except Exception as exc:  # noqa: BLE001 - counted, retried with backoff
            port.open_errors += 1
            port.last_error = f"open: {_describe(exc)}"
            if not port.warned:
                port.warned = True
                log.warning("bus %s: reopen failed: %s", port.name, _describe(exc))
            else:
                log.debug("bus %s: reopen failed: %s", port.name, _describe(exc))
            return False
        if self._stopping:
            close_bus(bus)
            return False
        with port.lock:
            port.set_bus(bus)
            port.state = "open"
            port.reopen_requested = False
            port.tx_fail_run = 0
            port.reopens += 1
            port.info = str(getattr(bus, "channel_info", ""))
        port.warned = False
        self._transition(port, "up", f"{port.info} (reopen {port.reopens})")
        log.info("bus %s reopened (%s)", port.name, port.info)
        return True
