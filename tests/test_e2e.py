"""E2E protection: the receiver's state machine on its own, and through the codec.

The checker follows AUTOSAR E2E Profile 1 with the spec's settings (modulus 15, max delta 2,
one sync frame). The codec's compiled decoders inline the checker's plainly-OK case; the last
tests drive the same random sequences through the codec and through ``E2EChecker.check`` and
require identical states after every step.
"""

from __future__ import annotations

import math
import random

import pytest

from ammr.errors import CrcError, E2EError, EncodeError, RemoteProtocolError, SequenceError
from ammr.protocol.codec import Codec
from ammr.protocol.crc import e2e_crc
from ammr.protocol.e2e import ACCEPTED, E2EChecker, E2EStatus
from ammr.protocol.messages import ArmSync, Heartbeat, JointCommand, NodeState, WheelCommand, WheelSpeeds

S = E2EStatus
PUBLIC = ("status", "last_lost", "last_counter", "last_t_s", "accepted", "lost", "repeated", "wrong_sequence",
          "sync", "crc_errors", "timeouts")


def state(c: E2EChecker) -> dict:
    return {k: getattr(c, k) for k in PUBLIC}


def run(c: E2EChecker, counters, t_s=None) -> list[E2EStatus]:
    return [c.check(k, t_s) for k in counters]


# -- the state machine --------------------------------------------------------------------------

def test_first_frame_is_initial_then_ok() -> None:
    c = E2EChecker()
    assert c.status is None and c.last_counter is None and c.last_t_s is None
    assert run(c, [7, 8, 9]) == [S.INITIAL, S.OK, S.OK]
    assert (c.accepted, c.lost, c.last_counter, c.status) == (3, 0, 9, S.OK)


def test_wrap_15_to_0_is_ok() -> None:
    c = E2EChecker()
    assert run(c, [14, 15, 0, 1]) == [S.INITIAL, S.OK, S.OK, S.OK]
    assert run(c, [3]) == [S.OK_SOME_LOST]   # 1 -> 3 across nothing special: one lost
    c2 = E2EChecker()
    assert run(c2, [15, 1]) == [S.INITIAL, S.OK_SOME_LOST] and c2.last_lost == 1   # 15 -> 1 wraps; 0 was lost


def test_ok_some_lost_counts_the_lost_frames() -> None:
    c = E2EChecker(max_delta=3)
    assert run(c, [0, 2]) == [S.INITIAL, S.OK_SOME_LOST]
    assert (c.last_lost, c.lost) == (1, 1)
    assert run(c, [5]) == [S.OK_SOME_LOST]
    assert (c.last_lost, c.lost, c.accepted) == (2, 3, 3)
    assert run(c, [6]) == [S.OK] and c.last_lost == 0 and c.lost == 3


def test_repeated_is_rejected_and_changes_nothing_else() -> None:
    c = E2EChecker()
    run(c, [4, 5])
    before = state(c)
    assert c.check(5) is S.REPEATED
    assert c.repeated == 1 and c.status is S.REPEATED and c.last_counter == 5 and c.accepted == before["accepted"]
    assert c.check(6) is S.OK and c.accepted == before["accepted"] + 1


def test_wrong_sequence_then_sync_then_ok() -> None:
    c = E2EChecker()                       # max_delta 2, sync_frames 1
    run(c, [0, 1])
    assert c.check(5) is S.WRONG_SEQUENCE
    assert (c.wrong_sequence, c.last_lost, c.last_counter, c.accepted) == (1, 3, 5, 2)
    assert c.check(6) is S.SYNC and c.sync == 1     # one consecutive frame resynchronises ...
    assert c.check(7) is S.OK and c.accepted == 3   # ... then frames are accepted again
    assert S.WRONG_SEQUENCE not in ACCEPTED and S.SYNC not in ACCEPTED


def test_sync_needs_consecutive_frames() -> None:
    c = E2EChecker(sync_frames=2)
    run(c, [0])
    assert c.check(8) is S.WRONG_SEQUENCE
    assert run(c, [9, 11, 12, 13, 14]) == [S.SYNC, S.SYNC, S.SYNC, S.SYNC, S.OK]   # the jump by 2 restarts the count
    assert c.sync == 4
    c.check(14)
    assert c.status is S.REPEATED
    assert c.check(2) is S.WRONG_SEQUENCE and c.wrong_sequence == 2


def test_sync_frames_zero_accepts_right_after_a_wrong_sequence() -> None:
    c = E2EChecker(sync_frames=0)
    run(c, [0])
    assert run(c, [6, 7]) == [S.WRONG_SEQUENCE, S.OK]


def test_max_delta_boundary() -> None:
    c = E2EChecker(max_delta=2)
    assert run(c, [0, 2, 5]) == [S.INITIAL, S.OK_SOME_LOST, S.WRONG_SEQUENCE]
    c1 = E2EChecker(max_delta=1)
    assert run(c1, [0, 2]) == [S.INITIAL, S.WRONG_SEQUENCE]
    c14 = E2EChecker(max_delta=14, sync_frames=0)
    assert run(c14, [0, 14, 13]) == [S.INITIAL, S.OK_SOME_LOST, S.WRONG_SEQUENCE]  # 14 -> 13 is +15 (mod 16)
    assert c14.last_lost == 14


def test_crc_errors_do_not_change_the_sequence() -> None:
    c = E2EChecker()
    run(c, [3, 4])
    assert c.crc_error() is S.CRC_ERROR
    assert c.crc_error() is S.CRC_ERROR
    assert (c.crc_errors, c.status, c.last_counter, c.accepted) == (2, S.CRC_ERROR, 4, 2)
    assert c.check(5) is S.OK


def test_timeout_poll_no_new_data_then_initial() -> None:
    c = E2EChecker(timeout_s=0.05)
    assert c.poll(1.0) is None              # nothing received yet: no timeout to report
    run(c, [0], t_s=1.0)
    assert c.last_t_s == 1.0
    assert c.poll(1.04) is None and c.poll(1.0499) is None   # not longer than the timeout yet
    assert c.poll(1.0501) is S.NO_NEW_DATA and c.timeouts == 1 and c.status is S.NO_NEW_DATA
    assert c.poll(1.2) is S.NO_NEW_DATA and c.timeouts == 1   # one silence, counted once
    assert c.check(1, 1.21) is S.INITIAL    # in sequence, but the sequence timed out
    assert c.check(2, 1.22) is S.OK
    assert c.poll(1.3) is S.NO_NEW_DATA and c.timeouts == 2


def test_timeout_without_poll_restarts_the_sequence() -> None:
    c = E2EChecker(timeout_s=0.05)
    run(c, [0], t_s=0.0)
    assert c.check(1, 0.2) is S.INITIAL
    assert c.check(2, 0.21) is S.OK
    assert c.check(3, None) is S.OK         # no time: no timeout check
    assert c.last_t_s is None
    assert c.check(4, 5.0) is S.OK          # the last accepted frame had no time: nothing to compare with


def test_no_timeout_configured_never_times_out() -> None:
    c = E2EChecker(timeout_s=0.0)
    run(c, [0], t_s=0.0)
    assert c.poll(1e9) is None
    assert c.check(1, 1e9) is S.OK


def test_reset_starts_a_new_sequence() -> None:
    c = E2EChecker()
    run(c, [0, 1])
    c.reset()
    assert c.last_counter is None
    assert c.check(9) is S.INITIAL and c.accepted == 3


def test_bad_settings_are_rejected() -> None:
    from ammr.errors import ConfigError

    for kw in ({"modulus": 1}, {"max_delta": 0}, {"max_delta": 16}, {"sync_frames": -1}, {"timeout_s": -1.0},
               {"timeout_s": math.nan}):
        with pytest.raises(ConfigError) as ei:
            E2EChecker(**kw)
        (name, value), = kw.items()
        assert ei.value.field == name and f"{name} = {value!r}" in str(ei.value)
        assert isinstance(ei.value, ValueError)


def test_status_accepted_property() -> None:
    assert {s for s in S if s.accepted} == {S.OK, S.OK_SOME_LOST, S.INITIAL} == set(ACCEPTED)


# -- through the codec ------------------------------------------------------------------------

def test_encode_increments_the_counter_and_wraps(codec: Codec) -> None:
    counters = [codec.encode(ArmSync(set_id=1, joint_mask=0x3F))[1][1] & 0x0F for _ in range(20)]
    assert counters == [*range(15), 0, 1, 2, 3, 4]   # E2E Profile 1: 0..14, never 15
    assert codec.tx_counters["ArmSync"] == [5]
    # Each protected frame has its own counter.
    assert codec.encode(WheelCommand(0.0, 0.0, 0.0, 0.0))[1][1] & 0x0F == 0


def test_counter_override_leaves_the_own_counter_alone(codec: Codec) -> None:
    _, data = codec.encode(ArmSync(1, 1), counter=9)
    assert data[1] & 0x0F == 9
    assert codec.encode(ArmSync(1, 1))[1][1] & 0x0F == 0
    for bad in (15, 16, -1, 1.0, "3", True):
        with pytest.raises(EncodeError) as ei:
            codec.encode(ArmSync(1, 1), counter=bad)
        assert ei.value.field == "counter" and "0x246" in str(ei.value) and "0..14" in str(ei.value)
    with pytest.raises(EncodeError, match="no E2E counter") as ei:
        codec.encode(WheelSpeeds(0.0, 0.0, 0.0, 0.0), counter=1)
    assert ei.value.field == "counter" and ei.value.frame_id == 0x320


def test_decode_checks_the_sequence(spec) -> None:
    # A frame with the resynchronising rule (the heartbeats; the command frames have a forward
    # window and the freshness rule, tests/test_stale_commands.py).
    tx, rx = Codec(spec), Codec(spec)
    m = Heartbeat(node=0, node_state=NodeState.OPERATIONAL, uptime_s=1.0, can_tx_errors=0, can_rx_errors=0)
    fid, d0 = tx.encode(m)
    assert rx.decode(fid, d0, 0.0) == m
    assert rx.checkers["Heartbeat_Host"].status is S.INITIAL
    with pytest.raises(SequenceError) as ei:
        rx.decode(fid, d0, 0.001)                         # the same frame again
    err = ei.value
    assert err.status is S.REPEATED and err.frame_id == 0x600 and err.field == "counter" and err.value == 0
    assert isinstance(err, E2EError) and isinstance(err, RemoteProtocolError)
    assert "0x600" in str(err) and "repeated" in str(err)
    _, d1 = tx.encode(m)
    assert rx.decode(fid, d1, 0.1) == m and rx.checkers["Heartbeat_Host"].status is S.OK
    for _ in range(5):
        tx.encode(m)                                      # five frames lost on the way
    _, d7 = tx.encode(m)
    with pytest.raises(SequenceError) as ei:
        rx.decode(fid, d7, 0.2)
    assert ei.value.status is S.WRONG_SEQUENCE and ei.value.lost == 5 and "from 1 to 7" in str(ei.value)
    _, d8 = tx.encode(m)
    with pytest.raises(SequenceError) as ei:
        rx.decode(fid, d8, 0.3)
    assert ei.value.status is S.SYNC
    _, d9 = tx.encode(m)
    assert rx.decode(fid, d9, 0.4) == m
    c = rx.checkers["Heartbeat_Host"]
    assert (c.accepted, c.repeated, c.wrong_sequence, c.sync) == (3, 1, 1, 1)
    assert rx.checkers["Heartbeat_Wheel"].accepted == 0   # one checker per frame


def test_a_corrupt_byte_raises_crc_error_and_keeps_the_state(spec) -> None:
    tx, rx = Codec(spec), Codec(spec)
    m = WheelCommand(1.0, -1.0, 0.5, -0.5)
    fid, d0 = tx.encode(m)
    rx.decode(fid, d0)
    _, d1 = tx.encode(m)
    for i in range(8):
        for bit in (0x01, 0x80):
            bad = bytearray(d1)
            bad[i] ^= bit
            with pytest.raises(CrcError) as ei:
                rx.decode(fid, bytes(bad))
            err = ei.value
            assert err.frame_id == 0x220 and err.field == "crc" and err.value == bad[0] and err.status is S.CRC_ERROR
            assert "0x220" in str(err) and "0x0B70" in str(err)
    c = rx.checkers["WheelCommand"]
    assert c.crc_errors == 16 and c.accepted == 1 and c.status is S.CRC_ERROR
    assert rx.decode(fid, d1) == m and c.status is S.OK


def test_crc_binds_the_data_id(spec) -> None:
    # A frame of JointCommand_1 put on JointCommand_2's ID fails: the data IDs differ.
    tx, rx = Codec(spec), Codec(spec)
    _, data = tx.encode(JointCommand(1, 0, 0.0, 0.0))
    with pytest.raises(CrcError):
        rx.decode(0x241, data)


def test_timeouts_through_the_codec(spec) -> None:
    tx, rx = Codec(spec), Codec(spec)
    m = WheelCommand(0.0, 0.0, 0.0, 0.0)
    rx.decode(*tx.encode(m), 0.0)
    assert rx.e2e_poll(0.04) == []
    assert "WheelCommand" in rx.e2e_poll(0.051)
    assert rx.checkers["WheelCommand"].timeouts == 1
    rx.decode(*tx.encode(m), 0.06)
    assert rx.checkers["WheelCommand"].status is S.INITIAL
    rx.reset_e2e(["WheelCommand"])
    rx.decode(*tx.encode(m), 0.07)
    assert rx.checkers["WheelCommand"].status is S.INITIAL
    rx.reset_e2e()
    assert all(c.last_counter is None for c in rx.checkers.values())


# -- the inline fast path equals the state machine ----------------------------------------------

def _drive(seed: int, frame_name: str, spec, steps: int = 3000) -> None:
    frame = spec.frames[frame_name]
    codec = Codec(spec)
    mirror = E2EChecker(modulus=spec.e2e.counter_modulus, max_delta=frame.e2e_max_delta,
                        sync_frames=spec.e2e.sync_frames, timeout_s=frame.timeout_s, resync=frame.e2e_resync,
                        period_s=frame.period_s if frame.e2e_freshness_s else 0.0, tolerance_s=frame.e2e_freshness_s)
    rng = random.Random(seed)
    tx = Codec(spec)
    msgs = {"WheelCommand": WheelCommand(1.0, 2.0, 3.0, 4.0), "ArmSync": ArmSync(3, 0x3F),
            "JointCommand_4": JointCommand(4, 2, -1.0, 0.5)}
    msg = msgs[frame_name]
    period = frame.period_s or 0.01
    t, ctr = 0.0, 0
    for step in range(steps):
        r = rng.random()
        t += rng.choice((0.0, period, period, period, 2 * period, frame.timeout_s * 1.5 if frame.timeout_s else 0.5))
        use_t = None if rng.random() < 0.1 else t
        if r < 0.55:
            ctr = (ctr + 1) % 15
        elif r < 0.65:
            pass
        elif r < 0.75:
            ctr = (ctr + rng.randint(2, 3)) % 15
        elif r < 0.83:
            ctr = (ctr + rng.randint(3, 14)) % 15
        elif r < 0.88:
            codec.e2e_poll(t)
            mirror.poll(t)
            assert state(codec.checkers[frame_name]) == state(mirror), (seed, step)
            continue
        elif r < 0.9:
            codec.reset_e2e([frame_name])
            mirror.reset()
            continue
        fid, data = tx.encode(msg, counter=ctr)
        if r > 0.97:  # corrupt
            data = bytes([data[0] ^ 0x5A]) + data[1:]
            with pytest.raises(CrcError):
                codec.decode(fid, data, use_t)
            mirror.crc_error()
        else:
            want = mirror.check(ctr, use_t)
            if want in ACCEPTED:
                assert codec.decode(fid, data, use_t) == msg
            else:
                with pytest.raises(SequenceError) as ei:
                    codec.decode(fid, data, use_t)
                assert ei.value.status is want
        assert state(codec.checkers[frame_name]) == state(mirror), (seed, step, r)


@pytest.mark.parametrize("frame_name", ["WheelCommand", "ArmSync", "JointCommand_4"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_inline_fast_path_equals_check(spec, frame_name: str, seed: int) -> None:
    _drive(seed, frame_name, spec)


def test_inline_fast_path_without_timeout(spec) -> None:
    # EStop has no receive timeout: the other shape of the inline check.
    assert spec.frames["EStop"].timeout_s == 0
    from ammr.protocol.messages import EStop, EstopSource

    tx, rx = Codec(spec), Codec(spec)
    m = EStop(engage=1, estop_source=EstopSource.BUTTON)
    statuses = []
    for t in range(40):
        rx.decode(*tx.encode(m), float(t))
        statuses.append(rx.checkers["EStop"].status)
    assert statuses == [S.INITIAL] + [S.OK] * 39
    assert rx.checkers["EStop"].accepted == 40 and rx.checkers["EStop"].last_t_s == 39.0
    assert e2e_crc(spec.frames["EStop"].e2e_data_id, tx.encode(m, counter=0)[1]) == tx.encode(m, counter=0)[1][0]


def test_a_timeout_ends_a_resynchronisation_in_progress():
    chk = E2EChecker(modulus=16, max_delta=2, sync_frames=1, timeout_s=0.05)
    assert chk.check(7, 0.0) is E2EStatus.INITIAL
    assert chk.check(12, 0.01) is E2EStatus.WRONG_SEQUENCE   # resync pending
    assert chk.check(13, 0.2) is E2EStatus.INITIAL           # silence: a fresh start ...
    assert chk.check(14, 0.21) is E2EStatus.OK               # ... so no SYNC frame afterwards
    assert chk.sync == 0


def test_heartbeats_accept_as_many_lost_frames_as_their_timeout_allows():
    from ammr.firmware_spec import default_spec
    from ammr.protocol.codec import Codec
    from ammr.protocol.messages import Heartbeat, NodeState

    spec = default_spec()
    hb = spec.frame("Heartbeat_Wheel")
    # [frames.Heartbeat] e2e_max_delta_counter: floor(timeout / period) lost + 1
    assert hb.e2e_max_delta == int(hb.timeout_s / hb.period_s) + 1
    wc = spec.frame("WheelCommand")   # a command: as many as its watchdog allows, never resynchronising
    assert wc.e2e_max_delta == int(wc.timeout_s / wc.period_s) and not wc.e2e_resync
    tx, rx = Codec(spec), Codec(spec)
    msg = Heartbeat(1, NodeState.OPERATIONAL, 1.0, 0, 0)
    rx.decode(*tx.encode(msg), 0.0)
    for _ in range(3):
        tx.encode(msg)                                         # three heartbeats lost on the bus
    rx.decode(*tx.encode(msg), 0.3)
    assert rx.checkers["Heartbeat_Wheel"].status is E2EStatus.OK_SOME_LOST
    assert rx.checkers["Heartbeat_Wheel"].last_lost == 3
