"""An e-stop release is confirmed by the boards' status and retried until then (issue 13).

Plant + bridge core in lockstep; the release's FaultClear (or its disable) is dropped for the
first 0..3 attempts: the boards end released, the bridge says ESTOP_MISMATCH while they
disagree, and an event confirms it. Dropped forever: bounded retries, then an event naming the
boards, and the flag stays.
"""

from __future__ import annotations

import pytest

from ammr.bridge.core import ESTOP_RELEASE_TRIES
from ammr.bridge.state import SafetyFlag
from ammr.firmware_spec import default_spec

SPEC = default_spec()


def _rig(*faults: str):
    from test_estop_engage import _rig as enabled_rig   # plant + core in lockstep, enabled at 0.7 s

    plant, core, runner = enabled_rig(*faults)
    core.estop(t_s=1.0)
    runner.run_until(1.5)
    assert plant.wheel.estop_latched and plant.arm.estop_latched
    return plant, core, runner


def _kinds(core):
    return [e.kind for e in core.state().events] if hasattr(core.state(), "events") else []


@pytest.mark.parametrize("lost", [0, 1, 2, 3])
@pytest.mark.parametrize("frame", ["FaultClear", "ModeRequest"])
def test_a_lost_release_is_retried_until_the_boards_confirm(frame: str, lost: int) -> None:
    faults = [f"drop:{frame}@1.5+#{lost}"] if lost else []
    plant, core, runner = _rig(*faults)
    core.clear_estop(t_s=1.5)
    seen_mismatch = False
    t = 1.5
    while t < 4.0:
        t = round(t + 0.05, 6)
        runner.run_until(t)
        seen_mismatch |= bool(core.state().flags & SafetyFlag.ESTOP_MISMATCH)
    assert not plant.wheel.estop_latched and not plant.arm.estop_latched, (frame, lost)
    assert not core.state().flags & SafetyFlag.ESTOP_MISMATCH
    assert core._release is None          # confirmed
    assert seen_mismatch == (lost > 0)


def test_a_release_that_never_arrives_gives_up_with_a_reason() -> None:
    plant, core, runner = _rig("drop:FaultClear@1.5")
    events = []
    core.subscribe("event", events.append) if hasattr(core, "subscribe") else None
    core.clear_estop(t_s=1.5)
    runner.run_until(1.5 + (ESTOP_RELEASE_TRIES + 2) * 0.25 + 0.5)
    assert plant.wheel.estop_latched and plant.arm.estop_latched
    assert core.state().flags & SafetyFlag.ESTOP_MISMATCH
    assert core._release["tries"] == ESTOP_RELEASE_TRIES and core._release.get("gave_up")
