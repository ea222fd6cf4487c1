"""Field-session logging: an MCAP file with ROS 2 message schemas (``ros2msg`` + CDR), so
Foxglove, ``ros2 bag`` and any MCAP reader open it without ROS and without this project.

Every raw CAN frame is logged (``/can/<bus>/rx`` and ``/can/<bus>/tx``, ``can_msgs/msg/Frame``)
beside the topics the bridge decodes from them. Or, with ``can_layout="batch"``, the raw frames
batched: one ``ammr_msgs/msg/CanFrameBatch`` message per bus, direction and chunk on
``/can/<bus>/rx/batch`` and ``/can/<bus>/tx/batch`` (parallel arrays: the time after the
previous frame in integer ns, id, dlc, 8 data bytes, flags; the batch closes with its chunk,
so the 0.25 s crash-loss bound holds). One message per frame costs at least the 16-byte MCAP
message index entry per frame (a saturated bus: 9,000 frames/s, 0.52 GB/h for the index alone);
a batch costs one entry per 0.25 s. The price: a viewer shows a batch, not one can_msgs/Frame
per frame (``ammr log`` reads both layouts alike; bench/README.md "Field logs" has the sizes).

=================  ======================================  ==========================================
topic              type                                    from
=================  ======================================  ==========================================
/odom              nav_msgs/msg/Odometry                   every odometry sample (odom -> base_link)
/tf                tf2_msgs/msg/TFMessage                  the same pose, as a transform
/joint_states      sensor_msgs/msg/JointState              every complete set of JointState frames
/imu               sensor_msgs/msg/Imu                     every paired gyro + accel sample
/dose_rate         ammr_msgs/msg/DoseRate                  every DoseRate reading (+ odometry position)
/diagnostics       diagnostic_msgs/msg/DiagnosticArray     bridge + node health, ~1 Hz and on changes
/events            rcl_interfaces/msg/Log                  every bridge event (enable, estop, node_lost…)
/dose_markers      visualization_msgs/msg/MarkerArray      each dose reading as a coloured sphere (odom)
/robot_description std_msgs/msg/String                     the URDF from robot.toml, once at the start
/tf_static         tf2_msgs/msg/TFMessage                  the URDF's fixed joints, once at the start
=================  ======================================  ==========================================

The robot in 3D: ``/robot_description`` carries :func:`ammr.kinematics.urdf.spec_urdf` (also an
attachment ``robot.urdf``), ``/tf_static`` its fixed joints (mount, sensors, flange, tool), and
``/tf`` besides ``odom -> base_link`` the movable joints' transforms (arm and wheels, at most
``joint_tf_rate_hz``), what robot_state_publisher would have put in a ROS bag: a viewer that
reads only TF (Foxglove's 3D panel) shows the arm and the turning wheels. ``/joint_states``
holds the arm's joints and then the four wheels (their angles from the decoded encoder counts).

:class:`McapRecorder` is a sink, not a runtime: no thread, no clock (one ``time.time_ns()`` at
construction when ``t0_unix_ns`` is not given). Whoever drives the bridge feeds it —
:meth:`~McapRecorder.attach` subscribes to a :class:`~ammr.bridge.core.BridgeCore`'s topics (the
callbacks run on the thread that drives the core), :meth:`~McapRecorder.record_frame` takes the
frames a tap or sniffer sees (:meth:`~McapRecorder.record_frames` / :class:`FrameBlock` a block of
them at once, as ``ammr log import`` does). Writes are serialised by a lock, so a sniffer thread
and the bridge loop may feed the same recorder.

Lifecycle, as in mcap's own writer: construction starts the file and registers every schema and
channel (so an unused topic still shows with 0 messages); ``record_*`` add messages;
:meth:`~McapRecorder.finish` writes the summary and closes a file the recorder opened.

Times: the runner's clock ``t_s`` maps to ``log_time = publish_time = header.stamp =
t0_unix_ns + round(t_s * 1e9)`` integer nanoseconds. The metadata record ``ammr.recording``
keeps ``t0_unix_ns`` (and the spec, the joint names), so a reader recovers ``t_s``.

Names and conventions (REP-103/105): ``odom`` -> ``base_link``; the twist of ``/odom`` is the
body twist, in ``base_link``; the yaw is a quaternion about z. ``/imu`` is in ``imu_link`` (at robot.toml
``[sensors.imu]``, axes along base_link's; the ROS node's frame too), without orientation
(``orientation_covariance[0] = -1``, as sensor_msgs/Imu says). ``/joint_states`` names the joints
as Universal Robots' ROS packages do (``shoulder_pan_joint`` … ``wrist_3_joint``) when the arm
is a 6-joint UR model in robot.toml, else ``joint_1`` … ``joint_n`` (``joint_names=`` overrides);
``effort`` carries the joint motor current in A (the boards report no torque). All covariances
are zero (unknown).

The CDR encoders are written out here rather than interpreted from the schema per message: a
saturated bus is ~9,000 frames/s, recorded on the bridge's recording thread. The frequent
topics (/odom, /tf, /imu, /joint_states) are one ``struct`` pack each, their layout computed
once (:class:`_Layout`); the raw frames are packed in bulk when their chunk closes
(:mod:`ammr.bridge.mcap_writer`, which writes the file). ``tests/test_recorder.py`` checks every
encoder against mcap_ros2's reference decoder and encoder (the batch encoder:
``tests/test_log_batch.py``).
"""

from __future__ import annotations

import io
import math
import os
import struct
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any, Self

from ammr import __version__
from ammr.errors import InputError
from ammr.firmware_spec.spec import Spec
from ammr.protocol.frame import Frame

from ammr.bridge.mcap_writer import ChunkWriter
from ammr.bridge.ros2_schemas import SCHEMAS
from ammr.bridge.diagnostics import ERROR, OK, STALE, WARN, bridge_status, fmt_number, node_status
from ammr.kinematics.urdf import IMU_FRAME, UrdfJoint
from ammr.bridge.state import BridgeEvent, BridgeState, DoseSample, ImuSample, JointStates

#: The zstd level of the chunks (zstandard's default, as mcap's writer; bench/logs.py measures
#: the others: higher levels save ~1-3 % of the file for 2-5x the compression time).
ZSTD_LEVEL = 3

__all__ = [
    "EVENT_LOGGER",
    "dose_color",
    "METADATA_NAME",
    "TOPICS",
    "UR_JOINT_NAMES",
    "McapRecorder",
    "FrameBlock",
    "can_topic",
    "can_batch_topic",
    "encode_can_batch",
    "CAN_BATCH_TYPE",
    "CAN_LAYOUTS",
    "joint_names_for",
]

#: Decoded topics and their types.
TOPICS: dict[str, str] = {
    "/odom": "nav_msgs/msg/Odometry",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/imu": "sensor_msgs/msg/Imu",
    "/dose_rate": "ammr_msgs/msg/DoseRate",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/events": "rcl_interfaces/msg/Log",
    "/dose_markers": "visualization_msgs/msg/MarkerArray",
    "/robot_description": "std_msgs/msg/String",
    "/tf_static": "tf2_msgs/msg/TFMessage",
}
CAN_TYPE = "can_msgs/msg/Frame"
CAN_BATCH_TYPE = "ammr_msgs/msg/CanFrameBatch"
#: The raw-frame layouts (``McapRecorder(can_layout=...)``).
CAN_LAYOUTS = ("frames", "batch")
METADATA_NAME = "ammr.recording"
EVENT_LOGGER = "ammr_bridge"          # rcl_interfaces/Log.name of the bridge events
UR_JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
                  "wrist_3_joint")

# rcl_interfaces/Log levels and diagnostic_msgs/DiagnosticStatus levels.
_INFO, _WARN, _ERROR = 20, 30, 40
_OK, _DWARN, _DERROR, _STALE = OK, WARN, ERROR, STALE   # diagnostic_msgs levels
_EVENT_LEVEL = {"estop": _ERROR, "recording_failed": _ERROR, "node_lost": _WARN, "node_rebooted": _WARN, "estop_reassert": _ERROR,
                "arm_stream_stopped": _WARN,
                "arm_held": _WARN, "twist_timeout": _WARN, "gcs_lost": _WARN}


def can_topic(channel: str, direction: str) -> str:
    """``/can/<channel>/rx`` or ``/can/<channel>/tx``."""
    return f"/can/{channel}/{direction}"


def can_batch_topic(channel: str, direction: str) -> str:
    """``/can/<channel>/rx/batch`` or ``/can/<channel>/tx/batch`` (``can_layout="batch"``)."""
    return f"/can/{channel}/{direction}/batch"


_U32_MAX = 0xFFFFFFFF


def encode_can_batch(bus: bytes, times: Sequence[int], ids: Sequence[int], datas: Sequence[bytes]) -> bytes:
    """The CDR payload of an ``ammr_msgs/msg/CanFrameBatch``: ``bus`` (header.frame_id, utf-8),
    the frames' receive times (UNIX ns, non-decreasing, consecutive ones < 2**32 ns apart: the
    recorder starts a new batch otherwise), their ids and data (at most 8 bytes each)."""
    import numpy as np

    n = len(times)
    t = np.array(times, np.int64)
    dt = np.zeros(n, "<u4")
    dt[1:] = np.diff(t)
    fid = np.array(ids, "<u4")
    dlc = np.fromiter(map(len, datas), np.uint8, n)
    data = np.array(datas, "S8").tobytes()
    ext = (fid > 0x7FF).astype(np.uint8).tobytes()
    zeros = bytes(n)
    sec, nsec = divmod(int(times[0]), 1_000_000_000)
    k = len(bus) + 1
    count = _U32.pack(n)
    pad = _ZEROS[:-n % 4]
    return b"".join((_ENCAP, _STAMP.pack(sec, nsec), _U32.pack(k), bus, b"\0", _ZEROS[:-(8 + 4 + k) % 4],
                     count, dt.tobytes(), count, fid.tobytes(), count, dlc.tobytes(), pad, _U32.pack(8 * n), data,
                     count, zeros, pad, count, ext, pad, count, zeros))


def joint_names_for(spec: Spec) -> tuple[str, ...]:
    """UR joint names for a 6-joint UR arm (robot.toml ``[arm] model = "UR…"``), else
    ``joint_1`` … ``joint_n``."""
    arm = spec.robot.arm
    n = arm.n_joints
    if n == 6 and str(getattr(arm, "model", "")).upper().startswith("UR"):
        return UR_JOINT_NAMES
    return tuple(f"joint_{i + 1}" for i in range(n))


# =============================================================================================
# CDR (little endian, plain CDR as ROS 2 uses it): primitives aligned to their size, counted
# from the end of the 4-byte encapsulation header.
_ENCAP = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_I32 = struct.Struct("<i")
_STAMP = struct.Struct("<iI")
_ZEROS = bytes(64)


class _Cdr:
    __slots__ = ("b",)

    def __init__(self) -> None:
        self.b = bytearray(_ENCAP)

    def align(self, n: int) -> None:
        pad = -(len(self.b) - 4) % n
        if pad:
            self.b += _ZEROS[:pad]

    def u8(self, v: int) -> None:
        self.b.append(v)

    def u32(self, v: int) -> None:
        self.align(4)
        self.b += _U32.pack(v)

    def string(self, s: str) -> None:
        data = s.encode()
        self.u32(len(data) + 1)
        self.b += data
        self.b.append(0)

    def header(self, ns: int, frame_id: str) -> None:
        self.stamp(ns)
        self.string(frame_id)

    def stamp(self, ns: int) -> None:
        self.align(4)
        self.b += _STAMP.pack(*divmod(ns, 1_000_000_000))

    def f64(self, *values: float) -> None:
        """Consecutive float64 fields (or a fixed-size float64 array)."""
        self.align(8)
        self.b += struct.pack(f"<{len(values)}d", *values)

    def i32(self, v: int) -> None:
        self.align(4)
        self.b += _I32.pack(v)

    def f32(self, *values: float) -> None:
        self.align(4)
        self.b += struct.pack(f"<{len(values)}f", *values)

    def f64_seq(self, values: Sequence[float]) -> None:
        self.u32(len(values))
        if values:
            self.f64(*values)

    def string_seq(self, values: Sequence[str]) -> None:
        self.u32(len(values))
        for s in values:
            self.string(s)

    def bytes(self) -> bytes:
        return bytes(self.b)




class _Layout:
    """A CDR message of fixed shape as one ``struct`` format (the same alignment rules as
    :class:`_Cdr`): the per-message encoders of the frequent topics are one ``pack`` each, their
    strings (frame ids, joint names) and zero covariances laid out once."""

    def __init__(self) -> None:
        self.parts = ["<4s"]
        self.off = 0

    def _align(self, n: int) -> None:
        pad = -self.off % n
        if pad:
            self.parts.append(f"{pad}x")
            self.off += pad

    def u32(self) -> None:
        self._align(4)
        self.parts.append("I")
        self.off += 4

    def stamp(self) -> None:
        self._align(4)
        self.parts.append("iI")
        self.off += 8

    def string(self, s: str) -> None:
        """Takes two arguments: ``len(s) + 1`` and the encoded string."""
        self.u32()
        n = len(s.encode()) + 1
        self.parts.append(f"{n}s")
        self.off += n

    def f64(self, k: int) -> None:
        self._align(8)
        self.parts.append(f"{k}d")
        self.off += 8 * k

    def zeros64(self, k: int) -> None:
        """``k`` float64 zeros (no arguments)."""
        self._align(8)
        self.parts.append(f"{8 * k}x")
        self.off += 8 * k

    def struct(self) -> struct.Struct:
        return struct.Struct("".join(self.parts))


def _str_args(s: str) -> tuple[int, bytes]:
    b = s.encode()
    return len(b) + 1, b


def _quat_mul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """Hamilton product of ``(x, y, z, w)`` quaternions: the rotation ``R(a) @ R(b)``."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


# =============================================================================================
class McapRecorder:
    """Record a bridge session into an MCAP file (see the module docstring).

    ``path_or_stream``: a file name (created/overwritten, closed by :meth:`finish`) or a binary
    stream opened for writing (left open). ``spec``: the firmware spec the session runs
    (buses, frame senders, joint count; the embedded default if None). ``t0_unix_ns``: the UNIX
    time in ns of ``t_s = 0`` on the runner's clock (default: now). ``diagnostics_period_s``:
    the ``/diagnostics`` rate when attached. ``compression``: "zstd", "lz4" or "none".
    ``can_layout``: "frames" (default: one can_msgs/Frame per frame on ``/can/<bus>/rx|tx``) or
    "batch" (one ammr_msgs/CanFrameBatch per bus, direction and chunk on
    ``/can/<bus>/rx|tx/batch``; see the module docstring).
    """

    # set in _init_robot, read by methods written before it
    _wheel_rad: list[float]
    _next_joint_tf_ns: int


    def __init__(self, path_or_stream: str | os.PathLike | IO[bytes], spec: Spec | None = None, *,
                 t0_unix_ns: int | None = None, joint_names: Sequence[str] | None = None,
                 diagnostics_period_s: float = 1.0, compression: str = "zstd", chunk_size: int = 1 << 20,
                 chunk_duration_s: float | None = 0.25, fsync: bool = False,
                 metadata: dict[str, str] | None = None, joint_tf_rate_hz: float = 20.0,
                 zstd_level: int = ZSTD_LEVEL, can_layout: str = "frames") -> None:
        if spec is None:
            from ammr.firmware_spec import default_spec

            spec = default_spec()
        self.spec = spec
        if can_layout not in CAN_LAYOUTS:
            raise InputError(f"can_layout = {can_layout!r}: must be 'frames' (one can_msgs/Frame per frame) or "
                             "'batch' (one ammr_msgs/CanFrameBatch per bus, direction and chunk)",
                             field="can_layout", value=can_layout)
        self.can_layout = can_layout
        self._batch = can_layout == "batch"
        if t0_unix_ns is None:
            t0_unix_ns = time.time_ns()
        if isinstance(t0_unix_ns, bool) or not isinstance(t0_unix_ns, int) or t0_unix_ns < 0:
            raise InputError(f"t0_unix_ns = {t0_unix_ns!r}: must be a non-negative integer (ns since 1970)",
                             field="t0_unix_ns", value=t0_unix_ns)
        self.t0_unix_ns = t0_unix_ns
        if not (isinstance(diagnostics_period_s, (int, float)) and diagnostics_period_s > 0):
            raise InputError(f"diagnostics_period_s = {diagnostics_period_s!r}: must be > 0",
                             field="diagnostics_period_s", value=diagnostics_period_s)
        self.diagnostics_period_s = float(diagnostics_period_s)
        if chunk_duration_s is not None and not (isinstance(chunk_duration_s, (int, float))
                                                 and not isinstance(chunk_duration_s, bool)
                                                 and 0 < chunk_duration_s <= 60):
            raise InputError(f"chunk_duration_s = {chunk_duration_s!r}: must be in (0, 60] s, or None (size only)",
                             field="chunk_duration_s", value=chunk_duration_s)
        self.chunk_duration_s = chunk_duration_s
        self._chunk_ns = None if chunk_duration_s is None else round(chunk_duration_s * 1e9)
        self._chunk_open_ns: int | None = None   # log time of the first message of the open chunk
        self.fsync = bool(fsync)
        #: Chunks closed on time (:meth:`flush`), and flushes to the file in all.
        self.flushes = 0
        n = spec.robot.arm.n_joints
        names = tuple(joint_names) if joint_names is not None else joint_names_for(spec)
        if len(names) != n or not all(isinstance(s, str) and s for s in names):
            raise InputError(f"joint_names = {joint_names!r}: must be {n} non-empty names", field="joint_names",
                             value=joint_names)
        self.joint_names = names
        try:
            comp = {"zstd": "zstd", "lz4": "lz4", "none": ""}[compression]
        except KeyError:
            raise InputError(f"compression = {compression!r}: must be 'zstd', 'lz4' or 'none'", field="compression",
                             value=compression) from None
        if isinstance(zstd_level, bool) or not isinstance(zstd_level, int) or not 1 <= zstd_level <= 22:
            raise InputError(f"zstd_level = {zstd_level!r}: must be an integer in [1, 22]", field="zstd_level",
                             value=zstd_level)
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise InputError(f"chunk_size = {chunk_size!r}: must be a positive number of bytes", field="chunk_size",
                             value=chunk_size)
        self._chunk_size = chunk_size

        self.path: Path | None = None
        if isinstance(path_or_stream, (str, os.PathLike)):
            self.path = Path(path_or_stream)
            try:
                self._stream: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed by finish()
            except OSError as exc:
                raise InputError(f"cannot write the log {str(self.path)!r}: {exc.strerror}", field="path",
                                 value=str(self.path)) from None
            self._owns = True
        else:
            if not hasattr(path_or_stream, "write"):
                raise InputError(f"path_or_stream = {path_or_stream!r}: must be a path or a binary stream",
                                 field="path_or_stream", value=path_or_stream)
            self._stream = path_or_stream
            self._owns = False
        self._lock = threading.Lock()
        self._host_tx = frozenset(f.frame_id for f in spec.frames.values() if f.sender == "host")
        self._topic_of: dict[int, str] = {}         # channel id -> topic
        self._seq: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._can: dict[tuple[str, str], tuple[int, int, str]] = {}   # (bus, direction) -> (cid, size, topic)
        self._can_seq = 0
        #: can_layout "batch": the open chunk's batch per (bus, direction):
        #: [cid, last ns, row in the open chunk, frame_id bytes, times, ids, datas]
        self._batches: dict[tuple[str, str], list] = {}
        self._frames_done = 0                         # raw frames in closed chunks
        self._block: FrameBlock | None = None        # the open frame block (frame_block)
        self._next_diag_s = -math.inf
        self._core: Any = None
        self._yaw_rad = 0.0                          # the latest odometry yaw (dose markers)
        self._marker_id = 0
        self._dose_xyz = tuple(spec.robot.dose.xyz_m)
        self.finished = False
        #: The first exception a subscribed callback hit (the recording stops; the bridge runs on).
        self.error: BaseException | None = None

        # -- start, register ----------------------------------------------------------------
        self._writer = ChunkWriter(self._stream, compression=comp, zstd_level=zstd_level)
        self._pending = self._writer.pending        # the open chunk (replaced when it closes)
        self._pending_bytes = 0                      # the size of its records
        self._deadline_ns = math.inf                 # when the open chunk closes on time
        self._t0_ns = t0_unix_ns
        self._init_encoders()
        self._writer.start(profile="ros2", library=f"ammr-hil {__version__} (ammr.bridge.recorder)")
        unused = CAN_TYPE if self._batch else CAN_BATCH_TYPE   # the other layout's schema
        self._schema_ids = {name: self._writer.register_schema(name, "ros2msg", text.encode())
                            for name, text in SCHEMAS.items() if name != unused}
        for bus in spec.buses:
            for direction in ("rx", "tx"):
                self._can_channel(bus, direction)
        for topic, datatype in TOPICS.items():
            self._register(topic, datatype)
        info = {
            "t0_unix_ns": str(t0_unix_ns),
            "recorder": f"ammr-hil {__version__}",
            "robot": spec.robot.name,
            "arm_model": str(getattr(spec.robot.arm, "model", "")),
            "joint_names": ",".join(names),
            "buses": ",".join(spec.buses),
            "spec_sources": ";".join(f"{k}={v}" for k, v in spec.sources.items()),
            "can_layout": can_layout,
            "time": "log_time = header.stamp = t0_unix_ns + round(t_s * 1e9); t_s on the bridge runner's clock",
        }
        info.update(metadata or {})
        self._writer.add_metadata(METADATA_NAME, info)
        self._init_robot(spec, joint_tf_rate_hz)
        self._stream.flush()          # the header and the metadata on disk before any message

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded so far, per topic (in the file or in the open chunk)."""
        # copies made in C (atomic under the GIL): another thread may be adding or closing a chunk
        n = {self._topic_of[c]: k for c, k in dict(self._writer.channel_counts).items()}
        for row in tuple(self._pending):      # the open chunk: a few thousand rows at most
            t = self._topic_of[row[0]]
            n[t] = n.get(t, 0) + 1
        return {t: n.get(t, 0) for t in self._topic_of.values()}

    @property
    def can_frames(self) -> int:
        """Raw CAN frames recorded so far, in either layout (in the file or in the open chunk)."""
        if not self._batch:
            return sum(v for t, v in self.counts.items() if t.startswith("/can/"))
        return self._frames_done + sum(len(b[4]) for b in tuple(self._batches.values()))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (``name`` -> string pairs), written and flushed now."""
        if not isinstance(name, str) or not name or not all(isinstance(k, str) and isinstance(v, str)
                                                             for k, v in data.items()):
            raise InputError(f"metadata {name!r}: a non-empty name and str -> str pairs", field="metadata", value=name)
        with self._lock:
            if self.finished:
                raise InputError(f"the recorder is finished: cannot add metadata {name!r}", field="metadata",
                                 value=name)
            self._writer.add_metadata(name, dict(data))
            self._stream.flush()

    def record_clock(self, t_s: float, unix_ns: int) -> None:
        """The metadata record ``ammr.clock``: the runner time ``t_s`` was the wall-clock time
        ``unix_ns`` (a real-time runner's clock starts after the recorder was built, so
        ``t0_unix_ns`` is an estimate; this pins the runner's clock to the wall clock)."""
        with self._lock:
            if self.finished:
                return
            self._writer.add_metadata("ammr.clock", {"t_s": repr(float(t_s)), "unix_ns": str(int(unix_ns)),
                                                     "runner_t0_unix_ns": str(int(unix_ns) - round(t_s * 1e9))})
            self._stream.flush()

    def record_bridge_options(self, core: Any) -> None:
        """The metadata record ``ammr.bridge``: the options a replay needs to rebuild ``core``
        (odometry method, IK weight, re-enable policy, its t0). Written when recording starts,
        so a file cut short by a crash still replays as recorded."""
        opts = getattr(core, "options", None)
        if opts is None:
            return
        with self._lock:
            if self.finished:
                raise InputError("the recorder is finished: cannot add the bridge options", field="core", value=core)
            self._writer.add_metadata("ammr.bridge", {
                "odometry_method": str(opts.odometry_method), "ik_k1": repr(opts.ik_k1),
                "auto_reenable": str(opts.auto_reenable), "t0_s": repr(getattr(core, "t0_s", 0.0))})
            self._stream.flush()

    # -- channels -------------------------------------------------------------------------------
    def _register(self, topic: str, datatype: str, metadata: dict[str, str] | None = None) -> int:
        cid = self._writer.register_channel(topic, "cdr", self._schema_ids[datatype], metadata or {})
        self._channels[topic] = cid
        self._topic_of[cid] = topic
        self._seq[topic] = 0
        return cid

    def _can_channel(self, channel: str, direction: str) -> tuple[int, int, str]:
        key = (channel, direction)
        entry = self._can.get(key)
        if entry is None:
            bus = self.spec.buses.get(channel)
            meta = {"bus": channel, "direction": direction, "seen_from": "host"}
            if bus is not None:
                meta["bitrate"] = str(bus.bitrate)
            if self._batch:
                topic = can_batch_topic(channel, direction)
                meta["layout"] = "batch"
                cid = self._register(topic, CAN_BATCH_TYPE, meta)
                size = 17                    # a frame's bytes in a batch: dt, id, dlc, data
            else:
                topic = can_topic(channel, direction)
                cid = self._register(topic, CAN_TYPE, meta)
                size = self._writer.can_channel(cid, channel)
            entry = self._can[key] = (cid, size, topic)
        return entry

    # -- time -----------------------------------------------------------------------------------
    def ns(self, t_s: float) -> int:
        """UNIX ns of the runner time ``t_s``."""
        if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            raise InputError(f"t_s = {t_s!r}: must be a finite time in seconds", field="t_s", value=t_s)
        ns = self.t0_unix_ns + round(t_s * 1e9)
        if ns < 0:
            raise InputError(f"t_s = {t_s!r} is before 1970 with t0_unix_ns = {self.t0_unix_ns}", field="t_s",
                             value=t_s)
        return ns

    def _write(self, topic: str, ns: int, data: bytes) -> None:
        if self._block is not None:
            self._block.take_due()
        with self._lock:
            if self.finished:
                raise InputError(f"the recorder is finished: cannot add to {topic}", field="topic", value=topic)
            seq = self._seq[topic] = (self._seq[topic] + 1) & 0xFFFFFFFF
            self._pending.append((self._channels[topic], seq, ns, 0, data))
            self._pending_bytes += 31 + len(data)
            if ns >= self._deadline_ns or self._pending_bytes > self._chunk_size:
                self._chunk_due(ns)
            elif self._chunk_open_ns is None:
                self._open_chunk(ns)

    # -- add: raw frames ------------------------------------------------------------------------
    def record_frame(self, t_s: float, frame: Frame, direction: str | None = None) -> None:
        """One raw CAN frame seen at ``t_s`` on ``frame.channel``. ``direction``: "rx" (to the
        bridge), "tx" (sent by it) or None: "tx" if the spec's sender of the ID is the host.

        CAN topics share one sequence counter (MCAP ``sequence``), so frames of several buses
        seen at the same nanosecond keep their order."""
        if direction is None:
            direction = "tx" if frame.arbitration_id in self._host_tx else "rx"
        elif direction not in ("rx", "tx"):
            raise InputError(f"direction = {direction!r}: must be 'rx' or 'tx'", field="direction", value=direction)
        try:
            ns = self._t0_ns + round(t_s * 1e9)
        except (TypeError, ValueError, OverflowError):
            ns = self.ns(t_s)                  # raises the InputError naming t_s
        if ns < 0 or type(t_s) is bool:
            ns = self.ns(t_s)
        if self._block is not None:
            self._block.take_due()
        data = frame.data
        if data.__class__ is not bytes:      # a bytearray (python-can's) is copied now, as it was
            data = bytes(data)
        with self._lock:
            if self.finished:
                raise InputError("the recorder is finished: cannot add a frame", field="frame", value=frame)
            self._frame_locked(ns, frame.channel, direction, frame.arbitration_id, data)

    def _frame_locked(self, ns: int, channel: str, direction: str, arbitration_id: int, data: bytes) -> None:
        """Under the lock: one raw frame at UNIX time ``ns`` (checked), ``data`` bytes."""
        cid, size, _ = self._can.get((channel, direction)) or self._can_channel(channel, direction)
        if self._batch:
            b = self._batches.get((channel, direction))
            if b is None or ns < b[1] or ns - b[1] > _U32_MAX:
                b = self._open_batch(channel, direction, cid, ns)
            b[1] = ns
            b[4].append(ns)
            b[5].append(arbitration_id)
            b[6].append(data)
        else:
            self._can_seq = seq = (self._can_seq + 1) & _U32_MAX
            self._pending.append((cid, seq, ns, arbitration_id, data))
        self._pending_bytes += size
        if ns >= self._deadline_ns or self._pending_bytes > self._chunk_size:
            self._chunk_due(ns)
        elif self._chunk_open_ns is None:
            self._open_chunk(ns)

    def frame_block(self, t_s: Sequence[float], arbitration_ids: Sequence[int], data: Sequence[bytes],
                    channel: str | Sequence[str], direction: str | Sequence[str] | None = None) -> FrameBlock:
        """Raw frames in bulk: frame ``i`` is ``arbitration_ids[i]``, ``data[i]`` seen at ``t_s[i]``
        on ``channel`` (one bus, or one per frame) in ``direction`` ("rx", "tx", one per frame,
        or None: by the spec's sender, as :meth:`record_frame`). Returns the open
        :class:`FrameBlock`: its frames are recorded, in order, as far as its ``due`` says
        before any other message (an interleaved derived topic) and all of them at
        :meth:`FrameBlock.close` (or :meth:`finish`; a new block closes the open one). The file is
        the one :meth:`record_frame` makes frame by frame (tests/test_recorder.py). The times are
        checked before any frame is recorded."""
        return FrameBlock(self, t_s, arbitration_ids, data, channel, direction)

    def record_frames(self, t_s: Sequence[float], arbitration_ids: Sequence[int], data: Sequence[bytes],
                      channel: str | Sequence[str], direction: str | Sequence[str] | None = None) -> None:
        """:meth:`frame_block` recorded whole now: the same file as ``record_frame(t_s[i],
        Frame(arbitration_ids[i], data[i], t_s[i], channel[i]), direction[i])`` for every ``i``."""
        self.frame_block(t_s, arbitration_ids, data, channel, direction).close()

    def _open_batch(self, channel: str, direction: str, cid: int, ns: int) -> list:
        """Under the lock: a new batch for (channel, direction) whose first frame came at ``ns``:
        its message takes its place in the open chunk now (log-time order in the chunk), its
        payload is encoded when the chunk closes (:meth:`_seal_batches`). A batch also ends
        early when the time steps back or by 2**32 ns or more (dt_ns is unsigned 32-bit)."""
        old = self._batches.get((channel, direction))
        if old is not None:
            self._seal(old)
        self._can_seq = seq = (self._can_seq + 1) & 0xFFFFFFFF
        b = [cid, ns, len(self._pending), channel.encode(), [], [], []]
        self._pending.append((cid, seq, ns, 0, None))
        self._pending_bytes += 80
        self._batches[(channel, direction)] = b
        return b

    def _seal(self, b: list) -> None:
        row = self._pending[b[2]]
        self._pending[b[2]] = (row[0], row[1], row[2], 0, encode_can_batch(b[3], b[4], b[5], b[6]))
        self._frames_done += len(b[4])

    def _seal_batches(self) -> None:
        """Under the lock, before the open chunk is written: every open batch's payload."""
        for b in self._batches.values():
            self._seal(b)
        self._batches.clear()

    # -- loss on a crash, bounded by time -------------------------------------------------------
    def _open_chunk(self, ns: int) -> None:
        """Under the lock: the first message of a chunk came at ``ns``."""
        self._chunk_open_ns = ns
        if self._chunk_ns is not None:
            self._deadline_ns = ns + self._chunk_ns

    def _chunk_due(self, ns: int) -> None:
        """Under the lock, after a message at ``ns`` that reached the open chunk's deadline
        (``chunk_duration_s`` after its first message: on a quiet bus a size-only chunk would
        stay in memory for many seconds -- all of it lost on a crash) or its size limit."""
        opened_ns = self._chunk_open_ns
        if opened_ns is None:                    # the message opened it (and already fills it)
            self._open_chunk(ns)
            opened_ns = ns
        if self._chunk_ns is not None and ns - opened_ns >= self._chunk_ns:
            self._flush_locked()
        elif self._pending_bytes > self._chunk_size:
            self._close_chunk()
            self._stream.flush()

    def _close_chunk(self) -> None:
        if self._batches:
            self._seal_batches()
        self._writer.close_chunk()
        self._pending = self._writer.pending
        self._pending_bytes = 0
        self._chunk_open_ns = None
        self._deadline_ns = math.inf

    def _flush_locked(self) -> None:
        self._close_chunk()           # the open chunk + its message indexes
        self._stream.flush()
        if self.fsync:
            try:
                os.fsync(self._stream.fileno())
            except (AttributeError, io.UnsupportedOperation):
                pass                  # a stream without a file descriptor (BytesIO): nothing to sync
        self.flushes += 1

    def flush(self) -> None:
        """Close the open chunk and push everything to the file now (``os.fsync`` too with
        ``fsync=True``). What a crash can lose is what came after the last flush."""
        with self._lock:
            if self.finished:
                return
            if self._chunk_open_ns is not None:
                self._flush_locked()

    def flush_due(self, t_s: float) -> bool:
        """For a driver's idle moments (no message for a while): flush if the open chunk's first
        message is ``chunk_duration_s`` older than the runner time ``t_s``. Returns whether it
        flushed. Messages close chunks on their own times; this covers a bus gone quiet."""
        if self._chunk_ns is None or self._chunk_open_ns is None:
            return False
        ns = self.ns(t_s)
        with self._lock:
            if self.finished or self._chunk_open_ns is None or ns - self._chunk_open_ns < self._chunk_ns:
                return False
            self._flush_locked()
            return True

    def tap(self, sender: str, frame: Frame) -> None:
        """A runner tap (``LockstepRunner.taps``: ``tap(sender, frame)``): the frame at its own
        timestamp, "tx" if ``sender`` is the host, "rx" for another node, by the spec if the
        sender is unknown ("?", a sniffer). Like the subscribed callbacks it never raises: a
        failure stops the recording and is kept in :attr:`error`; after :meth:`finish` it does
        nothing."""
        if self.finished or self.error is not None:
            return
        try:
            self.record_frame(frame.timestamp_s, frame,
                              None if sender == "?" else ("tx" if sender == "host" else "rx"))
        except Exception as exc:  # noqa: BLE001 - a failing log must not stop the runner
            self.error = exc

    # -- add: decoded topics --------------------------------------------------------------------
    def record_odometry(self, odom: Any) -> None:
        """An :class:`~ammr.kinematics.odometry.OdometryState`: ``/odom`` and ``/tf``."""
        ns = self.ns(odom.time_s)
        p, tw = odom.pose, odom.twist
        self._yaw_rad = p.yaw_rad
        qz, qw = math.sin(0.5 * p.yaw_rad), math.cos(0.5 * p.yaw_rad)
        key = (odom.frame_id, odom.child_frame_id)
        enc = self._odom_enc.get(key)
        if enc is None:
            enc = self._odom_encoders(*key)
        odom_pack, tf_pack, names = enc
        sec, nsec = divmod(ns, 1_000_000_000)
        x, y = p.x_m, p.y_m
        self._write("/odom", ns, odom_pack(_ENCAP, sec, nsec, *names, x, y, 0.0, 0.0, 0.0, qz, qw,
                                           tw.vx_m_s, tw.vy_m_s, 0.0, 0.0, 0.0, tw.wz_rad_s))
        self._write("/tf", ns, tf_pack(_ENCAP, 1, sec, nsec, *names, x, y, 0.0, 0.0, 0.0, qz, qw))
        k = self._rad_per_count        # the wheels turn as the encoders counted
        self._wheel_rad = [a + d * k for a, d in zip(self._wheel_rad, odom.delta_counts)]
        self._wheel_rad_s = tuple(odom.wheel_speeds_rad_s)

    def _init_encoders(self) -> None:
        self._odom_enc: dict[tuple[str, str], tuple[Any, Any, tuple]] = {}
        lay = _Layout()
        lay.stamp()
        lay.string(IMU_FRAME)
        lay.zeros64(4)                 # no orientation ...
        lay.f64(1)                     # ... orientation_covariance[0] = -1
        lay.zeros64(8)
        lay.f64(3 + 9)                 # angular velocity, its covariance
        lay.f64(3 + 9)                 # linear acceleration, its covariance
        self._imu_pack = lay.struct().pack
        self._imu_frame = _str_args(IMU_FRAME)
        # /imu's covariances: the ROS node's (robot.toml's noise densities), on the diagonal
        from ammr.bridge.ros_interface import imu_variances

        self._imu_cov = tuple(tuple(var if i in (0, 4, 8) else 0.0 for i in range(9))
                              for var in imu_variances(self.spec))

    def _odom_encoders(self, parent: str, child: str) -> tuple[Any, Any, tuple]:
        """nav_msgs/Odometry and the one-transform tf2_msgs/TFMessage for these frame ids."""
        lay = _Layout()
        lay.stamp()
        lay.string(parent)
        lay.string(child)
        lay.f64(7)
        lay.zeros64(36)
        lay.f64(6)
        lay.zeros64(36)
        tf = _Layout()
        tf.u32()
        tf.stamp()
        tf.string(parent)
        tf.string(child)
        tf.f64(7)
        enc = self._odom_enc[(parent, child)] = (lay.struct().pack, tf.struct().pack,
                                                 _str_args(parent) + _str_args(child))
        return enc

    def _init_joint_encoders(self) -> None:
        """/joint_states (its names fixed) and the joints' /tf message, as one pack each."""
        n = len(self._js_names)
        lay = _Layout()
        lay.stamp()
        lay.string("")
        lay.u32()
        for name in self._js_names:
            lay.string(name)
        for _ in range(3):
            lay.u32()
            lay.f64(n)
        self._js_pack = lay.struct().pack
        self._js_const = _str_args("") + (n,) + tuple(a for name in self._js_names for a in _str_args(name))
        joints = self._arm_tf_joints + self._wheel_tf_joints
        tf = _Layout()
        tf.u32()
        for j in joints:
            tf.stamp()
            tf.string(j.parent)
            tf.string(j.child)
            tf.f64(7)
        self._jtf_pack = tf.struct().pack
        from ammr.bridge.ros_interface import quaternion_from_matrix

        # T(q) = origin @ R(axis, q): the origin's translation, the origin's rotation * the axis turn
        self._jtf = [(_str_args(j.parent) + _str_args(j.child), tuple(float(v) for v in j.origin[:3, 3]),
                      tuple(float(v) for v in quaternion_from_matrix(j.origin[:3, :3])), tuple(j.axis))
                     for j in joints]

    def record_joints(self, js: JointStates) -> None:
        """``/joint_states`` (the arm, then the wheels at their latest angles) and, at most every
        ``1 / joint_tf_rate_hz``, the movable joints' transforms on ``/tf``."""
        ns = self.ns(js.t_s)
        n = len(self._js_names)
        sec, nsec = divmod(ns, 1_000_000_000)
        self._write("/joint_states", ns, self._js_pack(
            _ENCAP, sec, nsec, *self._js_const, n, *js.position_rad, *self._wheel_rad, n, *js.velocity_rad_s,
            *self._wheel_rad_s, n, *js.current_a, *((math.nan,) * len(self._wheel_rad))))
        if ns >= self._next_joint_tf_ns:
            self._next_joint_tf_ns = ns + self._joint_tf_period_ns
            self._record_joint_tf(ns, js.position_rad)

    # -- the robot in 3D ------------------------------------------------------------------------
    def _init_robot(self, spec: Spec, joint_tf_rate_hz: float) -> None:
        from ammr.kinematics.urdf import spec_urdf, urdf_joints, wheel_joint_names

        if not (isinstance(joint_tf_rate_hz, (int, float)) and not isinstance(joint_tf_rate_hz, bool)
                and joint_tf_rate_hz > 0):
            raise InputError(f"joint_tf_rate_hz = {joint_tf_rate_hz!r}: must be > 0", field="joint_tf_rate_hz",
                             value=joint_tf_rate_hz)
        urdf = spec_urdf(spec)
        joints = urdf_joints(urdf)
        wheels = wheel_joint_names(spec.robot)
        self._wheel_rad = [0.0] * len(wheels)
        self._wheel_rad_s = (0.0,) * len(wheels)
        self._rad_per_count: float = spec.robot.encoder.rad_per_count
        self._js_names: tuple[str, ...] = tuple(self.joint_names) + tuple(wheels)
        movable = [j for j in joints if j.movable]
        # the arm's URDF joints in DH order, the wheels' in wheel_order: by position, so a
        # joint_names= override of the arm's names keeps its transforms
        self._arm_tf_joints: list[UrdfJoint] = [j for j in movable if j.name not in wheels]
        self._wheel_tf_joints: list[UrdfJoint] = [next(j for j in movable if j.name == w) for w in wheels]
        self._joint_tf_period_ns: int = round(1e9 / joint_tf_rate_hz)
        self._next_joint_tf_ns = 0
        self._init_joint_encoders()
        ns = self.ns(0.0)
        c = _Cdr()
        c.string(urdf)                      # std_msgs/String: no header
        self._write("/robot_description", ns, c.bytes())
        fixed = [j for j in joints if not j.movable]
        self._write("/tf_static", ns, self._tf_message(ns, [(j.parent, j.child, j.origin) for j in fixed]))
        self._writer.add_attachment(create_time=self.t0_unix_ns, log_time=ns, name="robot.urdf",
                                    media_type="application/xml", data=urdf.encode())

    @staticmethod
    def _tf_message(ns: int, transforms: Sequence[tuple[str, str, Any]]) -> bytes:
        from ammr.bridge.ros_interface import quaternion_from_matrix

        c = _Cdr()
        c.u32(len(transforms))
        for parent, child, T in transforms:
            c.header(ns, parent)
            c.string(child)
            c.f64(float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), *quaternion_from_matrix(T[:3, :3]))
        return c.bytes()

    def _record_joint_tf(self, ns: int, arm_q: Sequence[float]) -> None:
        sec, nsec = divmod(ns, 1_000_000_000)
        args: list[Any] = [_ENCAP, len(self._jtf)]
        sin, cos = math.sin, math.cos
        for (names, xyz, q0, (ax, ay, az)), q in zip(self._jtf, (*arm_q, *self._wheel_rad), strict=True):
            h = 0.5 * q
            sh = sin(h)
            x, y, z, w = _quat_mul(q0, (ax * sh, ay * sh, az * sh, cos(h)))
            if w < 0.0:
                x, y, z, w = -x, -y, -z, -w
            args += (sec, nsec, *names, *xyz, x, y, z, w)
        self._write("/tf", ns, self._jtf_pack(*args))

    def record_imu(self, imu: ImuSample) -> None:
        ns = self.ns(imu.t_s)
        sec, nsec = divmod(ns, 1_000_000_000)
        gyro_cov, accel_cov = self._imu_cov
        self._write("/imu", ns, self._imu_pack(_ENCAP, sec, nsec, *self._imu_frame, -1.0, *imu.gyro_rad_s,
                                               *gyro_cov, *imu.accel_m_s2, *accel_cov))

    def record_dose(self, dose: DoseSample) -> None:
        ns = self.ns(dose.t_s)
        c = _Cdr()
        c.header(ns, "odom")
        c.f64(dose.dose_rate_usv_h)
        c.u8(int(dose.dose_range))
        c.u8(int(dose.dose_status))
        c.f64(dose.integration_time_s, dose.position_odom_m[0], dose.position_odom_m[1], 0.0)
        self._write("/dose_rate", ns, c.bytes())
        self.record_dose_marker(dose)

    def record_dose_marker(self, dose: DoseSample) -> None:
        """``/dose_markers``: the reading as a sphere at the detector in ``odom`` (robot.toml
        ``[sensors.dose] xyz_m`` from base_link, with the latest odometry yaw), coloured by rate
        on a log scale (:func:`dose_color`; grey for a reading that is not OK), one marker per
        reading (``ns`` "dose", ``id`` its index, ``lifetime`` 0: it stays), so Foxglove's 3D
        panel builds the survey map as the log plays."""
        ns = self.ns(dose.t_s)
        bx, by = dose.position_odom_m[0], dose.position_odom_m[1]
        dx, dy, dz = self._dose_xyz
        c, s = math.cos(self._yaw_rad), math.sin(self._yaw_rad)
        ok = int(dose.dose_status) == 0
        r, g, b, a = dose_color(dose.dose_rate_usv_h) if ok else (0.5, 0.5, 0.5, 0.6)
        size = 0.08 if ok else 0.05
        m = _Cdr()
        m.u32(1)
        m.header(ns, "odom")
        m.string("dose")
        m.i32(self._marker_id)
        m.i32(2)                               # SPHERE
        m.i32(0)                               # ADD
        m.f64(bx + c * dx - s * dy, by + s * dx + c * dy, dz, 0.0, 0.0, 0.0, 1.0, size, size, size)
        m.f32(r, g, b, a)
        m.i32(0)                               # lifetime 0: forever
        m.u32(0)
        m.u8(0)                                # frame_locked
        m.u32(0)                               # points
        m.u32(0)                               # colors
        m.string(f"{dose.dose_rate_usv_h:.3g} uSv/h")
        m.string("")
        m.u8(0)
        self._marker_id += 1
        self._write("/dose_markers", ns, m.bytes())

    def record_event(self, ev: BridgeEvent) -> None:
        """A bridge event as an rcl_interfaces/Log: ``name`` "ammr_bridge", ``msg``
        "kind" or "kind: detail"."""
        ns = self.ns(ev.t_s)
        c = _Cdr()
        c.stamp(ns)
        c.u8(_EVENT_LEVEL.get(ev.kind, _INFO))
        c.string(EVENT_LOGGER)
        c.string(f"{ev.kind}: {ev.detail}" if ev.detail else ev.kind)
        c.string("")
        c.string("")
        c.u32(0)
        self._write("/events", ns, c.bytes())

    def record_diagnostics(self, state: BridgeState) -> None:
        """``/diagnostics`` from a bridge snapshot: one status for the bridge, one per board."""
        ns = self.ns(state.t_s)
        if self._block is not None:
            self._block.take_due()          # the recorder's own status counts the frames before it
        statuses = [bridge_status(state)] + [node_status(h) for h in state.nodes.values()]
        statuses.append(self.diagnostic_status())
        c = _Cdr()
        c.header(ns, "")
        c.u32(len(statuses))
        for level, name, message, hw, values in statuses:
            c.u8(level)
            c.string(name)
            c.string(message)
            c.string(hw)
            c.u32(len(values))
            for k, v in values:
                c.string(k)
                c.string(v)
        self._write("/diagnostics", ns, c.bytes())

    def diagnostic_status(self) -> tuple[int, str, str, str, list[tuple[str, str]]]:
        """The recorder's own diagnostic_msgs/DiagnosticStatus ``(level, name, message,
        hardware_id, values)``, ``ammr/recorder``: OK while it writes, ERROR once a write failed
        (a full disk: :attr:`error`) -- for any /diagnostics publisher (in the log itself it can
        only ever say OK: after a failure nothing more reaches the file)."""
        where = str(self.path) if self.path is not None else "<stream>"
        err = self.error
        if err is not None:
            why = getattr(err, "strerror", None) or str(err) or type(err).__name__
            level, msg = _DERROR, f"recording stopped: {why}"
        elif self.finished:
            level, msg = _OK, "finished"
        else:
            level, msg = _OK, "recording"
        values = [("file", where), ("messages", str(sum(self.counts.values()))), ("flushes", str(self.flushes)),
                  ("chunk_duration_s", "none" if self.chunk_duration_s is None else fmt_number(self.chunk_duration_s)),
                  ("error", "" if err is None else f"{type(err).__name__}: {err}")]
        return level, "ammr/recorder", msg, "recorder", values

    # -- the bridge -----------------------------------------------------------------------------
    def attach(self, core: Any) -> McapRecorder:
        """Subscribe to ``core``'s topics (a :class:`~ammr.bridge.core.BridgeCore`, not a
        thread proxy: the callbacks call ``core.state()`` for ``/diagnostics``, on the thread that
        drives the core). Diagnostics go out at the first sample (odometry, joints, IMU, dose),
        then every ``diagnostics_period_s`` of bridge time, and whenever a node is found or lost. A callback
        that fails (e.g. the disk is full) stops the recording and keeps the exception in
        :attr:`error`; the bridge is never disturbed. Also records the bridge options in the
        metadata record ``ammr.bridge``."""
        if self._core is not None:
            raise InputError("the recorder is already attached to a bridge", field="core", value=core)
        self._core = core
        self.record_bridge_options(core)

        def guard(fn, tick: bool = True):
            def cb(value: Any) -> None:
                if self.finished or self.error is not None:
                    return
                try:
                    fn(value)
                    if tick and core.t_s >= self._next_diag_s:
                        self._diagnostics_now()
                except Exception as exc:  # noqa: BLE001 - a failing log must not stop the bridge
                    self.error = exc
            return cb

        core.subscribe("odometry", guard(self.record_odometry))
        core.subscribe("joints", guard(self.record_joints))
        core.subscribe("imu", guard(self.record_imu))
        core.subscribe("dose", guard(self.record_dose))
        core.subscribe("event", guard(self.record_event, tick=False))   # node events also emit "node"
        core.subscribe("node", guard(lambda _name: self._diagnostics_now(), tick=False))
        return self

    def _diagnostics_now(self) -> None:
        st = self._core.state()
        self.record_diagnostics(st)
        self._next_diag_s = st.t_s + self.diagnostics_period_s

    # -- finish ---------------------------------------------------------------------------------
    def finish(self) -> None:
        """Write the summary (indexes, statistics) and close the file if the recorder opened it.
        Idempotent; later ``record_*`` calls raise, subscribed callbacks do nothing."""
        if self._block is not None and not self.finished:
            self._block.close()
        with self._lock:
            if self.finished:
                return
            self.finished = True
            try:
                if self._batches:
                    self._seal_batches()
                self._writer.finish()
                self._pending = self._writer.pending
            finally:
                if self._owns:
                    self._stream.close()
                elif isinstance(self._stream, io.BufferedWriter):
                    self._stream.flush()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    def __repr__(self) -> str:
        where = str(self.path) if self.path is not None else "<stream>"
        return f"McapRecorder({where!r}, {sum(self.counts.values())} messages{', finished' if self.finished else ''})"


#: The longest run of a FrameBlock checked against the open chunk's limits at once.
_RUN = 512


class FrameBlock:
    """Raw frames handed to a :class:`McapRecorder` in bulk (:meth:`McapRecorder.frame_block`).

    Why: one :meth:`~McapRecorder.record_frame` call per frame (lock, checks, a tuple) costs about
    what the bridge core spends on the frame, and ``ammr log import`` records every frame of a
    capture beside the core's work. Here the times are converted once for the block (numpy), and
    with ``can_layout="frames"`` a run of frames goes into the open chunk as one ``extend`` of
    tuples, the chunk's time and size limits found for the run, not checked per frame (the
    batch layout and frames on a bus the recorder has not seen yet go frame by frame, under one
    lock).

    ``due``: how many of the block's frames precede any message recorded now -- set it to
    ``i + 1`` before handing frame ``i`` to the core whose topics the recorder takes, and each
    derived message lands after its frame, as if the frames came one by one."""

    __slots__ = ("_rec", "n", "done", "due", "_ns", "_fid", "_data", "_channel", "_direction", "_cid", "_size",
                 "_bulk")

    def __init__(self, rec: McapRecorder, t_s: Sequence[float], arbitration_ids: Sequence[int],
                 data: Sequence[bytes], channel: str | Sequence[str], direction: str | Sequence[str] | None) -> None:
        import numpy as np

        n = len(t_s)
        if len(arbitration_ids) != n or len(data) != n:
            raise InputError(f"frame block: {n} times, {len(arbitration_ids)} IDs and {len(data)} payloads: must be "
                             "as many", field="frame_block", value=(n, len(arbitration_ids), len(data)))
        t = np.asarray(t_s)
        if n and t.dtype.kind not in "fiu":
            raise InputError(f"frame block: times of type {t.dtype}: must be numbers of seconds", field="t_s",
                             value=t.dtype)
        r = np.rint(t.astype(np.float64) * 1e9)         # as round(t_s * 1e9), one frame at a time
        bad = ~np.isfinite(r) | (r < -rec.t0_unix_ns) | (r >= 2.0**63 - rec.t0_unix_ns)
        if bad.any():
            rec.ns(float(t[int(np.argmax(bad))]))        # raises naming the time
            raise InputError(f"t_s = {float(t[int(np.argmax(bad))])!r}: beyond 2**63 ns", field="t_s",
                             value=float(t[int(np.argmax(bad))]))
        self._ns: list[int] = (r.astype(np.int64) + rec.t0_unix_ns).tolist()
        fid = list(arbitration_ids)
        self._fid = fid
        self._data = list(map(bytes, data))          # (a bytes object is itself, a bytearray copied)
        self._channel = [channel] * n if isinstance(channel, str) else list(channel)
        if direction is None or isinstance(direction, str):
            if direction not in (None, "rx", "tx"):
                raise InputError(f"direction = {direction!r}: must be 'rx' or 'tx'", field="direction",
                                 value=direction)
            host = rec._host_tx
            self._direction = ([direction] * n if direction is not None
                               else [("tx" if f in host else "rx") for f in fid])
        else:
            self._direction = list(direction)
            if not {"rx", "tx"}.issuperset(self._direction):
                wrong = next(d for d in self._direction if d not in ("rx", "tx"))
                raise InputError(f"direction = {wrong!r}: must be 'rx' or 'tx'", field="direction", value=wrong)
        if len(self._channel) != n or len(self._direction) != n:
            raise InputError("frame block: one channel and one direction per frame, or one for all",
                             field="frame_block", value=(len(self._channel), len(self._direction)))
        keys = dict.fromkeys(zip(self._channel, self._direction))
        # frame by frame: the batch layout, or a bus whose channel registers at its first frame
        self._bulk = not rec._batch and all(k in rec._can for k in keys)
        if self._bulk:
            cid_of = {k: rec._can[k][0] for k in keys}
            size_of = {k[0]: rec._can[k][1] for k in keys}      # (a record's size depends on the bus only)
            self._cid = list(map(cid_of.__getitem__, zip(self._channel, self._direction)))
            self._size = list(map(size_of.__getitem__, self._channel))
        self._rec = rec
        self.n = n
        self.done = 0
        self.due = 0
        if rec._block is not None:
            rec._block.close()
        rec._block = self

    def take_due(self) -> None:
        """Record the frames up to :attr:`due` not recorded yet."""
        if self.due > self.done:
            self._take(min(self.due, self.n))

    def close(self) -> None:
        """Record the rest of the block; the recorder no longer holds it."""
        try:
            if self.done < self.n:
                self._take(self.n)
        finally:
            if self._rec._block is self:
                self._rec._block = None

    def _take(self, stop: int) -> None:
        rec = self._rec
        with rec._lock:
            if rec.finished:
                raise InputError("the recorder is finished: cannot add a frame", field="frame", value=self.done)
            i = self.done
            ns = self._ns
            if not self._bulk:
                ch, dr, fid, data = self._channel, self._direction, self._fid, self._data
                put = rec._frame_locked
                for j in range(i, stop):
                    put(ns[j], ch[j], dr[j], fid[j], data[j])
                self.done = stop
                return
            size = self._size
            while i < stop:
                if rec._chunk_open_ns is None:         # the frame opens a chunk: alone
                    j, total = i, rec._pending_bytes + size[i]
                else:
                    w = min(stop, i + _RUN)               # (a bounded look-ahead: linear in the block)
                    total = rec._pending_bytes + sum(size[i:w])
                    if max(ns[i:w]) < rec._deadline_ns and total <= rec._chunk_size:
                        self._append(i, w)                # the whole run fits the open chunk
                        rec._pending_bytes = total
                        i = w
                        continue
                    total, limit_ns, limit = rec._pending_bytes, rec._deadline_ns, rec._chunk_size
                    for j in range(i, w):                 # the frame that closes the chunk
                        total += size[j]
                        if ns[j] >= limit_ns or total > limit:
                            break
                self._append(i, j + 1)
                rec._pending_bytes = total
                if ns[j] >= rec._deadline_ns or total > rec._chunk_size:
                    rec._chunk_due(ns[j])
                elif rec._chunk_open_ns is None:
                    rec._open_chunk(ns[j])
                i = j + 1
            self.done = stop

    def _append(self, i: int, j: int) -> None:
        """Frames ``[i, j)`` into the open chunk (can_layout "frames"), one sequence number each."""
        rec = self._rec
        s0, k = rec._can_seq, j - i
        seqs = range(s0 + 1, s0 + k + 1) if s0 + k <= _U32_MAX else [(s0 + m) & _U32_MAX for m in range(1, k + 1)]
        rec._pending.extend(zip(self._cid[i:j], seqs, self._ns[i:j], self._fid[i:j], self._data[i:j]))
        rec._can_seq = (s0 + k) & _U32_MAX


def dose_color(rate_usv_h: float) -> tuple[float, float, float, float]:
    """RGBA of a dose rate: hue from green (<= 0.1 uSv/h, natural background) through yellow
    (~3) to red (>= 100 uSv/h), linear in log10(rate) -- three decades, the survey's range."""
    import colorsys

    t = (math.log10(max(rate_usv_h, 1e-9)) + 1.0) / 3.0
    t = 0.0 if t < 0 else 1.0 if t > 1 else t
    r, g, b = colorsys.hsv_to_rgb((1.0 - t) / 3.0, 1.0, 1.0)
    return r, g, b, 1.0


