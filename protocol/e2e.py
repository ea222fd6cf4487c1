"""End-to-end protection state machines: the sender's alive counter and the receiver's checker.

AUTOSAR E2E profile 1/2 style, with the spec's ``[e2e]`` settings. The receiver keeps one
:class:`E2EChecker` per protected frame. For each received frame it reports one
:class:`E2EStatus`:

=================  ========  ==========================================================
status             accepted  when
=================  ========  ==========================================================
INITIAL            yes       first frame, or first after a timeout (NO_NEW_DATA)
OK                 yes       counter advanced by 1
OK_SOME_LOST       yes       advanced by 2..max_delta_counter (``lost`` = delta - 1)
REPEATED           no        same counter as the last accepted frame (stale / frozen sender)
WRONG_SEQUENCE     no        advanced by more than max_delta_counter; resynchronises
SYNC               no        one of the ``sync_frames`` consecutive frames after WRONG_SEQUENCE
CRC_ERROR          no        CRC mismatch (corrupt or misrouted frame); state unchanged
NO_NEW_DATA        (poll)    nothing accepted for longer than the frame's timeout
=================  ========  ==========================================================

Pure: time is passed in (``t_s``), never read.
"""

from __future__ import annotations

import enum

__all__ = ["E2EStatus", "ACCEPTED", "E2EChecker"]


class E2EStatus(enum.Enum):
    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"
    INITIAL = "initial"
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong_sequence"
    SYNC = "sync"
    CRC_ERROR = "crc_error"
    NO_NEW_DATA = "no_new_data"

    @property
    def accepted(self) -> bool:
        return self in ACCEPTED


ACCEPTED = frozenset({E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL})

_OK, _LOST, _INIT = E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL
_REP, _WRONG, _SYNC, _CRC, _NND = (E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE, E2EStatus.SYNC,
                                   E2EStatus.CRC_ERROR, E2EStatus.NO_NEW_DATA)


class E2EChecker:
    """Receiver-side check of one protected frame's alive counter (the CRC is checked by the codec).

    Counters (ints, never reset): ``accepted``, ``lost`` (frames inferred missing), ``repeated``,
    ``wrong_sequence``, ``sync``, ``crc_errors``, ``timeouts``. ``status`` is the last result,
    ``last_lost`` the frames lost before the last frame.
    """

    __slots__ = ("modulus", "max_delta", "sync_frames", "timeout_s", "last_counter", "last_t_s", "_sync_left",
                 "status", "last_lost", "accepted", "lost", "repeated", "wrong_sequence", "sync", "crc_errors",
                 "timeouts", "_timed_out")

    def __init__(self, *, modulus: int = 16, max_delta: int = 2, sync_frames: int = 1, timeout_s: float = 0.0) -> None:
        self.modulus = modulus
        self.max_delta = max_delta
        self.sync_frames = sync_frames
        self.timeout_s = timeout_s
        self.last_counter: int | None = None
        self.last_t_s: float | None = None
        self._sync_left = 0
        self._timed_out = False
        self.status: E2EStatus | None = None
        self.last_lost = 0
        self.accepted = self.lost = self.repeated = self.wrong_sequence = 0
        self.sync = self.crc_errors = self.timeouts = 0

    def reset(self) -> None:
        """Forget the sequence (e.g. the sender rebooted): the next frame is INITIAL."""
        self.last_counter = None
        self._sync_left = 0

    def crc_error(self) -> E2EStatus:
        self.crc_errors += 1
        self.status = _CRC
        return _CRC

    def check(self, counter: int, t_s: float | None = None) -> E2EStatus:
        """Judge a frame whose CRC was correct; returns its status and updates the state."""
        last = self.last_counter
        self.last_lost = 0
        if last is None or (t_s is not None and self.timeout_s and self.last_t_s is not None
                            and t_s - self.last_t_s > self.timeout_s):
            status = _INIT
        else:
            delta = (counter - last) % self.modulus
            if delta == 0:
                self.repeated += 1
                self.status = _REP
                return _REP
            if delta > self.max_delta:
                self.wrong_sequence += 1
                self.last_lost = delta - 1
                self.last_counter = counter
                self._sync_left = self.sync_frames
                self.status = _WRONG
                return _WRONG
            if self._sync_left:
                if delta == 1:
                    self._sync_left -= 1
                else:
                    self._sync_left = self.sync_frames
                self.sync += 1
                self.last_counter = counter
                self.status = _SYNC
                return _SYNC
            if delta == 1:
                status = _OK
            else:
                status = _LOST
                self.last_lost = delta - 1
                self.lost += delta - 1
        self.last_counter = counter
        self.last_t_s = t_s
        self._timed_out = False
        self.accepted += 1
        self.status = status
        return status

    def poll(self, t_s: float) -> E2EStatus | None:
        """NO_NEW_DATA once per silence longer than ``timeout_s``; None while data is fresh."""
        if self.timeout_s and self.last_t_s is not None and t_s - self.last_t_s > self.timeout_s:
            if not self._timed_out:
                self._timed_out = True
                self.timeouts += 1
            self.status = _NND
            return _NND
        return None
