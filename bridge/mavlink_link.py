"""GroundLink: the robot's MAVLink 2 endpoint for a ground station, sans-IO.

Bytes in (``receive(t_s, data)``), packets out (``poll(t_s) -> list[bytes]``), the time of the
next packet (``next_wakeup_s()``); no sockets, no clock. :mod:`ammr.bridge.mavlink_io` moves the
bytes over UDP or a telemetry radio. Encoding, parsing, CRCs and signing are pymavlink's
generated ``common`` dialect (``pymavlink.dialects.v20.common.MAVLink(file=None)``).

Commands go straight into the :class:`~ammr.bridge.core.BridgeCore` the link holds (its public
API, with the same ``t_s``). Both are pure, so a test drives them with bytes from a pymavlink
encoder and needs no socket. The link is not thread-safe: call it from the thread that drives
the core (the runners' loop thread; :class:`~ammr.bridge.mavlink_io.GroundLinkEndpoint` does).

Identity: ``MAV_TYPE_GROUND_ROVER``, ``MAV_AUTOPILOT_GENERIC`` (the bridge is the vehicle's
controller: it arms, takes setpoints and reports state; ``MAV_AUTOPILOT_INVALID`` marks
components that are not a vehicle, and ground stations then ignore the heartbeat), system and
component IDs from ``[ground_link]`` (1 and ``MAV_COMP_ID_AUTOPILOT1``).

Frames (REP-103 inside, MAVLink outside). ``odom`` and ``base_link`` are FLU (x forward, y left,
z up, yaw counter-clockwise); MAVLink's are FRD/NED (x forward or north, y right or east, z down,
yaw clockwise seen from above). The robot has no compass, so the local MAVLink frame is
``MAV_FRAME_LOCAL_FRD``: origin and x axis those of ``odom`` (where odometry started), y to the
right, z down. Between FLU and FRD only y and z flip, ``F = diag(1, -1, -1)``; a rotation
``Rz(yaw)`` between two FLU frames is ``F Rz(yaw) F = Rz(-yaw)`` between the FRD ones. Hence:

- position ``(x, y, z)_frd = (x, -y, -z)_odom``; heading ``yaw_frd = -yaw_odom``, quaternion
  ``(w, x, y, z) = (cos(yaw_frd/2), 0, 0, sin(yaw_frd/2))`` (body FRD in local FRD);
- body velocity ``(vx, vy, vz)_frd = (vx, -vy, -vz)_base_link``; rates ``(p, q, r) = (wx, -wy, -wz)``;
- LOCAL_POSITION_NED/ATTITUDE use the same frame and call odom x "north".
- Setpoints go the other way with the same ``F``: body frames (``MAV_FRAME_BODY_NED``,
  ``BODY_OFFSET_NED``, ``BODY_FRD``) -> a ``base_link`` twist ``(vx, -vy, -yaw_rate)``; local
  frames (``LOCAL_NED``, ``LOCAL_OFFSET_NED``, ``LOCAL_FRD``) -> the same components as an
  ``odom`` twist (the core rotates it into the body with the odometry yaw).

Telemetry (rates from ``[ground_link]``; 0 switches a stream off): HEARTBEAT, SYS_STATUS,
ODOMETRY, LOCAL_POSITION_NED + ATTITUDE (velocities: the mean over the message's period, not
the last encoder sample), NAMED_VALUE_FLOAT ``DOSE_USVH``, STATUSTEXT for every
bridge event, every fault bit that appears or clears, and refused commands (rate-limited per
reason). docs/ground_station.md has the tables; :data:`SENSOR_BITS` the SYS_STATUS mapping.

Commands, from system ``gcs_sysid`` only (anything else is counted and ignored), addressed to
our system (and component, or 0):

- MANUAL_CONTROL (``target`` = our sysid): ``x`` forward -> ``vx``, ``y`` right -> ``-vy``,
  ``r`` clockwise -> ``-wz``, each ``/1000`` times its ``[limits.base]`` maximum; ``z`` and the
  buttons are ignored; an axis at INT16_MAX ("invalid") counts as 0; beyond +-1000 the message
  is refused. Stream it faster than ``[limits.base] twist_timeout_s`` (the core zeroes a stale
  twist).
- SET_POSITION_TARGET_LOCAL_NED: velocity type masks only (position, acceleration and yaw angle
  ignored, no force); an ignored vx/vy/yaw rate is 0, vz is always ignored (a ground robot).
  Other masks, frames, non-finite values or values beyond the limits are refused and counted.
- COMMAND_LONG / COMMAND_INT, each answered with COMMAND_ACK:
  ``MAV_CMD_COMPONENT_ARM_DISARM`` param1 1 -> ``enable`` (DENIED while the e-stop is latched
  or before the ground station's heartbeat is seen: the link could not be watched), param1 0 ->
  ``disable`` (also with param2 21196, "force": it is the same here, disarming has no checks);
  ``MAV_CMD_DO_FLIGHTTERMINATION`` param1 1 -> ``estop(source=GROUND_STATION)``, latched; param1
  0 -> ``clear_estop`` (the robot stays disabled until armed again). Why flight termination for
  the e-stop and not force-disarm: termination is MAVLink's "stop now, irreversibly until reset",
  which is what the latched e-stop is; force-disarm means "disarm without the pre-arm checks".
  Any other command -> ``MAV_RESULT_UNSUPPORTED``.

Failsafe: no HEARTBEAT from the ground station for ``gcs_timeout_s`` after one was seen ->
``core.stop_base`` and ``SafetyFlag.GCS_LOST`` (set in the core; its ``gcs_lost`` event becomes a
STATUSTEXT). Until a heartbeat arrives again, motion setpoints are refused and counted (arming
too); disarm and the e-stop are always accepted. The link does not stop other command sources
(the ROS API): the flag tells them.

Signing (MAVLink 2, pymavlink's implementation): with ``signing_key`` set, every packet out is
signed (link id ``signing_link_id``, timestamps from the wall clock given to the constructor,
``unix_time_s``, advanced with ``t_s``), and every packet in must carry a valid signature with a
fresh timestamp: unsigned packets (heartbeats included: an unsigned heartbeat must not keep the
failsafe quiet) and bad signatures are dropped and counted. :func:`signing_key_from_bytes` reads
the key file format.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import unicodedata
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from ammr.clock import Ticker
from ammr.errors import AmmrError, ConfigError, InputError
from ammr.protocol.messages import EstopSource

from ammr.bridge.state import BridgeEvent, BridgeState, SafetyFlag

__all__ = [
    "BENIGN_FAULTS",
    "EVENT_TEXT",
    "SENSOR_BITS",
    "SIGNING_EPOCH_UNIX_S",
    "STATUSTEXT_MAX_BYTES",
    "VELOCITY_SETPOINT_FRAMES",
    "GroundLink",
    "GroundLinkConfig",
    "LinkCounters",
    "flu_to_frd",
    "frd_to_flu",
    "manual_control_to_twist",
    "passphrase_to_key",
    "signing_key_from_bytes",
    "statustext_chunks",
    "yaw_to_quaternion_wxyz",
]

M = mavlink2

#: pymavlink's signing timestamps count 10 us steps since 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400

#: SYS_STATUS sensor bits per subsystem (present / enabled / health; docs/ground_station.md).
#: MAVLink has no bit for a manipulator or a dose-rate sensor: the arm's joint drives are
#: "propulsion (actuator, esc, motor)", the dose rate has its own NAMED_VALUE_FLOAT.
SENSOR_BITS = {
    "wheel": M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS,          # wheel board: the four drives
    "battery": M.MAV_SYS_STATUS_SENSOR_BATTERY,              # wheel board's bus voltage
    "arm": M.MAV_SYS_STATUS_SENSOR_PROPULSION,               # arm board: the six joint drives
    "sensor": M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,  # sensor board's IMU
    "gcs": M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER,              # the ground station link (manual control)
    "prearm": M.MAV_SYS_STATUS_PREARM_CHECK,                 # enable would be accepted
    "logging": M.MAV_SYS_STATUS_LOGGING,                     # the session log (present while recording)
}

#: Fault bits that are reactions, not broken hardware: reported at INFO and they keep the
#: subsystem "healthy". Any other (and any new) fault name makes it unhealthy.
BENIGN_FAULTS = frozenset({"command_timeout", "host_lost", "estop", "speed_clamped", "position_clamped",
                           "velocity_clamped", "acceleration_clamped"})

_BODY_FRAMES = (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD)
_LOCAL_FRAMES = (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_LOCAL_FRD)
#: SET_POSITION_TARGET_LOCAL_NED coordinate frames -> the core's twist frame.
VELOCITY_SETPOINT_FRAMES = {**{f: "base_link" for f in _BODY_FRAMES}, **{f: "odom" for f in _LOCAL_FRAMES}}

_TM = M  # type-mask bit names are long
_IGNORE_POS = _TM.POSITION_TARGET_TYPEMASK_X_IGNORE | _TM.POSITION_TARGET_TYPEMASK_Y_IGNORE | \
    _TM.POSITION_TARGET_TYPEMASK_Z_IGNORE
_IGNORE_ACC = _TM.POSITION_TARGET_TYPEMASK_AX_IGNORE | _TM.POSITION_TARGET_TYPEMASK_AY_IGNORE | \
    _TM.POSITION_TARGET_TYPEMASK_AZ_IGNORE
_FORCE = _TM.POSITION_TARGET_TYPEMASK_FORCE_SET
_IGNORE_YAW = _TM.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_IGNORE_VX = _TM.POSITION_TARGET_TYPEMASK_VX_IGNORE
_IGNORE_VY = _TM.POSITION_TARGET_TYPEMASK_VY_IGNORE
_IGNORE_YAW_RATE = _TM.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

_INT16_MAX = 32767
_FORCE_DISARM = 21196

_SEV = {"emergency": M.MAV_SEVERITY_EMERGENCY, "alert": M.MAV_SEVERITY_ALERT, "critical": M.MAV_SEVERITY_CRITICAL,
        "error": M.MAV_SEVERITY_ERROR, "warning": M.MAV_SEVERITY_WARNING, "notice": M.MAV_SEVERITY_NOTICE,
        "info": M.MAV_SEVERITY_INFO, "debug": M.MAV_SEVERITY_DEBUG}

#: BridgeEvent kind -> (STATUSTEXT severity, text); ``{d}`` is the event's detail.
EVENT_TEXT: dict[str, tuple[int, str]] = {
    "estop": (M.MAV_SEVERITY_CRITICAL, "E-STOP latched ({d})"),
    "estop_cleared": (M.MAV_SEVERITY_NOTICE, "e-stop released; arm to drive"),
    "enable": (M.MAV_SEVERITY_INFO, "enabled (armed)"),
    "disable": (M.MAV_SEVERITY_INFO, "disabled (disarmed)"),
    "node_lost": (M.MAV_SEVERITY_CRITICAL, "board lost: {d}"),
    "node_alive": (M.MAV_SEVERITY_INFO, "board up: {d}"),
    "node_rebooted": (M.MAV_SEVERITY_WARNING, "board rebooted: {d}"),
    "estop_reassert": (M.MAV_SEVERITY_CRITICAL, "E-STOP sent again: {d}"),
    "estop_release_resent": (M.MAV_SEVERITY_NOTICE, "e-stop release sent again to {d} (it missed it)"),
    "reenable": (M.MAV_SEVERITY_NOTICE, "re-enabling board {d}"),
    "twist_timeout": (M.MAV_SEVERITY_WARNING, "twist timeout, stopping: {d}"),
    "arm_stream_stopped": (M.MAV_SEVERITY_ERROR, "arm stream stopped: {d}"),
    "arm_held": (M.MAV_SEVERITY_ERROR, "arm held: {d}"),
    "arm_hold_released": (M.MAV_SEVERITY_NOTICE, "arm hold released: {d}"),
    "fault_clear": (M.MAV_SEVERITY_INFO, "fault clear sent ({d})"),
    "gcs_lost": (M.MAV_SEVERITY_CRITICAL, "GCS lost, stopping: {d}"),
    "gcs_lost_cleared": (M.MAV_SEVERITY_NOTICE, "GCS link restored"),
    "recording_failed": (M.MAV_SEVERITY_ERROR, "log stopped: {d}"),
}

_STATUSTEXT_LEN = 50
_STATUSTEXT_MAX_CHUNKS = 4
#: The longest text sent (4 chunks, the last one shorter than 50 bytes: it holds the NUL).
STATUSTEXT_MAX_BYTES = _STATUSTEXT_LEN * _STATUSTEXT_MAX_CHUNKS - 1


# =============================================================================================
# Conventions (pure functions; the tests derive the same numbers independently)

def flu_to_frd(x: float, y: float, z: float) -> tuple[float, float, float]:
    """A vector (or the rates about the axes) from a FLU frame to the FRD frame with the same x
    axis: ``F = diag(1, -1, -1)``. F is its own inverse: :func:`frd_to_flu` is the same map."""
    return x, -y, -z


frd_to_flu = flu_to_frd


def yaw_to_quaternion_wxyz(yaw_rad: float) -> tuple[float, float, float, float]:
    """The rotation ``Rz(yaw)`` as a unit quaternion ``(w, x, y, z)``."""
    return math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0)


def manual_control_to_twist(x: int, y: int, r: int, vx_max_m_s: float, vy_max_m_s: float,
                            wz_max_rad_s: float) -> tuple[float, float, float]:
    """MANUAL_CONTROL axes (-1000..1000; INT16_MAX = invalid -> 0) -> a ``base_link`` twist:
    ``x`` forward, ``y`` right (-> -vy), ``r`` clockwise (-> -wz), scaled onto the limits.
    Raises InputError for an axis beyond +-1000."""
    out = []
    for name, v, vmax, sign in (("x", x, vx_max_m_s, 1.0), ("y", y, vy_max_m_s, -1.0), ("r", r, wz_max_rad_s, -1.0)):
        if v == _INT16_MAX:
            v = 0
        if not -1000 <= v <= 1000:
            raise InputError(f"MANUAL_CONTROL {name} = {v} is outside [-1000, 1000]", field=f"MANUAL_CONTROL.{name}",
                             value=v)
        out.append(sign * v / 1000.0 * vmax)
    return out[0] + 0.0, out[1] + 0.0, out[2] + 0.0   # + 0.0: no -0.0 from a centred stick


def passphrase_to_key(passphrase: str) -> bytes:
    """The 32-byte signing key of a passphrase: SHA-256 of its bytes, as every ground station
    derives it from the same passphrase -- if it is one word of printable ASCII without quotes
    or ``;``.

    - MAVProxy (1.8.75, ``MAVProxy/mavproxy.py`` and ``modules/mavproxy_signing.py``):
      ``signing key PASSPHRASE`` / ``signing setup PASSPHRASE`` at the prompt: the input is cut
      at ``;`` (one command each), split on whitespace (``shlex_quotes``: a word that starts
      with ``"`` runs to the next ``"``), quotes around a word are stripped, and the first word
      after the subcommand is hashed as ASCII (anything else raises in MAVProxy).
      ``~/.mavproxy/signing.keys`` lines are ``device passphrase``: two words.
    - QGroundControl 4.4 / 5.0 (``src/MAVLink/MAVLinkSigning.cc``): the "MAVLink 2 signing key"
      setting's text, whole, UTF-8, SHA-256.
    - pymavlink: whatever the script hashes (``hashlib.sha256(b"...").digest()``).

    So a passphrase is refused (InputError naming the character and where) if it has
    whitespace or characters outside printable ASCII (MAVProxy would hash something else, or
    nothing), or a quote or ``;`` (which MAVProxy's prompt treats specially), rather than
    accepted as a key no MAVProxy could derive. Newer QGroundControl (the signing keystore,
    ``src/MAVLink/Signing/MAVLinkSigningKeys.cc``) stretches a passphrase with PBKDF2 instead:
    give it the key itself (``key.hex()``, its "raw key" field).
    """
    if not isinstance(passphrase, str) or not passphrase:
        raise InputError("empty signing passphrase", field="signing_key", value=passphrase)
    for i, ch in enumerate(passphrase):
        if ch.isspace():
            what = "whitespace (MAVProxy hashes the first word only)"
        elif not (ch.isascii() and ch.isprintable()):
            what = "not printable ASCII (MAVProxy hashes ASCII only)"
        elif ch in "\"';":
            what = "a quote or ';' (MAVProxy's prompt strips quotes and splits commands at ';')"
        else:
            continue
        raise InputError(f"signing passphrase: character {i + 1} ({ch!r}) is {what}; use one word of "
                         "printable ASCII without quotes or ';' (every ground station then derives the same key), "
                         "or a raw key", field="signing_key", value=f"character {i + 1}")
    return hashlib.sha256(passphrase.encode("ascii")).digest()


_HEX = frozenset("0123456789abcdefABCDEF")


def signing_key_from_bytes(data: bytes, *, source: str = "<key>") -> bytes:
    """The key-file format: exactly 32 bytes -> the key itself (``head -c 32 /dev/urandom``);
    64 hex digits (surrounding whitespace stripped) -> the key in hex (what QGroundControl's raw
    key field and ``key.hex()`` show); anything else -> a passphrase line, surrounding
    whitespace (the final newline) stripped, hashed with :func:`passphrase_to_key` (one word of
    printable ASCII). A passphrase file must therefore not be exactly 32 bytes long (end it
    with a newline, as editors do) nor 64 hex digits. Bad content raises ConfigError naming
    ``source``."""
    if len(data) == 32:
        return bytes(data)
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ConfigError(f"{source}: a signing key file holds 32 raw bytes, 64 hex digits or a passphrase "
                          f"line; this has {len(data)} bytes that are not UTF-8", field="signing_key",
                          value=source) from None
    if not text:
        raise ConfigError(f"{source}: the signing key file is empty", field="signing_key", value=source)
    if len(text) == 64 and set(text) <= _HEX:
        return bytes.fromhex(text)
    try:
        return passphrase_to_key(text)
    except InputError as exc:
        raise ConfigError(f"{source}: {exc}", field="signing_key", value=source) from None


# =============================================================================================
# Configuration and counters

@dataclass(frozen=True, slots=True)
class GroundLinkConfig:
    """Everything the link is told. :meth:`from_spec` takes the numbers from ``[ground_link]``."""

    sysid: int = 1
    compid: int = M.MAV_COMP_ID_AUTOPILOT1
    gcs_sysid: int = 255
    gcs_timeout_s: float = 2.5
    heartbeat_hz: float = 1.0
    sys_status_hz: float = 1.0
    odometry_hz: float = 10.0
    local_position_hz: float = 0.0
    dose_hz: float = 2.0
    signing_key: bytes | None = None     # 32 bytes; None: signing off
    signing_link_id: int = 0
    statustext_queue: int = 64           # STATUSTEXTs waiting for poll; the oldest are dropped (counted)
    report_interval_s: float = 1.0       # one STATUSTEXT per refusal reason per this long
    fault_check_hz: float = 10.0         # how often fault words are compared (the status frames' rate)

    def __post_init__(self) -> None:
        for name in ("sysid", "compid", "gcs_sysid"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise ConfigError(f"ground link {name} = {v!r}: must be an integer 1..255", field=name, value=v)
        if self.gcs_sysid == self.sysid:
            raise ConfigError(f"ground link gcs_sysid = {self.gcs_sysid} equals the robot's sysid",
                              field="gcs_sysid", value=self.gcs_sysid)
        for name in ("gcs_timeout_s", "heartbeat_hz", "sys_status_hz", "odometry_hz", "local_position_hz", "dose_hz",
                     "report_interval_s", "fault_check_hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"ground link {name} = {v!r}: must be a finite number >= 0", field=name, value=v)
        for name in ("gcs_timeout_s", "heartbeat_hz", "fault_check_hz"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"ground link {name} = {getattr(self, name)!r}: must be > 0", field=name,
                                  value=getattr(self, name))
        k = self.signing_key
        if k is not None and (not isinstance(k, (bytes, bytearray)) or len(k) != 32):
            raise ConfigError("ground link signing_key must be 32 bytes (signing_key_from_bytes reads a key file)",
                              field="signing_key", value=None if not isinstance(k, (bytes, bytearray)) else len(k))
        if isinstance(self.signing_link_id, bool) or not isinstance(self.signing_link_id, int) or \
                not 0 <= self.signing_link_id <= 255:
            raise ConfigError(f"ground link signing_link_id = {self.signing_link_id!r}: must be 0..255",
                              field="signing_link_id", value=self.signing_link_id)
        if not isinstance(self.statustext_queue, int) or self.statustext_queue < 1:
            raise ConfigError(f"ground link statustext_queue = {self.statustext_queue!r}: must be >= 1",
                              field="statustext_queue", value=self.statustext_queue)

    @classmethod
    def from_spec(cls, spec: Any, **overrides: Any) -> GroundLinkConfig:
        """``spec.ground_link`` (behaviour.toml ``[ground_link]``) with ``overrides`` on top."""
        gl = spec.ground_link
        base = {f.name: getattr(gl, f.name) for f in fields(gl)}
        unknown = set(overrides) - {f.name for f in fields(cls)}
        if unknown:
            name = sorted(unknown)[0]
            raise ConfigError(f"ground link option {name!r} is unknown", field=name, value=overrides[name])
        return cls(**{**base, **overrides})


@dataclass(frozen=True, slots=True)
class LinkCounters:
    """What the link has seen and done (a snapshot; every refusal is counted in one place)."""

    rx_bytes: int = 0
    rx_packets: int = 0            # decoded, signature accepted
    parse_errors: int = 0          # bad CRC, framing, length (pymavlink's BAD_DATA) and exceptions
    unknown_messages: int = 0      # message IDs outside the common dialect
    ignored_messages: int = 0      # valid messages the link has no use for
    foreign_sysid: int = 0         # from a system other than gcs_sysid: ignored
    not_for_us: int = 0            # addressed to another system/component: ignored
    unsigned_rejected: int = 0     # signing on, packet unsigned
    bad_signature: int = 0         # signing on, signature wrong or timestamp replayed/stale
    refused_link_down: int = 0     # motion setpoints while the GCS heartbeat is missing
    setpoints_accepted: int = 0    # MANUAL_CONTROL and SET_POSITION_TARGET_LOCAL_NED
    setpoints_rejected: int = 0    # bad type mask/frame/value
    commands_accepted: int = 0
    commands_denied: int = 0
    commands_unsupported: int = 0
    gcs_heartbeats: int = 0
    gcs_lost: int = 0              # times the failsafe tripped
    gcs_seq_lost: int = 0          # gaps in the ground station's packet sequence
    tx_packets: int = 0
    tx_bytes: int = 0
    statustext_sent: int = 0
    statustext_dropped: int = 0


class _MeanTwist:
    """One telemetry period's odometry steps: the mean body twist (each step's twist weighted by
    its duration) and the mean velocity in ``odom`` (the displacement over the period divided
    by its duration). A stream at 10 Hz reports the motion of its 100 ms, not one encoder
    sample of it."""

    __slots__ = ("dt", "vx", "vy", "wz", "span", "dx", "dy")

    def __init__(self) -> None:
        self._clear()

    def _clear(self) -> None:
        self.dt = self.vx = self.vy = self.wz = self.span = self.dx = self.dy = 0.0

    def add(self, dt: float, vx: float, vy: float, wz: float, span: float, dx: float, dy: float) -> None:
        """One step: its duration and body twist; the time since the previous sample seen and the
        odom displacement over it."""
        self.dt += dt
        self.vx += vx * dt
        self.vy += vy * dt
        self.wz += wz * dt
        self.span += span
        self.dx += dx
        self.dy += dy

    def take(self) -> tuple[float, float, float, float, float] | None:
        """(vx, vy, wz) body, (vx, vy) odom, means since the last take; None if no step since."""
        dt, span = self.dt, self.span
        if not (dt > 0.0 and span > 0.0):
            return None
        out = (self.vx / dt, self.vy / dt, self.wz / dt, self.dx / span, self.dy / span)
        self._clear()
        return out


# =============================================================================================
# The link

class GroundLink:
    """The MAVLink 2 endpoint. ``core``: the BridgeCore commands go to (its ``event`` topic is
    subscribed for STATUSTEXT). ``config``: :class:`GroundLinkConfig` (default: from the core's
    spec). ``t0_s``: the runner time at start (time_boot_ms counts from it). ``unix_time_s``:
    the wall-clock time at ``t0_s``, required with signing (its timestamps are wall time)."""

    def __init__(self, core: Any, config: GroundLinkConfig | None = None, *, t0_s: float = 0.0,
                 unix_time_s: float | None = None, logging_health: Any = None) -> None:
        self.core = core
        #: ``() -> None | bool``: no session log / it is writing / it failed (SYS_STATUS LOGGING).
        self.logging_health = logging_health
        self.config = cfg = config if config is not None else GroundLinkConfig.from_spec(core.spec)
        self.spec = core.spec
        self.t0_s = float(t0_s)
        self.t_s = self.t0_s
        mav = M.MAVLink(None, srcSystem=cfg.sysid, srcComponent=cfg.compid)
        mav.robust_parsing = True   # garbage becomes BAD_DATA (counted), never an exception
        self.mav = mav
        self._signing_t0: int | None = None
        if cfg.signing_key is not None:
            if unix_time_s is None or not math.isfinite(unix_time_s):
                raise ConfigError("signing needs the wall-clock time at t0_s (unix_time_s) for its timestamps",
                                  field="unix_time_s", value=unix_time_s)
            mav.signing.secret_key = bytes(cfg.signing_key)
            mav.signing.link_id = cfg.signing_link_id
            mav.signing.sign_outgoing = True
            mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
            mav.check_signature = self._check_signature   # see there: verify before trusting the timestamp
            self._signing_t0 = int(max(0.0, unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000)
            mav.signing.timestamp = self._signing_t0
        self._c = {f.name: 0 for f in fields(LinkCounters)}
        self._streams = {name: Ticker.at_rate(getattr(cfg, f"{name}_hz"), self.t0_s)
                         for name in ("heartbeat", "sys_status", "odometry", "local_position", "dose", "fault_check")}
        self._out: list[bytes] = []           # replies (ACKs) waiting for poll
        self._texts: deque[tuple[int, str]] = deque()
        self._text_id = 0
        self._last_report: dict[str, float] = {}
        self._gcs_hb_s = -math.inf
        self._gcs_seen = False
        self._gcs_lost = False
        self._gcs_seq: int | None = None
        self._gcs_compid = 0
        self._faults: dict[str, frozenset[str]] = {}
        self._drop_prev = (0, 0)              # (errors, packets) at the previous SYS_STATUS
        lim = self.spec.base_limits
        self._limits = (lim.vx_max_m_s, lim.vy_max_m_s, lim.wz_max_rad_s)
        self._odom_timeout_s = self.spec.frame("WheelEncoders").timeout_s
        self._imu_timeout_s = self.spec.frame("ImuGyro").timeout_s
        self._dose_timeout_s = self.spec.frame("DoseRate").timeout_s
        core.subscribe("event", self._on_event)
        # Telemetry velocity is the mean over each message's period (see _MeanTwist).
        self._means = {"odometry": _MeanTwist(), "local_position": _MeanTwist()}
        self._odom_last: tuple[float, float, float] | None = None   # (time_s, x, y) of the last sample seen
        core.subscribe("odometry", self._on_odometry)

    # -----------------------------------------------------------------------------------------
    # Sans-IO interface
    def receive(self, t_s: float, data: bytes, *, datagram: bool = False) -> None:
        """Bytes from the transport at ``t_s``: a serial read (any split), or with ``datagram``
        one UDP datagram, which holds whole packets: a partial packet left at its end is
        garbage (counted and dropped) rather than the start of the next datagram. Never raises
        for bad bytes: they are counted."""
        t = self._advance_time(t_s)
        self._c["rx_bytes"] += len(data)
        self._check_gcs(t)
        chunk: bytes = bytes(data)
        mav = self.mav
        while True:
            bad0, rej0 = mav.signing.badsig_count, mav.signing.reject_count
            try:
                msg = mav.parse_char(chunk)
            except Exception:  # noqa: BLE001 - pymavlink raises several types for hostile bytes
                self._c["parse_errors"] += 1
                self._reset_parser()
                break
            chunk = b""
            if msg is None:
                break
            self._on_message(t, msg, mav.signing.badsig_count - bad0, mav.signing.reject_count - rej0)
        if datagram and mav.buf_len() > 0:
            self._c["parse_errors"] += 1
            self._reset_parser()

    def _reset_parser(self) -> None:
        mav = self.mav
        mav.buf, mav.buf_index = bytearray(), 0
        mav.expected_length = M.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def poll(self, t_s: float) -> list[bytes]:
        """The packets to send at ``t_s``: replies, STATUSTEXTs, telemetry that is due."""
        t = self._advance_time(t_s)
        self._check_gcs(t)
        if self._signing_t0 is not None:
            now = self._signing_t0 + int((t - self.t0_s) * 100_000)
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, now)
        st = self._streams
        state: BridgeState | None = None
        if st["fault_check"].is_due(t):
            state = self.core.state()
            self._check_faults(t, state)
            self._reschedule("fault_check", t)
        out, self._out = self._out, []
        for name in ("heartbeat", "sys_status", "odometry", "local_position", "dose"):
            s = st[name]
            if s.is_due(t):
                if state is None:
                    state = self.core.state()
                msgs = getattr(self, f"_tx_{name}")(t, state)
                out.extend(self._pack(m) for m in msgs)
                self._reschedule(name, t)
        while self._texts:
            sev, text = self._texts.popleft()
            for m in self._statustext(sev, text):
                out.append(self._pack(m))
            self._c["statustext_sent"] += 1
        return out

    def next_wakeup_s(self) -> float:
        """The earliest time :meth:`poll` has something to do (-inf: now)."""
        if self._out or self._texts:
            return -math.inf
        w = min(s.due_s for s in self._streams.values())
        if self._gcs_seen and not self._gcs_lost:
            w = min(w, self._gcs_hb_s + self.config.gcs_timeout_s + 1e-9)
        return w

    # -----------------------------------------------------------------------------------------
    # State
    def counters(self) -> LinkCounters:
        return LinkCounters(**self._c)

    @property
    def gcs_seen(self) -> bool:
        """A heartbeat from the ground station has arrived at least once."""
        return self._gcs_seen

    @property
    def gcs_lost(self) -> bool:
        """The failsafe has tripped and no heartbeat has arrived since."""
        return self._gcs_lost

    def gcs_link_up(self, t_s: float | None = None) -> bool:
        t = self.t_s if t_s is None else t_s
        return self._gcs_seen and not self._gcs_lost and t - self._gcs_hb_s <= self.config.gcs_timeout_s

    @property
    def gcs_last_heartbeat_s(self) -> float:
        return self._gcs_hb_s

    # -----------------------------------------------------------------------------------------
    # Input
    def _on_message(self, t: float, msg: Any, badsig: int, rejected: int) -> None:
        c = self._c
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if rejected or badsig:
                # The signature check refused it (pymavlink's callback is asked after a bad
                # signature too, so every refusal is one reject; bad signatures are also badsig).
                if badsig:
                    c["bad_signature"] += 1
                else:
                    c["unsigned_rejected"] += 1
                self._report(t, "signing", M.MAV_SEVERITY_WARNING,
                             f"refused {'badly signed' if badsig else 'unsigned'} packet (signing on)")
            else:
                c["parse_errors"] += 1
            return
        if mtype.startswith("UNKNOWN_"):
            c["unknown_messages"] += 1
            return
        c["rx_packets"] += 1
        src = msg.get_srcSystem()
        if src != self.config.gcs_sysid:
            c["foreign_sysid"] += 1
            return
        seq = msg.get_seq()
        if self._gcs_seq is not None:
            c["gcs_seq_lost"] += (seq - self._gcs_seq - 1) % 256
        self._gcs_seq = seq
        handler = self._handlers.get(mtype)
        if handler is None:
            c["ignored_messages"] += 1
            return
        handler(self, t, msg)

    def _on_heartbeat(self, t: float, msg: Any) -> None:
        self._c["gcs_heartbeats"] += 1
        self._gcs_hb_s = t
        self._gcs_compid = msg.get_srcComponent()
        if not self._gcs_seen:
            self._gcs_seen = True
            self._text(M.MAV_SEVERITY_INFO, f"ground station connected (sysid {msg.get_srcSystem()})")
        if self._gcs_lost:
            self._gcs_lost = False
            self.core.set_external_flag(SafetyFlag.GCS_LOST, False, t_s=t, why="heartbeat back")

    def _on_manual_control(self, t: float, msg: Any) -> None:
        if msg.target != self.config.sysid:
            self._c["not_for_us"] += 1
            return
        if not self._motion_allowed(t, "MANUAL_CONTROL"):
            return
        try:
            twist = manual_control_to_twist(msg.x, msg.y, msg.r, *self._limits)
        except InputError as exc:
            self._reject_setpoint(t, "manual_control", str(exc))
            return
        self._apply_twist(t, twist, "base_link", "MANUAL_CONTROL")

    def _on_set_position_target(self, t: float, msg: Any) -> None:
        if not self._addressed(msg.target_system, msg.target_component):
            self._c["not_for_us"] += 1
            return
        if not self._motion_allowed(t, "SET_POSITION_TARGET_LOCAL_NED"):
            return
        mask = msg.type_mask
        if (mask & _IGNORE_POS) != _IGNORE_POS or (mask & _IGNORE_ACC) != _IGNORE_ACC or mask & _FORCE \
                or not mask & _IGNORE_YAW:
            self._reject_setpoint(t, "sptl_mask", f"SET_POSITION_TARGET_LOCAL_NED type_mask 0x{mask:04X} refused: "
                                                  "velocity only (ignore position, accel, yaw)")
            return
        frame = VELOCITY_SETPOINT_FRAMES.get(msg.coordinate_frame)
        if frame is None:
            self._reject_setpoint(t, "sptl_frame", f"SET_POSITION_TARGET_LOCAL_NED frame {msg.coordinate_frame} "
                                                   "refused: BODY_NED/BODY_FRD/LOCAL_NED/LOCAL_FRD only")
            return
        vx = 0.0 if mask & _IGNORE_VX else msg.vx
        vy = 0.0 if mask & _IGNORE_VY else msg.vy
        yaw_rate = 0.0 if mask & _IGNORE_YAW_RATE else msg.yaw_rate
        x, y, z = frd_to_flu(vx, vy, yaw_rate)   # the rate about z(down) flips like a z component
        self._apply_twist(t, (x + 0.0, y + 0.0, z + 0.0), frame, "SET_POSITION_TARGET_LOCAL_NED")

    def _on_command(self, t: float, msg: Any) -> None:
        if not self._addressed(msg.target_system, msg.target_component):
            self._c["not_for_us"] += 1
            return
        cmd = msg.command
        p1 = msg.param1
        result, why = M.MAV_RESULT_UNSUPPORTED, ""
        core = self.core
        try:
            if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
                if p1 == 1.0:
                    if not self.gcs_link_up(t):
                        result, why = M.MAV_RESULT_DENIED, "arm refused: no GCS heartbeat (link not monitored)"
                    elif core.state().flags & SafetyFlag.ESTOP:
                        # Said in the ground station's terms: the MAVLink command that releases it.
                        result, why = M.MAV_RESULT_DENIED, ("arm refused: the e-stop is latched; release it with "
                                                            "MAV_CMD_DO_FLIGHTTERMINATION param1 0, then arm")
                    else:
                        core.enable(t_s=t)
                        result = M.MAV_RESULT_ACCEPTED
                elif p1 == 0.0:
                    core.disable(t_s=t)   # param2 21196 (force) is the same: disarming has no checks here
                    result = M.MAV_RESULT_ACCEPTED
                else:
                    result, why = M.MAV_RESULT_DENIED, f"arm/disarm param1 = {p1}: must be 0 or 1"
            elif cmd == M.MAV_CMD_DO_FLIGHTTERMINATION:
                if p1 >= 0.5:
                    core.estop(t_s=t, source=EstopSource.GROUND_STATION)
                    result = M.MAV_RESULT_ACCEPTED
                elif p1 >= 0.0:
                    core.clear_estop(t_s=t)
                    result = M.MAV_RESULT_ACCEPTED
                else:
                    result, why = M.MAV_RESULT_DENIED, f"flight termination param1 = {p1}: must be 1 (e-stop) or 0"
        except AmmrError as exc:      # the core refused
            name = M.enums["MAV_CMD"][cmd].name if cmd in M.enums["MAV_CMD"] else str(cmd)
            result, why = M.MAV_RESULT_DENIED, f"{name} refused: {exc}"
        key = "commands_accepted" if result == M.MAV_RESULT_ACCEPTED else \
            "commands_unsupported" if result == M.MAV_RESULT_UNSUPPORTED else "commands_denied"
        self._c[key] += 1
        if why:
            self._text(M.MAV_SEVERITY_WARNING, why)
        ack = self.mav.command_ack_encode(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._out.append(self._pack(ack))

    _handlers: dict[str, Callable[[GroundLink, float, Any], None]] = {
        "HEARTBEAT": _on_heartbeat,
        "MANUAL_CONTROL": _on_manual_control,
        "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target,
        "COMMAND_LONG": _on_command,
        "COMMAND_INT": _on_command,
    }

    def _addressed(self, system: int, component: int) -> bool:
        return system == self.config.sysid and component in (self.config.compid, 0)

    def _motion_allowed(self, t: float, what: str) -> bool:
        if self.gcs_link_up(t):
            return True
        self._c["refused_link_down"] += 1
        self._report(t, "link_down", M.MAV_SEVERITY_WARNING, f"{what} refused: no GCS heartbeat")
        return False

    def _apply_twist(self, t: float, twist: tuple[float, float, float], frame: str, what: str) -> None:
        try:
            self.core.set_twist(*twist, t_s=t, frame=frame)
        except AmmrError as exc:
            self._reject_setpoint(t, what, f"{what} refused: {exc}")
            return
        self._c["setpoints_accepted"] += 1

    def _reject_setpoint(self, t: float, key: str, text: str) -> None:
        self._c["setpoints_rejected"] += 1
        self._report(t, key, M.MAV_SEVERITY_WARNING, text)

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """pymavlink's check with one fix: the stream's timestamp is only advanced by a packet
        whose signature is valid. pymavlink (2.4.x) stores the timestamp first and then compares
        the signature, so one forged packet with a timestamp far ahead would make every genuine
        packet of that (link id, system, component) stream look replayed: a denial of service
        by anyone on the radio, without the key. Same rules otherwise: a known stream needs a
        newer timestamp; a new one may be at most 60 s behind our clock."""
        sg = self.mav.signing
        link_id = msgbuf[-13]
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        timestamp = tlow + (thigh << 32)
        digest = hashlib.sha256(bytes(sg.secret_key) + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        key = (link_id, src_system, src_component)
        last = sg.stream_timestamps.get(key)
        if last is not None:
            if timestamp <= last:
                return False
        elif timestamp + 6_000_000 < sg.timestamp:
            return False
        sg.stream_timestamps[key] = timestamp
        sg.timestamp = max(sg.timestamp, timestamp)
        return True

    # -----------------------------------------------------------------------------------------
    # Failsafe and reports
    def _check_gcs(self, t: float) -> None:
        if self._gcs_seen and not self._gcs_lost and t - self._gcs_hb_s > self.config.gcs_timeout_s:
            self._gcs_lost = True
            self._c["gcs_lost"] += 1
            self.core.stop_base(t_s=t)
            self.core.set_external_flag(SafetyFlag.GCS_LOST, True, t_s=t,
                                        why=f"no heartbeat for {t - self._gcs_hb_s:.2f} s")

    def _check_faults(self, t: float, state: BridgeState) -> None:
        for name, n in state.nodes.items():
            now = frozenset(n.fault_names)
            before = self._faults.get(name, frozenset())
            if now == before:
                continue
            for f in sorted(now - before):
                sev = M.MAV_SEVERITY_INFO if f in BENIGN_FAULTS else M.MAV_SEVERITY_ERROR
                self._text(sev, f"{name} fault: {f}")
            for f in sorted(before - now):
                self._text(M.MAV_SEVERITY_INFO, f"{name} fault cleared: {f}")
            self._faults[name] = now

    def _on_odometry(self, od: Any) -> None:
        # Robust to a sample not delivered (a lagging fan-out drops): the body twist is weighted
        # by each step's own duration, the odom displacement by the time between the samples seen.
        cur = (od.time_s, od.pose.x_m, od.pose.y_m)
        last, self._odom_last = self._odom_last, cur
        if od.dt_s > 0.0 and last is not None and cur[0] > last[0]:
            tw = od.twist
            for m in self._means.values():
                m.add(od.dt_s, tw.vx_m_s, tw.vy_m_s, tw.wz_rad_s, cur[0] - last[0], cur[1] - last[1], cur[2] - last[2])

    def _on_event(self, ev: BridgeEvent) -> None:
        sev, fmt = EVENT_TEXT.get(ev.kind, (M.MAV_SEVERITY_INFO, "{k}: {d}"))
        text = fmt.format(d=ev.detail, k=ev.kind)
        if not ev.detail:
            text = text.replace(" ()", "").rstrip(": ")
        self._text(sev, text)

    def _report(self, t: float, key: str, severity: int, text: str) -> None:
        """A STATUSTEXT for a refusal, at most one per key per ``report_interval_s``."""
        last = self._last_report.get(key, -math.inf)
        if t - last >= self.config.report_interval_s:
            self._last_report[key] = t
            self._text(severity, text)

    def _text(self, severity: int, text: str) -> None:
        if not text:
            return                                    # nothing to say: an empty STATUSTEXT is noise
        if len(self._texts) >= self.config.statustext_queue:
            self._texts.popleft()
            self._c["statustext_dropped"] += 1
        self._texts.append((severity, text))

    def _statustext(self, severity: int, text: str) -> list[Any]:
        """One STATUSTEXT (id 0) for up to 50 bytes, else MAVLink 2 chunks (one id != 0,
        chunk_seq 0, 1, ...): see :func:`statustext_chunks`."""
        raw = statustext_chunks(text)
        if len(raw) == 1:
            return [self.mav.statustext_encode(severity, raw[0], 0, 0)]
        self._text_id = self._text_id % 65535 + 1
        return [self.mav.statustext_encode(severity, part, self._text_id, i) for i, part in enumerate(raw)]

    # -----------------------------------------------------------------------------------------
    # Telemetry
    def _boot_ms(self, t: float) -> int:
        return int(max(0.0, t - self.t0_s) * 1000.0) & 0xFFFFFFFF

    def _tx_heartbeat(self, t: float, st: BridgeState) -> list[Any]:
        base_mode = M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
        if st.enabled and not st.flags & SafetyFlag.ESTOP:   # e-stopped: it cannot move, so not armed
            base_mode |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return [self.mav.heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_GENERIC, base_mode, 0,
                                          self.system_status(st), 3)]

    @staticmethod
    def system_status(st: BridgeState) -> int:
        """MAV_STATE from the safety state: BOOT until a board has been heard; EMERGENCY while
        the e-stop is latched (the robot cannot move); CRITICAL while a board is lost, a board
        has a hardware fault or the GCS is lost (a failsafe, the robot can still partly act);
        else ACTIVE when enabled, STANDBY when not."""
        if not any(n.heartbeats for n in st.nodes.values()):
            return M.MAV_STATE_BOOT
        if st.flags & SafetyFlag.ESTOP:
            return M.MAV_STATE_EMERGENCY
        if st.flags & SafetyFlag.GCS_LOST or any(not n.alive or _hard_faults(n.fault_names)
                                                 for n in st.nodes.values()):
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if st.enabled else M.MAV_STATE_STANDBY

    def sensor_bits(self, st: BridgeState, t: float | None = None) -> tuple[int, int, int]:
        """(present, enabled, health) for SYS_STATUS; see :data:`SENSOR_BITS`."""
        t = self.t_s if t is None else t
        present = enabled = health = 0
        nodes = st.nodes
        armed = st.enabled and not st.flags & SafetyFlag.ESTOP
        w = nodes.get("wheel")
        if w is not None:
            b = SENSOR_BITS["wheel"]
            present |= b | SENSOR_BITS["battery"]
            enabled |= SENSOR_BITS["battery"] | (b if armed else 0)
            if w.alive and not _hard_faults(w.fault_names):
                health |= b
            if w.alive and st.bus_voltage_v is not None and "undervoltage" not in w.fault_names:
                health |= SENSOR_BITS["battery"]
        a = nodes.get("arm")
        if a is not None:
            b = SENSOR_BITS["arm"]
            present |= b
            enabled |= b if armed else 0
            if a.alive and not _hard_faults(a.fault_names):
                health |= b
        s = nodes.get("sensor")
        if s is not None:
            b = SENSOR_BITS["sensor"]
            present |= b
            enabled |= b
            if s.alive and not _hard_faults(s.fault_names) and st.imu is not None \
                    and t - st.imu.t_s <= self._imu_timeout_s:
                health |= b
        b = SENSOR_BITS["gcs"]
        present |= b
        if self._gcs_seen:
            enabled |= b
        if self.gcs_link_up(t):
            health |= b
        logging = self.logging_health() if self.logging_health is not None else None
        if logging is not None:
            b = SENSOR_BITS["logging"]
            present |= b
            enabled |= b
            if logging:
                health |= b
        b = SENSOR_BITS["prearm"]
        present |= b
        enabled |= b
        if st.enabled or (not st.flags & SafetyFlag.ESTOP and all(n.alive for n in nodes.values())
                          and self.gcs_link_up(t)):
            health |= b   # "always healthy when armed"
        return present, enabled, health

    def _tx_sys_status(self, t: float, st: BridgeState) -> list[Any]:
        present, enabled, health = self.sensor_bits(st, t)
        rx = st.rx
        can_err = rx.bad_dlc + rx.decode_errors + rx.e2e_crc_errors + rx.e2e_seq_errors
        c = self._c
        mav_err = c["parse_errors"]
        errors = can_err + mav_err
        packets = rx.frames + c["rx_packets"] + mav_err
        e0, p0 = self._drop_prev
        self._drop_prev = (errors, packets)
        de, dp = errors - e0, packets - p0
        drop = min(10_000, round(10_000 * de / dp)) if dp > 0 and de > 0 else 0
        mv = 0xFFFF if st.bus_voltage_v is None else max(0, min(0xFFFE, round(st.bus_voltage_v * 1000.0)))
        lost = sum(n.lost_count for n in st.nodes.values())
        return [self.mav.sys_status_encode(
            present, enabled, health, 0, mv, -1, -1, drop, _u16(errors),
            _u16(mav_err), _u16(c["foreign_sysid"] + c["unsigned_rejected"] + c["bad_signature"]),
            _u16(rx.e2e_crc_errors + rx.e2e_seq_errors), _u16(lost))]

    def _odometry_quality(self, t: float, st: BridgeState) -> int:
        from ammr.kinematics.odometry import OdometryFlag

        od = st.odometry
        assert od is not None
        if t - od.time_s > self._odom_timeout_s:
            return -1                                 # stale: the encoder stream stopped
        if od.flags & OdometryFlag.SPEED_IMPLAUSIBLE:
            return 1
        if od.flags & OdometryFlag.GAP:
            return 50
        return 100

    def _tx_odometry(self, t: float, st: BridgeState) -> list[Any]:
        od = st.odometry
        if od is None:
            return []
        p = od.pose
        mean = self._means["odometry"].take()   # over this message's period; none new: the latest step
        vxb, vyb, wz = mean[:3] if mean is not None else (od.twist.vx_m_s, od.twist.vy_m_s, od.twist.wz_rad_s)
        x, y, z = flu_to_frd(p.x_m, p.y_m, 0.0)
        yaw = _wrap(-p.yaw_rad)
        vx, vy, vz = flu_to_frd(vxb, vyb, 0.0)
        rr, pr, yr = flu_to_frd(0.0, 0.0, wz)
        unknown = [math.nan] + [0.0] * 20    # first element NaN: covariance unknown
        return [self.mav.odometry_encode(
            int(max(0.0, od.time_s - self.t0_s) * 1e6), M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD,
            x, y, z, yaw_to_quaternion_wxyz(yaw), vx, vy, vz, rr, pr, yr, unknown, unknown, 0,
            M.MAV_ESTIMATOR_TYPE_NAIVE, self._odometry_quality(t, st))]

    def _tx_local_position(self, t: float, st: BridgeState) -> list[Any]:
        od = st.odometry
        if od is None:
            return []
        p, v = od.pose, od.twist
        mean = self._means["local_position"].take()
        if mean is not None:
            wz, vxo, vyo = mean[2], mean[3], mean[4]     # velocity in odom: displacement / time
        else:
            c, s = math.cos(p.yaw_rad), math.sin(p.yaw_rad)
            wz, vxo, vyo = v.wz_rad_s, c * v.vx_m_s - s * v.vy_m_s, s * v.vx_m_s + c * v.vy_m_s
        x, y, z = flu_to_frd(p.x_m, p.y_m, 0.0)
        vn, ve, vd = flu_to_frd(vxo, vyo, 0.0)
        ms = self._boot_ms(od.time_s)
        return [self.mav.local_position_ned_encode(ms, x, y, z, vn, ve, vd),
                self.mav.attitude_encode(ms, 0.0, 0.0, _wrap(-p.yaw_rad), 0.0, 0.0, -wz + 0.0)]

    def _tx_dose(self, t: float, st: BridgeState) -> list[Any]:
        d = st.dose
        if d is None or t - d.t_s > self._dose_timeout_s:
            return []
        return [self.mav.named_value_float_encode(self._boot_ms(d.t_s), b"DOSE_USVH", d.dose_rate_usv_h)]

    # -----------------------------------------------------------------------------------------
    # helpers
    def _pack(self, msg: Any) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self._c["tx_packets"] += 1
        self._c["tx_bytes"] += len(buf)
        return buf

    def _reschedule(self, name: str, t: float) -> None:
        self._streams[name].fire(t)

    def _advance_time(self, t_s: float) -> float:
        if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            raise InputError(f"t_s = {t_s!r}: must be a finite time in seconds", field="t_s", value=t_s)
        if t_s > self.t_s:
            self.t_s = float(t_s)
        return self.t_s


def _hard_faults(names: tuple[str, ...] | frozenset[str]) -> bool:
    return any(f not in BENIGN_FAULTS for f in names)


def _u16(v: int) -> int:
    return max(0, min(0xFFFF, int(v)))


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def statustext_chunks(text: str) -> list[bytes]:
    """The STATUSTEXT ``text`` fields that carry ``text`` (none for an empty text).

    How receivers read them decides the shape. A text of up to 50 bytes is one message (id 0:
    "the only chunk", shown at once; exactly 50 bytes needs no NUL). A longer one is chunks
    that all but the last fill the 50 bytes: MAVProxy (``mavproxy_link.py``) and QGC
    (``StatusTextHandler.cc``) both take a chunk shorter than 50 characters as the last, and
    neither shows an empty terminating chunk well (pymavlink: an empty message; QGC: " ... ").
    So the last chunk is 1..49 bytes: a text that would end on a full chunk gets one trailing
    space. Beyond 4 chunks (:data:`STATUSTEXT_MAX_BYTES`) the text is cut and ends with "...".

    ASCII only: pymavlink decodes the field as ASCII, and QGC counts characters, so a multi-byte
    character would make a full chunk look short (the message would end there). Accents are
    dropped ("é" -> "e"), other characters become "?", and so does a NUL (it would end the text).
    """
    b = _statustext_ascii(text)
    if len(b) <= _STATUSTEXT_LEN:
        return [b] if b else []
    if len(b) % _STATUSTEXT_LEN == 0:
        b += b" "
    if len(b) > STATUSTEXT_MAX_BYTES:
        b = b[: STATUSTEXT_MAX_BYTES - 3] + b"..."
    return [b[i:i + _STATUSTEXT_LEN] for i in range(0, len(b), _STATUSTEXT_LEN)]


def _statustext_ascii(text: str) -> bytes:
    if text.isascii() and "\x00" not in text:
        return text.encode("ascii")
    out = []
    for ch in text:
        if ch == "\x00":
            out.append("?")
        elif ch.isascii():
            out.append(ch)
        else:
            out.append(unicodedata.normalize("NFKD", ch).encode("ascii", "ignore").decode("ascii") or "?")
    return "".join(out).encode("ascii")

