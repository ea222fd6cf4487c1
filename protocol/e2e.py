"""End-to-end protection state machines: the sender's alive counter and the receiver's checker.

AUTOSAR E2E Profile 1 (E2E_P01) state machine, with the spec's ``[e2e]`` settings. The receiver keeps one
:class:`E2EChecker` per protected frame. For each received frame it reports one
:class:`E2EStatus`:

=================  ========  ==========================================================
status             accepted  when
=================  ========  ==========================================================
INITIAL            yes       first frame, or first after a timeout (NO_NEW_DATA)
OK                 yes       counter advanced by 1
OK_SOME_LOST       yes       advanced by 2..max_delta_counter (``lost`` = delta - 1)
REPEATED           no        same counter as the last accepted frame (stale / frozen sender)
WRONG_SEQUENCE     no        advanced by more than max_delta_counter; resynchronises (``resync``), or,
                             with ``resync=False`` (a forward window: event frames), a stale
                             frame that changes nothing
SYNC               no        one of the ``sync_frames`` consecutive frames after WRONG_SEQUENCE
CRC_ERROR          no        CRC mismatch (corrupt or misrouted frame); state unchanged
NO_NEW_DATA        (poll)    nothing accepted for longer than the frame's timeout
=================  ========  ==========================================================

Freshness (``period_s`` > 0, the periodic command frames): a periodic sender sends one counter
per period, so a frame ``delta`` counters after the last accepted one cannot arrive sooner than
``delta`` periods after it, less ``tolerance_s``. The reference is the sender's schedule, not
the last arrival: ``_ref`` is the earliest phase seen (on each accepted frame
``_ref = min(_ref + delta * period_s, t)``, reset to the arrival of an INITIAL frame), so a late
frame does not make the next on-time one look early, a burst of held frames is accepted in order,
and a clock drift either way is followed. A frame arriving earlier than ``_ref + delta *
period_s - tolerance_s`` is a stale copy: WRONG_SEQUENCE, nothing changes (as with
``resync=False``). Only a copy delayed by a whole number of counter wraps and arriving within
``tolerance_s`` before the genuine frame is indistinguishable (behaviour.toml [e2e]). When the
schedule itself moves earlier (a transport delay ends), the old schedule goes silent: a frame
early for it is accepted once nothing was accepted for two periods plus the tolerance, and the
reference re-anchors there (a copy can only win that way if two genuine frames were lost).

Pure: time is passed in (``t_s``), never read.
"""

from __future__ import annotations

import enum

from ammr.errors import ConfigError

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


_NEG_INF = float("-inf")


class E2EChecker:
    """Receiver-side check of one protected frame's alive counter (the CRC is checked by the codec).

    Counters (ints, never reset): ``accepted``, ``lost`` (frames inferred missing), ``repeated``,
    ``wrong_sequence``, ``sync``, ``crc_errors``, ``timeouts`` (NO_NEW_DATA periods seen by
    :meth:`poll`, once per silence). ``status`` is the last result, ``last_lost`` the frames lost
    before the last frame, ``last_counter`` the last counter taken into the sequence, ``last_t_s``
    the time of the last accepted frame (``None`` if it came without a time: ``t_s=None`` skips
    the timeout check). The C checker in ``firmware_spec/c/ammr_e2e.c`` mirrors these semantics
    and is cross-checked against traces of this class.

    Internally ``_t`` is the time of the last accepted frame (-inf when unknown) and ``_expect``
    the one counter value whose frame is plainly OK next *and* changes nothing but the sequence
    position: it is set only while ``status`` is OK, ``last_lost`` 0 and no resynchronisation or
    timeout is pending, and is -1 otherwise (first frame, after any other status). The codec's
    compiled decoders inline that common case (:meth:`inline_source`: four stores) and call
    :meth:`check` for every other one; the tests drive both forms with the same sequences and
    compare every attribute.
    """

    __slots__ = ("modulus", "max_delta", "sync_frames", "timeout_s", "last_counter", "_t", "_sync_left",
                 "status", "last_lost", "accepted", "lost", "repeated", "wrong_sequence", "sync", "crc_errors",
                 "timeouts", "_timed_out", "_expect", "_next", "resync", "period_s", "tolerance_s", "_ref")

    def __init__(self, *, modulus: int = 16, max_delta: int = 2, sync_frames: int = 1, timeout_s: float = 0.0,
                 resync: bool = True, period_s: float = 0.0, tolerance_s: float = 0.0) -> None:
        for name, value, ok, need in (("modulus", modulus, modulus >= 2, ">= 2"),
                                      ("max_delta", max_delta, 1 <= max_delta < modulus, f"in 1..{modulus - 1}"),
                                      ("sync_frames", sync_frames, sync_frames >= 0, ">= 0"),
                                      ("timeout_s", timeout_s, timeout_s >= 0, ">= 0 (0: no timeout)"),
                                      ("period_s", period_s, period_s >= 0, ">= 0 (0: no freshness rule)"),
                                      ("tolerance_s", tolerance_s, 0 <= tolerance_s < max(period_s, 1e-300)
                                       or (period_s == 0 and tolerance_s == 0), "in [0, period_s)")):
            if not ok:
                raise ConfigError(f"E2EChecker: {name} = {value!r} must be {need}", field=name, value=value)
        self.modulus = modulus
        self.max_delta = max_delta
        self.sync_frames = sync_frames
        self.timeout_s = timeout_s
        # False: a step beyond max_delta is a stale frame (a copy of one already seen), rejected
        # without moving the sequence, so it cannot make the next genuine frame a SYNC.
        self.resync = bool(resync)
        self.period_s = period_s
        self.tolerance_s = tolerance_s
        self._ref = _NEG_INF      # the sender's earliest schedule phase (freshness rule)
        self._next = tuple((c + 1) % modulus for c in range(modulus))
        self.last_counter: int | None = None
        self._t = _NEG_INF
        self._sync_left = 0
        self._timed_out = False
        self._expect = -1
        self.status: E2EStatus | None = None
        self.last_lost = 0
        self.accepted = self.lost = self.repeated = self.wrong_sequence = 0
        self.sync = self.crc_errors = self.timeouts = 0

    @property
    def last_t_s(self) -> float | None:
        """Time of the last accepted frame; None before the first, or if it came without a time."""
        return None if self._t == _NEG_INF else self._t

    def reset(self) -> None:
        """Forget the sequence (e.g. the sender rebooted): the next frame is INITIAL."""
        self.last_counter = None
        self._ref = _NEG_INF
        self._sync_left = 0
        self._expect = -1

    def crc_error(self) -> E2EStatus:
        """Count a frame rejected for its CRC; the sequence state does not change."""
        self.crc_errors += 1
        self.status = _CRC
        self._expect = -1  # the next frame must set status again: not the inline case
        return _CRC

    def _expired(self, t_s: float | None) -> bool:
        return (t_s is not None and bool(self.timeout_s) and self._t != _NEG_INF
                and t_s - self._t > self.timeout_s)

    def check(self, counter: int, t_s: float | None = None) -> E2EStatus:
        """Judge a frame whose CRC was correct; returns its status and updates the state."""
        last = self.last_counter
        self.last_lost = 0
        if last is None or self._expired(t_s):
            status = _INIT
            self._sync_left = 0   # a fresh start: a resynchronisation from before the silence is void
        else:
            delta = (counter - last) % self.modulus
            if delta == 0:
                self.repeated += 1
                self.status = _REP
                self._expect = -1
                return _REP
            if (self.period_s and t_s is not None and delta <= self.max_delta
                    and t_s - self._ref < delta * self.period_s - self.tolerance_s
                    and t_s - self._t <= 2.0 * self.period_s + self.tolerance_s):
                # Sooner than the sender can have sent it: a stale copy (module docstring).
                self.wrong_sequence += 1
                self._expect = -1
                self.status = _WRONG
                return _WRONG
            if delta > self.max_delta:
                self.wrong_sequence += 1
                if not self.resync:
                    self._expect = -1
                    self.status = _WRONG
                    return _WRONG
                self.last_lost = delta - 1
                self.last_counter = counter
                self._ref = _NEG_INF
                self._sync_left = self.sync_frames
                self._expect = -1
                self.status = _WRONG
                return _WRONG
            if self._sync_left:
                if delta == 1:
                    self._sync_left -= 1
                else:
                    self._sync_left = self.sync_frames
                self.sync += 1
                self.last_counter = counter
                self._expect = -1
                self.status = _SYNC
                return _SYNC
            if delta == 1:
                status = _OK
            else:
                status = _LOST
                self.last_lost = delta - 1
                self.lost += delta - 1
        if self.period_s:
            if t_s is None:
                self._ref = _NEG_INF
            elif status is _INIT or self._ref == _NEG_INF:
                self._ref = t_s
            else:
                nxt = self._ref + ((counter - last) % self.modulus) * self.period_s  # type: ignore[operator]
                self._ref = nxt if nxt < t_s else t_s
        self.last_counter = counter
        self._expect = self._next[counter] if status is _OK and not self._sync_left else -1
        self._t = _NEG_INF if t_s is None else t_s
        self._timed_out = False
        self.accepted += 1
        self.status = status
        return status

    def poll(self, t_s: float) -> E2EStatus | None:
        """NO_NEW_DATA while nothing was accepted for longer than ``timeout_s``; None while fresh.

        The silence is counted once (``timeouts``); a frame after it starts a new sequence (INITIAL).
        """
        if self._expired(t_s):
            if not self._timed_out:
                self._timed_out = True
                self.timeouts += 1
            self._expect = -1
            self.status = _NND
            return _NND
        return None

    # -- the compiled form ----------------------------------------------------------------
    def inline_source(self, name: str, counter: str, t: str, slow: str, indent: str = "    ") -> str:
        """Python source checking local ``counter`` received at ``t`` against the checker bound to ``name``.

        The plainly-OK case (``counter == _expect``, not timed out) updates the state in place
        exactly as :meth:`check` would; every other case runs the expression ``slow`` (which calls
        :meth:`check` and raises if the frame is not accepted). The globals it needs are
        :meth:`inline_namespace`.
        """
        n, c = name, counter
        ok = [f"    {n}.last_counter = {c}", f"    {n}._expect = _E2E_NEXT[{c}]", f"    {n}.accepted += 1"]
        lines = [f"if {c} != {n}._expect:", f"    {slow}"]
        if self.period_s:
            # Freshness: on time for its schedule (module docstring); the reference follows.
            P, early = self.period_s, self.period_s - self.tolerance_s
            fresh = f"{t} - {n}._ref >= {early!r}"
            if self.timeout_s:
                fresh = f"{t} - {n}._t <= {self.timeout_s!r} and {fresh}"
            lines += [f"elif {t} is None:", *ok, f"    {n}._t = {n}._ref = _E2E_NO_TIME",
                      f"elif {fresh}:", *ok, f"    {n}._t = {t}", f"    _e2e_r = {n}._ref + {P!r}",
                      f"    {n}._ref = _e2e_r if _E2E_NO_TIME < _e2e_r < {t} else {t}",
                      "else:", f"    {slow}"]
        elif self.timeout_s:
            lines += [f"elif {t} is None:", *ok, f"    {n}._t = _E2E_NO_TIME",
                      f"elif {t} - {n}._t <= {self.timeout_s!r}:", *ok, f"    {n}._t = {t}",
                      "else:", f"    {slow}"]
        else:
            lines += ["else:", *ok, f"    {n}._t = _E2E_NO_TIME if {t} is None else {t}"]
        return "".join(f"{indent}{line}\n" for line in lines)

    def inline_namespace(self) -> dict[str, object]:
        """The globals :meth:`inline_source` refers to."""
        return {"_E2E_NEXT": self._next, "_E2E_NO_TIME": _NEG_INF}
