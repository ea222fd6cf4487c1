"""The robot's URDF, generated from robot.toml: one generator for the ROS node
(``/robot_description``, robot_state_publisher) and the MCAP logs (Foxglove's 3D panel).

Pure: a :class:`~ammr.firmware_spec.robot.RobotSpec` in, URDF text out (no files, no clocks).

Frames (REP-103/105; ``base_link`` on the ground plane below the base's centre, x forward, y left)::

    base_link
    |- <wheel>_wheel            continuous, <wheel>_wheel_joint, at (x_i, y_i, r), axis +y
    |- imu_link                 fixed, robot.toml [sensors.imu] xyz_m (axes along base_link)
    |- dose_sensor_link         fixed, robot.toml [sensors.dose] xyz_m
    `- arm_base_link            fixed, [arm.mount] (T_base_link_arm_base = DH frame 0)
       `- link 1 ... link n     revolute, the arm's joints (UR names for a 6-joint UR model)
          `- flange             fixed (DH frame n)
             `- tool0           fixed, [arm.tool] (T_flange_tool)

The wheels: ``wheel_order`` numbers them, ``MecanumGeometry.wheel_xy_m`` places them; each
spins about its +y axis, so a positive joint angle rolls the robot forward (robot.toml: a
positive wheel speed drives forward on every wheel, the firmware mirrors the left motors).

The arm (standard DH, paper eq. 6: ``F_i = F_{i-1} Rz(q_i + off_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``)
without any matrix-to-angles conversion: URDF link i is ``L_i = F_{i-1} Rz(q_i)`` (the joint
rotates about its own z), and the fixed part of the next step is the joint origin
``Rz(off_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, which is exactly ``xyz = (a_i cos off_i, a_i sin
off_i, d_i)``, ``rpy = (alpha_i, 0, off_i)`` (URDF's ``R = Rz(yaw) Ry(pitch) Rx(roll)``). So
``T_base_link_tool`` of the URDF is ``ArmKinematics.fk`` with the mount and the tool, for every
joint vector (``tests/test_urdf.py`` checks it with yourdfpy).

Visuals are boxes and cylinders (no meshes): the chassis, the wheels, one cylinder per DH offset
and length, small boxes for the sensors.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ammr.errors import InputError
from ammr.firmware_spec.robot import ArmSpec, MecanumGeometry, RobotSpec

__all__ = ["BASE_LINK", "ODOM_FRAME", "ARM_BASE_LINK", "FLANGE_LINK", "TOOL_FRAME", "IMU_FRAME", "DOSE_FRAME",
           "UR_JOINT_NAMES", "UR_LINK_NAMES", "arm_joint_names", "arm_link_names", "wheel_joint_names",
           "wheel_link_names", "robot_urdf", "spec_urdf", "UrdfJoint", "urdf_joints"]

BASE_LINK = "base_link"
ODOM_FRAME = "odom"
ARM_BASE_LINK = "arm_base_link"
FLANGE_LINK = "flange"
TOOL_FRAME = "tool0"
IMU_FRAME = "imu_link"
DOSE_FRAME = "dose_sensor_link"

#: Universal Robots' names (ur_description), used when robot.toml's arm is a 6-joint UR model.
UR_JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
                  "wrist_3_joint")
UR_LINK_NAMES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")

# Visual sizes (m): only for the picture, the kinematics never read them.
_WHEEL_WIDTH_M = 0.06
_ARM_RADIUS_M = 0.045
_SENSOR_BOX_M = 0.04


def _is_ur(arm: ArmSpec) -> bool:
    return arm.n_joints == 6 and str(arm.model).upper().startswith("UR")


def arm_joint_names(arm: ArmSpec | RobotSpec) -> tuple[str, ...]:
    """UR joint names for a 6-joint UR arm (robot.toml ``[arm] model = "UR…"``), else
    ``joint_1`` … ``joint_n`` (the names ``/joint_states`` uses, in the logs and on ROS)."""
    arm = arm.arm if isinstance(arm, RobotSpec) else arm
    return UR_JOINT_NAMES if _is_ur(arm) else tuple(f"joint_{i + 1}" for i in range(arm.n_joints))


def arm_link_names(arm: ArmSpec | RobotSpec) -> tuple[str, ...]:
    """The child link of each arm joint (UR's names for a UR model, else ``arm_link_1`` …)."""
    arm = arm.arm if isinstance(arm, RobotSpec) else arm
    return UR_LINK_NAMES if _is_ur(arm) else tuple(f"arm_link_{i + 1}" for i in range(arm.n_joints))


def wheel_joint_names(base: MecanumGeometry | RobotSpec) -> tuple[str, ...]:
    """``<wheel>_wheel_joint`` in robot.toml's ``wheel_order`` (the kinematics' wheel order)."""
    base = base.base if isinstance(base, RobotSpec) else base
    return tuple(f"{name}_wheel_joint" for name in base.wheel_order)


def wheel_link_names(base: MecanumGeometry | RobotSpec) -> tuple[str, ...]:
    base = base.base if isinstance(base, RobotSpec) else base
    return tuple(f"{name}_wheel" for name in base.wheel_order)


def _num(x: float) -> str:
    # repr: the shortest text that reads back as the same float (the FK check is at 1e-9)
    x = float(x)
    return "0" if x == 0.0 else repr(x)


def _vec(v: Sequence[float]) -> str:
    return " ".join(_num(x) for x in v)


def _origin(parent: ET.Element, xyz: Sequence[float], rpy: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
    ET.SubElement(parent, "origin", xyz=_vec(xyz), rpy=_vec(rpy))


def _link(robot: ET.Element, name: str, visuals: Sequence[tuple[str, dict, Sequence[float], Sequence[float], str]] = ()
          ) -> None:
    """A link with visuals ``(shape, attributes, xyz, rpy, material)``."""
    link = ET.SubElement(robot, "link", name=name)
    for shape, attrs, xyz, rpy, material in visuals:
        vis = ET.SubElement(link, "visual")
        _origin(vis, xyz, rpy)
        geom = ET.SubElement(vis, "geometry")
        ET.SubElement(geom, shape, {k: (v if isinstance(v, str) else _vec(v) if isinstance(v, (tuple, list))
                                        else _num(v)) for k, v in attrs.items()})
        ET.SubElement(vis, "material", name=material)


def _joint(robot: ET.Element, name: str, kind: str, parent: str, child: str, xyz: Sequence[float],
           rpy: Sequence[float] = (0.0, 0.0, 0.0), axis: Sequence[float] | None = None,
           limit: dict[str, float] | None = None) -> None:
    j = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(j, "parent", link=parent)
    ET.SubElement(j, "child", link=child)
    _origin(j, xyz, rpy)
    if axis is not None:
        ET.SubElement(j, "axis", xyz=_vec(axis))
    if limit is not None:
        ET.SubElement(j, "limit", {k: _num(v) for k, v in limit.items()})


def _check_per_joint(values: Sequence[float] | None, n: int, field: str) -> tuple[float, ...] | None:
    if values is None:
        return None
    out = tuple(float(v) for v in values)
    if len(out) != n or not all(math.isfinite(v) and v >= 0 for v in out):
        raise InputError(f"{field} = {list(values)!r}: must be {n} finite numbers >= 0", field=field,
                         value=list(values))
    return out


def robot_urdf(robot: RobotSpec, *, name: str | None = None,
               joint_velocity_max_rad_s: Sequence[float] | None = None,
               joint_effort_max_nm: Sequence[float] | None = None) -> str:
    """The URDF of ``robot`` (see the module docstring for the tree and the frames), as text.

    ``joint_velocity_max_rad_s`` / ``joint_effort_max_nm``: the arm joints' ``<limit velocity
    effort>`` (URDF requires both; behaviour.toml ``[limits.joints]`` has the velocities,
    ``Spec.joint_limits.velocity_max_rad_s``); 0 where not given (unknown). ``name``: the robot's
    name (default robot.toml's ``name``).
    """
    if not isinstance(robot, RobotSpec):
        raise InputError(f"robot = {robot!r}: must be a RobotSpec (ammr.firmware_spec.load_robot())", field="robot",
                         value=repr(robot)[:80])
    arm, base = robot.arm, robot.base
    n = arm.n_joints
    vmax = _check_per_joint(joint_velocity_max_rad_s, n, "joint_velocity_max_rad_s") or (0.0,) * n
    emax = _check_per_joint(joint_effort_max_nm, n, "joint_effort_max_nm") or (0.0,) * n
    root = ET.Element("robot", name=name or robot.name)
    for mat, rgba in (("chassis", "0.25 0.28 0.32 1"), ("wheel", "0.08 0.08 0.08 1"), ("arm", "0.72 0.76 0.80 1"),
                      ("joint", "0.15 0.35 0.65 1"), ("sensor", "0.90 0.55 0.10 1"), ("tool", "0.80 0.10 0.10 1")):
        ET.SubElement(ET.SubElement(root, "material", name=mat), "color", rgba=rgba)

    # -- the base ------------------------------------------------------------------------------
    r = base.wheel_radius_m
    mount_z = arm.mount.xyz_m[2]
    top = max(mount_z, 2.2 * r)            # the chassis reaches up to the arm's mount
    bottom = 0.5 * r
    size = (2.0 * base.l1_m + r, max(2.0 * base.l2_m - _WHEEL_WIDTH_M - 0.02, 0.05), top - bottom)
    _link(root, BASE_LINK, [("box", {"size": size}, (0.0, 0.0, 0.5 * (top + bottom)), (0.0, 0.0, 0.0), "chassis")])
    for joint, link, (x, y) in zip(wheel_joint_names(base), wheel_link_names(base), base.wheel_xy_m):
        _link(root, link, [("cylinder", {"radius": r, "length": _WHEEL_WIDTH_M}, (0.0, 0.0, 0.0),
                            (math.pi / 2, 0.0, 0.0), "wheel"),
                           # a spoke, so the rotation shows
                           ("box", {"size": (1.6 * r, _WHEEL_WIDTH_M * 1.05, 0.2 * r)}, (0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0), "joint")])
        _joint(root, joint, "continuous", BASE_LINK, link, (x, y, r), axis=(0.0, 1.0, 0.0))
    for frame, xyz in ((IMU_FRAME, robot.imu.xyz_m), (DOSE_FRAME, robot.dose.xyz_m)):
        _link(root, frame, [("box", {"size": (_SENSOR_BOX_M,) * 3}, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "sensor")])
        _joint(root, f"{frame}_joint", "fixed", BASE_LINK, frame, xyz)

    # -- the arm ---------------------------------------------------------------------------------
    _link(root, ARM_BASE_LINK, [("cylinder", {"radius": 1.4 * _ARM_RADIUS_M, "length": 0.02}, (0.0, 0.0, 0.01),
                                 (0.0, 0.0, 0.0), "joint")])
    _joint(root, "arm_mount_joint", "fixed", BASE_LINK, ARM_BASE_LINK, arm.mount.xyz_m, arm.mount.rpy_rad)
    parent = ARM_BASE_LINK
    origin_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    origin_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    for i, (joint, link, row) in enumerate(zip(arm_joint_names(arm), arm_link_names(arm), arm.dh)):
        off, d, a, alpha = row.theta_offset_rad, row.d_m, row.a_m, row.alpha_rad
        visuals: list = [("cylinder", {"radius": _ARM_RADIUS_M, "length": 2.2 * _ARM_RADIUS_M}, (0.0, 0.0, 0.0),
                          (0.0, 0.0, 0.0), "joint")]
        if d != 0.0:     # the offset along the joint axis
            visuals.append(("cylinder", {"radius": 0.8 * _ARM_RADIUS_M, "length": abs(d)}, (0.0, 0.0, d / 2),
                            (0.0, 0.0, 0.0), "arm"))
        if a != 0.0:     # the link length, along x of the offset-turned frame
            visuals.append(("cylinder", {"radius": 0.8 * _ARM_RADIUS_M, "length": abs(a)},
                            (0.5 * a * math.cos(off), 0.5 * a * math.sin(off), d), (0.0, math.pi / 2, off), "arm"))
        _link(root, link, visuals)
        lo, hi = arm.position_min_rad[i], arm.position_max_rad[i]
        _joint(root, joint, "revolute", parent, link, origin_xyz, origin_rpy, axis=(0.0, 0.0, 1.0),
               limit={"lower": lo, "upper": hi, "effort": emax[i], "velocity": vmax[i]})
        # Rz(off) Tz(d) Tx(a) Rx(alpha): the fixed rest of DH step i, exact in xyz/rpy
        origin_xyz = (a * math.cos(off), a * math.sin(off), d)
        origin_rpy = (alpha, 0.0, off)
        parent = link
    _link(root, FLANGE_LINK)
    _joint(root, "flange_joint", "fixed", parent, FLANGE_LINK, origin_xyz, origin_rpy)
    _link(root, TOOL_FRAME, [("box", {"size": (0.02, 0.02, 0.04)}, (0.0, 0.0, 0.02), (0.0, 0.0, 0.0), "tool")])
    _joint(root, "tool_joint", "fixed", FLANGE_LINK, TOOL_FRAME, arm.tool.xyz_m, arm.tool.rpy_rad)

    ET.indent(root, space="  ")
    source = robot.source.replace("--", "- -")      # '--' may not appear in an XML comment
    head = (f'<?xml version="1.0"?>\n<!-- Generated from {source} by ammr.kinematics.urdf.robot_urdf '
            f'(ammr urdf); do not edit. -->\n')
    return head + ET.tostring(root, encoding="unicode") + "\n"


def spec_urdf(spec) -> str:
    """:func:`robot_urdf` of a whole :class:`~ammr.firmware_spec.spec.Spec`: robot.toml's
    geometry with behaviour.toml's joint velocity limits. What the ROS node and the logs publish."""
    return robot_urdf(spec.robot, joint_velocity_max_rad_s=spec.joint_limits.velocity_max_rad_s)


# =============================================================================================
# The joint tree, read back from URDF text: what robot_state_publisher computes, for writers
# that have no ROS (the MCAP recorder's /tf_static and joint /tf).
@dataclass(frozen=True, slots=True)
class UrdfJoint:
    """One ``<joint>``: ``T_parent_child(q) = origin * R(axis, q)`` (revolute/continuous) or
    ``origin`` (fixed). ``origin`` is a 4x4 homogeneous matrix (URDF ``rpy``: ``Rz Ry Rx``)."""

    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray
    axis: tuple[float, float, float]

    @property
    def movable(self) -> bool:
        return self.kind in ("revolute", "continuous")

    def transform(self, q_rad: float = 0.0) -> np.ndarray:
        """``T_parent_child`` at joint angle ``q_rad`` (ignored for a fixed joint)."""
        if not self.movable:
            return self.origin
        x, y, z = self.axis
        c, s = math.cos(q_rad), math.sin(q_rad)
        C = 1.0 - c
        R = np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                      [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                      [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])
        T = np.eye(4)
        T[:3, :3] = R
        return self.origin @ T


def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def urdf_joints(text: str) -> tuple[UrdfJoint, ...]:
    """The joints of a URDF, in document order (the generator writes parents first)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise InputError(f"the URDF does not parse: {exc}", field="urdf", value=text[:80]) from None
    out = []
    for j in root.iter("joint"):
        o = j.find("origin")
        xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
        rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
        T = np.eye(4)
        T[:3, :3] = _rpy_matrix(*rpy)
        T[:3, 3] = xyz
        a = j.find("axis")
        axis = tuple(float(v) for v in (a.get("xyz", "1 0 0") if a is not None else "1 0 0").split())
        n = math.sqrt(sum(v * v for v in axis)) or 1.0
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            raise InputError(f"URDF joint {j.get('name')!r} has no parent or child link", field="urdf",
                             value=j.get("name"))
        out.append(UrdfJoint(j.get("name", ""), j.get("type", "fixed"), parent.get("link", ""), child.get("link", ""),
                             T, (axis[0] / n, axis[1] / n, axis[2] / n)))
    return tuple(out)
