"""Kernel-timed cyclic transmission on SocketCAN: the broadcast manager (BCM) sends the periodic
command frames, the user-space loop only says what they carry and keeps them alive.

Why: a Python loop's period jitter is the GIL's and the scheduler's (p99 of several ms under
load, see bench/README.md); the kernel's hrtimer sends at the period whatever the process is
doing. python-can's socketcan ``send_periodic`` is built on the BCM; :class:`DeadMansCyclicTask`
extends its ``CyclicSendTask`` with the two things a robot needs:

- **A ring of 15 frames per ID** (one per value of the E2E Profile 1 alive counter, 0..14), each with its
  counter and CRC precomputed: the BCM sends them in turn, so the counter advances every period
  and never repeats. A new command replaces the ring in one ``TX_SETUP`` without touching the
  timer (python-can's ``modify_data``): the phase and the position in the ring are kept, so the
  counter sequence goes on where it was, and a single-ID frame cannot be torn.
- **A dead man's handle.** The BCM is asked for ``count`` frames at a time (``ival1``, then
  stop: ``ival2`` = 0), and the loop renews the count (``TX_SETUP`` with ``SETTIMER`` only: the
  running timer keeps its phase) well before it runs out. A bridge that hangs (a deadlock, a
  ``SIGSTOP``, a GIL held for long) stops renewing: the kernel sends at most ``count`` more frames
  and falls silent, and the boards' command watchdog does the rest. ``count`` is the receivers'
  timeout in periods less one, at least 2 (WheelCommand: 4 x 10 ms of a 50 ms watchdog; the
  host heartbeat: 2 x 100 ms of 350 ms): the cycle ends within the boards' timeout, and they
  stop within two timeouts of the hang. Why not fewer: the loop must renew within the count, and
  a loop late by more (a loaded machine) stops the cycle until it catches up -- bench/bcm.py
  shows that trade in a user-mode kernel whose loop is late by tens of ms. Process
  death closes the BCM socket, which deletes its operations at once.
- **Only while the core means it.** A renewal needs the loop alive *and* the core still producing
  the frame (:meth:`KernelCyclicTx.offer`, every period): when the core stops sending one (the
  base disabled or e-stopped, its board lost), renewals stop after ``count`` periods and the
  kernel falls silent; the next offer restarts the cycle.

If the loop was late by more than ``count`` periods the cycle has already ended (``TX_READ``
reports a count of 0); the next renewal restarts it (``STARTTIMER``: the frame goes out at once
and the phase restarts). A renewal that lands just after the last frame is worse: it sets the
count but the stopped timer stays stopped, and ``TX_READ`` reports a full count from then on. So
the count is not trusted alone: the runner reports every frame of ours the kernel sent as it comes
back on the raw socket (:meth:`KernelCyclicTx.seen`), and an ID not seen for 2.5 periods while
it is being renewed is restarted (:meth:`KernelCyclicTx._stalled`) -- the arm's set only once the
kernel confirms its cycle stopped (:meth:`KernelCyclicSetTask.stopped`: a loop back from a stall reads
its loopback a burst at a time, and restarting a set still sending cut it and jumped its sequence).

The arm's joint set (JointCommand_1..6 + ArmSync) is seven IDs that must go out in order and
change together: python-can's tasks are single-ID, so it is one BCM operation of its own
(:class:`KernelCyclicSetTask`: 7 x 15 frames, paced at period / 7, never torn).
"""

from __future__ import annotations

import collections
import math
import os
import re
import threading
import time
import weakref
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can

__all__ = ["CyclicFrame", "CyclicSet", "DeadMansCyclicTask", "KernelCyclicSetTask", "KernelCyclicTx", "bcm_available"]


_TX_STATUS = 8   # linux/can/bcm.h: the reply to TX_READ (python-can's constants stop at the requests)


def _tx_read(sock, frame_id: int) -> int | None:
    """``TX_READ`` of the operation of ``frame_id``: the frames it may still send, None if unknown."""
    import ctypes
    import socket as _socket

    from can.interfaces.socketcan import constants
    from can.interfaces.socketcan.socketcan import BcmMsgHead, build_bcm_header

    sock.send(build_bcm_header(constants.CAN_BCM_TX_READ, 0, 0, 0, 0, 0, 0, frame_id, 0))
    try:   # the kernel queues the TX_STATUS reply before send() returns
        reply = sock.recv(4096, _socket.MSG_DONTWAIT)
    except BlockingIOError:  # pragma: no cover
        return None
    size = ctypes.sizeof(BcmMsgHead)
    if len(reply) < size:  # pragma: no cover
        return None
    head = BcmMsgHead.from_buffer_copy(reply[:size])
    return int(head.count) if head.opcode == _TX_STATUS else None


#: The procfs file of each BCM socket, open (a pread is one system call -- ~30 us in the user-mode
#: kernel, where open/read/close took ~440 us): closed with its socket object.
_proc_files: "weakref.WeakKeyDictionary[Any, int]" = weakref.WeakKeyDictionary()


def _frames_sent(sock, frame_id: int) -> int | None:
    """How many frames the kernel has sent for the operation of ``frame_id`` on ``sock`` since it
    was created (``/proc/net/can-bcm/<socket inode>``: the operation's ``frames_abs``, "# sent";
    0 for an operation not there yet); None where that file cannot be read (no procfs). Exact,
    unlike our loopback, which may be read late: where the kernel is when the loop writes the
    ring, and what a restart continues the sequence from."""
    try:
        fd = _proc_files.get(sock)
    except TypeError:    # (no weak reference to it)
        fd = None
    try:
        if fd is None:
            fd = os.open(f"/proc/net/can-bcm/{os.fstat(sock.fileno()).st_ino}", os.O_RDONLY)
            try:
                _proc_files[sock] = fd
                weakref.finalize(sock, os.close, fd)
            except TypeError:   # (no weak reference to it: read once)
                try:
                    return _parse_sent(os.pread(fd, 1 << 16, 0), frame_id)
                finally:
                    os.close(fd)
        return _parse_sent(os.pread(fd, 1 << 16, 0), frame_id)
    except (OSError, AttributeError, ValueError):
        return None


def _parse_sent(text: bytes, frame_id: int) -> int:
    for m in re.finditer(rb"^tx_op: ([0-9A-Fa-f]+) .*# sent (\d+)", text, re.M):
        if int(m.group(1), 16) == frame_id:
            return int(m.group(2))
    return 0


def bcm_available(bus: can.BusABC) -> bool:
    """True if ``bus`` is python-can's socketcan bus (the BCM is its kernel's)."""
    return type(bus).__name__ == "SocketcanBus"


@dataclass(frozen=True, slots=True)
class CyclicFrame:
    """A frame the kernel sends for us: its ``period_s``, the ``count`` of frames the kernel may
    send without a renewal, ``ring(data) -> [counter_modulus (15) x bytes]``, the frames of one command (the data
    of the frame the core polled) with their alive counters 0..n-1 and CRCs filled, and
    ``command(data)``, what the frame says without its E2E fields (equal commands: no update)."""

    frame_id: int
    period_s: float
    count: int
    ring: Callable[[bytes], Sequence[bytes]]
    command: Callable[[bytes], Hashable]


class DeadMansCyclicTask:
    """python-can's socketcan ``CyclicSendTask`` with a finite, renewable count (module docstring).

    Built on python-can's BCM helpers (header layout, frame packing, the task's ``stop`` and
    ``modify_data``); only the renewal (``SETTIMER`` without ``STARTTIMER``) is added.
    """

    def __init__(self, bcm_socket, frame_id: int, frames: Sequence[bytes], period_s: float, count: int) -> None:
        from can.interfaces.socketcan.socketcan import CyclicSendTask

        self.frame_id = frame_id
        self.period_s = float(period_s)
        if count < 2:
            raise ValueError("count must be >= 2: with STARTTIMER the kernel sends the first frame at once and "
                             "counts it, so a count of 1 would never start the timer")
        self.count = int(count)
        self.span_s = self.count * self.period_s   # what the kernel sends unrenewed, in time
        msgs = [can.Message(arbitration_id=frame_id, data=d, is_extended_id=False) for d in frames]
        # duration = (count + 1/2) periods: python-can's int(duration / period) is then exactly count.
        self._task = CyclicSendTask(bcm_socket, frame_id, msgs, self.period_s, (self.count + 0.5) * self.period_s)
        self._packed = self._pack(msgs)   # the frames as the kernel wants them, for every renewal
        self.started_at = self.renewed_at = time.monotonic()
        self._running = True    # started (STARTTIMER) at renewed_at; False after a failed renewal
        self.renewals = self.restarts = self.updates = 0

    def update(self, frames: Sequence[bytes]) -> None:
        """New frames, same timer and ring position (python-can's ``modify_data``)."""
        msgs = [can.Message(arbitration_id=self.frame_id, data=d, is_extended_id=False) for d in frames]
        self._task.modify_data(msgs)
        self._packed = self._pack(msgs)
        self.updates += 1

    @staticmethod
    def _pack(msgs: Sequence[can.Message]) -> bytes:
        from can.interfaces.socketcan.socketcan import build_can_frame

        return b"".join(build_can_frame(m) for m in msgs)

    def remaining(self) -> int | None:
        """Frames the kernel may still send (``TX_READ``: the operation's count), None if unknown."""
        return _tx_read(self._task.bcm_socket, self.frame_id)

    def renew(self, now: float | None = None, force_restart: bool = False) -> None:
        """Give the kernel ``count`` more frames; restart the cycle if it has ended (or ``force_restart``)."""
        from can.interfaces.socketcan import constants
        from can.interfaces.socketcan.socketcan import build_bcm_header, send_bcm

        now = time.monotonic() if now is None else now
        task = self._task
        # A running cycle has count > 0 (the timer re-arms itself while it does); a plain renewal
        # would not wake a stopped one. (If the last frame goes between this read and the
        # renewal, the next renewal finds the cycle stopped and restarts it.)
        # No need to ask the kernel when the last renewal (or start) was less than count - 2
        # periods ago: it left the operation with count frames, the first going out at most one
        # period later and one per period after that, so at least two are still due -- the cycle
        # runs, with a period to spare for a ``now`` read before this iteration's work. (Two
        # system calls saved per renewal: a ptrace round trip each in a user-mode kernel.)
        if self._running and now - self.renewed_at <= (self.count - 2) * self.period_s:
            left: int | None = 1
        else:
            left = self.remaining()
        self._running = False    # until this renewal has gone through
        if not left or force_restart:
            task._tx_setup(task.messages, raise_if_task_exists=False)   # STARTTIMER: one frame at once
            self.restarts += 1
            self.started_at = now
        else:
            sec = int(self.period_s)
            usec = int(round((self.period_s - sec) * 1e6))
            header = build_bcm_header(constants.CAN_BCM_TX_SETUP, task.flags | constants.SETTIMER, self.count,
                                      sec, usec, 0, 0, self.frame_id, len(task.messages))
            send_bcm(task.bcm_socket, header + self._packed)   # (packed once per ring, not per renewal)
            self.renewals += 1
        self.renewed_at = now
        self._running = True

    def stop(self) -> None:
        self._task.stop()


class KernelCyclicTx:
    """The periodic frames of one SocketCAN bus that the kernel sends (see the module docstring).

    The runner hands it every frame the endpoint polls with a managed ID (:meth:`offer`); the
    first starts the kernel's cycle, a changed payload updates the ring, an unchanged one costs
    nothing. :meth:`tick` (every loop iteration) renews what is due. Thread-safe (one lock).
    """

    def __init__(self, bus: can.BusABC, frames: Mapping[int, "CyclicFrame | CyclicSet"]) -> None:
        from can.interfaces.socketcan.socketcan import create_bcm_socket

        self.frames = dict(frames)
        # a set's members (all but its sync) -> the set's ID; their frames are offered with it
        self._member = {m: f.frame_id for f in self.frames.values() if isinstance(f, CyclicSet)
                        for m in f.frame_ids[:-1]}
        self.ids = frozenset(self.frames) | frozenset(self._member)
        self._pending: dict[int, dict[int, bytes]] = {}
        self._unsent: list[tuple[int, bytes]] = []
        self.partial_sets = 0
        self._socket = create_bcm_socket(bus.channel)
        self._tasks: dict[int, Any] = {}   # ID -> DeadMansCyclicTask | KernelCyclicSetTask
        self._last: dict[int, Hashable] = {}   # ID -> the command its ring carries
        self._lock = threading.Lock()
        self._next_renew = math.inf
        self._offered: dict[int, float] = {}    # ID -> when the core last produced it
        self._lapsed: set[int] = set()          # IDs the core stopped producing: no more renewals
        self._seen: dict[int, float] = {}       # ID -> when its last frame from the kernel was seen (seen())
        self.stalls = 0
        self.false_stalls = 0   # the stall rule fired on a set the kernel was sending (our loopback late)
        self.lapses = 0
        self.errors = 0
        self.last_error = ""

    def offer(self, frame_id: int, data: bytes, now: float | None = None) -> None:
        """The core's latest frame of a managed ID (every time it polls one): start, update, restart
        after a lapse, or nothing. Raises OSError.

        The core producing the frame is what keeps the kernel's cycle alive: :meth:`tick` renews
        only IDs offered within the last ``count`` periods. When the core stops sending one (the
        base disabled, e-stopped or its board lost: ``BridgeCore.poll`` sends no WheelCommand),
        the renewals stop and the kernel falls silent within ``count`` periods, as if the loop had
        hung -- never a stale command repeated by a timer that nobody means any more.
        """
        now = time.monotonic() if now is None else now
        set_id = self._member.get(frame_id)
        if set_id is not None:   # a member of a set: held until the set's sync (the core polls a set whole)
            self._pending.setdefault(set_id, {})[frame_id] = bytes(data)
            return
        spec = self.frames[frame_id]
        if isinstance(spec, CyclicSet):
            self._offer_set(spec, bytes(data), now)
            return
        key = spec.command(bytes(data))
        with self._lock:
            self._offered[frame_id] = now
            task = self._tasks.get(frame_id)
            if task is not None and self._last.get(frame_id) == key:
                if frame_id in self._lapsed:
                    self._lapsed.discard(frame_id)
                    task.renew(now)          # restarts the cycle if it has run out meanwhile
                    self._next_renew = min(self._next_renew, self._due(frame_id))
                return
            ring = list(spec.ring(bytes(data)))
            if task is None:
                self._tasks[frame_id] = DeadMansCyclicTask(self._socket, frame_id, ring, spec.period_s, spec.count)
            else:
                task.update(ring)
                if frame_id in self._lapsed:
                    self._lapsed.discard(frame_id)
                    task.renew(now)
            self._last[frame_id] = key
            self._next_renew = min(self._next_renew, self._due(frame_id))

    def _offer_set(self, spec: CyclicSet, data: bytes, now: float) -> None:
        fid = spec.frame_id
        got = self._pending.pop(fid, {})
        got[fid] = data
        if len(got) != len(spec.frame_ids):
            self.partial_sets += 1     # not a whole set: nothing the kernel could send without tearing it
            return
        datas = [got[i] for i in spec.frame_ids]
        key = spec.command(datas)
        try:
            self._offer_set_locked(spec, fid, datas, key, now)
        except (OSError, can.CanError):
            # the kernel refused: the loop sends this set itself, members first (take_unsent)
            self._unsent = [(i, d) for i, d in zip(spec.frame_ids[:-1], datas[:-1])]
            raise

    def take_unsent(self) -> list[tuple[int, bytes]]:
        """The members of a set whose offer raised (the caller sends them, then the sync)."""
        out, self._unsent = self._unsent, []
        return out

    def _offer_set_locked(self, spec: CyclicSet, fid: int, datas: list[bytes], key: Hashable, now: float) -> None:
        with self._lock:
            task = self._tasks.get(fid)
            # Lapsed: the core stopped offering it (tick), or the loop itself was away longer than
            # the dead man's count -- then the cycle may have ended, and a plain update (SETTIMER)
            # would not restart its timer: ask the kernel first (command_changed's check).
            # (The bound is renew's: count - 2 intervals after a write at least two frames are still due.)
            lapsed = fid in self._lapsed or (task is not None
                                             and now - task.renewed_at > (task.count - 2) * task.ival_s)
            self._offered[fid] = now
            self._lapsed.discard(fid)
            if task is None:
                self._tasks[fid] = KernelCyclicSetTask(self._socket, spec, datas, now)
            elif self._last.get(fid) != key:
                task.command_changed(datas, now, check_running=lapsed)
            elif lapsed:
                task.renew(now)          # restarts the cycle if it has run out meanwhile
            else:
                return
            self._last[fid] = key
            self._next_renew = min(self._next_renew, self._due(fid))

    def seen(self, frame_id: int, t: float, data: bytes | None = None) -> None:
        """One of our frames, sent by the kernel, seen on the bus at ``t`` (our raw socket's loopback)."""
        key = self._member.get(frame_id, frame_id)
        self._seen[key] = t
        if data is not None and key in self._tasks:
            task = self._tasks[key]
            if isinstance(task, KernelCyclicSetTask):
                task.seen(frame_id, data, t)

    def _stalled(self, fid: int, task: DeadMansCyclicTask, now: float) -> bool:
        """True if the kernel has sent no frame of ``fid`` for 2.5 periods although the cycle runs.

        Why: the kernel's count cannot tell. A renewal (SETTIMER) that lands just after the cycle
        sent its last frame sets the count again but does not start the stopped timer; from then on
        TX_READ reports a full count, every renewal is another SETTIMER, and nothing is sent --
        the base's watchdog trips while the bridge believes it commands it (seen in the HIL suites
        in the user-mode kernel, where the loop is often late). What goes out on the bus is the
        only proof; it is checked once this socket has seen the ID at all (a filter that hides our
        frames must not make every tick a restart)."""
        last = self._seen.get(fid)
        if last is None:
            return False
        limit = 2.5 * task.period_s
        return now - last > limit and now - task.started_at > limit and now - task.renewed_at < limit

    def _due(self, frame_id: int) -> float:
        t = self._tasks[frame_id]
        return t.renewed_at + t.span_s / 3.0

    def tick(self, now: float | None = None) -> None:
        """Renew every task due (a third of its count used up). Cheap when nothing is due."""
        now = time.monotonic() if now is None else now
        self.sync()
        if now < self._next_renew:
            return
        with self._lock:
            nxt = math.inf
            for fid, task in self._tasks.items():
                if fid in self._lapsed:
                    continue
                stalled = self._stalled(fid, task, now)
                if stalled and isinstance(task, KernelCyclicSetTask) and not task.stopped(now):
                    # (a restart would cut the set in flight and jump the sequence: see stopped())
                    stalled = False
                    self.false_stalls += 1
                if now >= self._due(fid) or stalled:
                    if now - self._offered.get(fid, -math.inf) > task.span_s:
                        self._lapsed.add(fid)     # the core no longer sends it: let the kernel's count run out
                        self.lapses += 1
                        continue
                    try:
                        task.renew(now, force_restart=stalled)
                        if stalled:
                            self.stalls += 1
                    except OSError as exc:
                        self.errors += 1
                        self.last_error = f"renew 0x{fid:03X}: {exc}"
                nxt = min(nxt, self._due(fid))
            # (the stall check needs a look every period even when no renewal is due)
            self._next_renew = min(nxt, now + min(t.period_s for t in self._tasks.values())) if self._seen else nxt

    def sync(self) -> None:
        """Loop thread: each planned set's core told which set went out last (KernelCyclicSetTask.sync_core)."""
        for task in list(self._tasks.values()):
            if isinstance(task, KernelCyclicSetTask):
                task.sync_core()

    def set_counts(self) -> tuple[int, int, int]:
        """Of the sets (:class:`KernelCyclicSetTask`): (updates, updates placed a set later than
        planned -- the write was slow, a braking set went out first --, sets sent with a spoiled
        sync: the board rejects them)."""
        tasks = [t for t in list(self._tasks.values()) if isinstance(t, KernelCyclicSetTask)]
        return (sum(t.updates for t in tasks), sum(t.bumps for t in tasks), sum(t.spoiled for t in tasks))

    def stats(self) -> dict[int, tuple[int, int, int]]:
        """ID -> (updates, renewals, restarts)."""
        with self._lock:
            return {fid: (t.updates, t.renewals, t.restarts) for fid, t in self._tasks.items()}

    def close(self) -> None:
        with self._lock:
            for task in self._tasks.values():
                try:
                    task.stop()
                except OSError:
                    pass
            self._tasks.clear()
            try:
                self._socket.close()
            except OSError:
                pass


# =============================================================================================
# A set of several IDs in one operation (the arm's joint set)

@dataclass(frozen=True, slots=True)
class CyclicSet:
    """Frames of several IDs that go out in order and change together: the arm's joint set
    (JointCommand_1..6 + ArmSync). ``frame_ids`` in sending order (the last, the set's sync, names
    the kernel's operation); ``period_s`` of the set (each ID once per period); ``count`` sets the
    kernel may send unrenewed; ``slots`` sets in the ring (the alive counter's modulus, 15);
    ``set_id_modulus`` (16).

    ``ring(datas, labels, live) -> [slots x len(frame_ids) bytes]``: the ring of the set the core
    polled (``datas``, one payload per ID); slot ``k`` carries ``labels[k] = (alive counter,
    set id)`` in all its frames; slot ``live`` is the core's set, the others what the core would
    send next (see :class:`KernelCyclicSetTask`). ``poisoned(data)``: a sync's payload with a set
    id no pending target of its set can have (the board rejects that set whole). ``command(datas)``:
    the set without its E2E fields and set id (equal commands: no update). ``label(datas)``: the
    polled set's (alive counter, set id). ``frame_wire_s``: one longest frame's time on the wire.

    Planned rings (``state`` and ``brake`` given): ``ring(datas, labels, live, states)`` encodes
    slot ``k`` from ``states[k]`` (the joints' positions and velocities) instead; ``state(datas)``
    is a polled set's, ``brake(state)`` the one a period later, braking at the joints'
    acceleration limits; ``step(state)`` the core's next set after ``state`` (None: no arm
    command; :meth:`ammr.bridge.core.BridgeCore.arm_step_from`), ``resync(state)`` tells the core
    which set went out where its own would have (:class:`KernelCyclicSetTask`).
    """

    frame_ids: tuple[int, ...]
    period_s: float
    count: int
    slots: int
    set_id_modulus: int
    ring: Callable[[Sequence[bytes], Sequence[tuple[int, int]], int], Sequence[bytes]]
    poisoned: Callable[[bytes], bytes]
    command: Callable[[Sequence[bytes]], Hashable]
    label: Callable[[Sequence[bytes]], tuple[int, int]]
    frame_wire_s: float = 0.0     # one longest frame's time on the wire at the bus's bitrate
    jitter_s: float = 0.0         # the receivers' tolerance on the set's period (0: not known)
    state: Callable[[Sequence[bytes]], Any] | None = None
    brake: Callable[[Any], Any] | None = None
    step: Callable[[Any], Any] | None = None
    resync: Callable[[Any], None] | None = None

    @property
    def frame_id(self) -> int:
        return self.frame_ids[-1]


class KernelCyclicSetTask:
    """One BCM operation that sends a :class:`CyclicSet`'s ring, one frame every ``period / n``.

    Why one operation: the kernel sends the frames of one operation in turn from one array, so the
    seven IDs keep their order and their phase, and one ``TX_SETUP`` replaces them all (python-can's
    tasks are single-ID: this one writes the BCM header with python-can's helpers). The frames of a
    set are paced over the period (1.14 ms apart for seven at 8 ms) instead of a burst: the set
    reaches the board up to a period later than from the loop, the price of a kernel timer.

    The ring keeps the contract's sequence: each set's alive counter and set id one more than the
    last (the counter by its place in the 15-slot array; the set ids re-anchored at every write
    from the set the kernel is sending, so the wrap of 16 ids sits behind it, out of its reach
    within a renewal).

    **Never applied torn.** Linux copies a new array into a running operation frame by frame, its
    timer free to fire in between (Linux 6.1, the kernel here, takes no lock for it), so an update
    could send the first frames of a set from the old array and the rest from the new one. So:

    - *Keep what may be in flight.* The runner reports our frames as the kernel sends them
      (:meth:`seen`, kernel stamps), and where procfs counts them the kernel says how many it
      sent (:func:`_frames_sent`: exact, where our loopback may be read late); the kernel sends
      frame ``i + k`` no sooner than ``k`` frame intervals after frame ``i`` (it re-arms from
      *now*, so it is only ever late). An update puts the core's set in the first slot that
      cannot start before the update lands (``margin_s`` after the call; checked again just
      before the call) and keeps the old bytes of every frame before it: a set in progress is
      finished as it was.
    - *Check, and spoil what may be torn.* If the live slot's first frame may have gone out
      before the array landed (with procfs: it was sent by the time the call came back; else
      it was due by then) and that slot's frames changed, that set may be mixed: its sync (sent
      six intervals later) is rewritten at once with a set id none of its targets has, so the
      board rejects the set whole (counted, ``sync_torn``) instead of applying a mix. (Counted in
      ``spoiled``; ``late_spoils`` if even that rewrite came too late to be sure.)

    **Locked to the loop** (``phase_lock``, :meth:`_lock`): the kernel's interval is trimmed by
    up to 10 % at each update so that its sets keep the loop's rate and each starts ``lead_s``
    after the update that made it; else the timer, only ever late, sends fewer sets than the loop
    makes and its phase drifts through the loop's.

    The other slots hold what the arm board does itself when the syncs stop: the target one
    period along the feed-forward, then still (no feed-forward). A loop late by a period leaves the
    arm where the loop path would have; a hung loop's cycle ends after ``count`` sets as the
    wheels' does (the dead man's handle, module docstring), the arm held meanwhile.
    """

    def __init__(self, bcm_socket, spec: CyclicSet, datas: Sequence[bytes], now: float,
                 margin_s: float | None = None, phase_lock: bool = True) -> None:
        self.spec = spec
        self.frame_id = spec.frame_id
        self.n = len(spec.frame_ids)
        self.size = self.n * spec.slots
        if self.size > 256:
            raise ValueError(f"{self.size} frames in one BCM operation: the kernel takes at most 256")
        self.period_s = float(spec.period_s)
        # the kernel's interval, rounded up to its microseconds: never sooner than the schedule
        self._ival_us = math.ceil(self.period_s / self.n * 1e6 - 1e-6)
        self.ival_s = self._ival_us * 1e-6
        self.count = spec.count * self.n     # in frames
        self.margin_s = self.ival_s if margin_s is None else float(margin_s)
        self.final_margin_s = self.margin_s / 4   # what the call itself may take (checked just before it)
        # The phase lock (_lock): the kernel's interval trimmed by up to this much either way, so
        # its sets keep the loop's rate and start ``lead_s`` after the loop's updates: 10 % of the
        # interval, within half the receivers' tolerance of the set's period (jitter_s, 2 ms for
        # ArmSync: 0.8 ms a set), 4 % where that is not known. The lead: the margin and half a
        # period for the write itself and the loop's lateness (the user-mode kernel, the plant on
        # the same CPU: a write takes 1-9 ms there; with a third of a period, 10-17 % of the
        # updates missed their slot and went a set later).
        self.phase_lock = bool(phase_lock)
        self.nominal_ival_us = self._ival_us
        bound = min(0.1 * self._ival_us, spec.jitter_s / (2 * self.n) * 1e6) if spec.jitter_s > 0 \
            else 0.04 * self._ival_us
        self.max_trim_us = bound if self.phase_lock else 0.0
        self.lead_s = self.margin_s + 0.5 * self.period_s
        self._trim_i_us = 0.0
        # The soonest a frame follows the one before: whatever trim is in effect (the timer
        # re-arms with the interval of the last write, and our loopback may be writes behind).
        self.ival_s = math.floor(self._ival_us - self.max_trim_us) * 1e-6
        self.span_s = self.count * self.ival_s
        # How much sooner than its loopback stamp a frame may have left: a real bus stamps the echo
        # once the frame is on the wire (vcan at once). One longest frame at the bus's bitrate;
        # a frame that also waited behind others for the bus is stamped later still, which this
        # does not cover -- without procfs the spoil check then catches fewer late updates.
        self.stamp_slack_s = float(spec.frame_wire_s)
        self._sock = bcm_socket
        self.renewals = self.restarts = self.updates = self.kept = self.spoiled = self.late_spoils = 0
        self.bumps = 0    # updates put a set later than first planned: the write was slow (_write)
        self._packed: dict[tuple[bytes, ...], bytes] = {}
        self._sent_base: int | None = None   # the kernel's frame count (_frames_sent) at the last start
        self._stop_confirmed = False         # stopped() knew the cycle stopped (the restart it asks for: exact)
        self._frames: list[bytes] = []
        self._labels: list[tuple[int, int]] = []
        self._index: dict[tuple[int, bytes], int] = {}
        # the arrays before it since the start (a few writes' worth: their frames may be read late)
        self._old_indexes: collections.deque[dict[tuple[int, bytes], int]] = collections.deque(maxlen=4)
        self._datas: tuple[bytes, ...] = ()
        # A planned ring (spec.state and spec.brake): each slot's state kept, each set planned
        # from the one the kernel sends before it (_plan).
        self._planned = spec.state is not None and spec.brake is not None
        self._states: list[Any] | None = None
        self._reach_abs = -1
        self._start(datas, now, spec.label(datas))

    # -- the kernel's operation ----------------------------------------------------------------
    def _send(self, flags: int, frames: Sequence[bytes]) -> float:
        """TX_SETUP of the whole array; returns when the call came back (time.monotonic)."""
        return self._send_packed(self._pack(flags, frames))

    def _pack(self, flags: int, frames: Sequence[bytes]) -> bytes:
        from can.interfaces.socketcan import constants
        from can.interfaces.socketcan.socketcan import build_bcm_header

        from ammr.runtime.canbus import pack_classic_frame

        ids, n = self.spec.frame_ids, self.n
        head = build_bcm_header(constants.CAN_BCM_TX_SETUP, flags, self.count if flags & constants.SETTIMER else 0,
                                0, self._ival_us, 0, 0, self.frame_id, len(frames))
        # (each set packed once: a write re-sends mostly the sets of the write before)
        packed = self._packed
        if len(packed) > 4 * self.spec.slots:
            packed.clear()
        body = []
        for k in range(0, len(frames), n):
            key = tuple(frames[k:k + n])
            b = packed.get(key)
            if b is None:
                b = packed[key] = b"".join(pack_classic_frame(ids[i], d) for i, d in enumerate(key))
            body.append(b)
        return head + b"".join(body)

    def _send_packed(self, msg: bytes) -> float:
        from can.interfaces.socketcan.socketcan import send_bcm

        send_bcm(self._sock, msg)
        return time.monotonic()

    def _set(self, frames: list[bytes], labels: list[tuple[int, int]]) -> None:
        self._frames, self._labels = frames, labels
        ids, n = self.spec.frame_ids, self.n
        if self._index:
            self._old_indexes.appendleft(self._index)
        self._index = {(ids[i % n], d): i for i, d in enumerate(frames)}

    def _labels_from(self, slot: int, label: tuple[int, int]) -> list[tuple[int, int]]:
        """Slot ``slot`` gets ``label``; each slot after it (around the ring) one more of each."""
        L, m = self.spec.slots, self.spec.set_id_modulus
        out = [(0, 0)] * L
        for k in range(L):
            out[(slot + k) % L] = ((label[0] + k) % L, (label[1] + k) % m)
        return out

    def _start(self, datas: Sequence[bytes], now: float, label: tuple[int, int]) -> None:
        """(Re)start at the array's first frame (TX_RESET_MULTI_IDX), the core's set in slot 0 with ``label``."""
        from can.interfaces.socketcan import constants

        self._datas = tuple(bytes(d) for d in datas)
        labels = self._labels_from(0, label)
        self._index = {}
        self._old_indexes.clear()     # (a restart's positions count from its first frame)
        states = None
        if self._planned:
            # a restart steps from the last set seen whole (the kernel's cycle has ended: its
            # loopback has been read), else the furthest the cycle can have sent
            base = None
            if self._states is not None:
                c = self._last_complete_set()
                base = self._states[(c if c >= 0 else self._reach_abs // self.n) % self.spec.slots]
            states = self._plan(0, base, step=True)
            self._set(list(self.spec.ring(self._datas, labels, 0, states)), labels)
        else:
            self._set(list(self.spec.ring(self._datas, labels, 0)), labels)
        # (read before the start: it sends frame 0 at once; a restart comes only once the cycle stopped)
        self._sent_base = _frames_sent(self._sock, self.frame_id)
        self._send(constants.SETTIMER | constants.STARTTIMER | constants.TX_RESET_MULTI_IDX, self._frames)
        if states is not None:
            self._commit(states, 0)
        self._last_idx, self._last_t = -1, now - self.ival_s   # frame 0 goes out now
        # Frames counted from this start (absolute, not wrapped): the last one seen, and the
        # furthest the operation can have sent by now, whatever has been seen of it.
        self._last_abs, self._reach_abs = -1, self.count - 1
        self._live_set = self._synced_set = 0   # sets counted from this start: the core's last, the last synced
        self.started_at = self.renewed_at = now

    def seen(self, frame_id: int, data: bytes, t: float) -> bool:
        """One of our frames seen on the bus at ``t`` (kernel stamp): the kernel's position. False
        if it is in none of the arrays written since the cycle started (or restarted).

        (Not only the current array: a frame the kernel sent from an array that a later write
        replaced, read after that write, still tells where the kernel was -- the positions of a
        write are the previous write's. Missing those left the position sets behind, and a
        restart then stepped from a set long sent.)"""
        key = (frame_id, bytes(data))
        i = self._index.get(key)
        if i is None:
            for index in self._old_indexes:
                i = index.get(key)
                if i is not None:
                    break
            else:
                return False
        if t >= self._last_t:
            self._last_abs += (i - self._last_idx) % self.size   # (seen in order: never a lap behind)
            self._last_idx, self._last_t = i, t
        return True

    def _due_s(self, j: int) -> float:
        """The soonest frame ``j`` (unwrapped index after the last seen) can go out."""
        return self._last_t + (j - self._last_idx) * self.ival_s - self.stamp_slack_s

    # -- what the loop calls --------------------------------------------------------------------
    def command_changed(self, datas: Sequence[bytes], now: float, check_running: bool = False) -> None:
        """A new command, placed in the first slot certainly not started (``check_running``:
        after a lapse, restart the cycle if the kernel has ended it)."""
        self._datas = tuple(bytes(d) for d in datas)
        self.updates += 1
        if check_running and not self.remaining():
            self._restart(now, stopped=True)
            return
        self._write(now)

    def _plan(self, live: int, base: Any, step: bool) -> list[Any]:
        """Every slot's state for a ring whose live slot is ``live``: the core's next set after
        ``base`` (the state of the set the kernel sends before it) -- or, with ``step`` False or
        no stepper, the polled set -- then each slot braking from the one before. Why: the
        kernel's timer and the loop are two clocks; a set planned from the one that really goes
        out before it keeps every step on the wire within the joints' limits (first and second
        differences, what the arm board checks) whether the kernel is behind the loop (the core's
        last set not sent yet: replaced by this one) or ahead (held sets sent meanwhile: the
        stream continues from the last of them)."""
        spec, L = self.spec, self.spec.slots
        st = None
        if step and spec.step is not None and base is not None:
            st = spec.step(base)
        if st is None:
            st = spec.state(self._datas) if step or self._states is None else self._states[live]  # type: ignore[misc]
        states = list(self._states) if self._states is not None else [None] * L
        states[live] = st
        # After the live slot: braking -- a late loop slows the arm (the stream picks up from the
        # last braking set sent), a hung one's last sets stop it, and a refusal the core makes
        # meanwhile is never overtaken by motion planned before it. (The core's own next step
        # there instead smoothed a loop a little late, but moved a refused stream one period
        # further than its braking distance: the branch-flip HIL test.)
        # Only as far as this write's count can reach: the slots behind the kernel keep what it
        # sent from them (sync_core reads them back), and are not sent again before the next write.
        for k in range(1, min(L, spec.count + 2)):
            states[(live + k) % L] = spec.brake(states[(live + k - 1) % L])  # type: ignore[misc]
        if None in states:    # (the first ring: every slot something to encode)
            for k in range(spec.count + 2, L):
                states[(live + k) % L] = states[(live + k - 1) % L]
        return states

    def _commit(self, states: list[Any], live: int) -> None:
        self._states = states
        if self.spec.resync is not None:
            self.spec.resync(states[live])

    def _last_complete_set(self) -> int:
        """The last set seen whole (its sync), counted from the start; -1 if none."""
        return (self._last_abs + 1) // self.n - 1

    def sync_core(self) -> None:
        """Loop thread: if the kernel has sent a planned set after the core's last (the loop was
        late: braking sets went out), the core continues from the last one seen -- so what it
        reports and what it stops from is what the arm was last sent."""
        if not self._planned or self.spec.resync is None or self._states is None:
            return
        c = self._last_complete_set()
        if c > self._live_set and c > self._synced_set:
            self._synced_set = c
            self.spec.resync(self._states[c % self.spec.slots])

    def _write(self, now: float, step: bool = True) -> None:
        from can.interfaces.socketcan import constants

        n, L = self.n, self.spec.slots
        last = self._last_idx
        # The first frame the kernel cannot send before this call lands, and the slot it opens:
        # from the clock read now (the loop's ``now`` is its iteration's, ms old on a busy host),
        # the last frame seen and, where procfs counts them, the frames sent but not yet seen.
        t_call = max(now, time.monotonic())
        kernel = self._kernel_last(last)

        def due(j: int) -> float:
            return self._due_s(j) if kernel is None else self._due_given(j, kernel)

        j = last + 1
        while due(j) < t_call + self.margin_s:
            j += 1
        live_abs = -(-j // n)
        if step and self.phase_lock and last >= 0 and t_call - self._last_t < 2 * self.ival_s \
                and (kernel is None or kernel[0] == last):
            # (from the loopback only while it is current: the last frame sent is the last seen)
            self._lock(self._last_t + (live_abs * n - last) * self._ival_us * 1e-6 - t_call)
        cur = max(last, 0) // n % L                   # the slot the kernel is in (or starts with)
        labels = self._labels_from(cur, self._labels[cur]) if self._labels else self._labels_from(0, (0, 0))
        states = None
        old = self._frames
        for _attempt in range(3):
            live = live_abs % L
            if self._planned:
                states = self._plan(live, self._states[(live - 1) % L] if self._states else None, step)
                ring = list(self.spec.ring(self._datas, labels, live, states))
            else:
                ring = list(self.spec.ring(self._datas, labels, live))
            kept = 0
            for k in range(last + 1, live_abs * n):        # maybe in flight: as they were
                i = k % self.size
                if ring[i] != old[i]:
                    ring[i] = old[i]
                    kept += 1
                if states is not None and self._states is not None:
                    states[i // n] = self._states[i // n]   # (and so is what they carry)
            # the array and a fresh count, the timer's phase kept
            msg = self._pack(constants.SETTIMER, ring)
            # (building and packing the ring takes a while on a busy host: still in time for that
            # slot? The kernel's count read again, as late as can be: a loop preempted meanwhile
            # finds the kernel moved on, and what is left before the array lands is the call.)
            if kernel is not None:
                kernel = self._kernel_last(last) or kernel
            if time.monotonic() + self.final_margin_s < due(live_abs * n) or _attempt == 2:
                break
            live_abs += 1
            self.bumps += 1
        t_back = self._send_packed(msg)
        self.kept += kept
        self._set(ring, labels)
        if states is not None:
            self._commit(states, live_abs % L)
            self._live_set = (self._last_abs + live_abs * n - last) // n
        self.renewed_at = now
        # The kernel's next frame when the call landed is at most the first one not due by then
        # (it is only ever late; the margin as for the live slot, for stamps later than the wire),
        # and at most one past the old count's reach (a cycle that has ended does not move); the
        # fresh count runs from there. Where procfs counts, the count read after the call is exact:
        # the kernel's last frame then was sent before or after the array landed, no later.
        back = self._kernel_last(last, clock=False) if kernel is not None else None
        if back is not None:
            k = back[0] + 1
        else:
            k = last + 1
            while self._due_s(k) < t_back + self.margin_s:
                k += 1
        self._reach_abs = min(self._last_abs + k - last, self._reach_abs + 1) + self.count - 1
        first = live_abs * n
        # The live set may be torn if its first frame may have gone out before the array landed:
        # exact with procfs (a frame not yet sent after the call came back is sent from the new
        # array), else from the clock (the frame due by the time the call came back).
        maybe_sent = back[0] >= first if back is not None else t_back >= self._due_s(first)
        if maybe_sent and any(ring[k % self.size] != old[k % self.size] for k in range(first, first + n)):
            # The live set's first frames may have gone out from the old array: spoil its sync.
            sync = first + n - 1
            if states is not None:
                # The board will reject this set: the sets after it continue from the one before
                # it (the last it applies), or the board would see two steps in one.
                live = live_abs % L    # (states are committed: _plan starts from them)
                after = self._plan((live + 1) % L, states[(live - 1) % L], step=True)
                after[live] = states[(live - 1) % L]   # (what the board holds through it: the base after it)
                replanned = list(self.spec.ring(self._datas, labels, (live + 1) % L, after))
                for k in range(last + 1, first + n):     # up to the live set: as written
                    replanned[k % self.size] = ring[k % self.size]
                ring = replanned
                self._commit(after, (live + 1) % L)
                self._live_set += 1
            ring[sync % self.size] = self.spec.poisoned(ring[sync % self.size])
            self._set(ring, labels)
            self.spoiled += 1
            t_spoil = self._send(0, ring)
            after_spoil = self._kernel_last(last, clock=False) if back is not None else None
            if (after_spoil[0] >= sync) if after_spoil is not None else t_spoil >= self._due_s(sync):
                self.late_spoils += 1

    def _lock(self, lead_s: float) -> None:
        """The phase lock: the kernel's interval for the frames after this write, from how long
        after the update (``lead_s``) the set it opens starts. Why: the kernel's timer re-arms
        from when it fired, so it is only ever late (the user-mode kernel: 25-50 us a frame, 3-4 % of
        the sets) and its phase against the loop's drifts -- each time it slips by a set, one of
        the core's sets is replaced unsent and a braking set goes out where an update was due;
        and a set waits up to a period for its slot. Locked, the sets keep the loop's 125/s and
        start ``lead_s`` after the update. A PI controller on the microsecond interval, bounded
        at ``max_trim_us`` (within the receivers' jitter; the arm board's checks read positions
        per nominal period): the phase error closes over ~8 sets, the integral takes up the
        timer's own lateness."""
        err_us = (lead_s - self.lead_s) * 1e6
        kp = 1.0 / (self.n * 8)
        m = self.max_trim_us
        self._trim_i_us = min(m, max(-m, self._trim_i_us + err_us * kp / 8))
        trim_us = min(m, max(-m, err_us * kp + self._trim_i_us))
        self._ival_us = round(self.nominal_ival_us - trim_us)

    def _kernel_last(self, last: int, clock: bool = True) -> tuple[int, float] | None:
        """Where procfs counts the kernel's frames (:func:`_frames_sent`): the last frame it had
        sent, in :meth:`_write`'s numbering (``last`` the last one seen, one more per frame after
        it), and a clock read from before the count (the next frame was not sent by then; NaN
        with ``clock`` False); None without procfs. Why: our loopback may be read late -- a busy
        loop, a burst read at once -- so a position from it alone may be frames behind the
        kernel's; with the count, where an update goes and whether its set may be torn are
        decided on what the kernel did (a spoil then means the kernel had reached that set)."""
        if self._sent_base is None:
            return None
        t = time.monotonic() if clock else math.nan   # (a clock read: 44 us where there is no vDSO)
        sent = _frames_sent(self._sock, self.frame_id)
        if sent is None:
            return None
        return last + max(sent - self._sent_base - 1 - self._last_abs, 0), t

    def _due_given(self, j: int, kernel: tuple[int, float]) -> float:
        """The soonest frame ``j`` can go out, knowing the kernel's last frame (``_kernel_last``):
        a frame sent already is due (-inf); the next one no sooner than the count was read, or
        than the loopback says."""
        k_last, t_read = kernel
        if j <= k_last:
            return -math.inf
        return max(self._due_s(j), t_read + (j - k_last - 1) * self.ival_s)

    def stopped(self, now: float) -> bool:
        """The stall rule's question (nothing of ours seen for 2.5 periods while renewed): has the
        kernel's cycle really stopped, or is only our loopback behind (a loop back from a stall
        reads its socket a burst at a time)? A restart of a cycle still sending cuts the set in
        flight (TX_RESET_MULTI_IDX: its sync never sent) and continues the sequence after the
        furthest the cycle could reach, up to ``count`` frames past what was sent -- beyond the
        board's forward window (6 counters): it rejected every set as a stale copy until its
        watchdog tripped (the user-mode kernel, 2026-12-17).

        Where procfs says how many frames the kernel sent (:func:`_frames_sent`): stopped iff we
        have seen them all. Else ``TX_READ``: 0, it ran out; less than the full count, it is
        sending; the full count is what a stopped cycle whose renewal landed just after its last
        frame reads -- and a running one just rewritten (every period, for a moving arm): taken
        for stopped only after 5 periods without a frame seen. No answer: stopped (as before)."""
        sent = _frames_sent(self._sock, self.frame_id)
        if sent is not None and self._sent_base is not None:
            self._stop_confirmed = sent - self._sent_base - 1 <= self._last_abs
            return self._stop_confirmed
        self._stop_confirmed = False
        left = self.remaining()
        if not left:
            return True
        if left < self.count:
            return False
        return now - self._last_t > 5 * self.period_s

    def _restart(self, now: float, stopped: bool = False) -> None:
        # Continue the sequence after the last set the kernel can have sent (the board's E2E
        # counters and the set ids), with the core's set first. Not after the last one *seen*:
        # our frames' loopback may still be unread when the loop comes back late (a reader
        # thread behind, a burst longer than one read), and a label seen-plus-one would then
        # repeat the counters of sets already sent, which the board rejects as a sequence error.
        # After a cycle that ran out, the bound skips at most the frames between the last write
        # and its landing (a set, within the profile's max delta, behaviour.toml). A restart on
        # the stall rule comes only once stopped() found the cycle stopped; without procfs, a
        # renewal that landed just after the last frame (the timer left stopped) is past the
        # furthest-reach bound by up to the count, and a stall rule fooled while the kernel was in
        # fact sending (TX_READ's full count just after a write, 5 periods unseen) cuts a set:
        # each a sequence error or more (tests/test_bcm_set_sim.py, "tick-first").
        # Where the kernel says how many frames it sent (procfs) and its cycle has stopped, the
        # sequence continues after the last one it sent, exactly: the set it was in gets the next
        # label (its sync, if it was not sent, one step further -- within the window).
        last = self._reach_abs
        if stopped and self._sent_base is not None:
            sent = _frames_sent(self._sock, self.frame_id)
            if sent is not None and sent > self._sent_base:
                last = max(self._last_abs, sent - self._sent_base - 1)
        if self._labels:
            c, sid = self._labels[last % self.size // self.n]
            label = ((c + 1) % self.spec.slots, (sid + 1) % self.spec.set_id_modulus)
        else:
            label = self.spec.label(self._datas)
        self._start(self._datas, now, label)
        self.restarts += 1

    def remaining(self) -> int | None:
        """Frames the kernel may still send (TX_READ), None if unknown."""
        return _tx_read(self._sock, self.frame_id)

    def renew(self, now: float, force_restart: bool = False) -> None:
        """``count`` more frames (the array rewritten: the set ids re-anchored, kept frames
        replaced); restart where the sequence left off if the cycle has ended."""
        if not force_restart and now - self.renewed_at <= (self.count - 2) * self.ival_s:
            left: int | None = 1      # (as DeadMansCyclicTask.renew: two frames certainly still due)
        else:
            left = None if force_restart else self.remaining()
        if not left:
            # (TX_READ's 0: the cycle ran out; a forced one: the stall rule, stopped() asked)
            self._restart(now, stopped=self._stop_confirmed if force_restart else left == 0)
            return
        self._write(now, step=False)   # (no new command: the planned sets stay as they were)
        self.renewals += 1

    def stop(self) -> None:
        from can.interfaces.socketcan.socketcan import build_bcm_tx_delete_header, send_bcm

        send_bcm(self._sock, build_bcm_tx_delete_header(self.frame_id, 0))
