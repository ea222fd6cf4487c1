"""Torn joint sets under delayed and duplicated JointCommands (issue 13), plant + bridge core in lockstep.

The bridge streams a moving joint trajectory (every set differs from the one before); a fault
delays, or duplicates with a delay, one JointCommand for 0.4 s, the delay swept over the whole
range 7..300 ms (beyond two set_id wraps, 256 ms), dense around the wraps (125..131, 253..256 ms).
Invariant, checked at every sync the arm board applies: the six targets it applies are the
six positions of *one* set the bridge sent (a torn mix of sets is never applied). Before the
fix (a set made of any pending targets with its set_id), delays around 128 ms and 256 ms
applied torn sets.
"""

from __future__ import annotations

import math

import pytest

from ammr.bridge.core import BridgeCore
from ammr.firmware_spec import default_spec
from ammr.plant_models.faults import FaultInjector, parse_fault
from ammr.plant_models.plant import RobotPlant
from ammr.protocol.codec import Codec
from ammr.protocol.messages import JointCommand
from ammr.runtime.lockstep import LockstepRunner

SPEC = default_spec()
JC_IDS = {SPEC.frame(f"JointCommand_{j}").frame_id: j for j in range(1, 7)}


def _run(fault: str) -> tuple[int, int, list[str]]:
    plant = RobotPlant(SPEC)
    core = BridgeCore(SPEC)
    runner = LockstepRunner(SPEC, [core, *plant.nodes], advance=plant.advance)
    FaultInjector(plant, [parse_fault(fault)]).attach(runner)
    dec = Codec(SPEC)
    sent: set[tuple[float, ...]] = set()
    arm_commands = core._arm_commands

    def recorded(t, dt):
        """The sets as the bridge sends them (before any fault), decoded like the board does."""
        frames = arm_commands(t, dt)
        q = {}
        for fr in frames:
            j = JC_IDS.get(fr.arbitration_id)
            if j is not None:
                dec.reset_e2e([f"JointCommand_{j}"])
                msg = dec.decode(fr.arbitration_id, fr.data)
                assert isinstance(msg, JointCommand)
                q[j] = msg.position_rad
        if len(q) == 6:
            sent.add(tuple(q[k] for k in range(1, 7)))
        return frames

    core._arm_commands = recorded
    arm = plant.arm
    applied: list[tuple[float, ...]] = []
    torn: list[str] = []
    apply = arm._apply

    def checked_apply(members, t_s):
        q = tuple(arm._pend_q[j] for j in range(arm.n))
        applied.append(q)
        if len(members) == arm.n and q not in sent:
            torn.append(f"t={t_s:.4f}: applied {q}")
        return apply(members, t_s)

    arm._apply = checked_apply
    runner.run_until(0.6)
    core.enable(t_s=0.6)
    t = 0.6
    while t < 1.7:
        t = round(t + 0.008, 6)
        runner.run_until(t)
        q = tuple(0.2 * math.sin(2.0 * t + j) for j in range(6))
        core.set_joint_targets(q, t_s=t)
    return len(applied), arm.sync_rejects, torn


DELAYS_MS = [7, 61, 125, 127, 131, 253, 256, 299]


@pytest.mark.parametrize("kind", ["delay", "duplicate"])
@pytest.mark.parametrize("delay_ms", DELAYS_MS)
def test_no_torn_set_is_applied(kind: str, delay_ms: int) -> None:
    n_applied, rejects, torn = _run(f"{kind}:JointCommand_3@0.9+0.4,delay_s={delay_ms / 1000}")
    assert n_applied > 30   # the stream ran (sets missing joint 3 are rejected while it is delayed)
    assert torn == [], torn[:3]
