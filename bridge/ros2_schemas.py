"""ROS 2 message definitions (``ros2msg``) embedded in the project, so a field log opens in
Foxglove, ``ros2 bag`` or any MCAP reader without ROS installed and without this project.

:data:`DEFINITIONS` holds one ``.msg`` text per type, field for field as the ROS 2 packages
define them (comments dropped, constants and default values kept): ``builtin_interfaces``,
``std_msgs``, ``geometry_msgs``, ``nav_msgs``, ``tf2_msgs``, ``sensor_msgs``,
``diagnostic_msgs``, ``rcl_interfaces``, ``visualization_msgs``, ``can_msgs`` (ros-industrial's, as ros2_socketcan
publishes it) and two types of our own, ``ammr_msgs/msg/DoseRate`` (no standard message fits a
dose-rate reading with its detector range, status and counting time) and
``ammr_msgs/msg/CanFrameBatch`` (the raw frames of a chunk as parallel arrays: the recorder's
``can_layout="batch"``).

:func:`full_text` concatenates a type with every type it depends on, in the form the MCAP
``ros2msg`` schema encoding requires (and that rosbag2's MCAP plugin writes): the top-level
definition first, then each dependency after a line of 80 ``=`` and a ``MSG: pkg/Name`` line,
each dependency once, depth first. :data:`SCHEMAS` is that text for every type the recorder
writes (:mod:`ammr.bridge.recorder`).
"""

from __future__ import annotations

import re

__all__ = ["DEFINITIONS", "RECORDED_TYPES", "SCHEMAS", "SEPARATOR", "dependencies", "full_text"]

SEPARATOR = "=" * 80

DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/msg/Time": """\
int32 sec
uint32 nanosec
""",
    "std_msgs/msg/Header": """\
builtin_interfaces/Time stamp
string frame_id
""",
    "std_msgs/msg/String": """\
string data
""",
    "builtin_interfaces/msg/Duration": """\
int32 sec
uint32 nanosec
""",
    "std_msgs/msg/ColorRGBA": """\
float32 r
float32 g
float32 b
float32 a
""",
    "geometry_msgs/msg/Point": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/msg/Vector3": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/msg/Quaternion": """\
float64 x 0
float64 y 0
float64 z 0
float64 w 1
""",
    "geometry_msgs/msg/Pose": """\
Point position
Quaternion orientation
""",
    "geometry_msgs/msg/PoseWithCovariance": """\
Pose pose
float64[36] covariance
""",
    "geometry_msgs/msg/Twist": """\
Vector3 linear
Vector3 angular
""",
    "geometry_msgs/msg/TwistWithCovariance": """\
Twist twist
float64[36] covariance
""",
    "geometry_msgs/msg/Transform": """\
Vector3 translation
Quaternion rotation
""",
    "geometry_msgs/msg/TransformStamped": """\
std_msgs/Header header
string child_frame_id
Transform transform
""",
    "nav_msgs/msg/Odometry": """\
std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
""",
    "tf2_msgs/msg/TFMessage": """\
geometry_msgs/TransformStamped[] transforms
""",
    "sensor_msgs/msg/JointState": """\
std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
""",
    "sensor_msgs/msg/Imu": """\
std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
""",
    "diagnostic_msgs/msg/KeyValue": """\
string key
string value
""",
    "diagnostic_msgs/msg/DiagnosticStatus": """\
byte OK=0
byte WARN=1
byte ERROR=2
byte STALE=3
byte level
string name
string message
string hardware_id
KeyValue[] values
""",
    "diagnostic_msgs/msg/DiagnosticArray": """\
std_msgs/Header header
DiagnosticStatus[] status
""",
    "rcl_interfaces/msg/Log": """\
byte DEBUG=10
byte INFO=20
byte WARN=30
byte ERROR=40
byte FATAL=50
builtin_interfaces/Time stamp
uint8 level
string name
string msg
string file
string function
uint32 line
""",
    "can_msgs/msg/Frame": """\
std_msgs/Header header
uint32 id
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data
""",
    # As ROS 2 Humble defines them (Iron and later append texture and mesh_file fields to Marker;
    # a reader takes the definition from the file, so Foxglove reads either).
    "visualization_msgs/msg/Marker": """\
int32 ARROW=0
int32 CUBE=1
int32 SPHERE=2
int32 CYLINDER=3
int32 LINE_STRIP=4
int32 LINE_LIST=5
int32 CUBE_LIST=6
int32 SPHERE_LIST=7
int32 POINTS=8
int32 TEXT_VIEW_FACING=9
int32 MESH_RESOURCE=10
int32 TRIANGLE_LIST=11
int32 ADD=0
int32 MODIFY=0
int32 DELETE=2
int32 DELETEALL=3
std_msgs/Header header
string ns
int32 id
int32 type
int32 action
geometry_msgs/Pose pose
geometry_msgs/Vector3 scale
std_msgs/ColorRGBA color
builtin_interfaces/Duration lifetime
bool frame_locked
geometry_msgs/Point[] points
std_msgs/ColorRGBA[] colors
string text
string mesh_resource
bool mesh_use_embedded_materials
""",
    "visualization_msgs/msg/MarkerArray": """\
Marker[] markers
""",
    # Ours. The constants are the DBC's value tables of DoseRate.dose_range / dose_status
    # (tests/test_recorder.py checks that they agree with ammr.protocol.messages).
    "ammr_msgs/msg/CanFrameBatch": """\
# Raw CAN frames of one bus and one direction, in the order they were seen (the recorder's
# can_layout="batch": one message per bus, direction and chunk instead of one can_msgs/Frame per
# frame). header.stamp: the first frame's receive time; header.frame_id: the bus. Frame i was
# received at header.stamp + dt_ns[0] + ... + dt_ns[i] (dt_ns[0] = 0): integer nanoseconds,
# exact. Its id, flags and dlc are the i-th elements, its bytes data[8*i : 8*i + dlc[i]] (8
# bytes per frame, zero padded, as can_msgs/Frame's uint8[8]).
std_msgs/Header header
uint32[] dt_ns                    # receive time after the previous frame's, ns
uint32[] id                       # arbitration id (29 bits when is_extended)
uint8[] dlc                       # data length, 0..8
uint8[] data                      # 8 bytes per frame
bool[] is_rtr
bool[] is_extended
bool[] is_error
""",
    "ammr_msgs/msg/DoseRate": """\
# One reading of the dose-rate sensor (DBC frame DoseRate) and where the base was when it
# arrived. header.stamp: reception time; header.frame_id: the frame of position (odom).
uint8 RANGE_LOW=0
uint8 RANGE_MEDIUM=1
uint8 RANGE_HIGH=2
uint8 STATUS_OK=0
uint8 STATUS_OVERRANGE=1
uint8 STATUS_WARMING_UP=2
uint8 STATUS_FAULT=3
std_msgs/Header header
float64 dose_rate_usv_h           # ambient dose equivalent rate, uSv/h
uint8 range                       # detector range in use (RANGE_*)
uint8 status                      # measurement status (STATUS_*)
float64 integration_time_s        # counting time of this reading, s
geometry_msgs/Point position      # base_link origin in odom (wheel odometry), m; z = 0
""",
}

_PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
                         "uint32", "int64", "uint64", "string", "wstring"})
_FIELD = re.compile(r"^\s*([A-Za-z][A-Za-z0-9_/]*)(?:\[[^\]]*\])?\s+[A-Za-z]")


def _key(type_name: str, package: str) -> str:
    """``Point`` (in geometry_msgs), ``std_msgs/Header`` or ``std_msgs/msg/Header`` -> the
    :data:`DEFINITIONS` key ``pkg/msg/Name``."""
    parts = type_name.split("/")
    if len(parts) == 1:
        return f"{package}/msg/{parts[0]}"
    return f"{parts[0]}/msg/{parts[-1]}"


def dependencies(datatype: str) -> list[str]:
    """The field types of ``datatype`` that are messages (keys of :data:`DEFINITIONS`), in
    field order, each once."""
    package = datatype.split("/")[0]
    out: list[str] = []
    for line in DEFINITIONS[datatype].splitlines():
        line = line.split("#", 1)[0]
        m = _FIELD.match(line)
        if m is None or "=" in line:
            continue   # blank, comment or constant
        t = m.group(1)
        if t in _PRIMITIVES:
            continue
        key = _key(t, package)
        if key not in DEFINITIONS:
            raise KeyError(f"{datatype}: field type {t!r} has no definition here")
        if key not in out:
            out.append(key)
    return out


def full_text(datatype: str) -> str:
    """The complete ``ros2msg`` definition of ``datatype`` (``pkg/msg/Name``) with every
    dependency, as an MCAP Schema record holds it."""
    if datatype not in DEFINITIONS:
        raise KeyError(f"no ROS 2 definition for {datatype!r} here (have: {', '.join(sorted(DEFINITIONS))})")
    parts = [DEFINITIONS[datatype].rstrip("\n")]
    seen = {datatype}

    def visit(t: str) -> None:
        for dep in dependencies(t):
            if dep in seen:
                continue
            seen.add(dep)
            pkg, _, name = dep.split("/")
            parts.append(f"{SEPARATOR}\nMSG: {pkg}/{name}\n{DEFINITIONS[dep].rstrip(chr(10))}")
            visit(dep)

    visit(datatype)
    return "\n".join(parts) + "\n"


#: The types the recorder writes.
RECORDED_TYPES = ("can_msgs/msg/Frame", "nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage", "std_msgs/msg/String",
                  "sensor_msgs/msg/JointState", "sensor_msgs/msg/Imu", "ammr_msgs/msg/DoseRate",
                  "diagnostic_msgs/msg/DiagnosticArray", "rcl_interfaces/msg/Log", "visualization_msgs/msg/MarkerArray",
                  "ammr_msgs/msg/CanFrameBatch")

#: ``datatype -> complete ros2msg text`` for :data:`RECORDED_TYPES`.
SCHEMAS: dict[str, str] = {t: full_text(t) for t in RECORDED_TYPES}
