"""The wheel-drive FMU (plant_models/fmu_src, plant_models/fmu.py) against the native model.

- The project's FMU builds from its sources (gcc against fmpy's FMI headers), is cached by a
  hash of its inputs, passes fmpy's own validation and runs in fmpy's own master.
- Native vs FMU step response, four wheels with different profiles (0 -> 20 rad/s, a load
  step, -20 rad/s; saturated and unsaturated phases), dt = 1 ms for 1 s, and again with a
  seeded random step size. Tolerance: 1e-9 rad/s and 1e-9 A. Both sides evaluate the same
  expressions in IEEE double in the same order (the C is built with -ffp-contract=off, no
  fast-math) and call the same libm exp(), so in practice they agree to the last bit (the
  measured difference is 0). The tolerance leaves room for an exp() that rounds 1 ulp
  differently: that error does not grow (the loop contracts, |exp(-dt/tau)| < 1) and is
  ~4e-15 rad/s at 20 rad/s, ~4e-13 A after the J/(dt*nm_per_a) = 89 amplification of the
  current; 1e-9 is far above that and far below anything physical (an encoder count at
  1 ms is ~0.08 rad/s).
- Errors: a missing file, not a ZIP, a ZIP without modelDescription.xml, renamed variables
  and wrong causalities (all named in one FmuError), Model-Exchange-only, another FMI version,
  no binary for this platform, once-per-process FMUs, a missing compiler, a compile error, and
  a parameter the FMU rejects.
Skipped only when gcc is absent.
"""

from __future__ import annotations

import dataclasses
import random
import re
import shutil
import subprocess
import zipfile
from pathlib import Path
from typing import Callable

import pytest

from ammr.errors import FmuError
from ammr.firmware_spec import load_robot
from ammr.plant_models import fmu as fmu_mod
from ammr.plant_models.fmu import FmuDrive, build_wheel_fmu
from ammr.plant_models.physics.drive import NativeDrive

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed: cannot build the FMU")

SPEED_TOL = 1e-9  # rad/s (see the module docstring)
CURRENT_TOL = 1e-9  # A


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def fmu_path(tmp_path_factory) -> Path:
    return build_wheel_fmu(tmp_path_factory.mktemp("fmu"))


def edited_copy(src: Path, dst: Path, edit_xml: Callable[[str], str] = lambda s: s,
                drop: Callable[[str], bool] = lambda name: False) -> Path:
    """A copy of the FMU ``src`` with its modelDescription.xml edited and some entries dropped."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            if drop(name):
                continue
            data = zin.read(name)
            if name == "modelDescription.xml":
                data = edit_xml(data.decode()).encode()
            zout.writestr(name, data)
    return dst


def profile(steps: int, dt: float) -> tuple[list[list[float]], list[list[float]]]:
    """Targets and loads per step for four wheels: 0 -> 20 rad/s, load step, -20 rad/s.

    Each wheel gets its own scale and load so that a mix-up between instances shows.
    """
    scale = (1.0, -0.5, 0.25, 0.0)
    load_nm = (2.0, -1.0, 0.5, 3.0)
    targets, loads = [], []
    for k in range(steps):
        t = k * dt
        w = 0.0 if t < 0.05 else (20.0 if t < 0.5 else -20.0)
        targets.append([w * s for s in scale])
        loads.append([(ln if t >= 0.3 else 0.0) for ln in load_nm])
    return targets, loads


def run_both(fmu: FmuDrive, native: NativeDrive, dts: list[float], targets, loads):
    err_w = err_i = 0.0
    trace = []
    for dt, tgt, ld in zip(dts, targets, loads):
        native.step(dt, tgt, ld)
        fmu.step(dt, tgt, ld)
        err_w = max(err_w, *(abs(a - b) for a, b in zip(native.speed_rad_s, fmu.speed_rad_s)))
        err_i = max(err_i, *(abs(a - b) for a, b in zip(native.current_a, fmu.current_a)))
        trace.append((list(fmu.speed_rad_s), list(fmu.current_a)))
    return err_w, err_i, trace


# ---------------------------------------------------------------------------------------------
# Building


def test_build_is_cached_by_content_and_ships_sources(fmu_path, tmp_path, monkeypatch):
    assert fmu_path.name.startswith("ammr_wheel_drive-") and fmu_path.suffix == ".fmu"
    assert build_wheel_fmu(fmu_path.parent) == fmu_path  # cache hit: same file
    mtime = fmu_path.stat().st_mtime_ns
    assert build_wheel_fmu(fmu_path.parent) == fmu_path and fmu_path.stat().st_mtime_ns == mtime
    with zipfile.ZipFile(fmu_path) as zf:
        assert sorted(zf.namelist()) == [
            "binaries/linux64/ammr_wheel_drive.so", "modelDescription.xml", "sources/ammr_wheel_drive.c"]
    # an edited source gives a new FMU, not the cached one
    src = tmp_path / "src"
    shutil.copytree(fmu_mod.FMU_SRC_DIR, src)
    with open(src / "ammr_wheel_drive.c", "a") as fh:
        fh.write("\n/* edited */\n")
    monkeypatch.setattr(fmu_mod, "FMU_SRC_DIR", src)
    other = build_wheel_fmu(fmu_path.parent)
    assert other != fmu_path and other.is_file()


def test_the_c_is_warning_clean(tmp_path):
    """-std=c99 -Wall -Wextra -Wpedantic -Werror, at -O0 and -O2 (some warnings need the optimiser)."""
    inc = fmu_mod._fmi_include_dir()
    for opt in ("-O0", "-O2"):
        proc = subprocess.run(
            ["gcc", "-std=c99", opt, "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-fPIC", "-c",
             "-I", str(inc), str(fmu_mod.FMU_SRC_DIR / "ammr_wheel_drive.c"), "-o", str(tmp_path / "o.o")],
            capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr


def test_default_cache_dir_follows_xdg(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert fmu_mod.default_cache_dir() == tmp_path / "ammr-hil" / "fmu"


def test_the_fmu_is_a_standard_one(fmu_path):
    """fmpy's validation (schema, variables, model structure) and fmpy's own master run it."""
    import numpy as np
    from fmpy import read_model_description, simulate_fmu
    from fmpy.validation import validate_model_description

    md = read_model_description(str(fmu_path), validate=True)
    assert validate_model_description(md, validate_variable_names=True, validate_model_structure=True) == []
    assert md.coSimulation.canBeInstantiatedOnlyOncePerProcess is False
    assert md.coSimulation.needsExecutionTool is False
    assert md.modelExchange is None
    sig = np.array([(0.0, 20.0, 0.0), (1.0, 20.0, 0.0)],
                   dtype=[("time", float), ("speed_target_rad_s", float), ("load_nm", float)])
    res = simulate_fmu(str(fmu_path), stop_time=0.6, step_size=1e-3, output_interval=1e-3, input=sig,
                       output=["speed_rad_s", "current_a"])
    assert res["speed_rad_s"][-1] == pytest.approx(20.0, abs=1e-3)


def test_parameter_defaults_are_the_default_robot(fmu_path, robot):
    """The XML's start values (used by a master that sets nothing) are robot.toml's."""
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    start = {v.name: float(v.start) for v in md.modelVariables if v.causality == "parameter"}
    assert start == {
        "time_constant_s": robot.drive.time_constant_s,
        "max_accel_rad_s2": robot.drive.max_accel_rad_s2,
        "inertia_kg_m2": robot.drive.inertia_kg_m2,
        "nm_per_a": pytest.approx(robot.drive.torque_constant_nm_a * robot.encoder.gear_ratio),
    }


# ---------------------------------------------------------------------------------------------
# Native vs FMU


def test_step_response_matches_native(fmu_path, robot):
    dt, steps = 1e-3, 1000
    targets, loads = profile(steps, dt)
    native = NativeDrive(robot.drive, robot.encoder)
    with FmuDrive(fmu_path, robot.drive, robot.encoder) as fmu:
        assert fmu.n == 4 and fmu.parameters_set == fmu_mod.PARAMETERS
        err_w, err_i, trace = run_both(fmu, native, [dt] * steps, targets, loads)
        assert fmu.time_s == pytest.approx(1.0)
    assert err_w <= SPEED_TOL, f"max speed error {err_w} rad/s"
    assert err_i <= CURRENT_TOL, f"max current error {err_i} A"
    # the response exercised both regimes and the load: not a trivially equal pair of zeros
    nm_per_a = robot.drive.torque_constant_nm_a * robot.encoder.gear_ratio
    w_at = lambda t: trace[round(t / dt) - 1][0]  # noqa: E731
    i_at = lambda t: trace[round(t / dt) - 1][1]  # noqa: E731
    assert w_at(0.06)[0] == pytest.approx(robot.drive.max_accel_rad_s2 * 0.01, rel=1e-9)  # slew-limited
    assert w_at(0.45)[0] == pytest.approx(20.0, abs=0.05)  # settled (tau = 40 ms) after the slew
    assert -20.0 < w_at(1.0)[0] < -18.0  # 40 rad/s to reverse: still settling at 1 s
    assert w_at(1.0)[1] == pytest.approx(10.0, abs=0.01)
    assert i_at(0.45) == pytest.approx([ld / nm_per_a for ld in (2.0, -1.0, 0.5, 3.0)], abs=0.1)
    assert w_at(1.0)[3] == 0.0 and i_at(1.0)[3] == 3.0 / nm_per_a  # the load shows in the current only


def test_variable_step_size_matches_native(fmu_path, robot):
    rng = random.Random(4)
    dts = [rng.uniform(2e-4, 5e-3) for _ in range(400)]
    targets, loads = profile(400, 2.6e-3)
    native = NativeDrive(robot.drive, robot.encoder)
    with FmuDrive(fmu_path, robot.drive, robot.encoder) as fmu:
        err_w, err_i, _ = run_both(fmu, native, dts, targets, loads)
        fmu.step(0.0, [1.0] * 4, [1.8] * 4)  # a zero step: speed kept, current = load / nm_per_a
        native.step(0.0, [1.0] * 4, [1.8] * 4)
        assert fmu.speed_rad_s == native.speed_rad_s and fmu.current_a == native.current_a
    assert err_w <= SPEED_TOL and err_i <= CURRENT_TOL


def test_reset_restarts_the_same_trajectory(fmu_path, robot):
    targets, loads = profile(300, 1e-3)
    with FmuDrive(fmu_path, robot.drive, robot.encoder, n=4) as fmu:
        runs = []
        for _ in range(2):
            trace = []
            for tgt, ld in zip(targets, loads):
                fmu.step(1e-3, tgt, ld)
                trace.append((tuple(fmu.speed_rad_s), tuple(fmu.current_a)))
            runs.append(trace)
            fmu.reset()
            assert fmu.speed_rad_s == [0.0] * 4 and fmu.current_a == [0.0] * 4 and fmu.time_s == 0.0
        assert runs[0] == runs[1]


def test_close_is_idempotent_and_final(fmu_path, robot):
    fmu = FmuDrive(fmu_path, robot.drive, robot.encoder, n=2)
    fmu.step(1e-3, [1.0, 2.0], [0.0, 0.0])
    fmu.close()
    fmu.close()
    with pytest.raises(FmuError, match="closed"):
        fmu.step(1e-3, [1.0, 2.0], [0.0, 0.0])
    with pytest.raises(FmuError, match="closed"):
        fmu.reset()


def test_fmu_without_parameters_keeps_its_own(fmu_path, robot, tmp_path):
    """A user's FMU need not expose the parameters; ours without them uses its defaults."""
    def strip_parameters(xml: str) -> str:
        out = re.sub(r'<ScalarVariable name="[a-z_0-9]+" valueReference="[4-7]".*?</ScalarVariable>',
                     "", xml, flags=re.S)
        assert out.count("<ScalarVariable") == 4
        return out

    bare = edited_copy(fmu_path, tmp_path / "bare.fmu", strip_parameters)
    targets, loads = profile(200, 1e-3)
    native = NativeDrive(robot.drive, robot.encoder)
    with FmuDrive(bare, robot.drive, robot.encoder) as fmu:
        assert fmu.parameters_set == ()
        err_w, err_i, _ = run_both(fmu, native, [1e-3] * 200, targets, loads)
    assert err_w <= SPEED_TOL and err_i <= CURRENT_TOL


# ---------------------------------------------------------------------------------------------
# Errors


def test_missing_file(robot, tmp_path):
    with pytest.raises(FmuError, match="not found") as e:
        FmuDrive(tmp_path / "nope.fmu", robot.drive, robot.encoder)
    assert e.value.value == str(tmp_path / "nope.fmu")
    with pytest.raises(FmuError, match="not a file"):
        FmuDrive(tmp_path, robot.drive, robot.encoder)


def test_not_a_zip(robot, tmp_path):
    p = tmp_path / "x.fmu"
    p.write_text("hello")
    with pytest.raises(FmuError, match="not a ZIP"):
        FmuDrive(p, robot.drive, robot.encoder)


def test_zip_without_model_description(fmu_path, robot, tmp_path):
    p = edited_copy(fmu_path, tmp_path / "nomd.fmu", drop=lambda n: n == "modelDescription.xml")
    with pytest.raises(FmuError, match="no modelDescription.xml"):
        FmuDrive(p, robot.drive, robot.encoder)


def test_renamed_variables_are_all_named(fmu_path, robot, tmp_path):
    def rename(xml: str) -> str:
        return (xml.replace('name="speed_target_rad_s"', 'name="speed_cmd"')
                   .replace('name="current_a"', 'name="current"'))

    p = edited_copy(fmu_path, tmp_path / "renamed.fmu", rename)
    with pytest.raises(FmuError) as e:
        FmuDrive(p, robot.drive, robot.encoder)
    msg = str(e.value)
    assert "missing variables" in msg and "speed_target_rad_s (Real input)" in msg
    assert "current_a (Real output)" in msg and "load_nm" not in msg and "speed_rad_s" not in msg
    assert e.value.field == "variables" and e.value.value == ["speed_target_rad_s", "current_a"]


def test_wrong_causality_is_named(fmu_path, robot, tmp_path):
    def make_param(xml: str) -> str:  # load_nm as a parameter instead of an input
        return xml.replace('name="load_nm" valueReference="1" causality="input" variability="continuous"',
                           'name="load_nm" valueReference="1" causality="parameter" variability="tunable"')

    p = edited_copy(fmu_path, tmp_path / "causality.fmu", make_param)
    with pytest.raises(FmuError, match=r"load_nm is Real parameter, must be Real input"):
        FmuDrive(p, robot.drive, robot.encoder)


def test_model_exchange_only(fmu_path, robot, tmp_path):
    def to_me(xml: str) -> str:
        out = re.sub(r"<CoSimulation.*?</CoSimulation>",
                     '<ModelExchange modelIdentifier="ammr_wheel_drive" needsExecutionTool="false"/>',
                     xml, flags=re.S)
        assert "CoSimulation" not in out
        return out

    p = edited_copy(fmu_path, tmp_path / "me.fmu", to_me)
    with pytest.raises(FmuError, match="only Model Exchange; the wheel FMU must support Co-Simulation"):
        FmuDrive(p, robot.drive, robot.encoder)


def test_other_fmi_version(fmu_path, robot, tmp_path):
    p = edited_copy(fmu_path, tmp_path / "v3.fmu", lambda x: x.replace('fmiVersion="2.0"', 'fmiVersion="3.0"'))
    with pytest.raises(FmuError, match="FMI 3.0 FMU; the wheel drive needs FMI 2.0"):
        FmuDrive(p, robot.drive, robot.encoder)


def test_no_binary_for_this_platform(fmu_path, robot, tmp_path):
    p = edited_copy(fmu_path, tmp_path / "src-only.fmu", drop=lambda n: n.startswith("binaries/"))
    with pytest.raises(FmuError, match="no binary for this platform"):
        FmuDrive(p, robot.drive, robot.encoder)


def test_once_per_process_fmu_needs_n_1(fmu_path, robot, tmp_path):
    p = edited_copy(fmu_path, tmp_path / "once.fmu", lambda x: x.replace(
        'canBeInstantiatedOnlyOncePerProcess="false"', 'canBeInstantiatedOnlyOncePerProcess="true"'))
    with pytest.raises(FmuError, match="only once per process"):
        FmuDrive(p, robot.drive, robot.encoder, n=4)
    with FmuDrive(p, robot.drive, robot.encoder, n=1) as one:
        one.step(1e-3, [1.0], [0.0])
        assert one.speed_rad_s[0] > 0.0


def test_fmu_errors_carry_the_fmus_message_and_go_to_logging(fmu_path, robot, capsys, caplog):
    bad = dataclasses.replace(robot.drive, time_constant_s=0.0)
    with pytest.raises(FmuError, match=r"initialising wheel 0 failed.*the FMU says: .*time_constant_s > 0"):
        FmuDrive(fmu_path, bad, robot.encoder)
    with FmuDrive(fmu_path, robot.drive, robot.encoder) as fmu:
        with pytest.raises(FmuError, match=r"wheel 0 failed at t = 0\.0+ s .*communicationStepSize must be >= 0"):
            fmu.step(-1e-3, [0.0] * 4, [0.0] * 4)
    assert capsys.readouterr().out == ""  # not printed: stdout belongs to the CLI
    assert any("time_constant_s > 0" in r.getMessage() and r.levelname == "ERROR" for r in caplog.records)


def test_missing_compiler(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(FmuError, match="no-such-cc.*not found"):
        build_wheel_fmu(tmp_path / "out")


def test_compile_error_carries_the_compiler_output(tmp_path, monkeypatch):
    src = tmp_path / "src"
    shutil.copytree(fmu_mod.FMU_SRC_DIR, src)
    with open(src / "ammr_wheel_drive.c", "a") as fh:
        fh.write("\nthis is not C;\n")
    monkeypatch.setattr(fmu_mod, "FMU_SRC_DIR", src)
    with pytest.raises(FmuError, match=r"(?s)compiling the wheel-drive FMU failed.*ammr_wheel_drive\.c:\d+.*error"):
        build_wheel_fmu(tmp_path / "out")
    assert not list((tmp_path / "out").glob("*.fmu"))
