"""The command watchdogs and the e-stop ([estop] watchdog_while_latched = "suspended"): while the
e-stop is latched neither board trips its command watchdog (the wheel board did, 48-56 ms after
every e-stop, while the arm board did not); after the release and a new enable both watchdogs
supervise the command stream again (lockstep, the boards' own event logs)."""

from __future__ import annotations

import dataclasses
import random

import pytest

from ammr.firmware_spec import default_spec
from ammr.plant_models.faults import Fault
from ammr.protocol.messages import NodeState

pytestmark = [pytest.mark.truth, pytest.mark.faults, pytest.mark.lockstep_only]


def board_events(rig, node, kind, since_s):
    return [e for e in getattr(rig.plant, node).events if e.kind == kind and e.t_s >= since_s]


def drive_and_estop(rig, rng):
    rig.command(rig.bridge.set_twist, 0.3, 0.0, 0.2)
    rig.run_for(rng.uniform(0.2, 0.6))
    t_estop = rig.t_s
    rig.command(rig.bridge.estop)
    rig.run_for(1.0)
    return t_estop


@pytest.mark.parametrize("seed", range(4))
def test_no_watchdog_trip_while_the_estop_is_latched_and_both_watch_again_after_release(rig, seed):
    rng = random.Random(seed)
    t_estop = drive_and_estop(rig, rng)
    for node in ("wheel", "arm"):
        assert board_events(rig, node, "estop", t_estop), f"{node} latched the e-stop"
        assert not board_events(rig, node, "watchdog", t_estop), f"{node} tripped its watchdog while latched"
    # Release, enable, and the watchdogs are back: lose the commands and each board trips on time.
    rig.command(rig.bridge.clear_estop)
    rig.run_for(0.3)
    rig.command(rig.bridge.enable)
    rig.wait_for(lambda: all(n.state == NodeState.OPERATIONAL for n in rig.bridge.state().nodes.values()),
                 2.0, "boards operational again")
    rig.command(rig.bridge.set_twist, 0.2, 0.0, 0.0)
    rig.run_for(0.3)
    t_loss = rig.t_s
    rig.inject(Fault("drop", "WheelCommand", at_s=t_loss, duration_s=0.3),
               Fault("drop", "ArmSync", at_s=t_loss, duration_s=0.3))
    rig.run_for(0.2)
    for node, frame in (("wheel", "WheelCommand"), ("arm", "ArmSync")):
        (trip,) = board_events(rig, node, "watchdog", t_loss)
        t_last = [s.t_s for s in rig.frames_of(frame) if s.t_s < t_loss][-1]   # the last one received
        assert rig.spec.frame(frame).timeout_s <= trip.t_s - t_last <= rig.spec.frame(frame).timeout_s + 1e-3


def test_a_spec_that_keeps_the_watchdogs_running_while_latched_is_honoured(rig_factory):
    spec = default_spec()
    spec = dataclasses.replace(spec, estop=dataclasses.replace(spec.estop, watchdog_while_latched="running"))
    rig = rig_factory(spec=spec)
    rig.start()
    t_estop = drive_and_estop(rig, random.Random(0))
    for node in ("wheel", "arm"):
        assert board_events(rig, node, "watchdog", t_estop), node
