"""`ammr demo` runs its whole program; in lockstep it is deterministic and fast enough for CI."""

from __future__ import annotations

import math

from ammr.tools.cli import main
from ammr.tools.demo_cmd import format_summary, run_demo


def test_demo_in_lockstep_drives_the_square_and_the_arm_circle(tmp_path):
    res = run_demo(lockstep=True, seed=0, record=str(tmp_path / "demo.mcap"))
    assert 8.8 < res.path_m < 9.8    # four 1 m sides, a 0.5 m strafe out and back, the survey's 2 + 0.8 + 1.5 m
    assert res.odom_error_m < 1e-3
    assert res.odom_yaw_error_rad < math.radians(0.05)
    assert res.arm_samples > 400 and res.arm_error_max_m < 0.01
    assert res.rx_rejects["e2e_crc_errors"] == 0 and res.rx_rejects["decode_errors"] == 0
    # The last phase stops and disables: the boards end pre-operational, the bridge disabled, and
    # the disable is on the bus (it used to end enabled, no ModeRequest sent).
    assert res.node_states["wheel"] == "pre_operational" and res.node_states["arm"] == "pre_operational", \
        res.node_states
    assert "disabled" in res.flags, res.flags
    nominal, worst = __import__("ammr.firmware_spec", fromlist=["default_spec"]).default_spec().bus_load("can0")
    assert 0.5 * nominal < res.bus_load < worst
    text = format_summary(res)
    assert "odometry vs ground truth" in text and "Cartesian circle" in text
    # The survey pass makes the demo's log a real survey: the drum (1.5, 0.4) is located.
    try:
        import scipy  # noqa: F401
    except ImportError:
        return
    from ammr.bridge.log_reader import LogFile
    from ammr.bridge.survey import survey_log

    with LogFile(tmp_path / "demo.mcap") as log:
        sv = survey_log(log, log_spec())
    s = sv.sources[0]
    assert math.hypot(s.x_m - 1.5, s.y_m - 0.4) < 0.10 and abs(s.strength_usv_h - 2.0) < 0.5, s


def log_spec():
    from ammr.firmware_spec import default_spec

    return default_spec()


def test_demo_command_exit_code_and_summary(capsys):
    assert main(["demo", "--lockstep", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ammr demo")
