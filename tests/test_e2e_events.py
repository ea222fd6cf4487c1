"""Event frames (EStop, ModeRequest, FaultClear) under missed frames: the sporadic-frame rule.

behaviour.toml [frames]: an event frame accepts any counter step but a repeat
(e2e_max_delta_counter = counter_modulus - 1). Swept: a receiver that missed k = 0..40 frames of
the sender's sequence accepts the next one unless k + 1 is a multiple of the modulus (then the
counter repeats the last accepted one: REPEATED, the documented residual), and a board that
missed k e-stops latches the next one (the old rule, step 2, rejected it for k >= 2).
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


def test_the_spec_gives_event_frames_the_sporadic_rule() -> None:
    for f in SPEC.frames.values():
        if f.has_e2e and f.period_s == 0:
            assert f.name in EVENTS and f.e2e_max_delta == M - 1, f.name


@pytest.mark.parametrize("name", sorted(EVENTS))
@pytest.mark.parametrize("missed", range(0, 41))
def test_a_receiver_that_missed_frames_accepts_the_next(name: str, missed: int) -> None:
    tx, rx = Codec(SPEC), Codec(SPEC)
    fid, first = tx.encode(EVENTS[name])
    rx.decode(fid, first, 0.0)
    for _ in range(missed):
        tx.encode(EVENTS[name])        # sent, never received
    fid, nxt = tx.encode(EVENTS[name])
    chk = rx.checkers[name]
    if (missed + 1) % M == 0:
        with pytest.raises(SequenceError):
            rx.decode(fid, nxt, 1.0)
        assert chk.status is E2EStatus.REPEATED
        # and the frame after it is accepted again (no resynchronisation to wait for)
        fid, after = tx.encode(EVENTS[name])
        rx.decode(fid, after, 1.1)
    else:
        rx.decode(fid, nxt, 1.0)
        assert chk.status in (E2EStatus.OK, E2EStatus.OK_SOME_LOST)
    assert chk.wrong_sequence == 0 and chk.sync == 0


@pytest.mark.parametrize("board", ["wheel", "arm", "sensor"])
@pytest.mark.parametrize("missed", [0, 1, 2, 3, 6, 13])
def test_a_board_that_missed_estops_latches_the_next(board: str, missed: int) -> None:
    plant = RobotPlant(SPEC)
    node = plant.node(board)
    host = Codec(SPEC)
    t = 1.0
    node.on_frame(Frame(*host.encode(EVENTS["ModeRequest"]), t, node.channels[0]))
    t += 0.01
    for _ in range(missed):          # e-stops and releases the board never saw
        host.encode(EVENTS["EStop"])
    fid, data = host.encode(EVENTS["EStop"])
    node.on_frame(Frame(fid, data, t, node.channels[0]))
    assert node.estop_latched, (board, missed)
    assert node.rx.e2e_seq_errors == 0
