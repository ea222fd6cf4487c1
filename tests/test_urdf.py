"""The URDF generated from robot.toml (``ammr.kinematics.urdf``), read with a public URDF library
(yourdfpy): its forward kinematics base_link -> tool0 is the project's FK (mount and tool
included) for seeded joint vectors, on the shipped robot and on seeded random robots (DH offsets,
a tilted mount, a tool offset); the wheels sit where the mecanum geometry puts them and roll the
robot the way the mecanum kinematics drive it; names agree with the logs; ``ammr urdf`` prints it.
"""

from __future__ import annotations

import copy
import io
import math

import numpy as np
import pytest

yourdfpy = pytest.importorskip("yourdfpy", reason="pip install yourdfpy (in the dev extras)")

from ammr.errors import InputError
from ammr.firmware_spec import default_spec, load_toml
from ammr.firmware_spec.robot import parse_robot
from ammr.kinematics.arm import ArmKinematics
from ammr.kinematics.mecanum import MecanumKinematics
from ammr.kinematics.planar import Twist2D
from ammr.kinematics.urdf import (BASE_LINK, DOSE_FRAME, IMU_FRAME, TOOL_FRAME, arm_joint_names, robot_urdf,
                                  spec_urdf, wheel_joint_names, wheel_link_names)
from ammr.tools.cli import main


def _load(text: str):
    model = yourdfpy.URDF.load(io.StringIO(text), load_meshes=False)
    assert model.validate()
    return model


def _random_robot(rng: np.random.Generator):
    """The shipped robot.toml with random DH offsets, d and a, a tilted and turned mount and a tool offset."""
    data, _ = load_toml(None, "robot.toml")
    data = copy.deepcopy(data)
    for row in data["arm"]["dh"]:
        row["theta_offset_deg"] = float(rng.uniform(-180, 180))
        row["d_m"] = float(row["d_m"] + rng.uniform(-0.05, 0.05))
        row["a_m"] = float(row["a_m"] + rng.uniform(-0.05, 0.05))
        row["alpha_deg"] = float(rng.choice([-90.0, 0.0, 90.0]) + rng.uniform(-20, 20))
    data["arm"]["mount"] = {"xyz_m": rng.uniform(-0.3, 0.5, 3).tolist(), "rpy_rad": rng.uniform(-math.pi, math.pi, 3).tolist()}
    data["arm"]["tool"] = {"xyz_m": rng.uniform(-0.2, 0.2, 3).tolist(), "rpy_rad": rng.uniform(-math.pi, math.pi, 3).tolist()}
    data["arm"]["model"] = "custom"
    return parse_robot(data, "<random robot>")


def _fk_sweep(robot, q: np.ndarray, analytic_ik: bool) -> float:
    model = _load(robot_urdf(robot))
    kin = ArmKinematics.from_spec(robot.arm, analytic_ik=analytic_ik)
    names = arm_joint_names(robot)
    worst = 0.0
    for qi in q:
        model.update_cfg(dict(zip(names, qi)))
        T_urdf = model.get_transform(TOOL_FRAME, BASE_LINK)
        worst = max(worst, float(np.max(np.abs(T_urdf - kin.fk(qi)))))
    return worst


def test_the_urdf_fk_to_the_tool_is_the_projects_fk_on_the_shipped_robot():
    robot = default_spec().robot
    rng = np.random.default_rng(20261217)
    lo, hi = np.array(robot.arm.position_min_rad), np.array(robot.arm.position_max_rad)
    q = rng.uniform(lo, hi, size=(300, robot.arm.n_joints))
    assert _fk_sweep(robot, q, analytic_ik=True) < 1e-9


@pytest.mark.parametrize("seed", range(6))
def test_the_urdf_fk_to_the_tool_is_the_projects_fk_on_random_robots(seed):
    rng = np.random.default_rng(seed)
    robot = _random_robot(rng)
    q = rng.uniform(-2 * math.pi, 2 * math.pi, size=(50, robot.arm.n_joints))
    assert _fk_sweep(robot, q, analytic_ik=False) < 1e-9


def test_a_wrong_frame_would_be_caught():
    # The check can fail: the same sweep against a tool moved 1 mm is far off.
    robot = default_spec().robot
    model = _load(robot_urdf(robot))
    kin = ArmKinematics.from_spec(robot.arm, tool=robot.arm.tool.matrix() + _tz(0.001))
    q = np.zeros(robot.arm.n_joints)
    model.update_cfg(dict(zip(arm_joint_names(robot), q)))
    assert np.max(np.abs(model.get_transform(TOOL_FRAME, BASE_LINK) - kin.fk(q))) > 5e-4


def _tz(z: float) -> np.ndarray:
    T = np.zeros((4, 4))
    T[2, 3] = z
    return T


def test_wheels_sit_at_the_mecanum_geometry_and_roll_the_robot_as_the_kinematics_drive_it():
    robot = default_spec().robot
    base = robot.base
    model = _load(robot_urdf(robot))
    assert [j for j in model.actuated_joint_names if j.endswith("_wheel_joint")] == list(wheel_joint_names(robot))
    r = base.wheel_radius_m
    mk = MecanumKinematics(base)
    rng = np.random.default_rng(7)
    for _ in range(20):
        twist = Twist2D(*rng.uniform(-1, 1, 3))
        w = mk.inverse(twist)                    # wheel speeds (rad/s) in wheel_order
        for i, (joint, link, (x, y)) in enumerate(zip(wheel_joint_names(robot), wheel_link_names(robot),
                                                      base.wheel_xy_m)):
            assert model.joint_map[joint].type == "continuous"
            theta = float(rng.uniform(-10, 10))
            model.update_cfg({joint: theta})
            T = model.get_transform(link, BASE_LINK)
            assert np.allclose(T[:3, 3], (x, y, r), atol=1e-12)
            # The direction a positive angle rolls the hub (rolling without slip: the hub moves
            # opposite to the contact point's motion relative to it), from the URDF alone.
            dtheta = 1e-6
            model.update_cfg({joint: theta + dtheta})
            T2 = model.get_transform(link, BASE_LINK)
            contact = np.linalg.inv(T) @ np.array([x, y, 0.0, 1.0])        # the material point on the ground now
            roll_dir = -(T2 @ contact - T @ contact)[:3] / (dtheta * r)
            assert math.isclose(np.linalg.norm(roll_dir), 1.0, abs_tol=1e-5) and abs(roll_dir[2]) < 1e-5
            side = np.array([-roll_dir[1], roll_dir[0], 0.0])                # z x roll_dir
            # The mecanum kinematics: r w_i is the hub velocity along the rolling direction plus
            # roller_sign times its component along the axle (eq. 1; the rollers take the rest).
            v_hub = np.array([twist.vx_m_s - twist.wz_rad_s * y, twist.vy_m_s + twist.wz_rad_s * x, 0.0])
            assert math.isclose(r * w[i], v_hub @ roll_dir + base.roller_sign[i] * (v_hub @ side), abs_tol=1e-5)
        model.update_cfg({j: 0.0 for j in wheel_joint_names(robot)})


def test_sensor_frames_and_mount_are_robot_toml_s():
    robot = default_spec().robot
    model = _load(robot_urdf(robot))
    assert np.allclose(model.get_transform(IMU_FRAME, BASE_LINK)[:3, 3], robot.imu.xyz_m, atol=1e-15)
    assert np.allclose(model.get_transform(DOSE_FRAME, BASE_LINK)[:3, 3], robot.dose.xyz_m, atol=1e-15)
    assert np.allclose(model.get_transform("arm_base_link", BASE_LINK), robot.arm.mount.matrix(), atol=1e-15)


def test_joint_names_are_the_logs_and_limits_the_specs():
    from ammr.bridge.recorder import joint_names_for

    spec = default_spec()
    assert arm_joint_names(spec.robot) == joint_names_for(spec)
    model = _load(spec_urdf(spec))
    for j, name in enumerate(arm_joint_names(spec.robot)):
        lim = model.joint_map[name].limit
        assert (lim.lower, lim.upper) == (spec.joint_limits.position_min_rad[j], spec.joint_limits.position_max_rad[j])
        assert lim.velocity == spec.joint_limits.velocity_max_rad_s[j]


def test_bad_input_is_refused_naming_the_field():
    robot = default_spec().robot
    with pytest.raises(InputError, match="robot"):
        robot_urdf("robot.toml")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="joint_velocity_max_rad_s") as ei:
        robot_urdf(robot, joint_velocity_max_rad_s=[1.0, 2.0])
    assert ei.value.field == "joint_velocity_max_rad_s"
    with pytest.raises(InputError, match="joint_effort_max_nm"):
        robot_urdf(robot, joint_effort_max_nm=[1.0, 1.0, 1.0, 1.0, 1.0, math.nan])


def test_ammr_urdf_prints_it_and_writes_it(capsys, tmp_path):
    assert main(["urdf"]) == 0
    out = capsys.readouterr().out
    assert out == spec_urdf(default_spec())
    target = tmp_path / "robot.urdf"
    assert main(["urdf", "-o", str(target)]) == 0
    assert target.read_text(encoding="utf-8") == out
    assert main(["urdf", "-o", str(tmp_path / "missing" / "x.urdf")]) == 1
    assert "--output" in capsys.readouterr().err
