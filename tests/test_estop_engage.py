"""An e-stop in force is confirmed by the boards too, and a release reaches boards that missed it
(issue 13, found by ``ammr soak --seed 1``).

Plant + bridge core in lockstep. Three ways a board could stay out of step with the bridge, each
over a range of fault sizes:

- every copy of the e-stop lost (dropped, or the host silent): the bridge sends it again every
  ``ESTOP_RELEASE_RETRY_S`` until each board's status reports it latched (ESTOP_MISMATCH meanwhile);
- a board rebooted during the e-stop (a reboot clears its latch): it gets the e-stop again;
- a board off the bus while the release went out (bus-off): the release waits for it, and it is
  sent to it again when it is back -- the sensor included, which reports no e-stop state.
"""

from __future__ import annotations

import math

import pytest

from ammr.bridge.core import ESTOP_RELEASE_RETRY_S, BridgeCore
from ammr.bridge.state import SafetyFlag
from ammr.firmware_spec import default_spec
from ammr.hil_tests.soak import LATCH_AFTER_FAULT_S
from ammr.plant_models.faults import FaultInjector, parse_fault
from ammr.plant_models.plant import RobotPlant
from ammr.protocol.messages import NodeState
from ammr.runtime.lockstep import LockstepRunner

SPEC = default_spec()
REPEAT = SPEC.frame("EStop").repeat
T_ESTOP = 1.0


def _rig(*faults: str):
    plant = RobotPlant(SPEC)
    core = BridgeCore(SPEC)
    runner = LockstepRunner(SPEC, [core, *plant.nodes], advance=plant.advance)
    FaultInjector(plant, [parse_fault(f) for f in faults]).attach(runner)
    runner.run_until(0.7)
    core.enable(t_s=0.7)
    runner.run_until(T_ESTOP)
    assert all(n.state == NodeState.OPERATIONAL for n in plant.nodes)
    return plant, core, runner


def _watch(runner, core, t_from: float, t_to: float, cond) -> tuple[float | None, bool]:
    """Step in 10 ms from ``t_from``: the first time ``cond()`` holds, and whether the bridge
    flagged ESTOP_MISMATCH meanwhile."""
    t, first, mismatch = t_from, None, False
    while t < t_to:
        t = round(t + 0.01, 6)
        runner.run_until(t)
        mismatch |= bool(core.state().flags & SafetyFlag.ESTOP_MISMATCH)
        if first is None and cond():
            first = t
    return first, mismatch


@pytest.mark.parametrize("lost", [1, REPEAT, REPEAT + 1, 2 * REPEAT + 1, 5 * REPEAT])
def test_an_estop_whose_copies_are_lost_is_sent_again_until_every_board_reports_it(lost: int) -> None:
    plant, core, runner = _rig(f"drop:EStop@{T_ESTOP}+#{lost}")
    core.estop(t_s=T_ESTOP)
    latched = lambda: plant.wheel.estop_latched and plant.arm.estop_latched and plant.sensor.estop_latched  # noqa: E731
    t_latched, mismatch = _watch(runner, core, T_ESTOP, T_ESTOP + 3.0, latched)
    rounds = math.ceil((lost + 1) / REPEAT) - 1          # re-assertions needed before a copy gets through
    assert t_latched is not None and t_latched - T_ESTOP <= rounds * ESTOP_RELEASE_RETRY_S + 0.15, (lost, t_latched)
    assert mismatch == (rounds > 0)
    assert not core.state().flags & SafetyFlag.ESTOP_MISMATCH      # confirmed by the boards' status


@pytest.mark.parametrize("silent_s", [0.05, 0.3, 0.9, 2.5])
def test_an_estop_sent_while_the_host_is_silent_reaches_the_boards_when_it_is_heard_again(silent_s: float) -> None:
    plant, core, runner = _rig(f"silence:host@{T_ESTOP - 0.01}+{silent_s}")
    core.estop(t_s=T_ESTOP)
    t_heard = T_ESTOP - 0.01 + silent_s
    latched = lambda: plant.wheel.estop_latched and plant.arm.estop_latched  # noqa: E731
    t_latched, _ = _watch(runner, core, T_ESTOP, t_heard + 2.0, latched)
    assert t_latched is not None and t_latched - max(t_heard, T_ESTOP) <= LATCH_AFTER_FAULT_S, (silent_s, t_latched)


@pytest.mark.parametrize("board", ["wheel", "arm", "sensor"])
def test_a_board_rebooted_during_the_estop_gets_it_again(board: str) -> None:
    t_reset = T_ESTOP + 0.5
    plant, core, runner = _rig(f"reset:{board}@{t_reset}")
    core.estop(t_s=T_ESTOP)
    node = getattr(plant, board)
    runner.run_until(t_reset + 0.001)
    assert node.boot_t_s == pytest.approx(t_reset, abs=0.01)   # it rebooted (which clears its latch)
    t_booted = t_reset + SPEC.nodes[board].boot_time_s
    t_latched, _ = _watch(runner, core, t_reset + 0.001, t_booted + 2.0, lambda: node.estop_latched)
    assert t_latched is not None and t_latched <= t_booted + LATCH_AFTER_FAULT_S, (board, t_latched)
    runner.run_until(t_booted + 2.5)
    assert node.estop_latched and core.estop_latched
    assert not core.state().flags & SafetyFlag.ESTOP_MISMATCH


@pytest.mark.parametrize("off_s", [0.3, 1.0, 2.5])
@pytest.mark.parametrize("board", ["wheel", "arm", "sensor"])
def test_a_board_off_the_bus_when_the_release_went_out_is_released_when_it_is_back(board: str, off_s: float) -> None:
    plant, core, runner = _rig()
    core.estop(t_s=T_ESTOP)
    runner.run_until(1.4)
    FaultInjector(plant, [parse_fault(f"bus_off:{board}@1.4+{off_s}")]).attach(runner)
    runner.run_until(1.5)
    core.clear_estop(t_s=1.5)
    node = getattr(plant, board)
    t_back = 1.4 + off_s
    runner.run_until(t_back - 0.01)
    assert node.estop_latched                          # it missed the release
    if board != "sensor":                              # (the sensor reports no e-stop state)
        assert core._release is not None                       # not confirmed without it
        if off_s > 2 * ESTOP_RELEASE_RETRY_S:                   # and, after a retry period, flagged
            assert core.state().flags & SafetyFlag.ESTOP_MISMATCH
    t_free, _ = _watch(runner, core, t_back - 0.01, t_back + 2.0, lambda: not node.estop_latched)
    assert t_free is not None and t_free - t_back <= 0.5, (board, off_s, t_free)
    core.enable(t_s=runner.t_s)
    runner.run_until(runner.t_s + 1.0)
    assert all(n.state == NodeState.OPERATIONAL and not n.estop_latched for n in plant.nodes)
    assert not core.state().flags & SafetyFlag.ESTOP_MISMATCH and core._release is None


def test_a_board_off_the_bus_during_the_estop_is_not_released_when_it_is_back() -> None:
    """The release is re-sent only to boards that missed an operator's release -- never while the
    bridge's own e-stop is in force."""
    plant, core, runner = _rig(f"bus_off:wheel@{T_ESTOP + 0.2}+1.0")
    core.estop(t_s=T_ESTOP)
    runner.run_until(T_ESTOP + 3.0)
    assert plant.wheel.estop_latched and plant.arm.estop_latched and core.estop_latched
