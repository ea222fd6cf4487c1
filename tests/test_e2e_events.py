"""Event frames (EStop, ModeRequest, FaultClear) under missed frames and stale copies.

behaviour.toml [frames]: EStop accepts any counter step but a repeat (a stale copy only engages
the e-stop); ModeRequest and FaultClear have a forward window of 7 that never resynchronises to
a stale copy (a stale enable or release must not act). Swept over the number of missed frames
(0..40) and the age of a replayed copy (1..14 frames back), through the codec and the boards.
Before: every event frame had the periodic rule (step 2, resynchronising), so a board that
missed 2 or more rejected the next two, and a stale copy made the next genuine frame a SYNC.
"""

from __future__ import annotations

import pytest

from ammr.errors import SequenceError
from ammr.firmware_spec import default_spec
from ammr.plant_models.plant import RobotPlant
from ammr.protocol.codec import Codec
from ammr.protocol.e2e import E2EStatus
from ammr.protocol.frame import Frame
from ammr.protocol.messages import EStop, EstopSource, FaultClear, ModeRequest, RequestedMode, TargetNode

SPEC = default_spec()
EVENTS = {"EStop": EStop(1, EstopSource.HOST_API), "ModeRequest": ModeRequest(TargetNode.ALL, RequestedMode.ENABLE),
          "FaultClear": FaultClear(TargetNode.ALL, 1, 0)}
M = SPEC.e2e.counter_modulus
WINDOW = {name: SPEC.frames[name].e2e_max_delta for name in EVENTS}


def test_the_spec_gives_event_frames_their_rules() -> None:
    assert {f.name for f in SPEC.frames.values() if f.has_e2e and f.period_s == 0} == set(EVENTS)
    assert WINDOW["EStop"] == M - 1                                   # any step but a repeat
    for name in ("ModeRequest", "FaultClear"):
        assert WINDOW[name] == 7 and not SPEC.frames[name].e2e_resync  # a forward window


@pytest.mark.parametrize("name", sorted(EVENTS))
@pytest.mark.parametrize("missed", range(0, 41))
def test_a_receiver_that_missed_frames_accepts_the_next_within_its_window(name: str, missed: int) -> None:
    tx, rx = Codec(SPEC), Codec(SPEC)
    fid, first = tx.encode(EVENTS[name])
    rx.decode(fid, first, 0.0)
    for _ in range(missed):
        tx.encode(EVENTS[name])        # sent, never received
    chk = rx.checkers[name]
    step = (missed + 1) % M
    # The frames that follow: the first one inside the window is accepted, and every one after it.
    waited = 0
    while True:
        fid, nxt = tx.encode(EVENTS[name])
        try:
            rx.decode(fid, nxt, 1.0 + waited)
            break
        except SequenceError:
            waited += 1
    expect_wait = 0 if 1 <= step <= WINDOW[name] else (M - step + 1) % M
    assert waited == expect_wait, (name, missed, step)
    assert waited <= M - WINDOW[name]                 # a jam is bounded: 1 frame (EStop), 8 (the others)
    assert chk.sync == 0                              # never a resynchronisation to wait through
    fid, again = tx.encode(EVENTS[name])
    rx.decode(fid, again, 9.0)
    assert chk.status is E2EStatus.OK


@pytest.mark.parametrize("name", ["ModeRequest", "FaultClear"])
@pytest.mark.parametrize("age", range(1, 15))
def test_a_stale_copy_is_rejected_and_moves_nothing(name: str, age: int) -> None:
    """A copy of the frame ``age`` frames back arrives after the newest: rejected for ages 1..7."""
    tx, rx = Codec(SPEC), Codec(SPEC)
    sent = [tx.encode(EVENTS[name]) for _ in range(20)]
    for fid, data in sent:
        rx.decode(fid, data, 0.0)
    chk = rx.checkers[name]
    last = chk.last_counter
    fid, copy = sent[-1 - age]
    if age < M - WINDOW[name]:
        with pytest.raises(SequenceError):
            rx.decode(fid, copy, 1.0)
        assert chk.status is E2EStatus.WRONG_SEQUENCE and chk.last_counter == last
    else:  # the documented residual: 8+ frames old looks like a forward step
        rx.decode(fid, copy, 1.0)
    # The next genuine frame is accepted either way when the copy was rejected.
    if age < M - WINDOW[name]:
        fid, nxt = tx.encode(EVENTS[name])
        rx.decode(fid, nxt, 2.0)
        assert chk.status is E2EStatus.OK


@pytest.mark.parametrize("board", ["wheel", "arm", "sensor"])
@pytest.mark.parametrize("missed", [0, 1, 2, 3, 6, 13])
def test_a_board_that_missed_estops_latches_the_next(board: str, missed: int) -> None:
    plant = RobotPlant(SPEC)
    node = plant.node(board)
    host = Codec(SPEC)
    t = 1.0
    node.on_frame(Frame(*host.encode(EVENTS["ModeRequest"]), t, node.channels[0]))
    t += 0.01
    for _ in range(missed):          # e-stops the board never saw
        host.encode(EVENTS["EStop"])
    fid, data = host.encode(EVENTS["EStop"])
    node.on_frame(Frame(fid, data, t, node.channels[0]))
    assert node.estop_latched, (board, missed)
    assert node.rx.e2e_seq_errors == 0


@pytest.mark.parametrize("board", ["wheel", "arm"])
def test_a_stale_enable_does_not_re_enable_a_board(board: str) -> None:
    plant = RobotPlant(SPEC)
    node = plant.node(board)
    node.on_time(1.0)
    host = Codec(SPEC)
    enable = host.encode(ModeRequest(TargetNode.ALL, RequestedMode.ENABLE))
    disable = host.encode(ModeRequest(TargetNode.ALL, RequestedMode.DISABLE))
    node.on_frame(Frame(*enable, 1.0, node.channels[0]))
    assert node.state.name == "OPERATIONAL"
    node.on_frame(Frame(*disable, 1.01, node.channels[0]))
    node.on_frame(Frame(*enable, 1.2, node.channels[0]))   # the delayed copy of the enable
    assert node.state.name == "PRE_OPERATIONAL" and node.rx.e2e_seq_errors == 1
