"""Wheels are bound to the DBC's signals by name, whatever ``robot.toml`` ``base.wheel_order`` says.

``wheel_order`` (with ``roller_sign`` in the same order) only numbers the wheels for the
kinematics; ``speed_fl_rad_s``, ``count_rl`` ... always carry the wheel their name says. Every
one of the 24 orders describes the same robot (each wheel keeps its roller), so the bridge must
put the same numbers on the bus under the same signal names, the plant must turn the wheel each
name says, and odometry must report the commanded twist. The expectation is computed here from
the geometry by wheel name, not by the code under test. A DBC whose wheel frames do not name
each wheel exactly once cannot be honoured: a SpecError says so.
"""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path

import pytest

from ammr.errors import SpecError
from ammr.firmware_spec import check_spec, load_spec, resource_text
from ammr.firmware_spec.robot import WHEEL_NAMES
from ammr.hil_tests.rig import LockstepRig

TOKEN = {"front_left": "fl", "front_right": "fr", "rear_right": "rr", "rear_left": "rl"}
ROLLER = {"front_left": -1, "front_right": 1, "rear_right": -1, "rear_left": 1}   # the shipped robot's rollers
ORDERS = list(itertools.permutations(WHEEL_NAMES))
TWIST = (0.25, 0.12, 0.4)   # m/s, m/s, rad/s: every wheel at a different speed


def robot_file(tmp_path: Path, order) -> Path:
    text = resource_text("robot.toml")
    text, n = re.subn(r"^wheel_order = .*$", "wheel_order = [" + ", ".join(f'"{w}"' for w in order) + "]", text,
                      flags=re.M)
    text, m = re.subn(r"^roller_sign = .*$", f"roller_sign = {[ROLLER[w] for w in order]}", text, flags=re.M)
    assert n == m == 1
    p = tmp_path / "robot.toml"
    p.write_text(text, encoding="utf-8")
    return p


def expected_rad_s(spec, wheel: str) -> float:
    """r * w = vx + s * vy + (s * x - y) * wz for the named wheel at its named corner (eq. 1-2)."""
    b = spec.robot.base
    x = b.l1_m if wheel.startswith("front") else -b.l1_m
    y = b.l2_m if wheel.endswith("left") else -b.l2_m
    s = ROLLER[wheel]
    vx, vy, wz = TWIST
    return (vx + s * vy + (s * x - y) * wz) / b.wheel_radius_m


@pytest.mark.parametrize("order", ORDERS, ids=["-".join(TOKEN[w] for w in o) for o in ORDERS])
def test_every_wheel_order_drives_the_wheel_each_signal_names(tmp_path: Path, order) -> None:
    spec = load_spec(robot=robot_file(tmp_path, order))
    assert check_spec(spec) == []
    assert spec.wheel_fields("WheelCommand") == tuple(f"speed_{TOKEN[w]}_rad_s" for w in order)
    rig = LockstepRig(spec)
    rig.start()
    for _ in range(5):   # keep the twist fresh ([limits.base] twist_timeout_s)
        rig.command(rig.bridge.set_twist, *TWIST)
        rig.run_for(0.3)
    _, cmd = rig.messages_of("WheelCommand")[-1]
    _, speeds = rig.messages_of("WheelSpeeds")[-1]
    _, enc0 = rig.messages_of("WheelEncoders")[-20]
    _, enc1 = rig.messages_of("WheelEncoders")[-1]
    world = rig.world.wheels
    for wheel in WHEEL_NAMES:
        t, want = TOKEN[wheel], expected_rad_s(spec, wheel)
        i = order.index(wheel)   # the plant numbers its wheels in wheel_order
        assert getattr(cmd, f"speed_{t}_rad_s") == pytest.approx(want, abs=0.006), (wheel, "command on the bus")
        assert world.target_rad_s[i] == pytest.approx(want, abs=0.006), (wheel, "the board drives that wheel")
        assert world.speed_rad_s[i] == pytest.approx(want, abs=0.05), (wheel, "and it turns")
        assert getattr(speeds, f"speed_{t}_rad_s") == pytest.approx(want, abs=0.05), (wheel, "feedback by name")
        assert getattr(enc1, f"count_{t}") != getattr(enc0, f"count_{t}") or abs(want) < 0.1, (wheel, "encoder")
    odo = rig.bridge.state().odometry
    assert (odo.twist.vx_m_s, odo.twist.vy_m_s, odo.twist.wz_rad_s) == pytest.approx(TWIST, rel=0.1)
    rig.close()


def test_wheel_signals_that_do_not_name_each_wheel_once_cannot_be_honoured(tmp_path: Path) -> None:
    p = tmp_path / "ambiguous.dbc"
    dbc = resource_text("ammr.dbc")
    for old in ("SG_ current_rr_a :", "CM_ SG_ 1057 current_rr_a "):
        assert dbc.count(old) == 1
        dbc = dbc.replace(old, old.replace("current_rr_a", "current_rl_b"))
    p.write_text(dbc, encoding="utf-8")
    problems = check_spec(load_spec(p, check=False))
    for want in (f"{p}: WheelCurrents (0x421): wheel rear_right (<embedded robot.toml> base.wheel_order) has no signal with "
                 "'rr' in its name; each wheel needs exactly one",
                 f"{p}: WheelCurrents (0x421): wheel rear_left (<embedded robot.toml> base.wheel_order) has 2 signals with "
                 "'rl' in their name (current_rl_b, current_rl_a); each wheel needs exactly one"):
        assert any(want in x for x in problems), problems
        with pytest.raises(SpecError, match=re.escape(want)):
            load_spec(p)


def test_the_fault_injector_names_wheels_by_their_signals(tmp_path: Path) -> None:
    """``wheel rl`` in a fault string is the rear-left wheel in every order."""
    from ammr.plant_models.faults.targets import wheel_of

    for order in (ORDERS[0], ORDERS[-1], ORDERS[7]):
        spec = load_spec(robot=robot_file(tmp_path, order))
        for wheel in WHEEL_NAMES:
            assert wheel_of(spec, TOKEN[wheel]) == order.index(wheel)
    assert math.isfinite(expected_rad_s(spec, "rear_left"))
