"""What the bridge reports: immutable snapshots, one clock (the runner's ``t_s``).

Every state object is a frozen dataclass so a snapshot handed to another thread (the MAVLink
link, a ROS node, a logger) can never change under it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from ammr.kinematics.odometry import OdometryState
from ammr.protocol.messages import NodeState

__all__ = ["SafetyFlag", "NodeHealth", "JointStates", "ImuSample", "DoseSample", "BaseStatus", "ArmStreamStatus",
           "BridgeEvent", "BridgeState", "RxCounters"]


class SafetyFlag(enum.IntFlag):
    """Why the bridge is not sending what was asked (several may hold at once)."""

    NONE = 0
    ESTOP = 1 << 0               # latched e-stop (any source); cleared only by clear_estop()
    DISABLED = 1 << 1            # not enabled by the user
    TWIST_TIMEOUT = 1 << 2       # no fresh twist for [limits.base] twist_timeout_s -> zero twist
    TWIST_ACCEL_LIMITED = 1 << 3 # the twist ramp is limiting (accel_max_m_s2 / alpha_max_rad_s2)
    WHEEL_LIMITED = 1 << 4       # a wheel would exceed speed_max_rad_s: the twist was scaled down
    WHEEL_NODE_LOST = 1 << 5     # wheel board heartbeat lost: base in safe state
    ARM_NODE_LOST = 1 << 6       # arm board heartbeat lost: arm stream stopped
    ARM_STREAM_STOPPED = 1 << 7  # the IK stream refused a step (branch flip / unreachable)
    JOINT_LIMITED = 1 << 8       # joint targets rate-limited to the velocity/acceleration limits
    SENSOR_NODE_LOST = 1 << 9    # sensor board heartbeat lost: IMU and dose stale
    GCS_LOST = 1 << 10           # ground-station heartbeat lost (set by the MAVLink link)
    ARM_FEEDBACK_OUT_OF_RANGE = 1 << 11  # a measured joint angle has no JointCommand that holds it (outside
                                 # the joint limits / the command's range): the arm is not commanded
    ESTOP_MISMATCH = 1 << 12     # the bridge has released its e-stop but a board's status still reports
                                 # its e-stop latched (release being retried, or given up: see events)
    TWIST_LIMITED = 1 << 13      # an odom-frame twist, turned into base_link at this heading, exceeded a
                                 # [limits.base] axis limit there: its linear part was scaled down to fit


@dataclass(frozen=True, slots=True)
class NodeHealth:
    """One board as the host sees it."""

    name: str
    node_id: int
    state: NodeState | None       # from its last heartbeat (None before the first)
    alive: bool                   # a heartbeat within [frames.Heartbeat] timeout_s
    heartbeat_age_s: float        # inf before the first
    uptime_s: float
    heartbeats: int
    e2e_repeated: int             # heartbeats with a frozen alive counter
    e2e_wrong_sequence: int
    e2e_crc_errors: int
    can_tx_errors: int
    can_rx_errors: int
    faults: int                   # fault word from the board's status frame (behaviour.toml [faults.<node>])
    fault_names: tuple[str, ...]
    mode: int | None              # drive_mode / arm_mode from the status frame
    board_e2e_crc_errors: int     # what the board reports having rejected (status frame)
    board_e2e_seq_errors: int
    lost_count: int               # how many times the heartbeat was lost


@dataclass(frozen=True, slots=True)
class JointStates:
    t_s: float
    position_rad: tuple[float, ...]
    velocity_rad_s: tuple[float, ...]
    current_a: tuple[float, ...]
    status: tuple[int, ...]       # JointState.joint_status bits (behaviour.toml [faults.joint])
    complete: bool                # every joint reported in this period


@dataclass(frozen=True, slots=True)
class ImuSample:
    t_s: float
    gyro_rad_s: tuple[float, float, float]
    accel_m_s2: tuple[float, float, float]
    sample_counter: int


@dataclass(frozen=True, slots=True)
class DoseSample:
    t_s: float
    dose_rate_usv_h: float
    dose_range: int
    dose_status: int
    integration_time_s: float
    position_odom_m: tuple[float, float]   # where the base was (odometry) when it arrived


@dataclass(frozen=True, slots=True)
class BaseStatus:
    twist_requested: tuple[float, float, float]   # body frame, as last accepted from the API
    twist_commanded: tuple[float, float, float]   # after timeout, ramp and wheel limits
    wheel_commanded_rad_s: tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class ArmStreamStatus:
    mode: str                       # "idle", "joints", "pose", "stopped"
    q_commanded_rad: tuple[float, ...] | None
    reason: str                     # why the stream stopped or the arm is held ("" otherwise)


@dataclass(frozen=True, slots=True)
class BridgeEvent:
    t_s: float
    kind: str
    detail: str = ""


@dataclass(frozen=True, slots=True)
class RxCounters:
    frames: int = 0
    unknown_id: int = 0
    bad_dlc: int = 0
    decode_errors: int = 0
    e2e_crc_errors: int = 0
    e2e_seq_errors: int = 0
    not_for_host: int = 0


@dataclass(frozen=True, slots=True)
class BridgeState:
    """A snapshot of everything the bridge knows at ``t_s``."""

    t_s: float
    enabled: bool
    flags: SafetyFlag
    odometry: OdometryState | None
    joints: JointStates | None
    imu: ImuSample | None
    dose: DoseSample | None
    nodes: dict[str, NodeHealth] = field(default_factory=dict)
    base: BaseStatus | None = None
    arm: ArmStreamStatus | None = None
    rx: RxCounters = field(default_factory=RxCounters)
    tx_frames: int = 0
    bus_voltage_v: float | None = None
