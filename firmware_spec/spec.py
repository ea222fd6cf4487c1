"""The whole firmware spec as one typed object: DBC frames joined with their behaviour.

``load_spec()`` reads the DBC (through cantools), ``behaviour.toml`` and ``robot.toml`` — the
shipped ones or a user's — and returns a :class:`Spec`. ``check_spec()`` lists every problem
(``ammr spec --check`` prints them); ``load_spec(check=True)`` raises one :class:`SpecError`
holding all of them.

Frame ID layout (see the DBC's comment): ``class << 8 | node << 5 | index``. Lower IDs win
arbitration, so the class gives urgency (0 e-stop, 1 control, 2 commands, 3 feedback, 4 status,
6 heartbeat) and a node's frames are one mask away: ``can_id = node << 5, can_mask = 0x0E0``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from ammr.errors import ConfigError, SpecError
from ammr.firmware_spec._fields import Table
from ammr.firmware_spec.robot import WHEEL_TOKENS, RobotSpec, check_robot, parse_robot

__all__ = [
    "SignalSpec", "FrameSpec", "NodeSpec", "BusSpec", "E2ESpec", "Reaction", "WheelLimits", "BaseLimits",
    "JointLimits", "EStopSpec", "DoseBehaviour", "GroundLinkSpec", "Spec", "load_spec", "check_spec", "NODE_MASK", "CLASS_NAMES",
    "frame_bits_nominal", "frame_bits_worst_case", "round_half_away", "raw_bounds", "CODE_SIGNALS", "CODE_NODES", "WHEEL_FAMILIES",
]

#: The frame families and signals the Python code reads or writes by name (the bridge, the
#: emulated boards, the tools). ``check_spec`` reports a DBC without one of them: such a contract
#: cannot be honoured (renaming a signal needs the code changed with it, then
#: ``ammr spec --generate``). Other frames and signals may be added freely.
CODE_SIGNALS: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "EStop": ("engage", "estop_source"),
    "ModeRequest": ("target_node", "requested_mode"),
    "FaultClear": ("target_node", "clear_estop", "clear_mask"),
    "WheelCommand": ("speed_fl_rad_s", "speed_fr_rad_s", "speed_rr_rad_s", "speed_rl_rad_s"),
    "JointCommand": ("set_id", "position_rad", "velocity_ff_rad_s"),
    "ArmSync": ("set_id", "joint_mask"),
    "WheelSpeeds": ("speed_fl_rad_s", "speed_fr_rad_s", "speed_rr_rad_s", "speed_rl_rad_s"),
    "WheelEncoders": ("count_fl", "count_fr", "count_rr", "count_rl"),
    "WheelStatus": ("drive_mode", "faults", "bus_voltage_v", "temperature_c", "e2e_crc_errors", "e2e_seq_errors"),
    "WheelCurrents": ("current_fl_a", "current_fr_a", "current_rr_a", "current_rl_a"),
    "JointState": ("position_rad", "velocity_rad_s", "current_a", "joint_status"),
    "ArmStatus": ("arm_mode", "faults", "applied_set_id", "sync_rejects", "e2e_crc_errors", "e2e_seq_errors",
                  "temperature_c"),
    "ImuGyro": ("gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s", "sample_counter"),
    "ImuAccel": ("accel_x_m_s2", "accel_y_m_s2", "accel_z_m_s2", "sample_counter"),
    "DoseRate": ("dose_rate_usv_h", "dose_range", "dose_status", "integration_time_s"),
    "Heartbeat": ("node_state", "uptime_s", "can_tx_errors", "can_rx_errors"),
})
#: The nodes the code runs (the bridge is "host"; the plant emulates the three boards).
CODE_NODES = ("host", "wheel", "arm", "sensor")
#: Families with one signal per wheel, bound to the wheels by name (robot.WHEEL_TOKENS).
WHEEL_FAMILIES = ("WheelCommand", "WheelSpeeds", "WheelEncoders", "WheelCurrents")

NODE_SHIFT = 5
NODE_MASK = 0x0E0
CLASS_SHIFT = 8
CLASS_NAMES = {0: "emergency", 1: "control", 2: "command", 3: "feedback", 4: "status", 5: "reserved",
               6: "heartbeat", 7: "diagnostic"}
FRAME_ACTIONS = ("ramp_to_zero", "hold_position", "safe_state", "mark_stale")
RESUMES = ("on_valid_command", "on_enable", "on_valid_frame", "on_fault_clear")


#: The largest double below 1/2. ``floor(x + HALF_DOWN)`` is ``x`` rounded half up for every
#: finite double x >= 0 (with 0.5 itself, ``x + 0.5`` rounds 0.49999999999999994 up to 1).
HALF_DOWN = 0.49999999999999994


def round_half_away(x: float) -> int:
    """The contract's one rounding rule, physical -> raw: to the nearest integer, exact halves
    away from zero (C99 ``round()``, which the generated C's ``*_encode`` helpers call). Exact for
    every finite double; the codec's compiled encoders inline the same expression."""
    return math.floor(x + HALF_DOWN) if x >= 0.0 else math.ceil(x - HALF_DOWN)


def raw_bounds(s: "SignalSpec") -> tuple[int, int]:
    """The raw values the signal's physical range [min, max] maps to under
    :func:`round_half_away`: what an encoder can produce, and what a decoder accepts."""
    a = round_half_away((s.minimum - s.offset) / s.scale)
    b = round_half_away((s.maximum - s.offset) / s.scale)
    return min(a, b), max(a, b)


def frame_bits_nominal(dlc: int) -> int:
    """Bits on the wire of a classic standard (11-bit) data frame without stuffing, incl. 3-bit IFS."""
    return 47 + 8 * dlc


def frame_bits_worst_case(dlc: int) -> int:
    """As :func:`frame_bits_nominal` plus the most stuff bits the 34 + 8*dlc stuffed bits can need."""
    return frame_bits_nominal(dlc) + (34 + 8 * dlc - 1) // 4


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One DBC signal. Little-endian (Intel), ``start`` is the LSB's bit position."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    comment: str
    choices: Mapping[int, str] | None

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    @property
    def is_integer(self) -> bool:
        """A plain count or code on the wire: scale 1, offset 0."""
        return self.scale == 1 and self.offset == 0


@dataclass(frozen=True, slots=True)
class FrameSpec:
    """One frame: its DBC layout joined with its behaviour entry."""

    name: str                 # DBC message name, e.g. "JointCommand_3"
    frame_id: int
    family: str               # the typed message it decodes to, e.g. "JointCommand"
    index: int | None         # instance within the family (joint 1..6, node id), else None
    index_field: str | None   # the message field that carries the index ("joint", "node")
    sender: str               # node key ("host", "wheel", ...)
    receivers: tuple[str, ...]
    dlc: int
    signals: tuple[SignalSpec, ...]
    period_s: float           # 0.0 for event frames
    jitter_s: float
    timeout_s: float          # 0.0: no receive timeout
    on_timeout: str
    repeat: int               # transmissions per event
    e2e_data_id: int | None
    e2e_max_delta: int        # largest accepted alive-counter step ([e2e] max_delta_counter unless overridden)
    e2e_resync: bool          # False: a larger step is a stale frame, rejected without resynchronising
    e2e_freshness_s: float    # > 0: the freshness rule's tolerance (2 * jitter_s); 0: no freshness rule
    bus: tuple[str, ...]      # the bus(es) the frame travels on
    comment: str

    @property
    def frame_class(self) -> int:
        return self.frame_id >> CLASS_SHIFT

    @property
    def node_id(self) -> int:
        return (self.frame_id & NODE_MASK) >> NODE_SHIFT

    @property
    def is_event(self) -> bool:
        return self.period_s == 0.0

    @property
    def has_e2e(self) -> bool:
        return self.e2e_data_id is not None

    @property
    def payload_signals(self) -> tuple[SignalSpec, ...]:
        """The signals a typed message carries: all but the E2E ``crc`` and ``counter``."""
        return tuple(s for s in self.signals if not (self.has_e2e and s.name in ("crc", "counter")))

    def signal(self, name: str) -> SignalSpec:
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(name)


@dataclass(frozen=True, slots=True)
class NodeSpec:
    name: str
    node_id: int
    dbc_name: str
    heartbeat: str
    boot_time_s: float
    status_frame: str | None
    auto_enable: bool
    buses: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class BusSpec:
    name: str
    bitrate: int
    nodes: tuple[str, ...]
    max_load: float


@dataclass(frozen=True, slots=True)
class E2ESpec:
    crc: str
    polynomial: int
    init: int
    xor_out: int
    crc_byte: int
    counter_modulus: int
    max_delta_counter: int
    sync_frames: int
    required_for_senders: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Reaction:
    name: str
    by: str
    action: str
    fault: str
    resume: str


@dataclass(frozen=True, slots=True)
class WheelLimits:
    speed_max_rad_s: float
    accel_max_rad_s2: float
    stop_decel_rad_s2: float


@dataclass(frozen=True, slots=True)
class BaseLimits:
    vx_max_m_s: float
    vy_max_m_s: float
    wz_max_rad_s: float
    accel_max_m_s2: float
    alpha_max_rad_s2: float
    twist_timeout_s: float


@dataclass(frozen=True, slots=True)
class JointLimits:
    position_min_rad: tuple[float, ...]   # from robot.toml [arm]
    position_max_rad: tuple[float, ...]
    velocity_max_rad_s: tuple[float, ...]
    acceleration_max_rad_s2: tuple[float, ...]
    stream_max_step_rad: float


@dataclass(frozen=True, slots=True)
class EStopSpec:
    latched: bool
    frame: str
    action: str
    release_frame: str
    release_requires_disabled: bool
    after_release: str
    #: What the boards' command watchdogs do while the e-stop is latched: "suspended" (no
    #: command_timeout trip; the clock restarts when commands may flow again) or "running".
    watchdog_while_latched: str = "suspended"


@dataclass(frozen=True, slots=True)
class DoseBehaviour:
    """behaviour.toml [sensors.dose]: the dose-rate firmware's status and autoranging.

    The counting window is the DoseRate period. Ranges are low, medium, high (DoseRange): a
    reading above ``range_up_usv_h[i]`` moves range ``i`` up to ``i + 1``, one below
    ``range_down_usv_h[i]`` moves ``i + 1`` down to ``i`` (down < up: hysteresis).
    """

    warmup_s: float
    range_up_usv_h: tuple[float, float]
    range_down_usv_h: tuple[float, float]
    overrange_usv_h: float


@dataclass(frozen=True, slots=True)
class GroundLinkSpec:
    """behaviour.toml [ground_link]: the MAVLink ground-station link (bridge/mavlink_link.py).

    ``sysid``/``compid`` are the robot's own MAVLink IDs; commands are accepted from system
    ``gcs_sysid`` only; no HEARTBEAT from it for ``gcs_timeout_s`` stops the base (GCS_LOST).
    Telemetry rates in Hz; 0 switches a stream off (the heartbeat cannot be switched off).
    """

    sysid: int
    compid: int
    gcs_sysid: int
    gcs_timeout_s: float
    heartbeat_hz: float
    sys_status_hz: float
    odometry_hz: float
    local_position_hz: float
    dose_hz: float


@dataclass(frozen=True)
class Spec:
    """The firmware contract. ``frames`` by DBC name, ``by_id`` by arbitration ID,
    ``families`` maps a typed-message name to its frames in index order."""

    db: Any  # cantools.database.can.Database
    frames: Mapping[str, FrameSpec]
    by_id: Mapping[int, FrameSpec]
    families: Mapping[str, tuple[FrameSpec, ...]]
    nodes: Mapping[str, NodeSpec]
    buses: Mapping[str, BusSpec]
    e2e: E2ESpec
    reactions: Mapping[str, Reaction]
    wheel_limits: WheelLimits
    base_limits: BaseLimits
    joint_limits: JointLimits
    faults: Mapping[str, Mapping[str, int]]
    estop: EStopSpec
    dose: DoseBehaviour
    ground_link: GroundLinkSpec
    robot: RobotSpec
    sources: Mapping[str, str]
    problems: tuple[str, ...] = field(default=())  # found while joining the files
    #: frame name -> its wheel signals in ``robot.base.wheel_order`` (WHEEL_FAMILIES' frames)
    wheel_signals: Mapping[str, tuple[str, ...]] = field(default_factory=lambda: MappingProxyType({}))

    def frame(self, name: str) -> FrameSpec:
        try:
            return self.frames[name]
        except KeyError:
            raise ConfigError(f"no frame named {name!r} in the spec", field="frame", value=name) from None

    def family(self, name: str) -> tuple[FrameSpec, ...]:
        try:
            return self.families[name]
        except KeyError:
            raise ConfigError(f"no message family {name!r} in the spec", field="family", value=name) from None

    def wheel_fields(self, name: str) -> tuple[str, ...]:
        """The signals (message fields) of wheel frame ``name``, in ``robot.base.wheel_order``:
        the binding of the kinematics' and the plant's wheel numbers to the DBC, by name.
        ``operator.attrgetter(*spec.wheel_fields("WheelEncoders"))(msg)`` reads a message in
        wheel order."""
        try:
            return self.wheel_signals[name]
        except KeyError:
            raise ConfigError(f"{name} is not a wheel frame of the spec ({', '.join(self.wheel_signals)})",
                              field="frame", value=name) from None

    def wheel_positions(self, name: str) -> tuple[int, ...]:
        """For each payload field of wheel frame ``name`` (message order), the index of its wheel
        in ``robot.base.wheel_order``: ``operator.itemgetter(*positions)(speeds)`` turns speeds
        in wheel order into the message's positional arguments."""
        fields = self.wheel_fields(name)
        payload = [s.name for s in self.frame(name).payload_signals]
        if sorted(payload) != sorted(fields):
            raise ConfigError(f"{name} carries {payload}, not only its wheel signals {list(fields)}",
                              field="frame", value=name)
        return tuple(fields.index(n) for n in payload)

    def node_by_id(self, node_id: int) -> NodeSpec:
        for n in self.nodes.values():
            if n.node_id == node_id:
                return n
        raise ConfigError(f"no node with id {node_id}", field="node_id", value=node_id)

    def fault_bit(self, node: str, name: str) -> int:
        """The mask of fault ``name`` in ``node``'s status frame (``[faults.<node>]``)."""
        try:
            return 1 << self.faults[node][name]
        except KeyError:
            raise ConfigError(f"no fault {name!r} for {node!r} in [faults]", field=f"faults.{node}", value=name) from None

    def watchdog_timeout_s(self, node: str) -> float:
        """The command watchdog of ``node``: the timeout of the command frame whose reaction it runs."""
        for f in self.frames.values():
            r = self.reactions.get(f.on_timeout)
            if r is not None and r.by == node and r.action in ("ramp_to_zero", "hold_position"):
                return f.timeout_s
        raise ConfigError(f"node {node!r} has no command watchdog in the spec", field="node", value=node)

    def bus_frames(self, bus: str) -> list[FrameSpec]:
        return [f for f in self.frames.values() if bus in f.bus]

    def bus_load(self, bus: str) -> tuple[float, float]:
        """(nominal, worst-case) fraction of ``bus`` used by the periodic frames at nominal rates."""
        b = self.buses[bus]
        nominal = worst = 0.0
        for f in self.bus_frames(bus):
            if f.period_s > 0:
                nominal += frame_bits_nominal(f.dlc) / f.period_s
                worst += frame_bits_worst_case(f.dlc) / f.period_s
        return nominal / b.bitrate, worst / b.bitrate


# ---------------------------------------------------------------------------------------------
# Loading


# Sizes cantools allocates memory for before it checks anything (a DLC or bit position of 2**31
# takes gigabytes): refused up front, with the line. CAN FD's 64 bytes bound both.
_DBC_SIZES = re.compile(rb"^[ \t]*(?:BO_[ \t]+\d+[ \t]+[^:\s]+[ \t]*:[ \t]*(?P<dlc>\d+)"
                        rb"|SG_[ \t]+[^:\s]+(?:[ \t]+[^:\s]+)?[ \t]*:[ \t]*(?P<start>\d+)[ \t]*\|[ \t]*(?P<length>\d+))",
                        re.M)


def _check_dbc_sizes(data: bytes, source: str) -> None:
    for m in _DBC_SIZES.finditer(data):
        line = data.count(b"\n", 0, m.start()) + 1
        for key, limit, what in (("dlc", 64, "a DLC"), ("start", 511, "a start bit"), ("length", 512, "a length")):
            if m.group(key) is not None and int(m.group(key)) > limit:
                raise SpecError(f"{source}: line {line}: {what} of {int(m.group(key))} (CAN FD frames have 64 bytes)",
                                field="dbc", value=source)


def _load_dbc(path: str | Path | None):
    """(cantools Database, source name) of ``path`` or the embedded DBC, read by cantools'
    ``load_file`` as cantools reads every .dbc: cp1252 (what CANdb++ writes), undecodable bytes
    replaced, so the spec, the generated C and cantools' own tools see the same text."""
    import cantools  # the one DBC parser users have; imported here to keep `import ammr` light

    from ammr.resources import resource_file, source_name

    source = source_name(path, "ammr.dbc")
    try:
        with resource_file(path, "ammr.firmware_spec", "ammr.dbc") as p:
            _check_dbc_sizes(p.read_bytes(), source)
            # strict=False: overlaps and out-of-frame signals become problems we list, not one crash.
            return cantools.database.load_file(p, database_format="dbc", strict=False), source
    except OSError as exc:
        raise SpecError(f"cannot read {source}: {exc.strerror or exc}", field="dbc", value=source) from None
    except Exception as exc:  # cantools raises several unrelated types for a bad file
        raise SpecError(f"{source}: not a valid DBC: {exc}", field="dbc", value=source) from None


def _attr(msg, name: str, default: Any = None) -> Any:
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    return attrs[name].value if name in attrs else default


def _real(x: Any) -> float:
    """A DBC number as a float; an integer beyond any double becomes +-inf (check_spec reports it)."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _signal(sig) -> SignalSpec:
    choices = None
    if sig.choices:
        choices = MappingProxyType({int(k): str(v) for k, v in sig.choices.items()})
    return SignalSpec(
        name=sig.name, start=sig.start, length=sig.length, signed=sig.is_signed,
        scale=_real(sig.scale), offset=_real(sig.offset),
        minimum=_real(sig.minimum) if sig.minimum is not None else math.nan,
        maximum=_real(sig.maximum) if sig.maximum is not None else math.nan,
        unit=sig.unit or "", comment=sig.comment or "", choices=choices,
    )


def load_spec(dbc: str | Path | None = None, behaviour: str | Path | None = None,
              robot: str | Path | None = None, *, check: bool = True) -> Spec:
    """Load the spec (embedded defaults for any file not given).

    Every bad file raises one :class:`SpecError` naming the file, the place in it and what is
    wrong: unreadable, not a DBC (cantools' message, with its line), a TOML file that is not UTF-8
    or not TOML (line and column), a key or value of the wrong kind. DBCs are read as cantools
    reads them (``cantools.database.load_file``: cp1252, undecodable bytes replaced).
    With ``check=True`` (the default) every problem :func:`check_spec` finds is raised at once as
    one :class:`SpecError`; with ``check=False`` the caller runs :func:`check_spec` itself.
    """
    from ammr.firmware_spec import load_toml

    try:
        db, dbc_source = _load_dbc(dbc)
        bdata, bsource = load_toml(behaviour, "behaviour.toml")
        rdata, rsource = load_toml(robot, "robot.toml")
        robot_spec = parse_robot(rdata, rsource)
        spec = _join(db, dbc_source, bdata, bsource, robot_spec)
    except SpecError:
        raise
    except ConfigError as exc:  # a spec file's key or value (the Table readers): the spec's error
        raise SpecError(str(exc), field=exc.field, value=exc.value) from None
    if check:
        problems = check_spec(spec)
        if problems:
            raise SpecError(problems)
    return spec


def _join(db, dbc_source: str, bdata: dict, bsource: str, robot: RobotSpec) -> Spec:
    problems: list[str] = []
    top = Table(bdata, bsource)
    schema = top.str("schema")
    if schema != "ammr-behaviour/1":
        raise top.error("schema", schema, "this version reads 'ammr-behaviour/1'")
    # A typo in a key must not silently fall back to a default: every table names its keys.
    top.unknown_keys(["schema", "buses", "nodes", "frames", "reactions", "e2e", "limits", "faults", "estop",
                      "sensors", "ground_link"])

    # Buses and nodes.
    buses: dict[str, BusSpec] = {}
    btab = top.table("buses")
    for name in btab.keys():
        b = btab.table(name)
        b.unknown_keys(["bitrate", "nodes", "max_load"])
        buses[name] = BusSpec(name, b.int("bitrate", min=10_000, max=1_000_000), b.strs("nodes"),
                              b.float("max_load", 0.6, min=0.0, max=1.0))
    if not buses:
        raise top.error("buses", {}, "at least one bus is needed")
    nodes: dict[str, NodeSpec] = {}
    ntab = top.table("nodes")
    for name in ntab.keys():
        n = ntab.table(name)
        n.unknown_keys(["id", "dbc_name", "heartbeat", "boot_time_s", "status_frame", "auto_enable"])
        on = tuple(b.name for b in buses.values() if name in b.nodes)
        if not on:
            problems.append(f"{bsource}: node {name!r} is on no bus ([buses.*].nodes)")
        status_frame = n.raw("status_frame", None)
        if status_frame is not None and not isinstance(status_frame, str):
            raise n.error("status_frame", status_frame, "must be a frame name")
        nodes[name] = NodeSpec(name, n.int("id", min=0, max=7), n.str("dbc_name"), n.str("heartbeat"),
                               n.float("boot_time_s", 0.0, min=0.0), status_frame,
                               n.bool("auto_enable", False), on)
    for bus in buses.values():
        for node_name in bus.nodes:
            if node_name not in nodes:
                problems.append(f"{bsource}: buses.{bus.name}.nodes names unknown node {node_name!r}")
    dbc_to_node = {n.dbc_name: n.name for n in nodes.values()}
    id_to_node = {n.node_id: n.name for n in nodes.values()}
    if len(id_to_node) != len(nodes):
        problems.append(f"{bsource}: two nodes share an id")

    # E2E, reactions, limits, faults, e-stop.
    e = top.table("e2e")
    e.unknown_keys(["profile", "data_id_mode", "crc", "crc_byte", "counter_modulus", "max_delta_counter",
                    "sync_frames", "required_for_senders"])
    # The one profile the codecs implement: AUTOSAR E2E Profile 1 (E2E_P01) in data ID mode
    # E2E_P01_DATAID_BOTH, CRC at byte 0, counter at bits 8..11: CRC-8/SAE-J1850 polynomial run
    # from 0x00 without a final XOR over data ID low byte, high byte, then bytes 1..7; the
    # counter counts 0..14 (15 is invalid).
    e.str("profile", choices=["AUTOSAR_E2E_P01"])
    e.str("data_id_mode", choices=["E2E_P01_DATAID_BOTH"])
    crc_name = e.str("crc", choices=["CRC-8/SAE-J1850"])
    e2e = E2ESpec(crc_name, 0x1D, 0x00, 0x00, e.int("crc_byte", 0, min=0, max=0),
                  e.int("counter_modulus", 15, min=15, max=15), e.int("max_delta_counter", 2, min=1, max=14),
                  e.int("sync_frames", 1, min=0, max=14), e.strs("required_for_senders", ["host"]))
    reactions: dict[str, Reaction] = {}
    rtab = top.table("reactions")
    for name in rtab.keys():
        r = rtab.table(name)
        r.unknown_keys(["by", "action", "fault", "resume"])
        reactions[name] = Reaction(name, r.str("by"), r.str("action", choices=FRAME_ACTIONS), r.str("fault"),
                                   r.str("resume", choices=RESUMES))
    lim = top.table("limits")
    lim.unknown_keys(["wheels", "base", "joints"])
    wl = lim.table("wheels")
    wl.unknown_keys(["speed_max_rad_s", "accel_max_rad_s2", "stop_decel_rad_s2"])
    wheel_limits = WheelLimits(wl.float("speed_max_rad_s", positive=True), wl.float("accel_max_rad_s2", positive=True),
                               wl.float("stop_decel_rad_s2", positive=True))
    bl = lim.table("base")
    bl.unknown_keys(["vx_max_m_s", "vy_max_m_s", "wz_max_rad_s", "accel_max_m_s2", "alpha_max_rad_s2",
                     "twist_timeout_s"])
    base_limits = BaseLimits(bl.float("vx_max_m_s", positive=True), bl.float("vy_max_m_s", positive=True),
                             bl.float("wz_max_rad_s", positive=True), bl.float("accel_max_m_s2", positive=True),
                             bl.float("alpha_max_rad_s2", positive=True), bl.float("twist_timeout_s", positive=True))
    jl = lim.table("joints")
    jl.unknown_keys(["velocity_max_rad_s", "acceleration_max_rad_s2", "stream_max_step_rad"])
    nj = robot.arm.n_joints
    vmax = jl.floats("velocity_max_rad_s", nj)
    amax = jl.floats("acceleration_max_rad_s2", nj)
    for i, (v, a) in enumerate(zip(vmax, amax)):
        if v <= 0 or a <= 0:
            problems.append(f"{bsource}: limits.joints joint {i + 1}: velocity and acceleration limits must be > 0")
    joint_limits = JointLimits(robot.arm.position_min_rad, robot.arm.position_max_rad, vmax, amax,
                               jl.float("stream_max_step_rad", positive=True))
    faults: dict[str, Mapping[str, int]] = {}
    ftab = top.table("faults")
    for group in ftab.keys():
        g = ftab.table(group)
        bits = {name: g.int(name, min=0, max=15) for name in g.keys()}
        if len(set(bits.values())) != len(bits):
            problems.append(f"{bsource}: faults.{group} assigns one bit to two faults")
        faults[group] = MappingProxyType(bits)
    es = top.table("estop")
    es.unknown_keys(["latched", "frame", "action", "release_frame", "release_requires_disabled", "after_release",
                     "watchdog_while_latched"])
    estop = EStopSpec(es.bool("latched"), es.str("frame"), es.str("action", choices=FRAME_ACTIONS),
                      es.str("release_frame"), es.bool("release_requires_disabled", True),
                      es.str("after_release", "pre_operational", choices=["pre_operational", "operational"]),
                      es.str("watchdog_while_latched", "suspended", choices=["suspended", "running"]))

    sensors = top.table("sensors")
    sensors.unknown_keys(["dose"])
    dose = _dose_behaviour(sensors.table("dose"))
    ground_link = _ground_link(top.table("ground_link"))

    # Frames: DBC layout joined with [frames.<name or family>].
    ftabs = top.table("frames")
    used_entries: set[str] = set()
    frames: dict[str, FrameSpec] = {}
    for msg in db.messages:
        family = _attr(msg, "AmmrFamily", "") or msg.name
        if not isinstance(family, str) or not family.isidentifier():
            problems.append(f"{dbc_source}: {msg.name} (0x{msg.frame_id:03X}): AmmrFamily = {family!r} must be a name "
                            "(BA_DEF_ BO_ \"AmmrFamily\" STRING)")
            family = msg.name
        index = _attr(msg, "AmmrIndex", None) if _attr(msg, "AmmrFamily", "") else None
        if index is not None and (isinstance(index, bool) or not isinstance(index, int)):
            problems.append(f"{dbc_source}: {msg.name} (0x{msg.frame_id:03X}): AmmrIndex = {index!r} must be an integer "
                            "(BA_DEF_ BO_ \"AmmrIndex\" INT ...)")
            index = None
        index_field = (_attr(msg, "AmmrIndexField", "") or None) if index is not None else None
        if index_field is not None and not isinstance(index_field, str):
            index_field = None  # check_spec: "family member without a valid AmmrIndexField"
        entry = msg.name if msg.name in ftabs else family
        if entry not in ftabs:
            problems.append(f"{bsource}: frame {msg.name} (0x{msg.frame_id:03X}) has no [frames.{family}] entry")
            continue
        used_entries.add(entry)
        ft = ftabs.table(entry)
        ft.unknown_keys(["sender", "period_s", "jitter_s", "timeout_s", "on_timeout", "repeat", "e2e_data_id",
                         "e2e_max_delta_counter", "e2e_resync", "e2e_freshness"])
        senders = msg.senders or []
        dbc_sender = dbc_to_node.get(senders[0]) if senders else None
        sender = ft.str("sender")
        if sender == "each":
            sender = dbc_sender or "?"
        elif sender != dbc_sender:
            problems.append(f"{msg.name}: sender {sender!r} in {bsource} but {senders} in the DBC")
        receivers: set[str] = set()
        for sig in msg.signals:
            receivers.update(dbc_to_node.get(r, r) for r in (sig.receivers or []))
        data_id = ft.raw("e2e_data_id", None)
        if data_id is not None:
            # A family takes either one base (member k gets base + k: the joint index - 1, or the
            # node id) or one data ID per member, in that order (a list). A list lets every ID be
            # chosen for its CRC properties (README "E2E"), which consecutive IDs cannot all have.
            slot = None if index is None else (index - 1 if index_field == "joint" else index)
            if isinstance(data_id, list):
                if not data_id:
                    raise ft.error("e2e_data_id", data_id, "an empty list (one ID per family member)")
                if slot is None or not 0 <= slot < len(data_id):
                    problems.append(f"{bsource}: [frames.{entry}] e2e_data_id: a list of {len(data_id)} IDs has no "
                                    f"entry for {msg.name} (member {slot})")
                    slot = 0
                data_id = data_id[slot]
                slot = None
            if isinstance(data_id, bool) or not isinstance(data_id, int) or not 0 <= data_id <= 0xFFFF:
                raise ft.error("e2e_data_id", data_id, "must be an integer 0..0xFFFF (or a list of them for a family)")
            if slot is not None:
                data_id += slot
                if not 0 <= data_id <= 0xFFFF:
                    problems.append(f"{bsource}: {msg.name}: e2e_data_id {ft.raw('e2e_data_id')} + index {index} gives "
                                    f"{data_id}, outside 0..0xFFFF")
        if msg.is_extended_frame:
            problems.append(f"{dbc_source}: {msg.name}: 0x{msg.frame_id:X} is an extended (29-bit) ID; the contract is CAN 2.0A")
        node_id = (msg.frame_id & NODE_MASK) >> NODE_SHIFT
        owner = id_to_node.get(node_id)
        if owner is None:
            problems.append(f"{dbc_source}: {msg.name}: 0x{msg.frame_id:03X} carries node bits {node_id}, which no node has")
            on_bus: tuple[str, ...] = ()
        elif owner == "host":
            on_bus = tuple(buses)  # host broadcasts travel on every bus
        else:
            on_bus = nodes[owner].buses
        frames[msg.name] = FrameSpec(
            name=msg.name, frame_id=msg.frame_id, family=family, index=index, index_field=index_field,
            sender=sender, receivers=tuple(sorted(receivers)), dlc=msg.length,
            signals=tuple(_signal(s) for s in sorted(msg.signals, key=lambda s: s.start)),
            period_s=ft.float("period_s", min=0.0), jitter_s=ft.float("jitter_s", 0.0, min=0.0),
            timeout_s=ft.float("timeout_s", 0.0, min=0.0), on_timeout=ft.str("on_timeout", "none"),
            repeat=ft.int("repeat", 1, min=1, max=10), e2e_data_id=data_id,
            e2e_max_delta=ft.int("e2e_max_delta_counter", e2e.max_delta_counter, min=1,
                                 max=e2e.counter_modulus - 1),
            e2e_resync=ft.bool("e2e_resync", True),
            e2e_freshness_s=(2.0 * ft.float("jitter_s", 0.0, min=0.0)) if ft.bool("e2e_freshness", False) else 0.0,
            bus=on_bus,
            comment=msg.comment or "",
        )
    for entry in ftabs.keys():
        if entry not in used_entries:
            problems.append(f"{bsource}: [frames.{entry}] matches no frame in the DBC")

    by_id: dict[int, FrameSpec] = {}
    for f in frames.values():
        if f.frame_id in by_id:
            problems.append(f"{dbc_source}: duplicate frame ID 0x{f.frame_id:03X}: {by_id[f.frame_id].name} and {f.name}")
        else:
            by_id[f.frame_id] = f
    fam: dict[str, list[FrameSpec]] = {}
    for f in frames.values():
        fam.setdefault(f.family, []).append(f)
    families = {k: tuple(sorted(v, key=lambda f: (f.index or 0))) for k, v in fam.items()}

    # Wheels bound to signals by name: the signal of wheel w is the one token WHEEL_TOKENS[w]
    # names; robot.toml's wheel_order only numbers the wheels for the kinematics and the plant.
    wheel_signals: dict[str, tuple[str, ...]] = {}
    for family in WHEEL_FAMILIES:
        for f in families.get(family, ()):
            bound = []
            for w in robot.base.wheel_order:
                tok = WHEEL_TOKENS[w]
                found = [s.name for s in f.payload_signals if tok in s.name.split("_")]
                if len(found) == 1:
                    bound.append(found[0])
                    continue
                where = f"{dbc_source}: {f.name} (0x{f.frame_id:03X}): wheel {w} ({robot.source} base.wheel_order)"
                problems.append(f"{where} has no signal with {tok!r} in its name; each wheel needs exactly one"
                                if not found else
                                f"{where} has {len(found)} signals with {tok!r} in their name ({', '.join(found)}); "
                                "each wheel needs exactly one")
            if len(bound) == len(robot.base.wheel_order):
                wheel_signals[f.name] = tuple(bound)

    return Spec(
        db=db, frames=MappingProxyType(frames), by_id=MappingProxyType(by_id),
        families=MappingProxyType(families), nodes=MappingProxyType(nodes), buses=MappingProxyType(buses),
        e2e=e2e, reactions=MappingProxyType(reactions), wheel_limits=wheel_limits, base_limits=base_limits,
        joint_limits=joint_limits, faults=MappingProxyType(faults), estop=estop, dose=dose,
        ground_link=ground_link, robot=robot,
        sources=MappingProxyType({"dbc": dbc_source, "behaviour": bsource, "robot": robot.source}),
        problems=tuple(problems), wheel_signals=MappingProxyType(wheel_signals),
    )


def _dose_behaviour(t: Table) -> DoseBehaviour:
    t.unknown_keys(["warmup_s", "range_up_usv_h", "range_down_usv_h", "overrange_usv_h"])
    up = t.floats("range_up_usv_h", 2)
    down = t.floats("range_down_usv_h", 2)
    over = t.float("overrange_usv_h", positive=True)
    if not 0 < up[0] < up[1] < over:
        raise t.error("range_up_usv_h", list(up), f"must be increasing, > 0 and below overrange_usv_h = {over}")
    for i in range(2):
        if not 0 < down[i] < up[i] or (i and down[i] <= up[i - 1]):
            raise t.error("range_down_usv_h", list(down), f"entry {i} must be > 0, below range_up_usv_h[{i}] = "
                          f"{up[i]}" + (f" and above range_up_usv_h[{i - 1}] = {up[i - 1]}" if i else ""))
    return DoseBehaviour(t.float("warmup_s", min=0.0), up, down, over)  # type: ignore[arg-type]


def _ground_link(t: Table) -> GroundLinkSpec:
    rates = ("heartbeat_hz", "sys_status_hz", "odometry_hz", "local_position_hz", "dose_hz")
    t.unknown_keys(["sysid", "compid", "gcs_sysid", "gcs_timeout_s", *rates])
    sysid, gcs = t.int("sysid", min=1, max=255), t.int("gcs_sysid", min=1, max=255)
    if gcs == sysid:
        raise t.error("gcs_sysid", gcs, f"must differ from the robot's own sysid = {sysid}")
    hz = {name: t.float(name, min=0.0, max=1000.0) for name in rates}
    if hz["heartbeat_hz"] <= 0:
        raise t.error("heartbeat_hz", hz["heartbeat_hz"], "must be > 0 (the heartbeat cannot be switched off)")
    return GroundLinkSpec(sysid, t.int("compid", min=1, max=255), gcs, t.float("gcs_timeout_s", positive=True), **hz)


# ---------------------------------------------------------------------------------------------
# Checking


def check_spec(spec: Spec) -> list[str]:
    """Every problem in the spec, one line each naming the file to change and the frame, signal or
    key in it; an empty list means the spec is sound."""
    problems = list(spec.problems)
    problems += check_robot(spec.robot)
    data_ids: dict[int, str] = {}
    # Every line names the file that has to change (and the frame, signal or key in it).
    dbc = spec.sources.get("dbc", "the DBC")
    beh = spec.sources.get("behaviour", "behaviour.toml")
    rob = spec.sources.get("robot", "robot.toml")

    for f in spec.frames.values():
        where = f"{f.name} (0x{f.frame_id:03X})"
        sig_where = f"{dbc}: {where}"       # a layout problem: the DBC
        beh_where = f"{beh}: {where}"       # timing, reactions, E2E settings: [frames.*]
        if f.dlc != 8:
            problems.append(f"{sig_where}: DLC {f.dlc}; the contract uses 8-byte payloads")
        # Signals: inside the payload, not overlapping, range representable.
        used = 0
        payload_bits = 8 * max(0, min(f.dlc, 64))  # CAN FD's most; a wilder DLC is reported above
        for s in f.signals:
            if s.start < 0 or s.length < 1 or s.start + s.length > payload_bits:
                problems.append(f"{sig_where}: signal {s.name} (bits {s.start}..{s.start + s.length - 1}) lies outside the {f.dlc}-byte payload")
                continue
            bits = ((1 << s.length) - 1) << s.start
            if used & bits:
                problems.append(f"{sig_where}: signal {s.name} overlaps another signal")
            used |= bits
            if math.isnan(s.minimum) or math.isnan(s.maximum) or s.minimum > s.maximum:
                problems.append(f"{sig_where}: signal {s.name} needs a range [min|max], has [{s.minimum}|{s.maximum}]")
                continue
            if s.scale == 0:
                problems.append(f"{sig_where}: signal {s.name} has scale 0")
                continue
            ends = ((s.minimum - s.offset) / s.scale, (s.maximum - s.offset) / s.scale)
            if not all(math.isfinite(x) for x in (s.minimum, s.maximum, s.scale, s.offset, *ends)):
                problems.append(f"{sig_where}: signal {s.name} needs a finite scale, offset and range, has "
                                f"({s.scale},{s.offset}) [{s.minimum}|{s.maximum}]")
                continue
            lo_raw, hi_raw = raw_bounds(s)
            if lo_raw < s.raw_min or hi_raw > s.raw_max:
                problems.append(
                    f"{sig_where}: signal {s.name} range [{s.minimum}, {s.maximum}] {s.unit} needs raw values "
                    f"{lo_raw}..{hi_raw}, but {s.length} {'signed' if s.signed else 'unsigned'} bits hold "
                    f"{s.raw_min}..{s.raw_max}")
            for end in (s.minimum, s.maximum):
                q = (end - s.offset) / s.scale
                if q - math.floor(q) == 0.5:  # the decoders' bound: ours away from zero, cantools' C to even
                    problems.append(f"{sig_where}: signal {s.name} range end {end} is exactly half-way between raw steps "
                                    f"{math.floor(q)} and {math.floor(q) + 1}; the host and the C range checks would "
                                    "round it differently: put it on the raw grid (offset + k * scale)")
            if s.choices and any(not lo_raw <= k <= hi_raw for k in s.choices):
                problems.append(f"{sig_where}: signal {s.name} has values {sorted(k for k in s.choices if not lo_raw <= k <= hi_raw)} "
                                f"outside its range [{s.minimum}, {s.maximum}]")
        # Timing.
        if f.period_s > 0:
            if f.timeout_s and f.period_s >= f.timeout_s:
                problems.append(f"{beh_where}: period {f.period_s} s is not shorter than its timeout {f.timeout_s} s")
            if f.jitter_s >= f.period_s:
                problems.append(f"{beh_where}: jitter {f.jitter_s} s is not smaller than the period {f.period_s} s")
        if f.on_timeout != "none" and f.on_timeout not in spec.reactions:
            problems.append(f"{beh_where}: on_timeout names unknown reaction {f.on_timeout!r}")
        if f.on_timeout != "none" and f.timeout_s == 0:
            problems.append(f"{beh_where}: on_timeout {f.on_timeout!r} without a timeout_s")
        # E2E: every command frame, in the profile's layout.
        is_command = f.sender in spec.e2e.required_for_senders
        if is_command and not f.has_e2e:
            problems.append(f"{beh_where}: command frame sent by {f.sender!r} without E2E protection (e2e_data_id)")
        if f.e2e_data_id is not None:                   # (f.has_e2e)
            by_name = {s.name: s for s in f.signals}
            crc, ctr = by_name.get("crc"), by_name.get("counter")
            if crc is None or (crc.start, crc.length) != (8 * spec.e2e.crc_byte, 8):
                problems.append(f"{sig_where}: E2E frame needs signal crc at bits {8 * spec.e2e.crc_byte}..{8 * spec.e2e.crc_byte + 7}")
            if ctr is None or (ctr.start, ctr.length) != (8, 4):
                problems.append(f"{sig_where}: E2E frame needs signal counter at bits 8..11")
            elif (ctr.minimum, ctr.maximum) != (0, spec.e2e.counter_modulus - 1):
                # E2E_P01: counter value 15 is invalid, so the DBC range says so (decode rejects it).
                problems.append(f"{sig_where}: E2E counter range [{ctr.minimum:g}|{ctr.maximum:g}] must be "
                                f"[0|{spec.e2e.counter_modulus - 1}] (the profile's counter values)")
            if f.period_s == 0 and f.e2e_resync and f.e2e_max_delta != spec.e2e.counter_modulus - 1:
                # An event frame: a receiver cannot tell how many it missed (behaviour.toml [frames]):
                # any step but a repeat, or a forward window that never resynchronises to a stale copy.
                problems.append(f"{beh_where}: event frame (period 0) needs e2e_max_delta_counter = "
                                f"{spec.e2e.counter_modulus - 1} (any step but a repeat) or e2e_resync = false "
                                f"(a forward window), has {f.e2e_max_delta} with resynchronisation")
            if f.e2e_freshness_s and not 0 < f.e2e_freshness_s < f.period_s:
                problems.append(f"{beh_where}: e2e_freshness needs a period and 2 * jitter_s < period_s "
                                f"(tolerance {f.e2e_freshness_s:g} s, period {f.period_s:g} s)")
            if f.e2e_data_id in data_ids:
                problems.append(f"{beh_where}: E2E data ID 0x{f.e2e_data_id:04X} already used by {data_ids[f.e2e_data_id]}")
            data_ids[f.e2e_data_id] = f.name
        if f.index is not None and (not f.index_field or not f.index_field.isidentifier()):
            problems.append(f"{sig_where}: family member without a valid AmmrIndexField")

    # Urgency follows priority: e-stop < control < commands < feedback < status < heartbeats.
    order = ["emergency", "control", "command", "feedback", "status", "heartbeat", "diagnostic"]
    for f in spec.frames.values():
        cls = CLASS_NAMES.get(f.frame_class, "?")
        if f.name == spec.estop.frame and f.frame_class != 0:
            problems.append(f"{dbc}: {f.name}: the e-stop must have the highest-priority class 0, has class {f.frame_class}")
        if f.sender in spec.e2e.required_for_senders and cls in ("feedback", "status"):
            problems.append(f"{dbc}: {f.name}: a command in the {cls} class (0x{f.frame_id:03X}) would lose arbitration to feedback")
        if f.sender not in spec.e2e.required_for_senders and cls in order[:3]:
            problems.append(f"{dbc}: {f.name}: feedback from {f.sender!r} in the {cls} class (0x{f.frame_id:03X}) would outrank commands")
        if f.family == "Heartbeat" and cls != "heartbeat":
            problems.append(f"{dbc}: {f.name}: heartbeats belong in the heartbeat class, 0x{f.frame_id:03X} is {cls}")

    # Nodes, reactions, e-stop, limits against signal ranges.
    for n in spec.nodes.values():
        if n.heartbeat not in spec.frames:
            problems.append(f"{beh}: nodes.{n.name}: heartbeat frame {n.heartbeat!r} is not in the DBC")
        if n.status_frame is not None and n.status_frame not in spec.frames:
            problems.append(f"{beh}: nodes.{n.name}: status frame {n.status_frame!r} is not in the DBC")
    for r in spec.reactions.values():
        if r.fault != "none" and r.by in spec.faults and r.fault not in spec.faults[r.by]:
            problems.append(f"{beh}: reactions.{r.name}: fault {r.fault!r} is not in [faults.{r.by}]")
    for fname in (spec.estop.frame, spec.estop.release_frame):
        if fname not in spec.frames:
            problems.append(f"{beh}: [estop] names frame {fname!r}, which is not in the DBC")
    # What the code needs by name (CODE_SIGNALS, CODE_NODES): checked before anything below reads it.
    for family, names in CODE_SIGNALS.items():
        members = spec.families.get(family, ())
        if not members:
            problems.append(f"{dbc}: no {family} frame, which the code reads or writes (AmmrFamily or frame name)")
        for f in members:
            have = {s.name for s in f.signals}
            for name in names:
                if name not in have:
                    problems.append(f"{dbc}: {f.name} (0x{f.frame_id:03X}) has no signal {name}, which the code reads "
                                    "or writes (a renamed signal needs the code changed with it)")
    for name in CODE_NODES:
        if name not in spec.nodes:
            problems.append(f"{beh}: no [nodes.{name}], which the code runs")

    wc = spec.frames.get("WheelCommand")
    if wc is not None:
        for s in wc.payload_signals:
            if spec.wheel_limits.speed_max_rad_s > s.maximum or -spec.wheel_limits.speed_max_rad_s < s.minimum:
                problems.append(f"{beh}: limits.wheels.speed_max_rad_s {spec.wheel_limits.speed_max_rad_s} is outside "
                                f"WheelCommand.{s.name} [{s.minimum}, {s.maximum}]")
    for jc in spec.families.get("JointCommand", ()):
        pos = next((s for s in jc.signals if s.name == "position_rad"), None)
        j = (jc.index or 1) - 1
        if pos is not None and 0 <= j < len(spec.joint_limits.position_max_rad):
            lo, hi = spec.joint_limits.position_min_rad[j], spec.joint_limits.position_max_rad[j]
            if lo < pos.minimum or hi > pos.maximum:
                problems.append(f"{rob}: arm.position_min/max_rad: joint {j + 1} limits [{lo}, {hi}] rad exceed "
                                f"{jc.name}.position_rad [{pos.minimum}, {pos.maximum}] in the DBC")
    dr = spec.frames.get("DoseRate")
    dose = next((s for s in dr.signals if s.name == "dose_rate_usv_h"), None) if dr is not None else None
    if dose is not None and spec.dose.overrange_usv_h > dose.maximum:
        problems.append(f"{beh}: sensors.dose.overrange_usv_h {spec.dose.overrange_usv_h} exceeds DoseRate.dose_rate_usv_h "
                        f"maximum {dose.maximum}")
    n_joint_cmds = len(spec.families.get("JointCommand", ()))
    if n_joint_cmds and n_joint_cmds != spec.robot.arm.n_joints:
        problems.append(f"{dbc}: {n_joint_cmds} JointCommand frames for an arm with {spec.robot.arm.n_joints} joints ({rob})")

    # Bus budget.
    for b in spec.buses.values():
        _, worst = spec.bus_load(b.name)
        if worst > b.max_load:
            problems.append(f"{beh}: bus {b.name}: worst-case load {worst:.1%} at nominal rates exceeds its budget {b.max_load:.0%}")
    return problems
