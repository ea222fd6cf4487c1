"""Stale commands under delayed and duplicated frames (issue 13), plant + bridge core in lockstep.

For every periodic protected command frame (WheelCommand, JointCommand, ArmSync), a fault delays
or duplicates it with a delay over the range 2..300 ms (two counter wraps), dense around the
wraps. The bridge streams commands that change every frame. Invariant, checked on
every frame the board accepts: it was sent no earlier than the newest one the board had already
accepted (the board never goes back to an older command), except in the documented residual:
a copy delayed by a whole number of wraps arriving within the freshness tolerance (2 * jitter_s)
before the genuine frame (behaviour.toml [e2e] "Stale copies"). Before (Profile 1 counter alone,
resynchronising on any jump): stale copies were accepted for most delays from ~50 ms on
(WRONG_SEQUENCE ping-pong, then a copy taken as INITIAL after the watchdog).
"""

from __future__ import annotations

import math

import pytest

from ammr.bridge.core import BridgeCore
from ammr.firmware_spec import default_spec
from ammr.plant_models.faults import FaultInjector, parse_fault
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.lockstep import LockstepRunner

SPEC = default_spec()
M = SPEC.e2e.counter_modulus
# (frame, board, kind, delays in ms): a coarse grid over 2..300 ms plus the neighbourhoods of the
# counter wraps (150/300 ms for WheelCommand, 120 ms for the arm's frames), where copies alias.
CASES = [("WheelCommand", "wheel", "duplicate", [23, 61, 133, 141, 147, 149, 297]),
         ("WheelCommand", "wheel", "delay", [61, 299]),
         ("JointCommand_3", "arm", "duplicate", [61, 117, 119]),
         ("ArmSync", "arm", "duplicate", [61, 119])]
PARAMS = [(f, b, k, d) for f, b, k, ds in CASES for d in ds]


def _run(fault: str, frame_name: str, board: str) -> tuple[int, list[tuple[float, float, float]]]:
    plant = RobotPlant(SPEC)
    core = BridgeCore(SPEC)
    runner = LockstepRunner(SPEC, [core, *plant.nodes], advance=plant.advance)
    FaultInjector(plant, [parse_fault(fault)]).attach(runner)
    fid = SPEC.frame(frame_name).frame_id
    sent: dict[bytes, list[float]] = {}
    frames_of = core._frames

    def record(msg, t, bus, counter=None):
        out = frames_of(msg, t, bus, counter)
        for fr in out:
            if fr.arbitration_id == fid:
                sent.setdefault(bytes(fr.data), []).append(t)
        return out

    core._frames = record
    node = plant.node(board)
    on_frame = node.on_frame
    accepted: list[tuple[float, float]] = []    # (arrival, send time) of every frame the board accepted

    def watch(frame) -> None:
        chk = node.codec.checkers[frame_name]
        n = chk.accepted
        on_frame(frame)
        if frame.arbitration_id == fid and chk.accepted > n:
            accepted.append((frame.timestamp_s, max(s for s in sent[bytes(frame.data)] if s <= frame.timestamp_s)))

    node.on_frame = watch
    runner.run_until(0.6)
    core.enable(t_s=0.6)
    t = 0.6
    while t < 1.5:
        t = round(t + 0.004, 6)
        runner.run_until(t)
        core.set_twist(0.3 * math.sin(4 * t), 0.2 * math.cos(3 * t), 0.0, t_s=t)
        core.set_joint_targets(tuple(0.2 * math.sin(2 * t + j) for j in range(6)), t_s=t)
    backwards = []
    newest = -math.inf
    for arrival, sent_t in accepted:
        if sent_t < newest:
            backwards.append((arrival, sent_t, newest))
        newest = max(newest, sent_t)
    return len(accepted), backwards


def _residual(delay_s: float, frame_name: str) -> bool:
    """A copy delayed by k wraps (k >= 1) arriving up to the tolerance before the genuine frame."""
    f = SPEC.frame(frame_name)
    wrap = M * f.period_s
    k = round(delay_s / wrap)
    return k >= 1 and -0.0005 <= k * wrap - delay_s <= f.e2e_freshness_s + 0.001


@pytest.mark.parametrize("frame_name, board, kind, delay_ms", PARAMS)
def test_the_board_never_goes_back_to_an_older_command(frame_name: str, board: str, kind: str, delay_ms: int) -> None:
    delay_s = delay_ms / 1000
    n, backwards = _run(f"{kind}:{frame_name}@0.9+0.35,delay_s={delay_s}", frame_name, board)
    assert n > 50
    if kind == "duplicate" and _residual(delay_s, frame_name):
        # The documented residual: copies one wrap old win, nothing older, a bounded age.
        wrap = M * SPEC.frame(frame_name).period_s
        assert all(newest - sent_t <= wrap * round(delay_s / wrap) + 0.001 for _, sent_t, newest in backwards)
    else:
        assert backwards == [], backwards[:3]
