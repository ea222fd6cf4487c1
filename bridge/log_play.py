"""Timed playback of a log's raw CAN frames onto a bus (``ammr log play``), like can-utils'
``canplayer`` and ``rosbag play``: a field session drives a bench.

Two parts. :func:`select_frames` picks the frames (a time window in the recording's ``t_s``, by
board -- the spec's sender of each ID: ``wheel``, ``arm``, ``sensor``, ``host`` -- and by
direction) and :func:`schedule` turns them into send offsets (``(t_s - t_start) / speed``): pure,
no clock. :class:`Player` sends them on python-can buses at those offsets from a monotonic clock
(sleep until ~1 ms before, then a short spin, the way the realtime runner meets its deadlines),
never ahead of time and never reordered; a frame that comes late is sent at once and counted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from ammr.errors import InputError

__all__ = ["PlayStats", "Player", "select_frames", "schedule"]


def select_frames(frames: Iterable[Any], spec: Any, *, start_s: float | None = None, end_s: float | None = None,
                  boards: Sequence[str] | None = None, directions: Sequence[str] = ("rx", "tx"),
                  buses: Sequence[str] | None = None) -> list[Any]:
    """The :class:`~ammr.bridge.log_reader.CanRecord` s of ``frames`` inside ``[start_s,
    end_s]`` (recording time), sent by one of ``boards`` (spec node names; an ID the spec does
    not know belongs to board "?"), in ``directions``, on ``buses``."""
    known = set(spec.nodes) | {"?"}
    if boards is not None:
        bad = [b for b in boards if b not in known]
        if bad:
            raise InputError(f"--board {bad[0]!r}: not a node of the spec ({', '.join(sorted(known))})", field="board",
                             value=bad[0])
    for d in directions:
        if d not in ("rx", "tx"):
            raise InputError(f"direction {d!r}: must be rx or tx", field="direction", value=d)
    if start_s is not None and end_s is not None and end_s < start_s:
        raise InputError(f"--end {end_s} is before --start {start_s}", field="end", value=end_s)
    sender = {f.frame_id: f.sender for f in spec.frames.values()}
    want_b = None if boards is None else frozenset(boards)
    want_d = frozenset(directions)
    want_bus = None if buses is None else frozenset(buses)
    out = []
    for fr in frames:
        if start_s is not None and fr.t_s < start_s:
            continue
        if end_s is not None and fr.t_s > end_s:
            continue
        if fr.direction not in want_d or (want_bus is not None and fr.bus not in want_bus):
            continue
        if want_b is not None and sender.get(fr.arbitration_id, "?") not in want_b:
            continue
        out.append(fr)
    return out


def schedule(frames: Sequence[Any], speed: float = 1.0) -> list[tuple[float, Any]]:
    """``[(offset_s, frame)]``: each frame's send time after the first, at ``speed`` x the
    recorded pace (2.0: twice as fast). Frames keep the log's order (ties and any backwards step
    of the recorded time are sent in order, never earlier than the one before)."""
    if not (isinstance(speed, (int, float)) and not isinstance(speed, bool) and math.isfinite(speed) and speed > 0):
        raise InputError(f"--speed {speed!r}: must be a factor > 0", field="speed", value=speed)
    if not frames:
        return []
    t0 = frames[0].t_s
    out = []
    last = 0.0
    for fr in frames:
        off = max(last, (fr.t_s - t0) / speed)
        out.append((off, fr))
        last = off
    return out


@dataclass
class PlayStats:
    sent: int = 0
    errors: int = 0                    # sends that raised (bus full, bus down): counted, skipped
    late: int = 0                      # sent more than late_s after their time
    max_late_s: float = 0.0
    lateness_s: list = field(default_factory=list)   # per frame: actual - planned offset
    duration_s: float = 0.0


class Player:
    """Sends a :func:`schedule` on python-can buses. ``buses``: the log's bus name -> an open
    ``can.BusABC``. ``clock``/``sleep`` are injectable (a test drives a fake clock)."""

    def __init__(self, buses: dict[str, Any], *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, spin_s: float = 0.001, late_s: float = 0.005) -> None:
        self.buses = buses
        self.clock = clock
        self.sleep = sleep
        self.spin_s = spin_s
        self.late_s = late_s

    def play(self, plan: Sequence[tuple[float, Any]], *, keep_lateness: bool = True,
             stop: Callable[[], bool] = lambda: False) -> PlayStats:
        """Send ``plan`` (offsets from now); ``stop()`` is asked before each frame (Ctrl-C)."""
        import can

        st = PlayStats()
        clock, sleep, spin = self.clock, self.sleep, self.spin_s
        t_start = clock()
        for off, fr in plan:
            if stop():
                break
            bus = self.buses.get(fr.bus)
            if bus is None:
                raise InputError(f"frame on bus {fr.bus!r}: no bus given for it (have {', '.join(self.buses)})",
                                 field="channel", value=fr.bus)
            msg = can.Message(arbitration_id=fr.arbitration_id, data=fr.data, is_extended_id=fr.is_extended,
                              dlc=len(fr.data))
            due = t_start + off
            while True:
                now = clock()
                wait = due - now
                if wait <= 0:
                    break
                if wait > spin:
                    sleep(wait - spin)
                # within spin_s: loop on the clock (a sleep of < 1 ms overshoots on a busy machine)
            try:
                bus.send(msg)
            except can.CanError:
                st.errors += 1
                continue
            late = clock() - due
            st.sent += 1
            if keep_lateness:
                st.lateness_s.append(late)
            if late > self.late_s:
                st.late += 1
            st.max_late_s = max(st.max_late_s, late)
        st.duration_s = clock() - t_start
        return st
