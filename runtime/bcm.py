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
it is being renewed is restarted (:meth:`KernelCyclicTx._stalled`).

Limits: one BCM operation per CAN ID (python-can's tasks are single-ID). The arm's joint set
(JointCommand_1..6 + ArmSync) is several IDs that must go out in order and change together, so
it stays on the user-space loop (see the module docstring of the bridge runtime).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass

import can

__all__ = ["CyclicFrame", "DeadMansCyclicTask", "KernelCyclicTx", "bcm_available"]


_TX_STATUS = 8   # linux/can/bcm.h: the reply to TX_READ (python-can's constants stop at the requests)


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
        import ctypes
        import socket as _socket

        from can.interfaces.socketcan import constants
        from can.interfaces.socketcan.socketcan import BcmMsgHead, build_bcm_header

        sock = self._task.bcm_socket
        sock.send(build_bcm_header(constants.CAN_BCM_TX_READ, 0, 0, 0, 0, 0, 0, self.frame_id, 0))
        try:   # the kernel queues the TX_STATUS reply before send() returns
            reply = sock.recv(4096, _socket.MSG_DONTWAIT)
        except BlockingIOError:  # pragma: no cover
            return None
        size = ctypes.sizeof(BcmMsgHead)
        if len(reply) < size:  # pragma: no cover
            return None
        head = BcmMsgHead.from_buffer_copy(reply[:size])
        return int(head.count) if head.opcode == _TX_STATUS else None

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

    def __init__(self, bus: can.BusABC, frames: Mapping[int, CyclicFrame]) -> None:
        from can.interfaces.socketcan.socketcan import create_bcm_socket

        self.frames = dict(frames)
        self.ids = frozenset(self.frames)
        self._socket = create_bcm_socket(bus.channel)
        self._tasks: dict[int, DeadMansCyclicTask] = {}
        self._last: dict[int, bytes] = {}
        self._lock = threading.Lock()
        self._next_renew = math.inf
        self._offered: dict[int, float] = {}    # ID -> when the core last produced it
        self._lapsed: set[int] = set()          # IDs the core stopped producing: no more renewals
        self._seen: dict[int, float] = {}       # ID -> when its last frame from the kernel was seen (seen())
        self.stalls = 0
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
        spec = self.frames[frame_id]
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

    def seen(self, frame_id: int, t: float) -> None:
        """One of our frames, sent by the kernel, seen on the bus at ``t`` (our raw socket's loopback)."""
        self._seen[frame_id] = t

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
        return t.renewed_at + t.count * t.period_s / 3.0

    def tick(self, now: float | None = None) -> None:
        """Renew every task due (a third of its count used up). Cheap when nothing is due."""
        now = time.monotonic() if now is None else now
        if now < self._next_renew:
            return
        with self._lock:
            nxt = math.inf
            for fid, task in self._tasks.items():
                if fid in self._lapsed:
                    continue
                stalled = self._stalled(fid, task, now)
                if now >= self._due(fid) or stalled:
                    if now - self._offered.get(fid, -math.inf) > task.count * task.period_s:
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
