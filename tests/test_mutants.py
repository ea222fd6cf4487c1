"""The mutation catalogue (hil_tests/mutants.py) and `ammr mutants`: every mutant applies and is
undone cleanly, and a sample is killed by the HIL suites (the full run is in the README)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ammr.bridge.core import BridgeCore
from ammr.hil_tests.mutants import MUTANTS, MutantError, by_name
from ammr.plant_models.firmware.arm import ArmBoard
from ammr.plant_models.firmware.base import FirmwareNode
from ammr.plant_models.firmware.sensor import SensorBoard
from ammr.plant_models.firmware.wheel import WheelBoard

CLASSES = (BridgeCore, FirmwareNode, WheelBoard, ArmBoard, SensorBoard)
CATEGORIES = {"timing", "latching", "limits", "units", "e2e", "sets", "health"}


def snapshot():
    return {(c.__name__, k): v for c in CLASSES for k, v in vars(c).items()}


@pytest.mark.parametrize("mutant", MUTANTS, ids=lambda m: m.name)
def test_every_mutant_applies_and_is_undone(mutant):
    before = snapshot()
    with mutant.applied():
        assert snapshot() != before, f"{mutant.name} changed nothing"
    assert snapshot() == before
    assert mutant.category in CATEGORIES


def test_the_catalogue_covers_every_category_and_the_issue_13_kinds():
    assert {m.category for m in MUTANTS} == CATEGORIES
    names = {m.name for m in MUTANTS}
    assert {"euler_odometry", "wheel_watchdog_2x", "set_id_constant", "estop_self_release", "wheel_no_clamp",
            "dose_x10", "bridge_never_loses_node"} <= names
    assert len(names) == len(MUTANTS) >= 15
    with pytest.raises(MutantError, match="unknown mutant"):
        by_name("nope")


def test_a_sample_of_mutants_is_killed_by_the_hil_suites():
    # Two mutants the suites let survive before issue 13, each against the test written to kill it.
    r = subprocess.run([sys.executable, "-m", "ammr", "mutants", "--no-baseline", "--only",
                        "set_id_constant,estop_self_release", "--timeout", "60",
                        "--pytest-args", "-k 'misses_its_sync or stays_latched or every_command_set_is_complete'"],
                       capture_output=True, text=True, timeout=600)
    assert "mutation score: 2/2 killed" in r.stdout, r.stdout + r.stderr
    assert r.returncode == 0
