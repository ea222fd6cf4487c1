"""The boards' event logs are bounded rings (issue 13: unbounded lists grew 16-25 MB per simulated
hour under a fault soak): the newest ``max_events`` are kept, the rest counted as dropped."""

from __future__ import annotations

import pytest

from ammr.hil_tests.rig import LockstepRig
from ammr.plant_models.faults import Fault
from ammr.plant_models.firmware.base import FirmwareNode


@pytest.mark.parametrize("max_events", [16, 200])
def test_a_flood_of_rejected_commands_keeps_the_newest_events_and_counts_the_rest(monkeypatch, max_events):
    monkeypatch.setattr(FirmwareNode, "max_events", max_events)
    rig = LockstepRig()
    rig.start()
    rig.inject(Fault("corrupt", "WheelCommand", at_s=rig.t_s))     # every command rejected (CRC)
    logged = []
    wheel = rig.plant.wheel
    orig = wheel.log

    def spy(t_s, kind, detail=""):
        logged.append((t_s, kind, detail))
        orig(t_s, kind, detail)

    monkeypatch.setattr(wheel, "log", spy)
    n0 = len(wheel.events) + wheel.events_dropped
    rig.run_for(5.0)
    total = n0 + len(logged)
    assert wheel.rx.e2e_crc_errors > 400
    assert len(wheel.events) == max_events
    assert wheel.events_dropped == total - max_events
    assert [(e.t_s, e.kind, e.detail) for e in wheel.events] == logged[-max_events:]
    for node in rig.plant.nodes:
        assert len(node.events) <= max_events
